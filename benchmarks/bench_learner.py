"""Learner update time with and without TrajeDi, and batched acting throughput.

Synthetic episodes of full-Hanabi shape (obs 658 bits, 21 moves incl. the
no-op, hand 5, ~70 moves) on the same network and the same batch:

- update_s_plain: one R2D2 update (alpha = 0) on an SP batch;
- update_s_trajedi_n3: the same with TrajeDi on, n = 3 members (the other two
  members' snapshots evaluated on the batch), for each `member_eval` mode;
- the same two with an XP batch of equal size added (what a member's update
  in the pool does);
- act_steps_per_s_b256: (game, seat) slot-moves per second of net.step +
  select_actions at batch 256 (epsilon-greedy).

Usage::

    python benchmarks/bench_learner.py [--hidden 128] [--lstm-layers 2] [--batch 32]
        [--reps 5] [--threads 0] [--device cpu]

With ``--config PATH`` it instead times the real updates of that config's learners (member
with its TrajeDi term, BR, independent) on batches from the config's own game, one torch
thread, and prints one JSON line of ms and process-CPU ms per update (see
benchmarks/learner_serve.py; benchmarks/bench_learner_ab.py compares an old checkout)::

    python benchmarks/bench_learner.py --config configs/zsc/trajedi.yaml [--reps 30]

The last line is a JSON object. Numbers on a loaded machine are noisy; with
--threads 1 the "_cpu" (process CPU time) figures are the steadier ones there.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from agents.learner import LearnerConfig, R2D2Learner, TrajediConfig
from agents.r2d2 import ExplorationConfig, NetworkConfig, RecurrentQNet, select_actions
from pbt.base.core import Episode
from replay.collate import collate

OBS_DIM, NUM_ACTIONS, HAND = 658, 21, 5


def synthetic_episode(rng: np.random.Generator, T: int, policy_ids: tuple[int, int],
                      kind: str) -> Episode:
    """Random Hanabi-shaped episode: sparse obs bits, 8-20 legal moves for the acting seat."""
    noop = NUM_ACTIONS - 1
    acting = (np.arange(T) % 2).astype(np.int8)                          # [T]
    obs = (rng.random((T, 2, OBS_DIM)) < 0.1).astype(np.uint8)           # [T, 2, D]
    legal = np.zeros((T, 2, NUM_ACTIONS), dtype=bool)                    # [T, 2, A]
    action = np.full((T, 2), noop, dtype=np.int16)                       # [T, 2]
    for t in range(T):
        s = int(acting[t])
        moves = rng.choice(noop, size=int(rng.integers(8, noop + 1)), replace=False)
        legal[t, s, moves] = True
        legal[t, 1 - s, noop] = True
        action[t, s] = rng.choice(moves)
    return Episode(
        obs=obs, legal=legal, action=action, acting=acting,
        reward=(rng.random(T) < 0.2).astype(np.float32),
        aux=rng.integers(0, 3, (T, 2, HAND)).astype(np.int8),
        aux_mask=np.ones((T, 2, HAND), dtype=bool),
        logp_mu=np.log(rng.uniform(0.05, 1.0, T)).astype(np.float32),
        colour_perm=np.stack([np.arange(5), np.arange(5)]).astype(np.int8),
        policy_ids=policy_ids, policy_versions=(0, 0), score=0, kind=kind)  # type: ignore[arg-type]


def time_updates(runs: dict, reps: int) -> dict[str, float]:
    """Median seconds of one update per named (learner, sp, xp, members) run.

    The runs are interleaved round-robin (after one warm-up update each), so load
    changes on a shared machine hit every configuration alike. Besides wall time,
    reports process CPU time (key + "_cpu"), which a busy machine disturbs less.
    """
    for learner, sp, xp, members in runs.values():
        learner.update(sp, xp, members)
    wall: dict[str, list[float]] = {k: [] for k in runs}
    cpu: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(reps):
        for name, (learner, sp, xp, members) in runs.items():
            t0, c0 = time.perf_counter(), time.process_time()
            learner.update(sp, xp, members)
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    out = {k: float(np.median(v)) for k, v in wall.items()}
    out.update({f"{k}_cpu": float(np.median(v)) for k, v in cpu.items()})
    return out


def acting_rate(net_cfg: NetworkConfig, B: int, device: str, rng: np.random.Generator,
                seconds: float = 2.0, min_calls: int = 20) -> dict[str, float]:
    """(game, seat) slot-steps/s and calls/s of one batched acting step (`net.step` +
    `select_actions`, epsilon-greedy) over B slots whose inputs are already on `device`."""
    net = RecurrentQNet(OBS_DIM, NUM_ACTIONS, HAND, net_cfg).to(device).eval()
    state = net.initial_state(B)
    obs = torch.as_tensor(rng.random((B, OBS_DIM)) < 0.1, dtype=torch.float32, device=device)
    legal = torch.as_tensor(rng.random((B, NUM_ACTIONS)) < 0.6, device=device)
    legal[:, -1] = True
    eps = torch.full((B,), 0.1, device=device)
    explore = ExplorationConfig(mode="epsilon")
    gen = torch.Generator(device=device).manual_seed(0)
    calls = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds or calls < min_calls:
        q, state = net.step(obs, legal, state)
        select_actions(q, legal, eps, explore, gen)
        calls += 1
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()  # the steps above only queue work on the device
    elapsed = time.perf_counter() - t0
    return {"slot_steps_per_s": B * calls / elapsed, "calls_per_s": calls / elapsed}


def main() -> None:
    if "--config" in sys.argv[1:]:  # the real learners of a config: benchmarks/learner_serve.py
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import learner_serve

        sys.exit(learner_serve.main(sys.argv[1:]))
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--hidden", type=int, default=128, help="ff and LSTM units")
    ap.add_argument("--lstm-layers", type=int, default=2)
    ap.add_argument("--batch", type=int, default=32, help="episodes per SP (and XP) batch")
    ap.add_argument("--steps", type=int, default=70, help="mean episode length")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    n = 3
    lengths = rng.integers(args.steps - 10, args.steps + 11, size=args.batch)
    sp = collate([synthetic_episode(rng, int(T), (0, 0), "sp") for T in lengths], 0)
    xp = collate([synthetic_episode(rng, int(T), (0, n) if b % 2 else (n, 0), "xp")
                  for b, T in enumerate(lengths)], 0)
    net_cfg = NetworkConfig(ff_hidden=args.hidden, ff_layers=1, lstm_hidden=args.hidden,
                            lstm_layers=args.lstm_layers)

    def learner(alpha: float, mode: str, pid: int = 0) -> R2D2Learner:
        cfg = LearnerConfig(trajedi=TrajediConfig(alpha=alpha), member_eval=mode,  # type: ignore[arg-type]
                            device=args.device, seed=pid)
        return R2D2Learner(pid, n, OBS_DIM, NUM_ACTIONS, HAND, net_cfg, cfg)

    members = [learner(0.0, "loop", pid).snapshot() for pid in range(n)]
    res: dict[str, float | int | str] = {}
    res.update(time_updates({
        "update_s_plain": (learner(0.0, "loop"), sp, None, members),
        "update_s_trajedi_n3_loop": (learner(0.1, "loop"), sp, None, members),
        "update_s_trajedi_n3_stacked": (learner(0.1, "stacked"), sp, None, members),
        "update_s_plain_sp_xp": (learner(0.0, "loop"), sp, xp, members),
        "update_s_trajedi_n3_sp_xp_loop": (learner(0.1, "loop"), sp, xp, members),
    }, args.reps))
    best = min(("loop", "stacked"), key=lambda m: res[f"update_s_trajedi_n3_{m}"])
    res["faster_member_eval"] = best
    res["update_s_trajedi_n3"] = res[f"update_s_trajedi_n3_{best}"]
    res["ratio"] = res["update_s_trajedi_n3"] / res["update_s_plain"]
    res["ratio_sp_xp_loop"] = res["update_s_trajedi_n3_sp_xp_loop"] / res["update_s_plain_sp_xp"]
    res["ratio_cpu"] = res[f"update_s_trajedi_n3_{best}_cpu"] / res["update_s_plain_cpu"]
    res["ratio_sp_xp_loop_cpu"] = (res["update_s_trajedi_n3_sp_xp_loop_cpu"]
                                   / res["update_s_plain_sp_xp_cpu"])

    # Acting: one batched step of 256 (game, seat) slots.
    act = acting_rate(net_cfg, 256, args.device, rng)
    res["act_steps_per_s_b256"] = act["slot_steps_per_s"]
    res["act_calls_per_s_b256"] = act["calls_per_s"]
    res.update({"hidden": args.hidden, "lstm_layers": args.lstm_layers, "batch": args.batch,
                "mean_steps": args.steps, "threads": torch.get_num_threads(), "device": args.device})
    for k, v in res.items():
        print(f"{k:28s} {v:.4g}" if isinstance(v, float) else f"{k:28s} {v}")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
