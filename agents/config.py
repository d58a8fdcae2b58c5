"""The agents' config dataclasses: the network's sizes, how workers act, the learner and its
TrajeDi term. Torch-free, so the config layer (`pbt.pool_config`) loads and checks a whole run's
config without importing torch or any implementation; `agents.r2d2` and `agents.learner`
re-export them from here."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Literal

from agents.guard import TrajediGuardConfig
from pbt.base.config import check

DEVICE_PATTERN = re.compile(r"(cpu|cuda)(:(0|[1-9][0-9]*))?")
"""A learner's torch device string: 'cpu' or 'cuda', with an optional device index."""


@dataclass
class NetworkConfig:
    """Sizes of the recurrent Q-network (defaults: the SAD / Other-Play Hanabi scale)."""

    ff_hidden: int = 512
    """Units of each feed-forward layer before the LSTM (SAD / Other-Play: 512)."""
    ff_layers: int = 1
    """Number of feed-forward layers (ReLU) before the LSTM (SAD / Other-Play: 1)."""
    lstm_hidden: int = 512
    """Units of each LSTM layer (SAD / Other-Play: 512)."""
    lstm_layers: int = 2
    """Number of stacked LSTM layers (SAD / Other-Play: 2)."""
    dueling: bool = True
    """Dueling head: Q = V + A - mean over legal moves of A. False: Q = A."""
    aux: bool = True
    """Aux head on: predicts each own card's class (playable / discardable / other)."""

    def __post_init__(self) -> None:
        check(self.ff_hidden >= 1, "ff_hidden", f"must be >= 1, got {self.ff_hidden}")
        check(self.ff_layers >= 1, "ff_layers", f"must be >= 1, got {self.ff_layers}")
        check(self.lstm_hidden >= 1, "lstm_hidden", f"must be >= 1, got {self.lstm_hidden}")
        check(self.lstm_layers >= 1, "lstm_layers", f"must be >= 1, got {self.lstm_layers}")


@dataclass
class ExplorationConfig:
    """How a rollout worker turns Q-values into moves."""

    mode: Literal["epsilon", "boltzmann", "greedy"] = "epsilon"
    """'epsilon': epsilon-greedy with one epsilon per game (Ape-X schedule below);
    'boltzmann': sample from softmax over legal moves of q / act_temperature;
    'greedy': argmax over legal moves (evaluation)."""
    eps_base: float = 0.4
    """Ape-X epsilon schedule base: eps_i = eps_base ** (1 + eps_alpha * i / (N - 1))
    (Horgan et al. 2018, Ape-X: 0.4)."""
    eps_alpha: float = 7.0
    """Ape-X epsilon schedule exponent scale (Horgan et al. 2018: 7)."""
    act_temperature: float = 1.0
    """Boltzmann acting temperature (dimensionless, > 0); set it equal to the learner's
    softmax-head temperature to act with the very policy TrajeDi differentiates. Our choice."""

    def __post_init__(self) -> None:
        check(0.0 <= self.eps_base <= 1.0, "eps_base", f"must be in [0, 1], got {self.eps_base}")
        check(self.eps_alpha >= 0.0, "eps_alpha", f"must be >= 0, got {self.eps_alpha}")
        check(self.act_temperature > 0.0, "act_temperature",
              f"must be > 0, got {self.act_temperature}")


@dataclass
class TrajediConfig:
    """The TrajeDi diversity term of a member's loss (pbt/base/trajedi.py, docs/design.md §2-§8)."""

    alpha: float = 0.0
    """Weight of the TrajeDi surrogate in the loss (eq. 7's alpha); 0 turns the term off."""
    gamma: float = 0.5
    """Action discount of the local action kernel (eq. 4, exponent gamma^|t - t'|), in [0, 1];
    1 = whole-trajectory JSD, 0 = per-action JSD. Our choice (the paper gives no Hanabi value)."""
    estimator: Literal["tangent", "exact"] = "tangent"
    """'tangent': the paper's eq. 6 (docs/design.md §4); 'exact': the exact gradient of eq. 5
    from the member's own games (docs/design.md §6)."""
    include_score_term: bool = False
    """'tangent' only. False = eq. 6 as printed (the default of every shipped config). Eq. 6
    drops a term that is zero for equal-length games or gamma = 1, but not when lengths vary
    and gamma < 1 (Hanabi); True keeps it, unbiased for the tangent bound's gradient
    (docs/design.md §5)."""
    is_level: Literal["trajectory", "local"] = "local"
    """Off-policy importance weights: 'trajectory' = pi_i(tau) / mu(tau); 'local' = the
    gamma-kernel version rho_t (docs/design.md §7). Our choice."""
    is_clip: float | None = 1.0
    """Truncation bound of the importance weights (null: no truncation, unbiased but wild);
    1.0 follows V-trace's rho-bar (Espeholt et al. 2018)."""
    monitor: bool = False
    """Compute and log the JSD estimate even when alpha = 0 (costs the other members'
    forward passes): lets unregularised baseline pools report their diversity too."""
    guard: TrajediGuardConfig = field(default_factory=TrajediGuardConfig)
    """Reward guard on the weight (agents/guard.py): alpha_eff = alpha / (1 + lambda_i) keeps
    member i's return J_i >= (1 - tolerance) J_ref; off by default (the weight is alpha)."""

    def __post_init__(self) -> None:
        check(self.alpha >= 0.0, "alpha", f"must be >= 0, got {self.alpha}")
        check(0.0 <= self.gamma <= 1.0, "gamma", f"must be in [0, 1], got {self.gamma}")
        check(not self.include_score_term or self.estimator == "tangent", "include_score_term",
              f"applies only to estimator 'tangent' (the exact estimator drops nothing), got "
              f"estimator {self.estimator!r}")
        check(self.is_clip is None or self.is_clip > 0.0, "is_clip",
              f"must be > 0 or null, got {self.is_clip}")
        check(self.guard.mode == "off" or self.alpha > 0.0, "guard.mode",
              f"{self.guard.mode!r} guards the TrajeDi weight, which is off (alpha = 0); "
              "set alpha > 0 or guard.mode: off")


@dataclass
class LearnerConfig:
    """Optimisation settings of one R2D2 learner."""

    lr: float = 6.25e-5
    """Adam learning rate (SAD, Hu & Foerster 2020; Other-Play, Hu et al. 2020: 6.25e-5)."""
    adam_eps: float = 1.5e-5
    """Adam epsilon (SAD / Other-Play: 1.5e-5)."""
    discount: float = 0.999
    """Reward discount per move, in [0, 1] (SAD / Other-Play: 0.999)."""
    n_step: int = 3
    """Steps of the n-step TD target (SAD / Other-Play: 3)."""
    target_sync: int = 2500
    """Updates between copies of the online network into the target network
    (R2D2, Kapturowski et al. 2019: 2500)."""
    batch_size: int = 128
    """Episodes per sampled batch, SP and XP each (SAD / Other-Play: 128). The learner takes
    whatever batch it is given; the runner samples this many."""
    max_grad_norm: float = 5.0
    """Gradient clipping by global L2 norm (SAD / Other-Play: 5)."""
    priority_eta: float = 0.9
    """Sequence priority eta * max_t |td| + (1 - eta) * mean_t |td| (R2D2: 0.9)."""
    aux_weight: float = 0.25
    """Weight of the aux card-class cross-entropy in the loss (0 = off). Our choice."""
    temperature: float = 1.0
    """Temperature of the softmax head pi = softmax(Q / temperature) over legal moves, used by
    TrajeDi (dimensionless, > 0). Our choice."""
    trajedi: TrajediConfig = field(default_factory=TrajediConfig)
    """The TrajeDi diversity term."""
    member_eval: Literal["loop", "stacked"] = "loop"
    """How the other members' snapshots are evaluated for TrajeDi: 'loop' = one cuDNN/oneDNN
    LSTM pass per member; 'stacked' = all members in one pass with stacked weights (LSTM
    unrolled by hand). Outputs agree; pick the faster on your hardware (benchmarks/bench_learner.py)."""
    device: str = "cpu"
    """Torch device of the networks ('cpu', 'cuda', 'cuda:1', ...)."""
    seed: int = 0
    """Seed of the network initialisation, mixed with the policy id (and of the learner's
    generator, which the update does not draw from today: it is deterministic)."""

    def __post_init__(self) -> None:
        check(self.lr > 0.0, "lr", f"must be > 0, got {self.lr}")
        check(self.adam_eps > 0.0, "adam_eps", f"must be > 0, got {self.adam_eps}")
        check(0.0 <= self.discount <= 1.0, "discount", f"must be in [0, 1], got {self.discount}")
        check(self.n_step >= 1, "n_step", f"must be >= 1, got {self.n_step}")
        check(self.target_sync >= 1, "target_sync", f"must be >= 1, got {self.target_sync}")
        check(self.batch_size >= 1, "batch_size", f"must be >= 1, got {self.batch_size}")
        check(self.max_grad_norm > 0.0, "max_grad_norm", f"must be > 0, got {self.max_grad_norm}")
        check(0.0 <= self.priority_eta <= 1.0, "priority_eta",
              f"must be in [0, 1], got {self.priority_eta}")
        check(self.aux_weight >= 0.0, "aux_weight", f"must be >= 0, got {self.aux_weight}")
        check(self.temperature > 0.0, "temperature", f"must be > 0, got {self.temperature}")
        check(self.seed >= 0, "seed", f"must be >= 0, got {self.seed}")
        # the torch device strings the learner accepts, checked without torch, so 'gpu0' or
        # 'cuda:x' fail here, not in the learner's constructor; whether this machine has the
        # device is checked before a run starts (pbt.preflight.check_devices), not here: a
        # config may be for another host
        check(isinstance(self.device, str) and DEVICE_PATTERN.fullmatch(self.device) is not None,
              "device", f"must be 'cpu' or 'cuda[:k]' (a torch device string), got {self.device!r}")
