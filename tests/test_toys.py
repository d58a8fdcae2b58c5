"""The toy games (envs.toys) and the tabular agents (agents.tabular) against hand-computed
numbers and brute-force references."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from agents.tabular import (
    TableSpec,
    compose_seats,
    entropic_logits,
    expected_return,
    init_logits,
    policy_log_probs,
    population_trajedi_loss,
    reinforce_loss,
    sample_trajectories,
    step_log_probs,
    trajectory_log_probs,
)
from envs.toys import (
    check_payoff,
    complete_tree,
    corridor,
    incomplete_tree,
    matrix_game,
    power_of_two_reward,
)
from pbt.base.trajedi import trajedi_surrogate

PAYOFF = [[1.0, 0.0, 0.2], [1.0, -0.5, 0.0], [0.0, 1.0, 0.7]]

ALL_GAMES = [complete_tree(), incomplete_tree(), matrix_game(PAYOFF), corridor(2), corridor(3)]


def _random_probs(game, rng):
    """[I, A] a random policy over legal actions."""
    x = rng.random((game.num_infosets, game.num_actions)) * game.legal
    return x / x.sum(1, keepdims=True)


def _walk(game, actions):
    """Follow a list of actions from the root with a plain loop; the trajectory index."""
    h = 0
    for a in actions:
        c = int(game.children[h, a])
        if c < 0:
            return -c - 1
        h = c
    raise AssertionError("did not reach a leaf")


# ----------------------------------------------------------------------------- enumeration
def test_complete_tree_uniform_leaf_probabilities():
    game = complete_tree()
    t = game.trajectories()
    assert t.num_trajectories == 16 and t.max_len == 4 and t.mask.all()
    np.testing.assert_allclose(game.trajectory_probs(game.uniform_probs()), np.full(16, 1 / 16))
    # Leaf k (1-based) is the binary number of its left(0)/right(1) moves, plus 1.
    for k in range(16):
        bits = [(k >> (3 - d)) & 1 for d in range(4)]
        assert _walk(game, bits) == k
        np.testing.assert_array_equal(t.action[k], bits)


def test_incomplete_tree_uniform_leaf_probabilities():
    game = incomplete_tree()
    t = game.trajectories()
    assert t.num_trajectories == 16 and t.max_len == 15
    want = np.array([2.0 ** -k for k in range(1, 16)] + [2.0 ** -15])
    np.testing.assert_allclose(game.trajectory_probs(game.uniform_probs()), want)
    assert want.sum() == pytest.approx(1.0)
    for k in range(1, 17):  # leaf k: k-1 rights then down; the last leaf: 15 rights
        moves = [1] * (k - 1) + ([0] if k < 16 else [])
        assert _walk(game, moves) == k - 1
        assert t.length[k - 1] == len(moves)
        np.testing.assert_array_equal(t.action[k - 1, :len(moves)], moves)


@pytest.mark.parametrize("make", [complete_tree, incomplete_tree])
def test_tree_rewards(make):
    game = make()
    high = {1, 2, 4, 8, 16}
    want = [1.0 if k in high else 0.1 for k in range(1, 17)]
    np.testing.assert_array_equal(game.trajectories().reward, want)
    assert [power_of_two_reward(k) for k in (1, 3, 16, 6)] == [1.0, 0.1, 1.0, 0.1]


@pytest.mark.parametrize("game", ALL_GAMES, ids=lambda g: f"{g.name}{g.num_trajectories}")
def test_trajectory_probs_match_brute_force(game):
    """P(tau) from the table equals the product along a plain walk over every action path."""
    rng = np.random.default_rng(0)
    probs = _random_probs(game, rng)
    ref = np.zeros(game.num_trajectories)
    t = game.trajectories()

    def rec(h, p):
        for a in range(game.num_actions):
            c = int(game.children[h, a])
            if not game.legal[game.history_infoset[h], a]:
                continue
            q = p * probs[game.history_infoset[h], a]
            if c < 0:
                ref[-c - 1] += q
            else:
                rec(c, q)

    rec(0, 1.0)
    np.testing.assert_allclose(game.trajectory_probs(probs), ref, rtol=1e-12)
    assert ref.sum() == pytest.approx(1.0)
    assert game.expected_return(probs) == pytest.approx(float(ref @ t.reward))


# --------------------------------------------------------------------------- entropic init
@pytest.mark.parametrize("game", ALL_GAMES, ids=lambda g: f"{g.name}{g.num_trajectories}")
def test_entropic_init_is_uniform_over_trajectories(game):
    K = game.num_trajectories
    np.testing.assert_allclose(game.trajectory_probs(game.entropic_probs()), np.full(K, 1 / K))
    spec = TableSpec.from_game(game)
    lp = trajectory_log_probs(step_log_probs(policy_log_probs(entropic_logits(game), spec.legal),
                                             spec), spec)
    torch.testing.assert_close(torch.exp(lp), torch.full((K,), 1 / K, dtype=torch.float64))


def test_entropic_incomplete_tree_down_probability():
    """At the chain node with m leaves left, 'down' has probability 1/m."""
    probs = incomplete_tree().entropic_probs()
    for h in range(15):
        m = 16 - h
        np.testing.assert_allclose(probs[h], [1 / m, (m - 1) / m])


def test_entropic_init_raises_without_consistent_infoset():
    """An information set over histories with different leaf counts has no entropic policy."""
    from envs.toys import ToyGame
    # Root (seat 0) -> history 1 or 2, both in seat 1's one information set; below history 2
    # action 1 leads to a further node with two leaves, so the leaf counts are [1, 1] vs [1, 2].
    children = np.array([[1, 2], [-1, -2], [-3, 3], [-4, -5]])
    legal = np.ones((3, 2), bool)
    game = ToyGame(name="bad", children=children, history_infoset=np.array([0, 1, 1, 2]),
                   infoset_seat=np.array([0, 1, 0]), legal=legal, leaf_reward=np.zeros(5),
                   labels=tuple("abcde"), num_seats=2)
    with pytest.raises(ValueError, match="different leaf counts"):
        game.entropic_probs()
    with pytest.raises(ValueError, match="share their legal actions"):
        ToyGame(name="bad2", children=np.array([[1, 2], [-1, -2], [-3, -4]]),
                history_infoset=np.array([0, 1, 1]), infoset_seat=np.array([0, 1]),
                legal=np.array([[1, 1], [1, 0]], bool), leaf_reward=np.zeros(4),
                labels=tuple("abcd"), num_seats=2)


# ------------------------------------------------------------------------ two-player games
def test_matrix_game_payoffs_from_config():
    game = matrix_game(PAYOFF)
    t = game.trajectories()
    M = np.array(PAYOFF)
    for r, c in itertools.product(range(3), range(3)):
        k = r * 3 + c
        assert t.reward[k] == M[r, c]
        np.testing.assert_array_equal(t.action[k], [r, c])
        np.testing.assert_array_equal(t.seat[k], [0, 1])
    # The column player has one information set (it does not see the row).
    assert set(t.infoset[:, 1]) == {1}
    # Exact return of mixed policies = p M q.
    rng = np.random.default_rng(1)
    pa, pb = _random_probs(game, rng), _random_probs(game, rng)
    assert game.expected_return(pa) == pytest.approx(pa[0, :3] @ M @ pa[1, :3])
    # XP pairing: row of a with column of b.
    assert game.expected_return(game.compose(pa, pb)) == pytest.approx(pa[0, :3] @ M @ pb[1, :3])


@pytest.mark.parametrize("shape", [(2, 5), (5, 2), (2, 2)])
def test_matrix_game_any_shape(shape):
    rng = np.random.default_rng(2)
    M = rng.normal(size=shape)
    game = matrix_game(M.tolist())
    m, k = shape
    assert game.num_trajectories == m * k and game.num_actions == max(m, k)
    probs = _random_probs(game, rng)
    assert not probs[0, m:].any() and not probs[1, k:].any()  # padded actions are illegal
    assert game.expected_return(probs) == pytest.approx(probs[0, :m] @ M @ probs[1, :k])
    idx = game.sample(probs, 2000, rng)
    assert idx.min() >= 0 and idx.max() < m * k


@pytest.mark.parametrize("bad, words", [
    ([], "at least 2 rows"), ([[1.0, 2.0]], "at least 2 rows"), ([[1, 2], [3]], "same length"),
    ([[1], [2]], "same length >= 2"), ([[1, "x"], [2, 3]], "numbers"),
    ([[1, float("nan")], [2, 3]], "finite"),
])
def test_check_payoff_errors(bad, words):
    with pytest.raises(ValueError, match=words):
        check_payoff(bad)


def test_corridor_reward_rule():
    for E in (2, 3, 4):
        game = corridor(E)
        t = game.trajectories()
        for a, b in itertools.product(range(E), range(E)):
            k = a * E + b
            assert t.reward[k] == (1.0 if a == b else 0.0)
            assert t.infoset[k, 1] == 1 + a  # B sees A's move
        # B follows A: optimal for any A; B always exit 0: only when A goes to 0.
        follow = np.zeros((1 + E, E))
        follow[0] = 1 / E
        follow[1 + np.arange(E), np.arange(E)] = 1.0
        assert game.expected_return(follow) == pytest.approx(1.0)
        always0 = follow.copy()
        always0[1:] = 0
        always0[1:, 0] = 1.0
        assert game.expected_return(always0) == pytest.approx(1 / E)


# ------------------------------------------------------------------------------- sampling
@pytest.mark.parametrize("game", ALL_GAMES, ids=lambda g: f"{g.name}{g.num_trajectories}")
def test_sampling_matches_exact_probabilities(game):
    """Both samplers' frequencies match P(tau) within 5 standard errors sqrt(p(1-p)/N) (+1/N
    slack for p ~ 0): with K <= 16 cells a false alarm has probability < 1e-5."""
    rng = np.random.default_rng(3)
    probs = _random_probs(game, rng)
    p = game.trajectory_probs(probs)
    N = 40_000
    tol = 5 * np.sqrt(p * (1 - p) / N) + 1 / N
    walk = np.bincount(game.sample(probs, N, rng), minlength=len(p)) / N
    assert (np.abs(walk - p) <= tol).all(), (walk, p)
    lp = torch.log(torch.as_tensor(p))
    idx = sample_trajectories(lp, N, torch.Generator().manual_seed(0))
    agent = np.bincount(idx.numpy(), minlength=len(p)) / N
    assert (np.abs(agent - p) <= tol).all(), (agent, p)


def test_check_probs_errors():
    game = complete_tree()
    with pytest.raises(ValueError, match=r"expected shape \[I, A\] = \[15, 2\]"):
        game.sample(np.ones((3, 2)) / 2, 4, np.random.default_rng(0))
    bad = game.uniform_probs().copy()
    bad[0] = [0.7, 0.7]
    with pytest.raises(ValueError, match="sum to 1"):
        game.trajectory_probs(bad)


# ------------------------------------------------------------------------------ REINFORCE
@pytest.mark.parametrize("game", ALL_GAMES[:3], ids=lambda g: g.name)
@pytest.mark.parametrize("baseline", ["none", "leave_one_out"])
def test_reinforce_exact_weighting_equals_autograd_of_expected_return(game, baseline):
    spec = TableSpec.from_game(game)
    logits = torch.nn.Parameter(init_logits(game, (3,), "random", sigma=1.0,
                                            generator=torch.Generator().manual_seed(4)))
    log_p = trajectory_log_probs(step_log_probs(policy_log_probs(logits, spec.legal), spec), spec)
    J = expected_return(log_p, spec.reward).sum()
    (g_ref,) = torch.autograd.grad(J, logits, retain_graph=True)
    R = spec.reward.expand_as(log_p)
    loss, extras = reinforce_loss(log_p, R, weight=torch.exp(log_p), baseline=baseline)
    (g,) = torch.autograd.grad(loss.sum(), logits)
    torch.testing.assert_close(-g, g_ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(extras["return"], expected_return(log_p, spec.reward).detach())


def test_reinforce_leave_one_out_by_hand():
    log_p = torch.tensor([[-1.0, -2.0, -3.0]], requires_grad=True)
    R = torch.tensor([[1.0, 0.0, 0.5]])
    loss, _ = reinforce_loss(log_p, R)
    b = torch.tensor([0.25, 0.75, 0.5])  # mean of the other two returns
    want = -((R[0] - b) * log_p[0]).sum() / 3
    torch.testing.assert_close(loss[0], want)


def test_sampled_reinforce_is_unbiased():
    """Mean of many sampled leave-one-out gradients ~ the exact gradient (tolerance: 6 standard
    errors of the per-batch gradient estimate over 4000 batches)."""
    game = incomplete_tree(6)
    spec = TableSpec.from_game(game)
    logits = torch.nn.Parameter(init_logits(game, (), "random", sigma=0.5,
                                            generator=torch.Generator().manual_seed(5)))
    log_p = trajectory_log_probs(step_log_probs(policy_log_probs(logits, spec.legal), spec), spec)
    (g_ref,) = torch.autograd.grad(expected_return(log_p, spec.reward), logits, retain_graph=True)
    gen = torch.Generator().manual_seed(6)
    Nb, B = 4000, 8
    # One copy of the logits per batch, so one backward gives every batch's own gradient.
    copies = torch.nn.Parameter(logits.detach().expand(Nb, -1, -1).clone())  # [Nb, I, A]
    lp = trajectory_log_probs(step_log_probs(policy_log_probs(copies, spec.legal), spec), spec)
    idx = sample_trajectories(lp, B, gen)  # [Nb, B]
    loss, _ = reinforce_loss(lp.gather(-1, idx), spec.reward[idx])  # [Nb]
    (grads,) = torch.autograd.grad(loss.sum(), copies)  # [Nb, I, A]
    mean, se = -grads.mean(0), grads.std(0) / np.sqrt(Nb)
    assert ((mean - g_ref).abs() <= 6 * se + 1e-9).all()


def test_compose_seats_routes_gradients():
    game = matrix_game(PAYOFF)
    spec = TableSpec.from_game(game)
    a = torch.nn.Parameter(torch.randn(2, 3, dtype=torch.float64))
    b = torch.nn.Parameter(torch.randn(2, 3, dtype=torch.float64))
    lp = trajectory_log_probs(step_log_probs(
        policy_log_probs(compose_seats(a, b, spec), spec.legal), spec), spec)
    J = expected_return(lp, spec.reward)
    ga, gb = torch.autograd.grad(J, [a, b])
    assert (ga[1] == 0).all() and (gb[0] == 0).all()  # a plays rows only, b columns only
    pa, qb = torch.softmax(a[0], 0), torch.softmax(b[1], 0)
    torch.testing.assert_close(J, pa @ torch.tensor(PAYOFF, dtype=torch.float64) @ qb)


# ---------------------------------------------------------- vectorised TrajeDi surrogate
@pytest.mark.parametrize("estimator", ["tangent", "exact"])
@pytest.mark.parametrize("make", [complete_tree, lambda: incomplete_tree(6)], ids=["complete", "inc6"])
def test_population_trajedi_loss_equals_per_member_calls(estimator, make):
    """The stacked single call gives every member the gradient of its own
    trajedi_surrogate(..., member=i) call on its own samples (loop reference)."""
    game = make()
    spec = TableSpec.from_game(game)
    G, n, B, gamma = 3, 4, 5, 0.7
    logits = torch.nn.Parameter(init_logits(game, (G, n), "random", sigma=1.0,
                                            generator=torch.Generator().manual_seed(7)))
    step = step_log_probs(policy_log_probs(logits, spec.legal), spec)  # [G, n, K, T]
    idx = sample_trajectories(trajectory_log_probs(step, spec), B,
                              torch.Generator().manual_seed(8))  # [G, n, B]
    loss, extras = population_trajedi_loss(step, idx, spec.mask, gamma, estimator)
    (g_fast,) = torch.autograd.grad(loss, logits, retain_graph=True)
    ref = torch.zeros((), dtype=torch.float64)
    jsd_ref = torch.zeros(G, dtype=torch.float64)
    for g in range(G):
        for i in range(n):
            lp = step[g][:, idx[g, i]]  # [n, B, T] every member on member i's samples
            li, ex = trajedi_surrogate(lp, i, spec.mask[idx[g, i]], gamma, estimator=estimator)
            ref = ref + li
            jsd_ref[g] += ex["jsd"] / n
    (g_ref,) = torch.autograd.grad(ref, logits)
    torch.testing.assert_close(g_fast, g_ref, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(loss, ref, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(extras["jsd"], jsd_ref, rtol=1e-9, atol=1e-12)
