"""Checkpoints: exact round trips, crash safety, corruption detection, config checks."""

from __future__ import annotations

import collections
import errno
import json
import os
import random
import subprocess
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch

from pbt import checkpoint as ckpt_mod
from pbt.checkpoint import CheckpointError, CheckpointWriter, latest_checkpoint, open_checkpoint

CONFIG = {"learner": {"lr": 0.001, "batch": 32}, "env": {"players": 2},
          "logging": {"every": 10, "dir": "runs/a"}}


def assert_same(a, b, where="state"):
    """Slow reference equality: same types, dtypes, shapes and values, recursively."""
    assert type(a) is type(b), f"{where}: {type(a)} vs {type(b)}"
    if isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        assert torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, f"{where}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}"
        assert a.tobytes() == np.ascontiguousarray(b).tobytes(), where  # bit-exact, NaN included
    elif isinstance(a, np.generic):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), where
    elif isinstance(a, dict):
        assert list(a) == list(b), f"{where}: keys {list(a)} vs {list(b)}"
        for k in a:
            assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and a != a:
        assert b != b, where
    else:
        assert a == b, f"{where}: {a!r} vs {b!r}"


def write(root, tag, states=None, config=CONFIG, meta=None, keep=2):
    writer = CheckpointWriter(root, keep=keep)
    with writer.begin(tag) as stage:
        for name, obj in (states or {"s": {"x": 1}}).items():
            stage.save_state(name, obj)
        return stage.commit(config, meta if meta is not None else {"step": int(tag[-1])
                                                                   if tag[-1].isdigit() else 0})


def rewrite_manifest_entry(ckpt: Path, name: str) -> None:
    """Recompute size/sha256 of one entry, as a tamperer would, so only the content is bad."""
    manifest = json.loads((ckpt / "manifest.json").read_text())
    entry = manifest["files"][name]
    target = ckpt / entry["path"]
    entry["size"] = target.stat().st_size
    entry["sha256"] = ckpt_mod._sha256(target)
    (ckpt / "manifest.json").write_text(json.dumps(manifest))


# --------------------------------------------------------------------------- round trips


def test_round_trip_nested_state_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    base = torch.arange(100, dtype=torch.float32)
    state = {
        "tensors": {"f32": torch.randn(3, 4), "i64": torch.arange(5), "bool": torch.tensor([True, False]),
                    "view": base[10:13], "f64_scalar": torch.tensor(2.5, dtype=torch.float64)},
        "arrays": [rng.integers(0, 255, size=(4, 5), dtype=np.uint8),
                   rng.random((3,)) < 0.5,
                   rng.integers(-30000, 30000, size=(2, 3), dtype=np.int16),
                   rng.random((2, 2, 2)),                                       # float64
                   np.array([1.5, np.nan, -np.inf], dtype=np.float16),
                   np.array([2**32 - 1, 7], dtype=np.uint32),
                   np.array([2**64 - 1], dtype=np.uint64),
                   np.array([1 + 2j], dtype=np.complex64),
                   np.array(3.25),                                              # 0-d
                   np.zeros((0, 3), dtype=np.int8),                             # empty
                   np.arange(12, dtype=np.int32).reshape(3, 4).T,               # non-contiguous
                   np.array([1, 258], dtype=">i4")],                            # big-endian
        "np_scalars": (np.int64(-5), np.float32(0.1), np.bool_(True)),
        "ints": [0, -1, 2**200, -(2**100)],
        "misc": {"f": 0.1, "nan": float("nan"), "s": "ß", "b": False, "none": None, 3: "int key"},
        "empty": {"list": [], "tuple": (), "dict": {}},
    }
    ckpt = write(tmp_path, "a", {"state": state})
    loaded = open_checkpoint(ckpt).load_state("state")
    assert_same(state["arrays"][10], loaded["arrays"][10])
    expected = dict(state)
    expected["tensors"] = dict(state["tensors"], view=base[10:13].clone())
    assert_same(expected, loaded)
    # The view was saved alone, not its 100-element base storage.
    assert loaded["tensors"]["view"].untyped_storage().nbytes() == 3 * 4
    assert loaded["arrays"][0].flags.writeable


def test_rng_states_restore_the_same_streams(tmp_path):
    gen = np.random.default_rng(1234)
    gen.random(17)
    torch.manual_seed(7)
    torch.rand(3)
    random.seed(99)
    random.random()
    state = {"numpy": gen.bit_generator.state, "torch": torch.get_rng_state(),
             "python": random.getstate()}
    want_np, want_torch, want_py = gen.random(5), torch.rand(5), [random.random() for _ in range(5)]

    loaded = open_checkpoint(write(tmp_path, "a", {"rng": state})).load_state("rng")
    restored = np.random.default_rng()
    restored.bit_generator.state = loaded["numpy"]
    torch.set_rng_state(loaded["torch"])
    random.setstate(loaded["python"])
    np.testing.assert_array_equal(restored.random(5), want_np)
    assert torch.equal(torch.rand(5), want_torch)
    assert [random.random() for _ in range(5)] == want_py


def _net():
    return torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.LayerNorm(8), torch.nn.Linear(8, 2))


def test_resume_continues_training_and_counters_exactly(tmp_path):
    torch.manual_seed(0)
    net, target = _net(), _net()
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    x = torch.randn(16, 4)

    def step(n, o):
        o.zero_grad()
        n(x).pow(2).mean().backward()
        o.step()

    for _ in range(3):
        step(net, opt)
    meta = {"learner_steps": 3, "frames": 2**40 + 1, "lr_now": 0.1 + 0.2, "per_member": [5, 6]}
    ckpt = write(tmp_path, "a", {"learner0": {"net": net.state_dict(), "target": target.state_dict(),
                                              "opt": opt.state_dict()}}, meta=meta)
    step(net, opt)  # the uninterrupted run's 4th step

    reader = open_checkpoint(tmp_path)  # the run's checkpoints root resolves to the latest
    state = reader.load_state("learner0")
    assert isinstance(state["net"], collections.OrderedDict)
    assert state["net"]._metadata == net.state_dict()._metadata
    net2, target2 = _net(), _net()
    net2.load_state_dict(state["net"])
    target2.load_state_dict(state["target"])
    opt2 = torch.optim.Adam(net2.parameters(), lr=1e-2)
    opt2.load_state_dict(state["opt"])
    step(net2, opt2)
    for p, q in zip(net.parameters(), net2.parameters(), strict=True):
        assert torch.equal(p, q)
    assert_same(reader.meta, meta)
    assert reader.path == ckpt and reader.tag == "a"


def test_save_file_round_trip_and_verification(tmp_path):
    arr = np.arange(1000, dtype=np.int64)
    writer = CheckpointWriter(tmp_path)
    with writer.begin("a") as stage:
        stage.save_file("replay/buffer0.npz", lambda p: np.savez(p, data=arr))
        path = stage.commit(CONFIG, {})
    reader = open_checkpoint(path)
    with np.load(reader.file("replay/buffer0.npz")) as z:
        np.testing.assert_array_equal(z["data"], arr)
    with pytest.raises(CheckpointError, match="written by save_file"):
        reader.load_state("replay/buffer0.npz")
    with pytest.raises(CheckpointError, match="no entry 'nope'"):
        reader.file("nope")

    with writer.begin("b") as stage, pytest.raises(CheckpointError, match="did not create"):
        stage.save_file("x.bin", lambda p: None)


def test_unsupported_values_are_refused_at_save_naming_where(tmp_path):
    @dataclass
    class Rec:
        a: int = 1

    stage = CheckpointWriter(tmp_path).begin("a")
    with pytest.raises(TypeError, match=r"s\['deep'\]\[1\]: cannot checkpoint a .*Rec.*dataclass"):
        stage.save_state("s", {"deep": [1, Rec()]})
    with pytest.raises(TypeError, match=r"s\[0\]: numpy dtype object"):
        stage.save_state("s", [np.array([None])])
    with pytest.raises(TypeError, match="reserved"):
        stage.save_state("s", {ckpt_mod._MARKER: 1})
    with pytest.raises(ValueError, match="not a valid name"):
        stage.save_state("../escape", {})
    stage.save_state("s", {"ok": 1})  # the failed attempts claimed no name
    with pytest.raises(ValueError, match="already saved"):
        stage.save_state("s", {})
    stage.abort()
    with pytest.raises(ValueError, match="keep"):
        CheckpointWriter(tmp_path, keep=0)
    with pytest.raises(ValueError, match="tag"):
        CheckpointWriter(tmp_path).begin("a/b")


# --------------------------------------------------------------------------- crash safety


def test_exception_before_commit_keeps_previous_latest(tmp_path):
    first = write(tmp_path, "a", {"s": {"v": 1}})
    writer = CheckpointWriter(tmp_path)
    with pytest.raises(KeyError), writer.begin("b") as stage:
        stage.save_state("s", {"v": 2})
        raise KeyError("the driver crashed while gathering state")
    assert latest_checkpoint(tmp_path) == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["LATEST", "ckpt-a"]
    assert open_checkpoint(tmp_path).load_state("s") == {"v": 1}


def test_non_json_meta_is_refused_and_keeps_previous_latest(tmp_path):
    first = write(tmp_path, "a")
    with pytest.raises(TypeError, match="config/meta must be JSON data"):
        write(tmp_path, "b", meta={"step": torch.tensor(3)})
    assert latest_checkpoint(tmp_path) == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["LATEST", "ckpt-a"]


def test_failure_inside_commit_before_rename_keeps_previous_latest(tmp_path, monkeypatch):
    first = write(tmp_path, "a", {"s": {"v": 1}})
    real_rename = os.rename

    def failing_rename(src, dst):
        if Path(dst).name == "ckpt-b":
            raise OSError("disk full (simulated)")
        return real_rename(src, dst)

    monkeypatch.setattr(ckpt_mod.os, "rename", failing_rename)
    with pytest.raises(CheckpointError, match=r"checkpoint write failed at .*ckpt-b \(rename into "
                                              r"place\): disk full \(simulated\); the previous "
                                              r"checkpoint .*ckpt-a is intact"):
        write(tmp_path, "b", {"s": {"v": 2}})
    assert (tmp_path / "LATEST").read_text().strip() == "ckpt-a"
    assert latest_checkpoint(tmp_path) == first
    assert not any(p.name.startswith(".staging-") for p in tmp_path.iterdir())


def test_failure_replacing_same_tag_restores_the_old_one(tmp_path, monkeypatch):
    write(tmp_path, "a", {"s": {"v": 1}})
    real_rename = os.rename

    def failing_rename(src, dst):
        if Path(src).name.startswith(".staging-"):
            raise OSError("simulated")
        return real_rename(src, dst)

    monkeypatch.setattr(ckpt_mod.os, "rename", failing_rename)
    with pytest.raises(CheckpointError, match="simulated"):
        write(tmp_path, "a", {"s": {"v": 2}})
    assert open_checkpoint(tmp_path).load_state("s") == {"v": 1}


def test_killed_process_leaves_staging_that_is_ignored_then_cleaned(tmp_path):
    first = write(tmp_path, "a", {"s": {"v": 1}})
    script = textwrap.dedent(f"""
        import os
        from pbt.checkpoint import CheckpointWriter
        stage = CheckpointWriter({str(tmp_path)!r}).begin("b")
        stage.save_state("s", {{"v": 2}})
        os._exit(9)   # killed before commit: no cleanup runs
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=Path(__file__).parents[1])
    assert proc.returncode == 9
    staging = [p for p in tmp_path.iterdir() if p.name.startswith(".staging-b-")]
    assert len(staging) == 1 and (staging[0] / "s.pt").is_file()
    assert latest_checkpoint(tmp_path) == first
    assert open_checkpoint(tmp_path).load_state("s") == {"v": 1}

    writer = CheckpointWriter(tmp_path)  # the resumed driver
    assert not staging[0].exists()
    live = writer.begin("c")  # this process's own live staging dir survives a cleanup
    assert writer.clean_stale() == [] and live.path.exists()
    live.abort()


def test_latest_falls_back_to_highest_seq_when_latest_file_is_gone(tmp_path):
    write(tmp_path, "a")
    second = write(tmp_path, "b")
    (tmp_path / "LATEST").unlink()
    assert latest_checkpoint(tmp_path) == second
    (tmp_path / "LATEST").write_text("ckpt-deleted\n")
    assert latest_checkpoint(tmp_path) == second


def test_latest_checkpoint_accepts_run_dir_root_and_ckpt_dir(tmp_path):
    assert latest_checkpoint(tmp_path / "missing") is None
    root = tmp_path / "checkpoints"
    assert latest_checkpoint(tmp_path) is None
    ckpt = write(root, "a")
    assert latest_checkpoint(tmp_path) == ckpt
    assert latest_checkpoint(root) == ckpt
    assert latest_checkpoint(ckpt) == ckpt
    assert open_checkpoint(tmp_path).path == ckpt
    (tmp_path / "other_run").mkdir()
    with pytest.raises(CheckpointError, match="no complete checkpoint under"):
        open_checkpoint(tmp_path / "other_run")
    with pytest.raises(CheckpointError, match="does not exist"):
        open_checkpoint(tmp_path / "missing")


def test_keep_prunes_oldest_never_the_new_one(tmp_path):
    paths = [write(tmp_path, f"step{i}", keep=2) for i in range(4)]
    assert [p.name for p in CheckpointWriter(tmp_path, keep=2).checkpoints()] == ["ckpt-step2", "ckpt-step3"]
    assert latest_checkpoint(tmp_path) == paths[-1]
    write(tmp_path, "step4", keep=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["LATEST", "ckpt-step4"]


def test_same_tag_is_replaced_and_becomes_latest(tmp_path):
    write(tmp_path, "a", {"s": {"v": 1}})
    write(tmp_path, "b", {"s": {"v": 2}})
    write(tmp_path, "a", {"s": {"v": 3}})  # resumed from an older checkpoint, same step again
    reader = open_checkpoint(tmp_path)
    assert reader.tag == "a" and reader.load_state("s") == {"v": 3} and reader.seq == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["LATEST", "ckpt-a+3", "ckpt-b"]
    write(tmp_path, "a", {"s": {"v": 4}})
    assert open_checkpoint(tmp_path).load_state("s") == {"v": 4}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["LATEST", "ckpt-a+4", "ckpt-b"]


_KILL_IN_COMMIT = """
import os, sys
import pbt.checkpoint as ck
point = sys.argv[2]
if point == "before_publish":
    ck.CheckpointWriter._publish = lambda self, final: os._exit(9)
else:  # after LATEST names the new one, before the superseded one is deleted
    ck.CheckpointWriter._delete = lambda self, old: os._exit(9)
stage = ck.CheckpointWriter(sys.argv[1], keep=1).begin("a")
stage.save_state("s", {"v": 2})
stage.commit(config={"x": 1}, meta={})
"""


@pytest.mark.parametrize("point", ["before_publish", "before_delete"])
def test_kill_while_superseding_a_tag_never_loses_a_checkpoint(tmp_path, point):
    """keep=1 and the same tag again: a kill at either step of the commit leaves a complete
    checkpoint, and the newest complete one is what the next reader and writer see."""
    write(tmp_path, "a", {"s": {"v": 1}}, keep=1)
    proc = subprocess.run([sys.executable, "-c", _KILL_IN_COMMIT, str(tmp_path), point],
                          cwd=Path(__file__).parents[1])
    assert proc.returncode == 9
    names = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".LATEST"))
    assert names == ["LATEST", "ckpt-a", "ckpt-a+2"]
    assert (tmp_path / "LATEST").read_text().strip() == (
        "ckpt-a" if point == "before_publish" else "ckpt-a+2")
    assert open_checkpoint(tmp_path).load_state("s") == {"v": 2}  # the newer, complete one
    CheckpointWriter(tmp_path, keep=1)  # the resumed driver's writer: cleans, loses nothing
    assert open_checkpoint(tmp_path).load_state("s") == {"v": 2}
    write(tmp_path, "b", {"s": {"v": 3}}, keep=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["LATEST", "ckpt-b"]


# --------------------------------------------------------------------------- corruption


@pytest.fixture
def good(tmp_path):
    return write(tmp_path, "a", {"learner0": {"w": torch.randn(64, 64)}, "other": {"x": 1}})


def test_truncated_file_is_named(good):
    f = good / "learner0.pt"
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=rf"file 'learner0.pt' is truncated: {len(data) // 2} "
                                              rf"bytes, the manifest says {len(data)}") as err:
        open_checkpoint(good)
    assert str(good) in str(err.value) and "other.pt" not in str(err.value)


def test_flipped_byte_is_named(good):
    f = good / "learner0.pt"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01
    f.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="file 'learner0.pt' is corrupted: its sha256"):
        open_checkpoint(good)


def test_deleted_file_is_named(good):
    (good / "other.pt").unlink()
    with pytest.raises(CheckpointError, match="file 'other.pt' is missing"):
        open_checkpoint(good)


@pytest.mark.parametrize("damage, message", [
    (lambda m: m.unlink(), "manifest.json is missing"),
    (lambda m: m.write_text(m.read_text()[:40]), "manifest.json is not valid JSON"),
    (lambda m: m.write_bytes(b"\xff\xfe garbage"), "manifest.json is not valid JSON"),
    (lambda m: m.write_text(json.dumps({**json.loads(m.read_text()), "format_version": 99})),
     "format version 99 is not supported"),
    (lambda m: m.write_text(json.dumps({**json.loads(m.read_text()), "files": []})),
     "field 'files' is missing or not a dict"),
    (lambda m: m.write_text("[1, 2]"), "is not a trajedi-hanabi-checkpoint manifest"),
])
def test_broken_manifest_is_one_clear_error(good, damage, message):
    damage(good / "manifest.json")
    with pytest.raises(CheckpointError, match=message) as err:
        open_checkpoint(good)
    # One error, not a chain of internal ones (json's or OS's) for the user to read through.
    assert err.value.__cause__ is None
    assert err.value.__context__ is None or err.value.__suppress_context__


def _mark_executed():
    _mark_executed.ran = True  # type: ignore[attr-defined]
    return "pwned"


class Evil:
    """An object whose unpickling would run code: weights_only must refuse it."""

    def __reduce__(self):
        return (_mark_executed, ())


def test_pickled_object_is_refused_by_weights_only(good):
    torch.save({"w": Evil()}, good / "learner0.pt")
    rewrite_manifest_entry(good, "learner0")  # hashes match: only weights_only stands in the way
    reader = open_checkpoint(good)
    _mark_executed.ran = False  # type: ignore[attr-defined]
    with pytest.raises(CheckpointError, match=r"file 'learner0.pt' cannot be loaded safely with "
                                              r"torch.load\(weights_only=True\)"):
        reader.load_state("learner0")
    assert _mark_executed.ran is False  # type: ignore[attr-defined]
    assert reader.load_state("other") == {"x": 1}


# --------------------------------------------------------------------------- config checks


def test_config_mismatch_names_each_field_and_both_values(good):
    now = json.loads(json.dumps(CONFIG))
    now["learner"]["lr"] = 0.0005
    now["env"]["players"] = 3
    del now["learner"]["batch"]
    with pytest.raises(CheckpointError) as err:
        open_checkpoint(good, expected_config=now)
    msg = str(err.value)
    assert "made with a different config" in msg
    assert "learner.lr: 0.001 (checkpoint) vs 0.0005 (now)" in msg
    assert "env.players: 2 (checkpoint) vs 3 (now)" in msg
    assert "learner.batch: 32 (checkpoint) vs <absent> (now)" in msg
    assert "logging" not in msg


def test_config_ignore_keys_and_prefixes(good):
    now = json.loads(json.dumps(CONFIG))
    now["logging"]["every"] = 99
    now["logging"]["dir"] = "runs/b"
    with pytest.raises(CheckpointError, match="logging.every"):
        open_checkpoint(good, expected_config=now)
    with pytest.raises(CheckpointError, match="logging.dir") as err:
        open_checkpoint(good, expected_config=now, ignore=["logging.every"])
    assert "logging.every" not in str(err.value)
    assert open_checkpoint(good, expected_config=now, ignore=["logging."]).config == CONFIG
    assert open_checkpoint(good, expected_config=now, ignore=["logging"]).config == CONFIG
    now["learner"]["lr"] = 1.0
    with pytest.raises(CheckpointError, match="learner.lr"):
        open_checkpoint(good, expected_config=now, ignore=["logging.", "learner.l"])
    with pytest.raises(TypeError, match="ignore"):
        open_checkpoint(good, expected_config=now, ignore="logging.")


@dataclass
class _Learner:
    lr: float = 0.001
    """Learning rate."""
    sizes: tuple[int, ...] = (64, 64)
    """Hidden sizes."""


@dataclass
class _Cfg:
    learner: _Learner = field(default_factory=_Learner)
    """Learner."""


def test_config_dataclass_with_tuples_matches_its_stored_copy(tmp_path):
    ckpt = write(tmp_path, "a", config=_Cfg())
    assert open_checkpoint(ckpt, expected_config=_Cfg()).config == {"learner": {"lr": 0.001, "sizes": [64, 64]}}
    with pytest.raises(CheckpointError, match=r"learner.sizes: \[64, 64\] \(checkpoint\) vs \[64, 32\] \(now\)"):
        open_checkpoint(ckpt, expected_config=_Cfg(_Learner(sizes=(64, 32))))


# --------------------------------------------------------------------------- manifest paths


def _point_entry_at(ckpt: Path, name: str, rel: str, target: Path) -> None:
    """Make entry `name` name `rel`, with the size and sha256 of `target` (a tamperer's edit)."""
    manifest = json.loads((ckpt / "manifest.json").read_text())
    manifest["files"][name].update(path=rel, size=target.stat().st_size, sha256=ckpt_mod._sha256(target))
    (ckpt / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize("how", ["absolute", "dotdot", "symlink"])
def test_manifest_entry_outside_the_checkpoint_is_refused(tmp_path, how):
    other = write(tmp_path / "other_run", "a", {"learner0": {"w": torch.ones(3)}})
    foreign = other / "learner0.pt"
    ckpt = write(tmp_path / "run", "a", {"learner0": {"w": torch.zeros(3)}})
    if how == "absolute":
        _point_entry_at(ckpt, "learner0", str(foreign), foreign)
    elif how == "dotdot":
        _point_entry_at(ckpt, "learner0", os.path.relpath(foreign, ckpt), foreign)
    else:
        (ckpt / "learner0.pt").unlink()
        (ckpt / "learner0.pt").symlink_to(foreign)
        _point_entry_at(ckpt, "learner0", "learner0.pt", foreign)
    with pytest.raises(CheckpointError, match="learner0") as err:
        open_checkpoint(ckpt).load_state("learner0")
    msg = str(err.value)
    assert "outside the checkpoint directory" in msg or "not a plain relative path" in msg
    assert ckpt_mod.checkpoint_problem(ckpt) is not None
    # a run directory whose only checkpoint is such a one has nothing to resume
    with pytest.raises(CheckpointError, match="learner0"):
        ckpt_mod.resume_checkpoint(tmp_path / "run")


def test_symlink_inside_the_checkpoint_is_fine(tmp_path):
    ckpt = write(tmp_path, "a", {"s": {"v": 1}})
    (ckpt / "real.pt").write_bytes((ckpt / "s.pt").read_bytes())
    (ckpt / "s.pt").unlink()
    (ckpt / "s.pt").symlink_to("real.pt")
    assert open_checkpoint(ckpt).load_state("s") == {"v": 1}


# --------------------------------------------------------------------------- failed writes


def _failing_save(exc):
    def save(obj, path, *a, **k):
        Path(path).write_bytes(b"partial")  # what a full disk leaves half written
        raise exc
    return save


@pytest.mark.parametrize("exc, reason", [
    (OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)), "No space left on device"),
    (RuntimeError("[enforce fail at inline_container.cc:778] . PytorchStreamWriter failed "
                  "writing file data/0: file write failed\nframes..."),
     "PytorchStreamWriter failed writing file data/0: file write failed"),
])
def test_full_disk_is_one_line_and_keeps_the_previous_checkpoint(tmp_path, monkeypatch, exc, reason):
    first = write(tmp_path, "a", {"s": {"v": 1}})
    monkeypatch.setattr(ckpt_mod.torch, "save", _failing_save(exc))
    with pytest.raises(CheckpointError) as err:
        write(tmp_path, "b", {"s": {"v": 2}})
    assert str(err.value) == (f"checkpoint write failed at {tmp_path / 'ckpt-b'} (s.pt): {reason}; "
                              f"the previous checkpoint {first} is intact")
    assert err.value.__cause__ is None and err.value.__suppress_context__
    assert sorted(p.name for p in tmp_path.iterdir()) == ["LATEST", "ckpt-a"]  # staging gone
    monkeypatch.undo()
    assert open_checkpoint(tmp_path).load_state("s") == {"v": 1}


def test_torch_writer_error_on_a_full_disk_says_so(tmp_path, monkeypatch):
    monkeypatch.setattr(ckpt_mod.torch, "save", _failing_save(RuntimeError("file write failed")))
    monkeypatch.setattr(ckpt_mod.shutil, "disk_usage", lambda p: shutil_usage(0))
    with pytest.raises(CheckpointError, match=r"\(s.pt\): No space left on device \(file write "
                                              r"failed\); no earlier checkpoint exists$"):
        write(tmp_path, "a")
    assert list(tmp_path.iterdir()) == []


def shutil_usage(free):
    import shutil
    return shutil._ntuple_diskusage(100, 100 - free, free)  # type: ignore[attr-defined]


def test_full_disk_in_a_component_file_or_the_manifest(tmp_path, monkeypatch):
    first = write(tmp_path, "a")
    writer = CheckpointWriter(tmp_path)

    def no_space(path):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    with pytest.raises(CheckpointError, match=r"\(replay.npz\): No space left on device; the "
                                              r"previous checkpoint .*ckpt-a is intact"):
        with writer.begin("b") as stage:
            stage.save_file("replay.npz", no_space)
    real_fsync = os.fsync
    with writer.begin("c") as stage:
        stage.save_state("s", {"v": 3})
        calls = []

        def failing_fsync(fd):
            calls.append(fd)
            if len(calls) > 1:  # the files' fsync passes, the manifest's fails
                raise OSError(errno.ENOSPC, "No space left on device")
            return real_fsync(fd)

        monkeypatch.setattr(ckpt_mod.os, "fsync", failing_fsync)
        with pytest.raises(CheckpointError, match=r"ckpt-c \(manifest.json\): No space left"):
            stage.commit(CONFIG, {})
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["LATEST", "ckpt-a"]
    assert latest_checkpoint(tmp_path) == first


# --------------------------------------------------------------------------- pruning, resume


def test_pruning_never_deletes_a_damaged_checkpoint(tmp_path):
    lines: list[str] = []
    write(tmp_path, "step1")
    second = write(tmp_path, "step2")
    (second / "manifest.json").unlink()  # the newest, damaged
    writer = CheckpointWriter(tmp_path, keep=1, log=lines.append)
    for tag in ("step2", "step3"):  # the damaged one's own tag again, then a newer one
        with writer.begin(tag) as stage:
            stage.save_state("s", {"v": tag})
            stage.commit(CONFIG, {})
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["LATEST", "ckpt-step2", "ckpt-step3"], names  # step1 and step2+3 pruned
    assert len(lines) == 1 and lines[0].startswith(f"warning: checkpoint {second}: manifest.json is "
                                                   "missing") and "left in place" in lines[0]


def test_pruning_waits_for_a_new_checkpoint_that_verifies(tmp_path, monkeypatch):
    lines: list[str] = []
    first = write(tmp_path, "a")
    writer = CheckpointWriter(tmp_path, keep=1, log=lines.append)
    real = ckpt_mod.checkpoint_problem
    import pbt.checkpoint_write  # the writer's own binding: it asks before pruning

    monkeypatch.setattr(pbt.checkpoint_write, "checkpoint_problem",
                        lambda c, hashes=True: "checkpoint x: lost" if c.name == "ckpt-b" else real(c, hashes))
    with writer.begin("b") as stage:
        stage.save_state("s", {})
        stage.commit(CONFIG, {})
    assert first.is_dir() and "no older checkpoint was deleted" in lines[0]


@pytest.mark.parametrize("damage", [
    lambda c: (c / "manifest.json").unlink(),
    lambda c: (c / "manifest.json").write_text("{garbled"),
    lambda c: (c / "s.pt").unlink(),
    lambda c: (c / "s.pt").write_bytes(b"x"),
])
def test_resume_refuses_a_damaged_newest_checkpoint(tmp_path, damage):
    root = tmp_path / "run" / "checkpoints"
    write(root, "step1", {"s": {"v": 1}})
    older = write(root, "step2", {"s": {"v": 2}})
    newest = write(root, "step3", {"s": {"v": 3}})
    damage(newest)
    for where in (tmp_path / "run", root):
        with pytest.raises(CheckpointError) as err:
            ckpt_mod.resume_checkpoint(where)
        msg = str(err.value)
        assert msg.startswith(f"checkpoint {newest}") and "\n" not in msg
        assert msg.endswith(f"the newest intact older checkpoint is {older}: resume from it "
                            f"with --resume {older}")
    assert ckpt_mod.resume_checkpoint(older) == older  # named explicitly, it is used
    # LATEST gone too: the name order still finds the damaged one the newest
    (root / "LATEST").unlink()
    with pytest.raises(CheckpointError, match=f"checkpoint {newest}"):
        ckpt_mod.resume_checkpoint(root)


def test_resume_refuses_a_sha_mismatch_only_with_hashes(tmp_path):
    older = write(tmp_path, "step1")
    newest = write(tmp_path, "step2", {"s": {"x": 2}})
    data = bytearray((newest / "s.pt").read_bytes())
    data[-30] ^= 1
    (newest / "s.pt").write_bytes(bytes(data))
    assert ckpt_mod.resume_checkpoint(tmp_path) == newest  # sizes match: the cheap look passes
    with pytest.raises(CheckpointError, match=rf"sha256 .*older checkpoint is {older}"):
        ckpt_mod.resume_checkpoint(tmp_path, hashes=True)


def test_resume_refuses_a_deleted_newest_and_says_when_nothing_older_is_intact(tmp_path):
    only = write(tmp_path, "step1")
    (only / "s.pt").unlink()
    with pytest.raises(CheckpointError, match="there is no intact older checkpoint to resume from$"):
        ckpt_mod.resume_checkpoint(tmp_path)
    older = write(tmp_path, "step2")
    newest = write(tmp_path, "step3")
    ckpt_mod.shutil.rmtree(newest)  # LATEST still names it
    with pytest.raises(CheckpointError, match=rf"{newest}, the newest one .* is missing; the newest "
                                              rf"intact older checkpoint is {older}"):
        ckpt_mod.resume_checkpoint(tmp_path)


# --------------------------------------------------------------------------- run directory lock


def test_run_dir_lock_is_exclusive_even_within_one_process(tmp_path):
    lock = ckpt_mod.RunDirLock(tmp_path)
    assert (tmp_path / ".lock").read_text() == f"{os.getpid()}\n"
    assert ckpt_mod.run_dir_holder(tmp_path) == str(os.getpid())
    with pytest.raises(ckpt_mod.RunDirInUse, match=rf"^run directory {tmp_path} is in use by another "
                                                   rf"run \(pid {os.getpid()}\)$"):
        ckpt_mod.RunDirLock(tmp_path)  # a second open file description: flock conflicts
    lock.release()
    assert not (tmp_path / ".lock").exists() and ckpt_mod.run_dir_holder(tmp_path) is None
    with ckpt_mod.RunDirLock(tmp_path):
        pass
    ckpt_mod.RunDirLock(tmp_path).release()
    # a lock nobody references any more is released when collected
    ckpt_mod.RunDirLock(tmp_path)
    ckpt_mod.RunDirLock(tmp_path).release()


def test_run_dir_lock_between_processes(tmp_path):
    script = ("import sys, time; from pbt.checkpoint import RunDirLock; "
              "lock = RunDirLock(sys.argv[1]); print('locked', flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)], stdout=subprocess.PIPE,
                            text=True, cwd=Path(__file__).parents[1])
    try:
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(ckpt_mod.RunDirInUse, match=rf"\(pid {proc.pid}\)"):
            ckpt_mod.RunDirLock(tmp_path)
        assert ckpt_mod.run_dir_holder(tmp_path) == str(proc.pid)
    finally:
        proc.kill()
        proc.wait()
    # the dead holder's lock went with it (its file stays, holding a stale pid)
    assert ckpt_mod.run_dir_holder(tmp_path) is None
    ckpt_mod.RunDirLock(tmp_path).release()


def test_pbt_checkpoint_re_exports_every_public_name_of_its_modules():
    import importlib

    parts = ("format", "write", "read", "lock")
    for part in parts:
        module = importlib.import_module(f"pbt.checkpoint_{part}")
        own = [name for name, value in vars(module).items() if not name.startswith("_")
               and getattr(value, "__module__", module.__name__) == module.__name__
               and not isinstance(value, type(importlib))]
        missing = [name for name in own if getattr(ckpt_mod, name, None) is not getattr(module, name)]
        assert own and not missing, (part, missing)
    assert {"CheckpointWriter", "open_checkpoint", "resume_checkpoint", "RunDirLock",
            "latest_checkpoint", "CheckpointError"} <= set(ckpt_mod.__all__)
