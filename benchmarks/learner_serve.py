"""Real learner updates of a config's learners, timed in this process (used by
`bench_learner.py --config` and by `bench_learner_ab.py`, which runs this file in an old
checkout and the current tree side by side).

It builds a serial run's components (`pbt.runner.SerialRunner`: workers, replay buffers,
learners, snapshot store), plays rollouts with the freshly initialised policies until every
buffer holds `--fill` batches of episodes (real episodes of the config's game, real replay
sampling and collation), and then times, per learner role:

- member: member 0 with the config's TrajeDi term (or its monitor), SP + XP batch;
- br: the best response (if the config trains one), XP batch of every member;
- independent: member 0's network and batches with the TrajeDi term off, SP batch only.

One "update" is what `PolicyTrainer.train(1)` does: sample the batches, `learner.update`,
write the priorities back. Only stdlib, numpy, torch and the public APIs of pbt/ and agents/
are used, so the file also runs against an older tree (`--root`).

Serve mode (`--serve`): reads commands "ROLE N" from stdin and answers each with one JSON
line {"role", "n", "wall_s", "cpu_s"}; "quit" ends it. Without --serve: times `--reps`
updates of each role round-robin and prints one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable


def build(root: Path, config: str, overrides: list[str], fill: int, logdir: str
          ) -> dict[str, Callable[[], None]]:
    """Set up the run of `config` from the tree at `root`; return one callable per role that
    performs one full update of that role's learner."""
    sys.path.insert(0, str(root))
    import torch

    from agents.learner import R2D2Learner, TrajediConfig
    from pbt.base.config import load_config
    from pbt.base.core import route
    from pbt.pool_config import PoolConfig
    from pbt.runner import SerialRunner

    cfg = load_config(PoolConfig, config, overrides=["runtime=serial", "checkpoint.every_s=0",
                                                     *overrides])
    runner = SerialRunner(cfg, logdir)
    torch.set_num_threads(1)
    n = cfg.population.n_members
    need = max(cfg.learner.batch_size, cfg.xp_batch_size) * fill
    while True:
        for w in runner.workers:
            w.set_snapshots(runner.store.newer_than(w.versions))
            episodes, _ = w.run(cfg.rollout.steps_per_call)
            for (p, _k), group in route(episodes).items():
                runner.buffers[p].add(group)
        sizes = [len(b.sp) for b in runner.buffers.values()]
        sizes += [len(b.xp) for b in runner.buffers.values() if b.xp is not None]
        if min(sizes) >= need:
            break
    roles: dict[str, Callable[[], None]] = {}
    roles["member"] = lambda: runner.trainers[0].train(1)
    if runner.br is not None:
        br = runner.br
        roles["br"] = lambda: runner.trainers[br].train(1)
    # the independent learner: member 0's buffers, no TrajeDi term, SP batch only
    ind_cfg = dataclasses.replace(cfg.learner, trajedi=TrajediConfig())
    m0 = runner.learners[0]
    ind = R2D2Learner(0, n, m0.net.obs_dim, m0.net.num_actions, m0.net.hand_size, cfg.network, ind_cfg)
    buf = runner.buffers[0].sp

    def independent() -> None:
        sp = buf.sample(cfg.learner.batch_size)
        out = ind.update(sp, None, [])
        buf.update_priorities(sp.indices, out["sp_priorities"], sp.generations)

    roles["independent"] = independent
    return roles


def timed(fn: Callable[[], None], n: int) -> tuple[float, float]:
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(n):
        fn()
    return time.perf_counter() - t0, time.process_time() - c0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--root", default=str(Path(__file__).resolve().parent.parent),
                    help="the tree whose code runs (default: this file's)")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--fill", type=int, default=4, help="batches of episodes per buffer first")
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--serve", action="store_true")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        roles = build(Path(args.root), args.config, args.overrides, args.fill, tmp)
        for fn in roles.values():
            timed(fn, args.warmup)
        if args.serve:
            import agents.learner
            print(json.dumps({"ready": sorted(roles), "learner": agents.learner.__file__}), flush=True)
            for line in sys.stdin:
                parts = line.split()
                if not parts or parts[0] == "quit":
                    break
                role, k = parts[0], int(parts[1])
                wall, cpu = timed(roles[role], k)
                print(json.dumps({"role": role, "n": k, "wall_s": wall, "cpu_s": cpu}), flush=True)
            return 0
        res: dict[str, Any] = {"config": args.config}
        acc = {r: [0.0, 0.0] for r in roles}
        for _ in range(args.reps):
            for r, fn in roles.items():
                w, c = timed(fn, 1)
                acc[r][0] += w
                acc[r][1] += c
        for r, (w, c) in acc.items():
            res[f"{r}_ms"] = 1e3 * w / args.reps
            res[f"{r}_cpu_ms"] = 1e3 * c / args.reps
        res["reps"] = args.reps
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
