"""pbt/ladder.py and its CLIs (launch/ladder_table.py, launch/alpha_curve.py) against hand-built
inputs: fake results.json files, and run directories of the matrix game whose members'
networks are hand-set, so every table value is computed by hand here."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from launch import alpha_curve, ladder_table, matrix_game
from pbt import ladder
from tests.helpers import write_run

REPO = Path(__file__).resolve().parent.parent
P5 = [[5, 0, 0], [5, 0, 0], [0, 5, 3], [0, 3, 5]]


def _counts(row: int, col: int, games: int = 200, m: int = 4, k: int = 3) -> list[list[int]]:
    """evaluate.py's action_counts [A, A] of `games` greedy SP games all on (row, col)."""
    c = np.zeros((m + k + 1, m + k + 1), np.int64)
    c[row, m + col] = games
    return c.tolist()


# --------------------------------------------------------------------------
# Cells and small statistics.


def test_robust_cells_by_hand_and_as_matrix_game() -> None:
    assert ladder.robust_cells(P5) == {"r1c1", "r2c1"}
    assert ladder.robust_cells(matrix_game.DEFAULT_PAYOFF) == {"r1c1", "r2c1"}
    # two optima sharing a row; a lone optimum is not robust
    M = [[1, 1, 0], [0, 0, 0], [0, 0, 1]]
    assert ladder.robust_cells(M) == {"r1c1", "r1c2"}
    for payoff in (P5, M, [[1, 0], [0, 1]]):
        assert ladder.robust_cells(payoff) == matrix_game.robust_cells(np.array(payoff, float))


def test_greedy_cell() -> None:
    assert ladder.greedy_cell(_counts(2, 1), 4) == "r3c2"
    assert ladder.greedy_cell(np.zeros((8, 8), int).tolist(), 4) is None
    c = np.array(_counts(0, 0, 3))
    c[1, 4] = 5  # more games on (r2, c1): the mode wins
    assert ladder.greedy_cell(c.tolist(), 4) == "r2c1"


def test_mean_se_tv_jsd_by_hand() -> None:
    assert ladder.mean_se([1.0, 3.0, None]) == (2.0, pytest.approx(1.0))  # std 1.414 / sqrt 2
    assert ladder.mean_se([4.0]) == (4.0, None)
    assert ladder.mean_se([]) == (None, None)
    assert ladder.total_variation(np.array([1.0, 0, 0]), np.array([0, 0.5, 0.5])) == 1.0
    assert ladder.jsd(np.array([[1.0, 0], [0, 1.0]])) == pytest.approx(math.log(2))
    assert ladder.jsd(np.array([[0.3, 0.7], [0.3, 0.7]])) == pytest.approx(0.0)


# --------------------------------------------------------------------------
# The ladder.


def _tabular(gradients: str) -> dict:
    return {"optimal": 1.0, "robust_cells": ["r1c1", "r2c1"],
            "config": {"gradients": gradients, "num_runs": 4, "alpha": 4.0, "init_sigma": 0.1,
                       "estimator": "tangent", "iterations": 1000,
                       "payoff": matrix_game.DEFAULT_PAYOFF},
            "trajedi_br": {"sp": 1.0, "xp": 0.5, "sp_sem": 0.0, "xp_sem": 0.1,
                           "final_joint_actions": {"r1c1": 1, "r2c1": 2, "r3c2": 1}},
            "pool_br": {"sp": 0.9, "xp": 0.25, "sp_sem": 0.05, "xp_sem": 0.2,
                        "final_joint_actions": {"r3c2": 3, "r4c3": 1}}}


def _evaluate() -> dict:
    return {"methods": {"pool_br": {
        "game": "matrix", "env": {"payoff": P5}, "max_score": 5,
        "agents": [{"action_counts": _counts(0, 0)}, {"action_counts": _counts(2, 1)},
                   {"action_counts": _counts(1, 0)}],
        "summary": {"sp": {"mean": 5.0, "se": 0.0}, "xp": {"mean": 1.0 / 3, "se": 0.2}}}}}


def test_ladder_rows_by_hand(tmp_path: Path) -> None:
    (tmp_path / "ex").mkdir()
    (tmp_path / "ex" / "results.json").write_text(json.dumps(_tabular("exact")))
    (tmp_path / "st" / "eval").mkdir(parents=True)
    (tmp_path / "st" / "eval" / "results.json").write_text(json.dumps(_evaluate()))
    rows = ladder.ladder({"exact": tmp_path / "ex", "serial": tmp_path / "st"})
    by = {(r.rung, r.method): r for r in rows}
    t = by[("exact", "trajedi")]
    assert (t.runs, t.robust, t.robust_fraction, t.sp, t.xp, t.xp_se) == (4, 3, 0.75, 1.0, 0.5, 0.1)
    assert "alpha 4" in t.setting
    p = by[("exact", "pool_br")]
    assert (p.robust, p.robust_fraction) == (0, 0.0) and "alpha 0" in p.setting
    s = by[("serial", "pool_br")]
    assert (s.runs, s.robust, s.cells) == (3, 2, {"r1c1": 1, "r2c1": 1, "r3c2": 1})
    assert s.xp == pytest.approx(1 / 3) and s.xp_se == 0.2
    assert by[("sampled", "-")].status == "not run" and by[("ray", "-")].status == "not run"
    text = ladder.format_ladder(rows)
    assert "| sampled tabular REINFORCE | not run |" in text
    assert "| 3 / 4 (75 %) |" in text and "| 2 / 3 (67 %) |" in text
    assert "| 0.500 +- 0.100 | 0.50 |" in text  # XP and XP / SP of the TrajeDi BR


def test_ladder_bad_inputs_are_one_line_errors(tmp_path: Path, capsys) -> None:
    with pytest.raises(ladder.LadderError, match=r"^--ray .*: no such file or directory$"):
        ladder.ladder({"ray": tmp_path / "missing"})
    (tmp_path / "ex").mkdir()
    (tmp_path / "ex" / "results.json").write_text(json.dumps(_tabular("sampled")))
    with pytest.raises(ladder.LadderError, match="gradients is 'sampled', this rung needs 'exact'"):
        ladder.ladder({"exact": tmp_path / "ex"})
    (tmp_path / "sw").mkdir()
    (tmp_path / "sw" / "sweep.json").write_text("{}")
    with pytest.raises(ladder.LadderError, match="a sweep dir"):
        ladder.ladder({"sampled": tmp_path / "sw"})
    (tmp_path / "bad" / "eval").mkdir(parents=True)
    (tmp_path / "bad" / "eval" / "results.json").write_text("{not json")
    assert ladder_table.main(["--serial", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --serial: cannot read") and err.count("\n") == 1


def test_ladder_cli_last_line_is_json(tmp_path: Path, capsys) -> None:
    (tmp_path / "ex").mkdir()
    (tmp_path / "ex" / "results.json").write_text(json.dumps(_tabular("exact")))
    assert ladder_table.main(["--exact", str(tmp_path / "ex")]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [r["status"] for r in last["rows"]] == ["ok", "ok", "not run", "not run", "not run"]
    assert last["rows"][0]["robust_fraction"] == 0.75


def test_tabular_rung_reads_a_real_matrix_game_output(tmp_path: Path, monkeypatch) -> None:
    """The reader against matrix_game.py's own results.json schema (2 runs, 2 exact updates)."""
    monkeypatch.setattr(matrix_game, "plot", lambda *a, **k: None)  # the figure is not read
    cfg = matrix_game.MatrixGameConfig(num_runs=2, iterations=2, eval_every=1, gradients="exact")
    res = matrix_game.run(cfg, tmp_path / "m")
    rows = ladder.ladder({"exact": tmp_path / "m"})
    for r in rows[:3]:
        scheme = {v: k for k, v in ladder.TABULAR_METHODS.items()}[r.method]
        assert r.robust == round(res[scheme]["robust_fraction"] * 2)
        assert r.sp == res[scheme]["sp"] and r.xp == res[scheme]["xp"]


# --------------------------------------------------------------------------
# The alpha curve, on runs whose members' networks are hand-set.


def _net_weights(config: dict, rows: list[float], cols: list[float]) -> dict[str, torch.Tensor]:
    """A member network whose Q does not depend on the input: every weight 0, the advantage
    bias `rows` on S1..S4 and `cols` on G1..G3 (the zero LSTM outputs 0, so Q = V + A - mean A
    over the legal moves and softmax(Q / T) = softmax(bias / T) over them)."""
    from agents.r2d2 import NetworkConfig, RecurrentQNet
    from pbt.base.config import from_dict

    net = RecurrentQNet(4, 8, 1, from_dict(NetworkConfig, config["network"]))
    state = {k: torch.zeros_like(v) for k, v in net.state_dict().items()}
    state["adv.bias"] = torch.tensor(rows + cols + [0.0])
    return state


def _zsc2_run(root: Path, name: str, members: list[tuple[list[float], list[float]]],
              jsd: list[float] | None = None) -> Path:
    config = yaml.safe_load((REPO / "configs" / "zsc2" / "trajedi.yaml").read_text())
    # the hand values below are softmaxes at temperature 1 (the shipped config may use another)
    config["learner"]["temperature"] = 1.0
    run = write_run(root / name, config, {i: _net_weights(config, r, c) for i, (r, c) in enumerate(members)})
    if jsd is not None:
        from torch.utils.tensorboard import SummaryWriter

        w = SummaryWriter(str(run / "tb"))
        for step, v in enumerate(jsd):
            w.add_scalar("trajedi/jsd_mean", v, step)
        w.close()
    return run


def _softmax(x: list[float]) -> np.ndarray:
    e = np.exp(np.array(x))
    return e / e.sum()


def test_pool_point_and_curve_by_hand(tmp_path: Path, capsys) -> None:
    # seed 0: member 0 on (r1, c1), member 1 on (r2, c1), columns identical
    _zsc2_run(tmp_path / "a2", "trajedi_s0", [([2, 1, 0, 0], [3, 0, 0]), ([1, 2, 0, 0], [3, 0, 0])],
              jsd=[0.5, 0.25])
    # seed 1: both members on (r3, c2), identical networks
    _zsc2_run(tmp_path / "a2", "trajedi_s1", [([0, 0, 1, 0], [0, 1, 0])] * 2)
    pts = [ladder.pool_point(r, 2.0, s, games=2) for s, r in ladder.pool_runs(tmp_path / "a2", None)]
    p0, p1 = pts
    # by hand: rows p = softmax(2, 1, 0, 0), r = softmax(1, 2, 0, 0); TV = (e^2 - e) / (e^2 + e + 2)
    tv = (math.e ** 2 - math.e) / (math.e ** 2 + math.e + 2)
    p, r = _softmax([2, 1, 0, 0]), _softmax([1, 2, 0, 0])
    mix = (p + r) / 2
    jsd = float(-(mix * np.log(mix)).sum() + 0.5 * ((p * np.log(p)).sum() + (r * np.log(r)).sum()))
    assert (p0.cells, p0.distinct_greedy, p0.member_sp, p0.intra_xp) == (["r1c1", "r2c1"], 2, 5.0, 5.0)
    assert p0.intra_xp_over_sp == 1.0 and p0.jsd_logged == 0.25 and p0.greedy_differ == 1.0
    assert p0.tv_first == pytest.approx(tv) and p0.tv_joint == pytest.approx(tv)
    assert p0.jsd_softmax == pytest.approx(jsd)
    assert (p1.cells, p1.distinct_greedy, p1.member_sp, p1.intra_xp) == (["r3c2", "r3c2"], 1, 5.0, 5.0)
    assert p1.tv_joint == pytest.approx(0.0) and p1.jsd_softmax == pytest.approx(0.0, abs=1e-12)
    assert p1.jsd_logged is None and p1.greedy_differ == 0.0  # no TensorBoard events
    (row,) = ladder.curve(pts)
    assert row["seeds"] == [0, 1]
    assert row["distinct_greedy"] == {"mean": 1.5, "se": pytest.approx(0.5)}
    assert row["tv_joint"]["mean"] == pytest.approx(tv / 2) and row["tv_joint"]["se"] == pytest.approx(tv / 2)
    assert row["jsd_logged"] == {"mean": 0.25, "se": None}  # one seed logged it

    out = tmp_path / "fig" / "curve.png"
    assert alpha_curve.main(["--runs", f"2={tmp_path / 'a2'}", "--games", "1", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("| alpha | seeds |")
    assert "s0: r1c1 r2c1; s1: r3c2 r3c2" in lines[2]
    assert json.loads(lines[-1])["alphas"][0]["member_sp"] == {"mean": 5.0, "se": 0.0}
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_alpha_curve_bad_args_are_one_line_errors(tmp_path: Path, capsys) -> None:
    (tmp_path / "empty").mkdir()
    cases = [(["--runs", "x=runs"], "expected ALPHA=DIR"),
             ([f"--runs=-1={tmp_path}"], "expected ALPHA=DIR"),
             (["--runs", f"1={tmp_path / 'nope'}"], "is not a directory"),
             (["--runs", f"1={tmp_path / 'empty'}"], "expected the runs of one method, found none"),
             (["--runs", f"1={tmp_path / 'empty'}:pool_br"], "no runs pool_br_s<seed>"),
             (["--runs", f"1={tmp_path}", "--games", "0"], "--games: must be >= 1"),
             (["--runs", f"1={tmp_path}", "--out", "x.svg"], "must name a .png")]
    for argv, msg in cases:
        assert alpha_curve.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("error: ") and msg in err and err.count("\n") == 1, (argv, err)
