"""The coordinator's decisions, free of any runtime: who plays whom, who may
update when, and when the BR trains against the population.

Algorithm 1 of the paper is a synchronous loop: each iteration plays one SP
game per policy and one XP game per member with the BR, then updates every
member once and the BR once. The asynchronous system keeps the same ratios
as *targets* instead of a lock step:

- matches: every worker cycles through the same weighted list of matches
  (SP (i, i) for every policy, XP (i, BR) for every member), so the SP/XP
  mix of the data follows `PopulationConfig`;
- updates: a learner may update when its buffers are warm and it would not
  exceed `FlowConfig.max_samples_per_insert`; the BR additionally keeps to
  `br_updates_per_member_update` and waits while its XP data was produced by
  member snapshots more than `br_max_staleness` updates old.

The coordinator observes (rollout stats, update counters) and decides; it
never reaches into learners or buffers, so the same decisions drive both
runtimes and are tested without either (docs/design.md §9). It is the only
owner of this state and of every flow-control rule: the runtimes ask it what
may run now and enforce nothing themselves. They report through the
`record_*` methods and, for update calls in flight (Ray runtime), through
`reserve` / `settle` / `cancel`; nothing else writes its attributes.

Each bound is written once (`_room`), and both runtimes' questions go
through it, counting the updates of calls in flight the same way.

Serial runtime, after every round of rollouts::

    for ready in coord.serial_round():  # passes; each policy in `ready` gets one update
        for p in ready:
            ...                         # one update of p
            coord.record_update(p, num_updates, sampled)

Ray runtime, on every loop iteration::

    d = coord.decide(rollout_calls, update_calls)   # what is in flight, per worker / learner
    # d.rollouts[w] new rollout calls of worker w; d.updates[p] updates of one new call of p
    coord.reserve(p, k)                 # the call's samples count from now on
    ...                                 # the call runs k updates, or fewer
    coord.settle(p, k, num_updates, sampled)     # or, if the call was lost:
    coord.cancel(p, k)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterator, Literal, Mapping

import numpy as np

from pbt.base.config import check
from pbt.base.core import EpisodeKind, Match, RolloutStats, br_id, route_counts


@dataclass
class PopulationConfig:
    """The population and its common best response (eq. 7, Algorithm 1)."""

    n_members: int = 2
    """Population size n: members pi_1..pi_n, not counting the BR."""
    train_br: bool = True
    """Train a common best response (BR) in cross-play with every member. False gives
    independently trained self-play agents (the paper's 'OP' baseline row)."""
    xp_weight: float = 1.0
    """XP games (member i with the BR, random seat order) scheduled per SP game of member i.
    Algorithm 1 plays one of each per iteration: 1.0."""
    br_sp_weight: float = 1.0
    """SP games of the BR, relative to the SP games of one member (Algorithm 1: 1.0)."""
    br_weighting: Literal["eq7", "equal"] = "eq7"
    """How one BR update weighs its self-play against its cross-play (`batch_plan`,
    docs/design.md §10). 'eq7': as eq. 7, J(BR) + sum_i J_XP(BR, pi_i), cross-play n:1
    against self-play: the BR's learner.batch_size + xp_batch_size episodes per update are
    split n:1 between its XP and SP batches and the two batch losses weighted 2n/(n+1) and
    2/(n+1), so every episode weighs the same and the update costs what it did (its warm-up
    waits until its XP buffer holds that larger batch). 'equal':
    learner.batch_size SP + xp_batch_size XP episodes, losses 1:1 (every run before this key).
    Members are 1:1 either way (eq. 7: J(pi_i) + J_XP(BR, pi_i))."""
    member_xp: bool = True
    """Whether the members train on their cross-play games with the BR (Algorithm 1: true).
    false: a member learns from its SP games (and the TrajeDi term) only; the XP games are still
    played and train the BR as before, but members keep no XP buffer and sample no XP batch
    (`batch_plan`). The control `trajedi_no_xp` of configs/zsc2 (docs/matrix_env.md): it takes
    away the pull of the BR's cross-play on the members."""
    fixed_members: list[list[int]] = field(default_factory=list)
    """Scripted members that never learn (game: matrix only): one [row, col] per member, 1-based
    as docs/matrix_env.md names them ([1, 1] is (r1, c1)); [] (the default): every member learns.
    Member i plays joint action (row, col) deterministically: the row as seat 0, the column as
    seat 1, never exploring. Its network holds weights whose greedy moves are exactly those
    (`pbt.builder.fixed_member_weights`), so snapshots, evaluation and checkpoints treat it as
    any member; its learner never updates (`batch_plan`), and it plays no SP games in training
    (nobody would learn from them). Needs train_br: the BR is the only learner, and its ratio
    bound (flow.br_updates_per_member_update) counts learning members only, so with every member
    fixed it does not hold the BR. The control `fixed_pool_br` of configs/zsc2: the BR of a
    hand-set diverse pool, the upper bound."""

    def __post_init__(self) -> None:
        check(self.n_members >= 1, "n_members", f"must be >= 1, got {self.n_members}")
        check(self.br_weighting in ("eq7", "equal"), "br_weighting",
              f"must be 'eq7' or 'equal', got {self.br_weighting!r}")
        check(self.xp_weight >= 0, "xp_weight", f"must be >= 0, got {self.xp_weight}")
        check(self.br_sp_weight >= 0, "br_sp_weight", f"must be >= 0, got {self.br_sp_weight}")
        if self.train_br:
            check(self.xp_weight > 0, "xp_weight", "must be > 0 when train_br is true: the BR "
                  "learns only from XP games with the members")
        if self.fixed_members:
            check(len(self.fixed_members) == self.n_members, "fixed_members",
                  f"needs one [row, col] per member ({self.n_members}), got {len(self.fixed_members)}")
            for i, cell in enumerate(self.fixed_members):
                check(len(cell) == 2, "fixed_members", f"member {i}: expected [row, col], got {cell!r}")
            check(self.train_br, "fixed_members", "needs train_br: true (fixed members never "
                  "learn; the BR is the only learner)")

    @property
    def policy_ids(self) -> list[int]:
        ids = list(range(self.n_members))
        return ids + [br_id(self.n_members)] if self.train_br else ids

    @property
    def br(self) -> int | None:
        return br_id(self.n_members) if self.train_br else None

    @property
    def fixed_ids(self) -> frozenset[int]:
        """Policy ids of the scripted members (`fixed_members`; empty when every member learns)."""
        return frozenset(range(len(self.fixed_members)))


@dataclass(frozen=True)
class BatchPlan:
    """What one update of a learner samples and how its two batch losses are weighted."""

    sp: int
    """SP episodes per update."""
    xp: int
    """XP episodes per update (0: the learner has no XP buffer)."""
    sp_weight: float
    """Weight of the SP batch's loss (TD + aux, each a mean over the batch)."""
    xp_weight: float
    """Weight of the XP batch's loss."""
    learns: bool = True
    """False: a scripted member (`PopulationConfig.fixed_members`), never updated."""

    @property
    def trains_on_xp(self) -> bool:
        """The learner samples XP batches, so its policy keeps an XP buffer."""
        return self.xp > 0


def batch_plan(pop: PopulationConfig, policy_id: int, sp_batch: int, xp_batch: int) -> BatchPlan:
    """The batch sizes and loss weights of learner `policy_id` (docs/design.md §10): the one
    place that decides whether a policy learns, whether it trains on XP (`xp > 0`: it keeps an
    XP buffer, and its XP games are stored and counted for it) and on what batches. The
    coordinator, the buffers, the learners, the preflight memory estimate and PoolConfig's
    checks all ask it.

    `sp_batch`, `xp_batch`: learner.batch_size and xp_batch_size. Members, and the BR under
    'equal', get (sp_batch, xp_batch) with weights 1:1. The BR under 'eq7' (n members) gets the
    same total T = sp_batch + xp_batch split as xp = round(T n / (n + 1)) (kept in [1, T - 1]),
    sp = T - xp, with weights 2/(n+1) on SP and 2n/(n+1) on XP: in expectation its loss is
    eq. 7's J(BR) + sum_i J_XP(BR, pi_i) up to the factor 2/(n+1), whatever the rounding.
    Without a BR nobody trains on XP. With `member_xp` false the members get (sp_batch, 0) and
    the BR's plan is unchanged. A fixed member (`fixed_members`) samples nothing and never learns.
    """
    if policy_id in pop.fixed_ids:
        return BatchPlan(0, 0, 1.0, 1.0, learns=False)
    if pop.br is None or (policy_id != pop.br and not pop.member_xp):
        return BatchPlan(sp_batch, 0, 1.0, 1.0)
    if policy_id != pop.br or pop.br_weighting == "equal":
        return BatchPlan(sp_batch, xp_batch, 1.0, 1.0)
    n = pop.n_members
    total = sp_batch + xp_batch
    xp = min(max(int(total * n / (n + 1) + 0.5), 1), total - 1)
    return BatchPlan(total - xp, xp, 2.0 / (n + 1), 2.0 * n / (n + 1))


@dataclass
class FlowConfig:
    """Flow control between rollouts and learners. Each knob says why it exists."""

    warmup_episodes: int = 64
    """Episodes a learner's SP buffer (and its XP buffer, where it trains on XP) must hold before
    its first update. Why: prioritized sampling from a handful of early games overfits them."""
    max_samples_per_insert: float = 16.0
    """Upper bound on episodes sampled by a learner per episode inserted into its buffers; the
    learner waits above it. Why: with slow rollouts the learner would otherwise replay the same
    few games until it overfits them. <= 0 disables the bound (learners run free)."""
    min_samples_per_insert: float = 0.0
    """Lower bound on episodes sampled per episode inserted, for every learner that is free to
    update; rollouts wait while a learner is below it (Ray runtime: no new rollout call; serial
    runtime: its learners keep updating before the next round of rollouts). Why: on a small
    machine rollouts otherwise take the CPU from learning, and most games are never learned
    from. Learners that wait for another reason (warm-up, the BR rules) never hold rollouts
    back, so the bound cannot deadlock. 0 disables it."""
    publish_every: int = 10
    """Learner updates between snapshot publications. Why: moving weights costs time; actors and
    the other members then see weights at most this many updates old (plus refresh lag)."""
    br_updates_per_member_update: float = 1.0
    """BR updates allowed per update of the slowest learning member (Algorithm 1: one BR
    update per round of member updates): the BR's updates, those of its calls in flight
    included, stay <= this x the slowest member's (so with 1 the BR's k-th update waits for the
    slowest member's k-th). <= 0 removes the bound."""
    br_max_staleness: int = 100
    """Largest allowed gap, in member updates, between a member's latest published snapshot and
    the newest snapshot of that member that played in the BR's XP data; the BR waits while any
    member is staler. Why: the BR must track the current population, not its past."""
    max_inflight_rollouts: int = 1
    """Rollout calls in flight per worker (Ray runtime). Why: bounds memory and the age of the
    snapshots an episode is played with; 1 still overlaps acting with learning."""
    max_inflight_updates: int = 1
    """Update calls in flight per learner (Ray runtime); 1 keeps sampling on fresh priorities."""
    max_updates_per_call: int = 8
    """Most updates one learner call may run (Ray runtime; the serial runtime updates one at a
    time). Why: a call per update costs a round trip each; a long call holds its samples'
    reservation and its results (counters, published versions) back from the coordinator."""

    def __post_init__(self) -> None:
        check(self.warmup_episodes >= 1, "warmup_episodes", f"must be >= 1, got {self.warmup_episodes}")
        check(self.publish_every >= 1, "publish_every", f"must be >= 1, got {self.publish_every}")
        check(self.min_samples_per_insert >= 0, "min_samples_per_insert", "must be >= 0")
        if self.max_samples_per_insert > 0:
            check(self.min_samples_per_insert < self.max_samples_per_insert, "min_samples_per_insert",
                  f"must be below max_samples_per_insert ({self.max_samples_per_insert})")
        check(self.br_max_staleness >= 0, "br_max_staleness", f"must be >= 0, got {self.br_max_staleness}")
        check(self.max_inflight_rollouts >= 1, "max_inflight_rollouts", "must be >= 1")
        check(self.max_inflight_updates >= 1, "max_inflight_updates", "must be >= 1")
        check(self.max_updates_per_call >= 1, "max_updates_per_call",
              f"must be >= 1, got {self.max_updates_per_call}")


def weighted_cycle(weights: list[tuple[Match, float]], length: int) -> list[Match]:
    """A deterministic interleaving of matches whose counts follow the weights.

    Smooth weighted round robin: at each position every match gains its
    weight and the richest one is emitted and pays the total, so matches are
    spread out evenly rather than in runs.
    """
    items = [(m, w) for m, w in weights if w > 0]
    if not items:
        raise ValueError("weighted_cycle: no match has a positive weight")
    total = sum(w for _, w in items)
    credit = [0.0] * len(items)
    out = []
    for _ in range(length):
        for k, (_, w) in enumerate(items):
            credit[k] += w
        best = max(range(len(items)), key=lambda k: credit[k])
        credit[best] -= total
        out.append(items[best][0])
    return out


# The serial runtime's safety net: most passes of updates in one round (`serial_round`). Each
# pass draws at least one batch per ready learner, so the samples-per-insert bounds end a round
# long before; the cap only stops a loop whose updates draw nothing.
SERIAL_MAX_PASSES = 10_000

# The match cycle (`Coordinator.matches`) gives the rarest match about MATCH_CYCLE_REPEATS
# positions, so the other weights are represented to within ~1/MATCH_CYCLE_REPEATS of it...
MATCH_CYCLE_REPEATS = 8
# ... in a list of at most MATCH_CYCLE_MAX matches: every worker holds the list, and the Ray
# runtime sends it with every rollout call. Where the total weight exceeds 32 times the
# rarest's, the cap wins and the rarest match gets fewer than 8 positions (none, where its
# weight is below 1/256 of the total).
MATCH_CYCLE_MAX = 256


def _fit(used: int, per: int, limit: float) -> int:
    """The most k >= 0 with used + k * per <= limit (`per` >= 1). The floor division gives it
    but for float rounding, which the final comparisons correct."""
    k = max(int((limit - used) // per), 0)
    if used + (k + 1) * per <= limit:
        k += 1
    if k > 0 and used + k * per > limit:
        k -= 1
    return k


@dataclass(frozen=True)
class Decision:
    """What the Ray runtime may start now (`Coordinator.decide`)."""

    rollouts: dict[int, int]
    """New rollout calls each worker may start, by worker id (0: none)."""
    updates: dict[int, int]
    """Updates of the one new call each learner may start, by policy id (0 or absent: no call;
    absent: the learner already has `flow.max_inflight_updates` calls in flight)."""


class Coordinator:
    """Schedule state and decisions (see module docstring). Checkpointable.

    Counters (all keyed by policy id; read them freely, write them only through the methods):
    `inserted[(policy_id, kind)]` episodes routed to a buffer; `sampled` episodes drawn by
    finished updates; `updates` the learner's update count; `published` its newest snapshot
    version (-1: none); `in_flight` updates asked of calls still running (Ray runtime; 0
    whenever a checkpoint is taken, and not saved).
    """

    def __init__(self, pop: PopulationConfig, flow: FlowConfig, sp_batch: int, xp_batch: int):
        self.pop = pop
        self.flow = flow
        self.policy_ids = pop.policy_ids
        self.br = pop.br
        # fixed by the config: every decision below reads these instead of re-deriving them
        self.plans = {p: batch_plan(pop, p, sp_batch, xp_batch) for p in self.policy_ids}
        self.env_steps = 0
        self.episodes = 0
        self.inserted: dict[tuple[int, EpisodeKind], int] = {}
        self.sampled: dict[int, int] = {p: 0 for p in self.policy_ids}
        self.updates: dict[int, int] = {p: 0 for p in self.policy_ids}
        self.published: dict[int, int] = {p: -1 for p in self.policy_ids}
        self.in_flight: dict[int, int] = {p: 0 for p in self.policy_ids}
        # newest version of member i seen acting in an XP game with the BR
        self.xp_member_version: dict[int, int] = {i: -1 for i in range(pop.n_members)}
        self.episodes_by_worker: dict[int, int] = {}
        self.xp_partners_of_br: dict[int, int] = {i: 0 for i in range(pop.n_members)}
        self.blocked: dict[int, str] = {}
        # inserts counted but not in the buffers (emptied by a resume without saved replay, or
        # a replay rebuilt): warm-up needs `warmup_episodes` beyond these (see `set_stored`)
        self.warm_offset: dict[tuple[int, EpisodeKind], int] = {}

    # ----------------------------------------------------------------- matches
    def matches(self) -> list[Match]:
        """The weighted list every worker cycles through (SP per policy, XP per member)."""
        weights: list[tuple[Match, float]] = []
        for i in range(self.pop.n_members):
            if i not in self.pop.fixed_ids:  # a scripted member learns nothing from its SP
                weights.append((Match((i, i), "sp"), 1.0))
            if self.br is not None:
                weights.append((Match((i, self.br), "xp"), self.pop.xp_weight))
        if self.br is not None:
            weights.append((Match((self.br, self.br), "sp"), self.pop.br_sp_weight))
        total = sum(w for _, w in weights)
        # total / (the smallest weight) positions hold the rarest match once; the cycle repeats
        # that MATCH_CYCLE_REPEATS times, so rounding moves any weight by ~1/8 of the rarest's
        rarest = min(w for _, w in weights if w > 0)
        length = max(len(weights), int(round(MATCH_CYCLE_REPEATS * total / rarest)))
        return weighted_cycle(weights, min(length, MATCH_CYCLE_MAX))

    # ------------------------------------------------------------- observation
    def record_rollout(self, stats: RolloutStats) -> None:
        """A rollout call's games, once they are in their buffers."""
        self.env_steps += stats.env_steps
        E = stats.num_episodes
        if E == 0:
            return
        self.episodes += E
        self.episodes_by_worker[stats.worker] = self.episodes_by_worker.get(stats.worker, 0) + E
        ids, xp = stats.policy_ids, stats.is_xp  # [E, 2], [E]
        for dest, n in route_counts(ids, xp).items():
            if dest[1] == "xp" and not self.trains_on_xp(dest[0]):
                continue  # not stored for that policy (`PolicyBuffers.add`): not its insert
            self.inserted[dest] = self.inserted.get(dest, 0) + n
        if self.br is not None and xp.any():
            x_ids, x_ver = ids[xp], stats.policy_versions[xp]
            seat = (x_ids[:, 0] == self.br).astype(np.int64)  # the member's seat
            rows = np.arange(len(seat))
            members, versions = x_ids[rows, seat], x_ver[rows, seat]
            for m in np.unique(members):
                m = int(m)
                self.xp_member_version[m] = max(self.xp_member_version[m], int(versions[members == m].max()))
                self.xp_partners_of_br[m] += int((members == m).sum())

    def set_stored(self, counts: dict[int, dict[str, int]]) -> None:
        """What the buffers of some policies hold now (`PolicyBuffers.counts()` per policy id),
        after they were restored or rebuilt: warm-up counts from these sizes, not from every
        insert the run has seen (the buffers may have restarted empty, or lost the inserts of
        calls still in flight when a replay died)."""
        for policy_id, c in counts.items():
            for kind in ("sp", "xp"):
                if f"{kind}_size" in c:
                    self.warm_offset[(policy_id, kind)] = (self.inserted.get((policy_id, kind), 0)
                                                           - int(c[f"{kind}_size"]))

    def record_update(self, policy_id: int, num_updates: int, sampled: int) -> None:
        """Learner `policy_id` now has `num_updates` updates in all (a learner rebuilt from a
        checkpoint may have fewer than before), having drawn `sampled` more episodes."""
        self.updates[policy_id] = num_updates
        self.sampled[policy_id] += sampled

    def record_publish(self, policy_id: int, version: int) -> None:
        self.published[policy_id] = max(self.published[policy_id], version)

    # --------------------------------------------------------------- decisions
    def plan(self, policy_id: int) -> BatchPlan:
        """`batch_plan` of learner `policy_id`."""
        return self.plans[policy_id]

    def trains_on_xp(self, policy_id: int) -> bool:
        return self.plan(policy_id).trains_on_xp

    def batch_sizes(self, policy_id: int) -> tuple[int, int]:
        """(SP, XP) episodes per update of learner `policy_id` (`batch_plan`)."""
        plan = self.plan(policy_id)
        return (plan.sp, plan.xp)

    def _slowest_member(self) -> int | None:
        """Fewest updates of a learning member (None: every member is fixed)."""
        counts = [self.updates[i] for i in range(self.pop.n_members) if i not in self.pop.fixed_ids]
        return min(counts) if counts else None

    def _inserted(self, policy_id: int) -> int:
        return self.inserted.get((policy_id, "sp"), 0) + self.inserted.get((policy_id, "xp"), 0)

    def _committed(self, policy_id: int) -> int:
        """Episodes drawn, plus those reserved by the calls in flight: what the
        samples-per-insert bounds compare, so calls in flight cannot overshoot."""
        spb, xpb = self.batch_sizes(policy_id)
        return self.sampled[policy_id] + self.in_flight[policy_id] * (spb + xpb)

    def member_staleness(self) -> dict[int, int]:
        """Member updates between its latest snapshot and the newest one in the BR's XP data."""
        return {i: (max(self.published[i], 0) - self.xp_member_version[i])
                if self.xp_member_version[i] >= 0 else -1
                for i in range(self.pop.n_members)}

    def _room(self, policy_id: int) -> float:
        """How many more updates learner `policy_id` may start now under every bound, the
        updates of its calls in flight counted as done (math.inf: no bound applies). 0: none,
        and `self.blocked[policy_id]` says why; otherwise its entry is cleared. The one place
        each bound is written: `may_update`, `updates_allowed`, `decide` and `serial_round`
        all read it."""
        plan = self.plan(policy_id)
        if not plan.learns:
            return self._block(policy_id, "fixed")
        sp_in = self.inserted.get((policy_id, "sp"), 0)
        xp_in = self.inserted.get((policy_id, "xp"), 0)
        sp_now = sp_in - self.warm_offset.get((policy_id, "sp"), 0)
        xp_now = xp_in - self.warm_offset.get((policy_id, "xp"), 0)
        warm = self.flow.warmup_episodes
        # a buffer is never sampled below its batch: PoolConfig keeps warm >= the configured
        # sizes, and an eq7 BR, whose XP batch is larger, waits for that many (`batch_plan`)
        if sp_now < max(warm, plan.sp) or (plan.trains_on_xp and xp_now < max(warm, plan.xp)):
            return self._block(policy_id, "warmup")
        room = math.inf
        spi = self.flow.max_samples_per_insert
        if spi > 0:
            # episodes drawn (calls in flight included) + k updates' batches <= spi x inserted
            room = _fit(self._committed(policy_id), plan.sp + plan.xp, spi * (sp_in + xp_in))
            if room < 1:
                return self._block(policy_id, "samples_per_insert")
        if policy_id == self.br:
            ratio = self.flow.br_updates_per_member_update
            slowest = self._slowest_member()
            if ratio > 0 and slowest is not None:
                # BR updates (calls in flight included) + k <= ratio x slowest, exactly: the
                # BR's k-th update waits until the slowest member has finished its k-th
                done = self.updates[policy_id] + self.in_flight[policy_id]
                room = min(room, _fit(done, 1, ratio * slowest))
                if room < 1:
                    return self._block(policy_id, "br_ratio")
            stale = self.member_staleness()
            if any(s < 0 or s > self.flow.br_max_staleness for s in stale.values()):
                return self._block(policy_id, "member_staleness")
        self.blocked.pop(policy_id, None)
        return room

    def _block(self, policy_id: int, why: str) -> float:
        self.blocked[policy_id] = why
        return 0

    def may_update(self, policy_id: int) -> bool:
        """Whether learner `policy_id` may start one more update now (reason in `self.blocked`)."""
        return self._room(policy_id) >= 1

    def rollouts_allowed(self) -> bool:
        """False while a learner that may update is below `min_samples_per_insert` (both
        runtimes: `decide` starts no rollout call, and `serial_round` keeps its learners
        updating until it is true again)."""
        low = self.flow.min_samples_per_insert
        if low <= 0:
            return True
        for policy_id in self.policy_ids:
            if (self._committed(policy_id) < low * self._inserted(policy_id)
                    and self.may_update(policy_id)):
                return False
        return True

    def updates_allowed(self, policy_id: int) -> int:
        """How many updates one more call of learner `policy_id` may run now (0: no call):
        what `_room` leaves (the calls in flight counted), at most `flow.max_updates_per_call`."""
        return int(min(self._room(policy_id), self.flow.max_updates_per_call))

    def decide(self, rollout_calls: Mapping[int, int], update_calls: Mapping[int, int]) -> Decision:
        """What the Ray runtime may start now, given the calls it has in flight:
        `rollout_calls[w]` of worker w (every worker id a key) and `update_calls[p]` of
        learner p (a missing id: none).

        A worker gets calls up to `flow.max_inflight_rollouts`, none while `rollouts_allowed`
        is false. A learner with `flow.max_inflight_updates` calls in flight gets none (and is
        not asked); any other gets one call of `updates_allowed` updates (0: no call). Every
        answer is read off the same state, so the runtime may start them in any order, each
        call being `reserve`d as it goes out."""
        go = self.rollouts_allowed()
        cap = self.flow.max_inflight_rollouts
        rollouts = {w: max(cap - n, 0) if go else 0 for w, n in rollout_calls.items()}
        updates = {p: self.updates_allowed(p)
                   for p in self.policy_ids
                   if update_calls.get(p, 0) < self.flow.max_inflight_updates}
        return Decision(rollouts, updates)

    def serial_round(self) -> Iterator[list[int]]:
        """The serial runtime's learning between two rounds of rollouts, as passes: each yields
        the policies that get one update now, all decided before any of them updates (one
        learner's update in a pass does not change another's permission in that pass). The
        caller runs those updates and records them (`record_update`) before the next pass.

        Passes go on while any policy may update and either `max_samples_per_insert` bounds
        the learners (they stop at it) or `rollouts_allowed` is false (the learners catch up
        to `min_samples_per_insert` before the next rollouts). Without either bound a round is
        one pass: one update per policy per round of rollouts, as Algorithm 1. At most
        `SERIAL_MAX_PASSES` passes."""
        for _ in range(SERIAL_MAX_PASSES):
            ready = [p for p in self.policy_ids if self.may_update(p)]
            if not ready:
                return
            yield ready
            if self.flow.max_samples_per_insert <= 0 and self.rollouts_allowed():
                return

    # ------------------------------------------------- update calls in flight (Ray runtime)
    def reserve(self, policy_id: int, num_updates: int) -> None:
        """A call of `num_updates` updates of learner `policy_id` goes out: its samples count
        against the bounds from now on (`num_updates` times the batch sizes)."""
        if num_updates < 1:
            raise ValueError(f"reserve: num_updates must be >= 1, got {num_updates}")
        self.in_flight[policy_id] += num_updates

    def settle(self, policy_id: int, asked: int, num_updates: int, sampled: int) -> None:
        """A call reserved with `asked` updates returned: the learner now has `num_updates`
        updates in all, and the call drew `sampled` episodes (fewer than reserved when the
        replay ran short and the call stopped early)."""
        self._release(policy_id, asked, "settle")
        self.record_update(policy_id, num_updates, sampled)

    def cancel(self, policy_id: int, asked: int) -> None:
        """A call reserved with `asked` updates was lost (its learner died or hung): nothing
        it drew is counted."""
        self._release(policy_id, asked, "cancel")

    def _release(self, policy_id: int, asked: int, who: str) -> None:
        if not 1 <= asked <= self.in_flight[policy_id]:
            raise ValueError(f"{who}: {asked} updates of policy {policy_id} were not reserved "
                             f"({self.in_flight[policy_id]} in flight)")
        self.in_flight[policy_id] -= asked

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """The counters a resume continues from (`in_flight` is 0 at a checkpoint, not saved)."""
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "inserted": [[p, kind, n] for (p, kind), n in sorted(self.inserted.items())],
            "sampled": {str(k): v for k, v in self.sampled.items()},
            "updates": {str(k): v for k, v in self.updates.items()},
            "published": {str(k): v for k, v in self.published.items()},
            "xp_member_version": {str(k): v for k, v in self.xp_member_version.items()},
            "episodes_by_worker": {str(k): v for k, v in self.episodes_by_worker.items()},
            "xp_partners_of_br": {str(k): v for k, v in self.xp_partners_of_br.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.env_steps = int(state["env_steps"])
        self.episodes = int(state["episodes"])
        self.inserted = {(int(p), kind): int(n) for p, kind, n in state["inserted"]}

        def ints(d: dict[str, Any]) -> dict[int, int]:
            return {int(k): int(v) for k, v in d.items()}

        self.sampled = ints(state["sampled"])
        self.updates = ints(state["updates"])
        self.published = ints(state["published"])
        self.xp_member_version = ints(state["xp_member_version"])
        self.episodes_by_worker = ints(state["episodes_by_worker"])
        self.xp_partners_of_br = ints(state["xp_partners_of_br"])
        self.in_flight = {p: 0 for p in self.policy_ids}
