"""The device path (issue 13): `rollout.device`, `learner.device` and `ray.worker_num_gpus`
through the builder, the Ray placement, evaluation and the CLIs; what the hot paths read back
from the device; and, on a machine with CUDA, that acting and learning on the GPU give the CPU's
results on the same weights and inputs.

The CPU tests run anywhere. The CUDA tests are skipped without a GPU.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import types
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import make_episode

from agents.learner import LearnerConfig, R2D2Learner, TrajediConfig
from agents.r2d2 import (
    ExplorationConfig,
    NetworkConfig,
    RecurrentQNet,
    policy_log_probs,
    select_actions,
)
from launch import evaluate, hanabi_pool
from pbt import preflight
from pbt.base.config import ConfigError, load_config
from pbt.base.trajedi import trajedi_surrogate
from pbt.builder import env_dims, make_learner, make_worker
from pbt.evaluation import play_pairs
from pbt.placement import Demand
from pbt.pool_config import PoolConfig
from pbt.rollout import acting_device
from pbt.schedule import Coordinator
from replay.collate import collate

REPO = Path(__file__).resolve().parent.parent
SMOKE = REPO / "configs" / "smoke.yaml"
PAPER = REPO / "configs" / "hanabi_op_trajedi.yaml"
CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
no_cuda = pytest.mark.skipif(CUDA, reason="this machine has CUDA")
PROJECT = (str(REPO / "agents"), str(REPO / "pbt"))


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def smoke(*overrides: str) -> PoolConfig:
    return load_config(PoolConfig, SMOKE, overrides=["runtime=serial", "rollout.games_per_worker=8",
                                                     *overrides])


def playing_worker(cfg: PoolConfig, worker_id: int = 0):
    """A worker of `cfg` holding every policy's initial snapshot and the coordinator's matches."""
    dims = env_dims(cfg)
    worker = make_worker(cfg, worker_id)
    worker.set_snapshots([make_learner(cfg, p, dims).snapshot() for p in cfg.population.policy_ids])
    worker.set_matches(Coordinator(cfg.population, cfg.flow, cfg.learner.batch_size,
                                   cfg.xp_batch_size).matches())
    return worker


def refused(argv: list, capsys, main) -> str:
    """A CLI that must refuse: exit 2 and exactly one stderr line, no traceback."""
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ------------------------------------------------------------------ configuration


@pytest.mark.parametrize("device", ["cpu", "auto"])
def test_rollout_device_builds_working_workers(device):
    cfg = smoke(f"rollout.device={device}")
    worker = playing_worker(cfg)
    want = torch.device("cuda" if device == "auto" and CUDA else "cpu")
    assert worker.device.type == want.type == acting_device(device).type
    assert all(p.device.type == want.type for net in worker.nets.values() for p in net.parameters())
    assert worker.policies.h.device.type == want.type and worker.policies.slot_eps.device.type == want.type
    episodes, stats = worker.run(60)
    assert episodes and stats.env_steps == 60 * 8
    for ep in episodes:
        taken = ep.action[np.arange(len(ep.acting)), ep.acting.astype(np.int64)]
        assert ep.legal[np.arange(len(ep.acting)), ep.acting.astype(np.int64), taken].all()
        assert np.isfinite(ep.logp_mu).all() and (ep.logp_mu <= 0).all()


@no_cuda
def test_auto_on_a_cpu_machine_plays_exactly_as_cpu():
    runs = [playing_worker(smoke(f"rollout.device={d}")).run(80)[0] for d in ("cpu", "auto")]
    assert len(runs[0]) == len(runs[1])
    for a, b in zip(*runs, strict=True):
        assert np.array_equal(a.action, b.action) and np.array_equal(a.logp_mu, b.logp_mu)


def test_device_keys_are_validated():
    with pytest.raises(ConfigError, match=r"^rollout\.device: "):
        smoke("rollout.device=gpu")
    with pytest.raises(ConfigError, match=r"^ray\.worker_num_gpus: must be >= 0"):
        smoke("ray.worker_num_gpus=-1")
    assert smoke("ray.worker_num_gpus=0.25").ray.worker_num_gpus == 0.25


@no_cuda
@pytest.mark.parametrize("key", ["rollout.device", "learner.device"])
def test_cuda_without_a_gpu_is_one_line_naming_the_key(tmp_path, capsys, key):
    line = refused(["--config", SMOKE, "--runtime", "serial", "--logdir", tmp_path / "run",
                    "--set", f"{key}=cuda"], capsys, hanabi_pool.main)
    assert line.startswith(f"error: {key}: 'cuda' but torch sees no CUDA device"), line
    assert not (tmp_path / "run").exists()  # refused before anything was built


def test_ray_workers_on_cuda_must_reserve_a_gpu():
    # a cluster run is checked without looking at this machine's GPUs (address auto) ...
    cfg = load_config(PoolConfig, PAPER, overrides=["rollout.device=cuda"])
    with pytest.raises(ConfigError, match=r"^rollout\.device: .*ray\.worker_num_gpus = 0") as err:
        preflight.check_devices(cfg, address="auto")
    assert "\n" not in str(err.value)
    # ... and passes once the workers reserve (a share of) a GPU; 'auto' never refuses
    preflight.check_devices(load_config(PoolConfig, PAPER, overrides=[
        "rollout.device=cuda", "ray.worker_num_gpus=0.25"]), address="auto")
    preflight.check_devices(load_config(PoolConfig, PAPER, overrides=["rollout.device=auto"]),
                            address="auto")


# ------------------------------------------------------------------ placement (Ray-free)


def test_placement_reserves_worker_gpus():
    cfg = load_config(PoolConfig, PAPER, overrides=["ray.worker_num_gpus=0.25"])
    demand = Demand.of(cfg)
    assert demand.worker_resources() == {"num_cpus": 1.0, "num_gpus": 0.25}
    assert demand.learner_resources() == {"num_cpus": 4.0, "num_gpus": 1.0}
    assert demand.gpus == pytest.approx(4 * 1 + 40 * 0.25)
    assert demand.describe().endswith("and 14 GPUs (4 learners x 1 + 40 workers x 0.25)")
    assert demand.shortfall({"CPU": 100, "GPU": 13}, [{"CPU": 100, "GPU": 13}]).startswith(
        "the run needs 56 CPUs")
    # enough GPUs in all, but no node has both a worker's CPU and its GPU share
    short = demand.shortfall({"CPU": 200, "GPU": 14},
                             [{"CPU": 16, "GPU": 1}] * 4 + [{"CPU": 0.5, "GPU": 10}, {"CPU": 100}])
    assert short is None  # the 1-GPU nodes have room for a worker next to a learner
    cpu_learners = Demand(learners=4, workers=40, learner_cpus=4, learner_gpus=0, worker_cpus=1,
                          worker_gpus=0.25)
    short = cpu_learners.shortfall({"CPU": 100.5, "GPU": 20}, [{"CPU": 100}, {"CPU": 0.5, "GPU": 20}])
    assert short is not None and short.startswith(
        "one rollout worker needs 1 CPUs and 0.25 GPUs on one node"), short
    assert "ray.worker_num_gpus" in short
    # without worker GPUs the arithmetic is as before
    assert Demand.of(load_config(PoolConfig, PAPER)).gpus == 4


def test_ray_actors_are_created_with_the_placement_resources(monkeypatch):
    from pbt import ray_runtime

    asked: dict[str, dict] = {}

    class FakeActor:
        def __init__(self, name):
            self.name = name

        def options(self, **kw):
            asked[self.name] = kw
            return types.SimpleNamespace(remote=lambda *a, **k: self.name)

    monkeypatch.setattr(ray_runtime, "RolloutActor", FakeActor("worker"))
    monkeypatch.setattr(ray_runtime, "LearnerActor", FakeActor("learner"))
    cfg = load_config(PoolConfig, PAPER, overrides=["ray.worker_num_gpus=0.5", "ray.worker_num_cpus=2"])
    runner = types.SimpleNamespace(cfg=cfg, replays={0: None}, store=None, resumes=0, dims=None)
    ray_runtime.RayRunner.new_worker(runner, 0)
    ray_runtime.RayRunner.new_learner(runner, 0)
    assert asked["worker"]["num_cpus"] == 2 and asked["worker"]["num_gpus"] == 0.5
    assert asked["learner"]["num_cpus"] == 4 and asked["learner"]["num_gpus"] == 1


# ------------------------------------------------------------------ evaluation


def eval_weights(cfg: PoolConfig) -> dict:
    dims = env_dims(cfg)
    return {p: make_learner(cfg, p, dims).snapshot().weights for p in cfg.population.policy_ids}


@pytest.mark.parametrize("device", ["auto"] + (["cuda"] if CUDA else []))
def test_play_pairs_on_a_device_matches_cpu(device):
    cfg = smoke()
    weights = eval_weights(cfg)
    pairs = [(0, 0), (0, 2)]
    ref = play_pairs(cfg.env, cfg.network, weights, pairs, games=12, seed=3, batch=8)
    got = play_pairs(cfg.env, cfg.network, weights, pairs, games=12, seed=3, batch=8, device=device)
    for pair in pairs:
        a, b = ref[pair].moves, got[pair].moves
        width = max(a.shape[1], b.shape[1])
        a, b = (np.pad(m, ((0, 0), (0, width - m.shape[1])), constant_values=-1) for m in (a, b))
        # greedy games agree unless two Q-values tie to float precision (possible on a GPU)
        same = (a == b).all(1).mean()
        assert same >= (1.0 if device == "auto" and not CUDA else 0.9), (pair, same)
        if not CUDA:
            assert np.array_equal(ref[pair].scores, got[pair].scores)


@pytest.mark.parametrize("rollout_device", ["cpu", "auto"])
def test_both_runtimes_evaluate_on_the_workers_device(monkeypatch, rollout_device):
    """One evaluation call (`pbt.runner.play_evaluation`) for both runtimes, given
    `rollout.device`; the Ray task reserves a worker's GPU share when the workers act on one."""
    pytest.importorskip("ray")
    from pbt import ray_runtime, runner

    cfg = load_config(PoolConfig, PAPER, overrides=[f"rollout.device={rollout_device}",
                                                    "ray.worker_num_gpus=0.25"])
    seen: list = []

    def fake_report(*args, device="missing", **kw):
        seen.append(device)
        return {}, {}

    monkeypatch.setattr(runner, "evaluation_report", fake_report)
    serial = types.SimpleNamespace(cfg=cfg, store=types.SimpleNamespace(get=dict))
    runner.SerialRunner.evaluation(serial)  # type: ignore[arg-type]
    ray_runtime._remote_eval._function(cfg, {})  # the task's body, called in this process
    assert seen == [rollout_device, rollout_device]
    asked: dict = {}
    monkeypatch.setattr(ray_runtime, "_remote_eval", types.SimpleNamespace(
        options=lambda **kw: asked.update(kw) or types.SimpleNamespace(remote=lambda *a: "ref")))
    ray_side = types.SimpleNamespace(demand=Demand.of(cfg), _cfg_ref=None, _weights=dict)
    assert ray_runtime.RayRunner._eval_task(ray_side) == "ref"  # type: ignore[arg-type]
    share = 0.25 if rollout_device != "cpu" else 0.0
    assert asked == {"num_cpus": 0, "num_gpus": share}
    # ... and the placement counts that share once (one evaluation at a time)
    assert Demand.of(cfg).gpus == pytest.approx(4 * 1 + 40 * 0.25 + share)
    if share:
        assert Demand.of(cfg).describe().endswith("(4 learners x 1 + 40 workers x 0.25 + evaluation 0.25)")


def test_evaluate_cli_takes_a_device():
    args = evaluate.parse_args(["--method", "m", "a", "b"])
    assert args.device == "cpu"
    assert evaluate.parse_args(["--method", "m", "a", "--device", "auto"]).device == "auto"


@no_cuda
def test_evaluate_cli_cuda_without_a_gpu_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    line = refused(["--method", "m", tmp_path / "nowhere", "--device", "cuda", "--out", tmp_path / "out"],
                   capsys, evaluate.main)
    assert line.startswith("evaluate.py: error: --device cuda: torch sees no CUDA device"), line


# ------------------------------------------------------------------ what the hot paths read back


def fixed_batches(n: int = 3, B: int = 4, obs_dim: int = 12, A: int = 7, seed: int = 0):
    rng = np.random.default_rng(seed)
    sp = collate([make_episode(int(T), obs_dim, A, rng=rng) for T in rng.integers(5, 12, B)], 0,
                 is_weight=rng.uniform(0.3, 1.0, B))
    xp = collate([make_episode(int(T), obs_dim, A, policy_ids=(0, n) if b % 2 else (n, 0), kind="xp",
                               rng=rng) for b, T in enumerate(rng.integers(5, 12, B))], 0)
    return sp, xp


NET = NetworkConfig(ff_hidden=16, lstm_hidden=16, lstm_layers=2)


def learners(device: str, alpha: float = 0.1, n: int = 3, **kw):
    cfg = LearnerConfig(trajedi=TrajediConfig(alpha=alpha), device=device, seed=0, **kw)
    members = [R2D2Learner(p, n, 12, 7, 5, NET, LearnerConfig(seed=p)).snapshot() for p in range(n)]
    return R2D2Learner(0, n, 12, 7, 5, NET, cfg), members


READS = ("cpu", "item", "tolist", "__float__", "__int__", "__bool__", "__index__")


@pytest.fixture
def project_reads(monkeypatch):
    """Counts, per method, the tensor reads (`.cpu()`, `.item()`, `float(t)`, ...) made by the
    project's own code (agents/, pbt/): on an accelerator each one is a host-device sync."""
    counts: dict[str, int] = {}

    def wrap(name):
        orig = getattr(torch.Tensor, name)

        def counted(self, *a, **k):
            if sys._getframe(1).f_code.co_filename.startswith(PROJECT):
                counts[name] = counts.get(name, 0) + 1
            return orig(self, *a, **k)
        return counted

    for name in READS:
        monkeypatch.setattr(torch.Tensor, name, wrap(name))
    return counts


def test_an_update_reads_back_once(project_reads):
    sp, xp = fixed_batches()
    for kw in ({}, {"member_eval": "stacked"}):
        learner, members = learners("cpu", **kw)
        learner.update(sp, xp, members)  # warm-up: member networks loaded (once per version)
        project_reads.clear()
        out = learner.update(sp, xp, members)
        assert project_reads == {"cpu": 1}, project_reads
        assert out["sp_priorities"].dtype == np.float64 and out["sp_priorities"].shape == (4,)
        assert isinstance(out["loss"], float) and isinstance(out["jsd"], float)
        assert isinstance(out["num_updates"], int) and isinstance(out["target_synced"], bool)


def test_an_acting_step_reads_back_once(project_reads):
    worker = playing_worker(smoke("exploration.mode=epsilon"))
    worker.run(3)
    project_reads.clear()
    worker.run(5)
    assert project_reads == {"cpu": 5}, project_reads


def test_member_snapshots_load_once_per_version(monkeypatch):
    sp, xp = fixed_batches()
    learner, members = learners("cpu")
    loads = []
    orig = RecurrentQNet.load_state_dict
    monkeypatch.setattr(RecurrentQNet, "load_state_dict",
                        lambda self, *a, **k: loads.append(1) or orig(self, *a, **k))
    for _ in range(3):
        learner.update(sp, None, members)
    assert len(loads) == 2  # the two other members, once each
    members[1] = dataclasses.replace(members[1], version=members[1].version + 1)
    learner.update(sp, None, members)
    assert len(loads) == 3


def test_trajedi_weights_are_checked_on_the_host():
    sp, _ = fixed_batches()
    learner, members = learners("cpu")
    for bad, what in ((np.nan, "finite and non-negative"), (-1.0, "finite and non-negative")):
        w = sp.is_weight.copy()
        w[1] = bad
        with pytest.raises(ValueError, match=rf"^sp_batch\.is_weight: .*{what}"):
            learner.update(dataclasses.replace(sp, is_weight=w), None, members)
    with pytest.raises(ValueError, match=r"^sp_batch\.is_weight: .*positive sum"):
        learner.update(dataclasses.replace(sp, is_weight=np.zeros_like(sp.is_weight)), None, members)
    # a plain learner (no TrajeDi term) trains on such weights as before
    plain, _ = learners("cpu", alpha=0.0)
    plain.update(dataclasses.replace(sp, is_weight=np.zeros_like(sp.is_weight)), None, members)
    # the surrogate itself still checks values unless told they were checked
    logp = -torch.rand(3, 2, 4)
    mask = torch.ones(2, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match="finite and non-negative"):
        trajedi_surrogate(logp, 0, mask, 0.5, sample_weight=torch.tensor([1.0, float("nan")]))
    trajedi_surrogate(logp, 0, mask, 0.5, sample_weight=torch.tensor([1.0, float("nan")]),
                      check_weights=False)
    with pytest.raises(ValueError, match="sample_weight must have shape"):
        trajedi_surrogate(logp, 0, mask, 0.5, sample_weight=torch.ones(3), check_weights=False)


def test_select_actions_without_checks_picks_the_same():
    q = torch.randn(64, 7)
    legal = torch.rand(64, 7) < 0.5
    legal[:, -1] = True
    eps = torch.rand(64)
    for mode in ("epsilon", "boltzmann", "greedy"):
        cfg = ExplorationConfig(mode=mode)  # type: ignore[arg-type]
        a = select_actions(q, legal, eps, cfg, torch.Generator().manual_seed(1))
        b = select_actions(q, legal, eps, cfg, torch.Generator().manual_seed(1), check=False)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


# ------------------------------------------------------------------ benchmarks/gpu_check.py


def test_gpu_check_dry_run_on_cpu():
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "gpu_check.py"), "--dry-run-cpu",
                           "--serial-s", "1"], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert not [k for k in res if k.startswith("error_")], res
    for key in ("update_s_plain", "update_s_trajedi_n3", "update_s_trajedi_n3_stacked", "ratio_trajedi_n3",
                "act_net_slot_steps_per_s_b8", "act_worker_slot_steps_per_s_b16", "serial_updates_per_s",
                "serial_env_steps_per_s", "serial_eval_sp_member0", "serial_eval_sp_br", "wall_s"):
        assert key in res, (key, sorted(res))
    assert res["device"] == "cpu" and res["dry_run"] is True
    assert res["serial_eval_games"] == 8


@no_cuda
def test_gpu_check_without_cuda_refuses_in_one_line():
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "gpu_check.py")], capture_output=True,
                          text=True, timeout=120, cwd=REPO)
    assert proc.returncode == 2 and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gpu_check.py: no CUDA device"), proc.stderr


# ------------------------------------------------------------------ CUDA against CPU


@pytest.fixture
def exact_fp32():
    """No TF32 in matmuls or cuDNN while comparing with the CPU."""
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


@needs_cuda
def test_cuda_acting_matches_cpu(exact_fp32):
    net = RecurrentQNet(12, 7, 5, NET).eval()
    gpu = RecurrentQNet(12, 7, 5, NET).eval().cuda()
    gpu.load_state_dict(net.state_dict())
    rng = np.random.default_rng(0)
    state = net.initial_state(32)
    gstate = gpu.initial_state(32)
    for _ in range(6):
        obs = torch.as_tensor(rng.integers(0, 2, (32, 12)), dtype=torch.float32)
        legal = torch.as_tensor(rng.random((32, 7)) < 0.5)
        legal[:, -1] = True
        q, state = net.step(obs, legal, state)
        gq, gstate = gpu.step(obs.cuda(), legal.cuda(), gstate)
        torch.testing.assert_close(gq.cpu(), q, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(policy_log_probs(gq, legal.cuda(), 0.25).cpu(),
                                   policy_log_probs(q, legal, 0.25), rtol=1e-4, atol=1e-4)
    # the whole worker: same snapshots, same inputs, mixed policies, greedy
    cfg = smoke("exploration.mode=greedy")
    ref, dev = playing_worker(cfg), playing_worker(load_config(PoolConfig, SMOKE, overrides=[
        "runtime=serial", "rollout.games_per_worker=8", "exploration.mode=greedy", "rollout.device=cuda"]))
    ref._start()
    dev._start()
    agree = []
    for _ in range(40):
        out = ref.out
        a, lp = ref._act(out.obs, out.legal)
        b, lq = dev._act(out.obs, out.legal)
        agree.append((a == b).mean())
        torch.testing.assert_close(dev.policies.h.cpu(), ref.policies.h, rtol=1e-3, atol=1e-4)
        nxt = ref.env.step(a)
        for g in np.flatnonzero(nxt.done):
            ref._assign(int(g))
            dev._assign(int(g))
        ref.out = nxt
    assert np.mean(agree) >= 0.99


@needs_cuda
def test_cuda_learning_matches_cpu(exact_fp32):
    sp, xp = fixed_batches()
    cpu, members = learners("cpu")
    gpu, _ = learners("cuda")
    a = cpu.update(sp, xp, members)
    b = gpu.update(sp, xp, members)
    for key in ("loss", "td_loss", "aux_loss", "trajedi_loss", "jsd", "q_mean", "grad_norm", "is_mean"):
        assert b[key] == pytest.approx(a[key], rel=1e-3, abs=1e-5), key
    np.testing.assert_allclose(b["sp_priorities"], a["sp_priorities"], rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(b["xp_priorities"], a["xp_priorities"], rtol=1e-3, atol=1e-5)
    for (name, p), q in zip(cpu.net.named_parameters(), gpu.net.parameters(), strict=True):
        torch.testing.assert_close(q.grad.cpu(), p.grad, rtol=1e-3, atol=1e-5, msg=name)
        torch.testing.assert_close(q.detach().cpu(), p.detach(), rtol=1e-4, atol=1e-6, msg=name)


def sync_warnings(fn) -> int:
    torch.cuda.synchronize()
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            fn()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return sum("synchronizing CUDA operation" in str(w.message) for w in seen)


@needs_cuda
def test_cuda_update_and_acting_step_sync_once():
    sp, xp = fixed_batches()
    learner, members = learners("cuda")
    learner.update(sp, xp, members)  # warm-up: member nets, pinned buffers, kernel matrices
    # the read-back, and at most the wait on the pinned buffer's last copy
    assert sync_warnings(lambda: learner.update(sp, xp, members)) <= 2
    worker = playing_worker(load_config(PoolConfig, SMOKE, overrides=[
        "runtime=serial", "rollout.games_per_worker=8", "rollout.device=cuda"]))
    worker.run(3)
    assert sync_warnings(lambda: worker.run(5)) == 5


DEVICE_STRINGS = ["cpu", "cuda", "cuda:0", "cuda:12", "cpu:0", "gpu0", "cuda:x", "cuda:-1", "CUDA",
                  "mps", "meta", "", "cuda:", "cuda:01", " cuda", "cuda :0"]


@pytest.mark.parametrize("device", DEVICE_STRINGS)
def test_learner_device_check_without_torch_agrees_with_torch(device):
    # agents/config.py checks the string without importing torch; the reference is torch itself
    try:
        torch_ok = torch.device(device).type in ("cpu", "cuda")
    except (RuntimeError, TypeError, ValueError):
        torch_ok = False
    try:
        LearnerConfig(device=device)
        ours = True
    except ConfigError:
        ours = False
    assert ours == torch_ok
