"""Checks of a run against this machine, made before any work starts.

A config can be valid and still impossible here: a CUDA device on a machine
without one, sizes whose buffers do not fit in memory (``rollout.games_per_worker:
100000000`` would allocate until the process is killed), a log or output directory
that cannot be written. Each of these would otherwise surface minutes or hours
into a run, or as a crash with a traceback. The CLIs call these functions after
the config is loaded and before anything is built:

- `check_devices`: ``learner.device`` and ``rollout.device`` exist where the learners and
  the rollout workers will run;
- `check_memory`: `estimate_memory`'s footprint fits in `available_memory`;
- `check_writable_dir`: a directory can be created and written (leaves nothing behind);
- `check_run_dir`: every path a run writes in its directory is usable, and a fresh run
  never goes into a directory that holds a run.

They are separate from the config dataclasses' ``__post_init__`` on purpose: a config
made for a GPU cluster node must still load and validate on a laptop (tests do that);
only running it here is refused.

The memory estimate. It counts the allocations that grow with config values, each
charged to the key that scales it, with every episode taken at the longest game the
variant allows (`max_game_length`), so it is an upper bound for those parts:

- ``replay.capacity``: every replay buffer full (a policy owns an SP buffer, and an XP
  buffer when a BR is trained), each episode stored as `replay.prioritized` stores it:
  observations bit-packed (`stored_step_bytes` per step) plus ~1.5 kB of records;
- ``rollout.games_per_worker``: a worker's batched env (HLE game objects, ~24 kB a game
  plus its arrays), its per-game episode buffers (unpacked observations, grown by
  doubling from 96 steps) and the acting pass over 2N seats;
- ``rollout.steps_per_call``: the episodes one rollout call finishes, held until
  they are pushed into the replay;
- ``learner.batch_size`` / ``xp_batch_size``: a collated batch and, for a CPU learner,
  its activations (forward + backward of the online network, the target network's pass,
  and one pass of every other member's network for TrajeDi; on a GPU they are device
  memory, which is not checked);
- ``network``: every copy of the weights (a learner holds network, target, gradients
  and two Adam moments, plus the other members' snapshots; workers and the snapshot
  store hold every policy's);
- ``eval.games``: the results of one evaluation (every game's moves, all pairings);
- ``rollout.num_workers`` and the number of policies: a process at rest (Python, torch,
  numpy, Ray imported) is ~256 MiB.

Where the estimate is compared (`check_memory`): with ``runtime: serial`` every part
lives in this process; with local Ray (no address) every actor runs on this machine,
so the sum over all processes must fit too (Ray's own daemons are not counted); on
a Ray cluster each process must fit on one node, and this machine's memory stands
in for a node's (good enough for clusters of alike nodes: the largest process is
typically a replay actor). The check refuses only when the estimate exceeds what is
available; it does not promise the run will fit when it passes.
"""

from __future__ import annotations

import math
import os
import socket
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from envs.hanabi import _rank_counts
from pbt.base import layout
from pbt.base.config import ConfigError, first_line
from pbt.base.core import STEP_SPECS
from pbt.checkpoint import CheckpointError, CheckpointReader, RunDirInUse, run_dir_holder
from pbt.pool_config import PoolConfig
from pbt.schedule import batch_plan


class InputError(ValueError):
    """A command-line input that is not a config key is unusable (e.g. an unwritable
    directory); the message is one line naming the flag and the path."""


# --------------------------------------------------------------------------
# Writable directories.


NAME_MAX = 255
"""Longest file name (bytes) of the file systems a run writes to (ext4, xfs, NFS, tmpfs)."""


def cli_path(text: str | None, flag: str) -> Path | None:
    """A path given on the command line, refused in one line when no file system takes it: empty
    (``--logdir ''`` would mean the current directory), or with a part longer than NAME_MAX
    bytes (every later look at it raises "File name too long")."""
    if text is None:
        return None
    if not text.strip():
        raise InputError(f"{flag}: the path is empty; name a directory")
    for part in Path(text).parts:
        size = len(os.fsencode(part))
        if size > NAME_MAX:
            raise InputError(f"{flag} {text[:60]}...: a part of the path is {size} bytes long, "
                             f"more than the {NAME_MAX} a file name may have")
    return Path(text)


def check_writable_dir(path: str | Path, flag: str) -> None:
    """Make sure `path` is, or can be made, a directory this process can write into.

    Creates the missing directories, creates and deletes a temporary file in `path`, then
    removes the directories it created: nothing is left behind. InputError (one line,
    naming `flag` and `path`) when `path` is an existing non-directory, or when anything
    fails (permissions, a read-only filesystem, a file where a parent should be).
    """
    path = cli_path(str(path), flag) or Path(path)  # a name too long: one line, not OSError
    if path.exists() and not path.is_dir():
        raise InputError(f"{flag} {path}: exists and is not a directory")
    missing = []
    p = path
    while not (p.exists() or p.is_symlink()) and p != p.parent:
        missing.append(p)
        p = p.parent
    created: list[Path] = []
    try:
        for d in reversed(missing):
            d.mkdir()
            created.append(d)
        fd, tmp = tempfile.mkstemp(prefix=".write-probe-", dir=path)
        os.close(fd)
        os.unlink(tmp)
    except OSError as err:
        raise InputError(f"{flag} {path}: cannot write there: {err.strerror or err}") from None
    finally:
        for d in reversed(created):
            try:
                d.rmdir()
            except OSError:
                pass


def _probe_dir(path: Path, what: str) -> None:
    """`path` is an existing directory this process can create a file in (nothing is left)."""
    if not path.is_dir():
        raise InputError(f"{what} {path}: exists and is not a directory; move it away")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".write-probe-", dir=path)
        os.close(fd)
        os.unlink(tmp)
    except OSError as err:
        raise InputError(f"{what} {path}: cannot write there: {err.strerror or err}") from None


def _holds_run(run: layout.RunLayout) -> list[str]:
    """What in `run` shows that a run wrote there: config.yaml, checkpoints, TensorBoard
    events (empty directories and a stale lock file are not a run)."""
    found = []
    if run.config.exists():
        found.append(layout.CONFIG_FILE)
    if run.checkpoints.is_dir():
        ckpts = [c for c in run.checkpoints.iterdir() if c.name.startswith("ckpt-")]
        if ckpts:
            found.append(f"{len(ckpts)} checkpoint(s) in {layout.CHECKPOINTS_DIR}/")
        elif any(run.checkpoints.iterdir()):
            found.append(f"files in {layout.CHECKPOINTS_DIR}/")
    if run.tb.is_dir() and any(run.tb.iterdir()):
        found.append(f"TensorBoard events in {layout.TB_DIR}/")
    return found


def check_run_dir(logdir: str | Path, flag: str = "--logdir", resume: Path | None = None,
                  resume_run_dir: Path | None = None) -> None:
    """Every path a run will write in `logdir` is usable, before anything is built.

    `logdir` can be created and written; ``config.yaml`` and ``.lock`` are files (or
    absent) that can be written; ``tb/`` and ``checkpoints/`` are writable directories (or
    absent), ``checkpoints/LATEST`` is not a directory. A fresh run (`resume` None) never
    goes into a directory that holds a run: its checkpoints would be pruned as superseded,
    its config.yaml overwritten and two runs' events mixed in tb/; neither does a resume
    that continues in a directory (`resume_run_dir` is the resumed checkpoint's own run
    directory) holding another run. InputError, one line naming `flag` and the path.
    """
    logdir = Path(logdir)
    check_writable_dir(logdir, flag)
    run = layout.RunLayout(logdir)
    for path, what in ((run.config, "the run's config file"), (run.lock, "the run's lock file")):
        if path.is_symlink() or (path.exists() and not path.is_file()):
            raise InputError(f"{flag} {logdir}: {path} must be {what}, but it is "
                             f"{'a symlink' if path.is_symlink() else 'a directory or special file'}"
                             "; move it away")
    if run.config.exists() and not os.access(run.config, os.W_OK):
        raise InputError(f"{flag} {logdir}: {run.config} is not writable")
    for path in (run.tb, run.checkpoints):
        if path.exists() or path.is_symlink():
            _probe_dir(path, f"{flag} {logdir}:")
    latest = run.checkpoints / "LATEST"
    if latest.is_dir():
        raise InputError(f"{flag} {logdir}: {latest} is a directory, not the name of the newest "
                         "checkpoint; move it away")
    holder = run_dir_holder(logdir)
    if holder is not None:
        raise RunDirInUse(f"run directory {logdir} is in use by another run (pid {holder})")
    if resume is not None and resume_run_dir is not None and _same_dir(logdir, resume_run_dir):
        return  # a resume continues in its own run directory
    found = _holds_run(run)
    if not found:
        return
    held = ", ".join(found)
    if resume is not None:
        raise InputError(f"{flag} {logdir} already holds another run ({held}); continue "
                         f"{resume} into a new --logdir")
    if any("checkpoint(s)" in f for f in found):
        raise InputError(f"{flag} {logdir} already holds a run ({held}): continue it with "
                         f"--resume {logdir}, or choose another --logdir")
    raise InputError(f"{flag} {logdir} already holds the start of a run that wrote no checkpoint "
                     f"({held}): delete it, or choose another --logdir")


def _same_dir(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


# --------------------------------------------------------------------------
# Devices.


def is_local_ray(cfg: PoolConfig, address: str | None) -> bool:
    """The Ray runtime would start (or use) a Ray instance on this machine only."""
    addr = address if address is not None else cfg.ray.address
    return addr is None or addr == "local"


def check_devices(cfg: PoolConfig, address: str | None = None) -> None:
    """``learner.device`` and ``rollout.device`` must exist where the learners and the rollout
    workers run: in this process (serial) or on this machine (local Ray). On a cluster their
    nodes are not known here (a GPU that is missing shows up as an actor Ray cannot place).
    ConfigError naming the key."""
    _check_learner_device(cfg, address)
    _check_rollout_device(cfg, address)


def _check_rollout_device(cfg: PoolConfig, address: str | None) -> None:
    """``rollout.device: cuda`` needs CUDA here (serial, local Ray), and under Ray a GPU
    reservation: Ray hides the GPUs from an actor that reserves none ('auto' then acts on
    the CPU)."""
    if cfg.rollout.device != "cuda":
        return
    here = cfg.runtime == "serial" or is_local_ray(cfg, address)
    if here and not torch.cuda.is_available():
        raise ConfigError("'cuda' but torch sees no CUDA device on this machine "
                          "(torch.cuda.is_available() is false); use 'cpu' or 'auto'", "rollout.device")
    if (cfg.runtime == "ray" and cfg.ray.worker_num_gpus == 0
            and not os.environ.get("RAY_EXPERIMENTAL_NOSET_CUDA_VISIBLE_DEVICES")):
        raise ConfigError("'cuda', but rollout workers reserve no GPU (ray.worker_num_gpus = 0) and "
                          "Ray hides the GPUs from an actor that reserves none; set "
                          "ray.worker_num_gpus > 0 (fractions share a GPU) or use 'auto'", "rollout.device")


def _check_learner_device(cfg: PoolConfig, address: str | None) -> None:
    device = torch.device(cfg.learner.device)  # parsed already by LearnerConfig
    if device.type != "cuda":
        return
    here = cfg.runtime == "serial" or is_local_ray(cfg, address)
    if here and not torch.cuda.is_available():
        raise ConfigError(f"{cfg.learner.device!r} but torch sees no CUDA device on this machine "
                          "(torch.cuda.is_available() is false); use 'cpu'", "learner.device")
    if here and device.index is not None and device.index >= torch.cuda.device_count():
        raise ConfigError(f"{cfg.learner.device!r} but this machine has {torch.cuda.device_count()} "
                          "CUDA device(s)", "learner.device")
    if (cfg.runtime == "ray" and cfg.ray.learner_num_gpus == 0
            and not os.environ.get("RAY_EXPERIMENTAL_NOSET_CUDA_VISIBLE_DEVICES")):
        # else the learner actor starts, finds no GPU, and fails only once it builds its network
        raise ConfigError(f"{cfg.learner.device!r}, but learner actors reserve no GPU "
                          "(ray.learner_num_gpus = 0) and Ray hides the GPUs from an actor that "
                          "reserves none; set ray.learner_num_gpus > 0 or use 'cpu'", "learner.device")
    if (cfg.runtime == "ray" and cfg.ray.learner_num_gpus > 0 and device.index is not None
            and not os.environ.get("RAY_EXPERIMENTAL_NOSET_CUDA_VISIBLE_DEVICES")):
        # a Ray actor sees only the GPUs it reserved, numbered from 0
        seen = max(1, int(cfg.ray.learner_num_gpus))
        if device.index >= seen:
            raise ConfigError(f"{cfg.learner.device!r}, but a learner actor reserving "
                              f"ray.learner_num_gpus = {cfg.ray.learner_num_gpus:g} sees its GPUs as "
                              f"cuda:0..cuda:{seen - 1}", "learner.device")


# --------------------------------------------------------------------------
# Memory.

BASE_PROCESS_BYTES = 256 * 2**20
"""A Python process with torch, numpy and Ray imported, at rest (measured: ~258 MiB RSS)."""
HLE_GAME_BYTES = 24 * 2**10
"""One game slot of `envs.hanabi.HanabiVecEnv` in HLE objects (measured ~29 kB a game with
its arrays, for full Hanabi)."""
EPISODE_RECORD_BYTES = 1536
"""A stored episode's Python records besides its arrays (measured ~1.5 kB)."""
SLOT_BYTES = 40
"""A replay slot's sum-tree leaves (2 x float64, power-of-two padded), generation, pointer."""
WORKER_BUFFER_STEPS = 96
"""Initial per-game length of a rollout worker's episode buffers (`pbt.rollout`)."""


@dataclass(frozen=True)
class Dims:
    """The sizes of a variant that the estimate needs."""

    obs_dim: int
    num_actions: int
    hand_size: int
    max_length: int
    """`max_game_length` of the variant."""


def max_game_length(cfg: PoolConfig) -> int:
    """Most moves a game of the variant can last.

    Plays and discards before the deck runs out are deck - 2 x hand_size, and the last
    round adds one move per player (2); hints need a token, and a token comes back only
    with a discard or a completed firework (which takes >= `ranks` plays), so hints <=
    max_information_tokens + discards. Hence length <= 2 (deck - 2 hand + 2) + tokens
    (full Hanabi: 92; a hint-whenever-possible policy reaches 89). The signalling game
    lasts 2 x rounds moves.
    """
    if getattr(cfg, "game", "hanabi") == "signal":  # envs/signal_game.py: 2 moves a round
        return 2 * cfg.signal.rounds
    e = cfg.env
    deck = e.colors * sum(_rank_counts(e.ranks))
    return 2 * (deck - e.players * e.hand_size + e.players) + e.max_information_tokens


def variant_dims(cfg: PoolConfig) -> Dims:
    from pbt.builder import env_dims  # one 1-game env: cheap

    d = env_dims(cfg)
    return Dims(d.obs_dim, d.num_actions, d.hand_size, max_game_length(cfg))


def stored_step_bytes(d: Dims) -> int:
    """Bytes of one step of a replay episode: both seats, observations bit-packed
    (`pbt.base.core.STEP_SPECS`, stored as `replay.prioritized` keeps them)."""
    sizes = {"T": 1, "D": math.ceil(d.obs_dim / 8), "A": d.num_actions, "H": d.hand_size}
    return sum(math.prod(f.shape(sizes)) * f.dtype.itemsize for f in STEP_SPECS)


def unpacked_step_bytes(d: Dims) -> int:
    """The same step with one byte per observation bit (a rollout worker's buffers)."""
    return stored_step_bytes(d) - 2 * math.ceil(d.obs_dim / 8) + 2 * d.obs_dim


def network_params(cfg: PoolConfig, d: Dims) -> int:
    """Parameters of `agents.r2d2.RecurrentQNet` for this config."""
    n = cfg.network
    F, H, L = n.ff_hidden, n.lstm_hidden, n.lstm_layers
    ff = (d.obs_dim * F + F) + (n.ff_layers - 1) * (F * F + F)
    lstm = (4 * H * (F + H) + 8 * H) + (L - 1) * (4 * H * (2 * H) + 8 * H)
    heads = (H * d.num_actions + d.num_actions) + ((H + 1) if n.dueling else 0)
    if n.aux:
        heads += H * d.hand_size * 3 + d.hand_size * 3
    return ff + lstm + heads


def _activation_bytes(cfg: PoolConfig, d: Dims) -> int:
    """float32 activations of one seat-step through the network (obs, FF, LSTM gates and
    states, heads)."""
    n = cfg.network
    return 4 * (d.obs_dim + 2 * n.ff_hidden * n.ff_layers + 6 * n.lstm_hidden * n.lstm_layers
                + 6 * d.num_actions + 3 * d.hand_size * 3) + d.obs_dim


@dataclass(frozen=True)
class MemoryPart:
    """One line of the estimate: `bytes` in each of `copies` processes of kind `process`."""

    key: str
    """The config key that scales this part."""
    process: str
    """'replay', 'learner', 'worker', 'store' or 'eval' (which process holds it under Ray)."""
    copies: int
    """How many such processes (policies, workers, 1)."""
    bytes: int
    """Bytes per process."""
    what: str

    @property
    def total(self) -> int:
        return self.copies * self.bytes


def estimate_memory(cfg: PoolConfig, dims: Dims | None = None) -> list[MemoryPart]:
    """The allocations of a run that grow with its config (see the module docstring)."""
    d = dims or variant_dims(cfg)
    T = d.max_length
    P = len(cfg.population.policy_ids)
    n = cfg.population.n_members
    W, N = cfg.rollout.num_workers, cfg.rollout.games_per_worker
    params_bytes = 4 * network_params(cfg, d)
    # what each learner samples and whether its policy keeps an XP buffer (pbt.schedule.batch_plan)
    plans = {p: batch_plan(cfg.population, p, cfg.learner.batch_size, cfg.xp_batch_size)
             for p in cfg.population.policy_ids}
    buffers = max(2 if plan.trains_on_xp else 1 for plan in plans.values())
    episode = T * stored_step_bytes(d) + EPISODE_RECORD_BYTES
    act = _activation_bytes(cfg, d)

    cap = WORKER_BUFFER_STEPS
    while cap <= T:
        cap *= 2
    lstm_state = 2 * 2 * cfg.network.lstm_layers * cfg.network.lstm_hidden * 4  # (h, c), old and new
    per_game = (HLE_GAME_BYTES + 8 * 2 * d.obs_dim + cap * unpacked_step_bytes(d)
                + 2 * (act + lstm_state))
    call_steps = N * cfg.rollout.steps_per_call * stored_step_bytes(d) * 2  # unpacked cut + packed copy

    others = n - 1 if (cfg.learner.trajedi.alpha > 0 or cfg.learner.trajedi.monitor) else 0

    def learner_batch(p: int) -> tuple[int, int, int, int]:
        """(bytes, SP, XP, other members' passes) of one update's batches of learner p."""
        sp_p, xp_p = plans[p].sp, plans[p].xp
        o = others if p < n else 0  # the TrajeDi passes over the other members: members only
        size = T * (sp_p + xp_p) * unpacked_step_bytes(d)  # the collated batch (numpy, host)
        if torch.device(cfg.learner.device).type == "cpu":  # else the activations are GPU memory
            size += T * 2 * (sp_p * (3 + o) + xp_p * 3) * act
        return size, sp_p, xp_p, o

    # the largest learner's (every learner process is bounded by it)
    batch, sp_b, xp_b, others_b = max(learner_batch(p) for p in plans)

    pairs = P + (2 * n if cfg.population.br is not None else 0)
    eval_bytes = pairs * cfg.eval.games * (2 * T + 32) + min(cfg.eval.games, 256) * per_game

    return [
        MemoryPart("replay.capacity", "replay", P, buffers * cfg.replay.capacity * (episode + SLOT_BYTES),
                   f"{buffers} buffer(s) of {cfg.replay.capacity} episodes x {episode / 1e3:.1f} kB "
                   f"(<= {T} steps) per policy"),
        MemoryPart("rollout.games_per_worker", "worker", W, N * per_game,
                   f"{N} games x {per_game / 1e3:.1f} kB per worker"),
        MemoryPart("rollout.steps_per_call", "worker", W, call_steps,
                   f"episodes of {N} games x {cfg.rollout.steps_per_call} steps per call"),
        MemoryPart("learner.batch_size" if sp_b * (3 + others_b) >= xp_b * 3 else "xp_batch_size",
                   "learner", P, batch,
                   f"batches of {sp_b} SP + {xp_b} XP episodes x {T} steps x 2 seats, activations"),
        MemoryPart("network", "learner", P, (5 + others) * params_bytes,
                   f"{(5 + others)} copies of {params_bytes / 1e6:.1f} MB of weights per learner"),
        MemoryPart("network", "worker", W, P * params_bytes, f"{P} networks per worker"),
        MemoryPart("network", "store", 1, P * params_bytes, f"{P} snapshots"),
        MemoryPart("eval.games", "eval", 1, eval_bytes,
                   f"{pairs} pairings x {cfg.eval.games} evaluation games"),
    ]


def _processes(cfg: PoolConfig) -> dict[str, int]:
    P = len(cfg.population.policy_ids)
    return {"replay": P, "learner": P, "worker": cfg.rollout.num_workers, "store": 1, "eval": 1}


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except Exception:  # noqa: BLE001 - psutil missing or unsupported platform: no estimate
        return None


def _cgroup_room() -> int | None:
    """Bytes this process's cgroup may still allocate (v2, then v1), None when unlimited."""
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            limit = Path(limit_file).read_text().strip()
            usage = int(Path(usage_file).read_text().strip())
        except (OSError, ValueError):
            continue
        if limit == "max" or not limit.isdigit() or int(limit) >= 2**60:
            return None
        return max(int(limit) - usage, 0)
    return None


def available_memory() -> int | None:
    """Bytes this machine can still give a new process: /proc/meminfo's MemAvailable (psutil
    elsewhere), capped by a cgroup limit; None when unknown (the check is then skipped)."""
    avail = _meminfo_available()
    room = _cgroup_room()
    if avail is None:
        return room
    return avail if room is None else min(avail, room)


def _gib(b: float) -> str:
    return f"{b / 2**30:.1f} GiB"


def check_memory(cfg: PoolConfig, address: str | None = None, available: int | None = None,
                 dims: Dims | None = None) -> None:
    """ConfigError naming the dominant key when the run's estimated footprint exceeds the
    memory available (`available`, default `available_memory()`): the whole run for
    ``runtime: serial`` and local Ray, the largest process on a Ray cluster."""
    avail = available_memory() if available is None else available
    if avail is None:
        return
    parts = estimate_memory(cfg, dims)
    procs = _processes(cfg)
    if cfg.runtime == "serial" or is_local_ray(cfg, address):
        where = ("in this process (runtime: serial)" if cfg.runtime == "serial"
                 else "on this machine (local Ray: every actor runs here)")
        count = 1 if cfg.runtime == "serial" else sum(procs.values()) + 1  # + the driver
        need = sum(p.total for p in parts) + count * BASE_PROCESS_BYTES
        culprit = max(parts, key=lambda p: p.total)
        if count * BASE_PROCESS_BYTES > culprit.total:
            key = ("rollout.num_workers" if procs["worker"] >= procs["learner"] + procs["replay"]
                   else "population.n_members")
            culprit = MemoryPart(key, "worker", count, BASE_PROCESS_BYTES,
                                 f"{count} processes x {_gib(BASE_PROCESS_BYTES)} at rest")
        size = culprit.total
    else:
        per_proc: dict[str, int] = {}
        for p in parts:
            per_proc[p.process] = per_proc.get(p.process, 0) + p.bytes
        proc = max(per_proc, key=lambda k: per_proc[k])
        need = per_proc[proc] + BASE_PROCESS_BYTES
        culprit = max((p for p in parts if p.process == proc), key=lambda p: p.bytes)
        size = culprit.bytes
        where = f"in one {proc} process (Ray cluster: compared with this machine as a node)"
    if need <= avail:
        return
    raise ConfigError(f"the run needs about {_gib(need)} of memory {where}, but {_gib(avail)} is "
                      f"available; the largest part is {_gib(size)} for {culprit.what}: lower this "
                      "value (estimate: pbt.preflight.estimate_memory)", culprit.key)


def check_ray_address(cfg: PoolConfig, address: str | None = None, timeout_s: float = 5.0) -> None:
    """A plain ``host:port`` cluster address must have something listening: Ray itself
    retries such an address for minutes before it gives up. InputError at once otherwise
    ('auto' and ray:// client addresses are left to Ray, which answers those quickly)."""
    addr = address if address is not None else cfg.ray.address
    if cfg.runtime != "ray" or addr is None:
        return
    host, sep, port = addr.rpartition(":")
    if not sep or "://" in addr or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as err:
        raise InputError(f"ray address {addr!r}: cannot join a Ray cluster there (nothing answers: "
                         f"{err.strerror or err})") from None


def check_run(cfg: PoolConfig, address: str | None = None) -> None:
    """Every machine check of a training run (devices, memory, the cluster address)."""
    check_devices(cfg, address)
    check_memory(cfg, address)
    check_ray_address(cfg, address)


# --------------------------------------------------------------------------
# A checkpoint to resume, against the config and this machine.

_META_COUNTS = ("env_steps", "episodes", "resumes", "worker_restarts")
_META_SECONDS = ("elapsed_s", "cpu_s")
_META_FLAGS = ("final", "replay_saved")


def check_resume_meta(ckpt: Path, meta: dict) -> None:
    """The counters a resume continues from are what the runner writes: counts are ints >= 0,
    seconds finite and >= 0 (a NaN ``elapsed_s`` would turn ``budget.max_wall_s`` off: NaN
    fails every comparison), flags bools. CheckpointError naming the field."""
    def bad(key: str, want: str) -> CheckpointError:
        return CheckpointError(f"checkpoint {ckpt}: manifest meta {key!r} is {meta[key]!r}, not "
                               f"{want}; the manifest is corrupted or was tampered with")

    for key in _META_COUNTS:
        if key in meta and (type(meta[key]) is not int or meta[key] < 0):
            raise bad(key, "an int >= 0")
    for key in _META_SECONDS:
        if key not in meta:
            continue
        v = meta[key]
        if type(v) not in (int, float) or not math.isfinite(v) or v < 0:
            raise bad(key, "a finite number of seconds >= 0")
    for key in _META_FLAGS:
        if key in meta and type(meta[key]) is not bool:
            raise bad(key, "true or false")
    updates = meta.get("updates", {})
    if not (isinstance(updates, dict) and all(type(v) is int and v >= 0 for v in updates.values())):
        raise bad("updates", "a mapping of policy ids to update counts >= 0")


def _npz_members(path: Path) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Shape and dtype of every array in an .npz, read from the .npy headers only (nothing is
    allocated for the data). CheckpointError for a file that is not a readable npz."""
    out: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                with zf.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                    else:
                        shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
                out[info.filename.removesuffix(".npy")] = (tuple(shape), dtype)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as err:
        raise CheckpointError(f"{path}: not a readable replay state file ({type(err).__name__}: "
                              f"{first_line(err)})") from None
    return out


def check_replay_file(path: Path, cfg: PoolConfig, available: int | None = None) -> None:
    """A replay state file of this run is what the config says it can hold, before it is
    loaded: every array's declared size together fits what `replay.capacity` full buffers of
    the longest games store (a re-signed file declaring 30 GB would otherwise be allocated),
    and fits the memory this machine has; the stored capacity equals ``replay.capacity``.
    CheckpointError, one line naming the file."""
    members = _npz_members(path)
    declared = sum(math.prod(shape) * dtype.itemsize for shape, dtype in members.values())
    part = next(p for p in estimate_memory(cfg) if p.key == "replay.capacity")
    bound = 2 * part.bytes + 2**20  # what the buffers hold in memory bounds what they store
    if declared > bound:
        raise CheckpointError(f"{path}: its arrays declare {_gib(declared)}, more than "
                              f"replay.capacity = {cfg.replay.capacity} full buffers can hold "
                              f"(<= {_gib(bound)}); the file is corrupted or was tampered with")
    avail = available_memory() if available is None else available
    if avail is not None and declared > avail:
        raise CheckpointError(f"{path}: its arrays declare {_gib(declared)}, but {_gib(avail)} of "
                              "memory is available")
    for buf in ("sp", "xp"):
        key = f"{buf}/capacity"
        if key not in members:
            continue
        if members[key][0] != () or members[key][1].kind not in "iu":
            raise CheckpointError(f"{path}: {key} is not an integer scalar; the file is corrupted")
        with np.load(path, allow_pickle=False) as npz:
            capacity = int(npz[key])
        if capacity != cfg.replay.capacity:
            raise CheckpointError(f"{path}: {key} is {capacity}, but replay.capacity is "
                                  f"{cfg.replay.capacity}")
        n = members.get(f"{buf}/ep_length", ((0,), np.dtype(np.int64)))[0]
        if len(n) != 1 or n[0] > capacity:
            raise CheckpointError(f"{path}: {buf}/ep_length has shape {n}, more episodes than "
                                  f"the capacity {capacity}; the file is corrupted")


def check_resume_state(reader: CheckpointReader, cfg: PoolConfig, states: dict) -> None:
    """Before anything is built: the checkpoint's meta counters are sane, its coordinator state
    loads into this config's coordinator, and its replay files (when saved) fit the config
    and this machine. CheckpointError naming the checkpoint and what is wrong."""
    from pbt.schedule import Coordinator  # the implementation, needed only to resume

    check_resume_meta(reader.path, reader.meta)
    coord = Coordinator(cfg.population, cfg.flow, cfg.learner.batch_size, cfg.xp_batch_size)
    try:
        coord.load_state_dict(states[layout.COORDINATOR_STATE])
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise CheckpointError(f"checkpoint {reader.path}: {layout.COORDINATOR_STATE}.pt is not "
                              f"this run's coordinator state ({type(err).__name__}: "
                              f"{first_line(err, 160)}); the file is corrupted or was tampered with") from None
    if reader.meta.get("replay_saved"):
        for p in cfg.population.policy_ids:
            check_replay_file(reader.file(layout.replay_file(p)), cfg)
