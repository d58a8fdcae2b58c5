"""Fault recovery of the Ray runtime: liveness pings, rebuilds, restart waits, timeouts.

`RayRunner` schedules calls and hands every call that fails or overruns to its `Supervisor`,
after releasing what the call reserved with the coordinator. The supervisor then decides
what died and brings it back:

- a rollout worker that died or hung is restarted by Ray (`ray.worker_max_restarts`); the
  supervisor waits for it and sends it the current replay handles;
- a learner or replay actor is rebuilt from the last checkpoint (from scratch, or empty,
  before the first one), and the coordinator is told what the new actor holds;
- a call that failed because *another* actor died (a replay it wrote to or sampled from)
  rebuilds the dead replays, not the caller;
- the snapshot store cannot be rebuilt mid-run (it holds every policy's weights): its death
  stops the run with a hint to resume from the last checkpoint.

The runner makes and installs every actor: the supervisor asks it for a replacement through
its public factories (`replace_learner`, `replace_replay`, `restart_worker`, listed in
`Supervised`), gets the handle back and brings that actor up to date. It reads the runner's
handle maps but never writes them.

Every wait has a timeout (`ray.call_timeout_s`), so a dead actor is reported by name and the
run never waits silently.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal, Mapping, Protocol

import ray
from ray.exceptions import (
    ActorDiedError,
    ActorUnavailableError,
    GetTimeoutError,
    RayActorError,
    RayTaskError,
)

from pbt.base import layout
from pbt.base.config import to_dict
from pbt.base.core import policy_name
from pbt.checkpoint import CheckpointReader, latest_checkpoint, open_checkpoint
from pbt.pool_config import RESUME_MAY_CHANGE, PoolConfig, config_defaults
from pbt.schedule import Coordinator
from replay.checkpoint import load_state

CallRole = Literal["worker", "learner", "eval"]


@dataclass
class Call:
    """A remote call in flight, as the driver tracks it."""

    role: CallRole
    """Whose call: a rollout worker's, a learner's, or an evaluation task."""
    index: int
    """The worker id (role "worker"), the policy id (role "learner"), or 0 (role "eval")."""
    started: float
    """`time.monotonic()` when it was submitted (timeouts count from here)."""
    asked: int = 0
    """Updates asked of a learner (reserved with the coordinator until settled or cancelled)."""


class Supervised(Protocol):
    """What the supervisor uses of the runner (`pbt.ray_runtime.RayRunner`): its public
    factories, and its handle maps read-only (the runner installs every actor itself)."""

    cfg: PoolConfig
    n: int
    coord: Coordinator
    ckpt_root: Path
    log: Callable[[str], None]
    store: Any

    @property
    def worker_restarts(self) -> int:
        """Rollout worker restarts over the run (all sessions)."""
        ...

    @property
    def workers(self) -> Mapping[int, Any]:
        """Rollout actor handles by worker id."""
        ...

    @property
    def learners(self) -> Mapping[int, Any]:
        """Learner actor handles by policy id."""
        ...

    @property
    def replays(self) -> Mapping[int, Any]:
        """Replay actor handles by policy id."""
        ...

    def replace_learner(self, policy_id: int) -> Any:
        """Kill the learner of `policy_id`, install a new one (update 0) and return it."""
        ...

    def replace_replay(self, policy_id: int) -> Any:
        """Kill the replay of `policy_id`, install a new empty one and return it."""
        ...

    def restart_worker(self, w: int, hung: bool = False) -> Any:
        """Count a restart of worker `w` (killing it first if `hung`); its handle."""
        ...


class Supervisor:
    """Brings dead or hung actors of one `RayRunner` back (see the module docstring).

    It asks the runner for new actors through its public factories (`replace_learner`,
    `replace_replay`, `restart_worker`), which install them and hand them back, brings them up
    to date, and reports to the coordinator through its methods (`record_update`,
    `record_publish`, `set_stored`). It never writes the runner's handle maps, and never
    touches calls in flight or their reservations, which are the runner's.
    """

    def __init__(self, runner: Supervised):
        self.r = runner
        self.learner_rebuilds = 0
        """Learner actors rebuilt in this session."""
        self.replay_rebuilds = 0
        """Replay actors rebuilt in this session."""
        self._replays_rebuilt_at = -math.inf  # when a replay actor was last rebuilt (monotonic)

    @property
    def timeout(self) -> float:
        return self.r.cfg.ray.call_timeout_s

    def who(self, call: Call) -> str:
        if call.role == "worker":
            return f"rollout worker {call.index}"
        if call.role == "learner":
            return f"learner {policy_name(call.index, self.r.n)}"
        return "evaluation"

    # ------------------------------------------------------------ failed calls
    @staticmethod
    def own_death(err: RayActorError | RayTaskError) -> bool:
        """Whether a call's error means the called actor itself died (True) or an actor it
        used died (False); any other task error is raised again.

        A call that failed because ANOTHER actor died raises an error that is both a
        RayTaskError and an ActorDiedError; only a bare actor error means the called actor
        itself is gone."""
        if isinstance(err, RayTaskError):
            if not isinstance(err, RayActorError) and not isinstance(err.cause, RayActorError):
                raise err
            return False
        return True

    def actor_died(self, call: Call, err: Exception) -> None:
        """The called actor itself is gone: restart a worker, rebuild a learner."""
        if call.role == "worker":
            self.r.restart_worker(call.index)
            self.r.log(f"rollout worker {call.index} died ({type(err).__name__}); Ray restarts it "
                       f"(restart {self.r.worker_restarts}); its matches are re-assigned on the next call")
            self.wait_restarted(call.index)
        elif call.role == "learner":
            self.rebuild_learner(call.index, reason=f"{type(err).__name__}")
        else:
            self.r.log(f"evaluation task failed ({err}); skipped")

    def dependency_died(self, call: Call, err: Exception) -> None:
        """The call failed on an actor it used: rebuild the dead replays; if none is dead (nor
        was rebuilt since the call went out), say which actor it must have been."""
        who = self.who(call)
        self.r.log(f"{who}: call failed because an actor it used died ({type(err).__name__})")
        if not self.rebuild_dead_replays() and call.started > self._replays_rebuilt_at:
            try:
                ray.get(self.r.store.versions.remote(), timeout=self.timeout)
            except (RayActorError, GetTimeoutError) as store_err:
                raise RuntimeError("the snapshot store actor died; it holds every policy's weights "
                                   "and cannot be rebuilt mid-run: resume from the last checkpoint "
                                   "(--resume)") from store_err
            raise RuntimeError(f"{who}: a call failed on a dead actor, but the replays and the "
                               f"snapshot store are alive: {err}") from err

    # --------------------------------------------------------------- timeouts
    def overdue(self, inflight: dict[Any, Call], now: float | None = None) -> list[tuple[Any, Call]]:
        """The calls in flight for longer than `ray.call_timeout_s` (left in `inflight`)."""
        now = time.monotonic() if now is None else now
        return [(ref, call) for ref, call in inflight.items() if now - call.started > self.timeout]

    def recover_hung(self, ref: Any, call: Call) -> None:
        """An overdue call, already dropped by the runner: treat its actor as hung."""
        self.r.log(f"{self.who(call)}: call still running after {self.timeout:.0f} s "
                   "(ray.call_timeout_s); treating the actor as hung and rebuilding it")
        if call.role == "worker":
            self.r.restart_worker(call.index, hung=True)  # killed; Ray restarts it
            self.wait_restarted(call.index)
        elif call.role == "learner":
            self.rebuild_learner(call.index, reason="hung")
        else:
            ray.cancel(ref, force=True)  # a hung evaluation task: free its CPU; skipped

    # --------------------------------------------------------------- liveness
    def wait_restarted(self, w: int) -> None:
        """Block until Ray has restarted worker `w` (or say clearly that it cannot)."""
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                ray.get(self.r.workers[w].process_id.remote(),
                        timeout=max(deadline - time.monotonic(), 1.0))
                # a restarted actor re-ran its constructor with the replay handles of its
                # creation; some may have been rebuilt since
                ray.get(self.r.workers[w].set_replays.remote(self.r.replays), timeout=self.timeout)
                return
            except ActorUnavailableError:  # still restarting
                if time.monotonic() > deadline:
                    break
                time.sleep(0.5)
            except (ActorDiedError, GetTimeoutError) as err:
                raise RuntimeError(f"rollout worker {w} could not be restarted (ray.worker_max_restarts = "
                                   f"{self.r.cfg.ray.worker_max_restarts}): {err}") from err
        raise RuntimeError(f"rollout worker {w} still restarting after {self.timeout:g} s")

    def dead(self, actors: Mapping[int, Any]) -> list[int]:
        """Ids of the actors that do not answer a ping (all pinged at once, one timeout)."""
        refs = {a.process_id.remote(): key for key, a in actors.items()}
        ready, pending = ray.wait(list(refs), num_returns=len(refs), timeout=self.timeout)
        dead = [refs[r] for r in pending]
        for r in ready:
            try:
                ray.get(r)
            except RayActorError:
                dead.append(refs[r])
        return sorted(dead)

    # --------------------------------------------------------------- rebuilds
    def _checkpoint_reader(self) -> CheckpointReader | None:
        path = latest_checkpoint(self.r.ckpt_root)
        if path is None:
            return None
        return open_checkpoint(path, expected_config=to_dict(self.r.cfg), ignore=RESUME_MAY_CHANGE,
                               defaults=config_defaults())

    def rebuild_learner(self, policy_id: int, reason: str) -> None:
        """A new learner actor for `policy_id`, from the last checkpoint (or from scratch)."""
        r, timeout = self.r, self.timeout
        name = policy_name(policy_id, r.n)
        self.learner_rebuilds += 1
        actor = r.replace_learner(policy_id)  # the old one killed, the new one installed
        reader = self._checkpoint_reader()
        if reader is not None:
            ray.get(actor.load_state_dict.remote(reader.load_state(layout.learner_state(policy_id))),
                    timeout=timeout)
            src = f"checkpoint {reader.path.name}"
        else:
            src = "scratch (no checkpoint yet)"
        num_updates = ray.get(actor.num_updates.remote(), timeout=timeout)
        r.coord.record_update(policy_id, num_updates, 0)  # back to the checkpoint's count
        held = ray.get(r.store.versions.remote(), timeout=timeout).get(policy_id, -1)
        ray.get(actor.set_version_floor.remote(held + 1), timeout=timeout)
        r.coord.record_publish(policy_id, ray.get(actor.publish.remote(), timeout=timeout))
        r.log(f"learner {name} died ({reason}); rebuilt from {src} at update {num_updates}")

    def rebuild_dead_learners(self) -> list[int]:
        """Rebuild the learners that are dead, idle ones too (a BR waiting for staleness may
        have died unseen), from the last checkpoint; their policy ids."""
        dead = self.dead(self.r.learners)
        for policy_id in dead:
            self.rebuild_learner(policy_id, reason="found dead")
        return dead

    def rebuild_replay(self, policy_id: int) -> None:
        """A new replay actor for `policy_id`, from the last checkpoint's replay (or empty)."""
        r, timeout = self.r, self.timeout
        self.replay_rebuilds += 1
        name = policy_name(policy_id, r.n)
        actor = r.replace_replay(policy_id)  # the old one killed, the new one installed
        self._replays_rebuilt_at = time.monotonic()
        reader = self._checkpoint_reader()
        if reader is not None and reader.meta.get("replay_saved"):
            ray.get(actor.load_state_dict.remote(load_state(reader.file(layout.replay_file(policy_id)))),
                    timeout=timeout)
            src = f"checkpoint {reader.path.name}"
        else:
            src = "empty"
        # warm up again from what the new replay holds before the learner samples
        r.coord.set_stored({policy_id: ray.get(actor.counts.remote(), timeout=timeout)})
        # the learner and the workers keep running; they get the new handle
        ray.get([r.learners[policy_id].set_replay.remote(actor)]
                + [w.set_replays.remote(r.replays) for w in r.workers.values()], timeout=timeout)
        r.log(f"replay of {name} died; rebuilt from {src}")

    def rebuild_dead_replays(self) -> list[int]:
        """Rebuild the replay actors that are dead (from the last checkpoint); their policy ids."""
        dead = self.dead(self.r.replays)
        for policy_id in dead:
            self.rebuild_replay(policy_id)
        return dead
