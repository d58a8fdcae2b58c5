"""Table 1 and Figure 5 from trained checkpoints: SP and XP of each method's agents.

Usage::

    python launch/evaluate.py --method trajedi runs/a runs/b --method pool_br runs/c runs/d \\
        [--games 1000] [--seed 0] [--out DIR] [--agents auto|br|members] \\
        [--address ADDR] [--batch 256] [--threads N] [--device cpu|cuda|auto]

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
  and the SP / XP summary (`pbt.analysis.ScoreStats`: ``se`` over agents /
  unordered pairs of agents, both seat orders pooled; ``se_games`` over all games);
- ``xp_<method>.png``: the XP matrix (row = seat 0, diagonal = SP);
- ``actions_<method>_<agent>.png``: P(a_{t+1} | a_t) from the agent's SP
  games, full matrix and the Figure 5 quadrant (rows hints, columns
  discards/plays).

and prints the table (mean +/- one standard error, bomb-out and perfect-game
rates). Exit status 2 with a one-line message for bad input.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import json
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

if __package__ in (None, ""):  # run as a script: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

from agents.r2d2 import NetworkConfig, RecurrentQNet  # noqa: E402
from envs.factory import GAMES, EnvConfig, game_config_from_dict, game_name, make_vec_env  # noqa: E402
from pbt import analysis  # noqa: E402
from pbt.checkpoint import CheckpointError, latest_checkpoint, open_checkpoint  # noqa: E402
from pbt.config import ConfigError, from_dict, to_dict  # noqa: E402
from pbt.core import br_id, policy_name  # noqa: E402
from pbt.evaluation import MAX_SEED, PairResult, play_pairs  # noqa: E402
from pbt.preflight import InputError, check_writable_dir  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
AGENT_MODES = ("auto", "br", "members")
# Not part of the game: Other-Play renames colours during training only.
_NOT_VARIANT = ("other_play",)


class EvaluateError(Exception):
    """Bad input to the evaluation (the message is one line naming the path or argument)."""


@dataclass
class Agent:
    """One evaluated policy: a network loaded from a run's checkpoint."""

    label: str
    """Unique within its method: ``<run>/<policy>``, e.g. ``a/br``."""
    run: str
    checkpoint: Path
    policy_id: int
    """Policy id inside its run (members 0..n-1, BR n)."""
    role: str
    """'br' or 'member'."""
    net_cfg: NetworkConfig
    weights: dict[str, Any]
    """Online network state_dict."""


@dataclass
class Method:
    """Agents of one method and the game variant they share."""

    name: str
    env: EnvConfig
    """The game's env config (`envs.factory`: Hanabi or the signalling game)."""
    agents: list[Agent]


# --------------------------------------------------------------------------
# Loading.


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())


def _run_dir_of(ckpt: Path) -> Path:
    """The run directory of a checkpoint ``<run>/checkpoints/ckpt-*``, else the checkpoint's parent."""
    return ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent


def _variant(env: EnvConfig) -> dict[str, Any]:
    """The game and its settings by dotted config key ("game", "env.colors", "signal.rounds")."""
    game = game_name(env)
    section = GAMES[game][0]
    return {"game": game, **{f"{section}.{k}": v for k, v in to_dict(env).items()
                             if k not in _NOT_VARIANT}}


def load_run(path: str | Path, agents: str) -> tuple[Path, EnvConfig, list[Agent]]:
    """Open the checkpoint at `path` (checkpoint dir or run dir) and load its agents.

    Returns (checkpoint directory, env config, agents with ``label`` = policy
    name; the caller prefixes the run). Raises EvaluateError naming the path.
    """
    if agents not in AGENT_MODES:
        raise EvaluateError(f"--agents: expected one of {', '.join(AGENT_MODES)}, got {agents!r}")
    p = Path(path)
    if not p.exists():
        raise EvaluateError(f"{p}: no such file or directory")
    ckpt = latest_checkpoint(p)
    if ckpt is None:
        raise EvaluateError(f"{p}: no checkpoint found (expected a checkpoint directory holding "
                            f"manifest.json, or a run directory with checkpoints/ckpt-*)")
    try:
        reader = open_checkpoint(ckpt)
    except CheckpointError as err:
        raise EvaluateError(_one_line(err)) from None
    config = reader.config
    try:
        env = game_config_from_dict(config)
        pop = config["population"]
        n_members, train_br = int(pop["n_members"]), bool(pop["train_br"])
    except (ConfigError, KeyError, TypeError, ValueError) as err:
        raise EvaluateError(f"{ckpt}: the manifest's config is not a training run's config "
                            f"({type(err).__name__}: {_one_line(err)})") from None
    if agents == "br" and not train_br:
        raise EvaluateError(f"{ckpt}: --agents br, but this run trained no BR (population.train_br "
                            f"is false); use --agents members or auto")
    if agents == "br" or (agents == "auto" and train_br):
        ids = [br_id(n_members)]
    else:
        ids = list(range(n_members))
    probe = make_vec_env(env, 1, seed=0)
    dims = {"obs_dim": probe.obs_dim, "num_actions": probe.num_actions, "hand_size": probe.hand_size}
    probe.close()
    out = []
    for pid in ids:
        name = f"learner_{pid}"
        try:
            state = reader.load_state(name)
        except CheckpointError as err:
            raise EvaluateError(_one_line(err)) from None
        if not isinstance(state, dict) or "net" not in state or "net_meta" not in state:
            raise EvaluateError(f"{ckpt}: {name}.pt holds no 'net' / 'net_meta' entries "
                                f"(not a learner state)")
        meta = state["net_meta"]
        try:
            net_cfg = from_dict(NetworkConfig, dict(meta["net_cfg"]))
            shape = {k: int(meta[k]) for k in dims}
        except (ConfigError, KeyError, TypeError, ValueError) as err:
            raise EvaluateError(f"{ckpt}: {name}.pt net_meta is malformed ({_one_line(err)})") from None
        if shape != dims:
            raise EvaluateError(f"{ckpt}: {name}.pt network was built for {shape}, but the run's env "
                                f"variant gives {dims}")
        net = RecurrentQNet(dims["obs_dim"], dims["num_actions"], dims["hand_size"], net_cfg)
        try:
            net.load_state_dict(state["net"])
        except (RuntimeError, KeyError, TypeError) as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise EvaluateError(f"{ckpt}: {name}.pt weights do not fit its net_meta ({first})") from None
        role = "br" if (train_br and pid == br_id(n_members)) else "member"
        out.append(Agent(policy_name(pid, n_members), "", ckpt, pid, role, net_cfg,
                         {k: v.detach().clone() for k, v in net.state_dict().items()}))
    return ckpt, env, out


def weights_digest(state: Mapping[str, Any]) -> str:
    """sha256 of a state_dict: every tensor's name, dtype, shape and bytes, in sorted name order."""
    h = hashlib.sha256()
    for key in sorted(state):
        t = state[key].detach().cpu().contiguous()
        h.update(f"{key}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _unique(names: Sequence[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}-{seen[n]}")
    return out


def load_method(name: str, paths: Sequence[str | Path], agents: str) -> Method:
    """Load every run of one method; refuse different game variants, naming the field."""
    loaded = [load_run(p, agents) for p in paths]
    env0, path0 = loaded[0][1], paths[0]
    for (_, env, _), p in zip(loaded[1:], paths[1:], strict=True):
        a, b = _variant(env0), _variant(env)
        diff = [k for k in a if a.get(k) != b.get(k)]
        if diff:
            k = diff[0]  # "game" first: settings of two different games are not compared
            raise EvaluateError(f"method {name!r}: {path0} and {p} were trained on different game "
                                f"variants: {k} = {a[k]!r} vs {b[k]!r} (XP needs one variant)")
    seen: dict[Path, str | Path] = {}
    for (ckpt, _, _), p in zip(loaded, paths, strict=True):
        run_dir = _run_dir_of(ckpt).resolve()
        if run_dir in seen:
            # two checkpoints of one training run are not independently trained agents:
            # their "XP" would be (nearly) self-play
            raise EvaluateError(f"method {name!r}: {seen[run_dir]} and {p} are checkpoints of the "
                                f"same run ({run_dir}); XP needs independently trained runs")
        seen[run_dir] = p
    first: dict[str, tuple[str | Path, str]] = {}
    for (_, _, agents_), p in zip(loaded, paths, strict=True):
        for ag in agents_:
            # a copied run directory passes the same-run test above: compare the weights
            digest = weights_digest(ag.weights)
            if digest in first:
                q, label = first[digest]
                raise EvaluateError(f"method {name!r}: {q} ({label}) and {p} ({ag.label}) have "
                                    f"byte-identical network weights: a copy of one agent is not an "
                                    f"independent agent (their XP would be SP)")
            first[digest] = (p, ag.label)
    runs = _unique([_run_dir_of(ckpt).name or str(ckpt) for ckpt, _, _ in loaded])
    out: list[Agent] = []
    for run, (_, _, agents_) in zip(runs, loaded, strict=True):
        for ag in agents_:
            out.append(dataclasses.replace(ag, run=run, label=f"{run}/{ag.label}"))
    return Method(name, env0, out)


# --------------------------------------------------------------------------
# Playing.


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


def _play_remote(env: EnvConfig, net_cfg: NetworkConfig, weights: Mapping[int, Any],
                 pair: tuple[int, int], games: int, seed: int, batch: int,
                 net_cfgs: Mapping[int, NetworkConfig], device: str = "cpu") -> dict[tuple[int, int], PairResult]:
    """One pairing as a Ray task: `play_pairs` on that pair, one intra-op thread."""
    torch.set_num_threads(1)
    return play_pairs(env, net_cfg, weights, [pair], games, seed, batch=batch, net_cfgs=net_cfgs,
                      device=device)


def method_pairs(k: int) -> list[tuple[int, int]]:
    """SP of each of k agents, then every ordered pair of different agents."""
    return analysis.sp_pairs(range(k)) + analysis.xp_pairs(range(k))


def play_methods(methods: Sequence[Method], games: int, seed: int, batch: int, use_ray: bool,
                 on_games: Callable[[int], None] | None = None, device: str = "cpu"
                 ) -> dict[str, dict[tuple[int, int], PairResult]]:
    """Every method's pairings (agents indexed by position): in this process, or one Ray
    task per pairing when `use_ray` (Ray must be initialised; with `device` 'cuda' each task
    reserves one GPU). `on_games(n)` reports finished games. `device`: where the networks act."""
    out: dict[str, dict[tuple[int, int], PairResult]] = {}
    if not use_ray:
        for m in methods:
            weights = {i: a.weights for i, a in enumerate(m.agents)}
            cfgs = {i: a.net_cfg for i, a in enumerate(m.agents)}
            last = [0]

            def progress(done: int, total: int, last: list[int] = last) -> None:
                if on_games is not None:
                    on_games(done - last[0])
                last[0] = done

            out[m.name] = play_pairs(m.env, cfgs[0], weights, method_pairs(len(m.agents)), games, seed,
                                     batch=batch, progress=progress, net_cfgs=cfgs, device=device)
        return out
    import ray

    # a task sees a GPU only when it reserves one ('auto' plays on the CPU there otherwise)
    remote = ray.remote(num_cpus=1, num_gpus=1 if device == "cuda" else 0)(_play_remote)
    pending: dict[Any, str] = {}
    for m in methods:
        weights_ref = ray.put({i: a.weights for i, a in enumerate(m.agents)})
        cfgs = {i: a.net_cfg for i, a in enumerate(m.agents)}
        out[m.name] = {}
        for pair in method_pairs(len(m.agents)):
            ref = remote.remote(m.env, cfgs[0], weights_ref, pair, games, seed, batch, cfgs, device)
            pending[ref] = m.name
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            name = pending.pop(ref)
            out[name].update(ray.get(ref))
            if on_games is not None:
                on_games(games)
    return out


# --------------------------------------------------------------------------
# Outputs.


def _file_part(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_") or "x"


def method_report(m: Method, results: Mapping[tuple[int, int], PairResult], move_names: list[str],
                  out: Path) -> dict[str, Any]:
    """Write the method's figures under `out`; return its results.json entry."""
    k = len(m.agents)
    labels = [a.label for a in m.agents]
    summary = analysis.method_summary(results, list(range(k)))
    matrix = analysis.xp_matrix(results, list(range(k)))
    max_score = next(iter(results.values())).max_score
    (out / f"xp_{_file_part(m.name)}.png").write_bytes(analysis.xp_heatmap_png(
        matrix, labels, f"{m.name}: mean score, seat 0 (row) x seat 1 (column); diagonal = SP",
        vmax=max_score))
    num_moves = len(move_names) - 1  # the no-op is never an acting move
    agents_json = []
    for i, a in enumerate(m.agents):
        r = results[(i, i)]
        cond = analysis.conditional_action_matrix(r.moves, num_moves)
        (out / f"actions_{_file_part(m.name)}_{_file_part(a.label)}.png").write_bytes(
            analysis.action_matrix_png(cond, move_names[:num_moves],
                                       f"{m.name} {a.label}: P(a_t+1 | a_t) over {len(r.scores)} SP games"))
        agents_json.append({
            "index": i, "label": a.label, "run": a.run, "checkpoint": str(a.checkpoint),
            "policy_id": a.policy_id, "role": a.role, "net_cfg": to_dict(a.net_cfg),
            "sp": analysis.score_stats(results, [[(i, i)]]).to_dict(),  # type: ignore[union-attr]
            "action_matrix": analysis.json_matrix(cond),
            "action_counts": analysis.transition_counts(r.moves, num_moves).tolist(),
        })
    pairs_json = []
    for i, j in sorted(results):
        if i != j:
            pairs_json.append({"seats": [labels[i], labels[j]], "index": [i, j],
                               "same_run": m.agents[i].run == m.agents[j].run,
                               **analysis.score_stats(results, [[(i, j)]]).to_dict()})  # type: ignore[union-attr]
    return {
        "game": game_name(m.env), "env": to_dict(m.env), "max_score": max_score,
        "move_names": move_names[:num_moves],
        "agents": agents_json, "xp_pairs": pairs_json,
        "xp_matrix": analysis.json_matrix(matrix), "xp_matrix_labels": labels,
        "summary": {k_: (None if s is None else s.to_dict()) for k_, s in summary.items()},
    }


def write_outputs(methods: Sequence[Method], results: Mapping[str, Mapping[tuple[int, int], PairResult]],
                  out: Path, args_json: dict[str, Any]) -> tuple[list[dict[str, Any]], Path]:
    """Figures, table.csv and results.json under `out`; returns (table rows, results path)."""
    out.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {**args_json, "standard_errors": (
        "se: std(unit means, ddof=1)/sqrt(units), units = agents (SP) or unordered pairs of different "
        "agents, both seat orders pooled (XP); se_games: std(all games, ddof=1)/sqrt(games)"), "methods": {}}
    summaries = {}
    for m in methods:
        probe = make_vec_env(dataclasses.replace(m.env, other_play=False), 1, seed=0)
        names = probe.move_names()
        probe.close()
        entry = method_report(m, results[m.name], names, out)
        report["methods"][m.name] = entry
        summaries[m.name] = analysis.method_summary(results[m.name], list(range(len(m.agents))))
    rows = analysis.table_rows(summaries)
    with (out / "table.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    path = out / "results.json"
    path.write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
    return rows, path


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
    args = p.parse_args(argv)
    for spec in args.method:
        if len(spec) < 2:
            p.error(f"--method {spec[0]}: give the method's name then at least one checkpoint path")
    names = [spec[0] for spec in args.method]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        p.error(f"--method: name {dup[0]!r} given more than once")
    if args.games < 1:
        p.error(f"--games: must be >= 1, got {args.games}")
    if not 0 <= args.seed <= MAX_SEED:
        p.error(f"--seed: must be in [0, {MAX_SEED}], got {args.seed}")
    if args.batch < 1:
        p.error(f"--batch: must be >= 1, got {args.batch}")
    if args.threads < 0:
        p.error(f"--threads: must be >= 0, got {args.threads}")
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
    for m in methods:
        print_fn(f"{m.name}: {len(m.agents)} agents ({', '.join(a.label for a in m.agents)}), "
                 f"{len(method_pairs(len(m.agents)))} pairings x {args.games} games")
    bar = ProgressBar(k_total)
    t0 = time.monotonic()
    try:
        results = play_methods(methods, args.games, args.seed, args.batch, use_ray, bar.add,
                               device=args.device)
    finally:
        bar.done()
        if started:
            import ray

            ray.shutdown()
    wall = time.monotonic() - t0
    args_json = {"games": args.games, "seed": args.seed, "agents": args.agents, "batch": args.batch,
                 "device": args.device,
                 "ray": bool(use_ray), "wall_s": wall,
                 "methods_given": {spec[0]: list(spec[1:]) for spec in args.method}}
    out = Path(args.out)
    rows, path = write_outputs(methods, results, out, args_json)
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
    print_fn(f"wrote {out / 'table.csv'}, {path} and figures in {out} ({wall:.1f}s of games)")
    return {"rows": rows, "results": path}


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        run(args)
    except (EvaluateError, CheckpointError, ConfigError, InputError) as err:
        print(f"evaluate.py: error: {_one_line(err)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
