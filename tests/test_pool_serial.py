"""End to end in one process (`runtime: serial`) through the training CLI: learning
components wired together, TensorBoard tags, checkpoints, exact resume, clear errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from helpers import SERIAL_FAST

from launch import hanabi_pool
from pbt.checkpoint import latest_checkpoint, open_checkpoint
from pbt.tb_logger import read_image_tags, read_scalars

SMOKE = str(Path(__file__).resolve().parent.parent / "configs" / "smoke.yaml")
FAST = SERIAL_FAST

# Tags every run must write (issue: per policy SP score, XP score with the BR per member and
# mean, episode length, TD loss, aux loss and accuracy, JSD estimate, IS-weight stats, replay
# sizes, snapshot versions and staleness, env steps/s, learner updates/s).
REQUIRED_TAGS = [
    "score/sp/member0", "score/sp/member1", "score/sp/br", "score/xp/member0", "score/xp/member1",
    "score/xp/mean", "episode/length/member0", "loss/td/member0", "loss/td/br", "loss/aux/member0",
    "aux/acc/member0", "trajedi/jsd/member0", "trajedi/jsd/member1", "trajedi/jsd_mean",
    "trajedi/is_mean/member0", "trajedi/is_max/member0", "trajedi/is_ess/member0",
    "replay/sp_size/member0", "replay/xp_size/br", "snapshot/version/member0",
    "snapshot/worker_staleness/member0", "br/member_staleness/member0", "perf/env_steps_per_s",
    "perf/learner_updates_per_s", "eval/sp/br", "eval/xp/member0", "eval/xp_mean",
]


def _run(logdir: Path, steps: int, *extra: str, resume: bool = False) -> int:
    args = ["--config", SMOKE, "--logdir", str(logdir)]
    if resume:
        args += ["--resume", str(logdir)]
    for item in FAST + [f"budget.total_env_steps={steps}", *extra]:
        args += ["--set", item]
    return hanabi_pool.main(args)


@pytest.fixture
def trained(serial_smoke_run: Path) -> Path:
    # `_run(logdir, 2400)`, made once for this module and test_resume_paths.py (conftest.py);
    # the tests only read it or copy it
    return serial_smoke_run


def test_serial_run_writes_tags_and_checkpoint(trained: Path):
    tags = read_scalars(trained / "tb")
    missing = [t for t in REQUIRED_TAGS if t not in tags]
    assert not missing, f"missing TensorBoard tags: {missing}"
    images = read_image_tags(trained / "tb")
    assert {"eval/xp_matrix", "eval/actions/member0", "eval/actions/br"} <= set(images), images
    ckpt = open_checkpoint(latest_checkpoint(trained))
    assert ckpt.meta["env_steps"] >= 2400
    updates = {int(k): v for k, v in ckpt.meta["updates"].items()}
    assert all(u > 0 for u in updates.values()), updates
    br = ckpt.load_state("learner_2")
    assert br["num_updates"] == updates[2]


def test_resume_continues_counters_exactly(trained: Path, tmp_path: Path):
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    before = open_checkpoint(latest_checkpoint(run))
    steps0 = before.meta["env_steps"]
    upd0 = {int(k): v for k, v in before.meta["updates"].items()}
    learner0 = before.load_state("learner_0")
    assert _run(run, steps0 + 1200, resume=True) == 0
    after = open_checkpoint(latest_checkpoint(run))
    assert after.meta["env_steps"] >= steps0 + 1200
    assert after.meta["resumes"] == 1
    upd1 = {int(k): v for k, v in after.meta["updates"].items()}
    assert all(upd1[p] > upd0[p] for p in upd0), (upd0, upd1)
    # the counters continued from the checkpoint rather than restarting: the learner's own
    # update counter and the coordinator's agree, and the optimiser state carried over
    state = after.load_state("learner_0")
    assert state["num_updates"] == upd1[0]
    assert state["opt"]["state"][0]["step"].item() == upd1[0]
    assert learner0["opt"]["state"][0]["step"].item() == upd0[0]


def test_serial_runs_are_reproducible(tmp_path: Path):
    for name in ("a", "b"):
        assert _run(tmp_path / name, 800, "flow.warmup_episodes=8") == 0
    a = open_checkpoint(latest_checkpoint(tmp_path / "a"))
    b = open_checkpoint(latest_checkpoint(tmp_path / "b"))
    assert a.meta["updates"] == b.meta["updates"]
    wa, wb = a.load_state("learner_1")["net"], b.load_state("learner_1")["net"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_cli_errors_are_one_clear_line(tmp_path: Path, trained: Path, capsys):
    assert _run(tmp_path / "x", 100, "learner.lr_rate=0.1") == 2
    err = capsys.readouterr().err
    assert "learner.lr_rate: unknown key" in err and err.count("\n") == 1
    assert _run(tmp_path / "x", 100, "network.lstm_hidden=big") == 2
    assert "network.lstm_hidden: expected int" in capsys.readouterr().err
    assert _run(tmp_path / "x", 100, "learner.trajedi.gamma=1.5") == 2
    assert "learner.trajedi.gamma: must be in [0, 1]" in capsys.readouterr().err
    # a checkpoint made with another config
    other = tmp_path / "other"
    shutil.copytree(trained, other)
    assert _run(other, 9999, "network.lstm_hidden=64", resume=True) == 2
    err = capsys.readouterr().err
    assert "network.lstm_hidden: 32 (checkpoint) vs 64 (now)" in err
    # a truncated checkpoint file
    broken = tmp_path / "broken"
    shutil.copytree(trained, broken)
    ckpt = latest_checkpoint(broken)
    target = ckpt / "learner_0.pt"
    target.write_bytes(target.read_bytes()[:100])
    assert _run(broken, 9999, resume=True) == 2
    err = capsys.readouterr().err
    assert "learner_0.pt" in err and "truncated" in err


def test_cpu_budget_stops_a_serial_run_and_survives_resume(tmp_path: Path):
    # a huge step budget, so only the CPU budget can end the run
    run = tmp_path / "cpu"
    assert _run(run, 10**8, "budget.max_cpu_s=4") == 0
    meta = open_checkpoint(latest_checkpoint(run)).meta
    # the run stops at the first check past its budget: one loop iteration over at most
    assert 4.0 <= meta["cpu_s"] < 12.0, meta["cpu_s"]
    steps = meta["env_steps"]
    # a resume with a larger budget goes on from the CPU seconds already spent
    assert _run(run, 10**8, "budget.max_cpu_s=8", resume=True) == 0
    meta = open_checkpoint(latest_checkpoint(run)).meta
    assert 8.0 <= meta["cpu_s"] < 16.0 and meta["env_steps"] > steps


def test_serial_run_returns_a_run_summary(tmp_path: Path):
    from pbt.base.config import load_config
    from pbt.pool_config import PoolConfig
    from pbt.runner import RunSummary, SerialRunner

    cfg = load_config(PoolConfig, SMOKE, overrides=[*FAST, "budget.total_env_steps=800",
                                                     "flow.warmup_episodes=8"])
    summary = SerialRunner(cfg, tmp_path / "run", log=lambda m: None).run()
    assert isinstance(summary, RunSummary)
    ckpt = open_checkpoint(summary.checkpoint)
    assert summary.env_steps == ckpt.meta["env_steps"] >= 800
    assert {str(k): v for k, v in summary.updates.items()} == ckpt.meta["updates"]
    assert all(u > 0 for u in summary.updates.values()), summary.updates
    assert "eval/xp_mean" in summary.eval
    # what the buffers received: an XP game is in two buffers, an SP game in one
    assert sum(summary.replay_episodes_by_worker.values()) > sum(summary.episodes_by_worker.values())
    assert set(summary.br_xp_partners) == {0, 1}
    assert (summary.worker_restarts, summary.learner_rebuilds, summary.replay_rebuilds) == (0, 0, 0)
