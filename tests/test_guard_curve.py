"""launch/guard_curve.py: the floor curve from logged guard checks, against hand-worked bins."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "launch"))

import guard_curve  # noqa: E402

from agents.guard import TrajediGuardConfig  # noqa: E402
from pbt.base import layout  # noqa: E402
from pbt.tb_logger import TBLogger  # noqa: E402


def test_curve_bins_by_hand():
    pts = [(50, 1.0), (100, 2.0), (150, 3.0), (260, 4.0), (300, 6.0), (520, 9.0)]
    rows = guard_curve.curve(pts, width=250, factor=0.9, min_points=2)
    # bin 0: updates 50/100/150 (mean 100), SP mean 2, SE std(1, 2, 3) / sqrt 3 = 1 / sqrt 3;
    # bin 1: 260/300 (mean 280), SP mean 5; bin 2 has one check, dropped
    assert [(r["update"], r["checks"], r["mean"], r["floor"]) for r in rows] == [
        (100.0, 3.0, 2.0, pytest.approx(1.8)), (280.0, 2.0, 5.0, pytest.approx(4.5))]
    assert rows[0]["se"] == pytest.approx(3 ** -0.5)
    # the printed curve is a valid floor curve
    TrajediGuardConfig(mode="restore", floor="curve",
                       floor_curve=tuple((r["update"], r["floor"]) for r in rows))


def test_check_points_pairs_each_estimate_with_its_update(tmp_path, capsys):
    run = tmp_path / "run"
    tb = TBLogger(layout.RunLayout(run).tb)
    # TB logs every few seconds, so a check shows up in several records; before the first
    # check the update is -1; member1 checks at other updates
    for step, (u0, e0, u1, e1) in enumerate([(-1, float("nan"), -1, float("nan")),
                                             (50, 2.0, 50, 1.0), (50, 2.0, 50, 1.0),
                                             (100, 3.0, 100, 1.5), (150, 3.5, 100, 1.5)]):
        tb.scalars(step, {"trajedi/guard_estimate/member0": e0, "learner/guard_checked_at/member0": u0,
                          "trajedi/guard_estimate/member1": e1, "learner/guard_checked_at/member1": u1})
    tb.close()
    assert guard_curve.check_points(run) == [(50, 1.0), (50, 2.0), (100, 1.5), (100, 3.0), (150, 3.5)]
    assert guard_curve.main([str(run), "--bin", "100", "--min-points", "1"]) == 0
    out = capsys.readouterr().out
    # bins [0, 100): 50, 50 -> 1.5 x 0.9; [100, 200): 100, 100, 150 -> (1.5 + 3 + 3.5) / 3 x 0.9
    assert "--set 'learner.trajedi.guard.floor_curve=[[50, 1.350], [117, 2.400]]'" in out
    with pytest.raises(SystemExit, match="no tb/ directory"):
        guard_curve.check_points(tmp_path / "nothing")
