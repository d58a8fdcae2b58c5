"""The GPU path end to end, in one script of at most 8 minutes (issue 13).

On a CUDA device it measures:

- learner update seconds at the paper's network (512 units, 2 LSTM layers) and batch 128,
  plain (alpha = 0) and TrajeDi at n = 3 (both `learner.member_eval` modes), SP batch only
  and SP + XP (`bench_learner.time_updates` on `bench_learner.synthetic_episode` batches);
- acting slot-steps/s at B = 1024 and 6400 (game, seat) slots: the network step alone with
  its inputs on the device (`bench_learner.acting_rate`), and a `RolloutWorker`'s whole
  acting step (one transfer of observations in, one of actions and log mu out) over full
  Hanabi observations, 4 policies sharing the slots as in training;
- peak GPU memory of each part (`torch.cuda.max_memory_allocated`);
- a serial full-Hanabi run (configs/hanabi_op_trajedi.yaml with runtime serial, learner and
  rollout on cuda, a small replay, `budget.max_wall_s` 240): its updates/s and env steps/s,
  and the final greedy SP of 200 games per policy (`pbt.evaluation`, on the device).

Usage::

    python benchmarks/gpu_check.py              # needs CUDA; exit 2 with one line without it
    python benchmarks/gpu_check.py --dry-run-cpu   # every part at tiny sizes on the CPU (seconds)

The last line is a JSON object. A part that fails records ``error_<part>`` and the others
still run.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench_learner import HAND, NUM_ACTIONS, OBS_DIM, acting_rate, synthetic_episode, time_updates  # noqa: E402

from agents.learner import LearnerConfig, R2D2Learner, TrajediConfig  # noqa: E402
from agents.r2d2 import ExplorationConfig, NetworkConfig  # noqa: E402
from envs.hanabi import HanabiConfig  # noqa: E402
from pbt.base.config import load_config  # noqa: E402
from pbt.base.core import Match  # noqa: E402
from pbt.pool_config import PoolConfig  # noqa: E402
from pbt.preflight import check_run  # noqa: E402
from pbt.rollout import RolloutWorker  # noqa: E402
from pbt.runner import RunSummary, SerialRunner  # noqa: E402
from replay.collate import collate  # noqa: E402

REPO = Path(__file__).resolve().parent.parent

FULL = {"hidden": 512, "layers": 2, "batch": 128, "steps": 70, "reps": 10,
        "act_slots": (1024, 6400), "act_s": 2.0, "config": "configs/hanabi_op_trajedi.yaml",
        "serial_s": 240.0}
DRY = {"hidden": 16, "layers": 1, "batch": 4, "steps": 12, "reps": 2,
       "act_slots": (8, 16), "act_s": 0.05, "config": "configs/smoke.yaml", "serial_s": 2.0}


def serial_overrides(device: str, seconds: float, dry: bool) -> list[str]:
    """The serial run: one worker, a small replay, evaluation only at the end (200 games)."""
    common = ["runtime=serial", f"learner.device={device}", f"rollout.device={device}",
              f"budget.max_wall_s={seconds}", "eval.every_env_steps=0", "eval.figures=false",
              "checkpoint.every_s=0", "checkpoint.save_replay=false", "logging.progress_every_s=30"]
    if dry:
        return common + ["eval.games=8", "ray.learner_torch_threads=1"]
    return common + ["eval.games=200", "rollout.num_workers=1", "rollout.games_per_worker=1024",
                     "rollout.steps_per_call=25", "replay.capacity=8192", "flow.warmup_episodes=512",
                     "flow.max_samples_per_insert=8.0"]


def peak_mib(device: str) -> float | None:
    return torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else None


def part(res: dict[str, Any], name: str, device: str, fn: Callable[[], dict[str, Any]]) -> None:
    """Run one part; its results (and its peak GPU memory) into `res`, or error_<name>."""
    if device == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.monotonic()
    try:
        res.update(fn())
    except Exception as err:  # noqa: BLE001 - one failing part must not lose the others
        traceback.print_exc(file=sys.stderr)
        res[f"error_{name}"] = " ".join(f"{type(err).__name__}: {err}".split())[:300]
    res[f"{name}_s"] = round(time.monotonic() - t0, 2)
    if device == "cuda":
        res[f"peak_gpu_mib_{name}"] = round(peak_mib(device), 1)


def updates(size: dict[str, Any], device: str) -> dict[str, Any]:
    """Update seconds, plain and TrajeDi n = 3, on the same synthetic batches."""
    rng = np.random.default_rng(0)
    n, B = 3, size["batch"]
    lengths = rng.integers(size["steps"] - 10, size["steps"] + 11, size=B).clip(2)
    sp = collate([synthetic_episode(rng, int(T), (0, 0), "sp") for T in lengths], 0)
    xp = collate([synthetic_episode(rng, int(T), (0, n) if b % 2 else (n, 0), "xp")
                  for b, T in enumerate(lengths)], 0)
    net_cfg = NetworkConfig(ff_hidden=size["hidden"], lstm_hidden=size["hidden"], lstm_layers=size["layers"])

    def learner(alpha: float, mode: str = "loop", pid: int = 0) -> R2D2Learner:
        cfg = LearnerConfig(trajedi=TrajediConfig(alpha=alpha), member_eval=mode,  # type: ignore[arg-type]
                            device=device, seed=pid, batch_size=B)
        return R2D2Learner(pid, n, OBS_DIM, NUM_ACTIONS, HAND, net_cfg, cfg)

    members = [learner(0.0, pid=pid).snapshot() for pid in range(n)]
    t = time_updates({
        "update_s_plain": (learner(0.0), sp, None, members),
        "update_s_trajedi_n3": (learner(0.1), sp, None, members),
        "update_s_trajedi_n3_stacked": (learner(0.1, "stacked"), sp, None, members),
        "update_s_plain_sp_xp": (learner(0.0), sp, xp, members),
        "update_s_trajedi_n3_sp_xp": (learner(0.1), sp, xp, members),
    }, size["reps"])
    out: dict[str, Any] = {k: round(v, 5) for k, v in t.items() if not k.endswith("_cpu")}
    out["ratio_trajedi_n3"] = round(t["update_s_trajedi_n3"] / t["update_s_plain"], 3)
    out["ratio_trajedi_n3_stacked"] = round(t["update_s_trajedi_n3_stacked"] / t["update_s_plain"], 3)
    out["ratio_trajedi_n3_sp_xp"] = round(t["update_s_trajedi_n3_sp_xp"] / t["update_s_plain_sp_xp"], 3)
    out["learner_episodes_per_s_plain"] = round(B / t["update_s_plain"], 1)
    out["learner_episodes_per_s_trajedi_n3_sp_xp"] = round(2 * B / t["update_s_trajedi_n3_sp_xp"], 1)
    return out


def worker_acting(net_cfg: NetworkConfig, slots: int, device: str, seconds: float) -> float:
    """Slot-steps/s of `RolloutWorker._act` (numpy in, numpy out) on full-Hanabi observations;
    3 members + BR in the slots (SP and XP games), Boltzmann acting as the paper config."""
    games = slots // 2
    policies = [0, 1, 2, 3]
    worker = RolloutWorker(0, HanabiConfig(), net_cfg, ExplorationConfig(mode="boltzmann"), policies,
                           games, seed=0, record=False, device=device)
    worker.set_matches([Match((p, p), "sp") for p in policies] + [Match((i, 3), "xp") for i in range(3)])
    for p in policies:
        worker.versions[p] = 0
    worker._start()
    obs, legal = worker.out.obs, worker.out.legal
    worker._act(obs, legal)  # warm-up (cuDNN plans, allocator)
    calls, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or calls < 5:
        worker._act(obs, legal)  # ends with the step's one transfer back: synchronous
        calls += 1
    elapsed = time.perf_counter() - t0
    worker.env.close()
    return 2 * games * calls / elapsed


def acting(size: dict[str, Any], device: str) -> dict[str, Any]:
    net_cfg = NetworkConfig(ff_hidden=size["hidden"], lstm_hidden=size["hidden"], lstm_layers=size["layers"])
    out: dict[str, Any] = {}
    for B in size["act_slots"]:
        r = acting_rate(net_cfg, B, device, np.random.default_rng(0), seconds=size["act_s"], min_calls=5)
        out[f"act_net_slot_steps_per_s_b{B}"] = round(r["slot_steps_per_s"], 1)
        out[f"act_worker_slot_steps_per_s_b{B}"] = round(worker_acting(net_cfg, B, device, size["act_s"]), 1)
    return out


class _TimedRunner(SerialRunner):
    """A serial runner that notes when its training loop ended (before the final evaluation)."""

    loop_end: float | None = None

    def finish(self) -> RunSummary:
        self.loop_end = time.monotonic()
        return super().finish()


def serial(size: dict[str, Any], device: str, dry: bool) -> dict[str, Any]:
    cfg = load_config(PoolConfig, REPO / size["config"],
                      overrides=serial_overrides(device, size["serial_s"], dry))
    check_run(cfg)
    with tempfile.TemporaryDirectory(prefix="gpu_check-") as logdir:
        runner = _TimedRunner(cfg, logdir, log=lambda line: print(line, file=sys.stderr))
        t0 = time.monotonic()
        summary = runner.run()
        end = time.monotonic()
    loop_s = (runner.loop_end or end) - t0
    total_updates = sum(summary.updates.values())
    out: dict[str, Any] = {
        "serial_config": size["config"], "serial_loop_s": round(loop_s, 1),
        "serial_final_eval_s": round(end - (runner.loop_end or end), 1),
        "serial_updates": {str(k): v for k, v in summary.updates.items()},
        "serial_updates_per_s": round(total_updates / loop_s, 3),
        "serial_env_steps": summary.env_steps,
        "serial_env_steps_per_s": round(summary.env_steps / loop_s, 1),
        "serial_eval_games": cfg.eval.games,
    }
    out.update({f"serial_{k.replace('/', '_')}": round(v, 3) for k, v in summary.eval.items()
                if k.startswith("eval/sp/")})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dry-run-cpu", action="store_true",
                    help="run every part at tiny sizes on the CPU (tests the script; seconds)")
    ap.add_argument("--serial-s", type=float, default=None,
                    help="wall seconds of the serial run (default 240; dry run 2)")
    args = ap.parse_args(argv)
    if not args.dry_run_cpu and not torch.cuda.is_available():
        print("gpu_check.py: no CUDA device (torch.cuda.is_available() is false); "
              "--dry-run-cpu runs the parts at tiny sizes on the CPU", file=sys.stderr)
        return 2
    size = dict(DRY if args.dry_run_cpu else FULL)
    if args.serial_s is not None:
        size["serial_s"] = args.serial_s
    device = "cpu" if args.dry_run_cpu else "cuda"
    t0 = time.monotonic()
    res: dict[str, Any] = {
        "device": device, "dry_run": bool(args.dry_run_cpu), "torch": torch.__version__,
        "gpu": torch.cuda.get_device_name(0) if device == "cuda" else None,
        "hidden": size["hidden"], "lstm_layers": size["layers"], "batch": size["batch"],
    }
    if args.dry_run_cpu:
        torch.set_num_threads(1)
    part(res, "updates", device, lambda: updates(size, device))
    part(res, "acting", device, lambda: acting(size, device))
    part(res, "serial", device, lambda: serial(size, device, args.dry_run_cpu))
    if device == "cuda":
        res["peak_gpu_mib"] = max(v for k, v in res.items() if k.startswith("peak_gpu_mib_"))
    res["wall_s"] = round(time.monotonic() - t0, 1)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
