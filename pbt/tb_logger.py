"""TensorBoard writer: one events tree per run, written by one process.

In the Ray runtime a single logger actor owns the writer so that every
component's metrics land in the same run directory without file contention;
in serial mode the runner holds it directly.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import sys
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Mapping

import numpy as np

from pbt.base.config import first_line


class TBWriteError(RuntimeError):
    """The events could not be written (a full disk, the directory gone): one line naming the
    directory and the reason. Raised once; the logger writes nothing after it."""


class TBLogger:
    """Thin wrapper over `torch.utils.tensorboard.SummaryWriter`.

    Non-finite or non-numeric values are skipped (and counted) rather than
    raising, so a NaN in one metric never kills a long run's logging.

    A failed write (the writer's thread reports it at the next call) turns the logger off:
    with ``on_error="raise"`` the call raises one `TBWriteError` (the serial runner then
    writes a checkpoint and stops), with ``"warn"`` it prints one line to stderr and the run
    goes on without TensorBoard (the Ray logger actor, whose calls nobody waits on).
    `failed` holds the reason from then on.
    """

    def __init__(self, logdir: str | Path, flush_secs: int = 10,
                 on_error: Literal["raise", "warn"] = "raise",
                 warn: Callable[[str], None] | None = None):
        from torch.utils.tensorboard import SummaryWriter

        self.logdir = Path(logdir)
        self.on_error = on_error
        self._warn = warn or (lambda m: print(m, file=sys.stderr, flush=True))
        self.failed: str | None = None
        self.skipped = 0
        with self._guard():
            self.logdir.mkdir(parents=True, exist_ok=True)
            self._writer = SummaryWriter(log_dir=str(self.logdir), flush_secs=flush_secs)

    @contextlib.contextmanager
    def _guard(self) -> Iterator[None]:
        try:
            yield
        except (OSError, RuntimeError) as err:  # the async writer re-raises its thread's error
            reason = os.strerror(err.errno) if isinstance(err, OSError) and err.errno else (
                first_line(err))
            self.failed = reason
            message = f"TensorBoard events could not be written to {self.logdir}: {reason}"
            if self.on_error == "raise":
                raise TBWriteError(message) from None
            self._warn(f"warning: {message}; the run goes on without TensorBoard")

    def scalars(self, step: int, values: Mapping[str, Any]) -> None:
        if self.failed is not None:
            return
        with self._guard():
            for tag, value in values.items():
                try:
                    v = float(value)
                except (TypeError, ValueError):
                    self.skipped += 1
                    continue
                if not math.isfinite(v):
                    self.skipped += 1
                    continue
                self._writer.add_scalar(tag, v, global_step=int(step))

    def image(self, tag: str, step: int, image: np.ndarray | bytes) -> None:
        """`image`: [H, W, 3|4] uint8 array or PNG bytes."""
        if self.failed is not None:
            return
        if isinstance(image, (bytes, bytearray)):
            import matplotlib.image as mpimg

            image = mpimg.imread(io.BytesIO(image), format="png")
            image = (np.asarray(image)[..., :3] * 255).astype(np.uint8)
        with self._guard():
            self._writer.add_image(tag, np.asarray(image)[..., :3], global_step=int(step),
                                   dataformats="HWC")

    def text(self, tag: str, step: int, text: str) -> None:
        if self.failed is not None:
            return
        with self._guard():
            self._writer.add_text(tag, text, global_step=int(step))

    def flush(self) -> None:
        if self.failed is not None:
            return
        with self._guard():
            self._writer.flush()

    def close(self) -> None:
        """Flush and close; after a failure (or when closing fails) nothing more is raised."""
        if self.failed is not None or not hasattr(self, "_writer"):
            with contextlib.suppress(Exception):
                self._writer.close()
            return
        try:
            self._writer.flush()
            self._writer.close()
        except (OSError, RuntimeError) as err:  # on the way out: said, never raised
            self.failed = first_line(err)
            self._warn(f"warning: the last TensorBoard events could not be written to "
                       f"{self.logdir}: {self.failed}")


def read_scalars(logdir: str | Path) -> dict[str, list[tuple[int, float]]]:
    """All scalar series under `logdir`, read with TensorBoard's own EventAccumulator."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def read_image_tags(logdir: str | Path) -> list[str]:
    """Image tags under `logdir` (EventAccumulator)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(logdir), size_guidance={"images": 0})
    acc.Reload()
    return list(acc.Tags()["images"])
