"""The whole training run's configuration: one section per component.

A YAML file under `configs/` supplies values for these dataclasses and
nothing else; `python launch/hanabi_pool.py --describe-config` prints every
key with its type, default and meaning.
"""

from __future__ import annotations

from dataclasses import MISSING, Field, dataclass, field, fields
from typing import Any, Literal, Optional

from agents.config import ExplorationConfig, LearnerConfig, NetworkConfig
from envs.factory import EnvConfig, game_config
from envs.hanabi import HanabiConfig
from envs.matrix_env import MatrixEnvConfig
from envs.signal_game import SignalGameConfig
from pbt.base.config import ConfigError, check, to_dict
from pbt.base.core import MAX_EVAL_SEED
from pbt.rollout_config import RolloutConfig
from pbt.schedule import FlowConfig, PopulationConfig, batch_plan
from replay.prioritized import ReplayConfig


@dataclass
class BudgetConfig:
    """When the run stops."""

    total_env_steps: int = 1_000_000
    """Moves made in training games, summed over all workers (evaluation games not counted)."""
    max_wall_s: float = 0.0
    """Stop after this many seconds of wall time as well (0 = no time limit)."""
    max_cpu_s: float = 0.0
    """Stop after this many CPU seconds of the training process as well (0 = no limit; only
    with `runtime: serial`, whose one process does all the work). Unlike wall time, a CPU budget
    does not shrink when other jobs share the machine, so runs compared "at equal CPU" stay
    comparable on a busy machine. Counted over all the process's threads."""

    def __post_init__(self) -> None:
        check(self.total_env_steps >= 1, "total_env_steps", "must be >= 1")
        check(self.max_wall_s >= 0, "max_wall_s", "must be >= 0")
        check(self.max_cpu_s >= 0, "max_cpu_s", "must be >= 0")


@dataclass
class EvalConfig:
    """Periodic evaluation games (greedy acting, true colours, fixed seeds)."""

    every_env_steps: int = 200_000
    """Training moves between evaluations (0 = only at the end)."""
    games: int = 200
    """Games per evaluated pairing (SP of every policy; XP of every member with the BR, both
    seat orders)."""
    seed: int = 12345
    """Env seed of evaluation games: every evaluation plays the same decks given the same moves."""
    figures: bool = True
    """Also send the XP matrix and conditional action matrices to TensorBoard as images."""

    def __post_init__(self) -> None:
        check(self.every_env_steps >= 0, "every_env_steps", "must be >= 0")
        check(self.games >= 1, "games", "must be >= 1")
        check(0 <= self.seed <= MAX_EVAL_SEED, "seed",
              f"must be in [0, {MAX_EVAL_SEED}] (env seeds are >= 0), got {self.seed}")


@dataclass
class CheckpointConfig:
    """What is saved, and how often."""

    every_s: float = 600.0
    """Seconds between checkpoints (0 = only at the end of the run)."""
    keep: int = 2
    """Complete checkpoints kept on disk (older ones are deleted after a new one commits)."""
    save_replay: bool = True
    """Include every replay buffer's contents (exact resume; large for big buffers)."""

    def __post_init__(self) -> None:
        check(self.every_s >= 0, "every_s", "must be >= 0")
        check(self.keep >= 1, "keep", "must be >= 1")


@dataclass
class LoggingConfig:
    """Console progress and TensorBoard."""

    progress_every_s: float = 10.0
    """Seconds between progress lines on the console."""
    tb_every_s: float = 10.0
    """Seconds between TensorBoard scalar flushes of the aggregated metrics."""

    def __post_init__(self) -> None:
        check(self.progress_every_s > 0, "progress_every_s", "must be > 0")
        check(self.tb_every_s > 0, "tb_every_s", "must be > 0")


@dataclass
class RayConfig:
    """Placement on a Ray cluster (ignored by `runtime: serial`)."""

    address: Optional[str] = None
    """Cluster address ('auto': the cluster this machine is part of, as inside `ray job submit`);
    null starts a new local Ray instance bound to 127.0.0.1, even where a `ray start` cluster runs
    (the CLI's --address overrides)."""
    local_num_cpus: int = 0
    """CPUs of the local Ray instance when one is started (0 = Ray's own count)."""
    worker_num_cpus: float = 1.0
    """CPUs reserved per rollout worker."""
    worker_num_gpus: float = 0.0
    """GPUs reserved per rollout worker (fractions allowed, e.g. 0.25: four workers share a GPU;
    0 = the workers see no GPU). Needed for rollout.device 'cuda' under Ray."""
    learner_num_cpus: float = 1.0
    """CPUs reserved per learner (n members + BR learners)."""
    learner_num_gpus: float = 0.0
    """GPUs per learner (fractions allowed; 0 = CPU learners)."""
    learner_torch_threads: int = 1
    """Intra-op threads per learner process (and of the single process of `runtime: serial`)."""
    worker_max_restarts: int = 3
    """Times Ray restarts a dead rollout worker before the run gives up on it."""
    call_timeout_s: float = 300.0
    """A rollout or update call that has not returned after this long is treated as hung: the run
    reports which actor and rebuilds it (never waits silently)."""
    spread_workers: bool = True
    """Place rollout workers on different nodes where possible (SPREAD scheduling)."""
    wait_for_autoscaler: bool = False
    """false: a run the cluster can never hold (fewer CPUs / GPUs in all than the run reserves,
    or no node big enough for one learner or worker) stops at start-up with an error. true: it
    waits up to call_timeout_s for an autoscaler to add nodes (a `ray up` cluster)."""

    def __post_init__(self) -> None:
        check(self.local_num_cpus >= 0, "local_num_cpus", "must be >= 0")
        for key in ("worker_num_cpus", "worker_num_gpus", "learner_num_cpus", "learner_num_gpus"):
            amount = getattr(self, key)
            check(amount >= 0, key, f"must be >= 0, got {amount}")
            # Ray refuses a fraction finer than 1e-4 only when the actor is created
            check(amount == 0 or amount >= 1e-4, key,
                  f"must be 0 or >= 0.0001 (Ray's resource precision), got {amount}")
        check(self.learner_torch_threads >= 1, "learner_torch_threads",
              f"must be >= 1, got {self.learner_torch_threads}")
        check(self.worker_max_restarts >= 0, "worker_max_restarts", "must be >= 0")
        check(self.call_timeout_s > 0, "call_timeout_s", "must be > 0")


@dataclass
class PoolConfig:
    """A TrajeDi PBT run: population + BR trained asynchronously (Algorithm 1)."""

    name: str = "run"
    """Run name (used in log directory names)."""
    seed: int = 0
    """Base seed; every component derives its own seed from it."""
    runtime: Literal["serial", "ray"] = "ray"
    """'ray': actors on a local or remote Ray cluster. 'serial': the same objects in one process
    (debugging, tests)."""
    game: Literal["hanabi", "signal", "matrix"] = "hanabi"
    """The game trained on: 'hanabi' (the `env` section), 'signal', the small signalling
    game of envs/signal_game.py (the `signal` section; docs/signal_game.md), or 'matrix', the
    one-shot matrix game of envs/matrix_env.py (the `matrix` section; docs/matrix_env.md).
    The other games' sections are unused."""
    env: HanabiConfig = field(default_factory=HanabiConfig)
    """The Hanabi variant and its Other-Play / hidden-last-action options (game: hanabi)."""
    signal: SignalGameConfig = field(default_factory=SignalGameConfig)
    """The signalling game's size, payoffs and Other-Play (game: signal)."""
    matrix: MatrixEnvConfig = field(default_factory=MatrixEnvConfig)
    """The matrix game's payoffs (game: matrix)."""
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """Recurrent Q-network shared by every policy (members and BR)."""
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    """How rollout workers act (epsilon-greedy per game, or Boltzmann over the softmax head)."""
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    """R2D2 learner, including the TrajeDi term (trajedi.alpha = 0 turns diversity off)."""
    xp_batch_size: int = 32
    """XP episodes per update of a learner that trains on XP (members and BR; the SP part is
    learner.batch_size). Under population.br_weighting 'eq7' the BR splits the sum of the two
    n:1 instead (pbt.schedule.batch_plan)."""
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    """Each policy's SP and XP buffers (two instances of this)."""
    population: PopulationConfig = field(default_factory=PopulationConfig)
    """Population size and whether a common BR is trained."""
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    """Rollout workers."""
    flow: FlowConfig = field(default_factory=FlowConfig)
    """Flow control between rollouts and learners."""
    budget: BudgetConfig = field(default_factory=BudgetConfig)
    """When to stop."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """Periodic evaluation."""
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    """Checkpoints."""
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    """Progress lines and TensorBoard."""
    ray: RayConfig = field(default_factory=RayConfig)
    """Ray placement."""

    def __post_init__(self) -> None:
        _check_sane_bounds(self)  # first: the checks below build per-policy lists
        check(self.xp_batch_size >= 1, "xp_batch_size", "must be >= 1")
        if self.learner.trajedi.alpha > 0:
            check(self.population.n_members >= 2, "population.n_members",
                  f"TrajeDi (learner.trajedi.alpha = {self.learner.trajedi.alpha}) needs a population "
                  f"of at least 2 members, got {self.population.n_members}")
        # the configured sizes; an eq7 BR's larger XP batch extends its own warm-up instead
        # (pbt.schedule.Coordinator.may_update); XP counts when some learner trains on it
        pop = self.population
        xp_trained = any(batch_plan(pop, p, self.learner.batch_size, self.xp_batch_size).trains_on_xp
                         for p in pop.policy_ids)
        need = max(self.learner.batch_size, self.xp_batch_size if xp_trained else 0)
        check(self.flow.warmup_episodes >= need, "flow.warmup_episodes",
              f"must be >= the batch sizes ({need}): a buffer cannot be sampled below its batch size")
        check(self.replay.capacity >= self.flow.warmup_episodes, "replay.capacity",
              f"must be >= flow.warmup_episodes ({self.flow.warmup_episodes})")
        if self.budget.max_cpu_s and self.runtime != "serial":
            raise ConfigError("needs runtime: serial (on Ray the work runs in other processes, "
                              "whose CPU time the driver does not see)", "budget.max_cpu_s")
        if self.eval.every_env_steps and self.eval.every_env_steps < self.rollout.games_per_worker:
            raise ConfigError("must be 0 or at least rollout.games_per_worker", "eval.every_env_steps")
        if pop.fixed_members:
            _check_fixed_members(self)

    @property
    def game_config(self) -> EnvConfig:
        """The selected game's env config: `env` (hanabi) or `signal`."""
        return game_config(self)


MAX_MEMBERS = 1024
"""Most population members a run may have (each is a learner process with its own replay)."""
MAX_N_STEP = 128
"""Longest n-step return: beyond the longest game of any variant here (full Hanabi: 92 moves)."""
MAX_TORCH_THREADS = 1024
"""Most intra-op threads of one process (torch crashes at ~10^5)."""
MAX_GUESS_REWARD = 10**6
"""Largest signalling-game reward (returns stay exact in float32 well beyond it)."""
MAX_SEED = 2**63 - 1
"""Largest base seed (seeds are hashed into 64-bit generator seeds)."""


def _check_sane_bounds(cfg: PoolConfig) -> None:
    """Numbers no run comes near, which would otherwise crash late or loop for minutes."""
    check(0 <= cfg.seed <= MAX_SEED, "seed", f"must be in [0, {MAX_SEED}], got {cfg.seed}")
    check(cfg.population.n_members <= MAX_MEMBERS, "population.n_members",
          f"must be <= {MAX_MEMBERS}, got {cfg.population.n_members}")
    check(cfg.learner.n_step <= MAX_N_STEP, "learner.n_step",
          f"must be <= {MAX_N_STEP} (longer than any game), got {cfg.learner.n_step}")
    check(cfg.ray.learner_torch_threads <= MAX_TORCH_THREADS, "ray.learner_torch_threads",
          f"must be <= {MAX_TORCH_THREADS}, got {cfg.ray.learner_torch_threads}")
    check(cfg.signal.guess_reward <= MAX_GUESS_REWARD, "signal.guess_reward",
          f"must be <= {MAX_GUESS_REWARD}, got {cfg.signal.guess_reward}")


def _check_fixed_members(cfg: PoolConfig) -> None:
    """population.fixed_members names cells of the matrix game's payoff matrix (1-based)."""
    key = "population.fixed_members"
    if cfg.game != "matrix":
        raise ConfigError(f"only valid with game: matrix (scripted [row, col] players), got game: "
                          f"{cfg.game}", key)
    rows, cols = len(cfg.matrix.payoff), len(cfg.matrix.payoff[0])
    for i, (row, col) in enumerate(cfg.population.fixed_members):
        check(1 <= row <= rows and 1 <= col <= cols, key,
              f"member {i}: [{row}, {col}] is outside the {rows} x {cols} payoff matrix (1-based: "
              f"rows 1-{rows}, columns 1-{cols})")


def config_defaults() -> dict:
    """The default config as plain data: what a key missing from an older checkpoint's
    stored config means (`pbt.checkpoint.open_checkpoint`'s ``defaults``). Field by field:
    the defaults taken together need not pass PoolConfig's cross-field checks.

    One exception: population.br_weighting defaults to 'eq7' for new configs, but a checkpoint
    written before the key existed was trained with 'equal', so that is what its absence means."""
    out = {f.name: to_dict(_field_default(f)) for f in fields(PoolConfig)}
    out["population"]["br_weighting"] = "equal"
    return out


def _field_default(f: Field) -> Any:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    raise TypeError(f"config_defaults: PoolConfig.{f.name} has no default")


# Keys that may change between a checkpoint and its resume: they affect how long and how
# verbosely the run goes on, or where it runs, not what it learns. env.backend picks one of two
# bit-identical implementations of the same game (tests/test_hanabi_env.py).
RESUME_MAY_CHANGE = ("name", "runtime", "budget", "logging", "checkpoint", "ray", "eval", "rollout",
                     "env.backend")
