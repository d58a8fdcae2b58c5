"""Reading a checkpoint (`open_checkpoint`: the manifest, every file's size and sha256, the
stored config against the run's) and choosing what a resume continues from
(`resume_checkpoint`: the newest, refused in one line when damaged)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Sequence

import torch

from pbt.base.config import config_diff, first_line, to_dict
from pbt.checkpoint_format import (
    CKPT_PREFIX,
    LATEST,
    MANIFEST,
    CheckpointError,
    _checkpoint_dirs,
    _complete_checkpoints,
    _confined,
    _decode,
    _io_reason,
    _name_order,
    _root_of,
    _seq_or_none,
    _sha256,
    latest_checkpoint,
    read_manifest,
)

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


