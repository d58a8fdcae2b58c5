"""Hostile inputs, round 2 (issue 18 part A): nothing is lost and every refusal is one line.

A fresh run never goes into a directory that holds a run (and pruning never touches another
run's checkpoints); SIGTERM and SIGHUP stop a run the way Ctrl-C does; every path a run
writes is checked before anything is built; YAML alias bombs and deep nesting are refused
fast; crafted checkpoints are checked against the config and the machine before anything is
allocated; numbers without a sane bound are refused when the config loads; a full disk
under TensorBoard still gets a checkpoint tried.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import signal_in_first_rollout

from launch import hanabi_pool
from pbt.checkpoint import CheckpointWriter, latest_checkpoint, open_checkpoint, resume_checkpoint

REPO = Path(__file__).resolve().parent.parent
SMOKE = REPO / "configs" / "smoke.yaml"
# one loop iteration plays 2 workers x 8 games x 25 steps = 400 env steps
FAST = ["runtime=serial", "eval.games=2", "eval.figures=false", "eval.every_env_steps=0",
        "rollout.games_per_worker=8", "rollout.steps_per_call=25", "checkpoint.every_s=0"]


def _argv(*args: str | Path, sets: tuple[str, ...] = ()) -> list[str]:
    argv = [str(a) for a in args]
    for item in (*FAST, *sets):
        argv += ["--set", item]
    return argv


def _fresh_argv(logdir: Path, *sets: str) -> list[str]:
    return _argv("--config", SMOKE, "--logdir", logdir, sets=sets)


def refused(argv: list, capsys, started: bool = False) -> str:
    """The CLI refuses: exit 2, one stderr line, no traceback, nothing on stdout (`started`:
    only the "config ..." line, printed before the runner checks a resume's states)."""
    code = hanabi_pool.main([str(a) for a in argv])
    out = capsys.readouterr()
    assert code == 2, (out.out, out.err)
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), out.err
    if started:
        assert out.out.startswith("config ") and out.out.count("\n") == 1, out.out
    else:
        assert out.out == "", out.out  # nothing started: not even the "config ..." line
    return lines[0]


def _tree(root: Path) -> dict[str, bytes | str]:
    return {str(p.relative_to(root)): "dir" if p.is_dir() else p.read_bytes()
            for p in sorted(root.rglob("*"))}


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished one-iteration run: config.yaml, tb/, checkpoints/ckpt-000000000400."""
    run = tmp_path_factory.mktemp("round2") / "run"
    with contextlib.redirect_stdout(io.StringIO()):
        assert hanabi_pool.main(_fresh_argv(run, "budget.total_env_steps=400")) == 0
    return run


@pytest.fixture
def run(finished, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(finished, dst)
    return dst


# ------------------------------------------------------------------ A1. a fresh run into a run


def test_fresh_run_into_a_finished_run_is_refused_and_changes_nothing(run, capsys):
    before = _tree(run)
    msg = refused(_fresh_argv(run, "budget.total_env_steps=400", "checkpoint.keep=1"), capsys)
    assert msg == (f"error: --logdir {run} already holds a run (config.yaml, 1 checkpoint(s) in "
                   f"checkpoints/, TensorBoard events in tb/): continue it with --resume {run}, "
                   "or choose another --logdir")
    assert _tree(run) == before


def test_fresh_run_into_the_start_of_a_run_is_refused(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("name: other\n")
    msg = refused(_fresh_argv(run, "budget.total_env_steps=400"), capsys)
    assert "already holds the start of a run that wrote no checkpoint (config.yaml)" in msg
    assert (run / "config.yaml").read_text() == "name: other\n"


def test_fresh_run_into_an_empty_or_stale_directory_runs(tmp_path, capsys):
    # empty directories and a lock file left by a killed run are not a run
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "tb").mkdir()
    (run / ".lock").write_text("12345\n")
    assert hanabi_pool.main(_fresh_argv(run, "budget.total_env_steps=400")) == 0
    assert latest_checkpoint(run) is not None and not (run / ".lock").exists()


def test_resume_into_a_directory_holding_another_run_is_refused(run, tmp_path, capsys):
    other = tmp_path / "other"
    shutil.copytree(run, other)
    before = _tree(other)
    msg = refused(_argv("--resume", run, "--logdir", other, sets=("budget.total_env_steps=800",)),
                  capsys)
    assert msg.startswith(f"error: --logdir {other} already holds another run (")
    assert _tree(other) == before


def test_runner_refuses_a_fresh_run_into_a_run_directory(run):
    from pbt.base.config import load_config
    from pbt.pool_config import PoolConfig
    from pbt.preflight import InputError
    from pbt.runner import SerialRunner

    cfg = load_config(PoolConfig, SMOKE, overrides=[*FAST, "budget.total_env_steps=400"])
    before = _tree(run)
    with pytest.raises(InputError, match="already holds a run"):
        SerialRunner(cfg, run, log=lambda m: None)
    assert _tree(run) == before


def _commit(writer: CheckpointWriter, tag: str) -> Path:
    with writer.begin(tag) as stage:
        stage.save_state("x", {"v": 1})
        return stage.commit(config={"a": 1}, meta={})


def test_pruning_never_deletes_another_runs_checkpoints(tmp_path):
    root = tmp_path / "checkpoints"
    mine_a = CheckpointWriter(root, keep=1, log=lambda m: None, run_id="a")
    a100 = _commit(mine_a, "000100")
    a200 = _commit(mine_a, "000200")  # keep=1: a's ckpt-000100 goes
    assert not a100.exists() and a200.exists()
    other = CheckpointWriter(root, keep=1, log=lambda m: None, run_id="b")
    b200 = _commit(other, "000200")  # the same tag again, and beyond keep: a's stays
    b300 = _commit(other, "000300")  # b prunes its own older one only
    assert a200.exists() and not b200.exists() and b300.exists()
    assert open_checkpoint(a200).manifest["run"] == "a"
    assert open_checkpoint(b300).manifest["run"] == "b"


def test_a_resumed_run_keeps_its_run_id_and_prunes_its_own(run):
    first = latest_checkpoint(run)
    run_id = open_checkpoint(first).manifest["run"]
    assert isinstance(run_id, str) and len(run_id) == 16
    with contextlib.redirect_stdout(io.StringIO()):
        assert hanabi_pool.main(_argv("--resume", run, sets=("budget.total_env_steps=1200",
                                                            "checkpoint.keep=1"))) == 0
    assert not first.exists()  # its own: pruned beyond keep
    assert open_checkpoint(latest_checkpoint(run)).manifest["run"] == run_id


# ------------------------------------------------------------------ A2. SIGTERM and SIGHUP


def _signal_in_first_rollout(monkeypatch, sig: int, times: int = 1) -> None:
    signal_in_first_rollout(monkeypatch, sig, times)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_checkpoint_like_ctrl_c(tmp_path, monkeypatch, capsys, sig):
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    _signal_in_first_rollout(monkeypatch, sig)
    run = tmp_path / "run"
    assert hanabi_pool.main(_fresh_argv(run, "budget.total_env_steps=4000")) == 128 + sig
    out, err = capsys.readouterr()
    name = signal.Signals(sig).name
    assert f"interrupt: stopping after the current step to write a checkpoint ({name} received)" in out
    ckpt = resume_checkpoint(run, hashes=True)
    assert open_checkpoint(ckpt).meta["env_steps"] == 400
    assert err == (f"interrupted: checkpoint {ckpt} (env step 400) is complete; continue with "
                   f"--resume {run}\n")
    assert not (run / ".lock").exists()
    assert {s: signal.getsignal(s) for s in handlers} == handlers  # all put back


def test_a_second_sigterm_stops_at_once(tmp_path, monkeypatch, capsys):
    _signal_in_first_rollout(monkeypatch, signal.SIGTERM, times=2)
    run = tmp_path / "run"
    assert hanabi_pool.main(_fresh_argv(run, "budget.total_env_steps=4000")) == 128 + signal.SIGTERM
    assert "nothing to resume" in capsys.readouterr().err
    assert os.listdir(run / "checkpoints") == [] and not (run / ".lock").exists()


def test_sigterm_before_the_loop_releases_the_lock(tmp_path, monkeypatch, capsys):
    """While the runner is built, SIGTERM interrupts like Ctrl-C (no traceback, lock gone)."""
    import pbt.runner

    real = pbt.runner.make_worker

    def make_worker(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        return real(*args, **kwargs)

    monkeypatch.setattr(pbt.runner, "make_worker", make_worker)
    run = tmp_path / "run"
    assert hanabi_pool.main(_fresh_argv(run, "budget.total_env_steps=4000")) == 128 + signal.SIGTERM
    err = capsys.readouterr().err
    assert err == ("interrupted before the first checkpoint was written: there is nothing to "
                   "resume; start the run again\n")
    assert not (run / ".lock").exists()


def test_sigterm_to_a_real_process_writes_a_checkpoint(tmp_path):
    """The CLI as `timeout` or SLURM meets it: a separate process, SIGTERM once it trains."""
    run = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, str(REPO / "launch" / "hanabi_pool.py"),
                             *_fresh_argv(run, "budget.total_env_steps=100000000",
                                          "logging.progress_every_s=0.001")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            cwd=REPO)
    try:
        assert proc.stdout is not None
        started = False
        for line in proc.stdout:  # the banner comes right before the loop, then progress lines
            if started:
                break  # the first progress line: the loop runs
            started = line.startswith("checkpoints: ")
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 128 + signal.SIGTERM, err
    ckpt = resume_checkpoint(run, hashes=True)
    assert err == (f"interrupted: checkpoint {ckpt} (env step "
                   f"{open_checkpoint(ckpt).meta['env_steps']}) is complete; continue with "
                   f"--resume {run}\n")
    assert "Traceback" not in err and not (run / ".lock").exists()


# ------------------------------------------------------------------ A4. every path, up front


def _unwritable_dir(path: Path) -> None:
    """`path` becomes a directory this process cannot create files in (root writes through
    permissions: a link to a /proc directory, which takes no new files even from root)."""
    if os.geteuid() != 0:
        path.mkdir(exist_ok=True)
        path.chmod(0o500)
    else:
        if path.is_dir():
            path.rmdir()
        path.symlink_to("/proc/1")


@pytest.mark.parametrize("part, make, what", [
    ("checkpoints", lambda p: p.write_text("x"), "exists and is not a directory"),
    ("tb", lambda p: p.write_text("x"), "exists and is not a directory"),
    ("checkpoints", _unwritable_dir, "cannot write there"),
    ("tb", _unwritable_dir, "cannot write there"),
    ("config.yaml", lambda p: p.mkdir(), "must be the run's config file, but it is a directory"),
    (".lock", lambda p: p.mkdir(), "must be the run's lock file, but it is a directory"),
    ("checkpoints/LATEST", lambda p: p.mkdir(parents=True), "is a directory, not the name of"),
])
def test_unusable_run_parts_are_one_line_before_anything_is_built(tmp_path, capsys, part, make,
                                                                   what):
    run = tmp_path / "run"
    run.mkdir()
    make(run / part)
    try:
        before = _tree(run) if part not in ("checkpoints", "tb") or (run / part).is_file() else None
        msg = refused(_fresh_argv(run, "budget.total_env_steps=400"), capsys)
        assert msg.startswith(f"error: --logdir {run}: ") and what in msg, msg
        if before is not None:
            assert _tree(run) == before
    finally:
        if (run / part).is_dir() and not (run / part).is_symlink():
            (run / part).chmod(0o700)


@pytest.mark.parametrize("part", ["checkpoints", "tb"])
def test_resume_with_an_unwritable_run_part_is_one_line(run, capsys, monkeypatch, part):
    from pbt import preflight

    if part == "tb":
        shutil.rmtree(run / "tb")
        (run / "tb").write_text("x")
    elif os.geteuid() != 0:
        (run / "checkpoints").chmod(0o500)
    else:  # root writes through permissions: the file system refuses, as a read-only mount does
        real = preflight.tempfile.mkstemp

        def read_only(*args, **kwargs):
            if Path(kwargs.get("dir", "")) == run / "checkpoints":
                raise OSError(30, os.strerror(30))  # EROFS
            return real(*args, **kwargs)

        monkeypatch.setattr(preflight.tempfile, "mkstemp", read_only)
    try:
        msg = refused(_argv("--resume", run, sets=("budget.total_env_steps=800",)), capsys)
        assert msg.startswith(f"error: --logdir {run}: {run / part}: ")
    finally:
        (run / "checkpoints").chmod(0o700)


# ------------------------------------------------------------------ A3. YAML bombs


def _billion_laughs(levels: int = 9) -> str:
    text = "a: &a [lol, lol, lol, lol, lol, lol, lol, lol, lol]\n"
    for i in range(1, levels):
        prev, cur = chr(ord("a") + i - 1), chr(ord("a") + i)
        text += f"{cur}: &{cur} [" + ", ".join([f"*{prev}"] * 9) + "]\n"
    return text + f"name: *{chr(ord('a') + levels - 1)}\n"


def test_an_alias_bomb_is_one_line_at_once(tmp_path, capsys):
    import resource

    path = tmp_path / "bomb.yaml"
    path.write_text(_billion_laughs())
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    msg = refused(["--config", path, "--logdir", tmp_path / "run"], capsys)
    assert msg == (f"error: --config {path}: the YAML holds more than 100000 values once its "
                   "aliases are expanded (the collection at line 6 alone); a config holds a few "
                   "hundred")
    # bounded memory: the 10^9 values were never built (peak RSS grew by < 50 MB)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before < 50 * 1024
    assert not (tmp_path / "run").exists()


def test_legitimate_aliases_below_the_bound_still_load():
    from pbt.base.config import MAX_YAML_VALUES, parse_yaml

    # 4 levels: 9^4 = 6561 leaves, far below the bound, built in full
    data = parse_yaml(_billion_laughs(4).replace("name:", "x:"))
    assert len(data["x"]) == 9 and len(data["x"][0][0][0]) == 9
    assert 9**4 < MAX_YAML_VALUES < 9**6


def test_a_value_that_contains_itself_is_refused():
    from pbt.base.config import ConfigError, parse_yaml

    with pytest.raises(ConfigError, match=r"^an alias refers to the collection it is inside "
                                          r"\(line 1\)"):
        parse_yaml("z: &r [1, *r]\n")
    with pytest.raises(ConfigError, match="an alias refers to the collection it is inside"):
        parse_yaml("z: &r {a: {b: *r}}\n")


@pytest.mark.parametrize("text", [
    "x: " + "[" * 3000 + "]" * 3000 + "\n",
    "x:\n" + "".join("  " * i + f"k{i}:\n" for i in range(1, 3000)) + "  " * 3000 + "1\n",
])
def test_deep_nesting_in_a_file_is_one_line(tmp_path, capsys, text):
    path = tmp_path / "deep.yaml"
    path.write_text(text)
    msg = refused(["--config", path, "--logdir", tmp_path / "run"], capsys)
    assert msg.startswith(f"error: --config {path}: nested more than 64 levels deep (at line ")


def test_deep_nesting_in_a_set_value_is_one_line(tmp_path, capsys):
    msg = refused(["--config", SMOKE, "--logdir", tmp_path / "run",
                   "--set", "name=" + "[" * 3000 + "]" * 3000], capsys)
    assert msg.startswith("error: name: nested more than 64 levels deep (at line 1, column 65)")


def test_error_messages_show_a_short_value():
    from pbt.base.config import ConfigError, load_config
    from pbt.pool_config import PoolConfig

    with pytest.raises(ConfigError) as info:
        load_config(PoolConfig, {"name": [["x" * 1000] * 100] * 100})
    assert len(str(info.value)) < 300 and str(info.value).startswith("name: expected str, got [[")


def test_a_deeply_nested_manifest_is_one_line(run):
    from pbt.checkpoint import CheckpointError, read_manifest

    ckpt = latest_checkpoint(run)
    (ckpt / "manifest.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(CheckpointError, match="manifest.json is nested too deeply"):
        read_manifest(ckpt)


# ------------------------------------------------------------------ A5. crafted checkpoints


def _resign(ckpt: Path, name: str | None = None, meta: dict | None = None) -> None:
    """Re-sign the manifest after tampering: file `name`'s size and sha256, and/or new meta."""
    import json

    import pbt.checkpoint as ckpt_mod

    manifest = json.loads((ckpt / "manifest.json").read_text())
    if name is not None:
        entry = manifest["files"][name]
        path = ckpt / entry["path"]
        entry["size"], entry["sha256"] = path.stat().st_size, ckpt_mod._sha256(path)
    if meta is not None:
        manifest["meta"].update(meta)
    (ckpt / "manifest.json").write_text(json.dumps(manifest))


def _resume_refused(run: Path, capsys) -> str:
    before = _tree(run)
    msg = refused(_argv("--resume", run, sets=("budget.total_env_steps=800",)), capsys,
                  started=True)
    assert _tree(run) == before
    return msg


def _rewrite_replay(ckpt: Path, change) -> None:
    import numpy as np

    path = ckpt / "replay_0.npz"
    with np.load(path, allow_pickle=False) as npz:
        state = {k: npz[k] for k in npz.files}
    change(state)
    np.savez(path, **state)
    _resign(ckpt, "replay_0.npz")


def _huge_npz(path: Path, n: int) -> None:
    """An .npz whose one member's header declares `n` float64s but holds no data."""
    import zipfile

    import numpy as np

    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                  "shape": (n,)})
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("sp/tree.npy", b"\x93NUMPY\x01\x00" + header.getvalue()[8:])


@pytest.mark.parametrize("craft, what", [
    (lambda c: ((c / "replay_0.npz").write_bytes(b"PK\x03\x04garbage" * 100),
                _resign(c, "replay_0.npz")), "not a readable replay state file"),
    (lambda c: _rewrite_replay(c, lambda s: s.update({"sp/capacity": s["sp/capacity"] + 1})),
     "sp/capacity is"),
    (lambda c: (_huge_npz(c / "replay_0.npz", 30 * 10**9 // 8), _resign(c, "replay_0.npz")),
     "its arrays declare 27.9 GiB, more than replay.capacity"),
    (lambda c: _rewrite_replay(c, lambda s: s.pop("sp/tree")),
     "its states do not fit this run's components"),
])
def test_crafted_replay_files_are_one_line_before_allocating(run, capsys, craft, what):
    ckpt = latest_checkpoint(run)
    craft(ckpt)
    msg = _resume_refused(run, capsys)
    assert what in msg, msg


def test_a_malformed_coordinator_state_is_one_line(run, capsys):
    import torch

    ckpt = latest_checkpoint(run)
    torch.save({"env_steps": 1}, ckpt / "coordinator.pt")
    _resign(ckpt, "coordinator")
    msg = _resume_refused(run, capsys)
    assert "coordinator.pt is not this run's coordinator state (KeyError: 'episodes')" in msg


@pytest.mark.parametrize("key, value, want", [
    ("elapsed_s", float("nan"), "a finite number of seconds >= 0"),
    ("elapsed_s", -5.0, "a finite number of seconds >= 0"),
    ("cpu_s", "1", "a finite number of seconds >= 0"),
    ("env_steps", "400", "an int >= 0"),
    ("resumes", -1, "an int >= 0"),
    ("replay_saved", 1, "true or false"),
    ("updates", [1], "a mapping of policy ids"),
])
def test_malformed_manifest_meta_is_one_line(run, capsys, key, value, want):
    ckpt = latest_checkpoint(run)
    _resign(ckpt, meta={key: value})
    msg = _resume_refused(run, capsys)
    assert f"manifest meta {key!r} is {value!r}, not {want}" in msg


def test_evaluate_checks_net_meta_before_building_the_network(tmp_path, capsys):
    import torch
    from helpers import write_run

    from launch import evaluate

    tiny = {"runtime": "serial", "env": {"colors": 2, "ranks": 2, "hand_size": 2,
                                         "max_information_tokens": 3},
            "network": {"ff_hidden": 8, "lstm_hidden": 8, "lstm_layers": 1},
            "learner": {"batch_size": 4}, "xp_batch_size": 4, "flow": {"warmup_episodes": 8},
            "replay": {"capacity": 16}, "population": {"n_members": 2, "train_br": False}}
    a, b = write_run(tmp_path / "a", {**tiny, "seed": 1}), write_run(tmp_path / "b", {**tiny, "seed": 2})
    ckpt = latest_checkpoint(a)
    path = ckpt / "learner_0.pt"
    state = torch.load(path, weights_only=True)
    state["net_meta"]["net_cfg"]["lstm_hidden"] = 200_000  # a 640 GB network if built
    torch.save(state, path)
    _resign(ckpt, "learner_0")
    code = evaluate.main([str(x) for x in ("--method", "m", a, b, "--games", "2",
                                           "--out", tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert "learner_0.pt net_meta declares a network whose " in err
    assert "which its stored weights do not hold" in err


# ------------------------------------------------------------------ A6. sane bounds


@pytest.mark.parametrize("key, value, want", [
    ("ray.learner_torch_threads", "100000", "must be <= 1024, got 100000"),
    ("learner.n_step", "100000", "must be <= 128 (longer than any game), got 100000"),
    ("learner.n_step", "1000000000000", "must be <= 128"),
    ("population.n_members", str(10**30), f"must fit in 64 bits, got {10**30}"),
    ("population.n_members", "100000", "must be <= 1024, got 100000"),
    ("signal.guess_reward", str(10**30), "must fit in 64 bits"),
    ("signal.guess_reward", "10000000", "must be <= 1000000, got 10000000"),
    ("seed", "-1", "must be in [0, 9223372036854775807], got -1"),
])
def test_numbers_without_a_sane_bound_are_one_line(tmp_path, capsys, key, value, want):
    msg = refused(["--config", SMOKE, "--logdir", tmp_path / "run", "--set", f"{key}={value}"],
                  capsys)
    assert msg.startswith(f"error: {key}: {want}"), msg
    assert not (tmp_path / "run").exists()


def test_evaluate_threads_are_bounded(capsys):
    from launch import evaluate

    with pytest.raises(SystemExit):
        evaluate.parse_args(["--method", "m", "x", "--threads", "100000"])
    assert "--threads: must be in [0, 1024], got 100000" in capsys.readouterr().err


# ------------------------------------------------------------------ A7. a full disk under TB


def _full_disk_at_tb(monkeypatch) -> None:
    """The event writer's disk fills up: every add_scalar after the first TB write fails."""
    import errno

    from torch.utils.tensorboard import SummaryWriter

    def no_space(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(SummaryWriter, "add_scalar", no_space)


def test_full_disk_under_tensorboard_tries_a_checkpoint_and_is_one_line(tmp_path, monkeypatch,
                                                                         capsys):
    _full_disk_at_tb(monkeypatch)
    run = tmp_path / "run"
    # logging.tb_every_s=0.001: TensorBoard is written at the end of the first iteration
    assert hanabi_pool.main(_fresh_argv(run, "budget.total_env_steps=4000",
                                        "logging.tb_every_s=0.001")) == 2
    err = capsys.readouterr().err
    ckpt = resume_checkpoint(run, hashes=True)
    assert open_checkpoint(ckpt).meta["env_steps"] == 400
    assert err == (f"error: TensorBoard events could not be written to {run / 'tb'}: No space left "
                   f"on device; checkpoint {ckpt} is complete: make room, then continue with "
                   f"--resume {run}\n")
    assert not (run / ".lock").exists()


def test_full_disk_under_tensorboard_and_checkpoints_is_one_line(tmp_path, monkeypatch, capsys):
    import errno

    import pbt.checkpoint as ckpt_mod

    _full_disk_at_tb(monkeypatch)

    def no_space(obj, path, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ckpt_mod.torch, "save", no_space)
    run = tmp_path / "run"
    assert hanabi_pool.main(_fresh_argv(run, "budget.total_env_steps=4000",
                                        "logging.tb_every_s=0.001")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "No space left on device; checkpoint write failed at " in err
    assert err.endswith("no earlier checkpoint exists\n")


def test_the_ray_logger_warns_once_and_goes_on(tmp_path, monkeypatch):
    from pbt.tb_logger import TBLogger

    _full_disk_at_tb(monkeypatch)
    lines: list[str] = []
    tb = TBLogger(tmp_path / "tb", on_error="warn", warn=lines.append)
    tb.scalars(1, {"a": 1.0})
    tb.scalars(2, {"a": 2.0})
    tb.close()
    assert lines == [f"warning: TensorBoard events could not be written to {tmp_path / 'tb'}: No "
                     "space left on device; the run goes on without TensorBoard"]


# ------------------------------------------------------------------ A8. smaller items


def test_an_empty_logdir_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    msg = refused(["--config", SMOKE, "--logdir", ""], capsys)
    assert msg == "error: --logdir: the path is empty; name a directory"
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("flag", ["--logdir", "--resume"])
def test_a_path_part_over_255_bytes_is_one_line(tmp_path, capsys, flag):
    long = tmp_path / ("x" * 300) / "run"
    msg = refused(["--config", SMOKE, flag, long], capsys)
    assert msg.startswith(f"error: {flag} ") and "a part of the path is 300 bytes long" in msg


def test_a_run_name_over_255_bytes_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    msg = refused(["--config", SMOKE, "--set", "name=" + "n" * 300], capsys)
    assert msg.startswith("error: --logdir runs/nnn") and "bytes long, more than the 255" in msg


def test_evaluate_out_over_255_bytes_is_one_line(tmp_path, capsys):
    from launch import evaluate

    out = tmp_path / ("o" * 300)
    code = evaluate.main(["--method", "m", str(tmp_path), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "a part of the path is 300 bytes long" in err


@pytest.mark.parametrize("name", ["a b", "a/b", "", ".hidden", "x" * 101])
def test_evaluate_method_names_that_would_clash_as_files_are_refused(capsys, name):
    from launch import evaluate

    with pytest.raises(SystemExit):
        evaluate.parse_args(["--method", name, "somewhere"])
    assert "a method name names its files" in capsys.readouterr().err


@pytest.mark.parametrize("item", ["=1", " =1", "a..b=1", ".=1"])
def test_a_set_that_names_no_key_is_one_line(tmp_path, capsys, item):
    msg = refused(["--config", SMOKE, "--logdir", tmp_path / "run", "--set", item], capsys)
    assert msg == (f"error: override {item!r} names no key; give KEY=VALUE, e.g. learner.lr=1e-4 "
                   f"(in {SMOKE})")


def test_ctrl_c_while_the_cli_imports_is_one_line(tmp_path):
    import time

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, str(REPO / "launch" / "hanabi_pool.py"),
                             "--config", str(SMOKE), "--logdir", str(tmp_path / "run")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    time.sleep(0.5)  # torch is loading (seconds); main() has not started
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGINT, err
    # on a machine that imports torch in under 0.5 s, main() has begun and says so itself
    assert err in ("interrupted while starting: nothing was read or written\n",
                   "interrupted before the first checkpoint was written: there is nothing to "
                   "resume; start the run again\n"), err


def test_one_more_ctrl_c_while_the_cli_reports_is_ignored(tmp_path, monkeypatch, capsys):
    _signal_in_first_rollout(monkeypatch, signal.SIGINT, times=2)  # the second stops at once
    real = hanabi_pool.interrupted

    def interrupted(logdir):
        os.kill(os.getpid(), signal.SIGINT)  # a third, quick one
        return real(logdir)

    monkeypatch.setattr(hanabi_pool, "interrupted", interrupted)
    run = tmp_path / "run"
    assert hanabi_pool.main(_fresh_argv(run, "budget.total_env_steps=4000")) == 130
    assert capsys.readouterr().err.endswith("nothing to resume; start the run again\n")
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


@pytest.mark.ray
@pytest.mark.slow  # ~90 s on 2 busy cores, most of it starting local Ray
def test_sigterm_stops_a_ray_run_with_a_checkpoint(tmp_path):
    """The Ray driver's loop stops on SIGTERM as on Ctrl-C (over Ray's own SIGTERM handler,
    which would exit at once): the calls in flight drain, a checkpoint is written."""
    pytest.importorskip("ray")
    from pbt.base.config import load_config
    from pbt.pool_config import PoolConfig
    from pbt.ray_runtime import RayRunner
    from pbt.runner import Interrupted

    cfg = load_config(PoolConfig, SMOKE, overrides=[
        "runtime=ray", "eval.games=2", "eval.figures=false", "eval.every_env_steps=0",
        "budget.total_env_steps=100000000", "checkpoint.every_s=0", "ray.local_num_cpus=4"])
    lines: list[str] = []
    runner = RayRunner(cfg, tmp_path / "run", log=lines.append)
    sent = []

    def term_once(r) -> None:
        if not sent and r.coord.env_steps > 0:
            sent.append(r.coord.env_steps)
            os.kill(os.getpid(), signal.SIGTERM)

    runner.on_tick.append(term_once)
    with pytest.raises(Interrupted) as info:
        runner.run()
    assert info.value.signum == signal.SIGTERM
    assert any("(SIGTERM received)" in line for line in lines), lines
    ckpt = resume_checkpoint(tmp_path / "run", hashes=True)
    assert open_checkpoint(ckpt).meta["env_steps"] >= sent[0]
    assert not (tmp_path / "run" / ".lock").exists()


def test_a_local_ray_that_does_not_start_is_one_line_and_leaves_nothing(tmp_path, monkeypatch,
                                                                        capsys):
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        pytest.skip("Ray already runs in this process")

    def timed_out(*args, **kwargs):
        raise TimeoutError("The current node timed out during startup.\nmore lines")

    monkeypatch.setattr(ray, "init", timed_out)
    run = tmp_path / "run"
    code = hanabi_pool.main([str(a) for a in ("--config", SMOKE, "--logdir", run,
                                              "--runtime", "ray")])
    err = capsys.readouterr().err
    assert code == 2 and err == ("error: local Ray did not start (TimeoutError: The current node "
                                 "timed out during startup.)\n")
    assert not run.exists()  # no config.yaml, checkpoints/ or lock left behind


def test_resume_may_change_the_env_backend(run, capsys):
    with contextlib.redirect_stdout(io.StringIO()):
        assert hanabi_pool.main(_argv("--resume", run, sets=("budget.total_env_steps=800",
                                                            "env.backend=python"))) == 0
    assert open_checkpoint(latest_checkpoint(run)).meta["env_steps"] == 800
