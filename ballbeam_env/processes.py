"""Signals around the project's commands and their child processes (no project imports).

- :func:`sigterm_as_interrupt`: while a command runs, SIGTERM raises :class:`KeyboardInterrupt`
  in the main thread, so that ``kill PID`` (a job scheduler's stop, ``timeout``) stops it as
  Ctrl-C does: ``evaluate.py`` stores the finished runs, ``train.py`` checkpoints;
- :func:`sigint_ignored`: child processes started inside it begin with SIGINT ignored (an
  ignored signal stays ignored across ``exec``), so that a Ctrl-C to the process group, while a
  child is still importing, reaches only the parent, which stops its children in order;
- :func:`die_with_parent`: a child process ends (exit code :data:`EXIT_PARENT_GONE`) when its
  parent is gone, even when the parent was killed with SIGKILL: ``PR_SET_PDEATHSIG`` on Linux,
  and a thread that watches the parent's pid (``parent_pid``) or a *lifeline* pipe whose only
  write end the parent holds (``lifeline``: the evaluation's worker pool).

Used by ``ballbeam_eval`` and ``ballbeam_train`` alike (neither may import the other).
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
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from multiprocessing.connection import Connection

__all__ = ["EXIT_PARENT_GONE", "die_with_parent", "sigint_ignored", "sigterm_as_interrupt"]

EXIT_PARENT_GONE = 70  # a child's exit code when it ends because its parent is gone
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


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


def die_with_parent(
    parent_pid: int | None = None, *, lifeline: Connection | None = None, poll: float = 0.5
) -> None:
    """End this process (exit code :data:`EXIT_PARENT_GONE`) when its parent is gone.

    On Linux ``PR_SET_PDEATHSIG`` has the kernel send SIGKILL when the process that forked this
    one ends (for a pool's worker, its fork server). Daemon threads watch the parent as well,
    for other systems and for a parent that died before the signal was set.

    Parameters
    ----------
    parent_pid : int or None
        For a process the parent started itself (``spawn``): a thread polls ``os.getppid()``,
        which changes when the parent dies, every ``poll`` seconds (and this process ends at
        once if it already has).
    lifeline : multiprocessing.connection.Connection or None
        The read end of a pipe whose write end only the parent holds: a thread waits on it,
        and EOF (or a broken pipe) means the parent is gone.
    poll : float
        Seconds between two looks at ``os.getppid()``.
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: the watch threads alone
            pass
    if parent_pid is not None:
        if os.getppid() != parent_pid:  # the parent died before this process got here
            os._exit(EXIT_PARENT_GONE)

        def watch_pid() -> None:
            while os.getppid() == parent_pid:
                time.sleep(poll)
            os._exit(EXIT_PARENT_GONE)

        threading.Thread(target=watch_pid, name="ballbeam-parent-watch", daemon=True).start()
    if lifeline is None:
        return

    def watch_lifeline() -> None:
        try:
            lifeline.recv()  # nothing is ever sent: returns (EOFError) when the parent is gone
        except BaseException:  # noqa: BLE001 - EOF or a broken pipe: the same news
            pass
        os._exit(EXIT_PARENT_GONE)

    threading.Thread(target=watch_lifeline, name="ballbeam-lifeline", daemon=True).start()
