"""Atomic, pickle-free save/load of flat state dicts (numpy arrays and python scalars) as .npz.

`save_state` writes to a temporary file in the destination's directory,
fsyncs it, then `os.replace`s it over the destination, so a crash mid-write
leaves either the old file or the new one, never a torn one. `load_state`
reads every member with ``allow_pickle=False`` (no code runs on load) and
turns zip/CRC/format failures into `StateFileError` naming the file.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np


class StateFileError(ValueError):
    """A state file is missing pieces, truncated, corrupted or not a state file."""


def save_state(path: str | os.PathLike, state: dict[str, Any], compress: bool = False) -> None:
    """Write flat `state` (str keys; numpy arrays, python scalars, str) to `path` atomically.

    Object arrays are refused: they would need pickle to load.
    `compress` uses zlib (smaller, much slower for large buffers).
    """
    path = Path(path)
    arrays = {}
    for key, value in state.items():
        arr = np.asarray(value)
        if arr.dtype == object:
            raise TypeError(f"save_state: state[{key!r}] is an object array "
                            f"({type(value).__name__}); only numeric/bool/str data can be saved")
        arrays[key] = arr
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "wb") as fh:
            # allow_pickle named, so that no state key can be taken for it (object arrays
            # were refused above, so it changes nothing in the file)
            if compress:
                np.savez_compressed(fh, allow_pickle=False, **arrays)
            else:
                np.savez(fh, allow_pickle=False, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:  # make the rename itself durable; not possible on every platform
        dfd = os.open(path.parent or ".", os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def load_state(path: str | os.PathLike) -> dict[str, Any]:
    """Read a file written by `save_state`; 0-d arrays come back as python scalars."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"load_state: no such file: {path}")
    try:
        with np.load(path, allow_pickle=False) as npz:
            out: dict[str, Any] = {}
            for key in npz.files:
                arr = npz[key]  # reads the member; zipfile checks its CRC-32 at the end
                out[key] = arr.item() if arr.ndim == 0 else arr
    except (zipfile.BadZipFile, EOFError, ValueError, OSError, KeyError) as err:
        raise StateFileError(f"{path}: truncated or corrupted state file "
                             f"({type(err).__name__}: {err})") from err
    return out
