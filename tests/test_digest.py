"""Serial runs stay bit-reproducible across refactors: two short serial runs (Hanabi with
TrajeDi, the signalling game with the reward guard) must end on exactly the weights, update
counts and env steps they ended on when the digests below were recorded.

The digests were made on the code before the issue-12 redesign (commit 5c8e2b8), on the 2-core
development VM with the CPU build of torch 2.13.0. A change that alters the numbers of a serial
run (an extra RNG draw, a different sampling order, a reordered sum) fails here. If a change is
meant to alter them, say so in its commit and record the new digest with

    python tests/test_digest.py

which prints the current digest of each run.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from launch import hanabi_pool  # noqa: E402
from pbt.checkpoint import latest_checkpoint, open_checkpoint  # noqa: E402

RUNS = {
    # Hanabi smoke variant, 2 members + BR, TrajeDi alpha 0.5 (tangent estimator)
    "hanabi": ["--config", str(ROOT / "configs" / "smoke.yaml"), "--set", "runtime=serial",
               "--set", "budget.total_env_steps=800", "--set", "flow.warmup_episodes=8",
               "--set", "eval.games=8", "--set", "eval.every_env_steps=0",
               "--set", "rollout.games_per_worker=8", "--set", "rollout.steps_per_call=25",
               "--set", "checkpoint.every_s=0"],
    # signalling game, TrajeDi with the Lagrangian reward guard
    "signal": ["--config", str(ROOT / "configs" / "zsc" / "trajedi.yaml"),
               "--set", "budget.total_env_steps=1200", "--set", "budget.max_wall_s=0",
               "--set", "flow.warmup_episodes=16", "--set", "rollout.games_per_worker=16",
               "--set", "rollout.steps_per_call=10", "--set", "learner.batch_size=16",
               "--set", "xp_batch_size=16", "--set", "eval.games=8",
               "--set", "checkpoint.every_s=0", "--set", "logging.progress_every_s=60"],
}

# Re-pinned for issue 19: the learner runs its online and target networks once over the SP
# and XP batches together (`R2D2Learner._joint_forward`), which changes the float order of the
# batched GEMMs and of the weight gradients' sums; tests/test_learner_joint.py shows losses,
# priorities and gradients agree with separate passes to float32 rounding (1e-5 relative).
# Re-pinned for issue 18 B1, the exact BR ratio bound (no BR_LEAD): the BR's k-th update waits
# for the slowest member's k-th, so it sits out the first pass of the first learning round and
# ends one update behind; every member pass and every round's inserts are unchanged, final
# updates m0/m1/BR 28/28/29 -> 28/28/28 (hanabi), 24/24/25 -> 24/24/24 (signal).
DIGESTS = {
    "hanabi": "737f806dd1895ebeec7ba26b710d9a97e527f37fc7ad83290ed2599678b9f76c",
    "signal": "0d4a557a66a259acecac76132874374422afc205ad1500799c4aa22255b7c810",
}


def run_digest(name: str, logdir: Path) -> str:
    """Train run `name` into `logdir` and hash its final checkpoint: every learner's network,
    target network and update count, and the run's env-step and update counters."""
    torch.set_num_threads(1)
    assert hanabi_pool.main([*RUNS[name], "--logdir", str(logdir)]) == 0
    ckpt = open_checkpoint(latest_checkpoint(logdir))
    h = hashlib.sha256()
    h.update(repr((ckpt.meta["env_steps"], sorted(ckpt.meta["updates"].items()))).encode())
    for pid in sorted(int(k) for k in ckpt.meta["updates"]):
        state = ckpt.load_state(f"learner_{pid}")
        h.update(repr(state["num_updates"]).encode())
        for part in ("net", "target"):
            for key in sorted(state[part]):
                h.update(key.encode())
                h.update(state[part][key].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("name", sorted(RUNS))
def test_serial_run_matches_recorded_digest(name: str, tmp_path: Path):
    assert run_digest(name, tmp_path / name) == DIGESTS[name]


if __name__ == "__main__":
    import tempfile

    for run in sorted(RUNS):
        with tempfile.TemporaryDirectory() as tmp:
            print(run, run_digest(run, Path(tmp) / run))
