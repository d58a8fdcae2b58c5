"""The repairing guard (`learner.trajedi.guard.mode: restore`, agents/guard.py `RestoreGuard`,
docs/design.md §11): the rule against sequences of evaluations worked by hand, the learner's
keep / restore of networks and optimiser, its checkpoint state, the trainer's greedy evaluation
and publishing, and a short serial run in which a forced break triggers a restore."""

from __future__ import annotations

import dataclasses
import io
import math

import pytest
import torch
from test_learner import N_MEMBERS, NET, A, D, H, batch, episodes, member_snapshots, params

from agents.guard import RestoreGuard, RewardGuard, TrajediGuardConfig
from agents.learner import LearnerConfig, R2D2Learner, TrajediConfig
from pbt.base.config import ConfigError, load_config
from pbt.builder import env_dims, make_learner
from pbt.checkpoint import open_checkpoint
from pbt.evaluation import Evaluator
from pbt.pool_config import PoolConfig
from pbt.runner import SerialRunner
from pbt.trainer import greedy_sp_eval

# ------------------------------------------------------------------ the rule, by hand
#
# floor 'fixed' at 5, patience 2, alpha 1, alpha_cut 0.5, a check every 10 updates.
# met = E >= floor; below counts the checks in a row under it; a restore needs armed (some
# check met the floor) and below >= patience, then below <- 0; lost = update - the later of
# the good update and the last restore (an update undone twice is lost once).
#
# check update  E    met  below  armed  restore  lost  restores  updates_lost  weight  good
#  1     10     3.0  no   1      no     -        0     0         0             0       -
#  2     20     4.0  no   2      no     no: never met, nothing to restore       0       -
#  3     30     6.0  yes  0      yes    -        0     0         0             1       30
#  4     40     7.0  yes  0      yes    -        0     0         0             1       40
#  5     50     4.5  no   1      yes    -        0     0         0             1       40
#  6     60     5.0  yes  0      yes    - (E = floor meets it)                 1       60
#  7     70     2.0  no   1      yes    -        0     0         0             1       60
#  8     80     1.0  no   2->0   yes    yes      20    1         20            0.5     60
#  9     90     2.5  no   1      yes    -        0     1         20            0.5     60
# 10    100     2.0  no   2->0   yes    yes      20    2         40            0.25    60
# 11    110     6.5  yes  0      yes    -        0     2         40            0.25    110
FIXED = TrajediGuardConfig(mode="restore", floor="fixed", floor_value=5.0, check_every=10,
                           patience=2, alpha_cut=0.5)
FIXED_ROWS = [  # (update, E, keep, restore, lost, restores, updates_lost, weight, below, good)
    (10, 3.0, False, False, 0, 0, 0, 0.0, 1, -1),
    (20, 4.0, False, False, 0, 0, 0, 0.0, 2, -1),
    (30, 6.0, True, False, 0, 0, 0, 1.0, 0, 30),
    (40, 7.0, True, False, 0, 0, 0, 1.0, 0, 40),
    (50, 4.5, False, False, 0, 0, 0, 1.0, 1, 40),
    (60, 5.0, True, False, 0, 0, 0, 1.0, 0, 60),
    (70, 2.0, False, False, 0, 0, 0, 1.0, 1, 60),
    (80, 1.0, False, True, 20, 1, 20, 0.5, 0, 60),
    (90, 2.5, False, False, 0, 1, 20, 0.5, 1, 60),
    (100, 2.0, False, True, 20, 2, 40, 0.25, 0, 60),
    (110, 6.5, True, False, 0, 2, 40, 0.25, 0, 110),
]

# floor 'best_eval', tolerance 0.1, patience 1, alpha 2, alpha_cut 0.5: the floor is
# best - 0.1 |best| over the checks before this one (none at the first: met).
#
# check update  E     best before  floor   met  restore  lost  restores  weight
#  1     10     2.0   -            nan     yes  -        0     0         2
#  2     20     4.0   2.0          1.8     yes  -        0     0         2
#  3     30     3.5   4.0          3.6     no   yes      10    1         1
#  4     40     3.7   4.0          3.6     yes  -        0     1         1
#  5     50    -1.0   4.0          3.6     no   yes      10    2         0.5
BEST = TrajediGuardConfig(mode="restore", floor="best_eval", tolerance=0.1, check_every=10,
                          patience=1, alpha_cut=0.5)
BEST_ROWS = [  # (update, E, floor, keep, restore, lost, restores, weight)
    (10, 2.0, math.nan, True, False, 0, 0, 2.0),
    (20, 4.0, 1.8, True, False, 0, 0, 2.0),
    (30, 3.5, 3.6, False, True, 10, 1, 1.0),
    (40, 3.7, 3.6, True, False, 0, 1, 1.0),
    (50, -1.0, 3.6, False, True, 10, 2, 0.5),
]


def test_fixed_floor_rule_matches_the_hand_worked_table():
    g = RestoreGuard(FIXED, alpha=1.0)
    assert g.weight == 0.0 and [g.due(u) for u in (0, 9, 10, 15, 20)] == [False, False, True, False, True]
    for update, e, keep, restore, lost, restores, total, weight, below, good in FIXED_ROWS:
        d = g.check(e, update)
        assert (d.keep, d.restore, d.lost, d.restores, d.updates_lost) == (keep, restore, lost,
                                                                          restores, total), update
        assert d.weight == weight == g.weight and d.floor == 5.0 and d.estimate == e
        assert (g.below, g.good_update) == (below, good), update


def test_best_eval_floor_rule_matches_the_hand_worked_table():
    g = RestoreGuard(BEST, alpha=2.0)
    for update, e, floor, keep, restore, lost, restores, weight in BEST_ROWS:
        d = g.check(e, update)
        assert (d.keep, d.restore, d.lost, d.restores, d.weight) == (keep, restore, lost, restores,
                                                                     weight), update
        assert d.floor == pytest.approx(floor, rel=1e-12, nan_ok=True)
    assert g.updates_lost == 20 and g.best == 4.0


def test_rule_state_round_trip_continues_exactly():
    a = RestoreGuard(FIXED, alpha=1.0)
    for row in FIXED_ROWS[:7]:
        a.check(row[1], row[0])
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = RestoreGuard(FIXED, alpha=1.0)
    b.load_state_dict(torch.load(buf, weights_only=True))
    for row in FIXED_ROWS[7:]:
        assert a.check(row[1], row[0]) == b.check(row[1], row[0])
    with pytest.raises(ValueError, match="must be finite"):
        a.check(float("nan"), 120)


@pytest.mark.parametrize("overrides, message", [
    ({"floor_value": None}, "floor_value: floor 'fixed' needs a finite floor_value (a score), got None"),
    ({"floor_value": float("inf")}, "floor_value: floor 'fixed' needs a finite floor_value"),
    ({"check_every": 0}, "check_every: must be >= 1, got 0"),
    ({"eval_games": 0}, "eval_games: must be >= 1, got 0"),
    ({"patience": 0}, "patience: must be >= 1, got 0"),
    ({"alpha_cut": 0.0}, "alpha_cut: must be in (0, 1], got 0.0"),
    ({"alpha_cut": 1.5}, "alpha_cut: must be in (0, 1], got 1.5"),
    ({"eval_seed": -1}, "eval_seed: must be in [0, 2^32 - 1], got -1"),
])
def test_config_checks_name_the_key(overrides, message):
    base = dict(mode="restore", floor="fixed", floor_value=5.0)
    with pytest.raises(ConfigError) as err:
        TrajediGuardConfig(**{**base, **overrides})
    assert str(err.value).startswith(message) and "\n" not in str(err.value)
    # a floor is not needed by the other modes, and best_eval needs no value
    TrajediGuardConfig(mode="lagrange")
    TrajediGuardConfig(mode="restore", floor="best_eval")
    with pytest.raises(ConfigError, match=r"^learner.trajedi.guard.floor_value: "):
        load_config(PoolConfig, "configs/zsc/trajedi.yaml", ["learner.trajedi.guard.mode=restore"])
    with pytest.raises(ValueError, match="has no multiplier guard"):
        RewardGuard(FIXED, alpha=1.0)
    with pytest.raises(ValueError, match="needs mode 'restore'"):
        RestoreGuard(TrajediGuardConfig(mode="lagrange"), alpha=1.0)


# ------------------------------------------------------------------------ the learner


def restoring_learner(seed: int = 0, **guard) -> R2D2Learner:
    g = dataclasses.replace(FIXED, **guard)
    cfg = LearnerConfig(trajedi=TrajediConfig(alpha=0.5, gamma=0.7, is_clip=2.0, guard=g),
                        seed=seed, discount=0.9, lr=1e-3, target_sync=2)
    return R2D2Learner(0, N_MEMBERS, D, A, H, NET, cfg)


def state_of(learner: R2D2Learner) -> tuple[list[torch.Tensor], list[torch.Tensor], dict]:
    opt = learner.opt.state_dict()["state"]
    return ([p.detach().clone() for p in learner.net.parameters()],
            [p.detach().clone() for p in learner.target.parameters()],
            {k: {n: t.clone() for n, t in v.items()} for k, v in opt.items()})


def same_state(a, b) -> bool:
    nets = all(torch.equal(x, y) for x, y in zip(a[0] + a[1], b[0] + b[1], strict=True))
    opt = a[2].keys() == b[2].keys() and all(
        torch.equal(a[2][k][n], b[2][k][n]) for k in a[2] for n in a[2][k])
    return nets and opt


def test_learner_keeps_and_restores_networks_and_optimiser():
    snaps = member_snapshots()
    lrn = restoring_learner(check_every=2)
    step = lambda k: lrn.update(batch(episodes(200 + k)), batch(episodes(300 + k, kind="xp")), snaps)  # noqa: E731
    out = step(0)
    assert out["alpha_eff"] == 0.0 and not lrn.guard_due()  # not armed yet: no diversity
    step(1)
    assert lrn.guard_due()
    kept = state_of(lrn)
    g = lrn.guard_check(6.0)  # meets the floor 5: kept
    assert g["restored"] == 0.0 and g["alpha_eff"] == 0.5 and g["guard_reference"] == 5.0
    for k in range(2, 6):  # 4 more updates (a target sync among them): the state moves on
        out = step(k)
    assert out["alpha_eff"] == 0.5 and out["guard_estimate"] == 6.0
    assert not same_state(kept, state_of(lrn))
    assert lrn.guard_check(1.0)["restored"] == 0.0  # below once: patience 2
    g = lrn.guard_check(1.0)
    assert g["restored"] == 1.0 and g["updates_lost_now"] == 4.0 and g["alpha_eff"] == 0.25
    assert same_state(kept, state_of(lrn))
    assert lrn.num_updates == 6 and lrn.snapshot().version == 6  # not rewound: a new version
    out = step(6)  # it trains on from the restored state
    assert out["guard_restores"] == 1.0 and out["guard_updates_lost"] == 4.0


def test_restore_guard_state_with_the_good_snapshot_resumes_exactly():
    snaps = member_snapshots()
    a = restoring_learner()
    a.update(batch(episodes(210)), None, snaps)
    a.guard_check(9.0)  # kept at update 1
    kept = state_of(a)
    a.update(batch(episodes(211)), None, snaps)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = restoring_learner(seed=7)
    b.load_state_dict(torch.load(buf, weights_only=True))
    for lrn in (a, b):  # two checks below the floor: both restore the snapshot of update 1
        lrn.guard_check(0.0)
        assert lrn.guard_check(0.0)["restored"] == 1.0
        assert same_state(kept, state_of(lrn))
    sp = batch(episodes(212))
    assert a.update(sp, None, snaps)["loss"] == b.update(sp, None, snaps)["loss"]
    assert all(torch.equal(x, y) for x, y in zip(params(a), params(b), strict=True))
    plain = R2D2Learner(0, N_MEMBERS, D, A, H, NET, LearnerConfig(
        trajedi=TrajediConfig(alpha=0.5, gamma=0.7, is_clip=2.0), discount=0.9, lr=1e-3))
    with pytest.raises(ValueError, match="holds restore-guard state"):
        plain.load_state_dict(a.state_dict())
    with pytest.raises(ValueError, match="no restore-guard state"):
        a.load_state_dict(plain.state_dict())
    with pytest.raises(ValueError, match="not 'restore'"):
        plain.guard_check(1.0)


# ------------------------------------------------------------------ the trainer and a run


def signal_cfg(*overrides: str) -> PoolConfig:
    return load_config(PoolConfig, "configs/zsc/trajedi.yaml", [
        "budget.max_wall_s=0", "flow.warmup_episodes=16", "rollout.games_per_worker=16",
        "rollout.steps_per_call=10", "learner.batch_size=16", "xp_batch_size=16", "eval.games=8",
        "checkpoint.every_s=0", "logging.progress_every_s=600", "learner.trajedi.alpha=1.0",
        "learner.trajedi.guard.mode=restore", "learner.trajedi.guard.floor_value=5.0",
        "learner.trajedi.guard.check_every=2", "learner.trajedi.guard.eval_games=8", *overrides])


def test_greedy_sp_eval_reloads_weights_and_plays_fixed_decks():
    cfg = signal_cfg()
    nets = [make_learner(dataclasses.replace(cfg, seed=s), 0, env_dims(cfg)) for s in (1, 2)]
    evaluate = greedy_sp_eval(cfg, 0)
    first, second = (evaluate(n.snapshot().weights) for n in nets)
    env_cfg = dataclasses.replace(cfg.game_config, other_play=False)
    for n, got in zip(nets, (first, second), strict=True):  # a fresh evaluator on each: equal
        fresh = Evaluator(env_cfg, {0: cfg.network}, {0: n.snapshot().weights})
        assert got == float(fresh.play((0, 0), 8, cfg.learner.trajedi.guard.eval_seed).scores.mean())
    assert evaluate(nets[0].snapshot().weights) == first  # same decks every call


def test_forced_break_triggers_a_restore_in_a_serial_run(tmp_path):
    """Member 0 meets the floor at its first check; then its weights are wrecked (zeroed) and
    the (scripted) evaluations fall below the floor: two checks later it is restored to the
    kept snapshot, alpha halves, the restore is logged and published as a new version, and
    the checkpoint holds the guard state with the good snapshot."""
    cfg = signal_cfg("budget.total_env_steps=900")
    lines: list[str] = []
    runner = SerialRunner(cfg, tmp_path / "run", log=lines.append)
    trainer, lrn = runner.trainers[0], runner.learners[0]
    seen: list[tuple[int, float]] = []
    kept: dict[str, torch.Tensor] = {}
    real = trainer.guard_eval

    def scripted(weights):
        assert real is not None
        real(weights)  # the real evaluation runs too (its cost is in the run)
        k = len(seen)
        score = 9.0 if k == 0 else 0.0
        seen.append((lrn.num_updates, score))
        if k == 0:  # kept after this check; then break the member
            kept.update({n: v.clone() for n, v in weights.items()})
        return score

    orig_check = lrn.guard_check

    def check_then_break(estimate):
        out = orig_check(estimate)
        if len(seen) == 1:
            with torch.no_grad():
                for p in lrn.net.parameters():
                    p.zero_()
        return out

    puts: list[tuple[int, bool]] = []  # member 0's published (version, holds the kept weights)
    store_put = runner.store.put

    def put(snap):
        if snap.policy_id == 0 and kept:
            puts.append((snap.version, all(torch.equal(snap.weights[n], kept[n]) for n in kept)))
        return store_put(snap)

    runner.store.put = put  # type: ignore[method-assign]
    trainer.guard_eval = scripted
    lrn.guard_check = check_then_break  # type: ignore[method-assign]
    summary = runner.run()
    assert len(seen) >= 3, f"too few checks in the run: {seen}"
    restore_update = seen[2][0]
    events = [m for m in lines if "guard: restored" in m]
    assert events and events[0].startswith("member0: guard: restored the last good snapshot at "
                                           f"update {restore_update}")
    assert lrn.restorer is not None and lrn.restorer.restores >= 1
    assert lrn.restorer.weight == 1.0 * 0.5 ** lrn.restorer.restores
    assert lrn.restorer.good_update == seen[0][0]
    # every undone update counted once: from the kept snapshot to the last restore
    assert lrn.restorer.updates_lost == lrn.restorer.last_restore - seen[0][0]
    # the restore was published at once, as the version of its update: the kept weights
    # under a version never used before (the ones before held the broken weights)
    assert (restore_update, True) in puts
    assert all(v < restore_update and not ok for v, ok in puts[:puts.index((restore_update, True))])
    # TensorBoard: restores, floor, estimate and weight per member
    tb = runner.metrics.scalars(runner.coord)
    assert tb["learner/guard_restores/member0"] == lrn.restorer.restores
    assert tb["trajedi/guard_reference/member0"] == 5.0 and tb["trajedi/guard_estimate/member0"] == 0.0
    assert tb["trajedi/alpha_eff/member0"] == lrn.restorer.weight
    # member 1 (no break, real evaluations) has its own guard state
    assert runner.learners[1].restorer is not None
    state = open_checkpoint(summary.checkpoint).load_state("learner_0")
    good = state["restore_guard"]["good"]
    assert all(torch.equal(good["net"][n], kept[n]) for n in kept)
    assert state["restore_guard"]["restores"] == lrn.restorer.restores
