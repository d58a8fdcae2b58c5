"""Resume through the CLI and the serial runner: what is checked before anything is written,
which config and run directory a resume uses, fresh random streams per session, and rates /
evaluation schedule measured from the restored counters."""

from __future__ import annotations

import hashlib
import shutil
import time
import types
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import SERIAL_FAST

import pbt.metrics
import pbt.runner
from launch import hanabi_pool
from pbt.base.config import load_config
from pbt.builder import derive_seed, make_worker
from pbt.checkpoint import MANIFEST, latest_checkpoint, open_checkpoint
from pbt.metrics import RunMetrics
from pbt.pool_config import PoolConfig
from pbt.rollout import RolloutWorker
from pbt.runner import SerialRunner
from pbt.schedule import Coordinator

SMOKE = str(Path(__file__).resolve().parent.parent / "configs" / "smoke.yaml")
FAST = SERIAL_FAST


def _cli(*args: str | Path) -> int:
    return hanabi_pool.main([str(a) for a in args])


def _sets(*items: str) -> list[str]:
    out = []
    for item in items:
        out += ["--set", item]
    return out


def _tree(root: Path) -> dict[str, str]:
    """Every entry under root: files by sha256 of their bytes, directories as 'dir'."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture
def trained(serial_smoke_run: Path) -> Path:
    # `--config SMOKE --set FAST... --set budget.total_env_steps=2400`, made once for this module
    # and test_pool_serial.py (conftest.py); tests get a copy (`run` below)
    return serial_smoke_run


@pytest.fixture
def run(trained: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(trained, dst)
    return dst


def _meta(where: Path) -> dict:
    return open_checkpoint(latest_checkpoint(where)).meta


# ------------------------------------------------------------------ issue 1: paths and config


def test_rejected_resume_leaves_run_directory_byte_identical(run: Path, tmp_path: Path, capsys):
    # a stale staging dir of a crashed writer: a rejected resume must not clean it up either
    (run / "checkpoints" / ".staging-x-999999-abcd").mkdir()
    before = _tree(run)
    # no --config: the checkpoint's config, with an override a resume may not change
    assert _cli("--resume", run, *_sets("network.lstm_hidden=64")) == 2
    assert "network.lstm_hidden: 32 (checkpoint) vs 64 (now)" in capsys.readouterr().err
    assert _tree(run) == before
    # with --config: same
    assert _cli("--config", SMOKE, "--resume", run, *_sets(*FAST, "network.lstm_hidden=64")) == 2
    assert "network.lstm_hidden" in capsys.readouterr().err
    assert _tree(run) == before
    # resuming into another directory that is rejected does not create it
    other = tmp_path / "elsewhere"
    assert _cli("--resume", run, "--logdir", other, *_sets("network.lstm_hidden=64")) == 2
    assert not other.exists()
    assert _tree(run) == before
    # a corrupted checkpoint file is rejected before anything is written
    target = latest_checkpoint(run) / "learner_0.pt"
    target.write_bytes(target.read_bytes()[:100])
    before = _tree(run)
    assert _cli("--resume", run, "--runtime", "serial") == 2
    assert "truncated" in capsys.readouterr().err
    assert _tree(run) == before


def test_plain_resume_after_a_rejected_one_works(run: Path, capsys):
    assert _cli("--resume", run, *_sets("network.lstm_hidden=64")) == 2
    capsys.readouterr()
    assert _cli("--resume", run, *_sets("budget.total_env_steps=2800")) == 0
    meta = _meta(run)
    assert meta["resumes"] == 1 and meta["env_steps"] >= 2800
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["network"]["lstm_hidden"] == 32 and saved["budget"]["total_env_steps"] == 2800


def test_resume_takes_the_checkpoint_config_over_config_yaml(run: Path, capsys):
    # config.yaml as an earlier, rejected resume used to leave it: the checkpoint decides
    stale = yaml.safe_load((run / "config.yaml").read_text())
    stale["network"]["lstm_hidden"] = 64
    (run / "config.yaml").write_text(yaml.safe_dump(stale, sort_keys=False))
    ckpt = latest_checkpoint(run)
    assert _cli("--resume", run, *_sets("budget.total_env_steps=2800")) == 0
    assert capsys.readouterr().out.splitlines()[0] == f"config {ckpt / MANIFEST}"
    saved = yaml.safe_load((run / "config.yaml").read_text())
    assert saved["network"]["lstm_hidden"] == 32
    assert _meta(run)["resumes"] == 1


def _assert_resumed_in_run_dir(run: Path, events_before: int) -> None:
    meta = _meta(run)
    assert meta["resumes"] == 1 and meta["env_steps"] >= 2800
    assert latest_checkpoint(run).parent == run / "checkpoints"
    # nothing of the run landed inside a checkpoint directory
    for ckpt in (run / "checkpoints").glob("ckpt-*"):
        listed = {e["path"] for e in open_checkpoint(ckpt).manifest["files"].values()}
        files = {p.name for p in ckpt.iterdir()} - {MANIFEST}
        assert files == listed, (ckpt, files - listed)
    assert len(list((run / "tb").glob("events.*"))) == events_before + 1
    assert (run / "config.yaml").is_file()
    assert not (run / "checkpoints" / "config.yaml").exists()


@pytest.mark.parametrize("with_config", [False, True])
def test_resume_from_a_checkpoint_directory_continues_the_run(run: Path, with_config: bool):
    ckpt = latest_checkpoint(run)
    events = len(list((run / "tb").glob("events.*")))
    # (--runtime serial only keeps older code that read configs/local.yaml off Ray)
    config = ["--config", SMOKE] if with_config else ["--runtime", "serial"]
    extra = FAST if with_config else []
    assert _cli(*config, "--resume", ckpt, *_sets(*extra, "budget.total_env_steps=2800")) == 0
    _assert_resumed_in_run_dir(run, events)


def test_resume_from_the_checkpoints_root_continues_the_run(run: Path):
    events = len(list((run / "tb").glob("events.*")))
    assert _cli("--resume", run / "checkpoints", "--runtime", "serial", *_sets("budget.total_env_steps=2800")) == 0
    _assert_resumed_in_run_dir(run, events)


def test_checkpoint_outside_a_run_needs_logdir(run: Path, tmp_path: Path, capsys):
    loose = tmp_path / "loose" / latest_checkpoint(run).name
    shutil.copytree(latest_checkpoint(run), loose)
    before = _tree(tmp_path / "loose")
    assert _cli("--resume", loose, "--runtime", "serial") == 2
    assert "--logdir" in capsys.readouterr().err
    assert _tree(tmp_path / "loose") == before
    # an empty directory: the checkpoint module's reason, nothing written
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _cli("--resume", empty, "--runtime", "serial") == 2
    assert "no complete checkpoint" in capsys.readouterr().err
    assert list(empty.iterdir()) == []


# ------------------------------------------------------------------ issue 2: worker seeds


def _cfg(*extra: str) -> PoolConfig:
    return load_config(PoolConfig, SMOKE, overrides=FAST + ["budget.total_env_steps=2400", *extra])


def _first_episodes(worker: RolloutWorker, runner: SerialRunner) -> list[bytes]:
    worker.set_snapshots(runner.store.get())
    worker.set_matches(runner.coord.matches())
    episodes, _ = worker.run(25)
    return [ep.obs.tobytes() + ep.action.tobytes() for ep in episodes]


def test_resumed_session_plays_new_decks_and_noise(run: Path, tmp_path: Path):
    cfg = _cfg()
    fresh = SerialRunner(cfg, tmp_path / "fresh", log=lambda m: None)
    resumed = SerialRunner(cfg, run, resume=run, log=lambda m: None)
    assert resumed.resumes == 1
    # a fresh run's seeds are the ones runs always had (bit-reproducible with older runs)
    for w, worker in enumerate(fresh.workers):
        old = RolloutWorker(w, cfg.env, cfg.network, cfg.exploration, cfg.population.policy_ids,
                            cfg.rollout.games_per_worker, seed=derive_seed(cfg.seed, "worker", w, 0))
        assert np.array_equal(worker.env.game_seeds, old.env.game_seeds)
    for a, b in zip(fresh.workers, resumed.workers, strict=True):
        assert not np.array_equal(a.env.game_seeds, b.env.game_seeds)
    # with the same weights and matches, the first session's first episodes and the resumed
    # session's differ (before: the resume replayed session 1's decks and exploration draws)
    first = _first_episodes(fresh.workers[0], resumed)
    again = _first_episodes(resumed.workers[0], resumed)
    assert first and again and first != again
    # ... while each session stays reproducible
    same = _first_episodes(make_worker(cfg, 0, session=1), resumed)
    assert same == again
    fresh.tb.close()
    resumed.tb.close()


# ------------------------------------------------------------------ issue 3: rates, eval


class _Clock:
    def __init__(self, t: float):
        self.t = t

    def monotonic(self) -> float:
        return self.t


def test_rates_and_eval_schedule_after_resume(run: Path, monkeypatch):
    clock = _Clock(100.0)
    # wall time is faked; CPU time (budget.max_cpu_s) stays the real one
    fake = types.SimpleNamespace(monotonic=clock.monotonic, process_time=time.process_time)
    monkeypatch.setattr(pbt.runner, "time", fake)
    monkeypatch.setattr(pbt.metrics, "time", fake)
    cfg = _cfg("eval.every_env_steps=1000", "logging.tb_every_s=5", "logging.progress_every_s=2")
    lines: list[str] = []
    runner = SerialRunner(cfg, run, resume=run, log=lines.append)
    logged: list[dict[str, float]] = []
    runner.log_scalars = lambda step, scalars: logged.append(scalars)  # type: ignore[method-assign]
    coord = runner.coord
    s0 = coord.env_steps
    assert s0 >= 2400

    # the evaluations up to the checkpoint ran before it: the next one is the next multiple
    nxt = (s0 // 1000 + 1) * 1000
    assert not runner.eval_due()
    coord.env_steps = nxt - 1
    assert not runner.eval_due()
    coord.env_steps = nxt
    assert runner.eval_due() and not runner.eval_due()
    coord.env_steps = s0

    runner.banner()  # the session's loop starts at t = 100
    lines.clear()
    # t = 102: a progress line (every 2 s) before any TensorBoard tick (every 5 s)
    clock.t = 102.0
    coord.env_steps += 1400
    runner.periodic()
    assert not logged
    assert len(lines) == 1 and "| 700 steps/s |" in lines[0], lines
    # t = 105: the first TensorBoard tick of the session: 3500 steps and 50 updates in 5 s,
    # not the whole run's steps over this session's time
    clock.t = 105.0
    coord.env_steps += 2100
    coord.updates[0] += 50
    runner.periodic()
    assert logged[-1]["perf/env_steps_per_s"] == pytest.approx(700.0)
    assert logged[-1]["perf/learner_updates_per_s"] == pytest.approx(10.0)
    assert "| 700 steps/s |" in lines[-1]  # 2100 steps in the 3 s since the previous line
    # t = 107, the end of the run (forced) with no step since the tick: no rate, not a 0;
    # the line shows the session's average (3500 steps / 7 s)
    clock.t = 107.0
    runner.periodic(force=True)
    assert "perf/env_steps_per_s" not in logged[-1]
    assert "perf/learner_updates_per_s" not in logged[-1]
    assert "| 500 steps/s |" in lines[-1]
    # a forced tick that did see steps: 300 steps in the 3 s since the previous tick; the
    # updates did not move, so they get no rate
    clock.t = 110.0
    coord.env_steps += 300
    runner.periodic(force=True)
    assert logged[-1]["perf/env_steps_per_s"] == pytest.approx(100.0)
    assert "perf/learner_updates_per_s" not in logged[-1]
    # an interval of ~0 measures nothing
    runner.periodic(force=True)
    assert "perf/env_steps_per_s" not in logged[-1]
    runner.tb.close()


def test_rate_meter_reports_a_stall_on_schedule():
    cfg = _cfg()
    coord = Coordinator(cfg.population, cfg.flow, cfg.learner.batch_size, cfg.xp_batch_size)
    coord.env_steps = 10_000  # restored counters
    metrics = RunMetrics(cfg.population.n_members, cfg.population.policy_ids, cfg.population.br)
    metrics.start_session(coord, now=50.0)
    coord.env_steps += 1200
    metrics.rates(coord, now=52.0)
    assert metrics.perf["perf/env_steps_per_s"] == pytest.approx(600.0)
    assert metrics.scalars(coord)["perf/env_steps_per_s"] == pytest.approx(600.0)
    # a scheduled tick over a real interval without steps is a stall: reported as 0
    metrics.rates(coord, now=54.0)
    assert metrics.perf["perf/env_steps_per_s"] == 0.0
    # an interval of ~0 is skipped and the next tick spans it
    coord.env_steps += 400
    metrics.rates(coord, now=54.0)
    assert "perf/env_steps_per_s" not in metrics.scalars(coord)
    metrics.rates(coord, now=56.0)
    assert metrics.perf["perf/env_steps_per_s"] == pytest.approx(200.0)
