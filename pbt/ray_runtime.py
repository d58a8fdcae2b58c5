"""The Ray runtime: thin actors around the Ray-free objects, and an asynchronous driver.

Placement (one process each)::

    SnapshotStoreActor   versioned weights; long-lived, so snapshots outlive their learners
    ReplayActor x P      a policy's SP and XP buffers (P = n members + BR)
    LearnerActor x P     one learner per policy; samples only from its own ReplayActor
    RolloutActor x W     a batched env + every policy's network; pushes episodes to replays
    LoggerActor          the run's single TensorBoard writer

The actors are thin: `LearnerActor` wraps the same `pbt.trainer.PolicyTrainer` the serial
runtime uses (with proxies that forward its `Replay` and `Store` calls to the actors), and
`RolloutActor` the same `RolloutWorker`, routing its episodes with `pbt.base.core.route`.

The driver (`RayRunner`, in the process that runs `launch/hanabi_pool.py`) places the actors
and schedules their calls: on every loop iteration it tells the `Coordinator` what is in
flight and starts what `Coordinator.decide` allows (rollout calls per worker, one call of k
updates per learner, `reserve`d as it goes out, then `settle`d or `cancel`led), handling
results as they arrive (`ray.wait`). It decides nothing about flow itself: the in-flight
caps, the bounds and the warm-up are the coordinator's. Every call has a timeout; a dead or hung
actor is reported by name and rebuilt by `pbt.supervisor.Supervisor` (workers by Ray itself,
up to `ray.worker_max_restarts`; learners and replays from the last checkpoint), so the run
never waits silently on a dead actor.

Ids: a *policy id* (0..n-1 members, n the BR) names a learner, a replay and a policy; a
*process id* (`process_id()` of an actor, the OS process id) names the process an actor runs in.

The actors and the evaluation task are in `pbt.ray_actors`; this module is the driver.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterable

import ray
from ray.exceptions import GetTimeoutError, RayActorError, RayTaskError

from pbt.base import layout
from pbt.base.config import first_line
from pbt.base.core import RolloutStats, policy_name
from pbt.placement import FIX, Demand, PlacementError
from pbt.pool_config import PoolConfig

# the actors and the evaluation task (named here too: the driver and the tests use them so)
from pbt.ray_actors import (
    LearnerActor,
    LoggerActor,
    ReplayActor,
    RolloutActor,
    SnapshotStoreActor,
    _remote_eval,
)
from pbt.runner import RunnerBase, RunSummary, StopOnInterrupt
from pbt.supervisor import Call, Supervisor
from pbt.trainer import TrainResult


def _actor_class(cls: type) -> Any:
    """`cls` as Ray made it (`.remote`, `.options`): mypy skips ray (mypy.ini), so it sees
    the class a @ray.remote decorator returns as the plain class."""
    return cls


def _kill(actor: Any) -> None:
    """Stop `actor` for good; one already dead is fine."""
    try:
        ray.kill(actor, no_restart=True)
    except Exception:  # noqa: BLE001 - already dead is fine
        pass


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


# ------------------------------------------------------------------ driver


class RayRunner(RunnerBase):
    """Asynchronous driver over Ray actors: placement, scheduling and the main loop (see the
    module docstring); fault recovery is its `supervisor`'s."""

    def __init__(self, cfg: PoolConfig, logdir: str | Path, resume: str | Path | None = None,
                 log: Callable[[str], None] | None = None, address: str | None = None):
        super().__init__(cfg, logdir, resume, log)
        self._started_ray = False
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
                    first = first_line(err)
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
                try:
                    with _loopback_only():
                        ray.init(address="local", _node_ip_address="127.0.0.1", **kwargs)
                except Exception as err:  # noqa: BLE001 - a start timeout, a port in use, ...
                    self.abandon()  # nothing of this run is left behind: run it again as is
                    first = first_line(err)
                    raise PlacementError(f"local Ray did not start ({type(err).__name__}: "
                                         f"{first[:200]})") from None
            self._started_ray = True
        self._check_fits()
        self._cfg_ref = ray.put(cfg)  # shared by the evaluation tasks
        self.store = _actor_class(SnapshotStoreActor).remote()
        self.logger = _actor_class(LoggerActor).remote(str(layout.RunLayout(self.logdir).tb))
        self.replays = {p: self.new_replay(p) for p in self.policy_ids}
        self.learners = {p: self.new_learner(p) for p in self.policy_ids}
        self.workers = {w: self.new_worker(w) for w in range(cfg.rollout.num_workers)}
        self.supervisor = Supervisor(self)
        self._wait_placed()
        ray.get([lrn.publish.remote() for lrn in self.learners.values()], timeout=cfg.ray.call_timeout_s)
        self.inflight: dict[Any, Call] = {}
        if self.resume_from is not None:
            self.restore(self.resume_from)
        for p, v in ray.get(self.store.versions.remote(), timeout=cfg.ray.call_timeout_s).items():
            self.coord.record_publish(p, v)
        self.matches = self.coord.matches()
        # called once per loop iteration with the runner (tests inject faults through this)
        self.on_tick: list[Callable[[RayRunner], None]] = []

    @property
    def learner_rebuilds(self) -> int:
        """Learner actors rebuilt in this session."""
        return self.supervisor.learner_rebuilds

    @property
    def replay_rebuilds(self) -> int:
        """Replay actors rebuilt in this session."""
        return self.supervisor.replay_rebuilds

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
        refs = {a.process_id.remote(): name for name, a in actors.items()}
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
    # Every actor of the run is made by these factories, at the start and when the supervisor
    # rebuilds one; the handle maps (`workers`, `learners`, `replays`) are written only here
    # and in __init__ / shutdown. The supervisor asks for a replacement (`replace_learner`,
    # `replace_replay`, `restart_worker`), gets the handle back and brings that actor up to
    # date (state from the checkpoint, the coordinator's counts, the replay handles).
    def new_replay(self, policy_id: int) -> Any:
        """A new, empty replay actor for `policy_id` (not installed: see `replace_replay`)."""
        return _actor_class(ReplayActor).remote(self.cfg, policy_id)

    def new_learner(self, policy_id: int) -> Any:
        """A new learner actor for `policy_id` at update 0, sampling from the installed replay
        of `policy_id` (not installed: see `replace_learner`)."""
        return _actor_class(LearnerActor).options(**Demand.of(self.cfg).learner_resources()).remote(
            self.cfg, policy_id, self.dims, self.replays[policy_id], self.store)

    def new_worker(self, w: int) -> Any:
        """A new rollout worker actor `w`, writing to the installed replays (Ray restarts it
        in place when it dies: `restart_worker`)."""
        r = self.cfg.ray
        opts: dict[str, Any] = {**Demand.of(self.cfg).worker_resources(),
                                "max_restarts": r.worker_max_restarts, "max_task_retries": 0}
        if r.spread_workers:
            opts["scheduling_strategy"] = "SPREAD"
        # the config goes by value (small, inlined in the creation task): Ray re-runs the
        # constructor on restart, and an argument held only in the object store could be gone
        return _actor_class(RolloutActor).options(**opts).remote(self.cfg, w, self.replays, self.store, self.resumes)

    def replace_learner(self, policy_id: int) -> Any:
        """Kill the learner actor of `policy_id` (if it still runs), install a new one from
        `new_learner` in its place, and return it; loading its state is the caller's."""
        _kill(self.learners[policy_id])
        self.learners[policy_id] = actor = self.new_learner(policy_id)
        return actor

    def replace_replay(self, policy_id: int) -> Any:
        """Kill the replay actor of `policy_id` (if it still runs), install a new empty one from
        `new_replay` in its place, and return it. Its learner and the workers still hold the
        old handle: loading the new one and handing it to them are the caller's."""
        _kill(self.replays[policy_id])
        self.replays[policy_id] = actor = self.new_replay(policy_id)
        return actor

    def restart_worker(self, w: int, hung: bool = False) -> Any:
        """Count a restart of rollout worker `w` and return its handle, which Ray keeps across
        restarts (it re-runs the constructor, up to `ray.worker_max_restarts` times). A dead
        worker is restarted by Ray already; a `hung` one is killed here so that Ray restarts it.
        Waiting for it and sending it the current replay handles are the caller's."""
        actor = self.workers[w]
        if hung:
            ray.kill(actor, no_restart=False)
        self.worker_restarts += 1
        return actor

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
    def _calls(self, role: str, ids: Iterable[int]) -> dict[int, int]:
        """Calls in flight of each actor of `role` ("worker", "learner"), by its id."""
        busy = dict.fromkeys(ids, 0)
        for c in self.inflight.values():
            if c.role == role and c.index in busy:
                busy[c.index] += 1
        return busy

    def _submit(self) -> None:
        """Start what the coordinator says may run now (`Coordinator.decide`)."""
        now = time.monotonic()
        decision = self.coord.decide(self._calls("worker", self.workers),
                                     self._calls("learner", self.learners))
        for w, n in decision.rollouts.items():
            for _ in range(n):
                ref = self.workers[w].run.remote(self.cfg.rollout.steps_per_call, self.matches)
                self.inflight[ref] = Call("worker", w, now)
        for p, k in decision.updates.items():
            if k > 0:
                ref = self.learners[p].train.remote(k)
                self.inflight[ref] = Call("learner", p, now, k)
                self.coord.reserve(p, k)  # its samples count now: a second call cannot overshoot

    def _lost(self, call: Call) -> None:
        """A call that will not return a result: release what it reserved."""
        if call.role == "learner":
            self.coord.cancel(call.index, call.asked)

    def _handle(self, ref, call: Call) -> None:
        try:
            result = ray.get(ref)
        except (RayActorError, RayTaskError) as err:
            own = self.supervisor.own_death(err)  # re-raises an error that is no actor's death
            self._lost(call)
            if own:
                self.supervisor.actor_died(call, err)
            else:
                self.supervisor.dependency_died(call, err)
            return
        if call.role == "worker":
            stats: RolloutStats = result
            self.coord.record_rollout(stats)
            self.metrics.on_rollout(stats)
        elif call.role == "learner":
            trained: TrainResult = result
            self.coord.settle(call.index, call.asked, trained.num_updates, trained.sampled)
            self.record_trained(call.index, trained)
        elif call.role == "eval":
            self.on_eval(*result)

    def _check_timeouts(self) -> None:
        for ref, call in self.supervisor.overdue(self.inflight):
            del self.inflight[ref]
            self._lost(call)
            self.supervisor.recover_hung(ref, call)

    # ---------------------------------------------------------------- loop
    def _drain(self) -> None:
        """Wait for every in-flight call and every worker's pending inserts (before a
        checkpoint or the end), so the coordinator's counts match the buffers."""
        self._wait_inflight()
        now = time.monotonic()
        for w, actor in self.workers.items():
            self.inflight[actor.flush.remote()] = Call("worker", w, now)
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
        self.supervisor.rebuild_dead_replays()
        self.supervisor.rebuild_dead_learners()
        return super().checkpoint(final)

    def _start_eval(self) -> None:
        if any(c.role == "eval" for c in self.inflight.values()):
            return
        self.inflight[self._eval_task()] = Call("eval", 0, time.monotonic())

    def _eval_task(self):
        """Start the evaluation of the latest snapshots (one task, no CPU reserved: it runs
        while the workers wait for the learners)."""
        return _remote_eval.options(num_cpus=0, num_gpus=self.demand.eval_gpus).remote(
            self._cfg_ref, self._weights())

    def evaluation(self) -> tuple[dict[str, float], dict[str, bytes]]:
        return ray.get(self._eval_task(), timeout=self.cfg.ray.call_timeout_s)

    def _weights(self) -> dict[int, Any]:
        return {p: s.weights for p, s in ray.get(self.store.get.remote(),
                                                   timeout=self.cfg.ray.call_timeout_s).items()}

    def _refresh_replay_metrics(self) -> None:
        try:
            counts = ray.get([a.counts.remote() for a in self.replays.values()],
                             timeout=self.cfg.ray.call_timeout_s)
        except (RayActorError, GetTimeoutError):
            self.supervisor.rebuild_dead_replays()
            return
        for p, c in zip(self.replays, counts, strict=True):
            self.metrics.on_replay(p, c)

    def run(self) -> RunSummary:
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

    def finish(self) -> RunSummary:
        self._drain()  # every call in flight settled before the end (`RunnerBase.finish`)
        summary = super().finish()
        self.shutdown()
        return summary

    def finish_learners(self) -> dict[int, TrainResult]:
        results = ray.get([a.finish.remote() for a in self.learners.values()],
                          timeout=self.cfg.ray.call_timeout_s)
        self._refresh_replay_metrics()
        return dict(zip(self.learners, results, strict=True))

    def summary(self, checkpoint: Path) -> RunSummary:
        timeout = self.cfg.ray.call_timeout_s
        by_worker: dict[int, int] = {}
        for counts in ray.get([a.episodes_by_worker.remote() for a in self.replays.values()],
                              timeout=timeout):
            for w, c in counts.items():
                by_worker[w] = by_worker.get(w, 0) + c
        partners = (ray.get(self.replays[self.br].xp_partners.remote(), timeout=timeout)
                    if self.br is not None else {})
        return RunSummary(
            env_steps=self.coord.env_steps, updates=dict(self.coord.updates), checkpoint=checkpoint,
            eval=dict(self.metrics.eval), episodes_by_worker=dict(self.coord.episodes_by_worker),
            replay_episodes_by_worker=by_worker, br_xp_partners=partners,
            worker_restarts=self.worker_restarts, learner_rebuilds=self.learner_rebuilds,
            replay_rebuilds=self.replay_rebuilds)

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
