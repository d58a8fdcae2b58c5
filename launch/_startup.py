"""Imported first by `launch/hanabi_pool.py`: Ctrl-C while the imports load is one line.

Loading torch, numpy and Ray takes seconds, and a KeyboardInterrupt raised inside an import
prints a long traceback through the import machinery. While the training CLI runs as a
script and has not reached `main` yet, nothing has been read or written, so a Ctrl-C there
ends the process at once with one line (`quiet_until_main` ... `main_started`). Imported
any other way (tests, other scripts) this module changes nothing.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path
from typing import Any

_installed = False


def _quit(signum: int, frame: Any) -> None:
    os.write(2, b"interrupted while starting: nothing was read or written\n")
    os._exit(128 + signum)


def main_started() -> None:
    """`main` is running: Ctrl-C is a KeyboardInterrupt again (main handles it)."""
    global _installed
    if _installed and signal.getsignal(signal.SIGINT) is _quit:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    _installed = False


def _quiet_until_main() -> None:
    global _installed
    script = getattr(sys.modules.get("__main__"), "__file__", None) or ""
    if Path(script).name == "hanabi_pool.py" and Path(script).resolve().parent == Path(__file__).resolve().parent:
        signal.signal(signal.SIGINT, _quit)
        _installed = True


_quiet_until_main()
