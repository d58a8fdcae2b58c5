"""End-to-end runs of the toy experiment CLIs with tiny budgets, and their config errors."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from launch import matrix_game, toy_trees
from launch.matrix_game import MatrixGameConfig
from launch.toy_trees import SETTINGS, ToyTreesConfig
from pbt.base.config import ConfigError, load_config

REPO = Path(__file__).resolve().parent.parent

TINY_TREES = ["iterations=4", "num_populations=2", "population_size=3", "batch_size=4",
              "log_every=2"]
TINY_MATRIX = ["iterations=6", "num_runs=3", "batch_size=4", "eval_every=2", "log_every=3"]


def _sets(items):
    return [a for item in items for a in ("--set", item)]


def test_toy_trees_cli_end_to_end(tmp_path, capsys):
    toy_trees.main(["--out", str(tmp_path)] + _sets(TINY_TREES) + ["--seed", "3"])
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["config"]["seed"] == 3 and res["estimator"] == "exact"
    assert set(res["by_estimator"]) == {"tangent", "exact"}
    for block in (res, res["by_estimator"]["tangent"], res["by_estimator"]["exact"]):
        for tree in ("complete", "incomplete"):
            assert set(block[tree]) == set(SETTINGS)
            for s in SETTINGS:
                r = block[tree][s]
                assert len(r["pi_hat"]) == 16 and len(r["pi_hat_std"]) == 16
                assert sum(r["pi_hat"]) == pytest.approx(1.0)
                assert isinstance(r["full_coverage"], int) and 0 <= r["full_coverage"] <= 2
    # The baselines do not use TrajeDi: shared between estimators.
    for tree in ("complete", "incomplete"):
        assert (res["by_estimator"]["exact"][tree]["baseline_random"]
                == res["by_estimator"]["tangent"][tree]["baseline_random"])
    for name in ("toy_trees_tangent.png", "toy_trees_exact.png", "toy_trees_curves.png"):
        assert (tmp_path / name).stat().st_size > 1000
    assert "full coverage" in capsys.readouterr().out


def test_toy_trees_single_estimator_and_tree(tmp_path):
    toy_trees.main(["--out", str(tmp_path)] + _sets(TINY_TREES + ["estimator=exact",
                                                                   "trees=[incomplete]"]))
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["estimator"] == "exact" and list(res["by_estimator"]) == ["exact"]
    assert "complete" not in res and len(res["incomplete"]["trajedi_entropic"]["pi_hat"]) == 16
    assert (tmp_path / "toy_trees_exact.png").exists()


def test_matrix_game_cli_end_to_end(tmp_path):
    matrix_game.main(["--out", str(tmp_path)] + _sets(TINY_MATRIX))
    res = json.loads((tmp_path / "results.json").read_text())
    M = MatrixGameConfig().payoff
    assert res["optimal"] == max(max(r) for r in M)
    assert res["chance"] == pytest.approx(sum(map(sum, M)) / (len(M) * len(M[0])))
    for s in ("trajedi_br", "pool_br", "individual"):
        r = res[s]
        assert len(r["sp_curve"]) == len(r["xp_curve"]) == len(res["iterations"]) == 4  # 0,2,4,6
        assert r["sp"] == r["sp_curve"][-1] and r["xp"] == r["xp_curve"][-1]
        assert sum(r["final_joint_actions"].values()) == 3
    assert (tmp_path / "matrix_game.png").stat().st_size > 1000


@pytest.mark.parametrize("payoff", ["[[1,0,0,2],[0,1,0,0]]", "[[1,0],[0,1],[0.5,0.5]]"])
def test_matrix_game_any_payoff_shape(tmp_path, payoff):
    matrix_game.main(["--out", str(tmp_path)] + _sets(TINY_MATRIX + [f"payoff={payoff}"]))
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["config"]["payoff"] == json.loads(payoff)
    assert len(res["individual"]["final_row_probs"][0]) == len(json.loads(payoff))


def test_matrix_game_xp_is_exact_cross_play():
    """sp_xp: SP on the diagonal, XP the mean over ordered pairs of different agents."""
    import torch
    M = torch.tensor([[1.0, 0.0], [0.0, 2.0]], dtype=torch.float64)
    p = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]], dtype=torch.float64)
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]], dtype=torch.float64)
    sp, xp, _, _ = matrix_game.sp_xp(p, q, M)
    V = [[1, 0, 0], [0, 2, 2], [0.5, 1, 1]]  # V[a][b] = p_a M q_b, by hand
    assert sp == pytest.approx((1 + 2 + 1) / 3)
    assert xp == pytest.approx((0 + 0 + 0 + 2 + 0.5 + 1) / 6)
    assert V[2][1] == pytest.approx(float(p[2] @ M @ q[1]))


@pytest.mark.parametrize("cls, data, key, words", [
    (ToyTreesConfig, {"iteratons": 3}, "iteratons", "unknown key"),
    (ToyTreesConfig, {"gamma": 1.5}, "gamma", "[0, 1]"),
    (ToyTreesConfig, {"gamma": -0.1}, "gamma", "[0, 1]"),
    (ToyTreesConfig, {"population_size": 1}, "population_size", "at least 2"),
    (ToyTreesConfig, {"estimator": "fancy"}, "estimator", "one of"),
    (MatrixGameConfig, {"payoff": [[1, 0], [0]]}, "payoff", "same length"),
    (MatrixGameConfig, {"payoff": []}, "payoff", "at least 2 rows"),
    (MatrixGameConfig, {"payoff": [[1, 2]]}, "payoff", "at least 2 rows"),
    (MatrixGameConfig, {"payoff": [[1, "x"], [0, 1]]}, "payoff[0][1]", "expected float"),
    (MatrixGameConfig, {"payoff": [1, 2]}, "payoff[0]", "expected list"),
    (MatrixGameConfig, {"gamma": 2.0}, "gamma", "[0, 1]"),
    (MatrixGameConfig, {"population_size": 1, "alpha": 0.5}, "population_size", "at least 2"),
    (MatrixGameConfig, {"num_runs": 1}, "num_runs", ">= 2"),
    (MatrixGameConfig, {"bogus": 1}, "bogus", "unknown key"),
])
def test_config_errors_name_the_key(cls, data, key, words):
    with pytest.raises(ConfigError) as info:
        load_config(cls, data)
    assert info.value.key == key and words in str(info.value)


def test_population_of_one_is_fine_without_trajedi():
    assert load_config(MatrixGameConfig, {"population_size": 1, "alpha": 0.0}).population_size == 1
    assert load_config(ToyTreesConfig, {"population_size": 1, "alpha": 0.0}).alpha == 0.0


@pytest.mark.parametrize("script", ["toy_trees", "matrix_game"])
def test_default_configs_load(script):
    cls = {"toy_trees": ToyTreesConfig, "matrix_game": MatrixGameConfig}[script]
    cfg = load_config(cls, REPO / "configs" / f"{script}.yaml")
    assert cfg == load_config(cls, REPO / "configs" / f"{script}.yaml")


def test_cli_reports_config_error_and_exits_2(tmp_path):
    proc = subprocess.run([sys.executable, str(REPO / "launch" / "matrix_game.py"), "--out",
                           str(tmp_path), "--set", "payoff=[[1,2],[3]]"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "payoff" in proc.stdout and "same length" in proc.stdout
    assert not (tmp_path / "results.json").exists()


# ------------------------------------------------------------------- learning (slow tier)
@pytest.mark.slow
def test_toy_trees_learning(tmp_path):
    """Reduced default run (3 populations, 500 updates): the baselines collapse onto the most
    accessible leaf of the incomplete tree, TrajeDi with entropic init spreads over the
    solutions of the complete tree. Floors sit well below the default run's values (RESULTS.md:
    leaf-1 mass 0.94 for the entropic baseline; ~4.8 of 5 solutions for TrajeDi-exact)."""
    res = toy_trees.run(load_config(ToyTreesConfig, REPO / "configs" / "toy_trees.yaml",
                                    ["num_populations=3", "iterations=500", "estimator=exact"]),
                        tmp_path)
    inc, comp = res["incomplete"], res["complete"]
    assert inc["baseline_entropic"]["pi_hat"][0] > 0.7
    assert inc["baseline_random"]["pi_hat"][0] > 0.7
    assert np.mean(comp["trajedi_entropic"]["solutions_covered"]) >= 3.5
    assert max(comp["baseline_entropic"]["solutions_covered"]) <= 3
    assert comp["trajedi_entropic"]["mean_return"] > 0.9


@pytest.mark.slow
def test_matrix_game_learning(tmp_path):
    """Every scheme reaches (near-)optimal SP; independent agents disagree in XP."""
    res = matrix_game.run(load_config(MatrixGameConfig, REPO / "configs" / "matrix_game.yaml",
                                      ["num_runs=20", "iterations=400"]), tmp_path)
    for s in ("trajedi_br", "pool_br", "individual"):
        assert res[s]["sp"] > 0.95
    assert res["individual"]["xp"] < 0.8


# ------------------------------------------------------- exact expected gradients (Fig 4)
def _pure_logits(cells, m=4, k=3, big=60.0):
    """[1, P, 2, A] logits of near-deterministic joint policies on the given (row, col) cells."""
    import torch
    out = torch.zeros(1, len(cells), 2, max(m, k), dtype=torch.float64)
    for p, (r, c) in enumerate(cells):
        out[0, p, 0, r] = big
        out[0, p, 1, c] = big
    return out


@pytest.mark.parametrize("estimator", ["tangent", "exact"])
def test_exact_objective_on_pure_configurations_by_hand(estimator):
    """Robust pair (r1c1, r2c1) + BR r1c1: SP 3, XP 1 + 1, JSD log 2 -> 5 + alpha log 2.
    Diverse block pair (r3c2, r4c3) + BR r3c2: SP 3, XP 1 + (0.6 + 0.6)/2 -> 4.6 + alpha log 2.
    (For distinct deterministic members the tangent bound is tight: n delta_hat = 1 on each's
    own trajectory.) Collapse on r3c2: 5 + alpha JSD = 5 exactly; the tangent bound there is
    log 2 + 1 - n delta_hat = log 2 + 1 - 2 = log 2 - 1 < 0."""
    import torch

    from agents.tabular import TableSpec
    from envs.toys import matrix_game as make_game
    cfg = load_config(MatrixGameConfig, {"estimator": estimator})
    spec = TableSpec.from_game(make_game(cfg.payoff))
    alpha = 0.7
    for cells, want in [([(0, 0), (1, 0), (0, 0)], 5 + alpha * math.log(2)),
                        ([(2, 1), (3, 2), (2, 1)], 4.6 + alpha * math.log(2)),
                        ([(2, 1), (2, 1), (2, 1)],
                         5.0 + (alpha * (math.log(2) - 1) if estimator == "tangent" else 0.0))]:
        with torch.no_grad():
            got = matrix_game.exact_objective(_pure_logits(cells), 2, alpha, spec, cfg)
        assert float(got) == pytest.approx(want, abs=1e-9), cells
    from launch.matrix_game_sweep import pure_value
    M = np.asarray(cfg.payoff)
    assert pure_value(M, [(0, 0), (1, 0)], (0, 0), alpha) == pytest.approx(5 + alpha * math.log(2))
    assert pure_value(M, [(2, 1), (3, 2)], (2, 1), alpha) == pytest.approx(4.6 + alpha * math.log(2))


@pytest.mark.parametrize("estimator, gamma", [("tangent", 1.0), ("exact", 1.0), ("exact", 0.5)])
def test_exact_gradient_matches_finite_differences(estimator, gamma):
    """The autograd gradient of `exact_objective` (what gradients=exact ascends) against central
    differences of the same exact objective, coordinate by coordinate, for 2 runs of 2 members +
    BR with random logits (error O(h^2) ~ 1e-10)."""
    import torch

    from agents.tabular import TableSpec
    from envs.toys import matrix_game as make_game
    cfg = load_config(MatrixGameConfig, {"estimator": estimator, "gamma": gamma})
    spec = TableSpec.from_game(make_game(cfg.payoff))
    x = torch.randn(2, 3, 2, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    x = x.requires_grad_(True)
    f = lambda z: matrix_game.exact_objective(z, 2, 1.3, spec, cfg)  # noqa: E731
    (g,) = torch.autograd.grad(f(x), x)
    h = 1e-5
    fd = torch.zeros_like(x)
    with torch.no_grad():
        for idx in np.ndindex(*x.shape):
            e = torch.zeros_like(x)
            e[idx] = h
            fd[idx] = (f(x + e) - f(x - e)) / (2 * h)
    legal = spec.legal.expand_as(x)
    torch.testing.assert_close(g[legal], fd[legal], atol=1e-8, rtol=1e-6)
    assert float(g[~legal].abs().max()) == 0.0  # illegal (padding) actions get no gradient
    assert float(g.abs().max()) > 1e-3


def test_exact_gradient_is_the_expected_sampled_gradient_of_the_returns():
    """alpha = 0: the sampled REINFORCE loss (scheme_loss) averaged over many draws approaches
    minus the exact gradient; tolerance 6 standard errors of the mean over draws."""
    import torch

    from agents.tabular import TableSpec
    from envs.toys import matrix_game as make_game
    cfg = load_config(MatrixGameConfig, {"batch_size": 16})
    spec = TableSpec.from_game(make_game(cfg.payoff))
    x = torch.randn(1, 3, 2, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    x = x.requires_grad_(True)
    (g_exact,) = torch.autograd.grad(matrix_game.exact_objective(x, 2, 0.0, spec, cfg), x)
    gen = torch.Generator().manual_seed(3)
    draws = []
    for _ in range(400):
        loss, _ = matrix_game.scheme_loss(x, 2, 0.0, spec, cfg, gen)
        draws.append(-torch.autograd.grad(loss, x)[0])
    d = torch.stack(draws)  # [400, 1, 3, 2, 4]
    se = d.std(0) / math.sqrt(len(draws))
    assert bool(((d.mean(0) - g_exact).abs() <= 6 * se + 1e-12).all())


def test_matrix_game_cli_exact_gradients(tmp_path):
    matrix_game.main(["--out", str(tmp_path)] + _sets(TINY_MATRIX + ["gradients=exact"]))
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["config"]["gradients"] == "exact" and res["robust_cells"] == ["r1c1", "r2c1"]
    for s in ("trajedi_br", "pool_br", "individual"):
        assert 0.0 <= res[s]["robust_fraction"] <= 1.0
    with pytest.raises(ConfigError) as info:
        load_config(MatrixGameConfig, {"gradients": "exact", "guard": {"mode": "lagrange"}})
    assert info.value.key == "guard.mode"


def test_pure_local_optima_of_the_default_matrix():
    """Hand check of the sweep's explanation table at alpha 1: the robust diverse pair (global
    optimum, 5 + log 2) and the block's diverse pair with its BR on either convention
    (4.6 + log 2) are the only pure configurations no single policy can improve."""
    from launch.matrix_game_sweep import pure_local_optima
    M = np.asarray(MatrixGameConfig().payoff)
    got = {(tuple(e["members"]), e["br"]): e["value"] for e in pure_local_optima(M, 2, 1.0)}
    lg = round(math.log(2), 4)
    assert got == {(("r1c1", "r2c1"), "r1c1"): pytest.approx(5 + lg, abs=1e-4),
                   (("r1c1", "r2c1"), "r2c1"): pytest.approx(5 + lg, abs=1e-4),
                   (("r3c2", "r4c3"), "r3c2"): pytest.approx(4.6 + lg, abs=1e-4),
                   (("r3c2", "r4c3"), "r4c3"): pytest.approx(4.6 + lg, abs=1e-4)}
