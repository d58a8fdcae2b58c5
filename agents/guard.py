r"""A reward guard for the TrajeDi weight: keep each member a competent player.

TrajeDi pushes members apart with weight alpha; nothing in eq. 7 stops a member from buying
diversity with return (RESULTS.md: on small Hanabi a member collapses to a short bombing policy
above a threshold alpha; on the toy trees alpha = 4 costs 20-30 % of the return). The guard
turns the trade into a constraint. Member i solves

    max  J_i + alpha * JSD    subject to    J_i >= c_i,    c_i = J_ref,i - tolerance * |J_ref,i|

(c_i = (1 - tolerance) J_ref,i for a non-negative reference) with a Lagrange multiplier
lambda_i >= 0: L = J + alpha JSD + lambda (J - c). For a fixed lambda, dividing L by
(1 + lambda) > 0 changes neither its maximiser nor its gradient's direction:

    L / (1 + lambda) = J + alpha / (1 + lambda) * JSD - lambda c / (1 + lambda),

and the last term does not depend on the policy. So the constrained problem is the
unconstrained one with the diversity weight alpha_eff = alpha / (1 + lambda) in (0, alpha]:
the return term (the TD / REINFORCE loss) keeps its scale, learning rate and optimiser state,
and only the weight on TrajeDi moves. lambda follows projected gradient ascent on the
constraint violation (descent of the dual):

    lambda <- clip(lambda + lr * (c - J_hat) / scale, 0, lambda_max)
           =  clip(lambda - lr * slack, 0, lambda_max),     slack = (J_hat - c) / scale

where J_hat is an EMA of the member's observed returns and `scale` makes `lr` scale-free
(default |J_ref|: the slack is then the relative margin, tolerance - (J_ref - J_hat) / |J_ref|,
at most `tolerance`, for any reward scale). lambda_max keeps alpha_eff >= alpha / (1 +
lambda_max) and bounds how long lambda takes to come back down.

The reference 'own_best' is the running maximum of the member's own EMA return: what it could
already do. During the first `warmup_updates` updates the weight is 0 (no diversity) and lambda
stays 0, so the reference is formed before diversity acts. The 'gate' variant skips the
multiplier: alpha_eff = alpha while slack >= 0, else 0.

One `RewardGuard` guards one member (the R2D2 learner: shape ()) or an array of independent
members at once (the tabular toys: shape [G, n]); every operation is element-wise. No torch,
no Ray. Usage::

    guard = RewardGuard(TrajediGuardConfig(mode="lagrange"), alpha=0.01)
    state = guard.update(observed_return)      # once per update, before the loss
    loss = td + state.weight * trajedi          # state.weight = alpha_eff
    ckpt["guard"] = guard.state_dict(); guard.load_state_dict(ckpt["guard"])
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, Sequence

import numpy as np

from pbt.base.config import check

__all__ = ["GuardState", "RewardGuard", "TrajediGuardConfig"]


@dataclass
class TrajediGuardConfig:
    """A reward constraint on the TrajeDi weight: J_i >= (1 - tolerance) J_ref (agents/guard.py)."""

    mode: Literal["off", "lagrange", "gate"] = "off"
    """'off': the weight is alpha (every existing config and result); 'lagrange': alpha_eff =
    alpha / (1 + lambda), lambda updated by projected gradient ascent on the constraint
    violation; 'gate': alpha_eff = alpha while the constraint holds (slack >= 0), else 0."""
    reference: Literal["own_best"] = "own_best"
    """J_ref: 'own_best' = the running maximum of the member's own EMA return (what it could
    already do)."""
    tolerance: float = 0.03
    """Allowed relative drop below the reference, in [0, 1): the constraint is
    J_hat >= J_ref - tolerance * |J_ref|. Our choice (not tuned)."""
    lr: float = 0.3
    """Step of the multiplier per update on the normalised violation (c - J_hat) / scale, > 0.
    Our choice (tuned on the toy trees only, from 0.1 / 0.3 / 1.0; RESULTS.md, "The reward guard")."""
    ema: float = 0.9
    """Decay of the running return estimate, in (0, 1): J_hat <- ema * J_hat + (1 - ema) * R
    (the first observation initialises it); ~1 / (1 - ema) updates of memory. Our choice
    (not tuned)."""
    warmup_updates: int = 0
    """Guarded updates at the start with weight 0 (no diversity, lambda held at 0) while the
    reference forms, >= 0."""
    lambda_max: float = 100.0
    """Upper bound of the multiplier, finite > 0: alpha_eff >= alpha / (1 + lambda_max)."""
    scale: float | None = None
    """Normaliser of the slack, so `lr` is scale-free: null = |J_ref| (the relative margin;
    floored at 1e-8), or a fixed finite > 0 return scale such as the game's perfect score."""

    def __post_init__(self) -> None:
        check(math.isfinite(self.tolerance) and 0.0 <= self.tolerance < 1.0, "tolerance",
              f"must be in [0, 1), got {self.tolerance}")
        check(math.isfinite(self.lr) and self.lr > 0.0, "lr", f"must be finite and > 0, got {self.lr}")
        check(math.isfinite(self.ema) and 0.0 < self.ema < 1.0, "ema",
              f"must be in (0, 1), got {self.ema}")
        check(self.warmup_updates >= 0, "warmup_updates", f"must be >= 0, got {self.warmup_updates}")
        check(math.isfinite(self.lambda_max) and self.lambda_max > 0.0, "lambda_max",
              f"must be finite and > 0, got {self.lambda_max}")
        check(self.scale is None or (math.isfinite(self.scale) and self.scale > 0.0), "scale",
              f"must be finite and > 0, or null, got {self.scale}")


SCALE_FLOOR = 1e-8
"""Smallest normaliser of the slack when `scale` is null and |J_ref| is ~0."""


@dataclass
class GuardState:
    """What one `RewardGuard.update` decided (floats for shape (), else arrays of that shape)."""

    weight: Any
    """alpha_eff: the TrajeDi weight to use in this update."""
    slack: Any
    """(J_hat - c) / scale: >= 0 while the constraint holds."""
    lam: Any
    """The multiplier lambda after this update (0 in 'gate' mode and during warm-up)."""
    reference: Any
    """J_ref after this update."""
    estimate: Any
    """J_hat after this update."""


class RewardGuard:
    """The guard's update rule for one member (shape ()) or an array of members; see the module
    docstring. ``update`` is called once per learner update with the returns just observed."""

    def __init__(self, cfg: TrajediGuardConfig, alpha: float, shape: Sequence[int] = ()):
        if cfg.mode == "off":
            raise ValueError("RewardGuard: mode 'off' has no guard (use the weight alpha)")
        if not (math.isfinite(alpha) and alpha >= 0.0):
            raise ValueError(f"RewardGuard: alpha must be finite and >= 0, got {alpha}")
        self.cfg, self.alpha, self.shape = cfg, float(alpha), tuple(int(s) for s in shape)
        self.count = 0
        self.estimate = np.full(self.shape, np.nan)
        self.reference = np.full(self.shape, np.nan)
        self.lam = np.zeros(self.shape)

    def update(self, observed: Any) -> GuardState:
        """Fold `observed` (the returns of this update, of the guard's shape) into J_hat, J_ref,
        the slack and lambda; return the weight alpha_eff for this update."""
        cfg = self.cfg
        x = np.asarray(observed, dtype=np.float64)
        if x.shape != self.shape:
            raise ValueError(f"RewardGuard.update: observed return has shape {list(x.shape)}, "
                             f"the guard {list(self.shape)}")
        if not np.isfinite(x).all():
            raise ValueError(f"RewardGuard.update: observed return must be finite, got {x}")
        self.count += 1
        if self.count == 1:
            self.estimate = x.copy()
            self.reference = x.copy()
        else:
            self.estimate = cfg.ema * self.estimate + (1.0 - cfg.ema) * x
            self.reference = np.maximum(self.reference, self.estimate)
        ref_abs = np.abs(self.reference)
        threshold = self.reference - cfg.tolerance * ref_abs
        scale = np.maximum(ref_abs, SCALE_FLOOR) if cfg.scale is None else cfg.scale
        slack = (self.estimate - threshold) / scale
        if self.count <= cfg.warmup_updates:
            weight = np.zeros(self.shape)
        elif cfg.mode == "gate":
            weight = np.where(slack >= 0.0, self.alpha, 0.0)
        else:
            self.lam = np.clip(self.lam - cfg.lr * slack, 0.0, cfg.lambda_max)
            weight = self.alpha / (1.0 + self.lam)
        out = lambda a: float(a) if self.shape == () else np.array(a, dtype=np.float64)  # noqa: E731
        return GuardState(weight=out(weight), slack=out(slack), lam=out(self.lam),
                          reference=out(self.reference), estimate=out(self.estimate))

    def state_dict(self) -> dict[str, Any]:
        """Everything `update` depends on, as plain Python numbers (floats for shape (), nested
        lists of floats otherwise: exact for float64, and loadable by torch.load(weights_only=True)
        and the checkpoint format)."""
        val = lambda a: float(a) if self.shape == () else np.asarray(a).tolist()  # noqa: E731
        return {"count": self.count, "estimate": val(self.estimate),
                "reference": val(self.reference), "lam": val(self.lam)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict()`'s output; the shape must match this guard's."""
        arrays = {k: np.asarray(state[k], dtype=np.float64) for k in ("estimate", "reference", "lam")}
        for k, a in arrays.items():
            if a.shape != self.shape:
                raise ValueError(f"RewardGuard.load_state_dict: {k} has shape {list(a.shape)}, "
                                 f"the guard {list(self.shape)}")
        self.count = int(state["count"])
        self.estimate, self.reference, self.lam = (arrays["estimate"].copy(),
                                                   arrays["reference"].copy(), arrays["lam"].copy())
