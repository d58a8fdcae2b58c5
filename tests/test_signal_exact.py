"""pbt.signal_exact: exact figures of networks on the signalling game, against plain loops.

The batched enumeration (every trajectory in one env, moves forced) is checked against a
one-game-at-a-time loop, the greedy SP against greedy play of every deal, and the JSD against
its definition's limits. Small random networks (no training), 2 rounds of 3 cards.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agents.config import NetworkConfig
from agents.r2d2 import RecurrentQNet, policy_log_probs
from envs.signal_game import SignalGameConfig, SignalGameVecEnv
from pbt import eq7
from pbt import signal_exact as sx

CFG = SignalGameConfig(rounds=2, num_cards=3)
TEMP = 0.5  # away from 1, so a temperature left out of a path would show


def _net(seed: int) -> RecurrentQNet:
    env = SignalGameVecEnv(CFG, 1, seed=0)
    torch.manual_seed(seed)
    net = RecurrentQNet(env.obs_dim, env.num_actions, env.hand_size,
                        NetworkConfig(ff_hidden=16, ff_layers=1, lstm_hidden=16, lstm_layers=1))
    with torch.no_grad():  # larger weights than the init, so policies are far from uniform
        for p in net.parameters():
            p.mul_(4.0)
    net.eval()
    return net


def _one_game_logs(net: RecurrentQNet, cards: np.ndarray, moves: np.ndarray) -> list[float]:
    """The reference: one game, one env slot, a plain loop over its moves."""
    env = SignalGameVecEnv(CFG, 1, seed=0)
    out = env.reset_with_cards(cards[None, :])
    states = [net.initial_state(1), net.initial_state(1)]
    logs = []
    for m in moves:
        acting = int(out.acting[0])
        for s in (0, 1):
            q, states[s] = net.step(torch.as_tensor(out.obs[:, s]), torch.as_tensor(out.legal[:, s]),
                                    states[s])
            if s == acting:
                lp = policy_log_probs(q, torch.as_tensor(out.legal[:, s]), TEMP)
                logs.append(float(lp[0, int(m)]))
        act = np.full((1, 2), env.noop)
        act[0, acting] = int(m)
        out = env.step(act)
    assert bool(out.done[0])
    return logs


def test_batched_logs_match_one_game_at_a_time():
    game = sx.enum_game(CFG)
    net = _net(1)
    lp, _ = sx.member_logs(net, CFG, game, TEMP)
    cards = sx.trajectory_cards(game, CFG.rounds)
    rng = np.random.default_rng(0)
    for k in rng.choice(game.mask.shape[0], size=40, replace=False):
        ref = _one_game_logs(net, cards[k], game.action[k])
        np.testing.assert_allclose(lp[k], ref, rtol=0, atol=1e-5)


def test_trajectory_probabilities_sum_to_one():
    # every move sequence the env allows is in the table once: P(tau | pi) sums to 1 for any net
    game = sx.enum_game(CFG)
    lp, _ = sx.member_logs(_net(2), CFG, game, TEMP)
    assert game.mask.shape[0] == 9 * (4 * 3) ** 2
    assert math.isclose(float(game.env_prob @ np.exp(lp.sum(axis=1))), 1.0, abs_tol=1e-9)


def test_greedy_sp_is_greedy_play_of_every_deal():
    net = _net(3)
    fig = sx.figures([net, _net(4)], CFG, TEMP, gamma=0.5)
    deals = np.array([(a, b) for a in range(3) for b in range(3)])  # each deal has chance 1/9
    env = SignalGameVecEnv(CFG, len(deals), seed=0)
    out = env.reset_with_cards(deals)
    states = [net.initial_state(len(deals)), net.initial_state(len(deals))]
    total = np.zeros(len(deals))
    for _ in range(2 * CFG.rounds):
        act = np.full((len(deals), 2), env.noop)
        for s in (0, 1):
            legal = torch.as_tensor(out.legal[:, s])
            q, states[s] = net.step(torch.as_tensor(out.obs[:, s]), legal, states[s])
            best = q.masked_fill(~legal, -math.inf).argmax(dim=1).numpy()
            mine = out.acting == s
            act[mine, s] = best[mine]
        out = env.step(act)
        total += out.reward
    assert out.done.all()
    assert math.isclose(fig.greedy_sp[0], float(total.mean()), abs_tol=1e-9)


def _jsd_loop(lp: np.ndarray, env_prob: np.ndarray, gamma: float) -> float:
    """eq. 5 by plain loops over members, trajectories and steps (all of length T here):
    log delta_j,t = sum_t' gamma^|t - t'| log p_j,t', against the members' mean delta."""
    n, K, T = lp.shape
    total = 0.0
    for i in range(n):
        for k in range(K):
            term = 0.0
            for t in range(T):
                ld = [sum((gamma ** abs(t - u) if t != u else 1.0) * lp[j, k, u] for u in range(T))
                      for j in range(n)]
                term += ld[i] - math.log(sum(math.exp(x) for x in ld) / n)
            total += env_prob[k] * math.exp(lp[i, k].sum()) * term / T
    return total / n


def test_jsd_matches_a_plain_loop_and_its_limits():
    nets = [_net(5), _net(6)]
    game = sx.enum_game(CFG)
    lp = np.stack([sx.member_logs(net, CFG, game, TEMP)[0] for net in nets])
    fig = sx.figures(nets, CFG, TEMP, gamma=0.5)
    assert fig.jsd > 0.01  # two random networks differ
    assert math.isclose(fig.jsd, _jsd_loop(lp, game.env_prob, 0.5), rel_tol=1e-9)
    assert abs(sx.figures([nets[0], nets[0]], CFG, TEMP, gamma=0.5).jsd) < 1e-9
    # two deterministic codes that differ on every card: disjoint trajectories, JSD = log 2
    cands = {c.name: c.probs for c in eq7.signal_candidates(game)}
    assert math.isclose(eq7.jsd_gamma(game, [cands["code123"], cands["code231"]], 0.0),
                        math.log(2), rel_tol=1e-9)


def test_reset_with_cards_does_not_draw_and_checks_its_input():
    a, b = SignalGameVecEnv(CFG, 2, seed=7), SignalGameVecEnv(CFG, 2, seed=7)
    out = a.reset_with_cards(np.array([[2, 0], [1, 1]]))
    sec = a.sections["card"]
    assert out.obs[0, 0, sec].argmax() == 2 and out.obs[1, 0, sec].argmax() == 1  # round 0's sender is seat 0
    for _ in range(2 * CFG.rounds):  # play both games out: the next games are a's first draws
        act = np.full((2, 2), a.noop)
        act[np.arange(2), out.acting] = out.legal[np.arange(2), out.acting].argmax(1)  # first legal
        out = a.step(act)
    assert out.done.all()
    np.testing.assert_array_equal(out.obs, b.reset().obs)
    with pytest.raises(ValueError, match="shape"):
        a.reset_with_cards(np.zeros((3, 2), np.int64))
    with pytest.raises(ValueError, match=r"in \[0, 3\)"):
        a.reset_with_cards(np.array([[0, 3], [0, 0]]))


def test_other_play_and_other_games_are_refused():
    with pytest.raises(sx.SignalExactError, match="other_play"):
        sx.enum_game(SignalGameConfig(other_play=True))
    with pytest.raises(sx.SignalExactError, match="signalling game"):
        sx.enum_game(object())
