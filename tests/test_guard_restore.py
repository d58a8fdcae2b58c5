"""The repairing guard (`learner.trajedi.guard.mode: restore`, agents/guard.py `RestoreGuard`,
docs/design.md §11): the rule against sequences of evaluations worked by hand, the learner's
keep / restore of networks and optimiser, its checkpoint state, the trainer's greedy evaluation
and publishing, and a short serial run in which a forced break triggers a restore; the weight's
ramp after arming and restores (by hand, and across a resume), and the final check at the end
of a run (by hand, in a serial run, and in a slow Ray run)."""

from __future__ import annotations

import dataclasses
import io
import math
import shutil
import tempfile

import numpy as np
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
# floor 'fixed' at 5, patience 2, alpha 1, alpha_cut 0.5, a check every 10 updates, no ramp
# (ramp_updates 0: the weight is the full one from the update after arming / a restore).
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
                           patience=2, alpha_cut=0.5, ramp_updates=0)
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

# floor 'best_eval', tolerance 0.1, patience 1, alpha 2, alpha_cut 0.5, no ramp: the floor is
# best - 0.1 |best| over the checks before this one (none at the first: met).
#
# check update  E     best before  floor   met  restore  lost  restores  weight
#  1     10     2.0   -            nan     yes  -        0     0         2
#  2     20     4.0   2.0          1.8     yes  -        0     0         2
#  3     30     3.5   4.0          3.6     no   yes      10    1         1
#  4     40     3.7   4.0          3.6     yes  -        0     1         1
#  5     50    -1.0   4.0          3.6     no   yes      10    2         0.5
BEST = TrajediGuardConfig(mode="restore", floor="best_eval", tolerance=0.1, check_every=10,
                          patience=1, alpha_cut=0.5, ramp_updates=0)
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


# floor 'fixed' at 5, patience 1, alpha 4, alpha_cut 0.25, alpha_regrow 2, no ramp: each check
# that meets the floor after arming doubles the scale (capped at 1), each restore quarters it.
#
# check update  E    met  restore  scale before -> after        weight = 4 x scale
#  1     10     6.0  yes  -        1 (arms: no regrowth)         4
#  2     20     6.0  yes  -        1 -> min(1, 2) = 1            4
#  3     30     1.0  no   yes      1 -> 0.25                     1
#  4     40     6.0  yes  -        0.25 -> 0.5                   2
#  5     50     1.0  no   yes      0.5 -> 0.125                  0.5
#  6     60     6.0  yes  -        0.125 -> 0.25                 1
#  7     70     6.0  yes  -        0.25 -> 0.5                   2
#  8     80     6.0  yes  -        0.5 -> 1                      4
#  9     90     6.0  yes  -        1 -> 1 (cap)                  4
REGROW = dataclasses.replace(FIXED, patience=1, alpha_cut=0.25, alpha_regrow=2.0)
REGROW_ROWS = [  # (update, E, restore, weight)
    (10, 6.0, False, 4.0), (20, 6.0, False, 4.0), (30, 1.0, True, 1.0), (40, 6.0, False, 2.0),
    (50, 1.0, True, 0.5), (60, 6.0, False, 1.0), (70, 6.0, False, 2.0), (80, 6.0, False, 4.0),
    (90, 6.0, False, 4.0),
]


def test_alpha_regrowth_matches_the_hand_worked_table():
    g = RestoreGuard(REGROW, alpha=4.0)
    for update, e, restore, weight in REGROW_ROWS:
        d = g.check(e, update)
        assert (d.restore, d.weight, g.weight) == (restore, weight, weight), update
    assert g.restores == 2
    # resumed mid-way, it continues exactly; a state saved before the field existed has no
    # scale and resumes at alpha_cut^restores
    a, b = RestoreGuard(REGROW, alpha=4.0), RestoreGuard(REGROW, alpha=4.0)
    for row in REGROW_ROWS[:5]:
        a.check(row[1], row[0])
    state = a.state_dict()
    b.load_state_dict(state)
    assert [a.check(r[1], r[0]) for r in REGROW_ROWS[5:]] == [b.check(r[1], r[0]) for r in REGROW_ROWS[5:]]
    old = {k: v for k, v in state.items() if k != "scale"}
    c = RestoreGuard(REGROW, alpha=4.0)
    c.load_state_dict(old)
    assert c.weight == 4.0 * 0.25 ** 2


# floor 'curve' through (100, 2), (300, 6): 2 up to update 100, then +0.02 per update up to 6 at
# update 300, then 6; patience 1, alpha 1, alpha_cut 0.5, no ramp. The floor is read at the
# member's kept updates k = update - updates lost (a restored member is as old as its snapshot).
#
# check update  lost  k    floor               E    met  restore (lost)  restores  weight
#  1     50     0     50   2 (held)            1.0  no   - (not armed)   0         0
#  2    100     0     100  2                   4.5  yes  -               0         1
#  3    200     0     200  2 + 0.02 x 100 = 4  4.5  yes  -               0         1
#  4    250     0     250  5                   4.5  no   yes (50)        1         0.5
#  5    300     50    250  5 (6 at update 300) 5.5  yes  -               1         0.5
#  6    400     50    350  6 (held)            5.9  no   yes (100)       2         0.25
CURVE = TrajediGuardConfig(mode="restore", floor="curve", floor_curve=((100.0, 2.0), (300.0, 6.0)),
                           check_every=50, patience=1, alpha_cut=0.5, ramp_updates=0)
CURVE_ROWS = [  # (update, E, floor, keep, restore, restores, weight, updates_lost)
    (50, 1.0, 2.0, False, False, 0, 0.0, 0), (100, 4.5, 2.0, True, False, 0, 1.0, 0),
    (200, 4.5, 4.0, True, False, 0, 1.0, 0), (250, 4.5, 5.0, False, True, 1, 0.5, 50),
    (300, 5.5, 5.0, True, False, 1, 0.5, 50), (400, 5.9, 6.0, False, True, 2, 0.25, 150),
]


def test_curve_floor_rule_matches_the_hand_worked_table():
    g = RestoreGuard(CURVE, alpha=1.0)
    for update, e, floor, keep, restore, restores, weight, lost in CURVE_ROWS:
        d = g.check(e, update)
        assert d.floor == pytest.approx(floor, rel=1e-12), update
        assert (d.keep, d.restore, d.restores, d.weight, d.updates_lost) == (
            keep, restore, restores, weight, lost), update
    with pytest.raises(ValueError, match="needs the update"):
        g.floor()


def test_curve_floor_lets_a_restored_member_relearn():
    # the floor rises 0.01 per update; the member broke once at update 500 (back to its
    # snapshot of update 450) and then relearns exactly at the curve's pace: judged at its
    # kept updates it meets every later check. Judged at the update count it would be 0.5
    # below the floor at every check and restored every time (the ratchet).
    cfg = dataclasses.replace(CURVE, floor_curve=((0.0, 0.0), (1000.0, 10.0)), patience=1)
    g = RestoreGuard(cfg, alpha=1.0)
    for u in range(50, 501, 50):
        g.check(0.01 * u if u < 500 else 0.0, u)
    assert g.restores == 1 and g.updates_lost == 50
    for u in range(550, 1001, 50):
        d = g.check(0.01 * (u - 50), u)
        assert d.keep and d.floor == pytest.approx(0.01 * (u - 50)), u
    assert g.restores == 1


@pytest.mark.parametrize("curve, message", [
    ("[]", "floor 'curve' needs at least one [update, score] point"),
    ("[[0, 1.0], [0, 2.0]]", "point 1: updates must be strictly increasing, got 0.0 then 0.0"),
    ("[[-5, 1.0]]", "point 0: the update must be >= 0, got -5.0"),
    ("[[0, .nan]]", "must be a finite number"),
    ("[[0, 1, 2]]", "expected 2 items, got 3"),
])
def test_bad_floor_curve_is_one_line_naming_the_key(curve, message):
    with pytest.raises(ConfigError) as err:
        load_config(PoolConfig, "configs/zsc/trajedi.yaml", [
            "learner.trajedi.guard.mode=restore", "learner.trajedi.guard.floor=curve",
            f"learner.trajedi.guard.floor_curve={curve}"])
    msg = str(err.value)
    assert msg.startswith("learner.trajedi.guard.floor_curve") and message in msg and "\n" not in msg, msg
    cfg = load_config(PoolConfig, "configs/zsc/trajedi.yaml", [
        "learner.trajedi.guard.mode=restore", "learner.trajedi.guard.floor=curve",
        "learner.trajedi.guard.floor_curve=[[0, 1.5], [1000, 6.5]]"])
    assert cfg.learner.trajedi.guard.floor_curve == ((0.0, 1.5), (1000.0, 6.5))


# two levels: floor 'fixed' at 4, break_margin 0.5 (break level 4 - 0.5 x 4 = 2), patience 2,
# alpha 2, alpha_cut 0.5, alpha_regrow 2, ramp 10, a check every 10 updates. A check below the
# floor pauses the weight (0 until a check meets the floor; then the ramp starts over); only a
# check below 2 counts towards a restore; a dip (2 <= E < 4) resets the count.
#
# check update  E    what                        below  paused  dips  restores  good  weight of
#                                                                                      update u+5, u+10
#  1     10     3.0  below, unarmed               1      no      0     0         -     0, 0
#  2     20     5.0  arms, ramp from 20           0      no      0     0         20    1, 2
#  3     30     3.0  dip                          0      yes     1     0         20    0, 0
#  4     40     4.5  met: unpaused, ramp from 40  0      no      1     0         40    1, 2
#  5     50     1.0  break 1: paused              1      yes     1     0         40    0, 0
#  6     60     3.5  dip: the count resets        0      yes     2     0         40    0, 0
#  7     70     1.0  break 1                      1      yes     2     0         40    0, 0
#  8     80     0.5  break 2: restore (40 lost),  0      no      2     1         40    0.5, 1
#                    scale 0.5, ramp from 80
#  9     90     3.9  dip                          0      yes     3     1         40    0, 0
# 10    100     4.0  met: scale 1, ramp from 100  0      no      3     1         100   1, 2
TWO = dataclasses.replace(FIXED, floor_value=4.0, break_margin=0.5, alpha_cut=0.5, alpha_regrow=2.0,
                          ramp_updates=10)
TWO_ROWS = [  # (update, E, keep, dip, restore, below, paused, dips, restores, good, w(u+5), w(u+10))
    (10, 3.0, False, False, False, 1, False, 0, 0, -1, 0.0, 0.0),
    (20, 5.0, True, False, False, 0, False, 0, 0, 20, 1.0, 2.0),
    (30, 3.0, False, True, False, 0, True, 1, 0, 20, 0.0, 0.0),
    (40, 4.5, True, False, False, 0, False, 1, 0, 40, 1.0, 2.0),
    (50, 1.0, False, False, False, 1, True, 1, 0, 40, 0.0, 0.0),
    (60, 3.5, False, True, False, 0, True, 2, 0, 40, 0.0, 0.0),
    (70, 1.0, False, False, False, 1, True, 2, 0, 40, 0.0, 0.0),
    (80, 0.5, False, False, True, 0, False, 2, 1, 40, 0.5, 1.0),
    (90, 3.9, False, True, False, 0, True, 3, 1, 40, 0.0, 0.0),
    (100, 4.0, True, False, False, 0, False, 3, 1, 100, 1.0, 2.0),
]


def test_two_levels_match_the_hand_worked_table():
    g = RestoreGuard(TWO, alpha=2.0)
    for update, e, keep, dip, restore, below, paused, dips, restores, good, w5, w10 in TWO_ROWS:
        d = g.check(e, update)
        assert (d.keep, d.dip, d.restore) == (keep, dip, restore), update
        assert (g.below, g.paused, g.dips, g.restores, g.good_update) == (
            below, paused, dips, restores, good), update
        assert (g.weight_at(update + 5), g.weight_at(update + 10)) == pytest.approx((w5, w10), rel=1e-12), update
    assert g.updates_lost == 40
    # a run that ends on a dip restores at its final check (the floor, not the break level,
    # is what the final members are held to); a resumed state continues exactly
    a, b = RestoreGuard(TWO, alpha=2.0), RestoreGuard(TWO, alpha=2.0)
    for row in TWO_ROWS[:3]:
        a.check(row[1], row[0])
    b.load_state_dict(a.state_dict())
    assert a.final_due(30) and b.final_due(30)
    for g in (a, b):
        d = g.check(3.0, 30, final=True)
        assert d.restore and not d.dip and (g.restores, g.paused, g.updates_lost) == (1, False, 10)
    assert a.state_dict() == b.state_dict()
    # null (one level, the first version): the same evaluations restore at update 60, where
    # the second check in a row below the floor is the dip 3.5, and again at 80
    one = RestoreGuard(dataclasses.replace(TWO, break_margin=None), alpha=2.0)
    restored = [row[0] for row in TWO_ROWS if one.check(row[1], row[0]).restore]
    assert restored == [60, 80] and one.dips == 0 and not one.paused
    # dip_weight 'keep': the same decisions, but the weight never pauses (the ramp is not
    # restarted by a pass after a dip); a run ending on a dip still restores at the final check
    keep = RestoreGuard(dataclasses.replace(TWO, dip_weight="keep"), alpha=2.0)
    after = []  # the weight 5 updates after each check
    for update, e, keep_, dip, restore, below, _, dips, _, good, _, _ in TWO_ROWS:
        d = keep.check(e, update)
        assert (d.keep, d.dip, d.restore, keep.below, keep.dips, keep.good_update) == (
            keep_, dip, restore, below, dips, good) and not keep.paused, update
        after.append(keep.weight_at(update + 5))
    # 30 (a dip): the full weight goes on, 2; 80 (restore, scale 0.5): 1 x 5/10; 90 (a dip):
    # the ramp from 80 is done, 1; 100 (a pass, scale 1, no new ramp): 2
    assert after == pytest.approx([0, 1.0, 2, 2, 2, 2, 2, 0.5, 1.0, 2.0], rel=1e-12)
    k2 = RestoreGuard(dataclasses.replace(TWO, dip_weight="keep"), alpha=2.0)
    k2.check(5.0, 20)
    assert k2.weight_at(30) == 2.0 and k2.check(3.0, 30).dip and k2.weight_at(31) == 2.0
    assert k2.final_due(30) and k2.check(3.0, 30, final=True).restore
    # a state saved before two levels existed resumes unpaused with no dips
    c = RestoreGuard(TWO, alpha=2.0)
    c.load_state_dict({k: v for k, v in g.state_dict().items() if k not in ("paused", "dips")})
    assert (c.paused, c.dips) == (False, 0)


def test_without_regrowth_the_weight_is_alpha_times_cut_to_the_restores():
    g = RestoreGuard(dataclasses.replace(FIXED, patience=1, alpha_cut=0.3), alpha=5.0)
    for k, (update, e) in enumerate([(10, 6.0), (20, 1.0), (30, 6.0), (40, 1.0), (50, 6.0), (60, 1.0)]):
        g.check(e, update)
        assert g.weight == pytest.approx(5.0 * 0.3 ** g.restores, rel=1e-12), k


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
    ({"alpha_regrow": 0.5}, "alpha_regrow: must be finite and >= 1, got 0.5"),
    ({"alpha_regrow": float("inf")}, "alpha_regrow: must be finite and >= 1, got inf"),
    ({"eval_seed": -1}, "eval_seed: must be in [0, 2^32 - 1], got -1"),
    ({"break_margin": 1.0}, "break_margin: must be in [0, 1), or null, got 1.0"),
    ({"break_margin": -0.1}, "break_margin: must be in [0, 1), or null, got -0.1"),
    ({"break_margin": float("nan")}, "break_margin: must be in [0, 1), or null, got nan"),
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


# ------------------------------------------------------------- the ramp, by hand
#
# floor 'fixed' at 5, patience 2, alpha 2, alpha_cut 0.5, a check every 10 updates, ramp 4.
# The weight of update v is full x min(1, (v - u0) / 4), full = alpha x alpha_cut^restores once
# armed (0 before), u0 = the update of the arming check or of the last restore.
#
# check update  E    what           u0   weights of the updates after it
#  1     10     3.0  below, unarmed  -    11-20: 0
#  2     20     6.0  arms            20   21: 0.5, 22: 1.0, 23: 1.5, 24-30: 2.0
#  3     30     7.0  met (no reramp) 20   31-40: 2.0
#  4     40     1.0  below 1         20   41-50: 2.0
#  5     50     1.0  below 2: restore 50  51: 0.25, 52: 0.5, 53: 0.75, 54-60: 1.0
#  6     60     6.0  met             50   61-62: 1.0
RAMP = dataclasses.replace(FIXED, ramp_updates=4)
RAMP_EVALS = {10: 3.0, 20: 6.0, 30: 7.0, 40: 1.0, 50: 1.0, 60: 6.0}
RAMP_WEIGHTS = ([0.0] * 20 + [0.5, 1.0, 1.5] + [2.0] * 27 + [0.25, 0.5, 0.75] + [1.0] * 9)  # updates 1-62


def run_ramp(g: RestoreGuard, updates: range) -> list[float]:
    """The weight of each update in `updates`, checking after each update a check is due at."""
    weights = []
    for v in updates:
        weights.append(g.weight_at(v))  # the weight update v trains with
        if g.due(v):
            g.check(RAMP_EVALS[v], v)
    return weights


def test_ramp_matches_the_hand_worked_weights():
    g = RestoreGuard(RAMP, alpha=2.0)
    assert run_ramp(g, range(1, 63)) == RAMP_WEIGHTS
    assert (g.restores, g.ramp_from, g.weight) == (1, 50, 1.0)
    # ramp 0 is the old jump: the full weight from the update after arming
    jump = RestoreGuard(FIXED, alpha=2.0)
    assert run_ramp(jump, range(1, 63)) == [0.0] * 20 + [2.0] * 30 + [1.0] * 12
    # a restore during a ramp starts it again from 0 (ramp 100: 20-update-old ramp at 40)
    slow = RestoreGuard(dataclasses.replace(FIXED, ramp_updates=100, patience=1), alpha=2.0)
    slow.check(6.0, 20)
    assert slow.weight_at(40) == pytest.approx(2.0 * 20 / 100, rel=1e-15)
    assert slow.check(1.0, 40).restore and slow.weight_at(41) == pytest.approx(0.01, rel=1e-12)


def test_resume_mid_ramp_gives_the_same_weights():
    a = RestoreGuard(RAMP, alpha=2.0)
    head = run_ramp(a, range(1, 23))  # stop after update 22: half-way up the first ramp
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = RestoreGuard(RAMP, alpha=2.0)
    b.load_state_dict(torch.load(buf, weights_only=True))
    assert head + run_ramp(b, range(23, 63)) == RAMP_WEIGHTS
    assert run_ramp(a, range(23, 63)) == RAMP_WEIGHTS[22:]
    # a state saved before the ramp existed: its ramp counts as long done
    old = {k: v for k, v in b.state_dict().items() if k not in ("ramp_from", "last_check")}
    c = RestoreGuard(RAMP, alpha=2.0)
    c.load_state_dict(old)
    assert c.weight_at(100) == c.weight == 1.0 and c.last_check == -1


def test_final_check_restores_without_patience():
    # patience 2: one check below the floor at update 30 does not restore; the run ends there,
    # and the final check (the same weights, evaluated again) restores at once
    g = RestoreGuard(FIXED, alpha=1.0)
    g.check(6.0, 10)
    assert not g.final_due(10)  # checked at this update and met: nothing left to see
    assert g.final_due(12)  # updates since the last check: unseen weights
    assert not g.check(1.0, 30).restore and g.below == 1
    assert g.final_due(30)
    d = g.check(1.0, 30, final=True)
    assert (d.restore, d.lost, d.restores, g.below, g.ramp_from) == (True, 20, 1, 0, 30)
    assert not g.final_due(30)  # restored at this update: the restored weights met the floor
    # an unarmed member below the floor has nothing to restore, final or not
    u = RestoreGuard(FIXED, alpha=1.0)
    assert u.final_due(5) and not u.check(1.0, 5, final=True).restore
    assert not u.final_due(5) and u.weight == 0.0
    # a final check that meets the floor keeps the weights
    k = RestoreGuard(FIXED, alpha=1.0)
    k.check(6.0, 10)
    d = k.check(5.5, 17, final=True)
    assert d.keep and not d.restore and k.good_update == 17


@pytest.mark.parametrize("value, message", [
    (-1, "ramp_updates: must be an int >= 0, got -1"),
    (2.5, "ramp_updates: must be an int >= 0, got 2.5"),
    (True, "ramp_updates: must be an int >= 0, got True"),
])
def test_bad_ramp_updates_is_one_line_naming_the_key(value, message):
    with pytest.raises(ConfigError) as err:
        TrajediGuardConfig(mode="restore", floor_value=5.0, ramp_updates=value)
    assert str(err.value).startswith(message) and "\n" not in str(err.value)


@pytest.mark.parametrize("value", ["-3", "2.5", "many"])
def test_bad_ramp_updates_from_the_command_line(value):
    with pytest.raises(ConfigError) as err:
        load_config(PoolConfig, "configs/zsc/trajedi.yaml", [
            "learner.trajedi.guard.mode=restore", "learner.trajedi.guard.floor_value=6",
            f"learner.trajedi.guard.ramp_updates={value}"])
    msg = str(err.value)
    assert msg.startswith("learner.trajedi.guard.ramp_updates: ") and "\n" not in msg, msg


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


def test_learner_dip_of_two_levels_pauses_the_weight_and_undoes_nothing():
    # floor 5, break_margin 0.4 (break level 3): a check at 4 is a dip. The learner trains on
    # at weight 0 from the same networks (nothing loaded back), and a later check that meets
    # the floor brings the weight back (no ramp here: at once)
    snaps = member_snapshots()
    lrn = restoring_learner(check_every=1, break_margin=0.4)
    step = lambda k: lrn.update(batch(episodes(400 + k)), batch(episodes(500 + k, kind="xp")), snaps)  # noqa: E731
    step(0)
    assert lrn.guard_check(6.0)["alpha_eff"] == 0.5
    step(1)
    before = state_of(lrn)
    g = lrn.guard_check(4.0)
    assert (g["restored"], g["alpha_eff"], g["guard_dips"]) == (0.0, 0.0, 1.0)
    assert same_state(before, state_of(lrn))
    out = step(2)
    assert out["alpha_eff"] == 0.0 and not same_state(before, state_of(lrn))
    assert lrn.guard_check(5.5)["alpha_eff"] == 0.5 and step(3)["alpha_eff"] == 0.5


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


def test_learner_trains_with_the_ramped_weight_and_resumes_mid_ramp():
    """alpha 0.5, ramp 4: armed after update 1, updates 2, 3, 4, 5, 6 use 0.125, 0.25, 0.375,
    0.5, 0.5; a learner resumed from the state after update 3 continues the same sequence and
    the same losses."""
    snaps = member_snapshots()
    a = restoring_learner(ramp_updates=4)
    assert a.update(batch(episodes(220)), None, snaps)["alpha_eff"] == 0.0
    assert a.guard_check(6.0)["alpha_eff"] == 0.125  # the weight of the next update
    seen = [a.update(batch(episodes(221 + k)), None, snaps)["alpha_eff"] for k in range(2)]
    assert seen == [0.125, 0.25]
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = restoring_learner(seed=7, ramp_updates=4)
    b.load_state_dict(torch.load(buf, weights_only=True))
    for k in range(3):
        sp = batch(episodes(230 + k))
        oa, ob = a.update(sp, None, snaps), b.update(sp, None, snaps)
        assert oa["alpha_eff"] == ob["alpha_eff"] == [0.375, 0.5, 0.5][k]
        assert oa["loss"] == ob["loss"] and ob["guard_alpha"] == 0.5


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

    def check_then_break(estimate, final=False):
        out = orig_check(estimate, final)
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
    # the weight in use ramps in again after the restore (default ramp_updates); the full one
    assert tb["trajedi/alpha_eff/member0"] == lrn.restorer.weight_at(lrn.num_updates + 1) > 0.0
    assert tb["learner/guard_alpha/member0"] == lrn.restorer.weight
    # member 1 (no break, real evaluations) has its own guard state
    assert runner.learners[1].restorer is not None
    state = open_checkpoint(summary.checkpoint).load_state("learner_0")
    good = state["restore_guard"]["good"]
    assert all(torch.equal(good["net"][n], kept[n]) for n in kept)
    assert state["restore_guard"]["restores"] == lrn.restorer.restores


def test_restore_forgets_the_episodes_of_the_undone_versions(tmp_path):
    """`replay_on_restore: forget`: member 0 meets the floor at its first check, then every
    check is below it; at the restore the SP and XP episodes in which it played only
    snapshots newer than the kept one get priority 0 (the log says how many), the others
    keep theirs, and TensorBoard counts them."""
    cfg = signal_cfg("budget.total_env_steps=1500", "learner.trajedi.guard.replay_on_restore=forget",
                     "flow.publish_every=1", "learner.trajedi.guard.check_every=5")
    lines: list[str] = []
    runner = SerialRunner(cfg, tmp_path / "run", log=lines.append)
    trainer, lrn = runner.trainers[0], runner.learners[0]
    seen: list[int] = []
    forgotten_at_restore: list[tuple[int, np.ndarray, list]] = []

    def scripted(weights):
        seen.append(lrn.num_updates)
        return 9.0 if len(seen) == 1 else 0.0

    real_forget = trainer.replay.forget_after

    def forget_after(version):
        n = real_forget(version)
        buf = trainer.replay.sp  # type: ignore[attr-defined]
        forgotten_at_restore.append((version, buf.priorities().copy(),
                                     [buf[k].policy_versions for k in range(len(buf))]))
        return n

    trainer.guard_eval = scripted
    trainer.replay.forget_after = forget_after  # type: ignore[method-assign]
    runner.run()
    assert lrn.restorer is not None and lrn.restorer.restores >= 1
    version, prio, versions = forgotten_at_restore[0]
    assert version == seen[0]  # the kept snapshot's version (no offset in a fresh run)
    newer = np.array([min(v) > version for v in versions])  # SP: both seats are member 0
    assert newer.any() and (~newer).any()
    assert (prio[newer] == 0).all() and (prio[~newer] > 0).all()
    msgs = [m for m in lines if "guard: forgot" in m]
    assert msgs and msgs[0].startswith("member0: guard: forgot ") and f"after version {version}" in msgs[0]
    tb = runner.metrics.scalars(runner.coord)
    assert tb["learner/guard_forgotten/member0"] == trainer.guard_forgotten >= int(newer.sum())
    assert "learner/guard_forgotten/member1" in tb


def test_final_check_restores_a_broken_member_before_the_final_evaluation(tmp_path):
    """Member 0 meets the floor at its first check; after it every evaluation is below the
    floor, but patience is too long for a restore during the run. The run's end makes the
    final check: the member is restored to the first check's snapshot at once, and those
    weights are what the final evaluation plays, the final checkpoint holds and the store
    publishes (under a version never used before)."""
    cfg = signal_cfg("budget.total_env_steps=400", "learner.trajedi.guard.patience=1000")
    lines: list[str] = []
    runner = SerialRunner(cfg, tmp_path / "run", log=lines.append)
    trainer, lrn = runner.trainers[0], runner.learners[0]
    kept: dict[str, torch.Tensor] = {}
    finals: list[bool] = []

    def scripted(weights):
        if not kept:  # the first check: met, kept
            kept.update({n: v.clone() for n, v in weights.items()})
            return 9.0
        return 0.0

    orig_check = lrn.guard_check

    def record(estimate, final=False):
        finals.append(final)
        return orig_check(estimate, final)

    evaluated: list[dict] = []  # the snapshots each run evaluation plays (the store's latest)
    orig_eval = runner.evaluation

    def capture():
        evaluated.append(runner.store.get())
        return orig_eval()

    trainer.guard_eval = scripted
    lrn.guard_check = record  # type: ignore[method-assign]
    runner.evaluation = capture  # type: ignore[method-assign]
    summary = runner.run()
    r = lrn.restorer
    assert r is not None and len(finals) >= 3 and finals[-1] and not any(finals[:-1]), finals
    assert (r.restores, r.last_restore, r.below) == (1, lrn.num_updates, 0)
    assert r.updates_lost == lrn.num_updates - r.good_update
    events = [m for m in lines if "guard: restored" in m]
    assert len(events) == 1 and events[0].startswith(
        f"member0: guard: restored the last good snapshot at update {lrn.num_updates} (final check)")
    same = lambda w: all(torch.equal(w[n], kept[n]) for n in kept)  # noqa: E731
    assert same(dict(lrn.net.state_dict()))
    final_snap = evaluated[-1][0]  # the final evaluation played the restored weights
    assert same(final_snap.weights) and final_snap.version == lrn.num_updates + 1
    assert runner.store.versions()[0] == lrn.num_updates + 1
    ckpt = open_checkpoint(summary.checkpoint)
    assert ckpt.meta["final"]
    state = ckpt.load_state("learner_0")
    assert same(state["net"]) and state["restore_guard"]["restores"] == 1
    store = ckpt.load_state("store")
    assert int(store["0"]["version"]) == lrn.num_updates + 1 and same(store["0"]["weights"])
    tb = runner.metrics.scalars(runner.coord)
    assert tb["learner/guard_restores/member0"] == 1.0
    # member 1 (real evaluations, floor 5 on an untrained game) had its final check too
    r1 = runner.learners[1].restorer
    assert r1 is not None and r1.last_check == runner.learners[1].num_updates
    # a resumed run publishes past the restore's version (member 1 published no extra one)
    resumed = SerialRunner(cfg, tmp_path / "run", resume=tmp_path / "run", log=lines.append)
    try:
        assert resumed.trainers[0].snapshot().version == lrn.num_updates + 1
        assert resumed.trainers[1].version_offset == 0
        assert resumed.learners[0].restorer.final_due(lrn.num_updates) is False  # type: ignore[union-attr]
    finally:
        resumed.tb.close()
        resumed.release()


@pytest.mark.ray
@pytest.mark.slow  # starts a local Ray: about a minute on 2 busy cores
def test_final_check_restores_in_the_ray_runtime(tmp_path):
    """The Ray runtime ends through the same `PolicyTrainer.finish` (in the learner actor).
    The floor (100) is above any score of the game, so member 0 never arms by itself. Once
    the budget is spent and the calls have drained, the test arms its guard by hand with a
    recognisable good snapshot (zeroed weights), below the floor once, with patience 1000.
    The final check must then restore it at once. The zeroed weights are what the store
    publishes (version u + 1) and what the final checkpoint holds."""
    ray = pytest.importorskip("ray")
    from pbt.ray_runtime import RayRunner, _loopback_only

    if ray.is_initialized():
        pytest.skip("Ray already runs in this process")
    cfg = signal_cfg("runtime=ray", "budget.total_env_steps=400", "eval.games=2",
                     "learner.trajedi.guard.floor_value=100", "learner.trajedi.guard.patience=1000",
                     "learner.trajedi.guard.replay_on_restore=forget")

    class Arming(RayRunner):
        def finish_learners(self):
            actor = self.learners[0]
            state = ray.get(actor.state_dict.remote())
            zeros = {k: torch.zeros_like(v) for k, v in state["net"].items()}
            state["restore_guard"].update(armed=True, below=1, good_update=0, good={
                "net": zeros, "target": state["target"], "opt": state["opt"]})
            ray.get(actor.load_state_dict.remote(state))
            return super().finish_learners()

    temp = tempfile.mkdtemp(prefix="rg", dir="/tmp")  # short: Ray's socket paths must fit
    try:
        with _loopback_only():
            ray.init(address="local", _node_ip_address="127.0.0.1", num_cpus=4,
                     include_dashboard=False, _temp_dir=temp, log_to_driver=False)
        lines: list[str] = []
        summary = Arming(cfg, tmp_path / "run", log=lines.append).run()
    finally:
        ray.shutdown()
        shutil.rmtree(temp, ignore_errors=True)
    ckpt = open_checkpoint(summary.checkpoint)
    state = ckpt.load_state("learner_0")
    u = int(state["num_updates"])
    assert u > 0 and state["restore_guard"]["restores"] == 1 and state["restore_guard"]["below"] == 0
    assert all(not v.any() for v in state["net"].values())
    # the restore to the snapshot of update 0 forgot, through the replay actor, every episode
    # member 0 played with a later snapshot
    forgot = [m for m in lines if "guard: forgot" in m]
    assert forgot and forgot[0].startswith("member0: guard: forgot ") and "after version 0" in forgot[0]
    store = ckpt.load_state("store")
    assert int(store["0"]["version"]) == u + 1
    assert all(not v.any() for v in store["0"]["weights"].values())
    assert any(m.startswith(f"member0: guard: restored the last good snapshot at update {u} "
                            "(final check)") for m in lines), lines
    # member 1 is never armed (floor 100): checked at the end, nothing to restore
    assert ckpt.load_state("learner_1")["restore_guard"]["restores"] == 0
