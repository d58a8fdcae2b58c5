"""One run at a time in a run directory: the ``.lock`` file held with ``flock`` for the run's
lifetime (`RunDirLock`), and who holds it (`run_dir_holder`)."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from pbt.base import layout
from pbt.checkpoint_format import (
    CheckpointError,
)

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
