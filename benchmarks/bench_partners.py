"""Time `launch/evaluate.py --partner` on one core, and score HLE's SimpleAgent with itself.

Usage (BENCHMARKS.md's partner line, RESULTS.md's reference point)::

    python benchmarks/bench_partners.py                    # 1000 games, full Hanabi
    python benchmarks/bench_partners.py --games 200 --keep runs/bench_partner

1. Writes a run directory (`--keep`, else a temporary one) holding one untrained agent of
   configs/study's network size (FF 128 -> LSTM 128, one layer) on full Hanabi (5 x 5, the
   default `env` section); the weights do not change the cost of a move, only how long games
   last, which is printed next to each time.
2. Runs ``launch/evaluate.py --method bench RUN --games N --partner hle-simple --threads 1``
   as a subprocess pinned to one core (``taskset -c 0`` where it exists, OMP/MKL threads 1):
   the command's whole wall time (start-up, SP games, partner games in both seat orders,
   the partner's own self-play, figures) and results.json's ``wall_s`` (the games).
3. In this process, one thread: `pbt.partners.play_with_partner` for each HLE partner, as
   milliseconds per move, and what 2 x N games of 80 moves would take at that rate (a long
   full game: 40 draws plus hints), since an untrained agent's games are short.
4. A SimpleAgent pair, and a RandomAgent pair, on the same decks (`play_partner_pair`), on
   full Hanabi and on configs/study's small variant: mean score, SE over games, bomb-out
   rate, moves per game.

Prints a table, then as the last line a JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import yaml  # noqa: E402

from envs.hanabi import HanabiConfig  # noqa: E402
from pbt.base.config import load_config, to_dict  # noqa: E402
from pbt.builder import env_dims, make_learner  # noqa: E402
from pbt.checkpoint import CheckpointWriter  # noqa: E402
from pbt.partners import play_partner_pair, play_with_partner  # noqa: E402
from pbt.pool_config import PoolConfig  # noqa: E402
from pbt.report import load_run  # noqa: E402
from pbt.schedule import Coordinator  # noqa: E402
from pbt.snapshots import SnapshotStore  # noqa: E402

SMALL = HanabiConfig(colors=2, ranks=3, hand_size=3, max_information_tokens=4, max_life_tokens=2,
                     hide_last_action=True)   # configs/study's variant
RUN_CONFIG: dict[str, Any] = {
    "name": "bench_partner", "runtime": "serial",
    "network": {"ff_hidden": 128, "ff_layers": 1, "lstm_hidden": 128, "lstm_layers": 1},
    "population": {"n_members": 1, "train_br": False},
    "replay": {"capacity": 64}, "learner": {"batch_size": 4}, "xp_batch_size": 4,
    "flow": {"warmup_episodes": 16},
}


def write_agent_run(root: Path, seed: int) -> Path:
    """A run directory with one untrained 128-unit learner, laid out as the runner writes it."""
    cfg = load_config(PoolConfig, {**RUN_CONFIG, "seed": seed})
    root.mkdir(parents=True)
    (root / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    dims = env_dims(cfg)
    store = SnapshotStore()
    coord = Coordinator(cfg.population, cfg.flow, cfg.learner.batch_size, cfg.xp_batch_size)
    with CheckpointWriter(root / "checkpoints").begin("000000000000") as stage:
        stage.save_state("coordinator", coord.state_dict())
        for pid in cfg.population.policy_ids:
            learner = make_learner(cfg, pid, dims)
            store.put(learner.snapshot())
            stage.save_state(f"learner_{pid}", learner.state_dict())
        stage.save_state("store", store.state_dict())
        stage.commit(config=to_dict(cfg), meta={"env_steps": 0, "final": True})
    return root


def time_cli(run: Path, games: int, out: Path) -> dict[str, Any]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    env.pop("RAY_ADDRESS", None)
    cmd = [sys.executable, str(REPO / "launch" / "evaluate.py"), "--method", "bench", str(run),
           "--games", str(games), "--partner", "hle-simple", "--threads", "1", "--out", str(out)]
    if shutil.which("taskset"):
        cmd = ["taskset", "-c", "0"] + cmd
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"evaluate.py failed ({proc.returncode}): {proc.stderr.strip()[-400:]}")
    report = json.loads((out / "results.json").read_text())
    entry = report["methods"]["bench"]["partners"]["hle-simple"]
    return {"command": " ".join(cmd), "wall_s": wall, "games_wall_s": report["wall_s"],
            "partner_games": 2 * games, "sp_games": games,
            "partner_mean_length": entry["agents"][0]["mean_length"],
            "partner_score": entry["summary"]["mean"]}


def time_library(run: Path, games: int) -> list[dict[str, Any]]:
    torch.set_num_threads(1)
    _, env, agents = load_run(run, "auto")
    out = []
    for partner in ("hle-simple", "hle-random"):
        t0 = time.perf_counter()
        res = play_with_partner(env, {0: agents[0].net_cfg}, {0: agents[0].weights}, partner, games, seed=0)
        wall = time.perf_counter() - t0
        moves = int(sum(r.lengths.sum() for r in res.values()))
        ms = 1000 * wall / moves
        out.append({"partner": partner, "games": 2 * games, "wall_s": wall, "moves": moves,
                    "ms_per_move": ms, "mean_length": moves / (2 * games),
                    "projected_s_at_80_moves": 2 * games * 80 * ms / 1000})
    return out


def reference_pairs(games: int) -> list[dict[str, Any]]:
    out = []
    for name, cfg in (("full", HanabiConfig()), ("small", SMALL)):
        for partner in ("hle-simple", "hle-random"):
            r = play_partner_pair(cfg, (partner, partner), games, seed=0)
            out.append({"variant": name, "pair": f"{partner} x {partner}", "games": games,
                        "mean": r.mean, "se_games": r.sem, "bomb_rate": r.bomb_rate,
                        "mean_length": float(r.lengths.mean()), "max_score": r.max_score})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--games", type=int, default=1000, help="games per seat order (default 1000)")
    p.add_argument("--keep", default=None, help="write the run and outputs here instead of a temp dir")
    p.add_argument("--seed", type=int, default=0, help="the agent's initialisation seed")
    args = p.parse_args()
    tmp = None if args.keep else tempfile.mkdtemp(prefix="bench_partners_")
    root = Path(args.keep or tmp)  # type: ignore[arg-type]
    try:
        run = write_agent_run(root / "run", args.seed)
        cli = time_cli(run, args.games, root / "eval")
        lib = time_library(run, args.games)
        ref = reference_pairs(args.games)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    print(f"evaluate.py --partner hle-simple, {args.games} games (x2 seat orders) + {args.games} SP, "
          f"one core: {cli['wall_s']:.1f} s wall ({cli['games_wall_s']:.1f} s of games), "
          f"partner games {cli['partner_mean_length']:.1f} moves on average")
    for r in lib:
        print(f"  play_with_partner {r['partner']:10s} {r['games']} games: {r['wall_s']:6.1f} s, "
              f"{r['ms_per_move']:.3f} ms/move, {r['mean_length']:.1f} moves/game; at 80 moves/game "
              f"{r['projected_s_at_80_moves']:.0f} s")
    for r in ref:
        print(f"  {r['variant']:5s} {r['pair']:24s} {r['mean']:.3f} +/- {r['se_games']:.3f} of "
              f"{r['max_score']}, bomb {100 * r['bomb_rate']:.1f}%, {r['mean_length']:.1f} moves")
    print(json.dumps({"games": args.games, "cli": cli, "library": lib, "reference": ref,
                      "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
                      "np": np.__version__}))


if __name__ == "__main__":
    main()
