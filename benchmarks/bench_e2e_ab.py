"""Old tree vs this tree end to end: learner updates per process-CPU second of a serial run.

Runs `launch/hanabi_pool.py` of each tree on the same config and seed with a CPU budget
(`budget.max_cpu_s`, the serial runner's own process-CPU clock), one torch thread, one after
the other, `--repeats` times alternating which tree goes first, and reads the update counts
of the final checkpoint. Acting, replay inserts and the samples-per-insert bound share that
CPU, so this is the figure a study's budget buys. The final evaluation runs after the budget
is spent and is timed separately (wall and process CPU of the whole run minus the budget).

    python benchmarks/bench_e2e_ab.py --config configs/zsc/trajedi.yaml --old /tmp/old_tree \\
        --cpu-s 60

The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def run(root: Path, config: str, cpu_s: float, overrides: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "launch.hanabi_pool", "--config", config, "--logdir", tmp,
               "--set", "runtime=serial", "--set", "budget.max_wall_s=0",
               "--set", f"budget.max_cpu_s={cpu_s}", "--set", "checkpoint.every_s=0",
               *[a for o in overrides for a in ("--set", o)]]
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONPATH=str(root))
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        out = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, check=True).stdout
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    last = [ln for ln in out.splitlines() if "updates member0" in ln][-1]
    ups = {k: int(v) for k, v in re.findall(r"(member\d+|br) (\d+)", last.split("|")[1])}
    steps = int(re.search(r"steps ([\d,]+)/", last).group(1).replace(",", ""))  # type: ignore[union-attr]
    return {"updates": sum(ups.values()), "by_policy": ups, "env_steps": steps,
            "process_cpu_s": cpu, "wall_s": wall}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True, help="relative: each tree's own copy")
    ap.add_argument("--old", required=True)
    ap.add_argument("--new", default=str(HERE.parent))
    ap.add_argument("--cpu-s", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args(argv)
    trees = {"old": Path(args.old).resolve(), "new": Path(args.new).resolve()}
    res: dict = {"config": args.config, "cpu_budget_s": args.cpu_s, "runs": []}
    for i in range(args.repeats):
        for t in (["old", "new"] if i % 2 == 0 else ["new", "old"]):
            r = run(trees[t], args.config, args.cpu_s, args.overrides)
            r["tree"] = t
            print(json.dumps(r), file=sys.stderr, flush=True)
            res["runs"].append(r)
    for t in trees:
        runs = [r for r in res["runs"] if r["tree"] == t]
        res[f"{t}_updates_per_budget_cpu_s"] = sum(r["updates"] for r in runs) / (args.cpu_s * len(runs))
        res[f"{t}_env_steps_per_budget_cpu_s"] = sum(r["env_steps"] for r in runs) / (args.cpu_s * len(runs))
        # what the run spent past its budget: setup, the final checkpoint and evaluation
        res[f"{t}_cpu_past_budget_s"] = sum(r["process_cpu_s"] - args.cpu_s for r in runs) / len(runs)
    res["updates_ratio"] = res["new_updates_per_budget_cpu_s"] / res["old_updates_per_budget_cpu_s"]
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
