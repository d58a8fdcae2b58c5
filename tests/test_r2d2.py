"""The R2D2 network, its masks and softmax head, action selection, and the loss pieces.

References are plain Python loops and hand-computed numbers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from agents.losses import aux_loss, double_q_bootstrap, n_step_targets, sequence_priorities, td_loss
from agents.r2d2 import (
    ILLEGAL_Q,
    ExplorationConfig,
    NetworkConfig,
    RecurrentQNet,
    StackedQNets,
    network_from_snapshot,
    network_meta,
    per_game_epsilons,
    policy_log_probs,
    select_actions,
)
from pbt.base.config import ConfigError, from_dict
from pbt.base.core import Snapshot

SMALL = NetworkConfig(ff_hidden=16, ff_layers=1, lstm_hidden=12, lstm_layers=2)


def make_net(cfg: NetworkConfig = SMALL, D: int = 9, A: int = 6, H: int = 3, seed: int = 0):
    torch.manual_seed(seed)
    return RecurrentQNet(D, A, H, cfg)


def random_legal(gen: torch.Generator, shape, p: float = 0.5) -> torch.Tensor:
    """Random legal mask [..., A] with the no-op (last index) always legal, so no row is empty."""
    legal = torch.rand(shape, generator=gen) < p
    legal[..., -1] = True
    return legal


# ---------------------------------------------------------------- n-step targets


def n_step_reference(r, v, L, d, n):
    """Plain loop: sum_{k<n, t+k<L} d^k r[t+k] + [t+n<L] d^n v[t+n]."""
    out = []
    for t in range(L):
        g = sum(d ** k * r[t + k] for k in range(n) if t + k < L)
        if t + n < L:
            g += d ** n * v[t + n]
        out.append(g)
    return out


def test_n_step_targets_hand_computed():
    # rewards 1, 2, 3; bootstrap values 10, 20, 30; n = 2, discount 0.5; one padding step.
    r = torch.tensor([[1.0], [2.0], [3.0], [7.0]])    # [T=4, K=1]; the 7 is padding, ignored
    v = torch.tensor([[10.0], [20.0], [30.0], [40.0]])
    g = n_step_targets(r, v, torch.tensor([3]), discount=0.5, n_step=2)
    # G0 = 1 + 0.5 * 2 + 0.25 * 30; G1 = 2 + 0.5 * 3 (s_3 is terminal); G2 = 3.
    assert g[:3, 0].tolist() == [9.5, 3.5, 3.0]


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_n_step_targets_match_loop(n):
    rng = np.random.default_rng(n)
    T, K, d = 9, 6, 0.9
    lengths = rng.integers(1, T + 1, size=K)
    r = rng.normal(size=(T, K))
    v = rng.normal(size=(T, K))
    g = n_step_targets(torch.tensor(r), torch.tensor(v), torch.tensor(lengths), d, n).numpy()
    for k in range(K):
        L = int(lengths[k])
        np.testing.assert_allclose(g[:L, k], n_step_reference(r[:, k], v[:, k], L, d, n), rtol=1e-12)


def test_n_step_target_ignores_padding_values():
    r = torch.tensor([[1.0], [1.0], [5.0], [5.0]])
    v = torch.tensor([[0.0], [0.0], [9.0], [9.0]])
    g1 = n_step_targets(r, v, torch.tensor([2]), 1.0, 3)
    g2 = n_step_targets(r * torch.tensor([[1.0], [1.0], [0.0], [-3.0]]), v * 0, torch.tensor([2]), 1.0, 3)
    assert torch.equal(g1[:2], g2[:2]) and g1[:2, 0].tolist() == [2.0, 1.0]


def test_double_q_uses_online_argmax_and_target_value():
    q_on = torch.tensor([[[1.0, 5.0, 2.0]]])    # online argmax: action 1
    q_tg = torch.tensor([[[100.0, 3.0, 50.0]]])  # target's own max would be action 0
    assert double_q_bootstrap(q_on, q_tg).item() == 3.0


def test_target_argmax_never_picks_illegal_move():
    net = make_net()
    with torch.no_grad():
        net.adv.bias[0] = 1e6  # action 0 would dominate if it were not masked
    gen = torch.Generator().manual_seed(1)
    obs = torch.rand(5, 4, 9, generator=gen)
    legal = random_legal(gen, (5, 4, 6))
    legal[..., 0] = False
    q, _, _ = net(obs, legal)
    q_tg, _, _ = make_net(seed=3)(obs, legal)
    a_star = q.argmax(-1)
    assert legal.gather(-1, a_star[..., None]).all()
    assert (double_q_bootstrap(q, q_tg) > ILLEGAL_Q / 2).all()


# ---------------------------------------------------------------- TD, priorities, aux


def test_td_loss_huber_hand_computed():
    q = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]], requires_grad=True)  # [T=3, K=2]
    target = torch.tensor([[0.5, 2.0], [-3.0, 1.0], [9.0, 9.0]])
    mask = torch.tensor([[True, True], [True, False], [False, False]])
    w = torch.tensor([1.0, 0.5])
    loss, ex = td_loss(q, target, mask, w)
    # seq 0: huber(0.5) + huber(3) = 0.125 + 2.5; seq 1: huber(2) = 1.5, weighted 0.5.
    assert loss.item() == pytest.approx((2.625 + 0.75) / 2)
    assert ex["td_abs"].tolist() == [[0.5, 2.0], [3.0, 0.0], [0.0, 0.0]]
    loss.backward()
    assert q.grad[2].abs().sum() == 0 and q.grad[1, 1] == 0


def test_priority_formula_hand_computed():
    td = torch.tensor([[1.0, 4.0], [3.0, 8.0], [7.0, 0.0]])  # [T=3, K=2]
    mask = torch.tensor([[True, True], [True, False], [False, False]])
    p = sequence_priorities(td, mask, eta=0.9)
    # seq 0: valid 1, 3 -> 0.9 * 3 + 0.1 * 2; seq 1: valid 4 -> 4.
    assert p.tolist() == pytest.approx([2.9, 4.0])


def test_aux_loss_hand_computed():
    logits = torch.zeros(2, 1, 2, 3)        # uniform: CE = log 3 everywhere
    logits[0, 0, 0] = torch.tensor([0.0, 0.0, 2.0])
    target = torch.tensor([[[2, 0]], [[1, 1]]])
    mask = torch.tensor([[[True, True]], [[True, False]]])
    loss, ex = aux_loss(logits, target, mask)
    ce_peak = -math.log(math.exp(2) / (2 + math.exp(2)))
    # step 0: mean(ce_peak, log 3); step 1: log 3; summed over steps, one sequence.
    assert loss.item() == pytest.approx((ce_peak + math.log(3)) / 2 + math.log(3), rel=1e-6)
    # argmax: slot (0,0) -> class 2 right; uniform slots -> class 0: right for target 0 only.
    assert ex["aux_acc"] == pytest.approx(2 / 3) and ex["aux_count"] == 3


# ---------------------------------------------------------------- network and masks


def test_dueling_mean_over_legal_moves_only():
    net = make_net()
    gen = torch.Generator().manual_seed(2)
    obs = torch.rand(4, 3, 9, generator=gen)
    legal = random_legal(gen, (4, 3, 6))
    q, _, _ = net(obs, legal)
    with torch.no_grad():
        x = torch.relu(net.ff[0](obs))
        z, _ = net.lstm(x)
        adv, val = net.adv(z), net.value(z)
    for t in range(4):
        for b in range(3):
            idx = legal[t, b].nonzero().flatten()
            expect = val[t, b, 0] + adv[t, b, idx] - adv[t, b, idx].mean()
            torch.testing.assert_close(q[t, b, idx], expect)
            assert (q[t, b, ~legal[t, b]] == ILLEGAL_Q).all()
    # Moving move k's advantage changes nothing where k is illegal (and does where it is legal).
    k = int((~legal[0, 0]).nonzero()[0])
    with torch.no_grad():
        net.adv.bias[k] += 50.0
    q2, _, _ = net(obs, legal)
    rows = ~legal[..., k]  # [T, B] steps where k is illegal
    assert torch.equal(q2[rows], q[rows])
    if (~rows).any():
        assert not torch.allclose(q2[~rows], q[~rows])


def test_all_padding_steps_have_no_nan():
    net = make_net(NetworkConfig(8, 2, 8, 1, dueling=True, aux=True))
    T, B, A = 6, 2, 6
    obs = torch.zeros(T, B, 9)
    legal = torch.zeros(T, B, A, dtype=torch.bool)
    legal[..., -1] = True  # padding: only the no-op
    q, aux, _ = net(obs, legal)
    logp = policy_log_probs(q, legal, 0.5)
    (q[..., -1].sum() + aux.sum() + logp[..., -1].sum()).backward()
    assert torch.isfinite(q).all() and torch.isfinite(logp).all() and torch.isfinite(aux).all()
    assert (logp[..., -1] == 0).all()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_softmax_head_zero_on_illegal_and_exact_on_legal():
    gen = torch.Generator().manual_seed(4)
    q = torch.randn(50, 7, generator=gen, dtype=torch.float64) * 5
    legal = random_legal(gen, (50, 7), p=0.4)
    for temp in (0.1, 1.0, 3.0):
        logp = policy_log_probs(q, legal, temp)
        assert (logp.exp()[~legal] == 0).all()
        for b in range(50):
            idx = legal[b].nonzero().flatten()
            torch.testing.assert_close(logp[b, idx], torch.log_softmax(q[b, idx] / temp, -1))


def test_step_matches_forward_and_reset_state():
    net = make_net()
    gen = torch.Generator().manual_seed(5)
    obs = torch.rand(5, 4, 9, generator=gen)
    legal = random_legal(gen, (5, 4, 6))
    q_seq, _, _ = net(obs, legal)
    state = net.initial_state(4)
    for t in range(5):
        q, state = net.step(obs[t], legal[t], state)
        torch.testing.assert_close(q, q_seq[t].detach())
    reset = torch.tensor([True, False, True, False])
    h, c = RecurrentQNet.reset_state(state, reset)
    assert (h[:, reset] == 0).all() and (c[:, reset] == 0).all()
    assert torch.equal(h[:, ~reset], state[0][:, ~reset])


@pytest.mark.parametrize("cfg", [NetworkConfig(10, 2, 8, 2, dueling=True),
                                 NetworkConfig(10, 1, 8, 1, dueling=False, aux=False)])
def test_stacked_nets_match_each_net(cfg):
    nets = [make_net(cfg, seed=s) for s in range(3)]
    gen = torch.Generator().manual_seed(6)
    obs = (torch.rand(7, 5, 9, generator=gen) < 0.3).to(torch.uint8)
    legal = random_legal(gen, (7, 5, 6))
    q_all = StackedQNets(nets).forward(obs, legal)
    for k, net in enumerate(nets):
        torch.testing.assert_close(q_all[k], net(obs, legal)[0].detach(), rtol=1e-5, atol=1e-5)


def test_snapshot_round_trip_and_bad_shapes():
    net = make_net()
    snap = Snapshot(policy_id=1, version=7, weights=net.state_dict(), meta=network_meta(net))
    net2 = network_from_snapshot(snap)
    obs, legal = torch.rand(3, 2, 9), torch.ones(3, 2, 6, dtype=torch.bool)
    assert torch.equal(net(obs, legal)[0], net2(obs, legal)[0])
    with pytest.raises(ValueError, match=r"obs: expected shape \[\?, \?, 9\]"):
        net(torch.rand(3, 2, 8), legal)
    with pytest.raises(ValueError, match="legal: expected dtype bool"):
        net(obs, legal.float())


def test_network_config_validated():
    with pytest.raises(ConfigError, match="lstm_layers"):
        from_dict(NetworkConfig, {"lstm_layers": 0})
    with pytest.raises(ConfigError, match="act_temperature"):
        ExplorationConfig(act_temperature=0.0)


# ---------------------------------------------------------------- acting


def test_per_game_epsilons_ape_x_schedule():
    cfg = ExplorationConfig(mode="epsilon", eps_base=0.4, eps_alpha=7.0)
    np.testing.assert_allclose(per_game_epsilons(3, cfg), [0.4, 0.4 ** 4.5, 0.4 ** 8], rtol=1e-6)
    np.testing.assert_allclose(per_game_epsilons(1, cfg), [0.4], rtol=1e-6)
    assert (per_game_epsilons(4, ExplorationConfig(mode="boltzmann")) == 0).all()


@pytest.mark.parametrize("mode", ["epsilon", "boltzmann", "greedy"])
def test_select_actions_never_illegal(mode):
    gen = torch.Generator().manual_seed(7)
    B, A = 400, 8
    legal = random_legal(gen, (B, A), p=0.3)
    q = torch.randn(B, A, generator=gen)
    q[~legal] = 1e4  # raw, unmasked Q: illegal moves look best
    eps = torch.ones(B) * 0.5
    cfg = ExplorationConfig(mode=mode, act_temperature=100.0)
    for _ in range(20):
        a, logp = select_actions(q, legal, eps, cfg, gen)
        assert legal.gather(1, a[:, None]).all()
        assert torch.isfinite(logp).all() and (logp <= 1e-6).all()


def test_epsilon_log_mu_hand_computed():
    q = torch.tensor([[1.0, 3.0, 2.0, 0.0]] * 2)
    legal = torch.tensor([[True, True, True, False]] * 2)
    gen = torch.Generator().manual_seed(0)
    cfg = ExplorationConfig(mode="epsilon")
    a, logp = select_actions(q, legal, torch.tensor([0.0, 0.0]), cfg, gen)  # always greedy
    assert a.tolist() == [1, 1] and logp.tolist() == [0.0, 0.0]
    seen = {}
    for _ in range(50):
        a, logp = select_actions(q, legal, torch.tensor([0.3, 0.3]), cfg, gen)
        for ai, li in zip(a.tolist(), logp.tolist(), strict=True):
            seen[ai] = li
    # 3 legal moves, eps 0.3: greedy (1) has 0.7 + 0.1, the others 0.1 each.
    assert set(seen) == {0, 1, 2}
    assert seen[1] == pytest.approx(math.log(0.8)) and seen[0] == pytest.approx(math.log(0.1))
    assert seen[2] == pytest.approx(math.log(0.1))


@pytest.mark.parametrize("mode", ["epsilon", "boltzmann"])
def test_log_mu_matches_empirical_frequencies(mode):
    # N draws of one row: each frequency has std sqrt(p (1 - p) / N) <= 0.5 / sqrt(N) = 0.0025;
    # 5 std (0.0125) keeps the false-failure rate negligible with the fixed seed.
    N = 40000
    q = torch.tensor([[0.5, 2.0, 1.0, -1.0, 9.0]]).expand(N, 5)
    legal = torch.tensor([[True, True, True, True, False]]).expand(N, 5)
    cfg = ExplorationConfig(mode=mode, act_temperature=0.7)
    gen = torch.Generator().manual_seed(11)
    a, logp = select_actions(q, legal, torch.full((N,), 0.4), cfg, gen)
    freq = torch.bincount(a, minlength=5).double() / N
    probs = torch.zeros(5, dtype=torch.float64)
    for k in range(5):
        hit = a == k
        if hit.any():
            probs[k] = logp[hit][0].double().exp()
            assert torch.allclose(logp[hit], logp[hit][0])  # same move, same log mu
    if mode == "boltzmann":
        expect = torch.softmax(torch.tensor([0.5, 2.0, 1.0, -1.0]) / 0.7, -1).double()
        torch.testing.assert_close(probs[:4], expect, rtol=1e-5, atol=1e-6)
    else:
        torch.testing.assert_close(probs[:4], torch.tensor([0.1, 0.7, 0.1, 0.1], dtype=torch.float64),
                                   rtol=1e-6, atol=1e-6)
    assert freq[4] == 0
    assert (freq[:4] - probs[:4]).abs().max() < 0.0125


def test_select_actions_rejects_bad_input():
    gen = torch.Generator().manual_seed(0)
    cfg = ExplorationConfig()
    q = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="rows \\[1\\] have no legal move"):
        select_actions(q, torch.tensor([[True, False, False], [False, False, False]]), None, cfg, gen)
    with pytest.raises(ValueError, match="eps: required"):
        select_actions(q, torch.ones(2, 3, dtype=torch.bool), None, cfg, gen)
    with pytest.raises(ValueError, match=r"eps: expected shape \[2\]"):
        select_actions(q, torch.ones(2, 3, dtype=torch.bool), torch.zeros(3), cfg, gen)
