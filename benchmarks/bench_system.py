"""Whole-system rollout throughput with 1 and with 2 rollout workers on a two-node local Ray cluster.

    python benchmarks/bench_system.py [--seconds 40] [--config configs/smoke.yaml] [--set key=value ...]

Fair comparison on a 2-core machine: learners are throttled out of the measurement (a
samples-per-insert bound of 1e-9 lets no learner update, so they use no CPU), so the
two rollout workers are not competing with learning for the cores; everything else is the real
system: rollout actors acting with the networks, episodes pushed into the replay actors, the
snapshot store, the driver's coordinator loop. Each node of the cluster gets 1 CPU, so with 2
workers SPREAD places one worker per node. Steps/s counts moves inserted into replay, measured
after a warm-up period (actor start-up excluded).

Prints a table, then as the last line a JSON object
{"steps_per_s_1_worker": x, "steps_per_s_2_workers": y, "ratio": y/x, ...}.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import ray
from ray.cluster_utils import Cluster

from pbt.base.config import load_config
from pbt.pool_config import PoolConfig
from pbt.ray_runtime import RayRunner

ROOT = Path(__file__).resolve().parent.parent


def measure(cfg_path: Path, workers: int, seconds: float, warmup_s: float, overrides: list[str]) -> dict:
    cfg = load_config(PoolConfig, cfg_path, overrides=[
        f"rollout.num_workers={workers}", "runtime=ray", "eval.every_env_steps=0",
        "flow.max_samples_per_insert=1e-9", "flow.min_samples_per_insert=0", "replay.capacity=20000", "checkpoint.every_s=0",
        "budget.total_env_steps=1000000000000", f"budget.max_wall_s={warmup_s + seconds + 5}",
        "logging.progress_every_s=1000", "ray.worker_num_cpus=1", "ray.learner_num_cpus=0",
        *overrides])
    marks: list[tuple[float, int]] = []

    def tick(runner: RayRunner) -> None:
        marks.append((time.monotonic(), runner.coord.env_steps))
        if marks[-1][0] - marks[0][0] > warmup_s + seconds:
            runner.cfg.budget.total_env_steps = runner.coord.env_steps  # stop now

    with tempfile.TemporaryDirectory() as tmp:
        runner = RayRunner(cfg, Path(tmp) / "run", log=lambda s: None)
        runner.on_tick.append(tick)
        # skip the end-of-run evaluation and checkpoint: not part of the measurement
        runner.finish = lambda: (runner._drain(), runner.shutdown())  # type: ignore[method-assign]
        runner.run()
    t0 = marks[0][0] + warmup_s
    start = next(m for m in marks if m[0] >= t0)
    end = marks[-1]
    return {"workers": workers, "steps": end[1] - start[1], "seconds": end[0] - start[0],
            "steps_per_s": (end[1] - start[1]) / (end[0] - start[0])}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=40.0, help="measured seconds per setting")
    p.add_argument("--warmup", type=float, default=15.0, help="seconds excluded at the start")
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "smoke.yaml")
    p.add_argument("--set", dest="overrides", action="append", default=[])
    args = p.parse_args()
    # 400 steps x 128 games per call: long enough to amortise the per-call overhead (the
    # snapshot query, task submission, stats); 100 gave a ratio of 1.63 instead of 1.72
    overrides = ["rollout.games_per_worker=128", "rollout.steps_per_call=400", *args.overrides]
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    ray.init(address=cluster.address)
    try:
        results = [measure(args.config, w, args.seconds, args.warmup, overrides) for w in (1, 2)]
    finally:
        ray.shutdown()
        cluster.shutdown()
    print(f"{'workers':>8} {'steps':>10} {'seconds':>8} {'steps/s':>10}")
    for r in results:
        print(f"{r['workers']:>8} {r['steps']:>10} {r['seconds']:>8.1f} {r['steps_per_s']:>10.0f}")
    one, two = results[0]["steps_per_s"], results[1]["steps_per_s"]
    print(json.dumps({"steps_per_s_1_worker": round(one, 1), "steps_per_s_2_workers": round(two, 1),
                      "ratio": round(two / one, 3), "config": str(args.config), "overrides": overrides,
                      "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine()}))


if __name__ == "__main__":
    main()
