"""The exact eq. 7 analyser (pbt/eq7.py) against the repo's JSD_gamma, brute force and values
computed by hand (docs/design.md §12, docs/signal_game.md, docs/matrix_env.md)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from launch import eq7_table
from pbt import eq7
from pbt.base.trajedi import jsd_gamma_exact

LOG2, LOG3 = math.log(2), math.log(3)
H13 = -(1 / 3) * math.log(1 / 3) - (2 / 3) * math.log(2 / 3)   # H(1/3, 2/3)


def random_policy(game: eq7.EnumGame, rng: np.random.Generator, sharp: float = 1.0) -> np.ndarray:
    logits = rng.normal(size=game.legal.shape) * sharp
    p = np.where(game.legal, np.exp(logits), 0.0)
    return p / p.sum(axis=1, keepdims=True)


@pytest.mark.parametrize("gamma", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("which", ["signal", "matrix"])
def test_jsd_matches_the_repo_exact_jsd(gamma, which):
    g = (eq7.signal_game(num_cards=2, rounds=2) if which == "signal"
         else eq7.matrix_game(eq7.FIG4_PAYOFF))
    rng = np.random.default_rng(1)
    members = [random_policy(g, rng) for _ in range(3)]
    # one deterministic member too: log 0 handled the same way
    members.append(eq7.matrix_candidates(g)[0].probs if which == "matrix"
                   else eq7.signal_candidates(g, 2)[0].probs)
    lp = torch.tensor(eq7.log_step_probs(g, members))
    want = jsd_gamma_exact(lp, torch.tensor(g.mask), gamma,
                           log_env=torch.tensor(np.log(g.env_prob)))
    assert eq7.jsd_gamma(g, members, gamma) == pytest.approx(float(want), rel=1e-9, abs=1e-12)


def test_matrix_game_by_hand():
    g = eq7.matrix_game(eq7.FIG4_PAYOFF)
    c = {x.name: x.probs for x in eq7.matrix_candidates(g)}
    # robust pair + BR (r1, c1): every term 1, JSD log 2 (members differ at the row, and at the
    # column step through the kernel's row factor for gamma > 0)
    assert eq7.eq7_value(g, [c["r1c1"], c["r2c1"]], c["r1c1"], 1.0, 0.5, "eq7") == pytest.approx(5 + LOG2)
    # diverse in the block: the BR (r3, c2) gets XP (0.6 + 0.6) / 2 with r4c3
    assert g.xp(c["r3c2"], c["r4c3"]) == pytest.approx(0.6)
    assert eq7.eq7_value(g, [c["r3c2"], c["r4c3"]], c["r3c2"], 1.0, 0.5, "eq7") == pytest.approx(4.6 + LOG2)
    assert eq7.eq7_value(g, [c["r3c2"], c["r4c3"]], c["r3c2"], 0.0, 0.5, "equal") == pytest.approx(2 + 1 + 0.8)
    assert eq7.jsd_gamma(g, [c["r1c1"], c["r2c1"]], 0.0) == pytest.approx(LOG2 / 2)
    res = eq7.analyse(g, eq7.matrix_candidates(g), ns=(2, 3), gamma=0.5, alpha_max=50.0)
    for key in ("memory/eq7", "memory/equal", "memoryless/eq7", "memoryless/equal"):
        assert res["n"]["2"][key]["windows"] == [{"from": 0.0, "to": 50.0, "label": "diverse_common_br"}]
        assert res["n"]["2"][key]["all_certified"]
    # n = 3: {r1c1, r1c1, r2c1} (JSD H(1/3, 2/3)) until {r1c1, r2c1, r3c2} (JSD log 3) overtakes;
    # the third member's lost XP with the BR costs 1 (eq7) or 1/3 (equal)
    for key, loss in (("memory/eq7", 1.0), ("memory/equal", 1 / 3)):
        w = res["n"]["3"][key]["windows"]
        assert w[0]["label"] == "diverse_common_br" and w[1]["label"] == "diverse"
        assert w[0]["to"] == pytest.approx(loss / (LOG3 - H13))
        assert res["n"]["3"][key]["winners"][1]["label"] == "r1c1+r2c1+r3c2"


def test_signal_game_issue_figures_memoryless():
    """Issue 20's hand figures hold for BRs without memory (they act on the current round)."""
    g = eq7.signal_game()
    c = {x.name: x.probs for x in eq7.signal_candidates(g)}
    m1, m2 = c["code123"], c["code231"]       # codes that agree on no card
    assert eq7.jsd_gamma(g, [m1, m2], 0.5) == pytest.approx(LOG2)
    # reveal BR: SP 6; XP 3 (it reveals) + 4 or 0 (it decodes code123 only)
    assert eq7.br_term(g, c["reveal"], [m1, m2], "eq7") == pytest.approx(6 + 7 + 3)
    assert eq7.br_term(g, m1, [m1, m2], "eq7") == pytest.approx(8 + 8 + 0)
    assert eq7.br_term(g, c["reveal"], [m1, m2], "equal") == pytest.approx(11)
    assert eq7.br_term(g, m1, [m1, m2], "equal") == pytest.approx(12)
    ml = eq7.MemorylessClass(g)
    assert ml.size == 4 ** 3 * 3 ** 6
    xp = ml.xp_with(m1) + ml.xp_with(m2)
    for wt, best in (("eq7", 16), ("equal", 12)):
        w_sp, w_xp = eq7.br_weights(wt, 2)
        assert float((w_sp * ml.sp + w_xp * xp).max()) == pytest.approx(best)
    # collapse (both on code123, BR code123) beats the diverse pool by 8 = 40 - 32 at alpha 0
    collapse = eq7.eq7_value(g, [m1, m1], m1, 0.0, 0.5, "eq7")
    diverse = 16 + 16.0
    assert collapse == pytest.approx(40) and collapse - diverse == pytest.approx(8)
    assert 8 / LOG2 == pytest.approx(11.54, abs=0.01)


def test_signal_game_memory_br_adapts():
    """With memory (the LSTM's class) the BR identifies its partner in round 1 and switches code:
    20 (eq7) and 14 (equal), certified by the upper bound, not the issue's 16 and 12.

    By hand: in each seat order one round is played before the BR knows the member. BR sends
    first: it sends code123; the member's guess shows which code it reads (4 with code123,
    0 with code231), then it decodes that member: 4. BR receives first: it decodes code123
    (4 or 0); right or wrong tells the member, then it sends in that code: 4. XP 8 and 4;
    SP 8. eq7: 8 + 8 + 4 = 20; equal: 8 + (8 + 4) / 2 = 14.
    """
    g = eq7.signal_game()
    c = {x.name: x.probs for x in eq7.signal_candidates(g)}
    m1, m2 = c["code123"], c["code231"]
    for wt, want in (("eq7", 20.0), ("equal", 14.0)):
        b = eq7.best_br_memory(g, [m1, m2], wt, starts=list(c.values()))
        assert b.value == pytest.approx(want) and b.certified
        assert sorted(round(g.xp(b.probs, m), 9) for m in (m1, m2)) == [4.0, 8.0]
        assert g.sp(b.probs) == pytest.approx(8.0)


def test_backward_induction_matches_brute_force():
    """Rounds = 1: every information set is its own coarse one, so enumerating the pure
    policies is exhaustive. Coordinate ascent never exceeds that optimum, reaches it whenever
    it is certified, and keeps it when started there."""
    g = eq7.signal_game(num_cards=3, rounds=1, reveal_cost=1)
    assert len(g.coarse_keys) == g.num_infosets
    ml = eq7.MemorylessClass(g)
    rng = np.random.default_rng(5)
    for trial in range(4):
        members = [random_policy(g, rng, sharp=2.0) for _ in range(2 + trial % 2)]
        for wt in eq7.WEIGHTINGS:
            w_sp, w_xp = eq7.br_weights(wt, len(members))
            tot = w_sp * ml.sp + w_xp * sum(ml.xp_with(m) for m in members)
            brute = float(tot.max())
            got = eq7.best_br_memory(g, members, wt, starts=[random_policy(g, rng)])
            assert got.value <= brute + 1e-9 and brute <= got.upper + 1e-9
            if got.certified:
                assert got.value == pytest.approx(brute, abs=1e-9)
            again = eq7.best_br_memory(g, members, wt, starts=[ml.policy(int(tot.argmax()))])
            assert again.value == pytest.approx(brute, abs=1e-9)
            assert eq7.br_term(g, got.probs, members, wt) == pytest.approx(got.value)
    # one seat against fixed partners: the backward induction is exact (a smaller game, so
    # every pure policy can be played out one by one)
    g = eq7.signal_game(num_cards=2, rounds=1)
    ml = eq7.MemorylessClass(g)
    partners = [(random_policy(g, rng), 0.7), (random_policy(g, rng), 0.3)]
    for seat in (0, 1):
        acts, val = eq7.seat_best_response(g, seat, partners)
        vals = []
        for p in range(ml.size):
            pol = ml.policy(p)
            vals.append(sum(w * (g.value(pol, q) if seat == 0 else g.value(q, pol)) for q, w in partners))
        assert val == pytest.approx(max(vals), abs=1e-9)


def test_alpha_windows_by_hand():
    lines = [(5.0, 0.0, "a"), (4.0, 1.0, "b"), (0.0, 2.0, "c")]
    # b beats a for alpha > 1; c beats b for alpha > 4
    assert eq7.alpha_windows(lines, 10.0) == [
        {"from": 0.0, "to": 1.0, "label": "a"}, {"from": 1.0, "to": 4.0, "label": "b"},
        {"from": 4.0, "to": 10.0, "label": "c"}]


def test_weightings_and_errors():
    assert eq7.br_weights("eq7", 3) == (1.0, 1.0)
    assert eq7.br_weights("equal", 3) == (1.0, pytest.approx(1 / 3))
    with pytest.raises(ValueError, match="weighting"):
        eq7.br_weights("paper", 2)
    g = eq7.corridor_game()
    with pytest.raises(ValueError, match="gamma"):
        eq7.jsd_gamma(g, [np.full((3, 4), 0.5) * g.legal] * 2, 1.5)


def test_cli_prints_json_last(capsys):
    eq7_table.main(["--game", "corridor", "--n", "2"])
    lines = capsys.readouterr().out.strip().splitlines()
    res = json.loads(lines[-1])
    s = res["n"]["2"]["memory/eq7"]
    # A goes either way, B follows: distinct optima with the common BR "follow"
    assert s["best"]["diverse_common_br"]["members"] == ["AL/Bfollow", "AR/Bfollow"]
    assert s["windows"] == [{"from": 0.0, "to": 100.0, "label": "diverse_common_br"}]
