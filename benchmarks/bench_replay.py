"""Replay throughput on Hanabi-shaped episodes: add, sample (find + collate), update, save/load,
and the bytes the buffer holds per episode.

Episodes have the full-game shapes (D = 658 binary obs, A = 21 moves incl. the
no-op, H = 5, C = 5) and lengths uniform in [50, 90] (about 70 moves). Prints
one line per measurement; the last line is a JSON object of all of them. The
buffer stores obs bit-packed (ceil(D / 8) = 83 bytes per seat and step); the
memory line also gives what they would take unpacked (D bytes).

    python benchmarks/bench_replay.py [--capacity 2048] [--batch 64 128] [--reps 20]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from pbt.base.core import Episode
from replay import PrioritizedEpisodeReplay, ReplayConfig, collate

D, A, H, C = 658, 21, 5, 5


def hanabi_like(rng: np.random.Generator, T: int) -> Episode:
    """Random arrays with the real shapes and dtypes (contents are irrelevant for timing)."""
    acting = (np.arange(T) % 2).astype(np.int8)
    legal = rng.random((T, 2, A)) < 0.5
    legal[np.arange(T), 1 - acting, :] = False
    legal[np.arange(T), 1 - acting, A - 1] = True
    return Episode(
        obs=rng.integers(0, 2, (T, 2, D), dtype=np.uint8), legal=legal,
        action=rng.integers(0, A, (T, 2)).astype(np.int16), acting=acting,
        reward=np.zeros(T, np.float32), aux=rng.integers(0, 3, (T, 2, H)).astype(np.int8),
        aux_mask=np.ones((T, 2, H), bool), logp_mu=np.full(T, -1.0, np.float32),
        colour_perm=np.tile(np.arange(C, dtype=np.int8), (2, 1)), policy_ids=(0, 0),
        policy_versions=(0, 0), score=0, kind="sp")


def traced_bytes_per_episode(pool: list[Episode]) -> float:
    """Heap growth (numpy arrays and Python objects, via tracemalloc) per episode held by a
    fresh buffer filled with `pool`: what the array byte count leaves out, measured."""
    tracemalloc.start()
    try:
        buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=len(pool)), seed=0)
        empty = tracemalloc.get_traced_memory()[0]
        for ep in pool:
            buf.add(ep)
        full = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    return (full - empty) / len(pool)


def best_of(fn, reps: int) -> float:
    """Minimum wall time of `reps` calls (least disturbed by other load), seconds."""
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--capacity", type=int, default=2048)
    ap.add_argument("--batch", type=int, nargs="+", default=[64, 128])
    ap.add_argument("--reps", type=int, default=20)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    pool = [hanabi_like(rng, int(rng.integers(50, 91))) for _ in range(256)]
    buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=args.capacity), seed=0, kind="sp", owner=0)
    results: dict[str, float] = {}

    t0 = time.perf_counter()
    for i in range(args.capacity):
        buf.add(pool[i % len(pool)])
    dt = time.perf_counter() - t0
    results["add_us_per_episode"] = dt / args.capacity * 1e6
    print(f"add: {results['add_us_per_episode']:.1f} us/episode (copy_on_add, {args.capacity} episodes)")

    held = buf.stored_bytes()
    n = len(buf)
    steps = sum(buf[s].length for s in range(n))
    results["stored_obs_bytes_per_episode"] = held["obs"] / n
    results["stored_total_bytes_per_episode"] = held["total"] / n
    results["unpacked_obs_bytes_per_episode"] = steps * 2 * D / n
    results["stored_total_bytes_per_step"] = held["total"] / steps
    results["traced_bytes_per_episode"] = traced_bytes_per_episode(pool)
    print(f"stored per episode ({steps / n:.1f} steps): obs {held['obs'] / n / 1e3:.1f} kB bit-packed "
          f"({results['unpacked_obs_bytes_per_episode'] / 1e3:.1f} kB unpacked), arrays "
          f"{held['total'] / n / 1e3:.1f} kB ({held['total'] / steps:.0f} B/step); heap incl. "
          f"objects {results['traced_bytes_per_episode'] / 1e3:.1f} kB (tracemalloc, {len(pool)} episodes)")

    for B in args.batch:
        results[f"sample_indices_B{B}_us"] = best_of(lambda B=B: buf.sample_indices(B), args.reps) * 1e6
        eps = [pool[i] for i in range(B)]
        results[f"collate_B{B}_ms"] = best_of(lambda eps=eps: collate(eps, 0), args.reps) * 1e3
        results[f"sample_B{B}_ms"] = best_of(lambda B=B: buf.sample(B), args.reps) * 1e3
        batch = buf.sample(B)
        prio = rng.random(B)
        results[f"update_B{B}_us"] = best_of(
            lambda b=batch, p=prio: buf.update_priorities(b.indices, p, b.generations), args.reps) * 1e6
        mb = batch.obs.nbytes / 2**20
        print(f"B={B}: sample_indices {results[f'sample_indices_B{B}_us']:.0f} us, "
              f"collate {results[f'collate_B{B}_ms']:.2f} ms ({mb:.1f} MiB obs), "
              f"sample {results[f'sample_B{B}_ms']:.2f} ms, update {results[f'update_B{B}_us']:.0f} us")

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "replay.npz"
        t0 = time.perf_counter()
        buf.save(path)
        results["save_s"] = time.perf_counter() - t0
        results["file_mib"] = path.stat().st_size / 2**20
        other = PrioritizedEpisodeReplay(ReplayConfig(capacity=args.capacity), seed=1)
        t0 = time.perf_counter()
        other.load(path)
        results["load_s"] = time.perf_counter() - t0
    print(f"save {results['save_s']:.2f} s, load {results['load_s']:.2f} s, "
          f"{results['file_mib']:.0f} MiB for {len(buf)} episodes")
    print(json.dumps({k: round(v, 3) for k, v in results.items()}))


if __name__ == "__main__":
    main()
