"""The serial runner's replay insert: one `add` per episode (the old path) against one
`add_many` per buffer and rollout group (one sum-tree update; bit-identical, see
tests/test_replay_add_many.py), on a config's real rollout episodes.

It builds the config's serial run (`pbt.runner.SerialRunner`), plays `--rounds` rollout calls
of every worker with the fresh policies, and then inserts the same routed groups into fresh
copies of the run's buffers both ways, interleaved `--reps` times. Process CPU per episode.

    OMP_NUM_THREADS=1 python benchmarks/bench_replay_add.py --config configs/zsc/trajedi.yaml

The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pbt.base.config import load_config  # noqa: E402
from pbt.base.core import route  # noqa: E402
from pbt.pool_config import PoolConfig  # noqa: E402
from pbt.runner import SerialRunner  # noqa: E402
from replay import PrioritizedEpisodeReplay  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--rounds", type=int, default=4, help="rollout calls of every worker")
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args(argv)
    cfg = load_config(PoolConfig, args.config,
                      overrides=["runtime=serial", "checkpoint.every_s=0", *args.overrides])
    with tempfile.TemporaryDirectory() as tmp:
        runner = SerialRunner(cfg, tmp)
        groups = []  # (policy, kind, episodes) in the runner's order
        for _ in range(args.rounds):
            for w in runner.workers:
                w.set_snapshots(runner.store.newer_than(w.versions))
                episodes, _ = w.run(cfg.rollout.steps_per_call)
                for (p, k), group in route(episodes).items():
                    groups.append((p, k, group))
        runner.release()
    n = sum(len(g) for _, _, g in groups)

    def fresh() -> dict:
        return {(p, k): PrioritizedEpisodeReplay(cfg.replay, seed=0, kind=k, owner=p)
                for p, k, _ in groups}

    def one_by_one() -> None:
        bufs = fresh()
        for p, k, group in groups:
            for ep in group:
                bufs[(p, k)].add(ep, copy=False)

    def batched() -> None:
        bufs = fresh()
        for p, k, group in groups:
            bufs[(p, k)].add_many(group, copy=False)

    cpu: dict[str, list[float]] = {"one_by_one": [], "add_many": []}
    for fn in (one_by_one, batched):
        fn()  # warm-up
    for _ in range(args.reps):
        for name, fn in (("one_by_one", one_by_one), ("add_many", batched)):
            c0 = time.process_time()
            fn()
            cpu[name].append(time.process_time() - c0)
    res: dict = {"config": args.config, "episodes": n, "groups": len(groups)}
    for name, v in cpu.items():
        res[f"{name}_us_per_episode"] = round(1e6 * float(np.median(v)) / n, 2)
    res["speedup"] = round(res["one_by_one_us_per_episode"] / res["add_many_us_per_episode"], 3)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
