"""The Ray runtime: thin actors around the Ray-free objects, and an asynchronous driver.

Placement (one process each)::

    SnapshotStoreActor   versioned weights; long-lived, so snapshots outlive their learners
    ReplayActor x P      a policy's SP and XP buffers (P = n members + BR)
    LearnerActor x P     one learner per policy; samples only from its own ReplayActor
    RolloutActor x W     a batched env + every policy's network; pushes episodes to replays
    LoggerActor          the run's single TensorBoard writer

The driver (`RayRunner`, in the process that runs `launch/hanabi_pool.py`)
holds the `Coordinator`: it keeps one rollout call in flight per worker and
one update call per learner that the flow control allows, and handles
results as they arrive (`ray.wait`). Every call has a timeout; a dead or hung
actor is reported by name and rebuilt (workers by Ray itself, up to
`ray.worker_max_restarts`; learners and replays from the last checkpoint),
so the run never waits silently on a dead actor.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import ray
import torch
from ray.exceptions import (
    ActorDiedError,
    ActorUnavailableError,
    GetTimeoutError,
    RayActorError,
    RayTaskError,
)

from pbt.builder import EnvDims, PolicyBuffers, make_buffers, make_learner, make_worker, sample_key
from pbt.core import Episode, EpisodeBatch, Match, RolloutStats, Snapshot, destinations, policy_name
from pbt.evaluation import evaluation_report
from pbt.placement import FIX, Demand, PlacementError
from pbt.pool_config import PoolConfig
from pbt.runner import RunnerBase, StopOnInterrupt
from pbt.snapshots import SnapshotStore
from pbt.tb_logger import TBLogger


def _set_threads(n: int) -> None:
    torch.set_num_threads(max(int(n), 1))


@contextlib.contextmanager
def _loopback_only():
    """While a local instance starts, make Ray keep 127.0.0.1 as its node address.

    On Linux, Ray 2.61 replaces a loopback node address (`_node_ip_address="127.0.0.1"`) by the
    machine's routable one, and its servers then listen there (GCS and raylet on every
    interface). `RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`, Ray's switch for single-machine
    instances, keeps the loopback address, and then every Ray process binds 127.0.0.1. The
    processes Ray starts inherit the variable; this process reads Ray's constant, computed
    when `ray` was imported, so it is set for the start too. Both are restored afterwards.
    """
    from ray._private import ray_constants

    key = ray_constants.ENABLE_RAY_CLUSTERS_ENV_VAR
    env, flag = os.environ.get(key), ray_constants.ENABLE_RAY_CLUSTER
    os.environ[key], ray_constants.ENABLE_RAY_CLUSTER = "0", False
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = flag
        if env is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = env


# ------------------------------------------------------------------ actors


@ray.remote(num_cpus=0)
class SnapshotStoreActor(SnapshotStore):
    """`SnapshotStore` in its own long-lived process."""


@ray.remote(num_cpus=0)
class LoggerActor:
    def __init__(self, logdir: str):
        self.tb = TBLogger(logdir)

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

    def sample(self):
        """(SP batch, XP batch or None), or None while a buffer holds fewer episodes than a
        batch (a rebuilt or restored replay that the coordinator's counts run ahead of)."""
        return self.buffers.sample() if self.buffers.can_sample() else None

    def update_priorities(self, sp, sp_prio, xp, xp_prio) -> None:
        self.buffers.update_priorities(sp, sp_prio, xp, xp_prio)

    def counts(self) -> dict[str, int]:
        return self.buffers.counts()

    def pid(self) -> int:
        return os.getpid()

    def episodes_by_worker(self) -> dict[int, int]:
        return dict(self.buffers.episodes_by_worker)

    def xp_partners(self) -> dict[int, int]:
        return dict(self.buffers.xp_partners)

    def state_dict(self) -> dict[str, Any]:
        return self.buffers.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.buffers.load_state_dict(state)


@ray.remote
class LearnerActor:
    """An `R2D2Learner` that samples from its own `ReplayActor` and publishes to the store."""

    def __init__(self, cfg: PoolConfig, policy_id: int, dims: EnvDims, replay, store):
        _set_threads(cfg.ray.learner_torch_threads)
        self.cfg, self.pid = cfg, policy_id
        self.learner = make_learner(cfg, policy_id, dims)
        self.replay, self.store = replay, store
        self.members: dict[int, Snapshot] = {}
        self.needs_members = self.learner.trajedi_on or (
            policy_id < cfg.population.n_members and cfg.learner.trajedi.monitor)
        # published version = updates + offset: a learner rebuilt from a checkpoint is behind
        # the versions its dead predecessor published, and versions must keep increasing (the
        # store, the workers and the peers' caches key on them; staleness subtracts them)
        self.version_offset = 0

    def num_updates(self) -> int:
        return self.learner.num_updates

    def set_replay(self, replay) -> None:
        self.replay = replay

    def pid(self) -> int:
        return os.getpid()

    def set_version_floor(self, version: int) -> None:
        """Publish versions >= `version` from now on."""
        self.version_offset = max(0, int(version) - self.learner.num_updates)

    def _snapshot(self) -> Snapshot:
        snap = self.learner.snapshot()
        return dataclasses.replace(snap, version=snap.version + self.version_offset)

    def publish(self) -> int:
        return ray.get(self.store.put.remote(self._snapshot()))

    def train(self, num_updates: int) -> dict[str, Any]:
        """Run up to `num_updates` updates; returns the last extras and the counts."""
        extras: dict[str, Any] = {}
        sampled = 0
        published = -1
        t0 = time.perf_counter()
        for _ in range(num_updates):
            batches = ray.get(self.replay.sample.remote())
            if batches is None:  # not enough episodes stored yet; the driver asks again later
                break
            sp, xp = batches
            if self.needs_members:
                held = {p: s.version for p, s in self.members.items()}
                self.members.update(ray.get(self.store.newer_than.remote(
                    held, list(range(self.cfg.population.n_members)))))
            extras = self.learner.update(sp, xp, list(self.members.values()))
            self.replay.update_priorities.remote(sample_key(sp), extras.pop("sp_priorities"),
                                                 sample_key(xp), extras.pop("xp_priorities", None))
            sampled += len(sp.indices) + (len(xp.indices) if xp is not None else 0)
            if self.learner.num_updates % self.cfg.flow.publish_every == 0:
                published = ray.get(self.store.put.remote(self._snapshot()))
        scalars = {k: v for k, v in extras.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
        return {"num_updates": self.learner.num_updates, "sampled": sampled, "published": published,
                "extras": scalars, "seconds": time.perf_counter() - t0}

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

    def pid(self) -> int:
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
        by_dest: dict[tuple[int, str], list[Episode]] = {}
        for ep in episodes:
            for p, kind in destinations(ep.policy_ids, ep.kind):
                by_dest.setdefault((p, kind), []).append(ep)
        refs = [self.replays[p].add_batch.remote(EpisodeBatch.pack(eps)) for (p, _), eps in by_dest.items()]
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
    pop = cfg.population
    return evaluation_report(cfg.game_config, cfg.network, weights, pop.n_members, pop.br, cfg.eval.games,
                             cfg.eval.seed, cfg.eval.figures)


# ------------------------------------------------------------------ driver


@dataclasses.dataclass
class _Call:
    role: str          # "worker" | "learner" | "eval"
    index: int         # worker id or policy id
    started: float
    asked: int = 0     # updates asked of a learner


class RayRunner(RunnerBase):
    """Asynchronous driver over Ray actors; see the module docstring."""

    def __init__(self, cfg: PoolConfig, logdir: str | Path, resume: str | Path | None = None,
                 log: Callable[[str], None] | None = None, address: str | None = None):
        super().__init__(cfg, logdir, resume, log)
        self._started_ray = False
        self._replays_rebuilt_at = -math.inf  # when a replay actor was last rebuilt (monotonic)
        address = address or cfg.ray.address
        self.demand = Demand.of(cfg)
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
            if address:
                # joins a running cluster, whose nodes declared their own CPUs and GPUs
                try:
                    ray.init(address=address, **kwargs)
                except (ConnectionError, ValueError) as err:  # no cluster there, or a bad address
                    self.release()
                    first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
                    raise PlacementError(f"ray address {address!r}: cannot join a Ray cluster there "
                                         f"({first})") from None
            else:
                # "local": a new instance even where a `ray start` cluster runs (address=None
                # would join it, or fail on num_cpus); Ray's CPUs are reservations, so a local
                # instance gets at least what the run reserves
                kwargs["num_cpus"] = cfg.ray.local_num_cpus or max(os.cpu_count() or 1,
                                                                   math.ceil(self.demand.cpus))
                if os.environ.get("RAY_ADDRESS"):
                    self.log(f"note: RAY_ADDRESS is set ({os.environ['RAY_ADDRESS']}, as inside `ray job "
                             "submit`) but ray.address is null: starting a local Ray; pass --address auto "
                             "to join that cluster")
                with _loopback_only():
                    ray.init(address="local", _node_ip_address="127.0.0.1", **kwargs)
            self._started_ray = True
        self._check_fits()
        self._cfg_ref = ray.put(cfg)  # shared by the evaluation tasks
        self.store = SnapshotStoreActor.remote()
        self.logger = LoggerActor.remote(str(self.logdir / "tb"))
        self.replays = {pid: self._new_replay(pid) for pid in self.policy_ids}
        self.learners = {pid: self._new_learner(pid) for pid in self.policy_ids}
        self.workers = {w: self._new_worker(w) for w in range(cfg.rollout.num_workers)}
        self._wait_placed()
        ray.get([lrn.publish.remote() for lrn in self.learners.values()], timeout=cfg.ray.call_timeout_s)
        self.worker_pids: dict[int, int] = {}
        self.inflight: dict[Any, _Call] = {}
        if self.resume_from is not None:
            self.restore(self.resume_from)
        for pid, v in ray.get(self.store.versions.remote(), timeout=cfg.ray.call_timeout_s).items():
            self.coord.record_publish(pid, v)
        self.matches = self.coord.matches()
        self.replay_rebuilds = 0
        self.learner_rebuilds = 0
        # called once per loop iteration with the runner (tests inject faults through this)
        self.on_tick: list[Callable[[RayRunner], None]] = []

    def _check_fits(self) -> None:
        """Stop at once (PlacementError) when the cluster can never hold the run, unless
        ray.wait_for_autoscaler says nodes will come."""
        nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
        short = self.demand.shortfall(ray.cluster_resources(), nodes)
        if short is None:
            return
        if not self.cfg.ray.wait_for_autoscaler:
            if self._started_ray:
                ray.shutdown()
                self._started_ray = False
            raise PlacementError(f"{short}; {FIX}")
        self.log(f"warning: {short}; waiting up to ray.call_timeout_s ({self.cfg.ray.call_timeout_s:g} s) "
                 "for the autoscaler to add nodes (ray.wait_for_autoscaler)")

    def _wait_placed(self) -> None:
        """Every actor answers within ray.call_timeout_s, or the run stops and says which."""
        actors = {f"rollout worker {w}": a for w, a in self.workers.items()}
        actors.update({f"learner {policy_name(p, self.n)}": a for p, a in self.learners.items()})
        refs = {a.pid.remote(): name for name, a in actors.items()}
        ready, pending = ray.wait(list(refs), num_returns=len(refs), timeout=self.cfg.ray.call_timeout_s)
        if pending:
            # the message needs Ray, which shutdown() may stop
            names = ", ".join(sorted(refs[r] for r in pending))
            total, free = ray.cluster_resources(), ray.available_resources()
            message = (f"{names} not placed after {self.cfg.ray.call_timeout_s:g} s (ray.call_timeout_s): "
                       f"the run needs {self.demand.describe()}; the cluster has "
                       f"{total.get('CPU', 0):g} CPUs and {total.get('GPU', 0):g} GPUs in all, "
                       f"{free.get('CPU', 0):g} CPUs and {free.get('GPU', 0):g} GPUs free now; {FIX}")
            # nothing was logged yet: shutdown() need not wait for a logger that may still be starting
            ray.kill(self.logger, no_restart=True)
            self.shutdown()
            raise PlacementError(message)
        ray.get(ready)

    # ----------------------------------------------------------- factories
    def _new_replay(self, pid: int):
        return ReplayActor.remote(self.cfg, pid)

    def _new_learner(self, pid: int):
        return LearnerActor.options(**Demand.of(self.cfg).learner_resources()).remote(
            self.cfg, pid, self.dims, self.replays[pid], self.store)

    def _new_worker(self, w: int):
        r = self.cfg.ray
        opts: dict[str, Any] = {**Demand.of(self.cfg).worker_resources(),
                                "max_restarts": r.worker_max_restarts, "max_task_retries": 0}
        if r.spread_workers:
            opts["scheduling_strategy"] = "SPREAD"
        # the config goes by value (small, inlined in the creation task): Ray re-runs the
        # constructor on restart, and an argument held only in the object store could be gone
        return RolloutActor.options(**opts).remote(self.cfg, w, self.replays, self.store, self.resumes)

    # --------------------------------------------------------------- hooks
    def learner_states(self) -> dict[int, dict[str, Any]]:
        return dict(zip(self.learners, ray.get([a.state_dict.remote() for a in self.learners.values()],
                                               timeout=self.cfg.ray.call_timeout_s), strict=True))

    def buffer_states(self) -> dict[int, dict[str, Any]]:
        return dict(zip(self.replays, ray.get([a.state_dict.remote() for a in self.replays.values()],
                                              timeout=self.cfg.ray.call_timeout_s), strict=True))

    def buffer_counts(self) -> dict[int, dict[str, int]]:
        return dict(zip(self.replays, ray.get([a.counts.remote() for a in self.replays.values()],
                                              timeout=self.cfg.ray.call_timeout_s), strict=True))

    def store_state(self) -> dict[str, Any]:
        return ray.get(self.store.state_dict.remote(), timeout=self.cfg.ray.call_timeout_s)

    def load_components(self, learners, buffers, store) -> None:
        calls = [self.learners[p].load_state_dict.remote(s) for p, s in learners.items()]
        if buffers is not None:
            calls += [self.replays[p].load_state_dict.remote(s) for p, s in buffers.items()]
        calls.append(self.store.load_state_dict.remote(store))
        timeout = self.cfg.ray.call_timeout_s
        ray.get(calls, timeout=timeout)
        # a learner rebuilt in an earlier session published past its update count
        held = ray.get(self.store.versions.remote(), timeout=timeout)
        ray.get([a.set_version_floor.remote(held.get(p, -1)) for p, a in self.learners.items()],
                timeout=timeout)

    def log_scalars(self, step: int, scalars: dict[str, float]) -> None:
        self.logger.scalars.remote(step, scalars)

    def log_images(self, step: int, images: dict[str, bytes]) -> None:
        for tag, png in images.items():
            self.logger.image.remote(tag, step, png)

    # ---------------------------------------------------------- scheduling
    def _updates_allowed(self, pid: int) -> int:
        """How many updates learner `pid` may run in its next call (0: none now)."""
        if not self.coord.may_update(pid):
            return 0
        spb, xpb = self.coord.batch_sizes(pid)
        spi = self.cfg.flow.max_samples_per_insert
        cap = 8  # updates per call: amortises the call overhead, keeps results flowing
        if spi > 0:
            inserted = (self.coord.inserted.get((pid, "sp"), 0) + self.coord.inserted.get((pid, "xp"), 0))
            room = int((spi * inserted - self.coord.sampled[pid]) // (spb + xpb))
            cap = min(cap, room)
        if pid == self.br and self.cfg.flow.br_updates_per_member_update > 0:
            slowest = min(self.coord.updates[i] for i in range(self.n))
            asked = sum(c.asked for c in self.inflight.values() if c.role == "learner" and c.index == pid)
            room = int(self.cfg.flow.br_updates_per_member_update * slowest + 1
                       - self.coord.updates[pid] - asked)
            cap = min(cap, room)
        return max(cap, 0)

    def _busy(self, role: str, index: int) -> int:
        return sum(1 for c in self.inflight.values() if c.role == role and c.index == index)

    def _submit(self) -> None:
        now = time.monotonic()
        rollouts = self.coord.rollouts_allowed()
        for w, actor in self.workers.items():
            while rollouts and self._busy("worker", w) < self.cfg.flow.max_inflight_rollouts:
                ref = actor.run.remote(self.cfg.rollout.steps_per_call, self.matches)
                self.inflight[ref] = _Call("worker", w, now)
        for pid, actor in self.learners.items():
            if self._busy("learner", pid) >= self.cfg.flow.max_inflight_updates:
                continue
            k = self._updates_allowed(pid)
            if k > 0:
                ref = actor.train.remote(k)
                self.inflight[ref] = _Call("learner", pid, now, k)
                # count the samples now, so a second call cannot overshoot the bound
                spb, xpb = self.coord.batch_sizes(pid)
                self.coord.sampled[pid] += k * (spb + xpb)

    def _handle(self, ref, call: _Call) -> None:
        try:
            result = ray.get(ref)
        except (RayActorError, RayTaskError) as err:
            # A call that failed because ANOTHER actor died (a replay it wrote to or sampled
            # from) raises an error that is both a RayTaskError and an ActorDiedError; only
            # a bare actor error means the called actor itself is gone.
            if isinstance(err, RayTaskError):
                if not isinstance(err, RayActorError) and not isinstance(err.cause, RayActorError):
                    raise
                self._dependency_died(call, err)
            else:
                self._actor_died(call, err)
            return
        if call.role == "worker":
            stats: RolloutStats = result
            self.coord.record_rollout(stats)
            self.metrics.on_rollout(stats)
        elif call.role == "learner":
            pid = call.index
            spb, xpb = self.coord.batch_sizes(pid)
            # replace the reserved samples by the ones actually drawn
            self.coord.sampled[pid] += result["sampled"] - call.asked * (spb + xpb)
            self.coord.updates[pid] = result["num_updates"]
            if result["published"] >= 0:
                self.coord.record_publish(pid, result["published"])
            self.metrics.on_update(pid, result["extras"])
        elif call.role == "eval":
            self.on_eval(*result)

    def _dependency_died(self, call: _Call, err: Exception) -> None:
        who = (f"rollout worker {call.index}" if call.role == "worker" else
               f"learner {policy_name(call.index, self.n)}" if call.role == "learner" else "evaluation")
        self.log(f"{who}: call failed because an actor it used died ({type(err).__name__})")
        if call.role == "learner":
            self._undo_samples(call)
        if not self._rebuild_dead_replays() and call.started > self._replays_rebuilt_at:
            # no replay is dead now, and none was rebuilt since the call went out
            try:
                ray.get(self.store.versions.remote(), timeout=self.cfg.ray.call_timeout_s)
            except (RayActorError, GetTimeoutError) as store_err:
                raise RuntimeError("the snapshot store actor died; it holds every policy's weights "
                                   "and cannot be rebuilt mid-run: resume from the last checkpoint "
                                   "(--resume)") from store_err
            raise RuntimeError(f"{who}: a call failed on a dead actor, but the replays and the "
                               f"snapshot store are alive: {err}") from err

    def _undo_samples(self, call: _Call) -> None:
        spb, xpb = self.coord.batch_sizes(call.index)
        self.coord.sampled[call.index] -= call.asked * (spb + xpb)

    def _actor_died(self, call: _Call, err: Exception) -> None:
        if call.role == "worker":
            self.worker_restarts += 1
            self.log(f"rollout worker {call.index} died ({type(err).__name__}); Ray restarts it "
                     f"(restart {self.worker_restarts}); its matches are re-assigned on the next call")
            self._wait_restarted(call.index)
        elif call.role == "learner":
            self._undo_samples(call)
            self._rebuild_learner(call.index, reason=f"{type(err).__name__}")
        else:
            self.log(f"evaluation task failed ({err}); skipped")

    def _wait_restarted(self, w: int) -> None:
        """Block until Ray has restarted worker `w` (or say clearly that it cannot)."""
        deadline = time.monotonic() + self.cfg.ray.call_timeout_s
        while True:
            try:
                ray.get(self.workers[w].pid.remote(), timeout=max(deadline - time.monotonic(), 1.0))
                # a restarted actor re-ran its constructor with the replay handles of its
                # creation; some may have been rebuilt since
                ray.get(self.workers[w].set_replays.remote(self.replays), timeout=self.cfg.ray.call_timeout_s)
                return
            except ActorUnavailableError:  # still restarting
                if time.monotonic() > deadline:
                    break
                time.sleep(0.5)
            except (ActorDiedError, GetTimeoutError) as err:
                raise RuntimeError(f"rollout worker {w} could not be restarted (ray.worker_max_restarts = "
                                   f"{self.cfg.ray.worker_max_restarts}): {err}") from err
        raise RuntimeError(f"rollout worker {w} still restarting after {self.cfg.ray.call_timeout_s:g} s")

    def _checkpoint_reader(self):
        from pbt.checkpoint import latest_checkpoint, open_checkpoint
        from pbt.config import to_dict
        from pbt.pool_config import RESUME_MAY_CHANGE, config_defaults

        path = latest_checkpoint(self.ckpt_root)
        if path is None:
            return None
        return open_checkpoint(path, expected_config=to_dict(self.cfg), ignore=RESUME_MAY_CHANGE,
                               defaults=config_defaults())

    def _rebuild_learner(self, pid: int, reason: str) -> None:
        name = policy_name(pid, self.n)
        self.learner_rebuilds += 1
        try:
            ray.kill(self.learners[pid], no_restart=True)
        except Exception:  # noqa: BLE001 - already dead is fine
            pass
        self.learners[pid] = actor = self._new_learner(pid)
        reader = self._checkpoint_reader()
        if reader is not None:
            ray.get(actor.load_state_dict.remote(reader.load_state(f"learner_{pid}")),
                    timeout=self.cfg.ray.call_timeout_s)
            src = f"checkpoint {reader.path.name}"
        else:
            src = "scratch (no checkpoint yet)"
        self.coord.updates[pid] = ray.get(actor.num_updates.remote(), timeout=self.cfg.ray.call_timeout_s)
        held = ray.get(self.store.versions.remote(), timeout=self.cfg.ray.call_timeout_s).get(pid, -1)
        ray.get(actor.set_version_floor.remote(held + 1), timeout=self.cfg.ray.call_timeout_s)
        self.coord.record_publish(pid, ray.get(actor.publish.remote(), timeout=self.cfg.ray.call_timeout_s))
        self.log(f"learner {name} died ({reason}); rebuilt from {src} at update {self.coord.updates[pid]}")

    def _dead(self, actors: dict[int, Any]) -> list[int]:
        """Ids of the actors that do not answer a ping (all pinged at once, one timeout)."""
        refs = {a.pid.remote(): pid for pid, a in actors.items()}
        ready, pending = ray.wait(list(refs), num_returns=len(refs), timeout=self.cfg.ray.call_timeout_s)
        dead = [refs[r] for r in pending]
        for r in ready:
            try:
                ray.get(r)
            except RayActorError:
                dead.append(refs[r])
        return sorted(dead)

    def _rebuild_dead_replays(self) -> list[int]:
        """Rebuild the replay actors that are dead (from the last checkpoint); their ids."""
        dead = self._dead(self.replays)
        for pid in dead:
            self._rebuild_replay(pid)
        return dead

    def _rebuild_dead_learners(self) -> list[int]:
        """Rebuild the learners that are dead, idle ones too (a BR waiting for staleness may
        have died unseen), from the last checkpoint; their ids."""
        dead = self._dead(self.learners)
        for pid in dead:
            self._rebuild_learner(pid, reason="found dead")
        return dead

    def _rebuild_replay(self, pid: int) -> None:
        from replay.checkpoint import load_state

        self.replay_rebuilds += 1
        name = policy_name(pid, self.n)
        try:
            ray.kill(self.replays[pid], no_restart=True)
        except Exception:  # noqa: BLE001 - already dead is fine
            pass
        self.replays[pid] = actor = self._new_replay(pid)
        self._replays_rebuilt_at = time.monotonic()
        reader = self._checkpoint_reader()
        if reader is not None and reader.meta.get("replay_saved"):
            ray.get(actor.load_state_dict.remote(load_state(reader.file(f"replay_{pid}.npz"))),
                    timeout=self.cfg.ray.call_timeout_s)
            src = f"checkpoint {reader.path.name}"
        else:
            src = "empty"
        # warm up again from what the new replay holds before the learner samples
        self.coord.set_stored({pid: ray.get(actor.counts.remote(), timeout=self.cfg.ray.call_timeout_s)})
        # the learner and the workers keep running; they get the new handle
        ray.get([self.learners[pid].set_replay.remote(actor)]
                + [w.set_replays.remote(self.replays) for w in self.workers.values()],
                timeout=self.cfg.ray.call_timeout_s)
        self.log(f"replay of {name} died; rebuilt from {src}")

    def _check_timeouts(self) -> None:
        now = time.monotonic()
        limit = self.cfg.ray.call_timeout_s
        for ref, call in list(self.inflight.items()):
            if now - call.started <= limit:
                continue
            del self.inflight[ref]
            who = (f"rollout worker {call.index}" if call.role == "worker" else
                   f"learner {policy_name(call.index, self.n)}" if call.role == "learner" else "evaluation")
            self.log(f"{who}: call still running after {limit:.0f} s (ray.call_timeout_s); "
                     "treating the actor as hung and rebuilding it")
            if call.role == "worker":
                ray.kill(self.workers[call.index], no_restart=False)  # Ray restarts it
                self.worker_restarts += 1
                self._wait_restarted(call.index)
            elif call.role == "learner":
                self._undo_samples(call)
                self._rebuild_learner(call.index, reason="hung")
            else:
                ray.cancel(ref, force=True)  # a hung evaluation task: free its CPU; skipped

    # ---------------------------------------------------------------- loop
    def _drain(self) -> None:
        """Wait for every in-flight call and every worker's pending inserts (before a
        checkpoint or the end), so the coordinator's counts match the buffers."""
        self._wait_inflight()
        now = time.monotonic()
        for w, actor in self.workers.items():
            self.inflight[actor.flush.remote()] = _Call("worker", w, now)
        self._wait_inflight()

    def _wait_inflight(self) -> None:
        while self.inflight:
            ready, _ = ray.wait(list(self.inflight), num_returns=1, timeout=1.0)
            for ref in ready:
                self._handle(ref, self.inflight.pop(ref))
            self._check_timeouts()

    def checkpoint(self, final: bool = False) -> Path:
        self._drain()
        # every component's state is gathered next: a replay or an idle learner that died
        # since it was last used is rebuilt first instead of failing the checkpoint
        self._rebuild_dead_replays()
        self._rebuild_dead_learners()
        return super().checkpoint(final)

    def _start_eval(self) -> None:
        if any(c.role == "eval" for c in self.inflight.values()):
            return
        ref = _remote_eval.options(num_cpus=0).remote(self._cfg_ref, self._weights())
        self.inflight[ref] = _Call("eval", 0, time.monotonic())

    def _weights(self) -> dict[int, Any]:
        return {p: s.weights for p, s in ray.get(self.store.get.remote(),
                                                   timeout=self.cfg.ray.call_timeout_s).items()}

    def _refresh_replay_metrics(self) -> None:
        try:
            counts = ray.get([a.counts.remote() for a in self.replays.values()],
                             timeout=self.cfg.ray.call_timeout_s)
        except (RayActorError, GetTimeoutError):
            self._rebuild_dead_replays()
            return
        for pid, c in zip(self.replays, counts, strict=True):
            self.metrics.on_replay(pid, c)

    def run(self) -> dict[str, Any]:
        self.banner()
        self.log(f"ray: {len(self.workers)} rollout workers, {len(self.learners)} learners on "
                 f"{len(ray.nodes())} node(s), {ray.cluster_resources().get('CPU', 0):.0f} CPUs")
        last_replay = 0.0
        try:
            # Ray's own processes block SIGINT, so a Ctrl-C reaches only this driver: the loop
            # stops between iterations, and the checkpoint drains the calls in flight first
            with StopOnInterrupt(self.log) as stop:
                while self.budget_left() and not stop.requested:
                    self._submit()
                    ready, _ = ray.wait(list(self.inflight), num_returns=1, timeout=1.0)
                    for ref in ready:
                        self._handle(ref, self.inflight.pop(ref))
                    self._check_timeouts()
                    if self.eval_due():
                        self._start_eval()
                    if time.monotonic() - last_replay > self.cfg.logging.tb_every_s:
                        self._refresh_replay_metrics()
                        last_replay = time.monotonic()
                    self.periodic()
                    for hook in self.on_tick:
                        hook(self)
                if stop.requested:
                    stop.writing = True
                    self._drain()
                    self.checkpoint_on_interrupt(stop)
            return self.finish()
        except BaseException:
            self.shutdown()
            raise
        finally:
            self.release()

    def finish(self) -> dict[str, Any]:
        timeout = self.cfg.ray.call_timeout_s
        self._drain()
        for pid, actor in self.learners.items():
            self.coord.record_publish(pid, ray.get(actor.publish.remote(), timeout=timeout))
        self._refresh_replay_metrics()
        # the final checkpoint first (once; not again if nothing changed since the last one),
        # so a failing evaluation loses nothing
        path = self.checkpoint_if_changed(final=True)
        self.on_eval(*ray.get(_remote_eval.options(num_cpus=0).remote(self._cfg_ref, self._weights()),
                              timeout=timeout))
        self.periodic(force=True, checkpoint=False)
        by_worker: dict[int, int] = {}
        for counts in ray.get([a.episodes_by_worker.remote() for a in self.replays.values()],
                              timeout=timeout):
            for w, c in counts.items():
                by_worker[w] = by_worker.get(w, 0) + c
        partners = (ray.get(self.replays[self.br].xp_partners.remote(), timeout=timeout)
                    if self.br is not None else {})
        summary = {"env_steps": self.coord.env_steps, "updates": dict(self.coord.updates),
                   "checkpoint": str(path), "eval": dict(self.metrics.eval),
                   "episodes_by_worker": dict(self.coord.episodes_by_worker),
                   "replay_episodes_by_worker": by_worker, "br_xp_partners": partners,
                   "worker_restarts": self.worker_restarts, "learner_rebuilds": self.learner_rebuilds}
        self.shutdown()
        return summary

    def shutdown(self) -> None:
        """Stop what this runner started (actors; the Ray instance if it started one)."""
        try:
            ray.get(self.logger.close.remote(), timeout=30)
        except Exception:  # noqa: BLE001 - best effort on the way out
            pass
        for actor in [*self.workers.values(), *self.learners.values(), *self.replays.values(),
                      self.store, self.logger]:
            try:
                ray.kill(actor, no_restart=True)
            except Exception:  # noqa: BLE001
                pass
        self.workers, self.learners, self.replays = {}, {}, {}
        self.release()  # the run directory's lock
        if self._started_ray and ray.is_initialized():
            ray.shutdown()
            self._started_ray = False
