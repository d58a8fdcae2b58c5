"""Table 1 and Figure 5 from trained checkpoints: SP and XP of each method's agents.

Usage::

    python launch/evaluate.py --method trajedi runs/a runs/b --method pool_br runs/c runs/d \\
        [--games 1000] [--seed 0] [--out DIR] [--agents auto|br|members] \\
        [--address ADDR] [--batch 256] [--threads N] [--device cpu|cuda|auto] \\
        [--partner hle-simple] [--partner hle-random]

Each path is a checkpoint directory (``.../checkpoints/ckpt-<tag>``) or a run
directory (its latest complete checkpoint is used). The agents of a run
(``--agents``): ``auto`` = its common best response if the run trained one
(Table 1 reports BRs for the pool methods), else every member (independently
trained agents); ``br`` = the BR (a run without one is an error); ``members``
= every member. All checkpoints of one method must share the game variant
(``game`` and every field of its section, ``env`` or ``signal``, but ``other_play``, a
training device); network sizes may
differ (each network is rebuilt from its checkpoint's ``net_meta``).

Per method, every agent plays ``--games`` greedy SP games and every ordered
pair of different agents of the SAME method (both seat orders) ``--games``
XP games, with the true colours, on fixed seeds (chunk k of ``--batch``
games of every pairing uses env seed ``seed * 1000 + k``), through
`pbt.evaluation.play_pairs` (the training env and acting code). With
``--address`` (or ``RAY_ADDRESS`` set) each pairing is one Ray task.

Writes, under ``--out``:

- ``table.csv``: one row per method, columns of `pbt.analysis.table_rows`;
- ``results.json``: per method its agents (checkpoint, role, network, SP
  stats, conditional action matrix), every pairing's stats, the XP matrix,
  and the SP / XP summary (`pbt.analysis.ScoreStats`: ``se`` over agents (SP) / a
  delete-one-run jackknife of the mean over unordered pairs of agents, both seat orders
  pooled (XP), with ``se_pairs`` the SE over those pairs; ``se_games`` over all games);
- ``xp_<method>.png``: the XP matrix (row = seat 0, diagonal = SP);
- ``actions_<method>_<agent>.png``: P(a_{t+1} | a_t) from the agent's SP
  games, full matrix and the Figure 5 quadrant (rows hints, columns
  discards/plays).

- with ``--partner NAME`` (``hle-simple``, ``hle-random``: HLE's SimpleAgent and
  RandomAgent; repeatable): every agent of every method also plays ``--games`` games with that
  partner in each seat order (`pbt.partners`, in this process even with Ray), on the decks of
  the SP games; results.json gets per method ``partners.<NAME>`` (per agent and seat order,
  the summary over agents, the partner's own self-play on the same decks), table.csv the
  ``<name>_*`` columns (``hle_simple_mean``, ...), and ``partners.png`` the scores beside SP
  and XP. A game the partners cannot play (the signalling game) is refused before any game;

and prints the table (mean +/- one standard error, bomb-out and perfect-game
rates). Exit status 2 with a one-line message for bad input. The loading, playing and
writing are `pbt.report`'s; this file is the command line.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

if __package__ in (None, ""):  # run as a script: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

from envs.factory import make_vec_env  # noqa: E402
from pbt import analysis  # noqa: E402
from pbt.base.config import ConfigError  # noqa: E402
from pbt.checkpoint import CheckpointError  # noqa: E402
from pbt.evaluation import MAX_SEED  # noqa: E402
from pbt.partners import PARTNERS, format_partner_table, partner_rows  # noqa: E402
from pbt.preflight import InputError, check_writable_dir  # noqa: E402
from pbt.report import (  # noqa: E402
    AGENT_MODES,
    EvaluateError,
    check_partners,
    load_method,
    method_pairs,
    one_line,
    play_methods,
    play_partners,
    write_outputs,
)
from pbt.report import weights_digest as weights_digest  # noqa: E402  (callers that import it from here)

REPO = Path(__file__).resolve().parent.parent

# What one game certainly costs while it is played and kept (pbt/evaluation.py): its moves
# array (int16 x Evaluator.play's max_moves of 500) and both seats' uint8 observations while
# its chunk of --batch games runs, then a score, a length (int64 each) and a bomb flag (bool)
# per game of every pairing until the end. The networks' activations, the env's state and the
# figures come on top, so this is a lower bound: what it refuses could never fit.
MOVES_BYTES_PER_GAME = 2 * 500
RECORD_BYTES_PER_GAME = 8 + 8 + 1


def available_memory_bytes() -> int | None:
    """Memory this machine can give now (MemAvailable of /proc/meminfo, else the free physical
    pages); None when neither can be read."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (OSError, ValueError, AttributeError):
        return None


def check_memory(methods: Sequence[Any], n_partners: int, games: int, batch: int,
                 available: int | None) -> None:
    """Refuse, before any game, a --games / --batch whose lower bound of memory (see
    MOVES_BYTES_PER_GAME) exceeds `available` bytes."""
    if available is None:
        return
    pairings = sum(len(method_pairs(len(m.agents))) + 2 * len(m.agents) * n_partners for m in methods)
    obs_dim = 0
    for m in methods:
        probe = make_vec_env(m.env, 1, seed=0)
        obs_dim = max(obs_dim, int(probe.obs_dim))
        probe.close()
    parallel = min(batch, games)
    chunk = parallel * (MOVES_BYTES_PER_GAME + 2 * obs_dim)
    kept = games * pairings * RECORD_BYTES_PER_GAME
    if chunk + kept > available:
        gib = 2.0 ** 30
        raise InputError(f"--games {games} / --batch {batch}: needs at least {(chunk + kept) / gib:.1f} "
                         f"GiB ({parallel} parallel games x {MOVES_BYTES_PER_GAME + 2 * obs_dim} B + "
                         f"{games} games x {pairings} pairings x {RECORD_BYTES_PER_GAME} B kept), this "
                         f"machine has {available / gib:.1f} GiB available; lower them")


class ProgressBar:
    """``\\r[#####.....] 512/2000 games`` on stderr; `done` ends the line."""

    def __init__(self, total: int, width: int = 30, stream: Any = None, min_interval_s: float = 0.2):
        self.total, self.width = max(int(total), 1), width
        self.stream = stream if stream is not None else sys.stderr
        self.count = 0
        self._last = 0.0
        self.min_interval_s = min_interval_s

    def add(self, n: int) -> None:
        self.count += int(n)
        now = time.monotonic()
        if now - self._last >= self.min_interval_s or self.count >= self.total:
            self._last = now
            fill = int(round(self.width * min(self.count, self.total) / self.total))
            self.stream.write(f"\r[{'#' * fill}{'.' * (self.width - fill)}] "
                              f"{self.count}/{self.total} games")
            self.stream.flush()

    def done(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


# --------------------------------------------------------------------------
# Command line.


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="evaluate.py", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", nargs="+", action="append", required=True, metavar=("NAME", "PATH"),
                   help="a method's name then its checkpoints or run directories (repeatable)")
    p.add_argument("--games", type=int, default=1000, help="games per pairing (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed, >= 0 (default: %(default)s)")
    p.add_argument("--out", default=str(REPO / "results" / "evaluate"),
                   help="output directory (default: %(default)s)")
    p.add_argument("--agents", choices=AGENT_MODES, default="auto",
                   help="agents of a run: auto = BR if trained, else every member (default)")
    p.add_argument("--address", default=None,
                   help="Ray cluster address: one task per pairing (default: $RAY_ADDRESS, else "
                        "in this process)")
    p.add_argument("--batch", type=int, default=256, help="games played in parallel per env "
                   "(default: %(default)s)")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads for in-process "
                   "games (default 0: torch's own choice; Ray tasks use 1)")
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu",
                   help="where the networks act: cpu (default), cuda, or auto (cuda when available); "
                        "with Ray, cuda makes each pairing's task reserve one GPU")
    p.add_argument("--partner", action="append", choices=tuple(PARTNERS), default=[],
                   help="also play every agent with this HLE agent, --games games in each seat "
                        "order (repeatable)")
    args = p.parse_args(argv)
    for spec in args.method:
        if len(spec) < 2:
            p.error(f"--method {spec[0]}: give the method's name then at least one checkpoint path")
    names = [spec[0] for spec in args.method]
    for name in names:  # a name is part of its figures' file names: "a b" and "a_b" would clash
        if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,99}", name):
            p.error(f"--method {name!r}: a method name names its files; use up to 100 letters, "
                    "digits, '_', '-', '.' (not leading)")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        p.error(f"--method: name {dup[0]!r} given more than once")
    if args.games < 1:
        p.error(f"--games: must be >= 1, got {args.games}")
    if not 0 <= args.seed <= MAX_SEED:
        p.error(f"--seed: must be in [0, {MAX_SEED}], got {args.seed}")
    if args.batch < 1:
        p.error(f"--batch: must be >= 1, got {args.batch}")
    if not 0 <= args.threads <= 1024:  # torch crashes at ~10^5 threads
        p.error(f"--threads: must be in [0, 1024], got {args.threads}")
    return args


def run(args: argparse.Namespace, use_ray: bool | None = None, print_fn: Callable[[str], None] = print
        ) -> dict[str, Any]:
    """Load, play, write and print; returns {"rows": table rows, "results": path}.

    `use_ray`: None = when an address is given (``--address`` or RAY_ADDRESS); the
    caller may also initialise Ray itself and pass True.
    """
    check_writable_dir(args.out, "--out")  # before any game: results are written last
    in_process = not (use_ray or (use_ray is None and (args.address or os.environ.get("RAY_ADDRESS"))))
    if args.device == "cuda" and in_process and not torch.cuda.is_available():
        raise InputError("--device cuda: torch sees no CUDA device on this machine "
                         "(torch.cuda.is_available() is false); use cpu or auto")
    methods = [load_method(spec[0], spec[1:], args.agents) for spec in args.method]
    partners = list(dict.fromkeys(getattr(args, "partner", None) or []))
    check_partners(methods, partners)  # before any game
    check_memory(methods, len(partners), args.games, args.batch, available_memory_bytes())
    if args.threads:
        torch.set_num_threads(args.threads)
    address = args.address or os.environ.get("RAY_ADDRESS")
    started = False
    if use_ray is None:
        use_ray = bool(address)
    if use_ray:
        import ray

        if not ray.is_initialized():
            if address:
                ray.init(address=address)
            else:
                ray.init(include_dashboard=False)
            started = True
    k_total = sum(len(method_pairs(len(m.agents))) for m in methods) * args.games
    k_total += sum(2 * len(m.agents) for m in methods) * len(partners) * args.games
    for m in methods:
        print_fn(f"{m.name}: {len(m.agents)} agents ({', '.join(a.label for a in m.agents)}), "
                 f"{len(method_pairs(len(m.agents)))} pairings x {args.games} games")
    bar = ProgressBar(k_total)
    t0 = time.monotonic()
    try:
        results = play_methods(methods, args.games, args.seed, args.batch, use_ray, bar.add,
                               device=args.device)
        partner_results, partner_ref = play_partners(methods, partners, args.games, args.seed,
                                                     args.batch, bar.add, device=args.device)
    finally:
        bar.done()
        if started:
            import ray

            ray.shutdown()
    wall = time.monotonic() - t0
    args_json = {"games": args.games, "seed": args.seed, "agents": args.agents, "batch": args.batch,
                 "device": args.device,
                 "ray": bool(use_ray), "wall_s": wall, "partners": partners,
                 "methods_given": {spec[0]: list(spec[1:]) for spec in args.method}}
    out = Path(args.out)
    rows, path = write_outputs(methods, results, out, args_json, partner_results, partner_ref)
    pm = "\u00b1"
    enc = getattr(sys.stdout, "encoding", None) or "ascii"
    try:
        pm.encode(enc)
    except (UnicodeEncodeError, LookupError):
        pm = "+/-"
    print_fn("")
    print_fn(analysis.format_table(rows, pm=pm))
    print_fn(f"({pm} one standard error over agents for SP, over unordered pairs of different "
             f"agents (both seat orders) for XP; {args.games} games each; bomb = lost the last life token)")
    if partners:
        report = json.loads(path.read_text())
        lines = [partner_rows(m.name, p, report["methods"][m.name]["partners"][p])
                 for p in partners for m in methods]
        print_fn("")
        print_fn(format_partner_table(lines, pm=pm))
        print_fn(f"(with HLE partners: {pm} one standard error over agents, SE(GAMES) over all games; "
                 f"each agent {args.games} games in each seat order; PARTNER SP = the partner with "
                 f"itself on the same decks)")
    print_fn(f"wrote {out / 'table.csv'}, {path} and figures in {out} ({wall:.1f}s of games)")
    return {"rows": rows, "results": path}


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        run(args)
    except (EvaluateError, CheckpointError, ConfigError, InputError) as err:
        print(f"evaluate.py: error: {one_line(err)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
