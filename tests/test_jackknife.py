"""The XP standard errors: a delete-one-seed jackknife against hand-computed values.

XP pairs of agents share agents (each agent is in K-1 of the K(K-1)/2 pairs), so the SE over
pairs understates the between-seed uncertainty. `pbt.analysis.cluster_jackknife` deletes one
cluster (a run = one seed) at a time, dropping every pair that involves one of its agents.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from launch import cpu_study
from pbt import analysis


def test_three_agents_by_hand():
    # pair means: {0,1} = (0 + 2)/2 = 1, {0,2} = (2 + 2)/2 = 2, {1,2} = (5 + 7)/2 = 6; theta = 3
    m = np.array([[9.0, 0.0, 2.0],
                  [2.0, 9.0, 5.0],
                  [2.0, 7.0, 9.0]])  # the diagonal (SP) is ignored
    jk = analysis.xp_jackknife(m, ["s0", "s1", "s2"])
    # deleting agent 0 leaves {1,2}: 6; agent 1 leaves {0,2}: 2; agent 2 leaves {0,1}: 1.
    # mean of those 3; squared deviations 9 + 1 + 4 = 14; var = (C-1)/C * 14 = 28/3
    assert jk.estimate == pytest.approx(3.0)
    assert jk.leave_out == pytest.approx({"s0": 6.0, "s1": 2.0, "s2": 1.0})
    assert jk.se == pytest.approx(math.sqrt(28 / 3))  # 3.055
    # the over-pairs SE: std(1, 2, 6; ddof 1) / sqrt(3) = sqrt(7/3) = 1.528, half of it
    assert np.std([1, 2, 6], ddof=1) / math.sqrt(3) == pytest.approx(jk.se / 2)


def test_a_run_with_two_agents_is_one_cluster():
    # agents 0, 1 from run a, agent 2 from b, agent 3 from c; pair values
    # 01 = 4 (a,a), 02 = 1 (a,b), 03 = 3 (a,c), 12 = 2 (a,b), 13 = 5 (a,c), 23 = 6 (b,c)
    values = [4, 1, 3, 2, 5, 6]
    clusters = [("a", "a"), ("a", "b"), ("a", "c"), ("a", "b"), ("a", "c"), ("b", "c")]
    jk = analysis.cluster_jackknife(values, clusters)
    # without a: {23} = 6; without b: {01, 03, 13} = 12/3 = 4; without c: {01, 02, 12} = 7/3.
    # mean 37/9; deviations 17/9, -1/9, -16/9; squares sum to 546/81; var = 2/3 * 546/81
    assert jk.estimate == pytest.approx(3.5)
    assert jk.leave_out == pytest.approx({"a": 6.0, "b": 4.0, "c": 7 / 3})
    assert jk.se == pytest.approx(math.sqrt(2 / 3 * 546 / 81))  # 2.120
    # the same through the matrix form: m[i, j] = m[j, i] = the pair value
    m = np.zeros((4, 4))
    for (i, j), v in zip([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)], values, strict=True):
        m[i, j] = m[j, i] = v
    assert analysis.xp_jackknife(m, ["a", "a", "b", "c"]).se == pytest.approx(jk.se)


def test_difference_deletes_a_seed_from_both_methods():
    a = analysis.cluster_jackknife([1, 2, 6], [(0, 1), (0, 2), (1, 2)])  # leave-out 6, 2, 1
    b = analysis.cluster_jackknife([1, 1, 4], [(0, 1), (0, 2), (1, 2)])  # leave-out 4, 1, 1
    diff, se = analysis.jackknife_difference(a, b)
    # diff = 3 - 2 = 1; per seed 6-4 = 2, 2-1 = 1, 1-1 = 0: mean 1, squares 1 + 0 + 1 = 2,
    # var = 2/3 * 2 = 4/3
    assert diff == pytest.approx(1.0)
    assert se == pytest.approx(math.sqrt(4 / 3))
    # b's own jackknife: leave-outs 4, 1, 1 (mean 2, squares 4 + 1 + 1 = 6, var 4); the two
    # methods move together across seeds here, so the paired SE is below sqrt(28/3 + 4)
    assert b.se == pytest.approx(2.0) and se < math.sqrt(a.se ** 2 + b.se ** 2)
    c = analysis.cluster_jackknife([1, 2, 3], [(0, 1), (0, 3), (1, 3)])
    with pytest.raises(ValueError, match="clusters differ"):
        analysis.jackknife_difference(a, c)


def test_two_clusters_have_no_jackknife():
    jk = analysis.cluster_jackknife([2.0], [("s0", "s1")])  # deleting either leaves nothing
    assert jk.estimate == 2.0 and math.isnan(jk.se)


@dataclass
class Games:
    scores: np.ndarray
    bombed: np.ndarray | None = None
    moves: np.ndarray | None = None
    max_score: int = 10


def test_method_summary_se_is_the_jackknife_and_keeps_se_pairs():
    rng = np.random.default_rng(0)
    K, G = 4, 6
    res = {(a, b): Games(rng.integers(0, 11, G).astype(float)) for a in range(K) for b in range(K)}
    m = analysis.xp_matrix(res, list(range(K)))
    pair_means = [(m[i, j] + m[j, i]) / 2 for i in range(K) for j in range(i + 1, K)]
    s = analysis.method_summary(res, list(range(K)))  # every agent its own cluster
    assert s["xp"].se_pairs == pytest.approx(np.std(pair_means, ddof=1) / math.sqrt(6))
    assert s["xp"].se == pytest.approx(analysis.xp_jackknife(m, list(range(K))).se)
    assert math.isnan(s["sp"].se_pairs)
    runs = ["r0", "r0", "r1", "r2"]  # agents 0 and 1 come from one run
    s2 = analysis.method_summary(res, list(range(K)), runs)
    assert s2["xp"].se == pytest.approx(analysis.xp_jackknife(m, runs).se)
    assert s2["xp"].se_pairs == s["xp"].se_pairs and s2["xp"].mean == s["xp"].mean
    row = analysis.table_rows({"x": s})[0]
    assert row["xp_se"] == pytest.approx(s["xp"].se) and "xp_se_pairs" in row


def test_cpu_study_pairs_methods_by_seed():
    def entry(method, values):
        m = np.zeros((3, 3))
        for (i, j), v in zip([(0, 1), (0, 2), (1, 2)], values, strict=True):
            m[i, j] = m[j, i] = v
        return {"xp_matrix": m.tolist(), "agents": [{"run": f"{method}_s{s}"} for s in (0, 1, 2)]}

    assert cpu_study.run_seed("trajedi_s12") == "12" and cpu_study.run_seed("odd") == "odd"
    a = cpu_study.method_jackknife(entry("trajedi", [1, 2, 6]))
    b = cpu_study.method_jackknife(entry("pool_br", [1, 1, 4]))
    assert cpu_study._jackknife_diff(a, b) == pytest.approx((1.0, math.sqrt(4 / 3)))
