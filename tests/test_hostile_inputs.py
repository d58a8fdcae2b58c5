"""Hostile input never costs work or prints a traceback.

Every bad input to the training CLI (launch/hanabi_pool.py) and the evaluation CLI
(launch/evaluate.py) is refused before anything is built or played, with one line on
stderr naming the key or flag, and exit status 2: non-finite floats, duplicate YAML keys,
unusable --config files, values only a late component would have refused, sizes that
cannot fit in memory, unwritable --logdir / --out, and a copied run passed as a second
independent agent.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import typing
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import make_episode, write_run

from envs.hanabi import HanabiVecEnv
from launch import evaluate, hanabi_pool
from pbt import preflight
from pbt.base.config import ConfigError, load_config, parse_yaml
from pbt.builder import env_dims, make_learner
from pbt.pool_config import PoolConfig
from replay.prioritized import PrioritizedEpisodeReplay, ReplayConfig

REPO = Path(__file__).resolve().parent.parent
SMOKE = REPO / "configs" / "smoke.yaml"
SHIPPED = sorted(p for p in (REPO / "configs").rglob("*.yaml")
                 if p.stem not in ("toy_trees", "matrix_game"))
GiB = 2**30


def refused(argv: list, capsys, main=hanabi_pool.main, prefix: str = "error: ") -> str:
    """Run a CLI that must refuse: exit 2, exactly one stderr line, nothing on stdout."""
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    assert code == 2, (out.out, out.err)
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(prefix), out.err
    assert "Traceback" not in out.err
    assert out.out == "", out.out  # nothing started: not even the "config ..." line
    return lines[0]


def serial(tmp_path: Path, *more: str) -> list:
    return ["--config", SMOKE, "--runtime", "serial", "--logdir", tmp_path / "run", *more]


# ------------------------------------------------------------------ 1. finite floats

NON_FINITE = [
    ("flow.max_samples_per_insert", "nan"),
    ("learner.lr", "1e400"),
    ("learner.trajedi.alpha", "inf"),
    ("learner.aux_weight", "inf"),
    ("population.xp_weight", "inf"),
    ("ray.call_timeout_s", "inf"),
    ("learner.trajedi.is_clip", ".inf"),   # float | None: the union says "finite", too
    ("replay.beta", ".nan"),
    ("budget.max_wall_s", "-.inf"),
    ("learner.lr", "1.0e+400"),            # YAML's own float, overflowing to inf
]


@pytest.mark.parametrize("key,value", NON_FINITE)
def test_non_finite_floats_are_refused_by_the_loader(key, value):
    with pytest.raises(ConfigError) as info:
        load_config(PoolConfig, SMOKE, overrides=[f"{key}={value}"])
    msg = str(info.value)
    assert msg.startswith(f"{key}: must be a finite number, got ") and "\n" not in msg
    assert info.value.key == key


def test_non_finite_floats_in_a_yaml_file(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("learner:\n  lr: .nan\n")
    with pytest.raises(ConfigError, match=r"^learner\.lr: must be a finite number, got nan"):
        load_config(PoolConfig, path)
    path.write_text("flow:\n  max_samples_per_insert: .inf\n")
    with pytest.raises(ConfigError, match=r"^flow\.max_samples_per_insert: must be a finite"):
        load_config(PoolConfig, path)
    # an int beyond the float range is inf as well, not an OverflowError
    with pytest.raises(ConfigError, match=r"^learner\.lr: must be a finite number"):
        load_config(PoolConfig, {"learner": {"lr": 10**400}})


def test_nan_max_samples_per_insert_is_one_cli_line(tmp_path, capsys):
    # before: NaN failed no range check and the serial loop spun silently
    msg = refused(serial(tmp_path, "--set", "flow.max_samples_per_insert=nan"), capsys)
    assert msg == ("error: flow.max_samples_per_insert: must be a finite number, got 'nan' "
                   f"(in {SMOKE})")
    assert not (tmp_path / "run").exists()


def _float_defaults(cls: type, prefix: str = ""):
    """(dotted key, default) of every float field of `cls` and its sections."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from _float_defaults(tp, f"{prefix}{f.name}.")
        elif tp is float or float in typing.get_args(tp):
            yield f"{prefix}{f.name}", f.default


def test_no_field_needs_inf():
    """Every float default is finite (or null), and every shipped config still loads: no
    field uses inf as a sentinel that the finite check would now refuse."""
    defaults = dict(_float_defaults(PoolConfig))
    assert "learner.lr" in defaults and "learner.trajedi.is_clip" in defaults
    for key, value in defaults.items():
        assert value is None or math.isfinite(value), key
    for path in SHIPPED:
        load_config(PoolConfig, path)


# ------------------------------------------------------------------ 2. duplicate keys

def test_duplicate_yaml_keys_are_refused_with_key_and_line(tmp_path, capsys):
    path = tmp_path / "dup.yaml"
    path.write_text("name: x\nlearner:\n  lr: 1.0e-3\n  batch_size: 8\n  lr: 5.0e-4\n")
    with pytest.raises(ConfigError) as info:
        load_config(PoolConfig, path)
    msg = str(info.value)
    assert "learner.lr: duplicate key at line 5 (first given at line 3)" in msg and "\n" not in msg
    assert msg.startswith(str(path))
    # top level too, and through the CLI
    path.write_text("name: a\nseed: 1\nname: b\n")
    msg = refused(["--config", path, "--runtime", "serial", "--logdir", tmp_path / "run"], capsys)
    assert msg == f"error: --config {path}: name: duplicate key at line 3 (first given at line 1); " \
                  "a key may appear once"
    # in a --set value
    with pytest.raises(ConfigError, match=r"^learner\.lr: duplicate key"):
        load_config(PoolConfig, None, overrides=["learner={lr: 1.0e-3, lr: 2.0e-3}"])


def test_strict_loader_keeps_legitimate_yaml():
    # merge keys may repeat a merged key (that is what they are for); aliases and
    # equal keys in different mappings are fine (a recursive alias is refused: see
    # test_hostile_inputs_round2.py)
    data = parse_yaml("base: &b {lr: 1, n: 2}\nx:\n  <<: *b\n  lr: 3\ny: {lr: 4}\n")
    assert data["x"] == {"lr": 3, "n": 2} and data["y"] == {"lr": 4}
    assert parse_yaml("a: 1\n'1': x\n1: y\n") == {"a": 1, "1": "x", 1: "y"}  # str vs int keys
    with pytest.raises(ConfigError, match=r"^not valid YAML: .* at line 2, column 1 \(while "
                                          r"parsing a flow sequence started at line 1, column 4\)$"):
        parse_yaml("a: [1, 2\n")


def test_bad_yaml_in_a_set_value_is_one_line():
    with pytest.raises(ConfigError) as info:
        load_config(PoolConfig, None, overrides=["learner.lr=[1, 2"])
    assert str(info.value).startswith("learner.lr: not valid YAML: ") and "\n" not in str(info.value)


# ------------------------------------------------------------------ 3. --config files

def _config_files(tmp_path: Path) -> dict[str, Path]:
    rng = np.random.default_rng(7)
    files = {
        "random bytes": bytes(rng.integers(0, 256, 4096, dtype=np.uint8)) + b"\xff\xfe",
        "not UTF-8": "name: caf\u00e9\n".encode("latin-1"),
        "bad syntax": b"learner:\n  lr: [1.0e-3\nname: x\n",
        "top-level list": b"- name: x\n- seed: 1\n",
        "top-level scalar": b"just a string\n",
        "tab indentation": b"learner:\n\tlr: 1.0\n",
    }
    out = {}
    for what, blob in files.items():
        p = tmp_path / f"{what.replace(' ', '_')}.yaml"
        p.write_bytes(blob)
        out[what] = p
    out["directory"] = tmp_path
    out["missing"] = tmp_path / "missing.yaml"
    out["device"] = Path("/dev/zero")  # endless bytes: refused without reading
    return out


def test_unusable_config_files_are_one_cli_line(tmp_path, capsys):
    expect = {"random bytes": "not UTF-8", "not UTF-8": "not UTF-8 text (byte 0xe9 at offset 9)",
              "bad syntax": "not valid YAML", "top-level list": "top level must be a mapping",
              "top-level scalar": "got str", "tab indentation": "not valid YAML",
              "directory": "is a directory", "missing": "file not found",
              "device": "not a regular file"}
    for what, path in _config_files(tmp_path).items():
        if what == "device" and not path.exists():
            continue
        msg = refused(["--config", path, "--runtime", "serial", "--logdir", tmp_path / "run"], capsys)
        assert msg.startswith(f"error: --config {path}: "), (what, msg)
        assert expect[what] in msg, (what, msg)
        assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------ 4. late checks, up front

@pytest.mark.parametrize("override,key,words", [
    ("eval.seed=-1", "eval.seed", "must be in [0, "),
    (f"eval.seed={2**40}", "eval.seed", "must be in [0, "),
    ("ray.learner_num_gpus=-1", "ray.learner_num_gpus", "must be >= 0"),
    ("ray.worker_num_cpus=0.00001", "ray.worker_num_cpus", "resource precision"),
    ("ray.learner_torch_threads=0", "ray.learner_torch_threads", "must be >= 1"),
    ("learner.device=gpu0", "learner.device", "a torch device string"),
    ("learner.device=cuda:x", "learner.device", "a torch device string"),
    ("learner.device=meta", "learner.device", "must be 'cpu' or 'cuda[:k]'"),
    ("budget.max_cpu_s=60", "budget.max_cpu_s", "needs runtime: serial"),
])
def test_values_refused_when_loaded(override, key, words):
    with pytest.raises(ConfigError) as info:
        load_config(PoolConfig, SMOKE, overrides=[override])
    assert info.value.key == key and words in str(info.value)


def test_eval_seed_minus_one_fails_before_the_run(tmp_path, capsys):
    # before: only the final evaluation refused it, after the whole run
    msg = refused(serial(tmp_path, "--set", "eval.seed=-1"), capsys)
    assert msg.startswith("error: eval.seed: must be in [0, ") and f"got -1 (in {SMOKE})" in msg
    assert not (tmp_path / "run").exists()


def test_the_largest_eval_seed_plays():
    from pbt.evaluation import MAX_SEED

    assert load_config(PoolConfig, SMOKE, overrides=[f"eval.seed={MAX_SEED}"]).eval.seed == MAX_SEED
    # chunk seeds seed * 1000 + k reach the env and torch's generator
    HanabiVecEnv(load_config(PoolConfig, SMOKE).env, 2, seed=MAX_SEED * 1000 + 999).close()
    torch.Generator().manual_seed(MAX_SEED * 1000 + 999)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_device_without_cuda_is_one_line(tmp_path, capsys):
    msg = refused(serial(tmp_path, "--set", "learner.device=cuda"), capsys)
    assert msg.startswith("error: learner.device: 'cuda' but torch sees no CUDA device")
    # a config for a GPU cluster still loads here, and is not refused for a remote cluster
    cfg = load_config(PoolConfig, REPO / "configs" / "hanabi_op_trajedi.yaml")
    preflight.check_devices(cfg, address="auto")
    with pytest.raises(ConfigError, match="^learner.device: "):
        preflight.check_devices(cfg, address="local")  # local Ray: the learners run here


def test_cuda_index_beyond_reserved_gpus_is_refused():
    cfg = load_config(PoolConfig, REPO / "configs" / "hanabi_op_trajedi.yaml",
                      overrides=["learner.device=cuda:1"])
    with pytest.raises(ConfigError, match=r"^learner\.device: .*cuda:0\.\.cuda:0"):
        preflight.check_devices(cfg, address="auto")
    ok = load_config(PoolConfig, REPO / "configs" / "hanabi_op_trajedi.yaml",
                     overrides=["learner.device=cuda:1", "ray.learner_num_gpus=2"])
    preflight.check_devices(ok, address="auto")


def test_cuda_learners_that_reserve_no_gpu_are_refused_up_front(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("RAY_EXPERIMENTAL_NOSET_CUDA_VISIBLE_DEVICES", raising=False)
    cfg = load_config(PoolConfig, REPO / "configs" / "hanabi_op_trajedi.yaml",
                      overrides=["ray.learner_num_gpus=0"])
    assert cfg.learner.device == "cuda"
    with pytest.raises(ConfigError, match=r"^learner\.device: 'cuda', but learner actors reserve "
                                          r"no GPU \(ray\.learner_num_gpus = 0\)"):
        preflight.check_devices(cfg, address="auto")
    # from the command line: one line, before a cluster is joined or anything is written
    msg = refused(["--config", SMOKE, "--runtime", "ray", "--address", "127.0.0.1:1", "--logdir",
                   tmp_path / "run", "--set", "learner.device=cuda"], capsys)
    assert msg.startswith("error: learner.device: 'cuda', but learner actors reserve no GPU")
    assert not (tmp_path / "run").exists()
    # a learner on the CPU, or one that reserves a GPU, passes
    preflight.check_devices(dataclasses.replace(cfg, learner=dataclasses.replace(
        cfg.learner, device="cpu")), address="auto")
    preflight.check_devices(load_config(PoolConfig, REPO / "configs" / "hanabi_op_trajedi.yaml"),
                            address="auto")


# ------------------------------------------------------------------ 5. memory

def test_huge_games_per_worker_is_refused_before_allocating(tmp_path, capsys):
    msg = refused(serial(tmp_path, "--set", "rollout.games_per_worker=100000000",
                         "--set", "eval.every_env_steps=0"), capsys)
    assert msg.startswith("error: rollout.games_per_worker: the run needs about ")
    assert "in this process (runtime: serial)" in msg and "100000000 games" in msg
    assert not (tmp_path / "run").exists()


def test_memory_check_names_the_dominant_key():
    cfg = load_config(PoolConfig, SMOKE, overrides=["runtime=serial"])
    preflight.check_memory(cfg, available=2 * GiB)
    big = load_config(PoolConfig, SMOKE, overrides=["runtime=serial", "replay.capacity=50000000"])
    with pytest.raises(ConfigError, match=r"^replay\.capacity: the run needs about"):
        preflight.check_memory(big, available=24 * GiB)
    batch = load_config(PoolConfig, SMOKE, overrides=["runtime=serial", "learner.batch_size=2000000",
                                                       "flow.warmup_episodes=2000000",
                                                       "replay.capacity=2000000"])
    parts = {p.key: p.total for p in preflight.estimate_memory(batch)}
    assert parts["learner.batch_size"] > parts["replay.capacity"]
    with pytest.raises(ConfigError, match=r"^learner\.batch_size: "):
        preflight.check_memory(batch, available=24 * GiB)
    many = load_config(PoolConfig, SMOKE, overrides=["rollout.num_workers=400"])
    with pytest.raises(ConfigError, match=r"^rollout\.num_workers: .*local Ray"):
        preflight.check_memory(many, address=None, available=24 * GiB)


def test_shipped_configs_fit_a_24_gib_machine():
    """Small configs as a whole; the paper configs (a Ray cluster) per process: their largest
    process is a replay actor of 2 x 131072 full-Hanabi episodes, ~6 GiB."""
    for path in SHIPPED:
        cfg = load_config(PoolConfig, path)
        preflight.check_memory(cfg, available=24 * GiB)
    paper = load_config(PoolConfig, REPO / "configs" / "hanabi_op_trajedi.yaml")
    replay = next(p for p in preflight.estimate_memory(paper) if p.key == "replay.capacity")
    assert replay.process == "replay" and 4 * GiB < replay.bytes < 8 * GiB
    # all of it in one process would not fit: refused, naming the replay
    as_serial = dataclasses.replace(paper, runtime="serial")
    with pytest.raises(ConfigError, match=r"^replay\.capacity: "):
        preflight.check_memory(as_serial, available=24 * GiB)


def test_replay_estimate_is_the_real_storage():
    """`stored_step_bytes` is what `PrioritizedEpisodeReplay` stores per step (full Hanabi)."""
    cfg = load_config(PoolConfig, REPO / "configs" / "hanabi_op.yaml")
    d = env_dims(cfg)
    dims = preflight.variant_dims(cfg)
    T = 70
    buf = PrioritizedEpisodeReplay(ReplayConfig(capacity=4), 0, kind="sp", owner=0)
    for seed in range(3):
        buf.add(make_episode(T, obs_dim=d.obs_dim, num_actions=d.num_actions,
                             hand_size=d.hand_size, rng=seed))
    stored = buf.stored_bytes()
    per_step = (stored["total"] - stored["colour_perm"]) / (3 * T)
    assert per_step == preflight.stored_step_bytes(dims) == 241


def test_max_game_length_bounds_the_longest_games():
    """A hint-whenever-possible policy makes the longest games; the bound holds and is tight."""
    for path in (SMOKE, REPO / "configs" / "local.yaml", REPO / "configs" / "hanabi_op.yaml"):
        cfg = load_config(PoolConfig, path)
        env = HanabiVecEnv(cfg.env, 4, seed=1)
        names = env.move_names()
        hint = np.array([n[0] in "CR" for n in names])
        discard = np.array([n[0] == "D" for n in names])
        out, t, lengths = env.reset(), np.zeros(4, int), []
        while len(lengths) < 4:
            acts = np.full((4, 2), env.noop)
            for g in range(4):
                s = int(out.acting[g])
                legal = out.legal[g, s]
                pick = np.flatnonzero(legal & hint)
                pick = pick if len(pick) else np.flatnonzero(legal & discard)
                acts[g, s] = (pick if len(pick) else np.flatnonzero(legal))[0]
            out = env.step(acts)
            t += 1
            lengths += list(t[out.done])
            t[out.done] = 0
        env.close()
        bound = preflight.max_game_length(cfg)
        assert max(lengths) <= bound and max(lengths) >= bound - 4, (path, lengths, bound)


# ------------------------------------------------------------------ 6. --logdir

def test_logdir_that_is_a_file_or_under_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    msg = refused(["--config", SMOKE, "--runtime", "serial", "--logdir", f], capsys)
    assert msg == f"error: --logdir {f}: exists and is not a directory"
    msg = refused(["--config", SMOKE, "--runtime", "serial", "--logdir", f / "run"], capsys)
    assert msg.startswith(f"error: --logdir {f / 'run'}: cannot write there: ")
    assert f.read_text() == "x"


def test_logdir_on_an_unwritable_path(tmp_path, capsys):
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        target = ro / "run"
    else:  # root writes through permissions; /proc takes no new directories, even from root
        target = Path("/proc/trajedi-hostile-input-test/run")
    try:
        msg = refused(["--config", SMOKE, "--runtime", "serial", "--logdir", target], capsys)
        assert msg.startswith(f"error: --logdir {target}: cannot write there: ")
    finally:
        if os.geteuid() != 0:
            (tmp_path / "ro").chmod(0o700)


def test_write_probe_leaves_nothing_behind(tmp_path):
    target = tmp_path / "a" / "b" / "c"
    preflight.check_writable_dir(target, "--logdir")
    assert not (tmp_path / "a").exists()
    (tmp_path / "kept").mkdir()
    preflight.check_writable_dir(tmp_path / "kept", "--logdir")
    assert list((tmp_path / "kept").iterdir()) == []


# ------------------------------------------------------------------ 7. launch/evaluate.py

TINY = {"runtime": "serial", "env": {"colors": 2, "ranks": 2, "hand_size": 2, "max_information_tokens": 3},
        "network": {"ff_hidden": 8, "lstm_hidden": 8, "lstm_layers": 1},
        "learner": {"batch_size": 4}, "xp_batch_size": 4, "flow": {"warmup_episodes": 8},
        "replay": {"capacity": 16}, "population": {"n_members": 2, "train_br": True}}


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("eval_runs")
    return write_run(root / "a", {**TINY, "seed": 1}), write_run(root / "b", {**TINY, "seed": 2})


def eval_refused(argv: list, capsys) -> str:
    return refused(argv, capsys, main=evaluate.main, prefix="evaluate.py: error: ")


def test_evaluate_out_checked_before_any_game(two_runs, tmp_path, capsys):
    a, b = two_runs
    f = tmp_path / "file"
    f.write_text("x")
    # one stderr line: no progress bar, so no game was played
    msg = eval_refused(["--method", "m", a, b, "--games", "2", "--out", f], capsys)
    assert msg == f"evaluate.py: error: --out {f}: exists and is not a directory"
    msg = eval_refused(["--method", "m", a, b, "--games", "2", "--out", f / "sub"], capsys)
    assert msg.startswith(f"evaluate.py: error: --out {f / 'sub'}: cannot write there: ")


def test_evaluate_refuses_a_copied_run(two_runs, tmp_path, capsys):
    a, b = two_runs
    copy = tmp_path / "copy_of_a"
    shutil.copytree(a, copy)
    msg = eval_refused(["--method", "m", a, copy, "--games", "2", "--out", tmp_path / "out"], capsys)
    assert f"{a} (member0) and {copy} (member0) have byte-identical network weights" in msg \
        or f"{a} (br) and {copy} (br) have byte-identical network weights" in msg
    assert "not an independent agent" in msg
    assert not (tmp_path / "out").exists()
    # two independently initialised runs are accepted
    method = evaluate.load_method("m", [a, b], "auto")
    assert len(method.agents) == 2


def test_weights_digest_sees_every_byte():
    net = make_learner(load_config(PoolConfig, TINY), 0, env_dims(load_config(PoolConfig, TINY))).net
    state = {k: v.clone() for k, v in net.state_dict().items()}
    base = evaluate.weights_digest(state)
    assert evaluate.weights_digest(dict(reversed(list(state.items())))) == base  # order-free
    key = sorted(state)[-1]
    bumped = dict(state)
    bumped[key] = state[key].clone()
    bumped[key].view(-1)[0] = torch.nextafter(bumped[key].view(-1)[0], torch.tensor(math.inf))
    assert evaluate.weights_digest(bumped) != base


def test_evaluate_seed_range():
    with pytest.raises(SystemExit):
        evaluate.parse_args(["--method", "m", "x", "--seed", str(2**40)])


@pytest.mark.ray
def test_an_address_where_no_cluster_runs_is_one_line_at_once(tmp_path, capsys):
    """`--address host:port` with nothing listening: Ray would retry for minutes; we say so now."""
    import socket
    import time

    with socket.socket() as s:  # a port that was free a moment ago and has no listener
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    msg = refused(["--config", "configs/smoke.yaml", "--address", f"127.0.0.1:{port}",
                   "--logdir", tmp_path / "run"], capsys)
    assert time.monotonic() - t0 < 30
    assert f"127.0.0.1:{port}" in msg and "cannot join a Ray cluster" in msg
    assert not (tmp_path / "run" / ".lock").exists()  # the run directory's lock was let go
