"""R2D2 loss pieces as pure functions; each loss returns (loss, extras).

Time-major layout throughout: a "sequence" is one seat's stream of one
episode, index [t, k] with k over sequences. ``length[k]`` is the number of
moves of the episode; steps t >= length are padding. Move t's reward is the
shared team reward, so a seat's TD target sums the rewards of both seats'
moves (the non-acting seat plays the no-op, SAD/Other-Play style).

n-step double-Q target (no bootstrap past the episode end; the state after
the last move is terminal)::

    G_t = sum_{k < n, t + k < L} discount^k r_{t+k}
          + 1[t + n < L] discount^n Q_target(s_{t+n}, argmax_a Q_online(s_{t+n}, a))

Reductions (padding-invariant): per sequence, sum over valid steps; then the
importance-weighted mean over the sequences that are trained (R2D2/SAD sum
over time and average over the batch).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F


def double_q_bootstrap(q_online: torch.Tensor, q_target: torch.Tensor) -> torch.Tensor:
    """Value of each state for bootstrapping: Q_target(s, argmax_a Q_online(s, a)).

    q_online, q_target [T, K, A], illegal moves already masked (ILLEGAL_Q) so
    the argmax is a legal move. Returns [T, K]; no gradient flows.
    """
    if q_online.shape != q_target.shape:
        raise ValueError(f"q_online and q_target: shapes differ, {list(q_online.shape)} vs "
                         f"{list(q_target.shape)}")
    a_star = q_online.detach().argmax(-1, keepdim=True)  # [T, K, 1]
    return q_target.detach().gather(-1, a_star).squeeze(-1)


def n_step_targets(reward: torch.Tensor, bootstrap: torch.Tensor, length: torch.Tensor,
                   discount: float, n_step: int) -> torch.Tensor:
    """n-step targets G_t [T, K] (formula in the module docstring).

    reward [T, K] (padding values are ignored), bootstrap [T, K] = value of
    s_t (from `double_q_bootstrap`), length [K] int (moves per episode).
    """
    if reward.shape != bootstrap.shape or reward.dim() != 2:
        raise ValueError(f"reward and bootstrap: expected equal [T, K] shapes, got "
                         f"{list(reward.shape)} and {list(bootstrap.shape)}")
    if length.shape != (reward.shape[1],):
        raise ValueError(f"length: expected shape [{reward.shape[1]}], got {list(length.shape)}")
    if n_step < 1:
        raise ValueError(f"n_step: must be >= 1, got {n_step}")
    T, K = reward.shape
    t_idx = torch.arange(T, device=reward.device)[:, None]  # [T, 1]
    length = length.to(reward.device)[None, :]  # [1, K]
    valid = (t_idx < length).to(reward.dtype)  # [T, K]
    r = torch.cat([reward * valid, reward.new_zeros(n_step, K)])  # [T + n, K]
    target = torch.zeros_like(reward)
    for k in range(n_step):
        target = target + discount ** k * r[k:k + T]
    v = torch.cat([bootstrap.detach(), bootstrap.new_zeros(n_step, K)])[n_step:n_step + T]
    boot_ok = (t_idx + n_step < length).to(reward.dtype)
    return target + discount ** n_step * boot_ok * v


def td_loss(q_taken: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
            weight: torch.Tensor, sync: bool = True) -> tuple[torch.Tensor, dict[str, Any]]:
    """Huber TD loss over valid steps.

    q_taken [T, K] = Q_online(s_t, a_t), target [T, K] (treated as constant),
    mask [T, K] bool (valid and trained), weight [K] (prioritized-replay IS
    weight of the sequence's episode). Loss = sum_k weight_k * sum_t mask *
    huber(td) / #sequences with a valid step. Extras: "td_abs" [T, K]
    (|td|, zero where masked, detached), "num_steps" (an int; with ``sync=False`` a 0-dim
    tensor, so nothing is read back from an accelerator).
    """
    if q_taken.shape != target.shape or q_taken.shape != mask.shape:
        raise ValueError(f"q_taken, target, mask: expected equal shapes, got {list(q_taken.shape)}, "
                         f"{list(target.shape)}, {list(mask.shape)}")
    if weight.shape != (q_taken.shape[1],):
        raise ValueError(f"weight: expected shape [{q_taken.shape[1]}], got {list(weight.shape)}")
    mask_f = mask.to(q_taken.dtype)
    td = target.detach() - q_taken
    huber = F.smooth_l1_loss(q_taken, target.detach(), reduction="none", beta=1.0)
    per_seq = (huber * mask_f).sum(0)  # [K]
    num_seq = (mask.any(0)).sum().clamp(min=1)
    loss = (per_seq * weight).sum() / num_seq
    num_steps = mask.sum()
    return loss, {"td_abs": (td.detach().abs() * mask_f), "num_steps": int(num_steps) if sync else num_steps}


def sequence_priorities(td_abs: torch.Tensor, mask: torch.Tensor, eta: float) -> torch.Tensor:
    """R2D2 priority per sequence: eta * max_t |td| + (1 - eta) * mean_t |td| over valid t.

    td_abs, mask [T, K]. A sequence with no valid step gets 0. Returns [K].
    """
    if td_abs.shape != mask.shape:
        raise ValueError(f"td_abs and mask: shapes differ, {list(td_abs.shape)} vs {list(mask.shape)}")
    if not 0.0 <= eta <= 1.0:
        raise ValueError(f"eta: must be in [0, 1], got {eta}")
    a = td_abs.detach() * mask.to(td_abs.dtype)
    count = mask.sum(0).clamp(min=1).to(td_abs.dtype)
    return eta * a.max(0).values + (1.0 - eta) * a.sum(0) / count


def aux_loss(logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, sync: bool = True
             ) -> tuple[torch.Tensor, dict[str, Any]]:
    """Masked card-class cross-entropy.

    logits [T, K, H, C], target [T, K, H] int64 in [0, C), mask [T, K, H] bool
    (slot holds a card, step valid, sequence trained). Per step the CE is
    averaged over the filled slots, summed over steps, then averaged over the
    sequences with a filled slot. Extras: "aux_acc" (fraction of filled slots
    whose argmax class is right), "aux_count". With ``sync=False`` (nothing read back from an
    accelerator) the extras are 0-dim tensors instead: "aux_correct" (filled slots whose
    argmax is right) and "aux_count"; aux_acc = aux_correct / aux_count where the count is > 0.
    """
    if logits.shape[:-1] != target.shape or target.shape != mask.shape:
        raise ValueError(f"logits, target, mask: expected [T, K, H, C], [T, K, H], [T, K, H]; got "
                         f"{list(logits.shape)}, {list(target.shape)}, {list(mask.shape)}")
    mask_f = mask.to(logits.dtype)
    # Masked-out targets may hold anything (padding): clamp so gather stays in range.
    tgt = target.clamp(0, logits.shape[-1] - 1)
    ce = -torch.log_softmax(logits, -1).gather(-1, tgt.unsqueeze(-1)).squeeze(-1)  # [T, K, H]
    per_step = (ce * mask_f).sum(-1) / mask_f.sum(-1).clamp(min=1.0)  # [T, K]
    num_seq = mask.flatten(2).any(-1).any(0).sum().clamp(min=1)
    loss = per_step.sum() / num_seq
    correct = ((logits.detach().argmax(-1) == tgt).to(logits.dtype) * mask_f).sum()
    if not sync:
        return loss, {"aux_correct": correct, "aux_count": mask.sum()}
    count = int(mask.sum())
    acc = float(correct) / count if count else float("nan")
    return loss, {"aux_acc": acc, "aux_count": count}
