r"""Tabular softmax policies for the enumerable toy games of `envs.toys` (torch).

A policy is one logit vector per information set, ``logits[..., I, A]``; any leading batch
shape holds many independent policies at once (populations x members x runs), so one Adam step
trains them all: Adam's state is element-wise, so a summed loss over independent parameter
blocks gives exactly the updates separate optimisers would. For a two-player game a *joint*
policy is the row (seat 0) and column (seat 1) components together; `compose_seats` builds the
cross-play pairing pi_a^1 with pi_b^2 of eq. 1 from two of them.

Every quantity on trajectories comes from the game's `TrajectoryTable`, so the same code gives
exact expectations (all K trajectories weighted by P(tau | pi)) and sampled estimates::

    spec = TableSpec.from_game(game)
    logits = torch.nn.Parameter(init_logits(game, (P, n), "random", sigma=1.0, generator=g))
    step = step_log_probs(policy_log_probs(logits, spec.legal), spec)  # [P, n, K, T]
    log_p = trajectory_log_probs(step, spec)                           # [P, n, K]
    idx = sample_trajectories(log_p, 32, generator=g)                  # [P, n, 32]
    loss, _ = reinforce_loss(log_p.gather(-1, idx), spec.reward[idx])   # [P, n]
    loss.sum().backward()

Sampling draws the trajectory index from the exact distribution P(tau | pi) (every toy game is
enumerable and deterministic), which is the same distribution as walking the tree step by step
(`envs.toys.ToyGame.sample`; the tests check the two agree).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
import torch
from torch import Tensor

from envs.toys import ToyGame
from pbt.base.trajedi import divergence_terms, trajedi_surrogate

__all__ = [
    "TableSpec",
    "compose_seats",
    "entropic_logits",
    "expected_return",
    "init_logits",
    "population_trajedi_loss",
    "policy_log_probs",
    "random_logits",
    "reinforce_loss",
    "sample_trajectories",
    "step_log_probs",
    "trajectory_log_probs",
]

Baseline = Literal["leave_one_out", "mean", "none"]


@dataclass(frozen=True)
class TableSpec:
    """A game's trajectory table as torch tensors (see `envs.toys.TrajectoryTable`)."""

    infoset: Tensor
    """[K, T] int64 information set acting at step t (0 on padding)."""
    action: Tensor
    """[K, T] int64 action at step t (0 on padding)."""
    mask: Tensor
    """[K, T] bool real steps."""
    reward: Tensor
    """[K] return of each trajectory."""
    log_env: Tensor
    """[K] log epsilon(tau)."""
    legal: Tensor
    """[I, A] bool legal actions per information set."""
    infoset_seat: Tensor
    """[I] int64 seat acting at each information set."""

    @classmethod
    def from_game(cls, game: ToyGame, dtype: torch.dtype = torch.float64) -> TableSpec:
        t = game.trajectories()
        return cls(infoset=torch.as_tensor(t.infoset), action=torch.as_tensor(t.action),
                   mask=torch.as_tensor(t.mask),
                   reward=torch.as_tensor(t.reward, dtype=dtype),
                   log_env=torch.as_tensor(t.log_env, dtype=dtype),
                   legal=torch.as_tensor(game.legal),
                   infoset_seat=torch.as_tensor(game.infoset_seat))

    @property
    def num_infosets(self) -> int:
        return int(self.legal.shape[0])

    @property
    def num_actions(self) -> int:
        return int(self.legal.shape[1])

    @property
    def num_trajectories(self) -> int:
        return int(self.mask.shape[0])


def _check_logits(x: Tensor, spec: TableSpec, name: str) -> None:
    if not isinstance(x, Tensor) or x.dim() < 2 or tuple(x.shape[-2:]) != tuple(spec.legal.shape):
        got = list(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"{name}: expected a tensor [..., I, A] with [I, A] = "
                         f"{list(spec.legal.shape)}, got {got}")


def policy_log_probs(logits: Tensor, legal: Tensor) -> Tensor:
    """[..., I, A] log pi(a | infoset): log-softmax over the legal actions, -inf on illegal ones."""
    if logits.shape[-2:] != legal.shape:
        raise ValueError(f"logits: expected [..., I, A] with [I, A] = {list(legal.shape)}, got "
                         f"{list(logits.shape)}")
    neg = torch.tensor(-torch.inf, dtype=logits.dtype)
    return torch.log_softmax(torch.where(legal, logits, neg), dim=-1)


def step_log_probs(logp_act: Tensor, spec: TableSpec) -> Tensor:
    """[..., K, T] log pi(a_t | tau_t) of every enumerated trajectory; 0 on padding.

    Args:
        logp_act: [..., I, A] per-information-set log-probabilities (`policy_log_probs`).
    """
    _check_logits(logp_act, spec, "logp_act")
    lead = logp_act.shape[:-2]
    flat = logp_act.reshape(*lead, -1)  # [..., I*A]
    idx = (spec.infoset * spec.num_actions + spec.action).reshape(-1)  # [K*T]
    step = flat[..., idx].reshape(*lead, *spec.mask.shape)  # [..., K, T]
    return torch.where(spec.mask, step, torch.zeros((), dtype=step.dtype))


def trajectory_log_probs(step_logp: Tensor, spec: TableSpec) -> Tensor:
    """[..., K] log P(tau | pi) = log epsilon(tau) + sum_t log pi(a_t | tau_t)."""
    return step_logp.sum(-1) + spec.log_env.to(step_logp.dtype)


def compose_seats(seat0: Tensor, seat1: Tensor, spec: TableSpec) -> Tensor:
    """[..., I, A] the joint policy playing seat 0 as ``seat0`` and seat 1 as ``seat1``.

    Works on logits or log-probabilities (each information set belongs to one seat, so the
    rows are taken whole); gradients flow to both inputs' own rows.
    """
    _check_logits(seat0, spec, "seat0")
    _check_logits(seat1, spec, "seat1")
    first = (spec.infoset_seat == 0)[:, None]  # [I, 1]
    return torch.where(first, seat0, seat1)


def expected_return(log_p_traj: Tensor, reward: Tensor) -> Tensor:
    """[...] J(pi) = sum_k P(tau_k | pi) R(tau_k), exactly, from log P [..., K]."""
    return (torch.exp(log_p_traj) * reward.to(log_p_traj.dtype)).sum(-1)


def sample_trajectories(log_p_traj: Tensor, num_samples: int,
                        generator: torch.Generator | None = None) -> Tensor:
    """[..., B] int64 trajectory indices drawn i.i.d. from P(tau | pi) [..., K] (no grad)."""
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    with torch.no_grad():
        p = torch.exp(log_p_traj.detach().to(torch.float64))
        flat = p.reshape(-1, p.shape[-1])  # [N, K]
        idx = torch.multinomial(flat, num_samples, replacement=True, generator=generator)
    return idx.reshape(*log_p_traj.shape[:-1], num_samples)


def reinforce_loss(log_p: Tensor, returns: Tensor, *, baseline: Baseline = "leave_one_out",
                   weight: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
    r"""Score-function (REINFORCE) surrogate; minimising it ascends J(pi).

    loss = -sum_b w_b (R_b - b_b) log P(tau_b | pi) / sum_b w_b, over the last axis.

    Args:
        log_p: [..., B] log P(tau_b | pi) with autograd (the policy's log-probability of each
            trajectory; for a cross-play pairing, the composed policy's, so both seats' owners
            get their part of the gradient).
        returns: [..., B] R(tau_b), a constant.
        baseline: ``"leave_one_out"`` (default) b_b = mean of the *other* B-1 returns, which
            keeps the estimator unbiased (b_b is independent of tau_b) and cuts its variance;
            ``"mean"``: the batch mean including R_b (biased by a factor (B-1)/B, the usual
            shortcut); ``"none"``: b = 0. With ``weight`` the baseline is the weighted mean
            (exact weighting w = P(tau) then gives sum_k P_k grad log P_k = 0 for it, so the
            gradient is exactly grad J).
        weight: [..., B] optional non-negative weights (e.g. exact P(tau) over all K
            trajectories); constant. Default: uniform 1/B.

    Returns:
        (loss [...], extras) with extras["return"] the (weighted) mean return [...].
    """
    if log_p.shape != returns.shape:
        raise ValueError(f"log_p and returns must have the same shape [..., B], got "
                         f"{list(log_p.shape)} and {list(returns.shape)}")
    R = returns.detach().to(log_p.dtype)
    B = R.shape[-1]
    if weight is None:
        w = torch.full_like(R, 1.0 / B)
    else:
        if weight.shape != R.shape:
            raise ValueError(f"weight must have shape {list(R.shape)}, got {list(weight.shape)}")
        w = weight.detach().to(log_p.dtype)
        w = w / w.sum(-1, keepdim=True)
    mean = (w * R).sum(-1, keepdim=True)  # [..., 1]
    if baseline == "none":
        b = torch.zeros_like(mean)
    elif baseline == "mean" or weight is not None:
        b = mean
    elif baseline == "leave_one_out":
        if B < 2:
            raise ValueError("baseline='leave_one_out' needs B >= 2 samples")
        b = (R.sum(-1, keepdim=True) - R) / (B - 1)
    else:
        raise ValueError(f"baseline must be 'leave_one_out', 'mean' or 'none', got {baseline!r}")
    loss = -(w * (R - b) * log_p).sum(-1)
    return loss, {"return": mean.squeeze(-1).detach()}


# ------------------------------------------------------------------------- initialisation
def random_logits(shape: Sequence[int], sigma: float,
                  generator: torch.Generator | None = None,
                  dtype: torch.dtype = torch.float64) -> Tensor:
    """Logits drawn i.i.d. from N(0, sigma^2): the usual random initialisation."""
    if sigma < 0:
        raise ValueError(f"sigma must be >= 0, got {sigma}")
    return torch.randn(tuple(shape), generator=generator, dtype=dtype) * sigma


def entropic_logits(game: ToyGame, dtype: torch.dtype = torch.float64) -> Tensor:
    r"""[I, A] logits of the entropic initialisation: P(tau | pi) = 1/|T| for every trajectory.

    Derivation. Let N(h) be the number of leaves (trajectories) below history h, with
    N(leaf) = 1, so N(h) = sum_a N(child(h, a)). Put

        pi(a | h) = N(child(h, a)) / N(h).

    Along a root-to-leaf path h_0, h_1, ..., h_T = leaf the product telescopes:

        pi(tau) = prod_t N(h_{t+1}) / N(h_t) = N(leaf) / N(h_0) = 1 / |T|,

    the same for every trajectory, i.e. the maximum-entropy trajectory distribution (in a
    deterministic game epsilon(tau) = 1). It is also the only policy with this property: the
    probability of entering h's subtree must equal its share N(h)/|T| of the leaves. For the
    complete binary tree every action gets 1/2; for the incomplete tree of 16 leaves, at the
    chain node with m leaves left, 'down' gets 1/m and 'right' (m-1)/m; in the matrix game
    and the corridor it is the uniform policy. A softmax reproduces pi with logits log N(child)
    (illegal actions get 0, masked out by `policy_log_probs`).

    Where one information set groups histories whose leaf counts differ, no policy over
    information sets can be entropic and ``ToyGame.entropic_probs`` raises.
    """
    probs = game.entropic_probs()  # [I, A]
    with np.errstate(divide="ignore"):
        logits = np.where(game.legal, np.log(np.where(game.legal, probs, 1.0)), 0.0)
    return torch.as_tensor(logits, dtype=dtype)


def init_logits(game: ToyGame, batch_shape: Sequence[int],
                init: Literal["random", "entropic"], *, sigma: float = 1.0,
                generator: torch.Generator | None = None,
                dtype: torch.dtype = torch.float64) -> Tensor:
    """[*batch_shape, I, A] initial logits for many policies (``"random"``: N(0, sigma^2)
    i.i.d.; ``"entropic"``: `entropic_logits`, identical for every policy)."""
    shape = (*batch_shape, game.num_infosets, game.num_actions)
    if init == "random":
        return random_logits(shape, sigma, generator, dtype)
    if init == "entropic":
        return entropic_logits(game, dtype).expand(shape).clone()
    raise ValueError(f"init must be 'random' or 'entropic', got {init!r}")


# ------------------------------------------------------------------------------ TrajeDi
def _others_first(n: int) -> Tensor:
    """[n, n] row i = the member order with i first, then the others ascending."""
    return torch.tensor([[i] + [j for j in range(n) if j != i] for i in range(n)])


def population_trajedi_loss(step: Tensor, idx: Tensor, mask: Tensor, gamma: float,
                            estimator: Literal["tangent", "exact"] = "tangent",
                            member_weight: Tensor | None = None,
                            ) -> tuple[Tensor, dict[str, Tensor]]:
    """Sum over G populations and their n members of member i's TrajeDi surrogate on its own
    sampled trajectories (`pbt.base.trajedi.trajedi_surrogate` with ``member=i``), in one call.

    The surrogate is a sum of per-trajectory terms (each uses only that trajectory's n
    log-probability rows), so member i's B trajectories of every population are stacked along
    its batch axis with the member axis reordered to put the sampling member first
    (``member=0``); the order of the other members does not matter (delta_hat is their mean).
    The surrogate averages over the G*n*B stacked trajectories, so the result is multiplied by
    G*n: member i of population g then gets exactly the gradient of its own per-member call.

    Args:
        step: [G, n, K, T] log pi_j(a_t | tau_t) of member j of population g on every
            enumerated trajectory (autograd on).
        idx: [G, n, B] trajectories sampled by each member from its own policy.
        mask: [K, T] the trajectory table's step mask.
        gamma, estimator: as in `trajedi_surrogate`.
        member_weight: [G, n] optional non-negative weight of each member's term (e.g. the
            reward guard's alpha_eff, agents/guard.py): the loss is then
            sum_{g,i} w[g, i] * (member i's own surrogate), computed as the surrogate with
            ``sample_weight`` w[g, i] on each of that member's trajectories, times sum(w).
            None: every weight 1 (the default path, unchanged).

    Returns:
        (loss, extras): loss, a scalar whose gradient w.r.t. member i's parameters is minus
        its (weighted) TrajeDi ascent direction; extras["jsd"] [G], each population's sampled
        estimate of JSD_gamma (mean over members of their per-member terms), detached.
    """
    if step.dim() != 4 or idx.dim() != 3 or step.shape[:2] != idx.shape[:2]:
        raise ValueError(f"step must be [G, n, K, T] and idx [G, n, B] with the same G, n; got "
                         f"{list(step.shape)} and {list(idx.shape)}")
    G, n, K, T = step.shape
    B = idx.shape[-1]
    if tuple(mask.shape) != (K, T):
        raise ValueError(f"mask must be [K, T] = {[K, T]}, got {list(mask.shape)}")
    # on[g, j, i, b, t] = log pi_j on trajectory idx[g, i, b]
    on = step.gather(2, idx.reshape(G, 1, n * B, 1).expand(G, n, n * B, T))
    on = on.reshape(G, n, n, B, T)  # [G, n_j, n_i, B, T]
    # stacked[g, r, i] = on[g, order[i, r], i]: row r = 0 is the sampling member i.
    order = _others_first(n).t().reshape(1, n, n, 1, 1).expand(G, n, n, B, T)
    stacked = on.gather(1, order)  # [G, n_r, n_i, B, T]
    logp = stacked.permute(1, 0, 2, 3, 4).reshape(n, G * n * B, T)  # [n, G*n*B, T]
    m = mask[idx.reshape(-1)]  # [G*n*B, T]
    if member_weight is None:
        loss, extras = trajedi_surrogate(logp, 0, m, gamma, estimator=estimator)
        loss = loss * (G * n)
    else:
        if tuple(member_weight.shape) != (G, n) or bool((member_weight < 0).any()):
            raise ValueError(f"member_weight must be [G, n] = {[G, n]} and >= 0, got "
                             f"{list(member_weight.shape)}")
        w = member_weight.detach().to(logp.dtype)
        total = w.sum()
        if float(total) > 0.0:
            # surrogate = sum_b w_b L_b / sum_b w_b, with sum_b w_b = B * sum(w): times sum(w)
            # gives sum_{g,i} w[g, i] * mean_b L_{g,i,b}, each member's own call weighted.
            sw = w[:, :, None].expand(G, n, B).reshape(-1)
            loss, _ = trajedi_surrogate(logp, 0, m, gamma, estimator=estimator, sample_weight=sw)
            loss = loss * total
        else:
            loss = logp.sum() * 0.0  # every weight 0: no TrajeDi gradient at all
    with torch.no_grad():
        own = divergence_terms(logp.detach(), m, gamma)[0]  # [G*n*B], row 0 = sampling member
        jsd = own.reshape(G, n * B).mean(-1)  # [G]
    return loss, {"jsd": jsd}
