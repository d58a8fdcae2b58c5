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
runtimes and are tested without either (docs/design.md §9).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pbt.config import check
from pbt.core import EpisodeKind, Match, RolloutStats, br_id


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

    def __post_init__(self) -> None:
        check(self.n_members >= 1, "n_members", f"must be >= 1, got {self.n_members}")
        check(self.xp_weight >= 0, "xp_weight", f"must be >= 0, got {self.xp_weight}")
        check(self.br_sp_weight >= 0, "br_sp_weight", f"must be >= 0, got {self.br_sp_weight}")
        if self.train_br:
            check(self.xp_weight > 0, "xp_weight", "must be > 0 when train_br is true: the BR "
                  "learns only from XP games with the members")

    @property
    def policy_ids(self) -> list[int]:
        ids = list(range(self.n_members))
        return ids + [br_id(self.n_members)] if self.train_br else ids

    @property
    def br(self) -> int | None:
        return br_id(self.n_members) if self.train_br else None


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
    update; new rollout calls wait while a learner is below it (Ray runtime). Why: on a small
    machine rollouts otherwise take the CPU from learning, and most games are never learned
    from. Learners that wait for another reason (warm-up, the BR rules) never hold rollouts
    back, so the bound cannot deadlock. 0 disables it."""
    publish_every: int = 10
    """Learner updates between snapshot publications. Why: moving weights costs time; actors and
    the other members then see weights at most this many updates old (plus refresh lag)."""
    br_updates_per_member_update: float = 1.0
    """BR updates allowed per update of the slowest member (Algorithm 1: one BR update per
    round of member updates). <= 0 removes the bound."""
    br_max_staleness: int = 100
    """Largest allowed gap, in member updates, between a member's latest published snapshot and
    the newest snapshot of that member that played in the BR's XP data; the BR waits while any
    member is staler. Why: the BR must track the current population, not its past."""
    max_inflight_rollouts: int = 1
    """Rollout calls in flight per worker (Ray runtime). Why: bounds memory and the age of the
    snapshots an episode is played with; 1 still overlaps acting with learning."""
    max_inflight_updates: int = 1
    """Update calls in flight per learner (Ray runtime); 1 keeps sampling on fresh priorities."""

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


class Coordinator:
    """Schedule state and decisions (see module docstring). Checkpointable."""

    def __init__(self, pop: PopulationConfig, flow: FlowConfig, sp_batch: int, xp_batch: int):
        self.pop = pop
        self.flow = flow
        self.sp_batch = sp_batch
        self.xp_batch = xp_batch
        self.policy_ids = pop.policy_ids
        self.br = pop.br
        self.env_steps = 0
        self.episodes = 0
        self.inserted: dict[tuple[int, EpisodeKind], int] = {}
        self.sampled: dict[int, int] = {pid: 0 for pid in self.policy_ids}
        self.updates: dict[int, int] = {pid: 0 for pid in self.policy_ids}
        self.published: dict[int, int] = {pid: -1 for pid in self.policy_ids}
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
            weights.append((Match((i, i), "sp"), 1.0))
            if self.br is not None:
                weights.append((Match((i, self.br), "xp"), self.pop.xp_weight))
        if self.br is not None:
            weights.append((Match((self.br, self.br), "sp"), self.pop.br_sp_weight))
        total = sum(w for _, w in weights)
        # long enough that every weight is represented to within ~1/length
        length = max(len(weights), int(round(8 * total / min(w for _, w in weights if w > 0))))
        return weighted_cycle(weights, min(length, 256))

    # ------------------------------------------------------------- observation
    def record_rollout(self, stats: RolloutStats) -> None:
        self.env_steps += stats.env_steps
        E = stats.num_episodes
        if E == 0:
            return
        self.episodes += E
        self.episodes_by_worker[stats.worker] = self.episodes_by_worker.get(stats.worker, 0) + E
        ids, xp = stats.policy_ids, stats.is_xp
        # destinations (Algorithm 1): SP (i, i) -> SPB_i; XP (i, BR) -> XPB_i and XPB_BR
        for kind, pids in (("sp", ids[~xp, 0]), ("xp", ids[xp].ravel())):
            for pid, n in zip(*np.unique(pids, return_counts=True), strict=True):
                self.inserted[(int(pid), kind)] = self.inserted.get((int(pid), kind), 0) + int(n)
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
        for pid, c in counts.items():
            for kind in ("sp", "xp"):
                if f"{kind}_size" in c:
                    self.warm_offset[(pid, kind)] = self.inserted.get((pid, kind), 0) - int(c[f"{kind}_size"])

    def record_update(self, pid: int, num_updates: int, sampled: int) -> None:
        self.updates[pid] = num_updates
        self.sampled[pid] += sampled

    def record_publish(self, pid: int, version: int) -> None:
        self.published[pid] = max(self.published[pid], version)

    # --------------------------------------------------------------- decisions
    def trains_on_xp(self, pid: int) -> bool:
        return self.br is not None

    def batch_sizes(self, pid: int) -> tuple[int, int]:
        """(SP, XP) episodes per update of learner `pid`."""
        return (self.sp_batch, self.xp_batch if self.trains_on_xp(pid) else 0)

    def member_staleness(self) -> dict[int, int]:
        """Member updates between its latest snapshot and the newest one in the BR's XP data."""
        return {i: (max(self.published[i], 0) - self.xp_member_version[i])
                if self.xp_member_version[i] >= 0 else -1
                for i in range(self.pop.n_members)}

    def may_update(self, pid: int) -> bool:
        """Whether learner `pid` may run one more update now (reason in `self.blocked`)."""
        sp_in = self.inserted.get((pid, "sp"), 0)
        xp_in = self.inserted.get((pid, "xp"), 0)
        sp_now = sp_in - self.warm_offset.get((pid, "sp"), 0)
        xp_now = xp_in - self.warm_offset.get((pid, "xp"), 0)
        warm = self.flow.warmup_episodes
        if sp_now < warm or (self.trains_on_xp(pid) and xp_now < warm):
            self.blocked[pid] = "warmup"
            return False
        spb, xpb = self.batch_sizes(pid)
        spi = self.flow.max_samples_per_insert
        if spi > 0 and self.sampled[pid] + spb + xpb > spi * (sp_in + xp_in):
            self.blocked[pid] = "samples_per_insert"
            return False
        if pid == self.br:
            ratio = self.flow.br_updates_per_member_update
            slowest = min(self.updates[i] for i in range(self.pop.n_members))
            if ratio > 0 and self.updates[pid] + 1 > ratio * slowest + 1:
                self.blocked[pid] = "br_ratio"
                return False
            stale = self.member_staleness()
            if any(s < 0 or s > self.flow.br_max_staleness for s in stale.values()):
                self.blocked[pid] = "member_staleness"
                return False
        self.blocked.pop(pid, None)
        return True

    def rollouts_allowed(self) -> bool:
        """False while a learner that may update is below `min_samples_per_insert`."""
        low = self.flow.min_samples_per_insert
        if low <= 0:
            return True
        for pid in self.policy_ids:
            inserted = self.inserted.get((pid, "sp"), 0) + self.inserted.get((pid, "xp"), 0)
            if self.sampled[pid] < low * inserted and self.may_update(pid):
                return False
        return True

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "inserted": [[pid, kind, n] for (pid, kind), n in sorted(self.inserted.items())],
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
        self.inserted = {(int(pid), kind): int(n) for pid, kind, n in state["inserted"]}

        def ints(d: dict[str, Any]) -> dict[int, int]:
            return {int(k): int(v) for k, v in d.items()}

        self.sampled = ints(state["sampled"])
        self.updates = ints(state["updates"])
        self.published = ints(state["published"])
        self.xp_member_version = ints(state["xp_member_version"])
        self.episodes_by_worker = ints(state["episodes_by_worker"])
        self.xp_partners_of_br = ints(state["xp_partners_of_br"])
