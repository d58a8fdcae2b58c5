"""Drivers of a run: what both runtimes share, and the serial runtime.

`RunnerBase` owns the run directory, the coordinator, the metrics, the
progress line, TensorBoard, evaluation scheduling and checkpoints; it talks
to components only through a handful of hooks (get/set state of learners,
buffers and the snapshot store). `SerialRunner` implements the hooks with
the objects in this process; `pbt.ray_runtime.RayRunner` with Ray actors.
Both train through `pbt.trainer.PolicyTrainer`, route episodes with
`pbt.base.core.route`, leave every flow-control decision to the `Coordinator`,
and end with a `RunSummary`.

The run directory's layout (config.yaml, tb/, checkpoints/, .lock and the names inside a
checkpoint) is named once, in `pbt.base.layout`.

Checkpoints: every `checkpoint.every_s` while the budget lasts, once at the end (before
the final evaluation; not again when nothing changed since the last one), and on Ctrl-C,
SIGTERM or SIGHUP between two loop iterations (see `StopOnInterrupt`), and before stopping
when TensorBoard cannot be written (`stop_on_log_failure`).
"""

from __future__ import annotations

import abc
import contextlib
import secrets
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch
import yaml

from pbt.base import layout
from pbt.base.config import first_line, to_dict
from pbt.base.core import Actor, Learner, policy_name, route
from pbt.builder import (
    EnvDims,
    PolicyBuffers,
    env_dims,
    make_buffers,
    make_learner,
    make_worker,
)
from pbt.checkpoint import (
    CheckpointError,
    CheckpointReader,
    CheckpointWriter,
    RunDirLock,
    open_checkpoint,
    resume_checkpoint,
    resume_hint,
)
from pbt.evaluation import evaluation_report
from pbt.metrics import RunMetrics
from pbt.pool_config import RESUME_MAY_CHANGE, PoolConfig, config_defaults
from pbt.preflight import check_resume_state, check_run_dir
from pbt.schedule import Coordinator
from pbt.snapshots import SnapshotStore
from pbt.tb_logger import TBLogger, TBWriteError
from pbt.trainer import PolicyTrainer, TrainResult
from replay.checkpoint import load_state, save_state


def play_evaluation(cfg: PoolConfig, weights: dict[int, Any], device: str
                    ) -> tuple[dict[str, float], dict[str, bytes]]:
    """The run's evaluation (periodic and final) of the policies' `weights` on `device`, the one
    call both runtimes make (the serial runner in its process, the Ray runner in a task): its
    TensorBoard scalars and figures (`pbt.evaluation.evaluation_report`)."""
    pop = cfg.population
    return evaluation_report(cfg.game_config, cfg.network, weights, pop.n_members, pop.br,
                             cfg.eval.games, cfg.eval.seed, cfg.eval.figures, device=device)


def _print(message: str) -> None:
    print(message, flush=True)  # progress must show up promptly even when stdout is a file


@dataclass
class RunSummary:
    """What `run()` returns at the end of a session (both runtimes). Counters cover the whole
    run, earlier sessions of a resumed run included, unless said otherwise."""

    env_steps: int
    """Moves made in training games, summed over all workers."""
    updates: dict[int, int]
    """Update count of each policy's learner, by policy id."""
    checkpoint: Path
    """The final checkpoint (written at the end, or the last one when nothing changed since)."""
    eval: dict[str, float]
    """The final evaluation's scalars (`eval/sp/<p>`, `eval/xp/<member>`, ...)."""
    episodes_by_worker: dict[int, int]
    """Finished games per rollout worker id, as the coordinator counted them."""
    replay_episodes_by_worker: dict[int, int] = field(default_factory=dict)
    """Episodes the replay buffers received per worker id, as the buffers counted them (an XP
    game counts once in each of its two buffers)."""
    br_xp_partners: dict[int, int] = field(default_factory=dict)
    """Games in the BR's XP buffer per member id ({} without a BR)."""
    worker_restarts: int = 0
    """Rollout workers restarted after dying or hanging (Ray runtime)."""
    learner_rebuilds: int = 0
    """Learner actors rebuilt from a checkpoint in this session (Ray runtime)."""
    replay_rebuilds: int = 0
    """Replay actors rebuilt from a checkpoint in this session (Ray runtime)."""


def _saver(state: dict[str, Any]) -> Callable[[Path], None]:
    """Writes `state` as a replay file at the path it is given (a checkpoint stage's)."""
    return lambda path: save_state(path, state)


# What stops a run the way Ctrl-C does: `timeout`, `kill`, SLURM and Kubernetes send SIGTERM,
# a closed terminal SIGHUP; each would otherwise end the process at once, without a checkpoint.
STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP")
                     if hasattr(signal, name))


class Interrupted(KeyboardInterrupt):
    """A run stopped by a stop signal (`STOP_SIGNALS`); `signum` says which one (the CLI exits
    with 128 + signum, as a shell reports a process that signal ended)."""

    def __init__(self, signum: int = signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopOnInterrupt:
    """Ctrl-C (SIGINT), SIGTERM or SIGHUP while a run loop runs, so that a checkpoint can be
    written.

    The first such signal only sets `requested` (and `signum`): the loop stops at the end
    of its iteration, where the runner is consistent, and writes a checkpoint. A second one
    before that write stops at once (`Interrupted`, no checkpoint). While `writing`, one
    more is answered with a line and the write goes on; the next aborts it (the staged
    checkpoint is dropped, the previous one is untouched). Outside the main thread (where
    no signal arrives) it installs nothing. The handlers it replaced (Ray's SIGTERM handler
    among them) are put back on leaving.
    """

    def __init__(self, log: Callable[[str], None]):
        self.log = log
        self.requested = False
        self.writing = False
        self.signum: int = signal.SIGINT
        self._warned_writing = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> StopOnInterrupt:
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, previous in self._previous.items():
            if previous is None:  # installed from outside Python: the nearest Python default
                previous = signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL
            signal.signal(sig, previous)
        self._previous = {}

    def _on_signal(self, signum: int, frame: Any) -> None:
        why = "" if signum == signal.SIGINT else f" ({signal.Signals(signum).name} received)"
        if self.writing:
            if self._warned_writing:
                raise Interrupted(signum)
            self._warned_writing = True
            self.log(f"interrupt: a checkpoint is being written{why}; Ctrl-C once more aborts "
                     "it (the previous checkpoint stays intact)")
            return
        if self.requested:
            raise Interrupted(signum)
        self.requested = True
        self.signum = signum
        self.log(f"interrupt: stopping after the current step to write a checkpoint{why} "
                 "(Ctrl-C again to stop at once, without one)")


class RunnerBase(abc.ABC):
    """Shared driver logic; subclasses implement the loop and the component hooks."""

    def __init__(self, cfg: PoolConfig, logdir: str | Path, resume: str | Path | None = None,
                 log: Callable[[str], None] | None = None):
        self.cfg = cfg
        self.log = log or _print
        self.logdir = Path(logdir)
        self.layout = layout.RunLayout(self.logdir)
        self.resume_from = Path(resume) if resume is not None else None
        self.elapsed_before = 0.0  # wall seconds of earlier sessions of this run (resume)
        self.cpu_before = 0.0  # CPU seconds of this process in earlier sessions (resume)
        self.resumes = 0  # sessions before this one (0: a fresh run); seeds the rollout workers
        if self.resume_from is None:
            # every path the run writes is usable, and no other run lives here (its
            # checkpoints, config.yaml and events would be overwritten or mixed with ours)
            check_run_dir(self.logdir, "logdir")
        # One run at a time in a run directory: the lock comes before anything there is read
        # (another run may be writing checkpoints) or written; a directory that is not there
        # yet is locked right after it is made. It is held until run() ends (or release()).
        self._lock: RunDirLock | None = RunDirLock(self.logdir) if self.logdir.is_dir() else None
        try:
            # A resume is checked (checkpoint complete, files intact, config compatible) before
            # anything is written, so a rejected resume leaves the run directory as it was.
            self._resume_reader: CheckpointReader | None = None
            self._resume_states: dict[str, Any] = {}
            if self.resume_from is not None:
                self._resume_reader = self._open_resume(self.resume_from)
                self.resumes = int(self._resume_reader.meta.get("resumes", 0)) + 1
            self.logdir.mkdir(parents=True, exist_ok=True)
            if self._lock is None:
                self._lock = RunDirLock(self.logdir)
            if self.resume_from is None:
                self._write_config()  # a resume writes it once restore() has succeeded
            self.ckpt_root = self.layout.checkpoints
            # a resumed run keeps its run id, so it prunes its own older checkpoints only
            run_id = (self._resume_reader.manifest.get("run") if self._resume_reader is not None
                      else secrets.token_hex(8))
            self.ckpt_writer = CheckpointWriter(self.ckpt_root, keep=cfg.checkpoint.keep, log=self.log,
                                                run_id=run_id)
        except BaseException:
            self.release()
            raise
        self.dims: EnvDims = env_dims(cfg)
        self.policy_ids = cfg.population.policy_ids
        self.br = cfg.population.br
        self.n = cfg.population.n_members
        self.coord = Coordinator(cfg.population, cfg.flow, cfg.learner.batch_size, cfg.xp_batch_size)
        self.metrics = RunMetrics(self.n, self.policy_ids, self.br)
        self.worker_restarts = 0
        self.last_checkpoint: Path | None = None
        # the counters of the last checkpoint written or restored, and whether it was final
        self._ckpt_key: tuple | None = None
        self._ckpt_final = False
        self._t_start = time.monotonic()
        self._cpu_start = time.process_time()
        self._steps_at_start = 0
        self._last_progress = self._last_tb = self._last_ckpt = time.monotonic()
        self._next_eval = cfg.eval.every_env_steps or None
        self.metrics.start_session(self.coord, self._t_start)

    def _write_config(self) -> None:
        self.layout.config.write_text(yaml.safe_dump(to_dict(self.cfg), sort_keys=False))

    def _open_resume(self, where: str | Path) -> CheckpointReader:
        """The checkpoint `where` names, verified against this run's config (writes nothing).

        Its newest checkpoint or none: a damaged one (manifest, files, sha256, or a state
        file torch will not load safely) is refused, naming the intact older one instead.
        """
        path = resume_checkpoint(where, hashes=True)
        reader = open_checkpoint(path, expected_config=to_dict(self.cfg), ignore=RESUME_MAY_CHANGE,
                                 defaults=config_defaults(), verify_files=False)
        try:  # every state loads now, so restore() cannot fail half way on a bad file
            self._resume_states = {name: reader.load_state(name) for name in reader.names
                                   if reader.manifest["files"][name]["kind"] == "state"}
            # counters, coordinator state and replay sizes fit this config and this machine
            check_resume_state(reader, self.cfg, self._resume_states)
        except CheckpointError as err:
            raise CheckpointError(f"{err}{resume_hint(path)}") from None
        return reader

    def abandon(self) -> None:
        """A run that could not start (local Ray did not come up): undo what starting a fresh
        run wrote (config.yaml, the empty checkpoints/, the run directory when it is left
        empty) and let go of the lock, so the same command can simply be run again."""
        if self.resume_from is None and self.last_checkpoint is None:
            self.layout.config.unlink(missing_ok=True)
            for empty in (self.layout.checkpoints, self.layout.tb):
                with contextlib.suppress(OSError):
                    empty.rmdir()
        self.release()
        with contextlib.suppress(OSError):
            self.logdir.rmdir()  # only when nothing else is there

    def release(self) -> None:
        """Let go of the run directory (its lock); run() does it when it ends."""
        lock, self._lock = getattr(self, "_lock", None), None
        if lock is not None:
            lock.release()

    # ------------------------------------------------------------------ hooks
    @abc.abstractmethod
    def learner_states(self) -> dict[int, dict[str, Any]]: ...

    @abc.abstractmethod
    def buffer_states(self) -> dict[int, dict[str, Any]]: ...

    @abc.abstractmethod
    def buffer_counts(self) -> dict[int, dict[str, int]]:
        """`PolicyBuffers.counts()` of every policy."""

    @abc.abstractmethod
    def store_state(self) -> dict[str, Any]: ...

    @abc.abstractmethod
    def load_components(self, learners: dict[int, dict[str, Any]], buffers: dict[int, dict[str, Any]] | None,
                        store: dict[str, Any]) -> None: ...

    @abc.abstractmethod
    def log_scalars(self, step: int, scalars: dict[str, float]) -> None: ...

    @abc.abstractmethod
    def run(self) -> RunSummary: ...

    # -------------------------------------------------------------- checkpoint
    def checkpoint(self, final: bool = False) -> Path:
        tag = f"{self.coord.env_steps:012d}"
        t0 = time.monotonic()
        with self.ckpt_writer.begin(tag) as stage:
            stage.save_state(layout.COORDINATOR_STATE, self.coord.state_dict())
            for p, state in self.learner_states().items():
                stage.save_state(layout.learner_state(p), state)
            stage.save_state(layout.STORE_STATE, self.store_state())
            if self.cfg.checkpoint.save_replay:
                for p, state in self.buffer_states().items():
                    stage.save_file(layout.replay_file(p), _saver(state))
            meta = {
                "env_steps": self.coord.env_steps, "episodes": self.coord.episodes,
                "updates": {str(k): v for k, v in self.coord.updates.items()},
                "elapsed_s": self.elapsed(), "cpu_s": self.cpu_elapsed(), "resumes": self.resumes,
                "worker_restarts": self.worker_restarts, "final": final,
                "replay_saved": self.cfg.checkpoint.save_replay,
                "torch_version": torch.__version__,
            }
            path = stage.commit(config=to_dict(self.cfg), meta=meta)
        self.last_checkpoint = path
        self._ckpt_key, self._ckpt_final = self._state_key(), final
        self._last_ckpt = time.monotonic()
        self.log(f"checkpoint {path} ({time.monotonic() - t0:.1f}s)")
        return path

    def _state_key(self) -> tuple:
        """What a checkpoint of now would record that can change: the coordinator's counters
        (env steps, episodes, updates, published versions; every learner update and insert
        moves one of them)."""
        c = self.coord
        return (c.env_steps, c.episodes, tuple(sorted(c.updates.items())),
                tuple(sorted(c.published.items())))

    def checkpoint_if_changed(self, final: bool = False) -> Path:
        """A checkpoint, unless the last one written or restored holds this very state (and
        is final when `final` is asked): then that one, and nothing is written."""
        if (self.last_checkpoint is not None and self._ckpt_key == self._state_key()
                and (self._ckpt_final or not final)):
            self.log(f"checkpoint {self.last_checkpoint} is up to date (nothing changed since)")
            return self.last_checkpoint
        return self.checkpoint(final)

    def record_trained(self, policy_id: int, result: TrainResult) -> None:
        """What both runtimes do with a learner's `TrainResult` once its updates are counted:
        its publish to the coordinator, its scalars to the metrics, its events (the repairing
        guard's restores) to the log."""
        if result.published is not None:
            self.coord.record_publish(policy_id, result.published)
        self.metrics.on_update(policy_id, result.extras)
        for event in result.events:
            self.log(f"{policy_name(policy_id, self.n)}: {event}")

    def checkpoint_on_interrupt(self, stop: StopOnInterrupt) -> None:
        """The loop stopped on a stop signal, between iterations: write a checkpoint (a
        further signal is handled by `stop`), then raise `Interrupted` for the caller."""
        stop.writing = True
        self.checkpoint_if_changed()
        raise Interrupted(stop.signum)

    def stop_on_log_failure(self, err: TBWriteError) -> None:
        """TensorBoard could not be written (a full disk, most likely): try a checkpoint of
        now, then stop with one line saying what there is to resume from (a failed checkpoint
        says so itself, naming the previous one)."""
        try:
            path = self.checkpoint_if_changed()
        except CheckpointError as ckpt_err:
            raise TBWriteError(f"{err}; {ckpt_err}") from None
        raise TBWriteError(f"{err}; checkpoint {path} is complete: make room, then continue with "
                           f"--resume {self.logdir}") from None

    def restore(self, where: str | Path) -> None:
        reader = self._resume_reader
        if reader is None or Path(where) != self.resume_from:
            reader = self._open_resume(where)
        self._resume_reader = None  # verified once, used once
        path = reader.path
        states, self._resume_states = self._resume_states, {}  # loaded by _open_resume

        def state(name: str) -> Any:
            return states[name] if name in states else reader.load_state(name)

        learners = {p: state(layout.learner_state(p)) for p in self.policy_ids}
        buffers = None
        try:  # a state that passed its sha256 but does not fit this run's components: one line
            if reader.meta.get("replay_saved"):
                buffers = {p: load_state(reader.file(layout.replay_file(p))) for p in self.policy_ids}
            store = state(layout.STORE_STATE)
            self.coord.load_state_dict(state(layout.COORDINATOR_STATE))
            self.load_components(learners, buffers, store)
        except (KeyError, TypeError, ValueError, IndexError, RuntimeError) as err:
            raise CheckpointError(f"checkpoint {path}: its states do not fit this run's components "
                                  f"({type(err).__name__}: {first_line(err)}); the checkpoint is corrupted "
                                  f"or was tampered with{resume_hint(path)}") from None
        # warm-up restarts from what the buffers hold (nothing when the replay was not saved)
        self.coord.set_stored(self.buffer_counts())
        self.elapsed_before = float(reader.meta.get("elapsed_s", 0.0))
        self.cpu_before = float(reader.meta.get("cpu_s", 0.0))
        self.resumes = int(reader.meta.get("resumes", 0)) + 1
        self.worker_restarts = int(reader.meta.get("worker_restarts", 0))
        self._steps_at_start = self.coord.env_steps
        # evaluations continue on the schedule of the restored counters: the next multiple of
        # eval.every_env_steps ahead (those up to the checkpoint ran before it was taken)
        every = self.cfg.eval.every_env_steps
        self._next_eval = (self.coord.env_steps // every + 1) * every if every else None
        self.metrics.start_session(self.coord)
        self.last_checkpoint = path
        self._ckpt_key, self._ckpt_final = self._state_key(), bool(reader.meta.get("final"))
        self._write_config()
        self.log(f"resumed from {path}: env steps {self.coord.env_steps:,}, updates "
                 + ", ".join(f"{policy_name(p, self.n)} {u}" for p, u in self.coord.updates.items()))

    # ---------------------------------------------------------------- periodic
    def elapsed(self) -> float:
        return self.elapsed_before + (time.monotonic() - self._t_start)

    def cpu_elapsed(self) -> float:
        """CPU seconds of this process in this run, earlier sessions included."""
        return self.cpu_before + (time.process_time() - self._cpu_start)

    def budget_left(self) -> bool:
        b = self.cfg.budget
        if self.coord.env_steps >= b.total_env_steps:
            return False
        if b.max_cpu_s and self.cpu_elapsed() >= b.max_cpu_s:
            return False
        return not (b.max_wall_s and self.elapsed() >= b.max_wall_s)

    def eval_due(self) -> bool:
        if self._next_eval is None or self.coord.env_steps < self._next_eval:
            return False
        while self._next_eval <= self.coord.env_steps:
            self._next_eval += self.cfg.eval.every_env_steps
        return True

    def periodic(self, force: bool = False, checkpoint: bool = True) -> None:
        now = time.monotonic()
        if force or now - self._last_tb >= self.cfg.logging.tb_every_s:
            self.metrics.rates(self.coord, now=now, force=force)
            self.log_scalars(self.coord.env_steps, self.metrics.scalars(self.coord))
            self._last_tb = now
        if force or now - self._last_progress >= self.cfg.logging.progress_every_s:
            wall = self.cfg.budget.max_wall_s
            self.log(self.metrics.progress_line(self.coord, self.cfg.budget.total_env_steps,
                                                now - self._t_start,
                                                self.coord.env_steps - self._steps_at_start,
                                                wall - self.elapsed() if wall else None,
                                                now=now, force=force))
            self._last_progress = now
        every = self.cfg.checkpoint.every_s
        # once the budget is spent, finish() writes the (final) checkpoint of this state
        if checkpoint and every and now - self._last_ckpt >= every and self.budget_left():
            self.checkpoint()

    @abc.abstractmethod
    def log_images(self, step: int, images: dict[str, bytes]) -> None: ...

    @abc.abstractmethod
    def evaluation(self) -> tuple[dict[str, float], dict[str, bytes]]:
        """Play the evaluation of the latest snapshots now (`play_evaluation`, on the workers'
        device `rollout.device`) and wait for it: its scalars and figures."""

    @abc.abstractmethod
    def finish_learners(self) -> dict[int, TrainResult]:
        """Every learner's end of the run (`PolicyTrainer.finish`: the repairing guard's final
        check, then the last snapshot), by policy id."""

    @abc.abstractmethod
    def summary(self, checkpoint: Path) -> RunSummary:
        """The run's `RunSummary`, its final checkpoint being `checkpoint`."""

    def finish(self) -> RunSummary:
        """The end of a run, for both runtimes (the Ray runner drains its calls first): the
        learners' last snapshots, the final checkpoint, the final evaluation, the last
        TensorBoard and progress lines."""
        for p, result in self.finish_learners().items():
            self.record_trained(p, result)
        # the final checkpoint first (once; not again if nothing changed since the last one),
        # so a failing evaluation loses nothing
        path = self.checkpoint_if_changed(final=True)
        self.on_eval(*self.evaluation())
        self.periodic(force=True, checkpoint=False)
        return self.summary(path)

    def on_eval(self, scalars: dict[str, float], images: dict[str, bytes]) -> None:
        self.metrics.eval = scalars
        self.log_images(self.coord.env_steps, images)
        self.log("eval: " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(scalars.items())
                                      if k.startswith(("eval/sp", "eval/xp"))))

    def banner(self) -> None:
        """Announce the run; both runtimes call it right before their loop, so it also starts
        this session's rate clocks and TensorBoard / progress intervals (setup not counted)."""
        now = time.monotonic()
        self.metrics.start_session(self.coord, now)
        self._last_tb = self._last_progress = now
        self.log(f"run '{self.cfg.name}' ({self.cfg.runtime}): population {self.n}"
                 + (" + BR" if self.br is not None else " (no BR)")
                 + f", TrajeDi alpha {self.cfg.learner.trajedi.alpha}, budget "
                 f"{self.cfg.budget.total_env_steps:,} env steps")
        self.log(f"logdir {self.logdir.resolve()}")
        self.log(f"TensorBoard: tensorboard --logdir {(self.logdir / 'tb').resolve()}")
        self.log(f"checkpoints: {self.ckpt_root.resolve()}")


class SerialRunner(RunnerBase):
    """Every component in this process, stepped in turn (debugging, tests, `runtime: serial`)."""

    def __init__(self, cfg: PoolConfig, logdir: str | Path, resume: str | Path | None = None,
                 log: Callable[[str], None] | None = None):
        super().__init__(cfg, logdir, resume, log)
        torch.set_num_threads(cfg.ray.learner_torch_threads)
        self.learners: dict[int, Learner] = {p: make_learner(cfg, p, self.dims) for p in self.policy_ids}
        self.buffers: dict[int, PolicyBuffers] = {p: make_buffers(cfg, p) for p in self.policy_ids}
        self.store = SnapshotStore()
        self.trainers = {p: PolicyTrainer.of(cfg, self.learners[p], self.buffers[p], self.store)
                         for p in self.policy_ids}
        for trainer in self.trainers.values():
            trainer.publish()
        # a resumed session's workers play new decks and exploration noise (seeded by session)
        self.workers: list[Actor] = [make_worker(cfg, w, session=self.resumes)
                                     for w in range(cfg.rollout.num_workers)]
        if self.resume_from is not None:
            try:
                self.restore(self.resume_from)
            except BaseException:
                self.release()
                raise
        self.tb = TBLogger(self.layout.tb)
        for p in self.policy_ids:
            self.coord.record_publish(p, self.store.versions()[p])
        matches = self.coord.matches()
        for w in self.workers:
            w.set_matches(matches)

    # hooks
    def learner_states(self) -> dict[int, dict[str, Any]]:
        return {p: lrn.state_dict() for p, lrn in self.learners.items()}

    def buffer_states(self) -> dict[int, dict[str, Any]]:
        return {p: b.state_dict() for p, b in self.buffers.items()}

    def buffer_counts(self) -> dict[int, dict[str, int]]:
        return {p: b.counts() for p, b in self.buffers.items()}

    def store_state(self) -> dict[str, Any]:
        return self.store.state_dict()

    def load_components(self, learners, buffers, store) -> None:
        for p, state in learners.items():
            self.learners[p].load_state_dict(state)
        if buffers is not None:
            for p, state in buffers.items():
                self.buffers[p].load_state_dict(state)
        self.store.load_state_dict(store)
        # a restore at the guard's final check published one version past the update count:
        # publish past it (as the Ray runtime does; a no-op otherwise, held <= num_updates)
        for p, version in self.store.versions().items():
            self.trainers[p].set_version_floor(version)

    def log_scalars(self, step: int, scalars: dict[str, float]) -> None:
        try:
            self.tb.scalars(step, scalars)
        except TBWriteError as err:
            self.stop_on_log_failure(err)

    def log_images(self, step: int, images: dict[str, bytes]) -> None:
        try:
            for tag, png in images.items():
                self.tb.image(tag, step, png)
        except TBWriteError as err:
            self.stop_on_log_failure(err)

    # loop
    def _train(self, policy_id: int) -> TrainResult:
        """One update of `policy_id`, reported to the coordinator and the metrics."""
        result = self.trainers[policy_id].train(1)
        self.coord.record_update(policy_id, result.num_updates, result.sampled)
        self.record_trained(policy_id, result)
        return result

    def run(self) -> RunSummary:
        try:
            self.banner()
            with StopOnInterrupt(self.log) as stop:
                while self.budget_left() and not stop.requested:
                    self._iteration()
                if stop.requested:
                    self.checkpoint_on_interrupt(stop)
            return self.finish()
        finally:
            self.tb.close()
            self.release()

    def _iteration(self) -> None:
        """One round: every worker plays, the learners update, evaluation, periodic work."""
        for w in self.workers:
            w.set_snapshots(self.store.newer_than(w.versions))
            episodes, stats = w.run(self.cfg.rollout.steps_per_call)
            for (p, _), group in route(episodes).items():
                self.buffers[p].add(group)
            self.coord.record_rollout(stats)
            self.metrics.on_rollout(stats)
        # learners: the coordinator's passes, one update each of the policies it names
        for ready in self.coord.serial_round():
            for p in ready:
                self._train(p)
        for p in self.policy_ids:
            self.metrics.on_replay(p, self.buffers[p].counts())
        if self.eval_due():
            self.on_eval(*self.evaluation())
        self.periodic()

    def finish_learners(self) -> dict[int, TrainResult]:
        return {p: trainer.finish() for p, trainer in self.trainers.items()}

    def evaluation(self) -> tuple[dict[str, float], dict[str, bytes]]:
        weights = {p: s.weights for p, s in self.store.get().items()}
        return play_evaluation(self.cfg, weights, self.cfg.rollout.device)  # in this process

    def summary(self, checkpoint: Path) -> RunSummary:
        by_worker: dict[int, int] = {}
        for buffers in self.buffers.values():
            for w, c in buffers.episodes_by_worker.items():
                by_worker[w] = by_worker.get(w, 0) + c
        return RunSummary(
            env_steps=self.coord.env_steps, updates=dict(self.coord.updates), checkpoint=checkpoint,
            eval=dict(self.metrics.eval), episodes_by_worker=dict(self.coord.episodes_by_worker),
            replay_episodes_by_worker=by_worker,
            br_xp_partners=dict(self.buffers[self.br].xp_partners) if self.br is not None else {},
            worker_restarts=self.worker_restarts)
