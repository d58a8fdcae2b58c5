"""TrajeDi maths against slow references on small enumerable game trees.

References: plain Python loops over trajectories and steps (math.log, no vectorisation), a
recursive walk of the tree for the action-level form of JSD_0, entropies of the enumerated
trajectory distributions for JSD_1, and autograd of the exact enumerated objectives for the
gradient estimators. Gradient comparisons run in float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch

from pbt.base.trajedi import (
    action_kernel_matrix,
    divergence_terms,
    jsd_gamma_exact,
    jsd_gamma_mc,
    jsd_gamma_tangent_exact,
    log_kernel,
    trajedi_surrogate,
)

F64 = torch.float64
GAMMAS = [0.0, 0.3, 0.5, 1.0]


# --------------------------------------------------------------------------------------------
# Enumerable trees. A spec is None (leaf), ("d", [child per action]) (decision node) or
# ("c", [(prob, child), ...]) (chance node: the environment factor epsilon(tau)).


@dataclass
class Tree:
    node: torch.Tensor     # [K, T] long: decision-node id at step t (0 where masked)
    action: torch.Tensor   # [K, T] long
    mask: torch.Tensor     # [K, T] bool
    log_env: torch.Tensor  # [K] float64 log epsilon(tau_k)
    num_nodes: int
    arity: int
    spec: tuple            # annotated spec: ("d", id, children) / ("c", None, [(q, child)])
    paths: list            # per trajectory: ([(node, action), ...], epsilon)


def build_tree(spec, arity: int = 2) -> Tree:
    counter = [0]

    def annotate(s):
        if s is None:
            return None
        if s[0] == "d":
            assert len(s[1]) == arity
            nid = counter[0]
            counter[0] += 1
            return ("d", nid, [annotate(c) for c in s[1]])
        return ("c", None, [(q, annotate(c)) for q, c in s[1]])

    ann = annotate(spec)
    paths = []

    def walk(s, steps, env):
        if s is None:
            paths.append((steps, env))
        elif s[0] == "d":
            for a, c in enumerate(s[2]):
                walk(c, steps + [(s[1], a)], env)
        else:
            for q, c in s[2]:
                walk(c, steps, env * q)

    walk(ann, [], 1.0)
    K, T = len(paths), max(len(p) for p, _ in paths)
    node = torch.zeros(K, T, dtype=torch.long)
    action = torch.zeros(K, T, dtype=torch.long)
    mask = torch.zeros(K, T, dtype=torch.bool)
    for k, (steps, _) in enumerate(paths):
        for t, (d, a) in enumerate(steps):
            node[k, t], action[k, t], mask[k, t] = d, a, True
    log_env = torch.tensor([math.log(e) for _, e in paths], dtype=F64)
    return Tree(node, action, mask, log_env, counter[0], arity, ann, paths)


def full_spec(depth: int, arity: int = 2):
    return None if depth == 0 else ("d", [full_spec(depth - 1, arity) for _ in range(arity)])


# Fixed T = 3 behind a chance root: every trajectory has 3 action steps, epsilon in {0.3, 0.7}.
FIXED_CHANCE = ("c", [(0.3, full_spec(3)), (0.7, full_spec(3))])
# Variable T in {1, 2, 3, 4} with a chance node.
VAR_CHANCE = ("d", [
    None,
    ("c", [(0.25, ("d", [None, ("d", [None, None])])),
           (0.75, ("d", [("d", [("d", [None, None]), None]), None]))]),
])
# Variable T in {2, 3, 4}, deterministic environment.
VAR_DET = ("d", [("d", [None, ("d", [None, None])]),
                 ("d", [("d", [("d", [None, None]), None]), None])])

TREES = {
    "depth4": (full_spec(4), False),
    "fixed_chance": (FIXED_CHANCE, True),
    "var_det": (VAR_DET, False),
    "var_chance": (VAR_CHANCE, True),
}


def make_thetas(tree: Tree, n: int, seed: int, scale: float = 1.0, grad: bool = True):
    g = torch.Generator().manual_seed(seed)
    return [(scale * torch.randn(tree.num_nodes, tree.arity, generator=g, dtype=F64))
            .requires_grad_(grad) for _ in range(n)]


def tree_logp(tree: Tree, thetas) -> torch.Tensor:
    """[n, K, T] tabular-softmax log-probabilities of the taken actions, 0 where masked."""
    lsm = torch.stack([torch.log_softmax(th, -1) for th in thetas])  # [n, nodes, A]
    return torch.where(tree.mask, lsm[:, tree.node, tree.action], 0.0)


def probs_list(thetas):
    return [torch.softmax(th.detach(), -1).tolist() for th in thetas]


def traj_probs(tree: Tree, logp: torch.Tensor, member: int) -> torch.Tensor:
    """[K] P(tau_k | pi_member) = epsilon * pi(tau), detached."""
    return torch.exp(tree.log_env + logp[member].detach().sum(-1))


# --------------------------------------------------------------------------------------------
# Slow references.


def brute_jsd(tree: Tree, probs, gamma: float, use_env: bool = True) -> float:
    n = len(probs)
    total = 0.0
    for i in range(n):
        for steps, env in tree.paths:
            T = len(steps)
            p_traj = env if use_env else 1.0
            for d, a in steps:
                p_traj *= probs[i][d][a]
            inner = 0.0
            for t in range(T):
                log_delta = []
                for j in range(n):
                    s = 0.0
                    for tp, (d, a) in enumerate(steps):
                        s += gamma ** abs(t - tp) * math.log(probs[j][d][a])
                    log_delta.append(s)
                delta_hat = sum(math.exp(v) for v in log_delta) / n
                inner += log_delta[i] - math.log(delta_hat)
            total += p_traj * inner / T
    return total / n


def action_level_jsd0(tree: Tree, probs) -> float:
    """(1/n) sum_i E_{pi_i}[(1/T) sum_t log(pi_i(a_t)/pi_tilde(a_t))], by recursion on the tree."""
    n = len(probs)

    def rec(s, i, prob, acc, T):
        if s is None:
            return prob * acc / T
        if s[0] == "c":
            return sum(rec(c, i, prob * q, acc, T) for q, c in s[2])
        d, out = s[1], 0.0
        for a, c in enumerate(s[2]):
            p = probs[i][d][a]
            p_tilde = sum(probs[j][d][a] for j in range(n)) / n
            out += rec(c, i, prob * p, acc + math.log(p / p_tilde), T + 1)
        return out

    return sum(rec(tree.spec, i, 1.0, 0.0, 0) for i in range(n)) / n


# --------------------------------------------------------------------------------------------
# Kernels.


def test_action_kernel_matrix_entries():
    assert torch.equal(action_kernel_matrix(5, 0.0, dtype=F64), torch.eye(5, dtype=F64))
    assert torch.equal(action_kernel_matrix(4, 1.0), torch.ones(4, 4))
    K = action_kernel_matrix(6, 0.3, dtype=F64)
    for t in range(6):
        for tp in range(6):
            assert K[t, tp].item() == pytest.approx(0.3 ** abs(t - tp), rel=1e-15)


@pytest.mark.parametrize("gamma", GAMMAS)
def test_log_kernel_against_loop_ignores_masked_values(gamma):
    g = torch.Generator().manual_seed(0)
    logp = -torch.rand(3, 4, 7, generator=g, dtype=F64) * 3  # [n, B, T]
    lengths = [7, 3, 1, 5]
    mask = torch.arange(7)[None, :] < torch.tensor(lengths)[:, None]  # [B, T]
    dirty = torch.where(mask, logp, float("nan"))  # garbage at masked steps must not leak
    out = log_kernel(dirty, mask, gamma)
    for j in range(3):
        for b, L in enumerate(lengths):
            for t in range(7):
                want = sum(gamma ** abs(t - tp) * logp[j, b, tp].item() for tp in range(L)) \
                    if t < L else 0.0
                assert out[j, b, t].item() == pytest.approx(want, rel=1e-12, abs=1e-12)


# --------------------------------------------------------------------------------------------
# Exact JSD_gamma values.


@pytest.mark.parametrize("gamma", GAMMAS)
@pytest.mark.parametrize("tree_name", list(TREES))
def test_jsd_exact_matches_brute_force(tree_name, gamma):
    spec, has_env = TREES[tree_name]
    tree = build_tree(spec)
    thetas = make_thetas(tree, 3, seed=1, grad=False)
    logp = tree_logp(tree, thetas)
    got = jsd_gamma_exact(logp, tree.mask, gamma, tree.log_env if has_env else None)
    want = brute_jsd(tree, probs_list(thetas), gamma, use_env=has_env)
    assert got.item() == pytest.approx(want, rel=1e-10, abs=1e-13)
    assert want > 1e-3  # random policies differ: the comparison is not 0 == 0


def test_jsd_log_env_weights_the_expectation():
    tree = build_tree(FIXED_CHANCE)
    logp = tree_logp(tree, make_thetas(tree, 2, seed=2, grad=False))
    with_env = jsd_gamma_exact(logp, tree.mask, 0.5, tree.log_env)
    without = jsd_gamma_exact(logp, tree.mask, 0.5)  # ignores the 0.3/0.7 chance factor
    # Without epsilon each policy's P sums to 2 (two chance branches), so the value differs.
    assert abs(with_env.item() - without.item()) > 1e-3


@pytest.mark.parametrize("tree_name", list(TREES))
def test_gamma1_is_trajectory_jsd(tree_name):
    spec, _ = TREES[tree_name]
    tree = build_tree(spec)
    logp = tree_logp(tree, make_thetas(tree, 3, seed=3, grad=False))
    P = torch.exp(tree.log_env + logp.sum(-1))  # [n, K] trajectory distributions
    assert torch.allclose(P.sum(-1), torch.ones(3, dtype=F64))

    def H(p):
        return -(p * p.log()).sum(-1)

    want = H(P.mean(0)) - H(P).mean()
    got = jsd_gamma_exact(logp, tree.mask, 1.0, tree.log_env)
    assert got.item() == pytest.approx(want.item(), rel=1e-10)


@pytest.mark.parametrize("tree_name", list(TREES))
def test_gamma0_is_action_level_kl_to_the_mean(tree_name):
    spec, _ = TREES[tree_name]
    tree = build_tree(spec)
    thetas = make_thetas(tree, 3, seed=4, grad=False)
    got = jsd_gamma_exact(tree_logp(tree, thetas), tree.mask, 0.0, tree.log_env)
    assert got.item() == pytest.approx(action_level_jsd0(tree, probs_list(thetas)), rel=1e-10)


@pytest.mark.parametrize("n", [2, 3, 5])
def test_bounds_and_tangent_lower_bound(n):
    for tree_name, (spec, _) in TREES.items():
        tree = build_tree(spec)
        for seed, scale in [(10, 0.5), (11, 2.0), (12, 6.0)]:  # peaked populations included
            logp = tree_logp(tree, make_thetas(tree, n, seed=seed, scale=scale, grad=False))
            for gamma in GAMMAS:
                jsd = jsd_gamma_exact(logp, tree.mask, gamma, tree.log_env).item()
                tan = jsd_gamma_tangent_exact(logp, tree.mask, gamma, tree.log_env).item()
                assert -1e-12 <= jsd <= math.log(n) + 1e-12, (tree_name, seed, gamma, jsd)
                assert tan <= jsd + 1e-12, (tree_name, seed, gamma, tan, jsd)


@pytest.mark.parametrize("gamma", GAMMAS)
def test_identical_policies_give_zero(gamma):
    tree = build_tree(VAR_CHANCE)
    theta = make_thetas(tree, 1, seed=5, grad=False)[0]
    logp = tree_logp(tree, [theta, theta, theta])
    assert abs(jsd_gamma_exact(logp, tree.mask, gamma, tree.log_env).item()) < 1e-13
    # and the tangent bound is strictly below (n delta_hat = 3 delta != 1 in general)
    assert jsd_gamma_tangent_exact(logp, tree.mask, gamma, tree.log_env).item() < 0


@pytest.mark.parametrize("gamma", GAMMAS)
@pytest.mark.parametrize("n,arity,depth", [(2, 2, 3), (3, 3, 2)])
def test_disjoint_deterministic_policies_give_log_n(gamma, n, arity, depth):
    # member j always plays action j: on j's trajectories every other member has p = 0 at
    # every step, so log 0 = -inf appears in the input (and must not give NaN).
    tree = build_tree(("c", [(0.4, full_spec(depth, arity)), (0.6, full_spec(depth, arity))]),
                      arity)
    probs = torch.zeros(n, tree.num_nodes, arity, dtype=F64)
    for j in range(n):
        probs[j, :, j] = 1.0
    logp = torch.where(tree.mask, probs.log()[:, tree.node, tree.action], 0.0)
    got = jsd_gamma_exact(logp, tree.mask, gamma, tree.log_env)
    assert got.item() == pytest.approx(math.log(n), rel=1e-12)


# --------------------------------------------------------------------------------------------
# Monte-Carlo estimate.


def sample_indices(P: torch.Tensor, M: int, seed: int) -> torch.Tensor:
    """[n, M] trajectory indices, row i drawn from P(tau | pi_i) (equivalent to rolling out)."""
    g = torch.Generator().manual_seed(seed)
    return torch.stack([torch.multinomial(p, M, replacement=True, generator=g) for p in P])


@pytest.mark.parametrize("gamma", [0.0, 0.5, 1.0])
def test_jsd_mc_converges_to_exact(gamma):
    tree = build_tree(VAR_CHANCE)
    n, M = 3, 4000
    logp_all = tree_logp(tree, make_thetas(tree, n, seed=6, grad=False))  # [n, K, T]
    exact = jsd_gamma_exact(logp_all, tree.mask, gamma, tree.log_env).item()
    idx = sample_indices(torch.exp(tree.log_env + logp_all.sum(-1)), M, seed=7)  # [n, M]
    logp = torch.stack([logp_all[:, idx[i]] for i in range(n)])  # [n(i), n(j), M, T]
    mask = tree.mask[idx]  # [n, M, T]
    mc = jsd_gamma_mc(logp, mask, gamma).item()
    # mc = (1/n) sum_i mean_m g_i,m with g_i,m iid per member, so its standard error is
    # se = sqrt(sum_i s_i^2 / M) / n (s_i the sample std of member i's per-trajectory terms).
    # 4 se bounds a CLT deviation with two-sided probability ~6e-5 (and the seed is fixed).
    g_own = torch.stack([divergence_terms(logp[i], mask[i], gamma)[i] for i in range(n)])
    se = math.sqrt((g_own.var(dim=1) / M).sum().item()) / n
    assert abs(mc - exact) < 4 * se
    assert 4 * se < 0.2 * exact  # the tolerance is tight enough to mean something


def test_jsd_mc_with_exact_importance_weights_is_exact():
    tree = build_tree(VAR_CHANCE)
    n = 3
    logp_all = tree_logp(tree, make_thetas(tree, n, seed=8, grad=False))
    K = logp_all.shape[1]
    P = torch.exp(tree.log_env + logp_all.sum(-1))  # [n, K]
    logp = logp_all[None].expand(n, n, K, -1)  # every member "sampled" all K trajectories
    mask = tree.mask[None].expand(n, K, -1)
    exact = jsd_gamma_exact(logp_all, tree.mask, 0.5, tree.log_env).item()
    # uniform proposal q = 1/K: importance weight P/q
    assert jsd_gamma_mc(logp, mask, 0.5, K * P).item() == pytest.approx(exact, rel=1e-12)
    assert jsd_gamma_mc(logp, mask, 0.5, P, self_normalize=True).item() == \
        pytest.approx(exact, rel=1e-12)


# --------------------------------------------------------------------------------------------
# Gradients with exact weighting.


def exact_weighted_grad(tree, thetas, member, gamma, **kw):
    logp = tree_logp(tree, thetas)
    loss, extras = trajedi_surrogate(logp, member, tree.mask, gamma,
                                     sample_weight=traj_probs(tree, logp, member), **kw)
    return torch.autograd.grad(loss, thetas[member])[0], extras


def reference_grad(fn, tree, thetas, member, gamma):
    value = fn(tree_logp(tree, thetas), tree.mask, gamma, tree.log_env)
    return torch.autograd.grad(value, thetas[member])[0]


@pytest.mark.parametrize("gamma", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("member", [0, 2])
@pytest.mark.parametrize("tree_name", ["depth4", "fixed_chance"])
def test_tangent_exact_weighting_equals_autograd_on_fixed_T(tree_name, member, gamma):
    tree = build_tree(TREES[tree_name][0])
    thetas = make_thetas(tree, 3, seed=20)
    ref = reference_grad(jsd_gamma_tangent_exact, tree, thetas, member, gamma)
    got, _ = exact_weighted_grad(tree, thetas, member, gamma, estimator="tangent")
    assert ref.abs().max() > 1e-3
    torch.testing.assert_close(got, -ref, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("gamma", [0.0, 0.5, 1.0])
def test_tangent_on_variable_T_needs_the_score_term(gamma):
    tree = build_tree(VAR_CHANCE)
    thetas = make_thetas(tree, 3, seed=21)
    ref = reference_grad(jsd_gamma_tangent_exact, tree, thetas, 1, gamma)
    plain, _ = exact_weighted_grad(tree, thetas, 1, gamma, estimator="tangent")
    full, _ = exact_weighted_grad(tree, thetas, 1, gamma, estimator="tangent",
                                  include_score_term=True)
    torch.testing.assert_close(full, -ref, rtol=1e-9, atol=1e-12)
    if gamma == 1.0:
        # the dropped term is (1/n) E[grad log pi(tau)] = 0 whatever T(tau) is
        torch.testing.assert_close(plain, -ref, rtol=1e-9, atol=1e-12)
    else:
        # eq. 6 as printed drops a term that 1/T(tau) makes nonzero here
        assert (plain + ref).abs().max() > 1e-3


@pytest.mark.parametrize("gamma", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("member", [0, 2])
@pytest.mark.parametrize("tree_name", ["depth4", "fixed_chance", "var_det", "var_chance"])
def test_exact_estimator_equals_autograd(tree_name, member, gamma):
    tree = build_tree(TREES[tree_name][0])
    thetas = make_thetas(tree, 3, seed=22)
    ref = reference_grad(jsd_gamma_exact, tree, thetas, member, gamma)
    got, extras = exact_weighted_grad(tree, thetas, member, gamma, estimator="exact")
    assert ref.abs().max() > 1e-3
    torch.testing.assert_close(got, -ref, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("estimator", ["tangent", "exact"])
def test_jsd_extra_is_the_members_term(estimator):
    tree = build_tree(VAR_CHANCE)
    thetas = make_thetas(tree, 3, seed=23, grad=False)
    logp = tree_logp(tree, thetas)
    own = []
    own_tan = []
    for i in range(3):
        _, ex = trajedi_surrogate(logp, i, tree.mask, 0.5, estimator=estimator,
                                  sample_weight=traj_probs(tree, logp, i))
        own.append(ex["jsd"].item())
        own_tan.append(ex["jsd_tangent"].item())
        assert ex["is_mean"].item() == 1 and ex["is_ess"].item() == 1
        assert ex["is_ess_unclipped"].item() == 1
        assert ex["is_max"].item() == 1 and ex["is_clipped_frac"].item() == 0
    assert sum(own) / 3 == pytest.approx(
        jsd_gamma_exact(logp, tree.mask, 0.5, tree.log_env).item(), rel=1e-12)
    assert sum(own_tan) / 3 == pytest.approx(
        jsd_gamma_tangent_exact(logp, tree.mask, 0.5, tree.log_env).item(), rel=1e-12)


# --------------------------------------------------------------------------------------------
# Sampled gradients converge to the exactly weighted ones.


@pytest.mark.parametrize("estimator,tree_name", [("tangent", "fixed_chance"),
                                                 ("exact", "var_chance")])
def test_sampled_gradient_converges(estimator, tree_name):
    tree = build_tree(TREES[tree_name][0])
    thetas = make_thetas(tree, 3, seed=24)
    member, gamma, M = 1, 0.5, 20000
    ref_fn = jsd_gamma_tangent_exact if estimator == "tangent" else jsd_gamma_exact
    target = -reference_grad(ref_fn, tree, thetas, member, gamma).flatten()
    logp_all = tree_logp(tree, thetas)
    K = logp_all.shape[1]
    # Per-trajectory gradient G_k: the surrogate of trajectory k alone (one-hot weight).
    G = []
    for k in range(K):
        w = torch.zeros(K, dtype=F64)
        w[k] = 1.0
        loss, _ = trajedi_surrogate(tree_logp(tree, thetas), member, tree.mask, gamma,
                                    estimator=estimator, sample_weight=w)
        G.append(torch.autograd.grad(loss, thetas[member])[0].flatten())
    G = torch.stack(G)  # [K, P]
    idx = sample_indices(traj_probs(tree, logp_all, member)[None], M, seed=25)[0]  # [M]
    loss, _ = trajedi_surrogate(logp_all[:, idx], member, tree.mask[idx], gamma,
                                estimator=estimator)
    got = torch.autograd.grad(loss, thetas[member])[0].flatten()
    # got is the mean of M iid per-sample gradients G[idx]; each component's standard error
    # is its sample std / sqrt(M), so a 4-se band fails by chance with prob ~6e-5 per component.
    se = G[idx].std(dim=0) / math.sqrt(M)
    assert torch.all((got - target).abs() <= 4 * se + 1e-12)
    assert 4 * se.max() < 0.5 * target.abs().max()  # the band is narrower than the signal


# --------------------------------------------------------------------------------------------
# Importance weighting.


def sampled_batch(tree, logp_all, P, B, seed):
    idx = sample_indices(P[None], B, seed)[0]
    return logp_all[:, idx], tree.mask[idx]


@pytest.mark.parametrize("estimator", ["tangent", "exact"])
@pytest.mark.parametrize("is_level", ["trajectory", "local"])
def test_is_with_mu_equal_pi_is_on_policy(estimator, is_level):
    tree = build_tree(VAR_CHANCE)
    thetas = make_thetas(tree, 3, seed=30)
    logp_all = tree_logp(tree, thetas)
    logp, mask = sampled_batch(tree, logp_all, traj_probs(tree, logp_all, 0), 64, seed=31)
    w = torch.rand(64, generator=torch.Generator().manual_seed(32), dtype=F64)
    kw = dict(estimator=estimator, sample_weight=w)
    loss_on, ex_on = trajedi_surrogate(logp, 0, mask, 0.5, **kw)
    g_on = torch.autograd.grad(loss_on, thetas[0], retain_graph=True)[0]
    loss_is, ex_is = trajedi_surrogate(logp, 0, mask, 0.5, log_mu=logp[0].detach(),
                                       is_level=is_level, **kw)
    g_is = torch.autograd.grad(loss_is, thetas[0])[0]
    torch.testing.assert_close(loss_is, loss_on, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(g_is, g_on, rtol=1e-12, atol=1e-14)
    assert ex_is["jsd"].item() == pytest.approx(ex_on["jsd"].item(), rel=1e-12)
    assert ex_is["is_ess"].item() == pytest.approx(1.0) and ex_is["is_max"].item() == 1.0


@pytest.mark.parametrize("estimator", ["tangent", "exact"])
def test_trajectory_is_under_mu_equals_on_policy_exact_weighting(estimator):
    tree = build_tree(VAR_CHANCE)
    thetas = make_thetas(tree, 3, seed=33)
    theta_mu = make_thetas(tree, 1, seed=34, grad=False)[0]
    member, gamma = 2, 0.5
    logp = tree_logp(tree, thetas)
    log_mu = tree_logp(tree, [theta_mu])[0]  # [K, T]
    P_mu = torch.exp(tree.log_env + log_mu.sum(-1))  # [K] exact weights under mu
    loss_is, ex_is = trajedi_surrogate(logp, member, tree.mask, gamma, estimator=estimator,
                                       log_mu=log_mu, sample_weight=P_mu)
    g_is = torch.autograd.grad(loss_is, thetas[member])[0]
    logp = tree_logp(tree, thetas)
    loss_on, ex_on = trajedi_surrogate(logp, member, tree.mask, gamma, estimator=estimator,
                                       sample_weight=traj_probs(tree, logp, member))
    g_on = torch.autograd.grad(loss_on, thetas[member])[0]
    torch.testing.assert_close(g_is, g_on, rtol=1e-9, atol=1e-12)
    assert loss_is.item() == pytest.approx(loss_on.item(), rel=1e-9)
    assert ex_is["jsd"].item() == pytest.approx(ex_on["jsd"].item(), rel=1e-9)
    # the weights really are non-trivial: pi_i / mu spread widely here
    assert ex_is["is_max"].item() > 2.0 and ex_is["is_ess"].item() < 0.9
    rho = torch.exp(logp[member].detach().sum(-1) - log_mu.sum(-1))
    ess = (rho.sum() ** 2 / (len(rho) * (rho ** 2).sum())).item()
    assert ex_is["is_ess"].item() == pytest.approx(ess, rel=1e-12)


@pytest.mark.parametrize("is_level", ["trajectory", "local"])
def test_truncation_caps_the_weights(is_level):
    tree = build_tree(VAR_CHANCE)
    thetas = make_thetas(tree, 3, seed=35, scale=2.0)
    theta_mu = make_thetas(tree, 1, seed=36, scale=2.0, grad=False)[0]
    member, gamma, c, B = 0, 0.5, 1.1, 128
    logp_all = tree_logp(tree, thetas)
    log_mu_all = tree_logp(tree, [theta_mu])[0]
    idx = sample_indices(torch.exp(tree.log_env + log_mu_all.sum(-1))[None], B, seed=37)[0]
    logp, log_mu, mask = logp_all[:, idx], log_mu_all[idx], tree.mask[idx]
    loss, ex = trajedi_surrogate(logp, member, mask, gamma, log_mu=log_mu, is_level=is_level,
                                 is_clip=c)
    assert ex["is_max"].item() <= c
    assert 0.0 < ex["is_clipped_frac"].item() < 1.0
    if is_level == "trajectory":
        # Truncated IS == on-policy with sample weights min(rho, c), up to the normaliser.
        rho = torch.exp(logp[member].detach().sum(-1) - log_mu.sum(-1)).clamp_max(c)  # [B]
        frac = ex["is_clipped_frac"].item()
        assert frac == pytest.approx((torch.exp(logp[member].detach().sum(-1)
                                                - log_mu.sum(-1)) > c).double().mean().item())
        loss_w, _ = trajedi_surrogate(logp, member, mask, gamma, sample_weight=rho)
        assert loss.item() * B == pytest.approx(loss_w.item() * rho.sum().item(), rel=1e-12)


def loop_surrogate(x, log_mu, w, lens, i, gamma, c, estimator, is_level, score_term):
    """Plain-loop surrogate of member i (module docstring formulas, one step at a time).

    x [n, B, T] and log_mu [B, T] are read with .item(); w [B] sample weights. Returns the loss,
    its gradient w.r.t. x[i] (the coefficients are constants, so d loss / d x_i,b,u =
    sum_t coef_ld_t gamma^|t-u| + coef_pi_t) and the extras.
    """
    n, B, T = x.shape
    w_sum = sum(w[b].item() for b in range(B))
    loss, grad = 0.0, [[0.0] * T for _ in range(B)]
    rhos, raws, jsd, log_ratios = [], [], 0.0, []
    for b in range(B):
        L, wb = lens[b], w[b].item() / w_sum
        ld = [[sum(gamma ** abs(t - u) * x[j, b, u].item() for u in range(L)) for t in range(L)]
              for j in range(n)]
        lpi = [sum(x[j, b, u].item() for u in range(L)) for j in range(n)]
        lhat = [math.log(sum(math.exp(ld[j][t]) for j in range(n)) / n) for t in range(L)]
        ratio = sum(math.exp(lpi[j]) for j in range(n)) / n / math.exp(lpi[i])
        if wb > 0:
            log_ratios.append(math.log(ratio))
        diff = [x[i, b, u].item() - log_mu[b, u].item() for u in range(L)]
        for t in range(L):
            if is_level == "local":
                raw = math.exp(sum(gamma ** abs(t - u) * diff[u] for u in range(L)))
            else:
                raw = math.exp(sum(diff))
            rho = min(c, raw)
            if wb > 0 and (is_level == "local" or t == 0):
                rhos.append(rho)
                raws.append(raw)
            W = wb * rho / L
            if estimator == "tangent":
                a = W * ratio * math.exp(ld[i][t]) - (W / n if score_term else 0.0)
                p = W * (math.exp(lhat[t]) - ld[i][t] / n)
            else:
                a = -(W - W * ratio * math.exp(ld[i][t] - lhat[t])) / n
                p = -W * (ld[i][t] - lhat[t]) / n
            loss += a * ld[i][t] + p * lpi[i]
            jsd += W * (ld[i][t] - lhat[t])
            for u in range(L):
                grad[b][u] += a * gamma ** abs(t - u) + p

    def ess(r):
        return sum(r) ** 2 / (len(r) * sum(v * v for v in r))

    extras = {"jsd": jsd, "is_mean": sum(rhos) / len(rhos), "is_max": max(rhos),
              "is_ess": ess(rhos), "is_ess_unclipped": ess(raws),
              "is_clipped_frac": sum(r > c for r in raws) / len(raws),
              "log_ratio_mean": sum(log_ratios) / len(log_ratios),
              "log_ratio_max": max(log_ratios)}
    return loss, torch.tensor(grad, dtype=F64), extras, raws


@pytest.mark.parametrize("estimator,score_term", [("tangent", False), ("tangent", True),
                                                  ("exact", False)])
@pytest.mark.parametrize("is_level", ["local", "trajectory"])
def test_off_policy_surrogate_matches_loop(estimator, score_term, is_level):
    # log mu != log pi_i, variable lengths, one zero sample weight, and a truncation bound that
    # some weights exceed and some do not: local rho_t uses the eq. 4 kernel of log pi_i - log mu.
    g = torch.Generator().manual_seed(50)
    n, B, T, gamma, c, i = 3, 6, 9, 0.6, 1.3, 1
    lens = [9, 4, 7, 1, 9, 5]
    mask = torch.arange(T)[None] < torch.tensor(lens)[:, None]
    x = -torch.rand(n, B, T, generator=g, dtype=F64) * 2
    log_mu = -torch.rand(B, T, generator=g, dtype=F64) * 2
    w = torch.rand(B, generator=g, dtype=F64) + 0.1
    w[2] = 0.0
    lp = torch.where(mask, x, float("nan")).requires_grad_()  # masked garbage must not leak
    loss, ex = trajedi_surrogate(lp, i, mask, gamma, estimator=estimator, log_mu=log_mu,
                                 is_level=is_level, is_clip=c, sample_weight=w,
                                 include_score_term=score_term)
    grad = torch.autograd.grad(loss, lp)[0]
    ref, ref_grad, ref_ex, raws = loop_surrogate(x, log_mu, w, lens, i, gamma, c, estimator,
                                                 is_level, score_term)
    assert min(raws) < c < max(raws)  # truncation really triggers, on some weights only
    assert ref_ex["is_ess_unclipped"] < ref_ex["is_ess"] < 1.0
    assert loss.item() == pytest.approx(ref, rel=1e-10, abs=1e-12)
    torch.testing.assert_close(grad[i], torch.where(mask, ref_grad, 0.0), rtol=1e-10, atol=1e-12)
    assert ref_grad.abs().max() > 1e-3
    for j in (0, 2):
        assert grad[j].abs().max() == 0
    for key, want in ref_ex.items():
        assert ex[key].item() == pytest.approx(want, rel=1e-10, abs=1e-12), key


# --------------------------------------------------------------------------------------------
# Gradient isolation, numerics, bad input.


@pytest.mark.parametrize("estimator", ["tangent", "exact"])
def test_gradient_reaches_only_the_member(estimator):
    tree = build_tree(VAR_CHANCE)
    thetas = make_thetas(tree, 3, seed=40)
    logp = tree_logp(tree, thetas)  # every row built with autograd on
    loss, _ = trajedi_surrogate(logp, 1, tree.mask, 0.5, estimator=estimator)
    loss.backward()
    assert thetas[1].grad is not None and thetas[1].grad.abs().max() > 0
    for j in (0, 2):
        assert thetas[j].grad is None or thetas[j].grad.abs().max() == 0


@pytest.mark.parametrize("estimator", ["tangent", "exact"])
@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_no_underflow_on_long_float32_trajectories(estimator, gamma):
    n, B, T, A = 3, 4, 80, 20  # per-step probabilities ~ 1/20 = 0.05: pi(tau) ~ 1e-104
    g = torch.Generator().manual_seed(41)
    logits = [torch.randn(B, T, A, generator=g).mul(0.3).requires_grad_() for _ in range(n)]
    actions = torch.randint(0, A, (B, T), generator=g)
    logp = torch.stack([torch.log_softmax(x, -1).gather(-1, actions[..., None])[..., 0]
                        for x in logits])  # [n, B, T] float32
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[1, 60:] = False
    assert torch.exp(logp.sum(-1)).max() == 0  # pi(tau) does underflow float32
    loss, ex = trajedi_surrogate(logp, 0, mask, gamma, estimator=estimator)
    loss.backward()
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    assert torch.isfinite(logits[0].grad).all() and logits[0].grad.abs().max() > 0
    ref = divergence_terms(logp.detach().double(), mask, gamma)[0].mean()
    assert ex["jsd"].item() == pytest.approx(ref.item(), rel=1e-4)
    assert math.isfinite(ex["jsd_tangent"].item())
    mc = jsd_gamma_mc(logp.detach()[None].expand(n, n, B, T), mask[None].expand(n, B, T), gamma)
    assert torch.isfinite(mc)


@pytest.mark.parametrize("estimator", ["tangent", "exact"])
def test_huge_ratio_stays_finite(estimator):
    # member 0's own sample is e^-200 under itself but ~1 under the others: pi_hat/pi_0 ~ e^199
    T = 40
    logp = torch.full((3, 2, T), -0.01)
    logp[0] = -5.0
    logp = logp.requires_grad_()
    mask = torch.ones(2, T, dtype=torch.bool)
    loss, ex = trajedi_surrogate(logp, 0, mask, 0.5, estimator=estimator,
                                 log_mu=torch.full((2, T), -10.0))
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(logp.grad).all()
    assert all(torch.isfinite(v) for v in ex.values())


def _ok_args():
    logp = torch.zeros(3, 4, 5)
    mask = torch.ones(4, 5, dtype=torch.bool)
    return logp, mask


@pytest.mark.parametrize("call,arg", [
    (lambda lp, m: trajedi_surrogate(lp[0], 0, m, 0.5), "logp"),
    (lambda lp, m: trajedi_surrogate(lp, 0, m[:, :4], 0.5), "mask"),
    (lambda lp, m: trajedi_surrogate(lp, 0, m.float(), 0.5), "mask"),
    (lambda lp, m: trajedi_surrogate(lp, 0, m, 1.5), "gamma"),
    (lambda lp, m: trajedi_surrogate(lp, 0, m, -0.1), "gamma"),
    (lambda lp, m: trajedi_surrogate(lp, 0, m, float("nan")), "gamma"),
    (lambda lp, m: trajedi_surrogate(lp[:1], 0, m, 0.5), "n"),
    (lambda lp, m: trajedi_surrogate(lp, 3, m, 0.5), "member"),
    (lambda lp, m: trajedi_surrogate(lp, -1, m, 0.5), "member"),
    (lambda lp, m: trajedi_surrogate(lp, 0, m, 0.5, estimator="kl"), "estimator"),
    (lambda lp, m: trajedi_surrogate(lp, 0, m, 0.5, is_level="step"), "is_level"),
    (lambda lp, m: trajedi_surrogate(lp, 0, m, 0.5, is_clip=0.0), "is_clip"),
    (lambda lp, m: trajedi_surrogate(lp, 0, m, 0.5, log_mu=lp[0, :3]), "log_mu"),
    (lambda lp, m: trajedi_surrogate(lp, 0, m, 0.5, sample_weight=-torch.ones(4)),
     "sample_weight"),
    (lambda lp, m: trajedi_surrogate(lp, 0, m, 0.5, sample_weight=torch.ones(5)),
     "sample_weight"),
    (lambda lp, m: trajedi_surrogate(lp, 0, m, 0.5, estimator="exact", include_score_term=True),
     "include_score_term"),
    (lambda lp, m: jsd_gamma_exact(lp[0], m, 0.5), "logp"),
    (lambda lp, m: jsd_gamma_exact(lp, m.T, 0.5), "mask"),
    (lambda lp, m: jsd_gamma_exact(lp, m, 0.5, torch.zeros(3)), "log_env"),
    (lambda lp, m: jsd_gamma_exact(lp[:1], m, 0.5), "n"),
    (lambda lp, m: jsd_gamma_tangent_exact(lp, m, 2.0), "gamma"),
    (lambda lp, m: jsd_gamma_mc(lp, m, 0.5), "logp"),
    (lambda lp, m: jsd_gamma_mc(lp[None].expand(3, 3, 4, 5), m, 0.5), "mask"),
    (lambda lp, m: jsd_gamma_mc(lp[None].expand(3, 3, 4, 5), m.expand(3, 4, 5), 0.5,
                                torch.ones(3)), "weight"),
    (lambda lp, m: log_kernel(lp, m[:, :3], 0.5), "mask"),
    (lambda lp, m: log_kernel(lp, m, 1.01), "gamma"),
    (lambda lp, m: action_kernel_matrix(-1, 0.5), "T"),
])
def test_bad_input_names_the_argument(call, arg):
    logp, mask = _ok_args()
    with pytest.raises(ValueError, match=rf"\b{arg}\b"):
        call(logp, mask)
