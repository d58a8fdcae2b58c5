"""The Ray actors of a run and the evaluation task: thin wrappers around the Ray-free objects
(`pbt.ray_runtime` places them and drives them; its docstring has the placement).

`LearnerActor` wraps the same `pbt.trainer.PolicyTrainer` the serial runtime uses, with
proxies that forward its `Replay` and `Store` calls to the actors; `RolloutActor` the same
`RolloutWorker`, routing its episodes with `pbt.base.core.route`; `ReplayActor` a policy's
`PolicyBuffers`; `SnapshotStoreActor` the `SnapshotStore`; `LoggerActor` the `TBLogger`.
"""

from __future__ import annotations

import os
import warnings
from typing import Any, Iterable

import ray
import torch
from ray.exceptions import RayActorError

from pbt.base.core import Batch, EpisodeBatch, Match, RolloutStats, Snapshot, route
from pbt.builder import EnvDims, PolicyBuffers, SampleKey, make_buffers, make_learner, make_worker
from pbt.pool_config import PoolConfig
from pbt.runner import play_evaluation
from pbt.snapshots import SnapshotStore
from pbt.tb_logger import TBLogger
from pbt.trainer import PolicyTrainer, TrainResult


def _set_threads(n: int) -> None:
    torch.set_num_threads(max(int(n), 1))


# ------------------------------------------------------------------ actors


@ray.remote(num_cpus=0)
class SnapshotStoreActor(SnapshotStore):
    """`SnapshotStore` in its own long-lived process."""


@ray.remote(num_cpus=0)
class LoggerActor:
    def __init__(self, logdir: str):
        # nobody waits on this actor's calls: a failed write is one warning line, not an error
        self.tb = TBLogger(logdir, on_error="warn")

    def scalars(self, step: int, values: dict[str, float]) -> None:
        self.tb.scalars(step, values)

    def image(self, tag: str, step: int, png: bytes) -> None:
        self.tb.image(tag, step, png)

    def close(self) -> None:
        self.tb.close()


@ray.remote(num_cpus=0)
class ReplayActor:
    """A policy's `PolicyBuffers` (SP + XP `PrioritizedEpisodeReplay`)."""

    def __init__(self, cfg: PoolConfig, policy_id: int):
        self.buffers: PolicyBuffers = make_buffers(cfg, policy_id)

    def add_batch(self, batch: EpisodeBatch) -> dict[str, int]:
        self.buffers.add_batch(batch)
        return self.buffers.counts()

    def sample(self) -> tuple[Batch, Batch | None] | None:
        """`PolicyBuffers.sample`: None while a buffer holds fewer episodes than a batch (a
        rebuilt or restored replay that the coordinator's counts run ahead of)."""
        return self.buffers.sample()

    def update_priorities(self, sp: SampleKey, sp_prio, xp: SampleKey | None, xp_prio) -> None:
        self.buffers.update_priorities(sp, sp_prio, xp, xp_prio)

    def forget_after(self, version: int) -> int:
        return self.buffers.forget_after(version)

    def counts(self) -> dict[str, int]:
        return self.buffers.counts()

    def process_id(self) -> int:
        """The OS process id of this actor (liveness pings; tests kill it by this)."""
        return os.getpid()

    def episodes_by_worker(self) -> dict[int, int]:
        return dict(self.buffers.episodes_by_worker)

    def xp_partners(self) -> dict[int, int]:
        return dict(self.buffers.xp_partners)

    def state_dict(self) -> dict[str, Any]:
        return self.buffers.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.buffers.load_state_dict(state)


class _ReplayProxy:
    """`core.Replay` over a `ReplayActor` handle, for a trainer inside a learner actor."""

    def __init__(self, handle: Any):
        self.handle = handle

    def sample(self) -> tuple[Batch, Batch | None] | None:
        return ray.get(self.handle.sample.remote())

    def update_priorities(self, sp: SampleKey, sp_prio, xp: SampleKey | None, xp_prio) -> None:
        # not waited for: the next sample may still see the old priorities, which costs less
        # than a round trip per update
        self.handle.update_priorities.remote(sp, sp_prio, xp, xp_prio)

    def forget_after(self, version: int) -> int:
        # waited for (restores are rare): the next sample must not draw the forgotten episodes
        return int(ray.get(self.handle.forget_after.remote(version)))


class _StoreProxy:
    """`core.Store` over a `SnapshotStoreActor` handle, for a trainer inside a learner actor."""

    def __init__(self, handle: Any):
        self.handle = handle

    def put(self, snapshot: Snapshot) -> int:
        return ray.get(self.handle.put.remote(snapshot))

    def newer_than(self, held: dict[int, int], policy_ids: Iterable[int] | None = None
                   ) -> dict[int, Snapshot]:
        ids = None if policy_ids is None else list(policy_ids)
        return ray.get(self.handle.newer_than.remote(held, ids))


@ray.remote
class LearnerActor:
    """A `PolicyTrainer` that samples from its own `ReplayActor` and publishes to the store."""

    def __init__(self, cfg: PoolConfig, policy_id: int, dims: EnvDims, replay, store):
        _set_threads(cfg.ray.learner_torch_threads)
        self.policy_id = policy_id
        self.learner = make_learner(cfg, policy_id, dims)
        self.trainer = PolicyTrainer.of(cfg, self.learner, _ReplayProxy(replay), _StoreProxy(store))

    def num_updates(self) -> int:
        return self.learner.num_updates

    def set_replay(self, replay) -> None:
        """Sample from `replay` from now on (a rebuilt replay actor)."""
        self.trainer.replay = _ReplayProxy(replay)

    def process_id(self) -> int:
        """The OS process id of this actor (liveness pings; tests kill it by this)."""
        return os.getpid()

    def set_version_floor(self, version: int) -> None:
        """Publish versions >= `version` from now on."""
        self.trainer.set_version_floor(version)

    def publish(self) -> int:
        return self.trainer.publish()

    def finish(self) -> TrainResult:
        """The end of the run: the repairing guard's final check, then the last snapshot."""
        return self.trainer.finish()

    def train(self, num_updates: int) -> TrainResult:
        """Run up to `num_updates` updates (fewer when the replay runs short)."""
        return self.trainer.train(num_updates)

    def state_dict(self) -> dict[str, Any]:
        return self.learner.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.learner.load_state_dict(state)


@ray.remote
class RolloutActor:
    """A `RolloutWorker` that refreshes snapshots per call and pushes episodes to the replays."""

    def __init__(self, cfg: PoolConfig, worker_id: int, replays: dict[int, Any], store, session: int = 0):
        _set_threads(cfg.rollout.torch_threads)
        with warnings.catch_warnings():  # the property warns about an internal deprecated call
            warnings.simplefilter("ignore")
            restarted = ray.get_runtime_context().was_current_actor_reconstructed
        # a restarted worker must not replay the random stream of its previous life
        restart = int.from_bytes(os.urandom(4), "little") if restarted else 0
        self.worker = make_worker(cfg, worker_id, restart=restart, session=session)
        self.replays, self.store = replays, store
        self.worker_id = worker_id
        # inserts of the previous call, still in flight, and its stats (reported once they land)
        self._pending: tuple[list[Any], RolloutStats] | None = None

    def process_id(self) -> int:
        """The OS process id of this actor (restart waits; tests kill it by this)."""
        return os.getpid()

    def node(self) -> str:
        return ray.get_runtime_context().get_node_id()

    def set_replays(self, replays: dict[int, Any]) -> None:
        self.replays = replays

    def run(self, num_steps: int, matches: list[Match]) -> RolloutStats:
        """Play `num_steps` steps; return the stats of the PREVIOUS call, whose episodes are now
        in replay (the coordinator counts an episode only once it is there).

        This call's inserts stay in flight while the next call plays: waiting for them here
        would leave the core idle while the replay actors copy the episodes in.
        """
        confirmed = self.flush()
        if matches != self.worker.matches:
            self.worker.set_matches(matches)
        newer = ray.get(self.store.newer_than.remote(self.worker.versions))
        self.worker.set_snapshots(newer)
        episodes, stats = self.worker.run(num_steps)
        refs = [self.replays[p].add_batch.remote(EpisodeBatch.pack(group))
                for (p, _), group in route(episodes).items()]
        self._pending = (refs, stats)
        return confirmed

    def flush(self) -> RolloutStats:
        """Wait for the pending inserts; their call's stats (empty stats if none were pending)."""
        if self._pending is None:
            return RolloutStats.collect(self.worker_id, 0, 0.0, [], self.worker.versions)
        refs, stats = self._pending
        self._pending = None
        try:
            ray.get(refs)
        except RayActorError:
            # a replay died with some of these episodes: none of the call's episodes is
            # reported, so the coordinator never counts one that is not in a buffer (the
            # driver rebuilds the replay and sends this worker the new handle)
            return RolloutStats.collect(self.worker_id, 0, 0.0, [], self.worker.versions)
        return stats


@ray.remote
def _remote_eval(cfg: PoolConfig, weights: dict[int, Any]):
    _set_threads(1)
    # on the workers' device, as in the serial runner: the task reserves a worker's GPU share
    # when the workers act on one (`Demand.eval_gpus`), else Ray hides the GPUs from it
    return play_evaluation(cfg, weights, cfg.rollout.device)
