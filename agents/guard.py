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

The multiplier cannot undo damage: on Hanabi and on the signalling game a member that broke
stayed broken with alpha_eff near 0 (RESULTS.md), because its own replay holds the broken play
it learns from, and a reference read off that replay freezes. Mode 'restore' (`RestoreGuard`)
repairs instead, in the manner of PBT's exploit step: it holds the member to a floor that does
not drift (a fixed score, or the best of fresh greedy evaluations, never the replay), and a
member below it for `patience` checks gets its last snapshot that met the floor back, with a
smaller alpha. After the member (re)arms its weight is ramped in over `ramp_updates`, and the
run's end makes one final check (no patience), so a run never ends on unchecked weights. The
learner keeps that snapshot; the trainer (pbt/trainer.py) plays the evaluations. The rule and
its cost: docs/design.md §11.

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

__all__ = ["GuardState", "RestoreDecision", "RestoreGuard", "RewardGuard", "TrajediGuardConfig"]


@dataclass
class TrajediGuardConfig:
    """A reward constraint on the TrajeDi weight: J_i >= (1 - tolerance) J_ref (agents/guard.py)."""

    mode: Literal["off", "lagrange", "gate", "restore"] = "off"
    """'off': the weight is alpha (every existing config and result); 'lagrange': alpha_eff =
    alpha / (1 + lambda), lambda updated by projected gradient ascent on the constraint
    violation; 'gate': alpha_eff = alpha while the constraint holds (slack >= 0), else 0;
    'restore': the repairing guard (`RestoreGuard`, docs/design.md §11): a fresh greedy
    evaluation every `check_every` updates against a floor, and a member below it for
    `patience` checks is restored to its last snapshot that met it, with alpha cut by
    `alpha_cut`. The fields below marked 'restore' apply to this mode only."""
    reference: Literal["own_best"] = "own_best"
    """J_ref: 'own_best' = the running maximum of the member's own EMA return (what it could
    already do)."""
    tolerance: float = 0.03
    """Allowed relative drop below the reference, in [0, 1): the constraint is
    J_hat >= J_ref - tolerance * |J_ref|; in mode 'restore' with floor 'best_eval', the floor's
    drop below the best evaluation. Our choice (not tuned)."""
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

    floor: Literal["fixed", "best_eval", "curve"] = "fixed"
    """'restore': the floor of the greedy evaluation. 'fixed': `floor_value`, an absolute score
    set from outside the run (e.g. 0.9 x the alpha-0 pool's mean member SP), so it cannot
    drift; 'best_eval': (1 - tolerance) x the best greedy evaluation of this member so far
    (fresh games on fixed decks, never replay); 'curve': `floor_curve`, a score per learner
    update set from outside the run (e.g. 0.9 x an alpha-0 pilot's greedy SP at each update,
    `launch/guard_curve.py`), so a member that is still learning is held to what an alpha-0
    member reached by the same update, not to the level it reaches only at the end."""
    floor_value: float | None = None
    """'restore' with floor 'fixed': the floor, a finite score (required there)."""
    floor_curve: tuple[tuple[float, float], ...] = ()
    """'restore' with floor 'curve' (required there, at least one point): (update, score)
    points, updates >= 0 and strictly increasing, scores finite. The floor of a check is the
    linear interpolation of the points at the member's kept updates (the update count minus
    the updates lost to restores: a restored member is as old as the snapshot it got back,
    plus what it learned since), held at the first / last score before / after them."""
    break_margin: float | None = None
    """'restore': null (the default, the first version of this mode): one level, a check below
    the floor counts towards a restore. A number m in [0, 1): two levels. The floor becomes a
    gate: a check below it pauses the TrajeDi weight (0 until a check meets the floor again,
    then the ramp starts over) and keeps no snapshot, but only a check below the break level
    floor - m x |floor| counts towards `patience` and a restore. A check between the two is a
    dip, logged as `learner/guard_dips`. The run's final check still restores any armed member
    below the floor itself. Why: at one level a member still learning dips just under the
    floor and is restored for it (small Hanabi: 11 of 12 restores), and a restored member
    relearning just under a floor curve is restored again at every check (the standstill,
    RESULTS.md); at two levels both pause instead, and only a broken member is restored."""
    dip_weight: Literal["pause", "keep"] = "pause"
    """'restore' with two levels (`break_margin` set): the TrajeDi weight below the floor.
    'pause': 0 until a check meets the floor again, then the ramp starts over (the member
    learns as an alpha-0 member would while it is below the floor). 'keep': the weight goes on
    as it was; the floor then only decides which snapshots are kept (and the final check), and
    the break level alone triggers restores. Why 'keep' exists: to test whether the pause stops
    a member from crossing the valley of low SP between two codes. Measured on the signalling
    game it does not: with 'keep' the members broke instead (about three times the restores
    and undone updates of 'pause', and no more diversity; RESULTS.md, "Two levels")."""
    check_every: int = 50
    """'restore': learner updates between two greedy evaluations of the member, >= 1. Our
    choice (not tuned): the cost per update is one evaluation / check_every."""
    eval_games: int = 32
    """'restore': greedy self-play games per evaluation, >= 1 (one batched call). Our choice."""
    eval_seed: int = 999_983
    """'restore': env seed of the evaluation games, >= 0: every check plays the same decks, so
    two checks differ only by the weights. Away from the run's `eval.seed * 1000 + k` decks, so
    the guard does not pick snapshots on the games the final evaluation reports."""
    patience: int = 2
    """'restore': consecutive checks below the floor before a restore, >= 1. Our choice."""
    alpha_cut: float = 0.5
    """'restore': factor on the member's alpha scale at each restore, in (0, 1] (after k restores
    and no regrowth the weight is alpha x alpha_cut^k). Our choice (not tuned)."""
    alpha_regrow: float = 1.0
    """'restore': factor on the member's alpha scale at every later check that meets the floor,
    >= 1, the scale capped at 1 (the configured alpha): a restore multiplies the scale by
    `alpha_cut`, and each check the member passes afterwards multiplies it by `alpha_regrow`, so
    the weight climbs back towards alpha until the next break (multiplicative decrease,
    multiplicative increase). 1 (the default): no regrowth, the cut is for good (the first
    version of this mode). A cut of 0.01 without regrowth leaves an alpha too small to move Q
    values (RESULTS.md, "The repairing guard"); regrowth probes back towards the largest weight
    the member holds its floor under."""
    replay_on_restore: Literal["keep", "forget"] = "keep"
    """'restore': what a restore does to the member's replay. 'keep' (the first version of this
    mode): nothing, the episodes played since the snapshot stay drawable. 'forget': those
    episodes (the member played only later snapshot versions in them, SP and XP buffers) get
    priority 0 and are never drawn again, until new episodes overwrite their slots. Why
    'forget' exists: on small Hanabi a restored member relapsed within 100 updates 18 times at
    a TrajeDi weight down to ~1e-7, so its relapse came from what the restore kept, and the
    replay is the one state it keeps (RESULTS.md, "Small Hanabi: the collapse setting"). On the
    signalling game 'keep' held (a restored member relapsed only while its weight stayed high)."""
    ramp_updates: int = 200
    """'restore': updates over which the weight rises linearly from 0 to alpha x scale
    after the member (re)arms (its first check that meets the floor, and each restore), an
    int >= 0; 0: the weight jumps to its full value at once (the first version of this mode).
    Our choice (not tuned): 200 = 4 checks at the default `check_every`, so the guard sees the
    member, and keeps snapshots, at 1/4, 1/2 and 3/4 of the weight before the full one (a jump
    from 0 to alpha 5 broke a member within ~40 updates; RESULTS.md, "The repairing guard")."""

    def __post_init__(self) -> None:
        if self.mode == "restore":
            check(self.floor != "fixed" or (self.floor_value is not None
                                            and math.isfinite(self.floor_value)), "floor_value",
                  f"floor 'fixed' needs a finite floor_value (a score), got {self.floor_value}")
            if self.floor == "curve":
                check_curve(self.floor_curve)
        check(self.break_margin is None or (math.isfinite(self.break_margin)
                                            and 0.0 <= self.break_margin < 1.0), "break_margin",
              f"must be in [0, 1), or null, got {self.break_margin}")
        check(self.check_every >= 1, "check_every", f"must be >= 1, got {self.check_every}")
        check(self.eval_games >= 1, "eval_games", f"must be >= 1, got {self.eval_games}")
        check(0 <= self.eval_seed <= 2**32 - 1, "eval_seed",
              f"must be in [0, 2^32 - 1], got {self.eval_seed}")
        check(self.patience >= 1, "patience", f"must be >= 1, got {self.patience}")
        check(math.isfinite(self.alpha_cut) and 0.0 < self.alpha_cut <= 1.0, "alpha_cut",
              f"must be in (0, 1], got {self.alpha_cut}")
        check(math.isfinite(self.alpha_regrow) and self.alpha_regrow >= 1.0, "alpha_regrow",
              f"must be finite and >= 1, got {self.alpha_regrow}")
        check(isinstance(self.ramp_updates, int) and not isinstance(self.ramp_updates, bool)
              and self.ramp_updates >= 0, "ramp_updates",
              f"must be an int >= 0, got {self.ramp_updates!r}")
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


def check_curve(curve: Any) -> None:
    """ConfigError naming `floor_curve` unless it is a valid floor curve (see the field)."""
    pts = list(curve) if isinstance(curve, (list, tuple)) else None
    check(bool(pts), "floor_curve",
          f"floor 'curve' needs at least one [update, score] point, got {curve!r}")
    assert pts is not None
    for i, pt in enumerate(pts):
        ok = isinstance(pt, (list, tuple)) and len(pt) == 2 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in pt)
        check(ok, "floor_curve", f"point {i} must be a pair [update, score] of finite numbers, got {pt!r}")
        check(pt[0] >= 0, "floor_curve", f"point {i}: the update must be >= 0, got {pt[0]}")
        check(i == 0 or pt[0] > pts[i - 1][0], "floor_curve",
              f"point {i}: updates must be strictly increasing, got {pts[i - 1][0]} then {pt[0]}")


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
        if cfg.mode in ("off", "restore"):
            raise ValueError(f"RewardGuard: mode {cfg.mode!r} has no multiplier guard (use the "
                             "weight alpha, or RestoreGuard)")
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


@dataclass
class RestoreDecision:
    """What one `RestoreGuard.check` decided."""

    keep: bool
    """The evaluated weights met the floor: keep them (weights, target, optimiser) as the
    member's last good snapshot."""
    restore: bool
    """The member has been below the floor for `patience` checks (or at the final check, once):
    load its last good snapshot."""
    floor: float
    """The floor this check was held to (NaN at the first check of floor 'best_eval')."""
    estimate: float
    """The greedy evaluation just made."""
    weight: float
    """The TrajeDi weight of the next update (`RestoreGuard.weight_at`): 0 before the member
    has met the floor, then rising over `ramp_updates` to alpha x scale (`RestoreGuard`)."""
    restores: int
    """Restores so far (this one included)."""
    updates_lost: int
    """Updates undone by all restores so far (this one included), each counted once."""
    lost: int
    """Updates undone by this check's restore (0 without one)."""
    dip: bool = False
    """Two levels (`break_margin` set): the evaluation fell below the floor but not below the
    break level: nothing is restored (and with `dip_weight` 'pause' the weight is paused)."""


class RestoreGuard:
    """The repairing guard of one member (mode 'restore'; docs/design.md §11). The member's
    learner calls `check` every `check_every` updates with a fresh greedy evaluation of its
    current weights and acts on the decision (keeps or restores its networks and optimiser);
    the rule itself holds no weights. No torch, no Ray.

    Per check, with E the evaluation and F the floor (fixed; or (1 - tolerance) x the best E so
    far, taken before this E; or the floor curve at u - updates lost, the member's kept updates):

        E >= F:  below <- 0, keep these weights as the last good (at update u);
                 if not armed: armed <- True, the ramp starts at u
                 else: scale <- min(1, scale x alpha_regrow)
                 if paused: paused <- False, the ramp starts again at u
        E <  F:  below <- below + 1; if armed and (below >= patience or this is the final
                 check): restore the last good, restores += 1, scale <- scale x alpha_cut,
                 below <- 0, paused <- False, the ramp starts again at u,
                 updates lost += u - max(u_good, u_last_restore)   (each update counted once)

    With two levels (`break_margin` m set) the case E < F splits at the break level
    B = F - m |F|: every such check while armed pauses the weight (paused <- True; with
    `dip_weight` 'keep' the weight is never paused), and B <= E < F is a dip (dips += 1,
    below <- 0, no restore) unless it is the final check; E < B is the case above.

    The TrajeDi weight of update v (`weight_at`) is 0 until the member first meets the floor
    (there is nothing to restore before that) and while it is paused; then, with u0 the update the ramp started at
    and R = `ramp_updates`, alpha x scale x min(1, (v - u0) / R) (R = 0: no ramp). The scale
    starts at 1; with `alpha_regrow` 1 it is alpha_cut^restores.

    The final check (`final_due`, `check(..., final=True)`) is made once when the run's budget
    ends, so a run never ends on weights the guard has not seen.
    """

    def __init__(self, cfg: TrajediGuardConfig, alpha: float):
        if cfg.mode != "restore":
            raise ValueError(f"RestoreGuard: needs mode 'restore', got {cfg.mode!r}")
        if not (math.isfinite(alpha) and alpha >= 0.0):
            raise ValueError(f"RestoreGuard: alpha must be finite and >= 0, got {alpha}")
        self.cfg, self.alpha = cfg, float(alpha)
        self.checks = 0
        self.armed = False
        self.below = 0
        self.restores = 0
        self.scale = 1.0  # the weight's factor on alpha: x alpha_cut per restore, x alpha_regrow per pass
        self.updates_lost = 0
        self.good_update = -1
        self.last_restore = -1
        self.ramp_from = -1  # the update the weight's ramp started at (arming or the last restore)
        self.last_check = -1  # the update of the last check
        self.best = math.nan
        self.last_eval = math.nan
        self.last_floor = math.nan
        self.paused = False  # two levels: the last check fell below the floor, the weight is 0
        self.dips = 0  # two levels: checks below the floor but above the break level

    @property
    def weight(self) -> float:
        """The full TrajeDi weight the ramp rises to: alpha x scale once armed (alpha x
        alpha_cut^restores without regrowth), 0 before."""
        return self.alpha * self.scale if self.armed else 0.0

    def weight_at(self, update: int) -> float:
        """The TrajeDi weight of update `update` (the one that brings the update count to
        `update`): `weight` x min(1, (update - ramp start) / ramp_updates)."""
        full, ramp = (0.0 if self.paused else self.weight), self.cfg.ramp_updates
        if ramp == 0 or full == 0.0:
            return full
        return full * min(1.0, max(int(update) - self.ramp_from, 0) / ramp)

    def floor(self, update: int | None = None) -> float:
        """The floor an evaluation is held to (NaN: none yet, the first 'best_eval' check).
        Floor 'curve' needs `update`, the member's kept updates (`check` passes the update
        count minus the updates lost to restores); the others ignore it."""
        if self.cfg.floor == "fixed":
            return float(self.cfg.floor_value)  # type: ignore[arg-type]  # checked in the config
        if self.cfg.floor == "curve":
            if update is None:
                raise ValueError("RestoreGuard.floor: floor 'curve' needs the update")
            pts = np.asarray(self.cfg.floor_curve, dtype=np.float64)   # [P, 2] (update, score)
            return float(np.interp(float(update), pts[:, 0], pts[:, 1]))  # held at the ends
        return self.best - self.cfg.tolerance * abs(self.best)

    def due(self, num_updates: int) -> bool:
        """A check is due after update `num_updates`."""
        return num_updates > 0 and num_updates % self.cfg.check_every == 0

    def final_due(self, num_updates: int) -> bool:
        """The final check, when the run ends after update `num_updates`, has work to do: the
        weights were not checked at this update, or they were, fell below the floor while armed
        and were not restored (patience, or a dip of two levels). A check at this update that
        met the floor, restored, or found nothing to restore (not armed) has already seen these
        very weights."""
        if self.last_check != int(num_updates):
            return True
        # below the floor (a NaN floor is met) and not restored at that check
        return self.armed and self.last_eval < self.last_floor and self.last_restore != self.last_check

    def check(self, estimate: float, num_updates: int, final: bool = False) -> RestoreDecision:
        """Fold in the greedy evaluation `estimate` of the weights after update `num_updates`.
        `final`: the run ends after this check, so an armed member below the floor is restored
        at once (patience does not apply: no later check could catch it)."""
        x = float(estimate)
        if not math.isfinite(x):
            raise ValueError(f"RestoreGuard.check: the evaluation must be finite, got {x}")
        u = int(num_updates)
        # floor 'curve' is read at the member's kept updates (its learning age), not the update
        # count: a restore takes the networks back to an older snapshot, and judging that
        # snapshot against the curve's later, higher floor would restore it again every
        # `patience` checks, for good (a ratchet the first version of this mode fell into)
        floor = self.floor(u - self.updates_lost)
        met = not x < floor  # a NaN floor (nothing evaluated yet) is met
        self.checks += 1
        self.last_check = u
        self.last_eval, self.last_floor = x, floor
        self.best = x if math.isnan(self.best) else max(self.best, x)
        restore, lost, dip = False, 0, False
        margin = self.cfg.break_margin
        if met:
            if not self.armed or self.paused:
                self.ramp_from = u
            if self.armed:  # (alpha_regrow 1 leaves the scale as it is: it is <= 1)
                self.scale = min(1.0, self.scale * self.cfg.alpha_regrow)
            self.below, self.armed, self.good_update, self.paused = 0, True, u, False
        elif margin is not None and self.armed and not final and not x < floor - margin * abs(floor):
            # two levels, a dip: below the gate but above the break level; nothing is undone
            dip, self.below = True, 0
            self.dips += 1
        else:
            self.below += 1
            if self.armed and (self.below >= self.cfg.patience or final):
                # updates done since the kept snapshot or, after an earlier restore to it, since
                # that restore (the ones before were undone and counted then)
                restore = True
                lost = u - max(self.good_update, self.last_restore)
                self.last_restore = self.ramp_from = u
                self.restores += 1
                self.scale *= self.cfg.alpha_cut
                self.updates_lost += lost
                self.below, self.paused = 0, False
        if not (met or restore) and self.armed and margin is not None and self.cfg.dip_weight == "pause":
            self.paused = True  # two levels: below the floor (a dip or a break) pauses the weight
        return RestoreDecision(keep=met, restore=restore, floor=floor, estimate=x,
                               weight=self.weight_at(u + 1), restores=self.restores,
                               updates_lost=self.updates_lost, lost=lost, dip=dip)

    def state_dict(self) -> dict[str, Any]:
        """Everything `check` and `weight_at` depend on, as plain Python numbers."""
        return {"checks": self.checks, "armed": self.armed, "below": self.below,
                "restores": self.restores, "scale": self.scale, "updates_lost": self.updates_lost,
                "good_update": self.good_update, "last_restore": self.last_restore,
                "ramp_from": self.ramp_from, "last_check": self.last_check, "best": self.best,
                "last_eval": self.last_eval, "last_floor": self.last_floor,
                "paused": self.paused, "dips": self.dips}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict()`'s output. A state saved before the ramp and the final check
        existed has no "ramp_from" / "last_check": its ramp counts as started before update 0
        (done after `ramp_updates`), and its last check as unknown (the final check evaluates)."""
        self.checks, self.below = int(state["checks"]), int(state["below"])
        self.armed = bool(state["armed"])
        self.restores, self.updates_lost = int(state["restores"]), int(state["updates_lost"])
        # a state saved before `alpha_regrow` existed: its scale was alpha_cut^restores
        self.scale = float(state.get("scale", self.cfg.alpha_cut ** self.restores))
        self.good_update, self.last_restore = int(state["good_update"]), int(state["last_restore"])
        self.ramp_from = int(state.get("ramp_from", -1))
        self.last_check = int(state.get("last_check", -1))
        self.best, self.last_eval = float(state["best"]), float(state["last_eval"])
        self.last_floor = float(state["last_floor"])
        # a state saved before two levels existed: never paused, no dips
        self.paused, self.dips = bool(state.get("paused", False)), int(state.get("dips", 0))
