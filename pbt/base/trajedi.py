r"""TrajeDi: the discounted trajectory Jensen-Shannon divergence and its gradient estimators.

Everything is batched and in log space: a Hanabi game has 60-90 action steps, and pi(tau)
underflows float32 long before the end of one. Notation (docs/design.md §1): n members
pi_1..pi_n; a trajectory tau has T(tau) valid steps; ``logp[j, ..., t] = log pi_j(a_t | tau_t)``
is the log-probability member j gives to the action actually taken at step t.

Local action kernel (eq. 4 with the exponent gamma^|t - t'|, 0^0 = 1; docs/design.md §2)::

    log delta_j,t = sum_{t' valid} gamma^|t - t'| * log pi_j(a_t' | tau_t')
    log delta_hat_t = logsumexp_j(log delta_j,t) - log n          (delta_hat = mean_j delta_j)

gamma = 1 gives log pi_j(tau) at every t; gamma = 0 gives log pi_j(a_t | tau_t).

TrajeDi (eq. 5, 1/T read as 1/T(tau); docs/design.md §3)::

    JSD_gamma = (1/n) sum_i E_{tau ~ pi_i} [ (1/T) sum_t (log delta_i,t - log delta_hat_t) ]

0 <= JSD_gamma <= log n; gamma = 1 is H(pi_hat) - mean_i H(pi_i) over trajectory distributions.
The tangent lower bound JSD~_gamma replaces -log(n delta_hat_t) by 1 - n delta_hat_t.

Gradient estimators for member i, from trajectories sampled by pi_i only (sg = stop-gradient,
pi_hat(tau) = mean_j pi_j(tau), every ratio formed as exp of a log-space sum):

* ``"tangent"`` (eq. 6, docs/design.md §4), surrogate per trajectory::

      L = (1/T) sum_t [ sg(pi_hat/pi_i * delta_i,t) * log delta_i,t
                        + sg(delta_hat_t - (1/n) log delta_i,t) * log pi_i(tau) ]

  grad L = -(eq. 6). Eq. 6 drops a term that vanishes for fixed T or gamma = 1 but not, in
  general, when T(tau) varies; ``include_score_term=True`` keeps it (docs/design.md §5).

* ``"exact"`` (docs/design.md §6), an unbiased estimator of grad JSD_gamma itself; nothing is
  dropped, so it is exact for variable lengths too::

      L = -(1/n)(1/T) sum_t [ sg(log delta_i,t - log delta_hat_t) * log pi_i(tau)
                              + sg(1 - (pi_hat/pi_i)(delta_i,t / delta_hat_t)) * log delta_i,t ]

  At gamma = 1 the second coefficient is exactly 0 (REINFORCE with reward (1/n) log(pi_i/pi_hat)).

Off-policy use (docs/design.md §7): with trajectories from a behaviour policy mu, each term is
weighted by rho = pi_i(tau)/mu(tau) (``is_level="trajectory"``, unbiased) or by the local
rho_t = exp(sum_t' gamma^|t-t'| (log pi_i,t' - log mu_t')) on term t (``"local"``, lower variance,
biased unless mu = pi_i), optionally truncated rho -> min(rho, c) (biased, finite variance).

Usage in a learner (``batch.logp_mu`` and ``batch.mask`` are ``[B, T]``)::

    logp = torch.stack([member_logp(j, batch) for j in range(n)])   # [n, B, T]; row i has grad
    loss, extras = trajedi_surrogate(logp, i, batch.mask, gamma=0.5, estimator="exact",
                                     log_mu=batch.logp_mu, is_clip=2.0)
    (rl_loss + alpha * loss).backward()                           # ascends JSD_gamma
    logger.write({f"trajedi/{k}": v.item() for k, v in extras.items()})

Numerical guards (documented bounds, both far outside any sane training regime):

* Log-probabilities are clamped below at ``LOG_PROB_FLOOR`` (-1e30, or less in magnitude for
  low-precision dtypes) so that log(0) = -inf (a deterministic member) gives delta = 0 without
  the NaN of 0 * inf.
* Every exponential of a log-ratio inside the surrogate (pi_hat/pi_i * delta ratios, importance
  weights, and their products) is clamped at ``max_log_ratio`` (default ``MAX_LOG_RATIO`` = 40,
  e^40 ~ 2.4e17): a rare huge ratio gives a large finite coefficient, never inf/NaN, at the
  price of bias on such trajectories. The coefficients are computed in float64 from detached
  inputs; only member i's own log-probabilities carry gradient, in their own dtype.
"""

from __future__ import annotations

import functools
import math
import numbers
import operator
from typing import Literal

import torch
from torch import Tensor

__all__ = [
    "LOG_PROB_FLOOR",
    "MAX_LOG_RATIO",
    "action_kernel_matrix",
    "divergence_terms",
    "jsd_gamma_exact",
    "jsd_gamma_mc",
    "jsd_gamma_tangent_exact",
    "log_kernel",
    "trajedi_surrogate",
]

LOG_PROB_FLOOR = -1e30
"""Log-probabilities below this are raised to it (log 0 = -inf would give 0 * inf = NaN)."""

MAX_LOG_RATIO = 40.0
"""Default clamp on the log of every ratio/weight exponentiated by the surrogate (e^40 ~ 2.4e17)."""

Estimator = Literal["tangent", "exact"]
ISLevel = Literal["trajectory", "local"]


# --------------------------------------------------------------------------------------------
# Validation helpers: every error names the argument, what was expected and what was given.


def _check_gamma(gamma: float) -> float:
    if isinstance(gamma, bool) or not isinstance(gamma, numbers.Real):
        raise ValueError(f"gamma must be a real number in [0, 1], got "
                         f"{type(gamma).__name__} {gamma!r}")
    g = float(gamma)
    if not 0.0 <= g <= 1.0:  # also rejects NaN
        raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
    return g


def _check_tensor(x: object, name: str, shape: tuple[int, ...] | None = None, *,
                  what: str = "", floating: bool = True, boolean: bool = False) -> None:
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor{what}, got {type(x).__name__}")
    if boolean and x.dtype != torch.bool:
        raise ValueError(f"{name} must be a bool tensor{what}, got dtype {x.dtype}")
    if floating and not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor{what}, got dtype {x.dtype}")
    if shape is not None and tuple(x.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {list(shape)}{what}, got {list(x.shape)}")


def _check_ndim(x: Tensor, name: str, ndim: int, what: str) -> None:
    _check_tensor(x, name, what=what)
    if x.dim() != ndim:
        raise ValueError(f"{name} must be a {ndim}-D tensor {what}, got shape {list(x.shape)}")


def _check_population(n: int, name: str = "logp") -> None:
    if n < 2:
        raise ValueError(f"{name}: the population size n = {name}.shape[0] must be >= 2, got n={n}")


def _log_floor(dtype: torch.dtype, T: int) -> float:
    # A sum of up to T floored terms (kernel, log pi(tau)) must stay finite in `dtype`.
    return max(LOG_PROB_FLOOR, -torch.finfo(dtype).max / (4.0 * (T + 1)))


# --------------------------------------------------------------------------------------------
# Kernels.


@functools.lru_cache(maxsize=64)
def _kernel_matrix_cpu64(T: int, gamma: float) -> Tensor:
    idx = torch.arange(T, dtype=torch.float64)
    dist = (idx[:, None] - idx[None, :]).abs()  # [T, T]
    # torch.pow(0., 0.) == 1, which is the 0^0 = 1 convention eq. 4 needs at gamma = 0.
    return torch.pow(torch.tensor(gamma, dtype=torch.float64), dist)


def action_kernel_matrix(T: int, gamma: float, *, dtype: torch.dtype = torch.float32,
                         device: torch.device | str | None = None) -> Tensor:
    """The [T, T] matrix of gamma^|t - t'| (0^0 = 1, so gamma = 0 gives the identity).

    Built in float64 and then cast, so entries that underflow ``dtype`` become exactly 0.
    Returns a fresh tensor (the float64 master copy is cached).
    """
    if isinstance(T, bool) or not isinstance(T, numbers.Integral) or T < 0:
        raise ValueError(f"T must be a non-negative int, got {T!r}")
    g = _check_gamma(gamma)
    return _kernel_matrix_cpu64(int(T), g).to(device=device, dtype=dtype, copy=True)


@functools.lru_cache(maxsize=256)
def _kernel_matrix_on(T: int, gamma: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    """`action_kernel_matrix` kept per (T, gamma, dtype, device), read-only: on an accelerator
    a fresh copy would be a blocking host-to-device transfer (a sync) on every call."""
    return _kernel_matrix_cpu64(T, gamma).to(device=device, dtype=dtype, copy=True)


def _masked_logp(logp: Tensor, mask: Tensor) -> Tensor:
    """Zero at masked steps (whatever was there, NaN included), floored elsewhere."""
    x = torch.where(mask, logp, torch.zeros((), dtype=logp.dtype, device=logp.device))
    return x.clamp_min(_log_floor(logp.dtype, logp.shape[-1]))


def _kernel_of_masked(x: Tensor, mask: Tensor, gamma: float) -> Tensor:
    """log delta from already masked/floored log-probabilities x [..., T]."""
    if gamma == 0.0:
        ld = x  # identity kernel, exact
    elif gamma == 1.0:
        ld = x.sum(-1, keepdim=True).expand(x.shape)  # same op as log pi(tau): bitwise equal
    else:
        ld = x @ _kernel_matrix_on(x.shape[-1], gamma, x.dtype, x.device)
    return torch.where(mask, ld, torch.zeros((), dtype=x.dtype, device=x.device))


def log_kernel(logp: Tensor, mask: Tensor, gamma: float) -> Tensor:
    """log delta_t = sum_{t' valid} gamma^|t - t'| log p_t' (eq. 4), 0 at masked t.

    Args:
        logp: [..., T] log pi_j(a_t | tau_t); values at masked steps are ignored (may be NaN).
            Values below ``LOG_PROB_FLOOR`` (e.g. -inf) are raised to it, so delta is then ~0.
        mask: [..., T] bool, broadcastable against ``logp``; True where step t exists.
        gamma: action discount in [0, 1].

    Returns:
        [broadcast(...), T] log delta_t. |t - t'| is the distance in array indices, which is the
        step distance when the mask is a prefix (the usual end padding).
    """
    g = _check_gamma(gamma)
    _check_tensor(logp, "logp", what=" [..., T]")
    if logp.dim() < 1:
        raise ValueError(f"logp must have at least 1 dimension [..., T], got shape "
                         f"{list(logp.shape)}")
    _check_tensor(mask, "mask", what=" [..., T]", floating=False, boolean=True)
    try:
        torch.broadcast_shapes(logp.shape, mask.shape)
    except RuntimeError:
        raise ValueError(f"mask shape {list(mask.shape)} does not broadcast against logp shape "
                         f"{list(logp.shape)}") from None
    if mask.dim() < 1 or mask.shape[-1] != logp.shape[-1]:
        raise ValueError(f"mask must have the same last (time) dimension as logp "
                         f"({logp.shape[-1]}), got shape {list(mask.shape)}")
    return _kernel_of_masked(_masked_logp(logp, mask), mask, g)


def _population_kernels(logp: Tensor, mask: Tensor,
                        gamma: float) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Kernels of n members on the same trajectories.

    logp [n, *batch, T] (member axis first), mask broadcastable to [*batch, T]. Returns
    ld [n, *batch, T], log_pi [n, *batch], log_dhat [*batch, T], inv_len [*batch], mask [*batch, T].
    """
    n = logp.shape[0]
    mask = torch.broadcast_to(mask, logp.shape[1:])
    x = _masked_logp(logp, mask)  # [n, *batch, T]
    ld = _kernel_of_masked(x, mask, gamma)  # [n, *batch, T]
    log_pi = x.sum(-1)  # [n, *batch]
    log_dhat = torch.logsumexp(ld, dim=0) - math.log(n)  # [*batch, T]
    # Trajectories with no valid step contribute 0 (their per-step sums are 0).
    inv_len = 1.0 / mask.sum(-1).clamp_min(1).to(logp.dtype)  # [*batch]
    return ld, log_pi, log_dhat, inv_len, mask


def _terms_from_kernels(ld, log_dhat, inv_len, mask, n: int, tangent: bool) -> Tensor:
    if tangent:
        # -log(n delta_hat) -> 1 - n delta_hat, i.e. -log delta_hat -> log n + 1 - n delta_hat
        step = ld + (math.log(n) + 1.0) - torch.exp(log_dhat + math.log(n))
    else:
        step = ld - log_dhat
    step = torch.where(mask, step, torch.zeros((), dtype=step.dtype, device=step.device))
    return step.sum(-1) * inv_len


def divergence_terms(logp: Tensor, mask: Tensor, gamma: float, *, tangent: bool = False) -> Tensor:
    """Per-trajectory TrajeDi terms of every member on a shared set of trajectories.

    Args:
        logp: [n, *batch, T] log pi_j(a_t | tau_t) of member j (axis 0) on each trajectory.
        mask: bool, broadcastable to [*batch, T].
        gamma: action discount in [0, 1].
        tangent: if True, the tangent-bound integrand (log delta_j,t + log n + 1 - n delta_hat_t).

    Returns:
        [n, *batch]: (1/T) sum_t (log delta_j,t - log delta_hat_t). JSD_gamma is the mean over i
        of E_{tau ~ pi_i} of row i.
    """
    g = _check_gamma(gamma)
    _check_tensor(logp, "logp", what=" [n, *batch, T]")
    if logp.dim() < 2:
        raise ValueError(f"logp must be at least 2-D [n, *batch, T], got shape {list(logp.shape)}")
    _check_population(logp.shape[0])
    _check_tensor(mask, "mask", what=" [*batch, T]", floating=False, boolean=True)
    try:
        torch.broadcast_to(mask, logp.shape[1:])
    except RuntimeError:
        raise ValueError(f"mask shape {list(mask.shape)} does not broadcast to logp's batch shape "
                         f"{list(logp.shape[1:])}") from None
    ld, _, log_dhat, inv_len, m = _population_kernels(logp, mask, g)
    return _terms_from_kernels(ld, log_dhat, inv_len, m, logp.shape[0], tangent)


# --------------------------------------------------------------------------------------------
# Exact values by enumeration and the Monte-Carlo estimate.


def _check_enumerated(logp: Tensor, mask: Tensor, log_env: Tensor | None) -> None:
    _check_ndim(logp, "logp", 3, "[n, K, T]")
    n, K, T = logp.shape
    _check_population(n)
    _check_tensor(mask, "mask", (K, T), what=" [K, T] (K, T from logp)", floating=False,
                  boolean=True)
    if log_env is not None:
        _check_tensor(log_env, "log_env", (K,), what=" [K]")


def _exact(logp: Tensor, mask: Tensor, gamma: float, log_env: Tensor | None,
           tangent: bool) -> Tensor:
    g = _check_gamma(gamma)
    _check_enumerated(logp, mask, log_env)
    n = logp.shape[0]
    ld, log_pi, log_dhat, inv_len, m = _population_kernels(logp, mask, g)
    terms = _terms_from_kernels(ld, log_dhat, inv_len, m, n, tangent)  # [n, K]
    log_p = log_pi if log_env is None else log_pi + log_env  # [n, K] log P(tau_k | pi_i)
    # Where P underflows to 0, terms are finite (floored logs), so 0 * term = 0, no NaN.
    return (torch.exp(log_p) * terms).sum(-1).mean(0)


def jsd_gamma_exact(logp: Tensor, mask: Tensor, gamma: float,
                    log_env: Tensor | None = None) -> Tensor:
    """JSD_gamma (eq. 5, 1/T read as 1/T(tau)) by enumeration of all K trajectories.

    The reference every estimator is tested against; differentiable (its autograd gradient is the
    reference gradient).

    Args:
        logp: [n, K, T] log pi_j(a_t | tau_t) of member j on enumerated trajectory k (masked
            steps ignored). log 0 = -inf is allowed (deterministic members).
        mask: [K, T] bool, True where step t of trajectory k exists.
        gamma: action discount in [0, 1].
        log_env: [K] log epsilon(tau_k), the environment's (chance) factor of P(tau | pi);
            None for a deterministic environment. It cancels inside the logs and only weights.

    Returns:
        Scalar (1/n) sum_i sum_k P(tau_k|pi_i) (1/T_k) sum_t (log delta_i,t - log delta_hat_t),
        with P(tau|pi_i) = exp(log_env + sum_t logp_i,t). Trajectories with T = 0 contribute 0.
    """
    return _exact(logp, mask, gamma, log_env, tangent=False)


def jsd_gamma_tangent_exact(logp: Tensor, mask: Tensor, gamma: float,
                            log_env: Tensor | None = None) -> Tensor:
    """The tangent lower bound JSD~_gamma by enumeration (same arguments as `jsd_gamma_exact`).

    -log(n delta_hat_t) is replaced by its tangent at 1, 1 - n delta_hat_t, so the result is
    <= `jsd_gamma_exact` (-log x >= 1 - x). Its gradient is what the ``"tangent"`` estimator
    estimates (exactly, on fixed-T trees; see `trajedi_surrogate`).
    """
    return _exact(logp, mask, gamma, log_env, tangent=True)


def jsd_gamma_mc(logp: Tensor, mask: Tensor, gamma: float, weight: Tensor | None = None, *,
                 self_normalize: bool = False) -> Tensor:
    """Monte-Carlo JSD_gamma from B trajectories sampled by each member.

    Args:
        logp: [n, n, B, T], ``logp[i, j]`` = log pi_j on the B trajectories sampled by pi_i.
        mask: [n, B, T] bool, the steps of member i's trajectories.
        gamma: action discount in [0, 1].
        weight: [n, B] importance weights (e.g. pi_i(tau)/mu(tau)); None = all 1.
        self_normalize: False gives the unbiased (1/B) sum_b w_b g_b; True gives
            sum_b w_b g_b / sum_b w_b (biased, lower variance; exact weighting then takes
            w = P(tau | pi_i) directly).

    Returns:
        Scalar (1/n) sum_i mean_b [ w_i,b (1/T) sum_t (log delta_i,t - log delta_hat_t) ].
        Its standard error is sqrt(sum_i Var_i / B) / n with Var_i the variance of member i's
        per-trajectory terms (`divergence_terms`).
    """
    g = _check_gamma(gamma)
    _check_ndim(logp, "logp", 4, "[n, n, B, T]")
    n, n2, B, T = logp.shape
    _check_population(n)
    if n2 != n:
        raise ValueError(f"logp must have shape [n, n, B, T] (logp[i, j] = log pi_j on pi_i's "
                         f"samples), got {list(logp.shape)}")
    _check_tensor(mask, "mask", (n, B, T), what=" [n, B, T]", floating=False, boolean=True)
    if weight is not None:
        _check_tensor(weight, "weight", (n, B), what=" [n, B]")
    # Member axis j first: [n_j, n_i, B, T]; the mask [n_i, B, T] broadcasts.
    ld, _, log_dhat, inv_len, m = _population_kernels(logp.transpose(0, 1), mask, g)
    terms = _terms_from_kernels(ld, log_dhat, inv_len, m, n, tangent=False)  # [n_j, n_i, B]
    own = torch.diagonal(terms, dim1=0, dim2=1).movedim(-1, 0)  # [n, B]: j == i
    if weight is None:
        return own.mean(-1).mean(0)
    w = weight.to(own.dtype)
    if self_normalize:
        return ((w * own).sum(-1) / w.sum(-1)).mean(0)
    return (w * own).mean(-1).mean(0)


# --------------------------------------------------------------------------------------------
# The surrogate loss for one member.


def _check_surrogate_args(logp, member, mask, estimator, log_mu, is_level, is_clip,
                          sample_weight, include_score_term,
                          max_log_ratio, check_weights=True) -> tuple[int, int, int, int]:
    _check_ndim(logp, "logp", 3, "[n, B, T]")
    n, B, T = logp.shape
    _check_population(n)
    if isinstance(member, bool):
        raise ValueError(f"member must be an int in [0, {n}), got {member!r}")
    try:
        member = operator.index(member)
    except TypeError:
        raise ValueError(f"member must be an int in [0, {n}), got {type(member).__name__} "
                         f"{member!r}") from None
    if not 0 <= member < n:
        raise ValueError(f"member must be in [0, {n}) (n = logp.shape[0]), got {member}")
    _check_tensor(mask, "mask", (B, T), what=" [B, T] (B, T from logp)", floating=False,
                  boolean=True)
    if estimator not in ("tangent", "exact"):
        raise ValueError(f"estimator must be 'tangent' or 'exact', got {estimator!r}")
    if is_level not in ("trajectory", "local"):
        raise ValueError(f"is_level must be 'trajectory' or 'local', got {is_level!r}")
    if log_mu is not None:
        _check_tensor(log_mu, "log_mu", (B, T), what=" [B, T] (B, T from logp)")
    if is_clip is not None and (isinstance(is_clip, bool) or not isinstance(is_clip, numbers.Real)
                                or not float(is_clip) > 0.0):
        raise ValueError(f"is_clip must be None or a number > 0, got {is_clip!r}")
    if isinstance(max_log_ratio, bool) or not isinstance(max_log_ratio, numbers.Real) \
            or not float(max_log_ratio) > 0.0:
        raise ValueError(f"max_log_ratio must be a number > 0, got {max_log_ratio!r}")
    if include_score_term and estimator != "tangent":
        raise ValueError("include_score_term applies only to estimator='tangent' (the exact "
                         "estimator drops nothing)")
    if sample_weight is not None:
        _check_tensor(sample_weight, "sample_weight", (B,), what=" [B] (B from logp)")
        if not check_weights:  # the caller checked the values on the host (no device syncs)
            return n, B, T, member
        if bool((sample_weight < 0).any()) or not bool(torch.isfinite(sample_weight).all()):
            raise ValueError("sample_weight must be finite and non-negative")
        if not bool(sample_weight.sum() > 0):
            raise ValueError("sample_weight must have a positive sum")
    return n, B, T, member


def _log_importance(x_i: Tensor, log_mu: Tensor | None, mask: Tensor, gamma: float,
                    is_level: str, is_clip: float | None) -> tuple[Tensor, Tensor, Tensor]:
    """Detached float64 log rho, [B, 1] (trajectory) or [B, T] (local): truncated, the clipped
    flags, and before truncation (the last only for the logged statistics)."""
    B, T = mask.shape
    if log_mu is None:
        zeros = torch.zeros((B, 1) if is_level == "trajectory" else (B, T), dtype=x_i.dtype,
                            device=x_i.device)
        return zeros, torch.zeros(zeros.shape, dtype=torch.bool, device=x_i.device), zeros
    diff = x_i - _masked_logp(log_mu.detach().to(x_i.dtype), mask)  # [B, T], 0 at masked
    if is_level == "trajectory":
        log_rho = diff.sum(-1, keepdim=True)  # [B, 1] log pi_i(tau)/mu(tau)
    else:
        log_rho = _kernel_of_masked(diff, mask, gamma)  # [B, T] log rho_t
    if is_clip is None:
        return log_rho, torch.zeros(log_rho.shape, dtype=torch.bool, device=x_i.device), log_rho
    log_c = math.log(float(is_clip))
    return log_rho.clamp_max(log_c), log_rho > log_c, log_rho


def _ess(r: Tensor, count: Tensor) -> Tensor:
    """(sum r)^2 / (N sum r^2) of weights r that are 0 outside the N selected entries."""
    s1, s2 = r.sum(), (r * r).sum()
    return s1 * s1 / (count * s2.clamp_min(torch.finfo(r.dtype).tiny))


def _is_stats(log_rho: Tensor, clipped: Tensor, log_rho_raw: Tensor, log_ratio: Tensor,
              select: Tensor, valid_w: Tensor, max_log_ratio: float,
              dtype: torch.dtype) -> dict[str, Tensor]:
    # Masked reductions rather than boolean indexing: no host sync on an accelerator.
    zero = torch.zeros((), dtype=log_rho.dtype, device=log_rho.device)

    def selected(x: Tensor) -> Tensor:
        return torch.where(select, torch.exp(x.clamp_max(max_log_ratio)), zero)

    select = torch.broadcast_to(select, torch.broadcast_shapes(select.shape, log_rho.shape))
    r, r_raw = selected(log_rho), selected(log_rho_raw)
    count = select.sum().clamp_min(1).to(r.dtype)
    n_traj = valid_w.sum().clamp_min(1).to(r.dtype)
    return {
        "is_mean": (r.sum() / count).to(dtype),
        "is_max": r.max().to(dtype),  # rho > 0, so the zeros of unselected entries never win
        "is_ess": _ess(r, count).to(dtype),
        "is_ess_unclipped": _ess(r_raw, count).to(dtype),
        "is_clipped_frac": ((clipped & select).sum() / count).to(dtype),
        "log_ratio_mean": (torch.where(valid_w, log_ratio, zero).sum() / n_traj).to(dtype),
        "log_ratio_max": torch.where(valid_w, log_ratio, -math.inf).max().to(dtype),
    }


def trajedi_surrogate(logp: Tensor, member: int, mask: Tensor, gamma: float, *,
                      estimator: Estimator = "tangent",
                      log_mu: Tensor | None = None,
                      is_level: ISLevel = "trajectory",
                      is_clip: float | None = None,
                      sample_weight: Tensor | None = None,
                      include_score_term: bool = False,
                      max_log_ratio: float = MAX_LOG_RATIO,
                      check_weights: bool = True,
                      ) -> tuple[Tensor, dict[str, Tensor]]:
    """Surrogate loss whose gradient w.r.t. member i's parameters is minus a JSD-ascent direction.

    Args:
        logp: [n, B, T] log pi_j(a_t | tau_t) of every member j on B trajectories sampled by
            member ``member`` (or by the behaviour policy mu). Only ``logp[member]`` carries
            gradient: the other rows are detached here, so the TrajeDi gradient reaches only
            member i even if the caller built them with autograd on.
        member: i, the index of the member being trained.
        mask: [B, T] bool, True where step t of trajectory b exists.
        gamma: action discount in [0, 1].
        estimator: ``"tangent"``: grad(loss) = -(eq. 6), the paper's estimator of grad JSD~_gamma
            (docs/design.md §4). ``"exact"``: grad(loss) = -(docs/design.md §6), unbiased for
            grad JSD_gamma.
        log_mu: [B, T] log mu(a_t | tau_t) of the behaviour policy; None = on-policy (rho = 1).
        is_level: ``"trajectory"``: rho_b = pi_i(tau_b)/mu(tau_b) weights all of trajectory b's
            terms (unbiased). ``"local"``: rho_b,t = exp(sum_t' gamma^|t-t'| (logp_i,t' -
            log_mu_t')) weights term t (lower variance; biased unless mu = pi_i).
        is_clip: truncation bound c, rho -> min(rho, c) (as in Retrace / V-trace). Truncation
            BIASES the estimate (towards mu's distribution) in exchange for bounded variance.
            None = no truncation.
        sample_weight: [B] non-negative, e.g. priority-replay corrections, or the exact
            probabilities P(tau_b | pi_i) when all trajectories of a tree are enumerated.
            loss = sum_b w_b rho_b L_b / sum_b w_b (w = 1 by default). Treated as a constant.
        include_score_term: tangent only. Also keep the term eq. 6 drops, which makes the
            tangent estimator unbiased for grad JSD~_gamma on variable-length games
            (docs/design.md §5).
        max_log_ratio: clamp on the log of every exponentiated ratio/weight (overflow guard; see
            the module docstring).
        check_weights: check that ``sample_weight`` is finite, non-negative and of positive
            sum. Reading those values back is a host-device sync on an accelerator; a caller
            that checked the same on the host before moving the weights there passes False
            (the R2D2 learner). Shapes and dtypes are always checked.

    Returns:
        (loss, extras). With exact weighting (all trajectories, sample_weight = P(tau | pi_i),
        on-policy) on a tree where every trajectory has the same T, -grad(loss) for ``"tangent"``
        equals the autograd gradient of `jsd_gamma_tangent_exact` exactly; for ``"exact"`` it
        equals the gradient of `jsd_gamma_exact` on any tree. Where T(tau) varies (and
        gamma < 1), ``"tangent"`` differs from it unless ``include_score_term=True``
        (docs/design.md §5).
        extras (detached scalars, logp's dtype):
        ``"jsd"``: this member's (weighted) estimate of E_{pi_i}[(1/T) sum_t (log delta_i,t -
        log delta_hat_t)]; the population JSD_gamma is the mean of these over members.
        ``"jsd_tangent"``: the same for the tangent integrand (estimates member i's JSD~ term).
        ``"is_mean"``, ``"is_max"``: of the (truncated) weights rho; ``"is_ess"``: effective
        sample size as a fraction, (sum rho)^2 / (N sum rho^2); ``"is_ess_unclipped"``: the same
        before truncation (equal to ``"is_ess"`` when ``is_clip`` is None); ``"is_clipped_frac"``:
        fraction with rho > c. Over the N trajectories with w_b > 0 (trajectory level) or their
        valid steps (local level). On-policy: 1, 1, 1, 1, 0.
        ``"log_ratio_mean"``, ``"log_ratio_max"``: of log(pi_hat(tau)/pi_i(tau)), the ratio in
        the coefficients, over the trajectories with w_b > 0 (unweighted). It is >= -log n; its
        mean on pi_i's own samples estimates -KL(pi_i || pi_hat); a large max flags coefficients
        near the ``max_log_ratio`` clamp.
    """
    g = _check_gamma(gamma)
    n, B, T, i = _check_surrogate_args(logp, member, mask, estimator, log_mu, is_level, is_clip,
                                       sample_weight, include_score_term, max_log_ratio,
                                       check_weights)
    cap = float(max_log_ratio)
    f64 = torch.float64

    # Coefficients: float64, detached, from every member's kernels on these trajectories.
    ld, log_pi, log_dhat, inv_len, m = _population_kernels(logp.detach().to(f64), mask, g)
    ld_i, log_pi_i = ld[i], log_pi[i]  # [B, T], [B]
    # [B, 1] log pi_hat(tau)/pi_i(tau)
    log_ratio = (torch.logsumexp(log_pi, dim=0) - math.log(n) - log_pi_i)[:, None]

    if sample_weight is None:
        log_w = torch.full((B,), -math.log(B), dtype=f64, device=logp.device)
    else:
        w = sample_weight.detach().to(f64)
        log_w = torch.log(w) - torch.log(w.sum())  # [B], -inf where w_b = 0
    x_i = _masked_logp(logp[i].detach().to(f64), m)  # [B, T]
    # [B, 1] (trajectory) or [B, T] (local)
    log_rho, clipped, log_rho_raw = _log_importance(x_i, log_mu, m, g, is_level, is_clip)
    log_W = (log_w[:, None] + log_rho).clamp_max(cap)  # [B, 1] or [B, T]
    W = torch.exp(log_W)

    if estimator == "tangent":
        # coefficients: of log delta_i,t, W pi_hat/pi_i delta_i,t; of log pi_i(tau), W (dhat - ld/n)
        coef_ld = torch.exp((log_W + log_ratio + ld_i).clamp_max(cap))
        if include_score_term:
            coef_ld = coef_ld - W / n
        coef_pi = W * (torch.exp(log_dhat) - ld_i / n)
    else:
        if g == 1.0:
            coef_ld = torch.zeros_like(ld_i)  # delta_i = pi_i, delta_hat = pi_hat: exactly 0
        else:
            ratio_W = torch.exp((log_W + log_ratio + ld_i - log_dhat).clamp_max(cap))
            coef_ld = -(W - ratio_W) / n
        coef_pi = -W * (ld_i - log_dhat) / n
    zero = torch.zeros((), dtype=f64, device=logp.device)
    scale = inv_len[:, None]  # [B, 1] the 1/T(tau)
    coef_ld = torch.where(m, coef_ld * scale, zero)  # [B, T]
    coef_pi = torch.where(m, coef_pi * scale, zero).sum(-1)  # [B]

    # The only differentiable path: member i's own log-probabilities, in their own dtype.
    x_i_grad = _masked_logp(logp[i], m)  # [B, T]
    ld_i_grad = _kernel_of_masked(x_i_grad, m, g)  # [B, T]
    log_pi_i_grad = x_i_grad.sum(-1)  # [B]
    dt = logp.dtype
    loss = (coef_ld.to(dt) * ld_i_grad).sum() + (coef_pi.to(dt) * log_pi_i_grad).sum()

    with torch.no_grad():
        Wm = torch.where(m, torch.broadcast_to(W, m.shape) * scale, zero)  # [B, T]
        jsd = (Wm * (ld_i - log_dhat)).sum()
        tangent_step = ld_i + (math.log(n) + 1.0) - torch.exp(log_dhat + math.log(n))
        jsd_tangent = (Wm * tangent_step).sum()
        valid_w = (log_w > -math.inf)[:, None]  # [B, 1]
        select = valid_w if is_level == "trajectory" else (valid_w & m)
        extras = {"jsd": jsd.to(dt), "jsd_tangent": jsd_tangent.to(dt)}
        extras.update(_is_stats(log_rho, clipped, log_rho_raw, log_ratio, select, valid_w, cap,
                                dt))
    return loss, extras
