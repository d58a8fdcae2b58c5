"""population.br_weighting: how the BR's update weighs its SP against its XP (eq. 7 or 1:1).

The mapping (pbt.schedule.batch_plan, docs/design.md §10): under 'eq7' the BR of n members
splits T = learner.batch_size + xp_batch_size episodes as xp = round(T n / (n + 1)),
sp = T - xp, with loss weights 2/(n+1) (SP) and 2n/(n+1) (XP); under 'equal', and for every
member, (learner.batch_size, xp_batch_size) with weights 1:1. The values below are worked out
by hand from that rule.
"""

from __future__ import annotations

import dataclasses
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import make_episode

from agents.learner import LearnerConfig, R2D2Learner
from agents.r2d2 import NetworkConfig
from pbt.base.config import ConfigError, load_config, to_dict
from pbt.base.core import RolloutStats
from pbt.builder import make_buffers, make_learner
from pbt.checkpoint import CheckpointError, CheckpointWriter, open_checkpoint
from pbt.pool_config import RESUME_MAY_CHANGE, PoolConfig, config_defaults
from pbt.schedule import BatchPlan, Coordinator, FlowConfig, PopulationConfig, batch_plan
from replay.collate import collate

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


@pytest.mark.parametrize("n, sp, xp, br_plan", [
    # n = 2, 64 + 64: T = 128, 128 * 2/3 = 85.33 -> 85 XP, 43 SP; weights 2/3 and 4/3
    (2, 64, 64, BatchPlan(43, 85, 2 / 3, 4 / 3)),
    # n = 3, 32 + 32: T = 64, 64 * 3/4 = 48 XP, 16 SP; weights 1/2 and 3/2
    (3, 32, 32, BatchPlan(16, 48, 0.5, 1.5)),
    # n = 2, 128 + 32 (the dataclass defaults): T = 160, 106.67 -> 107 XP, 53 SP
    (2, 128, 32, BatchPlan(53, 107, 2 / 3, 4 / 3)),
    # n = 1: eq. 7 is J(BR) + J_XP(BR, pi_1), 1:1; T = 10 -> 5 + 5
    (1, 8, 2, BatchPlan(5, 5, 1.0, 1.0)),
    # rounding never empties a batch: T = 2, n = 3 -> 1.5 -> 2, clamped to T - 1 = 1
    (3, 1, 1, BatchPlan(1, 1, 0.5, 1.5)),
])
def test_eq7_plan_by_hand(n, sp, xp, br_plan):
    pop = PopulationConfig(n_members=n, train_br=True, br_weighting="eq7")
    got = batch_plan(pop, pop.br, sp, xp)
    assert (got.sp, got.xp) == (br_plan.sp, br_plan.xp)
    assert got.sp_weight == pytest.approx(br_plan.sp_weight)
    assert got.xp_weight == pytest.approx(br_plan.xp_weight)
    # the expected loss is eq. 7's: XP weight n times the SP weight, total weight 2 as in 1:1
    assert got.xp_weight == pytest.approx(n * got.sp_weight)
    assert got.sp + got.xp == sp + xp  # same cost per update as 'equal'
    for member in range(n):  # members: J(pi_i) + J_XP(BR, pi_i), 1:1 under either key
        assert batch_plan(pop, member, sp, xp) == BatchPlan(sp, xp, 1.0, 1.0)


def test_equal_and_no_br_plans():
    eq = PopulationConfig(n_members=2, train_br=True, br_weighting="equal")
    assert batch_plan(eq, eq.br, 64, 64) == BatchPlan(64, 64, 1.0, 1.0)
    solo = PopulationConfig(n_members=1, train_br=False)
    assert batch_plan(solo, 0, 64, 64) == BatchPlan(64, 0, 1.0, 1.0)
    assert PopulationConfig().br_weighting == "eq7"  # the default for new configs


def test_coordinator_counts_the_plans_samples():
    pop = PopulationConfig(n_members=2, train_br=True, br_weighting="eq7")
    coord = Coordinator(pop, FlowConfig(), 64, 64)
    assert coord.batch_sizes(pop.br) == (43, 85)
    assert coord.batch_sizes(0) == coord.batch_sizes(1) == (64, 64)


def test_bad_value_is_one_line_error_naming_the_key():
    with pytest.raises(ConfigError) as info:
        load_config(PoolConfig, {"population": {"br_weighting": "paper"}})
    assert info.value.key == "population.br_weighting" and "\n" not in str(info.value)
    with pytest.raises(ConfigError) as info:
        PopulationConfig(br_weighting="paper")  # type: ignore[arg-type]
    assert info.value.key == "br_weighting" and "'eq7' or 'equal'" in str(info.value)


def _games(pop: PopulationConfig, sp: int, xp: int) -> RolloutStats:
    """`sp` SP games of the BR and `xp` XP games of member 0 with it (its XP buffer gets each)."""
    br = pop.br
    ids = np.array([[br, br]] * sp + [[0, br]] * xp, np.int64)
    E = len(ids)
    return RolloutStats(worker=0, env_steps=E, seconds=0.0, policy_ids=ids,
                        is_xp=np.array([False] * sp + [True] * xp), score=np.zeros(E, np.int64),
                        length=np.ones(E, np.int64), policy_versions=np.zeros((E, 2), np.int64))


def test_eq7_br_warms_up_until_its_larger_xp_batch_fits():
    """PoolConfig checks flow.warmup_episodes against the configured batch sizes; the eq7 BR
    (85 XP episodes per update for 64 + 64, n = 2) waits until its XP buffer holds 85."""
    data = {"learner": {"batch_size": 64}, "xp_batch_size": 64, "flow": {"warmup_episodes": 64},
            "population": {"n_members": 2, "train_br": True}}
    cfg = load_config(PoolConfig, data)  # accepted
    pop = cfg.population
    coord = Coordinator(pop, dataclasses.replace(cfg.flow, max_samples_per_insert=0), 64, 64)
    coord.record_rollout(_games(pop, 64, 84))
    assert not coord.may_update(pop.br) and coord.blocked[pop.br] == "warmup"
    coord.record_rollout(_games(pop, 0, 1))
    coord.may_update(pop.br)
    assert coord.blocked.get(pop.br) != "warmup"  # warm now (it may wait for the members)
    equal = dataclasses.replace(pop, br_weighting="equal")
    coord = Coordinator(equal, dataclasses.replace(cfg.flow, max_samples_per_insert=0), 64, 64)
    coord.record_rollout(_games(equal, 64, 64))
    coord.may_update(equal.br)
    assert coord.blocked.get(equal.br) != "warmup"


def test_every_shipped_config_keeps_equal():
    """Existing configs were run 1:1; their results (and tests/test_digest.py) stay valid."""
    for path in sorted((ROOT / "configs").rglob("*.yaml")):
        text = path.read_text()
        if not re.search(r"^population:", text, re.M) or path.parent.name == "zsc2":
            continue  # not a PoolConfig (toy experiments), or written after the key
        assert load_config(PoolConfig, path).population.br_weighting == "equal", path


TINY = {"name": "w", "runtime": "serial", "game": "signal",
        "network": {"ff_hidden": 8, "lstm_hidden": 8, "lstm_layers": 1},
        "learner": {"batch_size": 6}, "xp_batch_size": 6, "replay": {"capacity": 100},
        "flow": {"warmup_episodes": 16}, "population": {"n_members": 2, "train_br": True}}


def test_builder_wires_the_plan_into_buffers_and_learner():
    from pbt.builder import env_dims

    cfg = load_config(PoolConfig, TINY)
    dims = env_dims(cfg)
    br = cfg.population.br
    # T = 12, n = 2: 8 XP, 4 SP, weights 2/3, 4/3
    buf = make_buffers(cfg, br)
    assert (buf.sp_batch, buf.xp_batch) == (4, 8)
    assert make_learner(cfg, br, dims).batch_weights == pytest.approx({"sp": 2 / 3, "xp": 4 / 3})
    assert make_learner(cfg, 0, dims).batch_weights == {"sp": 1.0, "xp": 1.0}
    assert (make_buffers(cfg, 0).sp_batch, make_buffers(cfg, 0).xp_batch) == (6, 6)


def test_learner_loss_is_the_weighted_sum_of_its_batch_losses():
    D, A, H, n = 12, 7, 5, 2
    net = NetworkConfig(ff_hidden=16, ff_layers=1, lstm_hidden=16, lstm_layers=1)
    cfg = LearnerConfig(seed=3, discount=0.9, lr=1e-3)
    rng = np.random.default_rng(0)
    sp = collate([make_episode(int(rng.integers(2, 7)), D, A, H, policy_ids=(n, n), kind="sp",
                               rng=rng) for _ in range(4)], n)
    xp = collate([make_episode(int(rng.integers(2, 7)), D, A, H,
                               policy_ids=(0, n) if b % 2 else (n, 1), kind="xp", rng=rng)
                  for b in range(5)], n)

    def loss(sp_b, xp_b, w=(1.0, 1.0)) -> float:
        return R2D2Learner(n, n, D, A, H, net, cfg, batch_weights=w).update(sp_b, xp_b)["loss"]

    l_sp, l_xp = loss(sp, None), loss(None, xp)
    assert loss(sp, xp) == pytest.approx(l_sp + l_xp, rel=1e-5)
    assert loss(sp, xp, (2 / 3, 4 / 3)) == pytest.approx(2 / 3 * l_sp + 4 / 3 * l_xp, rel=1e-5)
    with pytest.raises(ValueError, match="batch_weights"):
        R2D2Learner(n, n, D, A, H, net, cfg, batch_weights=(1.0, -1.0))


def _checkpoint(root: Path, stored: dict) -> Path:
    writer = CheckpointWriter(root / "checkpoints")
    with writer.begin("000000000001") as stage:
        stage.save_state("x", {"a": 1})
        stage.commit(config=stored, meta={})
    return root


def test_resume_refuses_a_changed_weighting(tmp_path):
    """population is not in RESUME_MAY_CHANGE: the BR's objective may not change mid-run."""
    cfg = load_config(PoolConfig, {**TINY, "population": {**TINY["population"],
                                                           "br_weighting": "equal"}})
    now = to_dict(cfg)
    ckpt = _checkpoint(tmp_path / "a", now)
    open_checkpoint(ckpt, expected_config=now, ignore=RESUME_MAY_CHANGE, defaults=config_defaults())
    eq7 = {**now, "population": {**now["population"], "br_weighting": "eq7"}}
    with pytest.raises(CheckpointError, match="population.br_weighting: 'equal' .checkpoint. "
                                              "vs 'eq7' .now."):
        open_checkpoint(ckpt, expected_config=eq7, ignore=RESUME_MAY_CHANGE,
                        defaults=config_defaults())
    # a checkpoint from before the key was trained 1:1: its missing key reads as 'equal'
    old = {**now, "population": {k: v for k, v in now["population"].items()
                                 if k != "br_weighting"}}
    ckpt_old = _checkpoint(tmp_path / "b", old)
    open_checkpoint(ckpt_old, expected_config=now, ignore=RESUME_MAY_CHANGE,
                    defaults=config_defaults())
    with pytest.raises(CheckpointError, match="br_weighting"):
        open_checkpoint(ckpt_old, expected_config=eq7, ignore=RESUME_MAY_CHANGE,
                        defaults=config_defaults())
