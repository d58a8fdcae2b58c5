"""The learner step of one policy, written once for both runtimes.

`PolicyTrainer.train(n)` runs up to n updates of one policy: sample its own SP and XP
buffers, refresh the other members' snapshots (for the TrajeDi term, docs/design.md §8),
update, hand the new priorities back, and publish a snapshot every `flow.publish_every`
updates. `SerialRunner` calls it with the objects of its process; `LearnerActor` (Ray)
calls it with proxies that forward `Replay` and `Store` calls to their actors. It imports
no Ray, and it decides nothing about *when* to train: that is the coordinator's
(`pbt.schedule.Coordinator`), to which the runtimes report the `TrainResult`.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from pbt.base.core import Learner, Replay, Snapshot, Store, sample_key
from pbt.evaluation import Evaluator
from pbt.pool_config import PoolConfig


@dataclass
class TrainResult:
    """What one `PolicyTrainer.train` call did; the runtimes hand it to the coordinator
    (`Coordinator.record_update` / `settle`, `record_publish`) and the metrics."""

    policy_id: int
    """The policy trained."""
    num_updates: int
    """The learner's update count after the call (all updates since the run began)."""
    updates: int
    """Updates run by this call: the `n` asked, or fewer when the replay ran short."""
    sampled: int
    """Episodes drawn by this call: per update, SP batch size + XP batch size (0 without XP)."""
    published: int | None
    """Version of the last snapshot this call published; None when it published none."""
    extras: dict[str, float] = field(default_factory=dict)
    """The learner's scalars of the last update of the call (`R2D2Learner.update`'s keys,
    priorities and flags left out); {} when the call ran no update."""
    seconds: float = 0.0
    """Wall seconds the call took."""
    events: list[str] = field(default_factory=list)
    """Lines for the run's log: the repairing guard's restores in this call (mode 'restore')."""


def greedy_sp_eval(cfg: PoolConfig, policy_id: int) -> Callable[[Mapping[str, Any]], float]:
    """The repairing guard's estimate (`learner.trajedi.guard`, mode 'restore'): weights ->
    the mean score of `eval_games` greedy self-play games of policy `policy_id` on the fixed
    decks of `eval_seed` (true colours, on the CPU). The networks are built at the first call
    and reloaded after; each call deals the same games."""
    g = cfg.learner.trajedi.guard
    env_cfg = dataclasses.replace(cfg.game_config, other_play=False)
    held: list[Evaluator] = []

    def evaluate(weights: Mapping[str, Any]) -> float:
        if not held:
            held.append(Evaluator(env_cfg, {policy_id: cfg.network}, {policy_id: weights}, "cpu"))
        else:
            held[0].nets[policy_id].load_state_dict(weights)
        games = held[0].play((policy_id, policy_id), g.eval_games, g.eval_seed)
        return float(games.scores.mean())

    return evaluate


def restore_message(update: int, final: bool, estimate: float, floor: float, lost: int,
                    restores: int, alpha: float, ramp_updates: int) -> str:
    """The log line of one restore (launch/guard_table.py parses it back: `parse_restores`)."""
    return (f"guard: restored the last good snapshot at update {update}"
            f"{' (final check)' if final else ''} (greedy SP {estimate:.2f} < floor {floor:.2f}; "
            f"{lost} updates undone; restore {restores}, alpha now {alpha:.4g}, ramped in over "
            f"{ramp_updates} updates)")


def scalar_extras(extras: Mapping[str, Any]) -> dict[str, float]:
    """The numeric scalars of a learner's extras, as floats (no arrays, no flags)."""
    return {k: float(v) for k, v in extras.items()
            if isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)}


class PolicyTrainer:
    """Trains one policy from its own buffers; see the module docstring.

    Published versions are the update count plus `version_offset`: a learner rebuilt from a
    checkpoint is behind the versions its dead predecessor published, and versions must keep
    increasing (the store, the workers and the peers' caches key on them; staleness subtracts
    them). It stays 0 in the serial runtime.
    """

    def __init__(self, learner: Learner, replay: Replay, store: Store, *, n_members: int,
                 publish_every: int, needs_members: bool,
                 guard_eval: Callable[[Mapping[str, Any]], float] | None = None):
        """`needs_members`: the learner evaluates the other members' snapshots (TrajeDi term
        or its monitor); otherwise it is given none and they are never fetched. `guard_eval`:
        the repairing guard's evaluation (`greedy_sp_eval`), for a learner whose guard mode is
        'restore' (it has `guard_due` / `guard_check`); None: no checks."""
        if publish_every < 1:
            raise ValueError(f"PolicyTrainer: publish_every must be >= 1, got {publish_every}")
        self.learner = learner
        self.replay = replay
        self.store = store
        self.n_members = n_members
        self.publish_every = publish_every
        self.needs_members = needs_members
        self.version_offset = 0
        self.members: dict[int, Snapshot] = {}  # the latest snapshot fetched of each member
        self.guard_eval = guard_eval
        self.guard_eval_s = 0.0  # wall seconds spent in guard evaluations (this process)
        self.guard_forgotten = 0  # replay episodes forgotten at restores (this process)

    @classmethod
    def of(cls, cfg: PoolConfig, learner: Learner, replay: Replay, store: Store) -> PolicyTrainer:
        """The trainer of `learner` in a run configured by `cfg`."""
        n, tcfg = cfg.population.n_members, cfg.learner.trajedi
        # what the learner evaluates members for (R2D2Learner.update): members only, n >= 2
        needs = learner.policy_id < n and n >= 2 and (tcfg.alpha > 0.0 or tcfg.monitor)
        restoring = getattr(learner, "restorer", None) is not None
        return cls(learner, replay, store, n_members=n, publish_every=cfg.flow.publish_every,
                   needs_members=needs,
                   guard_eval=greedy_sp_eval(cfg, learner.policy_id) if restoring else None)

    @property
    def policy_id(self) -> int:
        return self.learner.policy_id

    def set_version_floor(self, version: int) -> None:
        """Publish versions >= `version` from now on."""
        self.version_offset = max(0, int(version) - self.learner.num_updates)

    def snapshot(self) -> Snapshot:
        snap = self.learner.snapshot()
        if self.version_offset:
            snap = dataclasses.replace(snap, version=snap.version + self.version_offset)
        return snap

    def publish(self) -> int:
        """Put a snapshot of the learner now into the store; the version the store holds."""
        return self.store.put(self.snapshot())

    def _member_snapshots(self) -> list[Snapshot]:
        """The latest snapshot of every member, in member order ([] when not needed)."""
        if not self.needs_members:
            return []
        held = {p: s.version for p, s in self.members.items()}
        self.members.update(self.store.newer_than(held, list(range(self.n_members))))
        return [self.members[i] for i in range(self.n_members) if i in self.members]

    def train(self, n: int) -> TrainResult:
        """Run up to `n` updates; stops early when the replay cannot fill a batch."""
        t0 = time.perf_counter()
        extras: dict[str, Any] = {}
        sampled = done = 0
        published: int | None = None
        events: list[str] = []
        for _ in range(n):
            batches = self.replay.sample()
            if batches is None:  # too few episodes stored; the runtime asks again later
                break
            sp, xp = batches
            extras = self.learner.update(sp, xp, self._member_snapshots())
            self.replay.update_priorities(sample_key(sp), extras["sp_priorities"], sample_key(xp),
                                          extras.get("xp_priorities"))
            sampled += len(sp.indices) + (len(xp.indices) if xp is not None else 0)
            done += 1
            # a restore is published at once, as the version of this update (never published
            # before: versions only grow), so the BR and the other members see it next
            if (self._guard_check(extras, events)
                    or self.learner.num_updates % self.publish_every == 0):
                published = self.publish()
        return TrainResult(self.policy_id, self.learner.num_updates, done, sampled, published,
                           scalar_extras(extras), time.perf_counter() - t0, events)

    def finish(self) -> TrainResult:
        """The end of the run, before the final checkpoint and evaluation (`RunnerBase.finish`
        calls it once per learner, in both runtimes): the repairing guard's final check (docs/design.md §11;
        no patience: an armed member below its floor is restored now), then a snapshot of the
        weights the run ends with. A restore here is published as a version never used before
        (the update count's may already hold the broken weights, and the store keeps a version
        only once), so the final evaluation and checkpoint see the restored weights."""
        t0 = time.perf_counter()
        extras: dict[str, Any] = {}
        events: list[str] = []
        if self._guard_check(extras, events, final=True):
            self.version_offset += 1
        published = self.publish()
        return TrainResult(self.policy_id, self.learner.num_updates, 0, 0, published,
                           scalar_extras(extras), time.perf_counter() - t0, events)

    def _guard_check(self, extras: dict[str, Any], events: list[str], final: bool = False) -> bool:
        """The repairing guard's check when one is due (docs/design.md §11), or with `final`
        the run's last check when it has work to do: evaluate the weights, let the learner keep
        or restore; its scalars into `extras`. True: restored."""
        learner: Any = self.learner  # an R2D2Learner with guard mode 'restore'
        if self.guard_eval is None or not (learner.guard_final_due() if final
                                           else learner.guard_due()):
            return False
        t0 = time.perf_counter()
        estimate = self.guard_eval(learner.snapshot().weights)
        self.guard_eval_s += time.perf_counter() - t0
        g = learner.guard_check(estimate, final=final)
        restored = bool(g.pop("restored"))
        lost = int(g.pop("updates_lost_now"))
        extras.update(g, guard_eval_s=self.guard_eval_s)
        if restored:
            events.append(restore_message(learner.num_updates, final, estimate,
                                          g["guard_reference"], lost, int(g["guard_restores"]),
                                          g["guard_alpha"], learner.restorer.cfg.ramp_updates))
            if learner.restorer.cfg.replay_on_restore == "forget":
                # the good snapshot was published as the version of its update (+ offset);
                # the member's episodes of later versions were played by the weights undone
                good = learner.restorer.good_update + self.version_offset
                n = self.replay.forget_after(good)
                self.guard_forgotten += n
                events.append(f"guard: forgot {n} replay episodes played after version {good}")
        if learner.restorer.cfg.replay_on_restore == "forget":
            extras["guard_forgotten"] = float(self.guard_forgotten)
        return restored
