"""Writing a checkpoint (a staging directory, fsynced, renamed into place, ``LATEST`` replaced)
and pruning the older ones of the same run (`pbt.checkpoint`'s docstring: why it survives a
crash at any instant)."""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
import shutil
import time
from pathlib import Path
from types import TracebackType
from typing import Any, Callable, Sequence

import torch

from pbt.base.config import to_dict
from pbt.checkpoint_format import (
    _TAG,
    CKPT_PREFIX,
    FORMAT,
    FORMAT_VERSION,
    LATEST,
    LATEST_TMP_PREFIX,
    MANIFEST,
    SAME_TAG_SEP,
    STAGING_PREFIX,
    TRASH_PREFIX,
    CheckpointError,
    _check_name,
    _checkpoint_dirs,
    _complete_checkpoints,
    _encode,
    _fsync_dir,
    _io_reason,
    _named_seq,
    _pid_alive,
    _previous,
    _sha256_and_fsync,
    _to_stderr,
    read_manifest,
    run_of,
)
from pbt.checkpoint_read import checkpoint_problem

# Staging directories owned by live StagedCheckpoints of this process: cleanup
# of stale staging dirs must not delete them.
_ACTIVE_STAGING: set[Path] = set()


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


