"""The rollout workers' config, torch-free so the config layer (`pbt.pool_config`) imports no
implementation; `pbt.rollout` re-exports it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from pbt.base.config import check


@dataclass
class RolloutConfig:
    """Rollout workers (each runs one batched env)."""

    num_workers: int = 2
    """Rollout workers (Ray actors, or objects stepped in turn in serial mode)."""
    games_per_worker: int = 64
    """Games each worker steps together (the env's batch N; acting batch is 2N slots)."""
    steps_per_call: int = 100
    """Env batch steps per rollout call (each makes one move in each of the N games). A call is
    the unit of work the coordinator hands out, and snapshots refresh between calls."""
    torch_threads: int = 1
    """Intra-op threads for acting. 1: workers are parallel across processes, not inside one."""
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    """Torch device of the workers' batched networks: 'cpu', 'cuda', or 'auto' (cuda where the
    worker's process sees a CUDA device, else cpu). Under Ray a worker sees a GPU only when it
    reserves one (ray.worker_num_gpus > 0; fractions let workers share a GPU). Observations go
    to the device once per step and actions come back once per step."""

    def __post_init__(self) -> None:
        check(self.num_workers >= 1, "num_workers", f"must be >= 1, got {self.num_workers}")
        check(self.games_per_worker >= 1, "games_per_worker", f"must be >= 1, got {self.games_per_worker}")
        check(self.steps_per_call >= 1, "steps_per_call", f"must be >= 1, got {self.steps_per_call}")
        check(self.torch_threads >= 1, "torch_threads", f"must be >= 1, got {self.torch_threads}")
        check(self.device in ("cpu", "cuda", "auto"), "device",
              f"must be 'cpu', 'cuda' or 'auto', got {self.device!r}")
