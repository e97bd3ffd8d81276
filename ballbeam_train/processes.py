"""Signals and child processes of ``train.py``: SIGTERM as Ctrl-C, and workers that die with their parent.

- :func:`sigterm_as_interrupt` (from :mod:`ballbeam_env.processes`, shared with the evaluation): while a command runs, SIGTERM raises :class:`KeyboardInterrupt`
  in the main thread, so that ``kill PID`` (a job scheduler's stop, ``timeout``) checkpoints a
  run as Ctrl-C does instead of losing it;
- :func:`sigint_ignored` (from the same module): child processes started inside it begin with SIGINT ignored (an
  ignored signal stays ignored across ``exec``), so that a Ctrl-C to the process group reaches
  only the parent, which stops its children in order;
- :class:`InterruptGate`: signals that interrupt only inside :meth:`InterruptGate.open` blocks
  (a study's training), and are otherwise noted for the caller to stop at its next clean point
  (never inside a database commit);
- :func:`die_with_parent`: a worker process ends when its parent is gone, even when the parent
  was killed with SIGKILL (``PR_SET_PDEATHSIG`` on Linux, and a thread that watches the parent's
  pid everywhere).

The evaluation side has its own pool with a lifeline; this package does not import it (layers).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

from ballbeam_env.processes import sigint_ignored, sigterm_as_interrupt

__all__ = ["sigterm_as_interrupt", "sigint_ignored", "die_with_parent", "InterruptGate", "EXIT_PARENT_GONE"]

EXIT_PARENT_GONE = 70  # a worker's exit code when it ends because its parent is gone
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent_pid: int, poll: float = 0.5) -> None:
    """End this process (exit code :data:`EXIT_PARENT_GONE`) when the process ``parent_pid`` that
    started it is gone.

    On Linux ``PR_SET_PDEATHSIG`` has the kernel send SIGKILL when the parent ends; a daemon
    thread also polls ``os.getppid()`` (which changes when the parent dies) every ``poll``
    seconds, for other systems and for a parent that died before the signal was set.
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: the watch thread alone
            pass
    if os.getppid() != parent_pid:  # the parent died before this process got here
        os._exit(EXIT_PARENT_GONE)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll)
        os._exit(EXIT_PARENT_GONE)

    threading.Thread(target=watch, name="ballbeam-train-parent-watch", daemon=True).start()


class InterruptGate:
    """Signals (SIGINT, SIGTERM) that raise :class:`KeyboardInterrupt` only where that is safe.

    While :meth:`installed`, a signal sets :attr:`requested`; inside an :meth:`open` block it
    also raises :class:`KeyboardInterrupt` at once (once: the gate then closes, so that the
    interrupted code can save its checkpoint). Inside :meth:`held` (a storage write within the
    open block) the signal waits until the write is done. Outside open blocks (a study's
    bookkeeping in its database) nothing is raised; the caller checks :attr:`requested`.
    """

    def __init__(self) -> None:
        self.requested = False
        self._open = False

    def _handler(self, signum: int, frame: Any) -> None:
        self.requested = True
        if self._open:
            self._open = False
            raise KeyboardInterrupt(signal.Signals(signum).name)

    @contextlib.contextmanager
    def installed(self, signals: tuple[int, ...]) -> Iterator[InterruptGate]:
        """This gate as the handler of ``signals`` inside the block (main thread only; elsewhere
        the signals keep their handlers and the gate never opens)."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        old = {sig: signal.signal(sig, self._handler) for sig in signals}
        try:
            yield self
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)

    @contextlib.contextmanager
    def open(self) -> Iterator[None]:
        """Inside the block a signal raises :class:`KeyboardInterrupt` (at once if one came before)."""
        if self.requested:
            raise KeyboardInterrupt("interrupted")
        self._open = True
        try:
            yield
        finally:
            self._open = False

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """Within an open block: a signal during this block is raised when it ends."""
        was, self._open = self._open, False
        try:
            yield
        finally:
            self._open = was
        if was and self.requested:
            self._open = False
            raise KeyboardInterrupt("interrupted")
