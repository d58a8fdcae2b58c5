"""Where a run keeps its files: the one place that names them.

    <run>/config.yaml                    the resolved config, written at the start
    <run>/.lock                          held while a run is writing here (RunDirLock)
    <run>/tb/                            TensorBoard events
    <run>/checkpoints/ckpt-<tag>/        one checkpoint (pbt/checkpoint.py); inside it:
        coordinator.pt, store.pt         the coordinator's counters, the snapshot store
        learner_<policy id>.pt           a learner's state
        replay_<policy id>.npz           a policy's replay buffers (checkpoint.save_replay)

The runners, the checkpoint code, `launch/evaluate.py` and `launch/cpu_study.py` read the names
from here, so the layout cannot drift between the code that writes a run and the code that
reads one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

CONFIG_FILE = "config.yaml"
LOCK_FILE = ".lock"
TB_DIR = "tb"
CHECKPOINTS_DIR = "checkpoints"
# names of the states inside one checkpoint (CheckpointWriter adds ".pt")
COORDINATOR_STATE = "coordinator"
STORE_STATE = "store"


def learner_state(policy_id: int) -> str:
    """The checkpoint state of policy `policy_id`'s learner."""
    return f"learner_{policy_id}"


def replay_file(policy_id: int) -> str:
    """The checkpoint file of policy `policy_id`'s replay buffers."""
    return f"replay_{policy_id}.npz"


@dataclass(frozen=True)
class RunLayout:
    """The paths of the run in directory `root`."""

    root: Path

    @property
    def config(self) -> Path:
        return self.root / CONFIG_FILE

    @property
    def lock(self) -> Path:
        return self.root / LOCK_FILE

    @property
    def tb(self) -> Path:
        return self.root / TB_DIR

    @property
    def checkpoints(self) -> Path:
        return self.root / CHECKPOINTS_DIR

    @staticmethod
    def of_checkpoint(ckpt: Path) -> RunLayout | None:
        """The run a checkpoint directory ``<run>/checkpoints/ckpt-*`` belongs to; None for a
        checkpoint kept anywhere else."""
        return RunLayout(ckpt.parent.parent) if ckpt.parent.name == CHECKPOINTS_DIR else None
