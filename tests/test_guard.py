"""The reward guard of the TrajeDi weight (agents/guard.py): the update rule against steps worked
by hand, the gate variant, warm-up, state round trips, the config checks, and its use in the
R2D2 learner (the weight in the loss is alpha_eff; guard off changes nothing), in the metrics
and in the tabular toys' per-member weighting."""

from __future__ import annotations

import dataclasses
import io
import json

import numpy as np
import pytest
import torch
from test_learner import (
    N_MEMBERS,
    NET,
    TRAJEDI_KEYS,
    A,
    D,
    H,
    batch,
    episodes,
    member_snapshots,
    params,
)

from agents.guard import RestoreGuard, RewardGuard, TrajediGuardConfig
from agents.learner import LearnerConfig, R2D2Learner, TrajediConfig, sp_return
from agents.tabular import (
    TableSpec,
    init_logits,
    policy_log_probs,
    population_trajedi_loss,
    sample_trajectories,
    step_log_probs,
    trajectory_log_probs,
)
from envs.toys import complete_tree
from pbt.base.config import ConfigError, load_config
from pbt.base.trajedi import trajedi_surrogate
from pbt.metrics import RunMetrics
from pbt.pool_config import PoolConfig
from pbt.schedule import Coordinator

# ------------------------------------------------------------------ the rule, by hand
#
# alpha = 2, tolerance 0.1, lr 0.5, ema 0.5, warmup 1 update, lambda_max 0.5, scale |J_ref|.
# est = 0.5 est + 0.5 x (the first x initialises); ref = max(ref, est);
# c = ref - 0.1 |ref|; slack = (est - c) / |ref|; lam = clip(lam - 0.5 slack, 0, 0.5);
# weight = 2 / (1 + lam), 0 during warm-up (lam held at 0).
#
# step  x    est     ref     c        slack                          lam                      weight
#  1    4    4       4       3.6      (4 - 3.6)/4 = 0.1              warm-up: 0               0
#  2    6    5       5       4.5      (5 - 4.5)/5 = 0.1              max(0, 0 - 0.05) = 0     2
#  3    2    3.5     5       4.5      (3.5 - 4.5)/5 = -0.2           0 + 0.1 = 0.1            2/1.1
#  4    2    2.75    5       4.5      (2.75 - 4.5)/5 = -0.35         0.1 + 0.175 = 0.275      2/1.275
#  5    0    1.375   5       4.5      (1.375 - 4.5)/5 = -0.625       0.5875 -> clip 0.5       2/1.5
#  6    10   5.6875  5.6875  5.11875  (5.6875 - 5.11875)/5.6875 = 0.1  0.5 - 0.05 = 0.45       2/1.45
XS = [4.0, 6.0, 2.0, 2.0, 0.0, 10.0]
HAND = [  # (est, ref, slack, lam, weight)
    (4.0, 4.0, 0.1, 0.0, 0.0),
    (5.0, 5.0, 0.1, 0.0, 2.0),
    (3.5, 5.0, -0.2, 0.1, 2 / 1.1),
    (2.75, 5.0, -0.35, 0.275, 2 / 1.275),
    (1.375, 5.0, -0.625, 0.5, 2 / 1.5),
    (5.6875, 5.6875, 0.1, 0.45, 2 / 1.45),
]
CFG = TrajediGuardConfig(mode="lagrange", tolerance=0.1, lr=0.5, ema=0.5, warmup_updates=1,
                         lambda_max=0.5)


def test_lagrange_rule_matches_hand_computed_steps():
    guard = RewardGuard(CFG, alpha=2.0)
    for x, (est, ref, slack, lam, weight) in zip(XS, HAND, strict=True):
        s = guard.update(x)
        got = (s.estimate, s.reference, s.slack, s.lam, s.weight)
        assert got == pytest.approx((est, ref, slack, lam, weight), rel=1e-12, abs=1e-12)
        assert all(isinstance(v, float) for v in got)


def test_gate_variant_switches_between_alpha_and_zero():
    # same returns, no warm-up: slack 0.1, 0.1, -0.2, -0.35, -0.625, 0.1 (table above)
    guard = RewardGuard(dataclasses.replace(CFG, mode="gate", warmup_updates=0), alpha=2.0)
    states = [guard.update(x) for x in XS]
    assert [s.weight for s in states] == [2.0, 2.0, 0.0, 0.0, 0.0, 2.0]
    assert [s.lam for s in states] == [0.0] * 6
    assert [s.slack for s in states] == pytest.approx([h[2] for h in HAND], rel=1e-12)


def test_warmup_holds_weight_and_lambda_at_zero_while_the_reference_forms():
    guard = RewardGuard(dataclasses.replace(CFG, warmup_updates=3, lambda_max=100.0), alpha=2.0)
    states = [guard.update(x) for x in XS[:4]]
    # steps 1-3 are warm-up: weight 0 and lam 0 even at step 3's negative slack (-0.2)
    assert [s.weight for s in states[:3]] == [0.0, 0.0, 0.0]
    assert [s.lam for s in states[:3]] == [0.0, 0.0, 0.0]
    assert states[2].slack == pytest.approx(-0.2)
    # step 4: lam = 0 - 0.5 x (-0.35) = 0.175, weight 2 / 1.175
    assert states[3].lam == pytest.approx(0.175) and states[3].weight == pytest.approx(2 / 1.175)


def test_fixed_scale_normalises_the_slack():
    guard = RewardGuard(dataclasses.replace(CFG, scale=10.0, warmup_updates=0), alpha=2.0)
    s = [guard.update(x) for x in XS[:3]][-1]
    assert s.slack == pytest.approx((3.5 - 4.5) / 10)  # step 3 with scale 10
    assert s.lam == pytest.approx(0.05)


def test_negative_reference_lowers_the_threshold_by_tolerance_times_abs_ref():
    # rewards below 0 (e.g. a penalised game): c = ref - 0.1 |ref| lies BELOW ref; the naive
    # (1 - tolerance) ref = -3.6 would lie above it and call the first step a violation.
    # step  x    est    ref   c     slack                       lam                    weight
    #  1   -4   -4     -4    -4.4  (-4 + 4.4)/4 = 0.1           max(0, -0.05) = 0      2
    #  2   -6   -5     -4    -4.4  (-5 + 4.4)/4 = -0.15         0 + 0.075 = 0.075      2/1.075
    #  3   -4.4 -4.7   -4    -4.4  (-4.7 + 4.4)/4 = -0.075      0.075 + 0.0375 = 0.1125 2/1.1125
    guard = RewardGuard(dataclasses.replace(CFG, warmup_updates=0), alpha=2.0)
    hand = [(-4.0, -4.0, 0.1, 0.0, 2.0), (-5.0, -4.0, -0.15, 0.075, 2 / 1.075),
            (-4.7, -4.0, -0.075, 0.1125, 2 / 1.1125)]
    for x, expected in zip([-4.0, -6.0, -4.4], hand, strict=True):
        s = guard.update(x)
        assert (s.estimate, s.reference, s.slack, s.lam, s.weight) == \
            pytest.approx(expected, rel=1e-12, abs=1e-12)
    # the restore guard's 'best_eval' floor uses the same rule: best -4 gives floor -4.4
    restore = RestoreGuard(TrajediGuardConfig(mode="restore", floor="best_eval", tolerance=0.1),
                           alpha=1.0)
    restore.check(-4.0, num_updates=1)
    assert restore.floor() == pytest.approx(-4.4, rel=1e-12)
    assert restore.check(-4.3, num_updates=2).keep  # -4.3 >= -4.4 (the naive floor -3.6 fails it)


def test_array_guard_is_independent_scalar_guards():
    xs = np.array([[4.0, 1.0], [6.0, 0.5], [2.0, 3.0], [2.0, 0.0]])
    vec = RewardGuard(CFG, alpha=2.0, shape=(2,))
    scalars = [RewardGuard(CFG, alpha=2.0) for _ in range(2)]
    for row in xs:
        v = vec.update(row)
        for k in range(2):
            s = scalars[k].update(row[k])
            assert (v.weight[k], v.slack[k], v.lam[k], v.reference[k]) == \
                (s.weight, s.slack, s.lam, s.reference)
    with pytest.raises(ValueError, match="observed return has shape"):
        vec.update(1.0)
    with pytest.raises(ValueError, match="must be finite"):
        RewardGuard(CFG, alpha=2.0).update(float("nan"))


@pytest.mark.parametrize("shape", [(), (3, 2)])
def test_state_round_trip_continues_exactly(shape):
    rng = np.random.default_rng(0)
    a = RewardGuard(CFG, alpha=2.0, shape=shape)
    for _ in range(4):
        a.update(rng.random(shape) * 5)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = RewardGuard(CFG, alpha=2.0, shape=shape)
    b.load_state_dict(torch.load(buf, weights_only=True))
    assert b.count == 4
    for _ in range(3):
        x = rng.random(shape) * 5
        sa, sb = a.update(x), b.update(x)
        for p, q in zip(dataclasses.astuple(sa), dataclasses.astuple(sb), strict=True):
            assert np.array_equal(p, q)
    with pytest.raises(ValueError, match="shape"):
        RewardGuard(CFG, alpha=2.0, shape=(2,)).load_state_dict(a.state_dict())


@pytest.mark.parametrize("key, value, message", [
    ("tolerance", 1.0, "tolerance: must be in [0, 1), got 1.0"),
    ("tolerance", -0.1, "tolerance: must be in [0, 1), got -0.1"),
    ("lr", 0.0, "lr: must be finite and > 0, got 0.0"),
    ("lr", float("inf"), "lr: must be finite and > 0, got inf"),
    ("ema", 1.0, "ema: must be in (0, 1), got 1.0"),
    ("warmup_updates", -1, "warmup_updates: must be >= 0, got -1"),
    ("lambda_max", float("inf"), "lambda_max: must be finite and > 0, got inf"),
    ("scale", 0.0, "scale: must be finite and > 0, or null, got 0.0"),
])
def test_config_checks_are_one_line_errors_naming_the_key(key, value, message):
    with pytest.raises(ConfigError) as err:
        TrajediGuardConfig(**{key: value})
    assert str(err.value) == message
    with pytest.raises(ConfigError) as err:
        load_config(PoolConfig, "configs/smoke.yaml", [f"learner.trajedi.guard.{key}={value}"])
    assert str(err.value).startswith(f"learner.trajedi.guard.{key}: ")  # from YAML, the full key
    assert "\n" not in str(err.value)


def test_config_refuses_a_guard_without_trajedi_and_unknown_modes():
    with pytest.raises(ConfigError, match=r"^guard.mode: 'lagrange' guards the TrajeDi weight"):
        TrajediConfig(alpha=0.0, guard=TrajediGuardConfig(mode="lagrange"))
    with pytest.raises(ConfigError, match=r"learner.trajedi.guard.mode: expected one of"):
        load_config(PoolConfig, "configs/smoke.yaml", ["learner.trajedi.guard.mode=on"])
    assert TrajediConfig().guard.mode == "off"


# ------------------------------------------------------------------------ the learner


def guarded_learner(alpha: float = 0.5, mode: str = "lagrange", seed: int = 0, **guard) -> R2D2Learner:
    tj = TrajediConfig(alpha=alpha, gamma=0.7, is_clip=2.0,
                       guard=TrajediGuardConfig(mode=mode, **guard))
    cfg = LearnerConfig(trajedi=tj, seed=seed, discount=0.9, lr=1e-3)
    return R2D2Learner(0, N_MEMBERS, D, A, H, NET, cfg)


def plain_learner(alpha: float, seed: int = 0) -> R2D2Learner:
    tj = TrajediConfig(alpha=alpha, gamma=0.7, is_clip=2.0)
    return R2D2Learner(0, N_MEMBERS, D, A, H, NET, LearnerConfig(trajedi=tj, seed=seed,
                                                                  discount=0.9, lr=1e-3))


def test_sp_return_is_the_mean_final_score():
    eps = episodes(50)
    assert sp_return(batch(eps)) == pytest.approx(np.mean([e.reward.sum() for e in eps]))
    w = np.array([1.0, 0.0, 0.0, 0.0, 1.0])
    assert sp_return(batch(eps, weights=w)) == pytest.approx(
        (eps[0].reward.sum() + eps[4].reward.sum()) / 2)


def test_trajedi_weight_in_the_loss_is_alpha_eff():
    snaps = member_snapshots()
    sp, xp = batch(episodes(51)), batch(episodes(52, kind="xp"))
    g = guarded_learner(alpha=0.5, ema=0.5, tolerance=0.1, lr=0.5)
    # a multiplier already at 1.5 and a reference the batch falls short of: the guard raises lam
    ref = sp_return(sp) + 2.0
    g.guard.load_state_dict({"count": 7, "estimate": ref, "reference": ref, "lam": 1.5})
    out = g.update(sp, xp, snaps)
    est = 0.5 * ref + 0.5 * sp_return(sp)
    slack = (est - (ref - 0.1 * abs(ref))) / abs(ref)
    lam = 1.5 - 0.5 * slack
    assert slack < 0 and out["guard_lambda"] == pytest.approx(lam)
    assert out["alpha_eff"] == pytest.approx(0.5 / (1 + lam))
    assert out["guard_slack"] == pytest.approx(slack)
    assert out["guard_reference"] == pytest.approx(ref)
    # the same update with the plain weight alpha = alpha_eff, guard off: identical
    p = plain_learner(alpha=out["alpha_eff"])
    ref_out = p.update(sp, xp, snaps)
    assert ref_out["loss"] == out["loss"] and ref_out["trajedi_loss"] == out["trajedi_loss"]
    assert all(torch.equal(a, b) for a, b in zip(params(g), params(p), strict=True))
    assert "alpha_eff" not in ref_out and "guard" not in p.state_dict()


def test_guard_off_and_a_satisfied_gate_give_the_plain_update():
    snaps = member_snapshots()
    sp, xp = batch(episodes(53)), batch(episodes(54, kind="xp"))
    off = guarded_learner(mode="off")
    assert off.guard is None
    gate = guarded_learner(mode="gate")  # first update: slack = tolerance >= 0, weight alpha
    plain = plain_learner(alpha=0.5)
    o_off, o_gate, o_plain = off.update(sp, xp, snaps), gate.update(sp, xp, snaps), plain.update(sp, xp, snaps)
    assert o_gate["alpha_eff"] == 0.5
    assert o_off.keys() == o_plain.keys() and o_off["loss"] == o_plain["loss"] == o_gate["loss"]
    assert all(torch.equal(a, b) for a, b in zip(params(off), params(plain), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(params(gate), params(plain), strict=True))


def test_guard_state_is_in_the_learner_state_and_resumes_exactly():
    snaps = member_snapshots()
    a = guarded_learner(ema=0.5, lr=2.0, tolerance=0.0)
    for k in range(3):
        a.update(batch(episodes(60 + k)), batch(episodes(70 + k, kind="xp")), snaps)
    state = a.state_dict()
    assert state["guard"]["count"] == 3
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    b = guarded_learner(ema=0.5, lr=2.0, tolerance=0.0, seed=99)
    b.load_state_dict(torch.load(buf, weights_only=True))
    for k in range(2):
        sp, xp = batch(episodes(80 + k)), batch(episodes(90 + k, kind="xp"))
        oa, ob = a.update(sp, xp, snaps), b.update(sp, xp, snaps)
        for key in ("loss", "alpha_eff", "guard_slack", "guard_lambda", "guard_reference"):
            assert oa[key] == ob[key], key
    assert all(torch.equal(x, y) for x, y in zip(params(a), params(b), strict=True))
    # a state without guard state (an older checkpoint) loads when the guard is off ...
    old = {k: v for k, v in state.items() if k != "guard"}
    plain_learner(alpha=0.5).load_state_dict(old)
    # ... and is refused, naming the reason, when it is on (and the other way round)
    with pytest.raises(ValueError, match="no reward-guard state"):
        guarded_learner().load_state_dict(old)
    with pytest.raises(ValueError, match="holds reward-guard state"):
        plain_learner(alpha=0.5).load_state_dict(state)


def test_guard_extras_reach_per_member_tensorboard_tags():
    cfg = load_config(PoolConfig, "configs/smoke.yaml")
    pop = cfg.population
    coord = Coordinator(pop, cfg.flow, cfg.learner.batch_size, cfg.xp_batch_size)
    metrics = RunMetrics(pop.n_members, pop.policy_ids, pop.br)
    g = guarded_learner()
    out = g.update(batch(episodes(55)), None, member_snapshots())
    metrics.on_update(1, {k: v for k, v in out.items() if not k.endswith("priorities")})
    scalars = metrics.scalars(coord)
    for key in ("alpha_eff", "guard_slack", "guard_lambda", "guard_reference", "guard_estimate"):
        assert scalars[f"trajedi/{key}/member1"] == out[key]


def test_every_surrogate_statistic_reaches_a_trajedi_tensorboard_tag():
    # jsd_tangent and is_clipped_frac included (they once fell through to learner/<key>/<p>)
    cfg = load_config(PoolConfig, "configs/smoke.yaml")
    pop = cfg.population
    coord = Coordinator(pop, cfg.flow, cfg.learner.batch_size, cfg.xp_batch_size)
    metrics = RunMetrics(pop.n_members, pop.policy_ids, pop.br)
    out = plain_learner(alpha=0.5).update(batch(episodes(56)), None, member_snapshots())
    metrics.on_update(1, {k: v for k, v in out.items() if not k.endswith("priorities")})
    scalars = metrics.scalars(coord)
    for key in TRAJEDI_KEYS:
        assert scalars[f"trajedi/{key}/member1"] == out[key], key
    assert not [t for t in scalars if t.startswith("learner/") and t.split("/")[1] in TRAJEDI_KEYS]


# ------------------------------------------------------------------ the tabular toys


def test_population_member_weight_weights_each_members_own_surrogate():
    game = complete_tree(3, 1.0, 0.1)
    spec = TableSpec.from_game(game)
    G, n, B = 2, 3, 6
    gen = torch.Generator().manual_seed(0)
    logits = torch.nn.Parameter(init_logits(game, (G, n), "random", generator=gen))
    w = torch.tensor([[0.5, 0.0, 2.0], [1.0, 3.0, 0.25]], dtype=torch.float64)

    def step_of():
        return step_log_probs(policy_log_probs(logits, spec.legal), spec)

    idx = sample_trajectories(trajectory_log_probs(step_of(), spec), B, gen)
    for est in ("tangent", "exact"):
        loss, _ = population_trajedi_loss(step_of(), idx, spec.mask, 0.8, est, member_weight=w)
        (got,) = torch.autograd.grad(loss, logits)
        want = torch.zeros_like(logits)
        for g in range(G):
            for i in range(n):
                step = step_of()
                logp = step[g][:, idx[g, i]]  # [n, B, T] on member i's own samples
                li, _ = trajedi_surrogate(logp, i, spec.mask[idx[g, i]], 0.8, estimator=est)
                want += w[g, i] * torch.autograd.grad(li, logits)[0]
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
        assert torch.count_nonzero(got[0, 1]) == 0  # weight 0: no TrajeDi gradient
        ones, _ = population_trajedi_loss(step_of(), idx, spec.mask, 0.8, est,
                                          member_weight=torch.ones(G, n, dtype=torch.float64))
        plain, _ = population_trajedi_loss(step_of(), idx, spec.mask, 0.8, est)
        torch.testing.assert_close(ones, plain, rtol=1e-12, atol=1e-12)
        zero, _ = population_trajedi_loss(step_of(), idx, spec.mask, 0.8, est,
                                          member_weight=torch.zeros(G, n, dtype=torch.float64))
        assert float(zero.detach()) == 0.0


def test_toy_trees_guard_that_never_binds_gives_the_plain_run():
    from launch import toy_common, toy_trees

    tiny = dict(trees=["complete"], iterations=6, num_populations=2, population_size=3,
                batch_size=4, log_every=3)
    game = toy_trees.make_tree("complete", toy_trees.ToyTreesConfig(**tiny))
    run = lambda **kw: toy_trees.train_settings(  # noqa: E731
        game, toy_trees.ToyTreesConfig(**tiny, **kw), toy_trees.SETTINGS, "exact", "t",
        toy_common.Clock())
    plain = run()
    # tolerance 0.99: the slack stays positive, lambda at 0, alpha_eff = alpha every update
    loose = run(guard=TrajediGuardConfig(mode="lagrange", tolerance=0.99))
    tight = run(guard=TrajediGuardConfig(mode="lagrange", tolerance=0.0, lr=50.0))
    for s in ("trajedi_random", "trajedi_entropic"):
        np.testing.assert_allclose(loose[s]["pi_hat"], plain[s]["pi_hat"], rtol=1e-9, atol=1e-12)
        assert loose[s]["alpha_eff_final"] == 4.0 and "alpha_eff_final" not in plain[s]
        assert 0.0 < tight[s]["alpha_eff_final"] <= 4.0 and tight[s]["curves"]["guard_iteration"] == [3, 6]
    assert plain["baseline_random"] == loose["baseline_random"]  # baselines are never guarded


def test_matrix_game_guard_reports_the_weight(tmp_path):
    from launch import matrix_game

    matrix_game.main(["--out", str(tmp_path), "--set", "iterations=6", "--set", "num_runs=3",
                      "--set", "batch_size=4", "--set", "eval_every=2", "--set", "guard.mode=gate"])
    res = json.loads((tmp_path / "results.json").read_text())
    assert 0.0 <= res["trajedi_br"]["alpha_eff_final"] <= 1.0  # gate: each member alpha or 0
    assert "alpha_eff_final" not in res["pool_br"] and res["config"]["guard"]["mode"] == "gate"


def test_unquoted_yaml_off_is_the_off_mode():
    cfg = load_config(PoolConfig, "configs/smoke.yaml", ["learner.trajedi.guard.mode=off"])
    assert cfg.learner.trajedi.guard.mode == "off"
