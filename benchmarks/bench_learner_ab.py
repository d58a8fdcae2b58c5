"""Old tree vs this tree: the same config's real learner updates, side by side, interleaved.

Starts `benchmarks/learner_serve.py --serve` twice, once on an old checkout (`--old`, made
with ``git worktree add /tmp/old_tree HEAD``; copy the built C extension
envs/_hanabi_c.abi3.so into it) and once on this tree, each pinned to one torch thread. Both
build the config's run (same seed, so the same games and batches), then the driver asks them
in turn for `--chunk` updates of each role, alternating which tree goes first, for `--rounds`
rounds: load changes on a shared machine hit both trees alike. Process CPU time per update
is the figure to read on a busy machine; wall time is printed too.

    python benchmarks/bench_learner_ab.py --config configs/zsc/trajedi.yaml --old /tmp/old_tree

The last line is one JSON object: per role, old and new ms (wall and CPU) per update and
the speed-up old / new.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def start(root: Path, config: str, overrides: list[str]) -> tuple[subprocess.Popen, list[str]]:
    cmd = [sys.executable, str(HERE / "learner_serve.py"), "--serve", "--root", str(root),
           "--config", config, *[a for o in overrides for a in ("--set", o)]]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, cwd=root, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True, env=env)
    assert proc.stdout is not None
    while True:  # the runner's own log lines come first
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"{root}: the server exited before it was ready")
        if line.startswith('{"ready"'):
            ready = json.loads(line)
            print(f"{root}: ready, learner {ready['learner']}", file=sys.stderr)
            return proc, ready["ready"]


def ask(proc: subprocess.Popen, role: str, n: int) -> dict:
    assert proc.stdin is not None and proc.stdout is not None
    proc.stdin.write(f"{role} {n}\n")
    proc.stdin.flush()
    while True:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError("a server exited")
        if line.startswith('{"role"'):
            return json.loads(line)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True,
                    help="config path; a relative path names each tree's own copy")
    ap.add_argument("--old", required=True, help="root of the old checkout")
    ap.add_argument("--new", default=str(HERE.parent), help="root of the new tree (default: this one)")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--chunk", type=int, default=5, help="updates per request")
    args = ap.parse_args(argv)
    config = args.config  # relative paths resolve in each tree (its own copy of the config)
    trees = {"old": Path(args.old).resolve(), "new": Path(args.new).resolve()}
    procs, roles = {}, None
    for name, root in trees.items():
        procs[name], got = start(root, config, args.overrides)
        roles = got if roles is None else [r for r in roles if r in got]
    assert roles is not None
    tot = {(t, r): [0.0, 0.0, 0] for t in trees for r in roles}
    try:
        for i in range(args.rounds):
            order = ["old", "new"] if i % 2 == 0 else ["new", "old"]
            for role in roles:
                for t in order:
                    rep = ask(procs[t], role, args.chunk)
                    acc = tot[(t, role)]
                    acc[0] += rep["wall_s"]
                    acc[1] += rep["cpu_s"]
                    acc[2] += rep["n"]
    finally:
        for p in procs.values():
            if p.stdin is not None:
                p.stdin.write("quit\n")
                p.stdin.close()
            p.wait(timeout=60)
    res: dict = {"config": args.config, "updates_each": args.rounds * args.chunk}
    for role in roles:
        for t in trees:
            w, c, n = tot[(t, role)]
            res[f"{role}_{t}_ms"] = round(1e3 * w / n, 3)
            res[f"{role}_{t}_cpu_ms"] = round(1e3 * c / n, 3)
        res[f"{role}_speedup_cpu"] = round(res[f"{role}_old_cpu_ms"] / res[f"{role}_new_cpu_ms"], 3)
        res[f"{role}_speedup_wall"] = round(res[f"{role}_old_ms"] / res[f"{role}_new_ms"], 3)
    for k, v in res.items():
        print(f"{k:28s} {v}", file=sys.stderr)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
