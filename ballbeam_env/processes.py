"""Signals around the project's commands and their child processes (no project imports).

- :func:`sigterm_as_interrupt`: while a command runs, SIGTERM raises :class:`KeyboardInterrupt`
  in the main thread, so that ``kill PID`` (a job scheduler's stop, ``timeout``) stops it as
  Ctrl-C does: ``evaluate.py`` stores the finished runs, ``train.py`` checkpoints;
- :func:`sigint_ignored`: child processes started inside it begin with SIGINT ignored (an
  ignored signal stays ignored across ``exec``), so that a Ctrl-C to the process group, while a
  child is still importing, reaches only the parent, which stops its children in order.

Used by ``ballbeam_eval`` and ``ballbeam_train`` alike (neither may import the other).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any

__all__ = ["sigint_ignored", "sigterm_as_interrupt"]


def _on_sigterm(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt("SIGTERM")


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Handle SIGTERM as Ctrl-C (raise :class:`KeyboardInterrupt`) inside the block.

    Only the main thread can set signal handlers; elsewhere the block runs unchanged. The
    previous handler is back on leaving.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@contextlib.contextmanager
def sigint_ignored() -> Iterator[None]:
    """Ignore SIGINT in this process while child processes are started inside the block: they
    start with it ignored, and this process's own handler is back as soon as they exist."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
