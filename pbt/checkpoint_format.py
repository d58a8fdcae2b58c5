"""The checkpoint format (`pbt.checkpoint`'s docstring has the whole picture): the on-disk names,
the encoding of states into what ``torch.load(weights_only=True)`` reads back, the manifest,
the file-system helpers, and how the complete checkpoints of a root are found and ordered."""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import os
import re
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pbt.base import layout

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


