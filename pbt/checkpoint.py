"""Crash-safe checkpoints of a whole run, written and read by the driver.

The training driver gathers the state of every component (each learner's
network, target network, optimiser, counters and RNG state; each replay
buffer's contents; the coordinator's schedule) and writes ONE checkpoint
directory. Ray actors lose their state when they restart, so whatever must
survive goes through here; this module itself imports no ray.

Layout under ``root = <logdir>/checkpoints``::

    LATEST                      one line: the name of the newest complete checkpoint
    ckpt-<tag>/manifest.json    format version, seq, config, meta (counters), per-file size + sha256
    ckpt-<tag>/<name>.pt        one file per `save_state` (torch.save, loads with weights_only)
    ckpt-<tag>/<name>           one file per `save_file` (written by the component itself)
    ckpt-<tag>+<seq>/           a newer checkpoint of a tag that already existed
    .staging-<tag>-<pid>-<rand> a checkpoint being written (hidden, never read)
    .trash-...                  a directory being deleted (hidden, never read)

Why it survives a crash at any instant: files are written into a hidden
staging directory, fsynced, the manifest last, and only then renamed to
``ckpt-<tag>`` (a rename is atomic), after which ``LATEST`` is replaced
atomically (temp file + ``os.replace``). Old checkpoints, including one that a
new checkpoint of the same tag supersedes, are renamed to ``.trash-*`` and
deleted only after the new one is published, so every ``ckpt-*`` directory is
always complete and one always exists once the first commit is done. Only
checkpoints older than the new one, which is first read back (manifest, every
file with its size), are deleted, only those of the same run (the manifest's
``run`` id: another run's checkpoints in the same root are never touched), and
never a damaged one (one that is reported instead: a resume must not lose it
silently).
`latest_checkpoint` returns the complete checkpoint with the highest sequence
number (what ``LATEST`` names, unless a kill came between the two renames).
`resume_checkpoint` is what a resume takes: the newest checkpoint, refused (naming
the newest intact older one) when it is damaged, never an older one in silence.
A write that fails (a full disk) is one CheckpointError naming the checkpoint and
what is left to resume from; the staging directory goes.

Why it is safe to load: every state file is read with
``torch.load(weights_only=True)``, which unpickles only tensors and plain
containers, and only from inside its checkpoint directory (a manifest entry
that is absolute, holds ``..`` or resolves outside through a symlink is refused). Numpy arrays are stored as a raw byte tensor plus a dtype marker
and rebuilt on load, so no numpy globals need allow-listing.

Usage (the driver)::

    writer = CheckpointWriter(logdir / "checkpoints", keep=2)
    with writer.begin(f"step{step:09d}") as stage:
        stage.save_state("learner0", learner.state_dict())       # nested tensors/arrays/ints
        stage.save_file("replay0.npz", replay0.save)              # component writes its own file
        stage.commit(config=to_dict(cfg), meta={"step": step, "frames": frames})

    # --resume
    ckpt = open_checkpoint(logdir, expected_config=to_dict(cfg), ignore=["logging."])
    learner.load_state_dict(ckpt.load_state("learner0"))
    replay0.load(ckpt.file("replay0.npz"))
    step = ckpt.meta["step"]
"""

from __future__ import annotations

import collections
import dataclasses
import fcntl
import hashlib
import json
import os
import re
import secrets
import shutil
import sys
import time
from pathlib import Path
from types import TracebackType
from typing import Any, Callable, Sequence

import numpy as np
import torch

from pbt.base import layout
from pbt.base.config import config_diff, first_line, to_dict

FORMAT = "trajedi-hanabi-checkpoint"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
LATEST = "LATEST"
CKPT_PREFIX = "ckpt-"
STAGING_PREFIX = ".staging-"
TRASH_PREFIX = ".trash-"
# `ckpt-<tag>+<seq>`: a second checkpoint of an existing tag (not a tag character)
SAME_TAG_SEP = "+"
LATEST_TMP_PREFIX = ".LATEST.tmp-"

# The key that marks an encoded numpy value inside a saved state. A user dict
# holding this key would be ambiguous on load, so save_state refuses it.
_MARKER = "__trajedi_ckpt__"
_NAME_PART = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")
_TAG = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")
_HASH_CHUNK = 1 << 20

# Staging directories owned by live StagedCheckpoints of this process: cleanup
# of stale staging dirs must not delete them.
_ACTIVE_STAGING: set[Path] = set()


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete, corrupted, unsafe or incompatible.

    The message names the checkpoint directory, the file and what is wrong.
    """


# ---------------------------------------------------------------------------
# Encoding of states: what torch.load(weights_only=True) can read back.


def _check_name(name: str, what: str) -> None:
    if not isinstance(name, str) or not name:
        raise ValueError(f"{what}: expected a non-empty str, got {name!r}")
    parts = name.split("/")
    if not all(_NAME_PART.fullmatch(p) and p not in (".", "..") for p in parts):
        raise ValueError(
            f"{what}: {name!r} is not a valid name; use letters, digits, '_', '-', '.' "
            "(not leading), optionally '/'-separated sub-directories")
    if name == MANIFEST:
        raise ValueError(f"{what}: {MANIFEST!r} is reserved for the manifest")


def _encode(obj: Any, where: str) -> Any:
    """Turn `obj` into data torch saves and weights_only loads; `where` names the spot."""
    if obj is None or isinstance(obj, (bool, int, float, str)):
        # Python ints of any size pickle as LONG and load under weights_only.
        if type(obj) not in (type(None), bool, int, float, str):
            raise TypeError(f"{where}: subclass {type(obj).__name__} of a builtin type is "
                            "not supported; convert it to the plain builtin")
        return obj
    if isinstance(obj, torch.Tensor):
        t = obj.detach()
        if t.device.type != "cpu":
            t = t.cpu()  # a GPU learner's checkpoint must load on a CPU-only machine
        elif t.untyped_storage().nbytes() > t.numel() * t.element_size():
            t = t.clone()  # a view would save its whole base storage
        return t
    if isinstance(obj, (np.ndarray, np.generic)):
        arr = np.asarray(obj)
        if arr.dtype.kind not in "biufc":
            raise TypeError(f"{where}: numpy dtype {arr.dtype} is not supported; only "
                            "bool, integer, float and complex arrays can be checkpointed")
        # Raw bytes keep every dtype exactly (uint16/32/64 included) and need
        # no numpy globals at load; dtype.str carries the byte order.
        flat = np.ascontiguousarray(arr.reshape(-1))
        data = torch.from_numpy(flat.view(np.uint8).copy())  # [nbytes]
        return {_MARKER: "ndarray", "dtype": arr.dtype.str, "shape": list(arr.shape),
                "scalar": isinstance(obj, np.generic), "data": data}
    if isinstance(obj, dict):
        if _MARKER in obj:
            raise TypeError(f"{where}: the key {_MARKER!r} is reserved by the checkpoint format")
        out: dict[Any, Any] = (collections.OrderedDict()
                               if isinstance(obj, collections.OrderedDict) else {})
        for key, value in obj.items():
            if key is not None and type(key) not in (str, int, float, bool):
                raise TypeError(f"{where}: dict key {key!r} of type {type(key).__name__} is "
                                "not supported; use str or int keys")
            out[key] = _encode(value, f"{where}[{key!r}]")
        meta = getattr(obj, "_metadata", None)  # torch state_dict version info
        if isinstance(out, collections.OrderedDict) and meta is not None:
            out._metadata = _encode(meta, f"{where}._metadata")  # type: ignore[attr-defined]
        return out
    if type(obj) in (list, tuple):
        items = [_encode(v, f"{where}[{i}]") for i, v in enumerate(obj)]
        return items if type(obj) is list else tuple(items)
    hint = " (a dataclass: pass dataclasses.asdict(...) or its own state_dict)" \
        if dataclasses.is_dataclass(obj) else ""
    raise TypeError(f"{where}: cannot checkpoint a {type(obj).__module__}.{type(obj).__name__}"
                    f"{hint}; supported: dict/list/tuple of torch tensors, numpy arrays, "
                    "int, float, str, bool, None")


def _decode(obj: Any) -> Any:
    """Inverse of `_encode`: rebuild numpy arrays from their marker dicts."""
    if isinstance(obj, dict):
        if obj.get(_MARKER) == "ndarray":
            raw = obj["data"].numpy().tobytes()
            arr = np.frombuffer(raw, dtype=np.dtype(obj["dtype"])).reshape(obj["shape"]).copy()
            return arr[()] if obj["scalar"] else arr
        out = collections.OrderedDict() if isinstance(obj, collections.OrderedDict) else {}
        for key, value in obj.items():
            out[key] = _decode(value)
        meta = getattr(obj, "_metadata", None)
        if meta is not None:
            out._metadata = meta  # type: ignore[attr-defined]
        return out
    if type(obj) is list:
        return [_decode(v) for v in obj]
    if type(obj) is tuple:
        return tuple(_decode(v) for v in obj)
    return obj


# ---------------------------------------------------------------------------
# File-system helpers.


def _sha256_and_fsync(path: Path) -> tuple[int, str]:
    """Size and sha256 of `path`, fsyncing it on the way (it was just written)."""
    digest = hashlib.sha256()
    size = 0
    with path.open("rb") as fh:
        while chunk := fh.read(_HASH_CHUNK):
            digest.update(chunk)
            size += len(chunk)
        os.fsync(fh.fileno())
    return size, digest.hexdigest()


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        while chunk := fh.read(_HASH_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by someone else
    return True


def read_manifest(ckpt: Path) -> dict[str, Any]:
    """Parse and check ``ckpt/manifest.json``; CheckpointError names what is wrong."""
    path = ckpt / MANIFEST
    if not path.is_file():
        raise CheckpointError(f"checkpoint {ckpt}: {MANIFEST} is missing (not a checkpoint "
                              "directory, or an incomplete one)")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"checkpoint {ckpt}: {MANIFEST} is not valid JSON ({err}); "
                              "the file is corrupted or truncated") from None
    except RecursionError:  # thousands of nested brackets: no manifest nests that deep
        raise CheckpointError(f"checkpoint {ckpt}: {MANIFEST} is nested too deeply to be a "
                              "manifest; the file is corrupted or was tampered with") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        found = (f"its 'format' is {manifest.get('format')!r}" if isinstance(manifest, dict)
                 else f"it holds a JSON {type(manifest).__name__}, not an object")
        raise CheckpointError(f"checkpoint {ckpt}: {MANIFEST} is not a {FORMAT} manifest "
                              f"({found})")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {ckpt}: format version {version!r} is not supported "
                              f"(this code reads version {FORMAT_VERSION})")
    for key, tp in (("files", dict), ("config", dict), ("meta", dict), ("seq", int)):
        if not isinstance(manifest.get(key), tp):
            raise CheckpointError(f"checkpoint {ckpt}: {MANIFEST} field {key!r} is missing or "
                                  f"not a {tp.__name__}; the manifest is corrupted")
    for name, entry in manifest["files"].items():
        if not (isinstance(entry, dict) and isinstance(entry.get("path"), str)
                and isinstance(entry.get("size"), int) and isinstance(entry.get("sha256"), str)
                and entry.get("kind") in ("state", "file")):
            raise CheckpointError(f"checkpoint {ckpt}: {MANIFEST} entry for {name!r} is "
                                  "malformed; the manifest is corrupted")
        if not _inside_rel(entry["path"]):
            raise CheckpointError(f"checkpoint {ckpt}: {MANIFEST} entry {name!r} has the path "
                                  f"{entry['path']!r}, which is not a plain relative path inside "
                                  "the checkpoint directory (absolute, '..' or empty parts); the "
                                  "manifest is corrupted or was tampered with")
    return manifest


def _inside_rel(rel: str) -> bool:
    """Whether `rel` is a relative path of plain names (what `_claim` writes): no leading
    '/', no '.', '..' or empty parts, no backslashes or NULs."""
    return all(_NAME_PART.fullmatch(part) and part not in (".", "..") for part in rel.split("/"))


def _confined(ckpt: Path, rel: str) -> bool:
    """Whether ``ckpt/rel``, symlinks resolved, stays inside `ckpt`."""
    base = os.path.realpath(ckpt)
    return Path(os.path.realpath(ckpt / rel)).is_relative_to(base)


def run_of(ckpt: Path) -> str | None:
    """The run id a checkpoint's manifest records (None: unreadable, or written without one)."""
    try:
        run = read_manifest(ckpt).get("run")
    except (CheckpointError, OSError):
        return None
    return run if isinstance(run, str) else None


def _seq_or_none(ckpt: Path) -> int | None:
    try:
        return read_manifest(ckpt)["seq"]
    except (CheckpointError, OSError):
        return None


def _checkpoint_dirs(root: Path) -> list[Path]:
    """Every ``ckpt-*`` directory under root, complete or damaged, in name order."""
    if not root.is_dir():
        return []
    return sorted((c for c in root.iterdir() if c.name.startswith(CKPT_PREFIX) and c.is_dir()),
                  key=_name_order)


def _name_order(ckpt: Path) -> tuple[str, int, str]:
    """Name order of checkpoint directories: tag, then the seq of a ``+<seq>`` name. The
    runner's tags are zero-padded env steps, so this is the order they were reached in."""
    return ckpt.name[len(CKPT_PREFIX):].partition(SAME_TAG_SEP)[0], _named_seq(ckpt) or 0, ckpt.name


def _named_seq(ckpt: Path) -> int | None:
    """The seq in a ``ckpt-<tag>+<seq>[-<hex>]`` name (None for a plain ``ckpt-<tag>``)."""
    _, sep, rest = ckpt.name.partition(SAME_TAG_SEP)
    digits = rest.split("-", 1)[0]
    return int(digits) if sep and digits.isdigit() else None


def _to_stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _io_reason(err: BaseException, where: Path) -> str:
    """One line for a failed write: the OS's words for its errno, else the first line of the
    message (torch's stream writer raises a RuntimeError without an errno: a full disk is
    then told by the free space left)."""
    if isinstance(err, OSError) and err.errno:
        return os.strerror(err.errno)
    text = str(err).strip()
    text = re.sub(r"^\[enforce fail at [^\]]*\]\s*\.?\s*", "", text.splitlines()[0] if text else "")
    text = text or type(err).__name__
    if not isinstance(err, OSError):
        try:
            if shutil.disk_usage(where).free < (1 << 20):
                return f"No space left on device ({text})"
        except OSError:
            pass
    return text


def _previous(root: Path) -> str:
    """What a failed write left to resume from, for its error message."""
    prev = latest_checkpoint(root)
    return (f"the previous checkpoint {prev} is intact" if prev is not None
            else "no earlier checkpoint exists")


def _complete_checkpoints(root: Path) -> list[tuple[int, Path]]:
    """(seq, dir) of every ``ckpt-*`` under root with a readable manifest, oldest first."""
    if not root.is_dir():
        return []
    found = []
    for child in root.iterdir():
        if child.name.startswith(CKPT_PREFIX) and child.is_dir():
            seq = _seq_or_none(child)
            if seq is not None:
                found.append((seq, child))
    return sorted(found, key=lambda x: (x[0], x[1].name))


def _root_of(path: Path) -> Path:
    """The checkpoints root for a run's logdir or for the root itself."""
    sub = path / layout.CHECKPOINTS_DIR
    return sub if sub.is_dir() and not (path / LATEST).exists() else path


def latest_checkpoint(root_or_run_dir: str | Path) -> Path | None:
    """The newest complete checkpoint directory, or None when there is none.

    Accepts the run's logdir (which holds ``checkpoints/``), the checkpoints
    root, or a checkpoint directory (returned as is). Staging and trash
    directories are never returned.
    """
    path = Path(root_or_run_dir)
    if (path / MANIFEST).is_file():
        return path
    root = _root_of(path)
    # Not LATEST: every ckpt-* with a manifest is complete (the manifest is written
    # last, after every file is fsynced), and a kill between the rename of a new
    # checkpoint and the rewrite of LATEST leaves LATEST one behind. The highest seq
    # is the newest; LATEST names the same directory for people and other tools.
    complete = _complete_checkpoints(root)
    return complete[-1][1] if complete else None


# ---------------------------------------------------------------------------
# Writing.


class StagedCheckpoint:
    """A checkpoint being written; nothing is visible until `commit`.

    ``path`` is the hidden staging directory until `commit`, then the final
    ``ckpt-<tag>`` directory. Use as a context manager: leaving the block
    without `commit` (an exception included) calls `abort`.
    """

    def __init__(self, writer: CheckpointWriter, tag: str, path: Path):
        self.writer = writer
        self.tag = tag
        self.path = path
        self._entries: dict[str, dict[str, str]] = {}  # name -> {"path", "kind"}
        self._state = "open"  # -> "committed" | "aborted"

    def __enter__(self) -> StagedCheckpoint:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._state == "open":
            self.abort()

    def _write_failed(self, what: str, err: BaseException) -> CheckpointError:
        """Abort (the staging directory goes) and say in one line what failed, and what is
        still there to resume from."""
        root = self.writer.root
        reason = _io_reason(err, root)
        self.abort()
        return CheckpointError(f"checkpoint write failed at {root / (CKPT_PREFIX + self.tag)} "
                               f"({what}): {reason}; {_previous(root)}")

    def _require_open(self, what: str) -> None:
        if self._state != "open":
            raise CheckpointError(f"{what}: checkpoint {self.tag!r} is already {self._state}")

    def _claim(self, name: str, rel: str, kind: str) -> Path:
        if name in self._entries:
            raise ValueError(f"name: {name!r} was already saved in checkpoint {self.tag!r}")
        if any(e["path"] == rel for e in self._entries.values()):
            raise ValueError(f"name: {name!r} would write {rel!r}, which another entry wrote")
        target = self.path / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        self._entries[name] = {"path": rel, "kind": kind}
        return target

    def save_state(self, name: str, obj: Any) -> None:
        """Save a nested state under `name` (file ``<name>.pt``).

        `obj`: dict/list/tuple (nested) of torch tensors (moved to CPU), numpy
        arrays or scalars of any bool/int/uint/float/complex dtype, Python int
        (any size, e.g. a numpy PCG64 state), float, str, bool, None. Anything
        else is a TypeError naming where in `obj` it sits.
        """
        self._require_open("save_state")
        _check_name(name, "name")
        encoded = _encode(obj, name)  # before claiming: a TypeError leaves no entry behind
        try:
            target = self._claim(name, name + ".pt", "state")
            torch.save(encoded, target)
        except CheckpointError:
            raise
        except (OSError, RuntimeError) as err:  # torch's stream writer raises RuntimeError
            raise self._write_failed(name + ".pt", err) from None

    def save_file(self, name: str, write: Callable[[Path], None]) -> None:
        """Let a component write its own file: ``write(path)`` must create `path`.

        The file is hashed into the manifest like any other, so `file` on the
        reader returns it only once verified.
        """
        self._require_open("save_file")
        _check_name(name, "name")
        try:
            target = self._claim(name, name, "file")
        except OSError as err:
            raise self._write_failed(name, err) from None
        try:
            write(target)
        except CheckpointError:
            del self._entries[name]
            raise
        except (OSError, RuntimeError) as err:
            del self._entries[name]
            raise self._write_failed(name, err) from None
        except BaseException:
            del self._entries[name]
            raise
        if not target.is_file():
            del self._entries[name]
            raise CheckpointError(f"save_file({name!r}): the write callable did not create the "
                                  f"regular file {target}")

    def commit(self, config: dict[str, Any] | Any, meta: dict[str, Any]) -> Path:
        """Publish the checkpoint; returns its final directory ``root/ckpt-<tag>``
        (``root/ckpt-<tag>+<seq>`` when the tag already exists).

        `config`: the run's config as plain data (`pbt.base.config.to_dict`) or the
        config dataclass; `meta`: JSON data such as counters, returned exactly
        by the reader (Python ints of any size and floats round-trip exactly;
        as in any JSON, tuples come back as lists and dict keys as str).
        Until the rename inside, a failure aborts and leaves the previous
        ``LATEST`` valid.
        """
        self._require_open("commit")
        try:
            if dataclasses.is_dataclass(config) and not isinstance(config, type):
                config = to_dict(config)
            if not isinstance(config, dict):
                raise TypeError(f"config: expected a dict or config dataclass, got "
                                f"{type(config).__name__}")
            if not isinstance(meta, dict):
                raise TypeError(f"meta: expected a dict, got {type(meta).__name__}")
            root = self.writer.root
            files = {}
            doing = "fsync of the files"  # for the message of a failed write
            for name, entry in self._entries.items():
                size, digest = _sha256_and_fsync(self.path / entry["path"])
                files[name] = {**entry, "size": size, "sha256": digest}
            # after every seq in use, a damaged directory's (in its name) included
            seqs = [s for s, _ in _complete_checkpoints(root)]
            seqs += [s for c in _checkpoint_dirs(root) if (s := _named_seq(c)) is not None]
            manifest = {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "tag": self.tag,
                "run": self.writer.run_id,
                "seq": max(seqs, default=0) + 1,
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "created_unix": time.time(),
                "config": config,
                "meta": meta,
                "files": files,
            }
            try:
                text = json.dumps(manifest, indent=1)
            except (TypeError, ValueError) as err:
                raise TypeError(f"config/meta must be JSON data: {err}") from None
            doing = MANIFEST
            with (self.path / MANIFEST).open("w") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
            for sub in sorted({(self.path / e["path"]).parent for e in self._entries.values()}):
                _fsync_dir(sub)
            _fsync_dir(self.path)
            final = root / f"{CKPT_PREFIX}{self.tag}"
            # The same tag again (a run resumed from an older checkpoint reaches a step it
            # saved before): publish under a fresh name and delete the old one only after
            # LATEST names the new one, so a kill at any instant leaves a complete checkpoint.
            superseded = [p for p in root.iterdir() if p.is_dir() and (
                p.name == final.name or p.name.startswith(final.name + SAME_TAG_SEP))]
            if superseded:
                final = root / f"{final.name}{SAME_TAG_SEP}{manifest['seq']}"
                if final.exists():  # an uncommitted leftover cannot carry this seq
                    final = root / f"{final.name}-{secrets.token_hex(4)}"
            doing = "rename into place"
            os.rename(self.path, final)
        except OSError as err:
            raise self._write_failed(doing, err) from None
        except BaseException:
            self.abort()
            raise
        _ACTIVE_STAGING.discard(self.path)
        self.path = final
        self._state = "committed"
        try:
            _fsync_dir(root)
            self.writer._publish(final)
        except OSError as err:
            # the checkpoint is complete and in place (readers take the highest seq); only
            # LATEST, the name for people, is behind
            self.writer.log(f"warning: checkpoint {final} is complete, but {root / LATEST} could "
                            f"not be updated ({_io_reason(err, root)})")
        self.writer._prune(final, superseded)
        return final

    def abort(self) -> None:
        """Drop the staged files; the checkpoints already published are untouched."""
        if self._state != "open":
            return
        self._state = "aborted"
        _ACTIVE_STAGING.discard(self.path)
        shutil.rmtree(self.path, ignore_errors=True)


class CheckpointWriter:
    """Writes checkpoints under `root` (``<logdir>/checkpoints``), keeping the newest `keep`.

    Creating a writer removes staging directories left by crashed processes
    and half-deleted old checkpoints (hidden ``.staging-*`` / ``.trash-*``).
    """

    def __init__(self, root: str | Path, keep: int = 2, log: Callable[[str], None] | None = None,
                 run_id: str | None = None):
        if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
            raise ValueError(f"keep: expected an int >= 1 (number of checkpoints kept), got {keep!r}")
        self.root = Path(root)
        self.keep = keep
        # which run the checkpoints belong to (kept in every manifest as "run"): pruning
        # deletes only checkpoints of this run, never another run's that share the root
        self.run_id = run_id
        self.log: Callable[[str], None] = log or _to_stderr
        self._warned: set[str] = set()  # damaged checkpoints already reported
        self.root.mkdir(parents=True, exist_ok=True)
        self.clean_stale()

    def clean_stale(self) -> list[Path]:
        """Delete hidden leftovers of crashed writers; returns what was deleted.

        A staging dir is stale when its process is gone, or when it belongs to
        this process but no live StagedCheckpoint owns it.
        """
        removed = []
        for child in self.root.iterdir():
            if child.name.startswith((TRASH_PREFIX, LATEST_TMP_PREFIX)):
                stale = True
            elif child.name.startswith(STAGING_PREFIX):
                parts = child.name.rsplit("-", 2)
                try:
                    pid = int(parts[-2])
                except (IndexError, ValueError):
                    pid = -1
                stale = (child not in _ACTIVE_STAGING
                         and (pid == os.getpid() or pid <= 0 or not _pid_alive(pid)))
            else:
                continue
            if not stale:
                continue
            if child.is_dir():
                shutil.rmtree(child, ignore_errors=True)
            else:
                child.unlink(missing_ok=True)
            if not child.exists():
                removed.append(child)
        return removed

    def begin(self, tag: str) -> StagedCheckpoint:
        """Start checkpoint ``ckpt-<tag>`` in a hidden staging directory under root.

        `tag`: letters, digits, '_', '-', '.' (not leading), e.g. ``step000001200``.
        A tag that already exists is superseded at commit (see the module docstring).
        """
        if not isinstance(tag, str) or not _TAG.fullmatch(tag):
            raise ValueError(f"tag: expected letters, digits, '_', '-', '.' (not leading), "
                             f"got {tag!r}")
        path = self.root / f"{STAGING_PREFIX}{tag}-{os.getpid()}-{secrets.token_hex(4)}"
        try:
            path.mkdir(parents=True)
        except OSError as err:
            raise CheckpointError(f"checkpoint write failed at {self.root / (CKPT_PREFIX + tag)}: "
                                  f"{_io_reason(err, self.root)}; {_previous(self.root)}") from None
        _ACTIVE_STAGING.add(path)
        return StagedCheckpoint(self, tag, path)

    def _publish(self, final: Path) -> None:
        tmp = self.root / f"{LATEST_TMP_PREFIX}{os.getpid()}-{secrets.token_hex(4)}"
        with tmp.open("w") as fh:
            fh.write(final.name + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.root / LATEST)
        _fsync_dir(self.root)

    def _prune(self, new: Path, superseded: Sequence[Path] = ()) -> None:
        """Delete what the complete checkpoint `new` supersedes: older checkpoints beyond
        `keep` and older ones of its tag. Only once `new` is verified complete (manifest
        read back, every file there with its size), and only intact ones (manifest readable,
        files present): a damaged checkpoint is never deleted, it is reported once."""
        problem = checkpoint_problem(new, hashes=False)
        if problem is not None:
            self.log(f"warning: the new checkpoint does not verify ({problem}); no older "
                     "checkpoint was deleted")
            return
        new_seq = read_manifest(new)["seq"]
        older = [p for s, p in _complete_checkpoints(self.root)
                 if s < new_seq and p != new and run_of(p) == self.run_id]
        doomed = [p for p in older if p in superseded]  # older ones of the same tag
        older = [p for p in older if p not in doomed]
        doomed += older[:max(len(older) - (self.keep - 1), 0)]
        for old in doomed:
            if checkpoint_problem(old, hashes=False) is None:
                self._delete(old)
        for ckpt in _checkpoint_dirs(self.root):
            if ckpt == new or ckpt.name in self._warned or not ckpt.exists():
                continue
            problem = checkpoint_problem(ckpt, hashes=False)
            if problem is not None:
                self._warned.add(ckpt.name)
                self.log(f"warning: {problem}; this damaged checkpoint is left in place (never "
                         "pruned): repair or delete it yourself")

    def _delete(self, ckpt: Path) -> None:
        """Delete an old checkpoint (`_prune` decides which)."""
        # Rename first so no ckpt-* directory is ever half deleted.
        trash = self.root / f"{TRASH_PREFIX}{ckpt.name}-{secrets.token_hex(4)}"
        try:
            os.rename(ckpt, trash)
        except OSError:
            return
        shutil.rmtree(trash, ignore_errors=True)

    def checkpoints(self) -> list[Path]:
        """Complete checkpoints under root, oldest first."""
        return [p for _, p in _complete_checkpoints(self.root)]


# ---------------------------------------------------------------------------
# Reading.


def _get_dotted(data: Any, dotted: str) -> Any:
    node = data
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return _ABSENT
        node = node[part]
    return node


class _Absent:
    def __repr__(self) -> str:
        return "<absent>"


_ABSENT = _Absent()


def _ignored(key: str, ignore: Sequence[str]) -> bool:
    for pattern in ignore:
        stem = pattern.rstrip(".")
        if key == stem or key.startswith(stem + "."):
            return True
    return False


class CheckpointReader:
    """A verified checkpoint: every file matched its manifest size and sha256.

    ``path`` is the checkpoint directory, ``config`` the config it was made
    with, ``meta`` the counters the driver stored, ``tag``, ``seq`` and
    ``created`` describe it, ``names`` lists what it holds.
    """

    def __init__(self, path: Path, manifest: dict[str, Any]):
        self.path = path
        self.manifest = manifest
        self.config: dict[str, Any] = manifest["config"]
        self.meta: dict[str, Any] = manifest["meta"]
        self.tag: str = manifest.get("tag", "")
        self.seq: int = manifest["seq"]
        self.created: str = manifest.get("created", "")
        self.names: list[str] = sorted(manifest["files"])

    def _entry(self, name: str) -> dict[str, Any]:
        try:
            return self.manifest["files"][name]
        except KeyError:
            raise CheckpointError(f"checkpoint {self.path}: holds no entry {name!r}; it holds "
                                  f"{', '.join(self.names) or 'nothing'}") from None

    def file(self, name: str) -> Path:
        """Verified path of entry `name` (for components that read their own file)."""
        return self.path / self._entry(name)["path"]

    def load_state(self, name: str, map_location: str | torch.device | None = "cpu") -> Any:
        """The state saved with ``save_state(name, ...)``, numpy arrays restored.

        Loaded with ``torch.load(weights_only=True)``: a file holding any other
        pickled object is refused with a CheckpointError naming the file.
        """
        entry = self._entry(name)
        if entry["kind"] != "state":
            raise CheckpointError(f"checkpoint {self.path}: entry {name!r} was written by "
                                  "save_file, not save_state; read it via file()")
        path = self.path / entry["path"]
        try:
            raw = torch.load(path, map_location=map_location, weights_only=True)
        except Exception as err:  # torch raises UnpicklingError / RuntimeError variants
            first = first_line(err)
            raise CheckpointError(
                f"checkpoint {self.path}: file {entry['path']!r} cannot be loaded safely with "
                f"torch.load(weights_only=True): {type(err).__name__}: {first}. The file holds "
                "something other than tensors and plain containers (it was not written by "
                "save_state, or it was tampered with)") from None
        return _decode(raw)


def _verify_files(ckpt: Path, manifest: dict[str, Any], hashes: bool = True) -> None:
    """Every manifest entry is a regular file inside `ckpt` with its recorded size (and,
    with `hashes`, its recorded sha256); one CheckpointError lists every problem."""
    problems = []
    for name, entry in sorted(manifest["files"].items()):
        rel = entry["path"]
        target = ckpt / rel
        if not _confined(ckpt, rel):
            problems.append(f"entry {name!r}: {rel!r} resolves to {os.path.realpath(target)}, "
                            "outside the checkpoint directory (a symlink pointing out)")
            continue
        if not target.is_file():
            problems.append(f"file {rel!r} is missing")
            continue
        size = target.stat().st_size
        if size < entry["size"]:
            problems.append(f"file {rel!r} is truncated: {size} bytes, the manifest says "
                            f"{entry['size']}")
        elif size > entry["size"]:
            problems.append(f"file {rel!r} is larger than written: {size} bytes, the manifest "
                            f"says {entry['size']}")
        elif hashes and _sha256(target) != entry["sha256"]:
            problems.append(f"file {rel!r} is corrupted: its sha256 does not match the manifest")
    if problems:
        raise CheckpointError(f"checkpoint {ckpt}: " + "; ".join(problems))


def _with_defaults(stored: Any, defaults: Any) -> Any:
    """`stored` with the keys it lacks taken from `defaults` (nested mappings merged)."""
    if not (isinstance(stored, dict) and isinstance(defaults, dict)):
        return stored
    out = {k: _with_defaults(v, defaults.get(k)) for k, v in stored.items()}
    for k, v in defaults.items():
        out.setdefault(k, v)
    return out


def open_checkpoint(path: str | Path, expected_config: dict[str, Any] | Any | None = None,
                    ignore: Sequence[str] = (), defaults: dict[str, Any] | None = None,
                    verify_files: bool = True) -> CheckpointReader:
    """Open and verify a checkpoint; raises one CheckpointError naming the cause.

    `path`: a checkpoint directory, the checkpoints root, or the run's logdir
    (the latter two open the latest checkpoint). Checks the manifest, every
    file's size and sha256, and, when `expected_config` (plain data or the
    config dataclass) is given, that the checkpoint's config equals it except
    for the dotted keys in `ignore` (an entry ``"logging."`` or ``"logging"``
    ignores the whole section). `defaults` (plain data, e.g. the config dataclass's
    defaults): values of keys the stored config lacks, filled in before comparing, so a
    key added to the config after the checkpoint was written compares as its default.
    `verify_files=False` skips the size and sha256 checks of a checkpoint that
    `resume_checkpoint(..., hashes=True)` has just verified.
    """
    if isinstance(ignore, str):
        raise TypeError(f"ignore: expected a sequence of dotted keys, got the str {ignore!r}")
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"checkpoint path {p} does not exist")
    if (p / MANIFEST).exists() or p.name.startswith(CKPT_PREFIX):
        ckpt = p
    else:
        found = latest_checkpoint(p)
        if found is None:
            raise CheckpointError(f"no complete checkpoint under {p} (looked for {p}/{MANIFEST}, "
                                  f"{_root_of(p)}/{LATEST} and {_root_of(p)}/{CKPT_PREFIX}*)")
        ckpt = found
    manifest = read_manifest(ckpt)
    if verify_files:
        _verify_files(ckpt, manifest)
    if expected_config is not None:
        if dataclasses.is_dataclass(expected_config) and not isinstance(expected_config, type):
            expected_config = to_dict(expected_config)
        # Through JSON like the stored copy, so tuples equal lists and int keys equal str keys.
        now = json.loads(json.dumps(expected_config))
        stored = _with_defaults(manifest["config"], json.loads(json.dumps(defaults or {})))
        diffs = [k for k in config_diff(stored, now) if not _ignored(k, ignore)]
        if diffs:
            parts = [f"{k}: {_get_dotted(stored, k)!r} (checkpoint) vs {_get_dotted(now, k)!r} (now)"
                     if k != "<root>" else f"<root>: {stored!r} (checkpoint) vs {now!r} (now)"
                     for k in diffs]
            raise CheckpointError(f"checkpoint {ckpt} was made with a different config: "
                                  + "; ".join(parts))
    return CheckpointReader(ckpt, manifest)


# ---------------------------------------------------------------------------
# What a resume may continue from.


def checkpoint_problem(ckpt: str | Path, hashes: bool = True) -> str | None:
    """None when `ckpt` is an intact checkpoint, else one line saying what is wrong.

    Intact: the manifest parses, every entry stays inside the directory, and every file
    has its recorded size and (with `hashes`) its recorded sha256.
    """
    ckpt = Path(ckpt)
    try:
        _verify_files(ckpt, read_manifest(ckpt), hashes)
    except CheckpointError as err:
        return str(err)
    except OSError as err:
        return f"checkpoint {ckpt}: cannot be read ({_io_reason(err, ckpt.parent)})"
    return None


def _latest_named(root: Path) -> Path | None:
    """The directory ``root/LATEST`` names (it may be gone), or None without a usable LATEST."""
    try:
        name = (root / LATEST).read_text().strip()
    except (OSError, UnicodeDecodeError):
        return None
    if not name.startswith(CKPT_PREFIX) or name != Path(name).name:
        return None
    return root / name


def _newest_dir(root: Path) -> Path | None:
    """The newest checkpoint directory under root, damaged or not (even a deleted one that
    LATEST still names), or None when there has never been one.

    LATEST is rewritten after every commit, so it names the newest unless a kill came
    between a commit's rename and that rewrite (then a complete checkpoint has a higher
    seq). Without a usable LATEST, a damaged directory whose name sorts after the newest
    complete checkpoint is the newest.
    """
    complete = _complete_checkpoints(root)
    named = _latest_named(root)
    if named is not None:
        seq = _seq_or_none(named)
        if seq is None:
            return named  # damaged or gone: refused, never silently replaced by an older one
        return complete[-1][1] if complete and complete[-1][0] > seq else named
    dirs = _checkpoint_dirs(root)
    if not complete:
        return dirs[-1] if dirs else None
    newest = complete[-1][1]
    later = [d for d in dirs if _name_order(d) > _name_order(newest) and _seq_or_none(d) is None]
    return later[-1] if later else newest


def intact_older(ckpt: str | Path) -> Path | None:
    """The newest fully verified checkpoint beside `ckpt` that is older than it, or None.

    Older: a lower seq; for a damaged `ckpt` without a readable seq, every other checkpoint
    when it is the newest of its root, else those before it in name order.
    """
    ckpt = Path(ckpt)
    root = ckpt.parent
    seq = _seq_or_none(ckpt) if ckpt.is_dir() else None
    complete = _complete_checkpoints(root)
    if seq is None and ckpt != _newest_dir(root):
        candidates = [p for _, p in complete if _name_order(p) < _name_order(ckpt)]
    else:
        candidates = [p for s, p in complete if seq is None or s < seq]
    for other in reversed(candidates):
        if other != ckpt and checkpoint_problem(other) is None:
            return other
    return None


def resume_hint(ckpt: str | Path) -> str:
    """The end of a refusal of `ckpt`: the intact older checkpoint a resume can name."""
    older = intact_older(ckpt)
    if older is None:
        return "; there is no intact older checkpoint to resume from"
    return f"; the newest intact older checkpoint is {older}: resume from it with --resume {older}"


def resume_checkpoint(path: str | Path, hashes: bool = False) -> Path:
    """The checkpoint a resume of `path` continues from; never an older one in silence.

    `path`: a checkpoint directory (used as is), or a run directory or checkpoints root
    (its newest checkpoint, see `_newest_dir`). When that checkpoint is damaged (manifest
    missing or garbled, an entry pointing outside it, a file missing or of the wrong size,
    and with `hashes` a wrong sha256) the CheckpointError names it and the newest intact
    older checkpoint, which the user may resume explicitly.
    """
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"checkpoint path {p} does not exist")
    newest: Path | None
    if (p / MANIFEST).exists() or p.name.startswith(CKPT_PREFIX):
        newest = p
    else:
        root = _root_of(p)
        newest = _newest_dir(root)
        if newest is None:
            raise CheckpointError(f"no complete checkpoint under {p} (looked for {p}/{MANIFEST}, "
                                  f"{root}/{LATEST} and {root}/{CKPT_PREFIX}*)")
        if not newest.exists():
            raise CheckpointError(f"checkpoint {newest}, the newest one ({root / LATEST} names it), "
                                  f"is missing{resume_hint(newest)}")
    problem = checkpoint_problem(newest, hashes)
    if problem is not None:
        raise CheckpointError(problem + resume_hint(newest))
    return newest


# ---------------------------------------------------------------------------
# One run at a time in a run directory.

LOCK_FILE = layout.LOCK_FILE


class RunDirInUse(CheckpointError):
    """Another run holds the run directory's lock."""


def _holder_pid(fd: int) -> str:
    try:
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
    except OSError:
        return "unknown"
    return text if text.isdigit() else "unknown"


class RunDirLock:
    """An exclusive ``flock`` on ``<run_dir>/.lock``, which holds the holder's pid.

    flock belongs to an open file description, so a second lock of the same directory
    fails even in the same process. `release` (also on leaving a ``with`` block, or when
    the object is collected) deletes the file and drops the lock; a process that dies
    drops it with its descriptors.
    """

    def __init__(self, run_dir: str | Path):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_FILE
        self._fd: int | None = None
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                pid = _holder_pid(fd)
                os.close(fd)
                raise RunDirInUse(f"run directory {self.run_dir} is in use by another run "
                                  f"(pid {pid})") from None
            except BaseException:
                os.close(fd)
                raise
            # the previous holder may have deleted the file on release between our open and
            # our lock: then we hold an orphan and must lock the file now at the path
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        self._fd = fd
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Delete the lock file and drop the lock (idempotent)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            if os.path.samestat(os.fstat(fd), os.stat(self.path)):
                os.unlink(self.path)  # while still locked: nobody locks the dying file
        except OSError:
            pass
        os.close(fd)

    def __enter__(self) -> RunDirLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()


def run_dir_holder(run_dir: str | Path) -> str | None:
    """The pid (as text, or "unknown") of a run holding `run_dir`'s lock; None when it is
    free. Creates and changes nothing."""
    try:
        fd = os.open(Path(run_dir) / LOCK_FILE, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return _holder_pid(fd)
    finally:
        os.close(fd)  # also drops the shared lock the probe took
    return None
