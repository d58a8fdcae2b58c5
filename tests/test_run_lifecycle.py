"""The life of a run through the training CLI (serial runtime): one lock per run directory,
the final checkpoint written once and before the final evaluation, Ctrl-C that leaves a
checkpoint (and says so truthfully), a full disk, damaged checkpoints that a resume refuses
instead of silently going back, and a timeout on every Ray call of the driver."""

from __future__ import annotations

import ast
import contextlib
import errno
import io
import json
import os
import shutil
import signal
from pathlib import Path

import pytest
import torch
from helpers import signal_in_first_rollout

import pbt.checkpoint as ckpt_mod
import pbt.runner
from launch import hanabi_pool
from pbt.checkpoint import (
    MANIFEST,
    RunDirLock,
    latest_checkpoint,
    open_checkpoint,
    resume_checkpoint,
)
from pbt.runner import SerialRunner

REPO = Path(__file__).resolve().parent.parent
SMOKE = str(REPO / "configs" / "smoke.yaml")
# one loop iteration plays 2 workers x 8 games x 25 steps = 400 env steps
FAST = ["runtime=serial", "eval.games=2", "eval.figures=false", "eval.every_env_steps=0",
        "rollout.games_per_worker=8", "rollout.steps_per_call=25", "checkpoint.every_s=0"]


def _cli(*args: str | Path, sets: tuple[str, ...] = ()) -> int:
    argv = [str(a) for a in args]
    for item in sets:
        argv += ["--set", item]
    return hanabi_pool.main(argv)


def _fresh(logdir: Path, *sets: str) -> int:
    return _cli("--config", SMOKE, "--logdir", logdir, sets=(*FAST, *sets))


def _tree(root: Path) -> dict[str, bytes | str]:
    return {str(p.relative_to(root)): "dir" if p.is_dir() else p.read_bytes()
            for p in sorted(root.rglob("*"))}


def _ckpts(run: Path) -> list[str]:
    return sorted(p.name for p in (run / "checkpoints").iterdir() if not p.name == "LATEST")


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, str]:
    """Two iterations with a periodic checkpoint at each: ckpt-400 (periodic) and ckpt-800
    (final; before the fix the final state was written 2-3 times, ckpt-800+3 superseding a
    periodic ckpt-800)."""
    run = tmp_path_factory.mktemp("lifecycle") / "run"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert _fresh(run, "budget.total_env_steps=800", "checkpoint.every_s=0.001") == 0
    return run, out.getvalue()


@pytest.fixture
def run(trained, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(trained[0], dst)
    return dst


# ------------------------------------------------------------------ final checkpoint


def test_final_checkpoint_is_written_once_and_before_the_evaluation(trained):
    run, out = trained
    written = [line.split()[1] for line in out.splitlines() if line.startswith("checkpoint /")]
    assert [Path(p).name for p in written] == ["ckpt-000000000400", "ckpt-000000000800"], out
    assert _ckpts(run) == ["ckpt-000000000400", "ckpt-000000000800"]
    final = open_checkpoint(latest_checkpoint(run))
    assert final.meta["final"] is True and final.meta["env_steps"] == 800
    lines = out.splitlines()
    first_eval = next(i for i, line in enumerate(lines) if line.startswith("eval:"))
    final_line = next(i for i, line in enumerate(lines) if line.startswith(f"checkpoint {written[-1]} "))
    assert final_line < first_eval
    assert not (run / ".lock").exists()  # released at the end


def test_failing_final_evaluation_loses_nothing_and_releases_the_lock(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("evaluation blew up")

    monkeypatch.setattr(pbt.runner, "evaluation_report", broken)
    run = tmp_path / "run"
    with pytest.raises(RuntimeError, match="evaluation blew up"):
        _fresh(run, "budget.total_env_steps=400")
    meta = open_checkpoint(latest_checkpoint(run)).meta
    assert meta["final"] is True and meta["env_steps"] == 400
    assert not (run / ".lock").exists()
    RunDirLock(run).release()  # nobody holds it


def test_resuming_a_finished_run_writes_no_new_checkpoint(run, capsys):
    before = _tree(run / "checkpoints")
    assert _cli("--resume", run, sets=("budget.total_env_steps=800",)) == 0
    assert "is up to date (nothing changed since)" in capsys.readouterr().out
    assert _tree(run / "checkpoints") == before


# ------------------------------------------------------------------ lock


def test_second_run_in_a_locked_run_directory_is_refused(run, tmp_path, capsys):
    with RunDirLock(run):
        before = _tree(run)
        assert _cli("--resume", run, sets=("budget.total_env_steps=1200",)) == 2
        err = capsys.readouterr().err
        assert err == f"error: run directory {run} is in use by another run (pid {os.getpid()})\n"
        # the same through a checkpoint directory, and through the runner itself
        assert _cli("--resume", latest_checkpoint(run), sets=("budget.total_env_steps=1200",)) == 2
        assert "is in use by another run" in capsys.readouterr().err
        assert _fresh(run, "budget.total_env_steps=400") == 2
        assert capsys.readouterr().err.startswith(f"error: run directory {run} is in use")
        assert _tree(run) == before
    # released: the same resume now runs, and lets go at its end
    assert _cli("--resume", run, sets=("budget.total_env_steps=800",)) == 0
    assert not (run / ".lock").exists()


def test_runner_takes_the_lock_before_reading_a_checkpoint(run):
    from pbt.base.config import load_config
    from pbt.pool_config import PoolConfig

    cfg = load_config(PoolConfig, SMOKE, overrides=[*FAST, "budget.total_env_steps=800"])
    with RunDirLock(run), pytest.raises(ckpt_mod.RunDirInUse):
        SerialRunner(cfg, run, resume=run, log=lambda m: None)
    runner = SerialRunner(cfg, run, resume=run, log=lambda m: None)
    with pytest.raises(ckpt_mod.RunDirInUse):
        RunDirLock(run)
    runner.release()
    runner.tb.close()
    RunDirLock(run).release()


# ------------------------------------------------------------------ Ctrl-C


def _interrupt_in_first_rollout(monkeypatch, times: int = 1) -> None:
    """Ctrl-C `times` times while the first loop iteration's first worker plays."""
    signal_in_first_rollout(monkeypatch, signal.SIGINT, times)


def test_ctrl_c_before_any_checkpoint_writes_one_that_resumes(tmp_path, monkeypatch, capsys):
    _interrupt_in_first_rollout(monkeypatch)
    run = tmp_path / "run"
    assert _fresh(run, "budget.total_env_steps=4000") == 130
    out, err = capsys.readouterr()
    assert "interrupt: stopping after the current step to write a checkpoint" in out
    ckpt = resume_checkpoint(run, hashes=True)
    meta = open_checkpoint(ckpt).meta
    assert meta["env_steps"] == 400 and meta["final"] is False
    assert err == (f"interrupted: checkpoint {ckpt} (env step 400) is complete; continue with "
                   f"--resume {run}\n")
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
    assert not (run / ".lock").exists()
    monkeypatch.undo()
    assert _cli("--resume", run, sets=("budget.total_env_steps=400",)) == 0
    assert open_checkpoint(latest_checkpoint(run)).meta["resumes"] == 1


@pytest.mark.parametrize("during_write", [1, 2])
def test_further_ctrl_c_while_the_checkpoint_is_written(tmp_path, monkeypatch, capsys, during_write):
    """One more Ctrl-C during the write is answered and the write goes on; the next aborts it,
    and the message says that nothing was saved."""
    _interrupt_in_first_rollout(monkeypatch)
    real = ckpt_mod.StagedCheckpoint.save_state

    def save_state(self, name, obj):
        if name == "coordinator":
            for _ in range(during_write):
                os.kill(os.getpid(), signal.SIGINT)
        return real(self, name, obj)

    monkeypatch.setattr(ckpt_mod.StagedCheckpoint, "save_state", save_state)
    run = tmp_path / "run"
    assert _fresh(run, "budget.total_env_steps=4000") == 130
    out, err = capsys.readouterr()
    assert "interrupt: a checkpoint is being written; Ctrl-C once more aborts it" in out
    if during_write == 1:
        assert open_checkpoint(latest_checkpoint(run)).meta["env_steps"] == 400
        assert err.startswith("interrupted: checkpoint ")
    else:
        assert os.listdir(run / "checkpoints") == []  # the staging directory went too
        assert err == ("interrupted before the first checkpoint was written: there is nothing "
                       "to resume; start the run again\n")


def test_second_ctrl_c_in_the_loop_stops_at_once(tmp_path, monkeypatch, capsys):
    _interrupt_in_first_rollout(monkeypatch, times=2)
    run = tmp_path / "run"
    assert _fresh(run, "budget.total_env_steps=4000") == 130
    assert "nothing to resume" in capsys.readouterr().err
    assert os.listdir(run / "checkpoints") == []
    assert not (run / ".lock").exists()


# ------------------------------------------------------------------ full disk


def test_full_disk_during_the_checkpoint_is_one_line(tmp_path, monkeypatch, capsys):
    def no_space(obj, path, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ckpt_mod.torch, "save", no_space)
    run = tmp_path / "run"
    assert _fresh(run, "budget.total_env_steps=400") == 2
    err = capsys.readouterr().err
    assert err == (f"error: checkpoint write failed at {run / 'checkpoints' / 'ckpt-000000000400'} "
                   "(coordinator.pt): No space left on device; no earlier checkpoint exists\n")
    assert os.listdir(run / "checkpoints") == []
    assert not (run / ".lock").exists()


# ------------------------------------------------------------------ damaged checkpoints


def _damage_manifest(ckpt: Path) -> None:
    (ckpt / MANIFEST).write_text((ckpt / MANIFEST).read_text()[:50])


def _damage_file(ckpt: Path) -> None:
    data = bytearray((ckpt / "learner_1.pt").read_bytes())
    data[len(data) // 2] ^= 1  # same size: only the sha256 tells
    (ckpt / "learner_1.pt").write_bytes(bytes(data))


def _unsafe_state(ckpt: Path) -> None:
    torch.save({"x": Path("/")}, ckpt / "store.pt")  # a pickled object, manifest updated to match
    manifest = json.loads((ckpt / MANIFEST).read_text())
    entry = manifest["files"]["store"]
    entry["size"], entry["sha256"] = (ckpt / "store.pt").stat().st_size, ckpt_mod._sha256(ckpt / "store.pt")
    (ckpt / MANIFEST).write_text(json.dumps(manifest))


@pytest.mark.parametrize("damage, what", [
    (lambda c: (c / MANIFEST).unlink(), "manifest.json is missing"),
    (_damage_manifest, "manifest.json is not valid JSON"),
    (lambda c: (c / "coordinator.pt").unlink(), "file 'coordinator.pt' is missing"),
    (_damage_file, "file 'learner_1.pt' is corrupted"),
    (_unsafe_state, "file 'store.pt' cannot be loaded safely"),
])
def test_resume_refuses_a_damaged_newest_checkpoint(run, capsys, damage, what):
    newest, older = run / "checkpoints" / "ckpt-000000000800", run / "checkpoints" / "ckpt-000000000400"
    damage(newest)
    before = _tree(run)
    assert _cli("--resume", run, sets=("budget.total_env_steps=1200",)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and what in err
    assert str(newest) in err
    assert err.endswith(f"the newest intact older checkpoint is {older}: resume from it with "
                        f"--resume {older}\n")
    assert _tree(run) == before


def test_explicit_resume_past_a_damaged_checkpoint_keeps_it(run, capsys):
    damaged, older = run / "checkpoints" / "ckpt-000000000800", run / "checkpoints" / "ckpt-000000000400"
    (damaged / MANIFEST).unlink()
    kept = _tree(damaged)
    assert _cli("--resume", older, sets=("budget.total_env_steps=800",)) == 0
    out = capsys.readouterr().out
    assert f"warning: checkpoint {damaged}: manifest.json is missing" in out and "left in place" in out
    assert _tree(damaged) == kept  # untouched: not deleted as superseded by the new ckpt-800
    names = _ckpts(run)
    assert names[:2] == ["ckpt-000000000400", "ckpt-000000000800"] and len(names) == 3
    assert names[2].startswith("ckpt-000000000800+")  # the same tag again, under a new name
    # the new checkpoint is the newest: a plain resume takes it
    assert resume_checkpoint(run, hashes=True).name == names[2]


def test_manifest_entry_pointing_at_another_runs_file_is_refused(run, tmp_path, capsys):
    other = tmp_path / "other"
    shutil.copytree(run, other)
    newest = run / "checkpoints" / "ckpt-000000000800"
    foreign = other / "checkpoints" / "ckpt-000000000400" / "learner_0.pt"
    manifest = json.loads((newest / MANIFEST).read_text())
    manifest["files"]["learner_0"].update(path=str(foreign), size=foreign.stat().st_size,
                                          sha256=ckpt_mod._sha256(foreign))
    (newest / MANIFEST).write_text(json.dumps(manifest))
    assert _cli("--resume", newest, sets=("budget.total_env_steps=1200",)) == 2
    err = capsys.readouterr().err
    assert "entry 'learner_0'" in err and str(foreign) in err and err.count("\n") == 1


# ------------------------------------------------------------------ Ray call timeouts

# ray.get calls without a timeout, each with the reason it needs none.
RAY_GET_EXEMPT = {
    "_ReplayProxy.sample": "inside a learner actor: the driver's timeout on its call covers it",
    "_ReplayProxy.forget_after": "inside a learner actor: the driver's timeout on its call covers it",
    "_StoreProxy.put": "inside a learner actor: the driver's timeout on its call covers it",
    "_StoreProxy.newer_than": "inside a learner actor: the driver's timeout on its call covers it",
    "RolloutActor.run": "inside an actor: the driver's timeout on the call covers it",
    "RolloutActor.flush": "inside an actor: the driver's timeout on the call covers it",
    "RayRunner._wait_placed": "refs that ray.wait returned ready",
    "RayRunner._handle": "a ref that ray.wait returned ready",
    "Supervisor.dead": "refs that ray.wait returned ready",
}
RAY_DRIVER_FILES = ("ray_runtime.py", "ray_actors.py", "supervisor.py")


def _ray_gets(tree: ast.Module) -> list[tuple[str, int, bool]]:
    found = []

    def visit(node: ast.AST, where: list[str]) -> None:
        for child in ast.iter_child_nodes(node):
            name = where
            if isinstance(child, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                name = [*where, child.name]
            if (isinstance(child, ast.Call) and isinstance(child.func, ast.Attribute)
                    and child.func.attr == "get" and isinstance(child.func.value, ast.Name)
                    and child.func.value.id == "ray"):
                found.append((".".join(where[:2]), child.lineno,
                              any(k.arg == "timeout" for k in child.keywords)))
            visit(child, name)

    visit(tree, [])
    return found


def test_every_ray_get_of_the_driver_has_a_timeout():
    calls = []
    for name in RAY_DRIVER_FILES:
        source = (REPO / "pbt" / name).read_text()
        found = _ray_gets(ast.parse(source))
        assert len(found) == source.count("ray.get("), f"{name}: a ray.get call the AST walk did not see"
        calls += found
    missing = [f"{where} (line {line})" for where, line, timed in calls
               if not timed and where not in RAY_GET_EXEMPT]
    assert not missing, f"ray.get without timeout=: {missing}"
    # the walk finds what it should: the finish/rebuild calls are seen, with their timeouts
    seen = {where for where, _, timed in calls if timed}
    assert {"RayRunner.finish_learners", "RayRunner.evaluation", "RayRunner.summary",
            "Supervisor.rebuild_learner", "Supervisor.wait_restarted",
            "RayRunner.learner_states", "RayRunner.store_state"} <= seen
    # every exemption still names a call that exists
    assert set(RAY_GET_EXEMPT) <= {where for where, _, _ in calls}
