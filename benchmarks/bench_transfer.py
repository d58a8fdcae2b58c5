"""What it costs to move a rollout call's episodes into replay, next to what playing them costs.

    python benchmarks/bench_transfer.py [--config configs/smoke.yaml] [--games 128] [--steps 100]

One `RolloutWorker` (no Ray) plays `--steps` steps of `--games` games; then its finished episodes
go to their buffers the two ways the code has had:

- per episode: pickle + unpickle the list of `Episode`s per buffer (what Ray serialisation does),
  then `PrioritizedEpisodeReplay.add` of each with its own copy;
- packed: one `EpisodeBatch` per buffer, pickled + unpickled, then `add_batch` (one copy, one
  sum-tree update).

Also: the rollout throughput of two stand-alone workers in two processes against one alone (the
cores' own scaling, the ceiling for `bench_system.py`'s ratio). Prints a table; the last line is
a JSON object.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import pickle
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _setup(config: Path, games: int, worker_id: int = 0):
    import torch

    from pbt.base.config import load_config
    from pbt.builder import env_dims, make_buffers, make_learner, make_worker
    from pbt.pool_config import PoolConfig
    from pbt.schedule import Coordinator

    torch.set_num_threads(1)
    cfg = load_config(PoolConfig, config, overrides=[f"rollout.games_per_worker={games}"])
    dims = env_dims(cfg)
    snaps = [make_learner(cfg, p, dims).snapshot() for p in cfg.population.policy_ids]
    worker = make_worker(cfg, worker_id)
    worker.set_matches(Coordinator(cfg.population, cfg.flow, 1, 1).matches())
    worker.set_snapshots(snaps)
    worker.run(20)  # warm up
    return cfg, worker, lambda: {p: make_buffers(cfg, p) for p in cfg.population.policy_ids}


def _steps_per_s(config: Path, games: int, steps: int, seconds: float, worker_id: int, out) -> None:
    _, worker, _ = _setup(config, games, worker_id)
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        n += worker.run(steps)[1].env_steps
    out.put(n / (time.perf_counter() - t0))


def scaling(config: Path, games: int, steps: int, seconds: float) -> tuple[float, float]:
    ctx = mp.get_context("spawn")
    results = []
    for k in (1, 2):
        q = ctx.Queue()
        procs = [ctx.Process(target=_steps_per_s, args=(config, games, steps, seconds, w, q)) for w in range(k)]
        for p in procs:
            p.start()
        rates = [q.get() for _ in procs]
        for p in procs:
            p.join()
        results.append(sum(rates))
    return results[0], results[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "smoke.yaml")
    p.add_argument("--games", type=int, default=128)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--seconds", type=float, default=15.0, help="per scaling measurement")
    args = p.parse_args()

    from pbt.base.core import EpisodeBatch, destinations

    _, worker, fresh = _setup(args.config, args.games)
    t0 = time.perf_counter()
    episodes, stats = worker.run(args.steps)
    acting = time.perf_counter() - t0
    by_dest: dict = {}
    for ep in episodes:
        for d in destinations(ep.policy_ids, ep.kind):
            by_dest.setdefault(d, []).append(ep)

    t0 = time.perf_counter()
    lists = {d: pickle.loads(pickle.dumps(v, protocol=5)) for d, v in by_dest.items()}
    t_pickle_list = time.perf_counter() - t0
    bufs = fresh()
    t0 = time.perf_counter()
    for (pid, _), eps in lists.items():
        for ep in eps:
            bufs[pid].buffer(ep.kind).add(ep, copy=True)
    t_add_each = time.perf_counter() - t0

    t0 = time.perf_counter()
    packed = {d: pickle.loads(pickle.dumps(EpisodeBatch.pack(v), protocol=5)) for d, v in by_dest.items()}
    t_pickle_packed = time.perf_counter() - t0
    bufs = fresh()
    t0 = time.perf_counter()
    for (pid, _), batch in packed.items():
        bufs[pid].add_batch(batch)
    t_add_batch = time.perf_counter() - t0

    one, two = scaling(args.config, args.games, args.steps, args.seconds)
    pct = {k: 100 * v / acting for k, v in {
        "pickle_list": t_pickle_list, "add_each": t_add_each,
        "pickle_packed": t_pickle_packed, "add_batch": t_add_batch}.items()}
    print(f"one call: {stats.env_steps} moves, {len(episodes)} episodes, acting {acting:.3f} s "
          f"({stats.env_steps / acting:,.0f} steps/s)")
    print(f"{'step':<40}{'% of acting time':>18}")
    print(f"{'pickle+unpickle, list of Episodes':<40}{pct['pickle_list']:>18.1f}")
    print(f"{'add, one episode at a time (copy each)':<40}{pct['add_each']:>18.1f}")
    print(f"{'pickle+unpickle, packed EpisodeBatch':<40}{pct['pickle_packed']:>18.1f}")
    print(f"{'add_batch (one copy, one tree update)':<40}{pct['add_batch']:>18.1f}")
    print(f"stand-alone workers: 1 process {one:,.0f} steps/s, 2 processes {two:,.0f} ({two / one:.2f}x)")
    print(json.dumps({"episodes": len(episodes), "acting_s": round(acting, 4),
                      **{f"{k}_pct": round(v, 2) for k, v in pct.items()},
                      "standalone_1": round(one, 1), "standalone_2": round(two, 1),
                      "standalone_ratio": round(two / one, 3)}))


if __name__ == "__main__":
    main()
