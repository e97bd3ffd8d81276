"""Process-level safety of the rig backend: SIGINT/SIGTERM handlers and closing at interpreter exit."""

from __future__ import annotations

import atexit
import signal
import sys
import threading
import weakref
from collections.abc import Callable
from typing import Any

from ballbeam_env.backends.rig_errors import SignalStop

__all__ = ["SignalGuard", "register_for_exit", "unregister_for_exit", "close_all_at_exit"]


class SignalGuard:
    """Catches SIGINT and SIGTERM while a run is in progress (main thread only).

    The first signal calls ``on_first`` (which writes 0 V when that is safe) and sets
    :attr:`received`; the run stops at the backend's next :meth:`check`. Nothing is raised from
    the handler itself, so a handler cannot break a frame on the link in half. A second signal
    restores the old handlers and raises ``KeyboardInterrupt`` at once.
    """

    def __init__(self, on_first: Callable[[str], None]):
        self._on_first = on_first
        self.received: str | None = None  # "SIGINT"/"SIGTERM" once received
        self._old: dict[int, Any] = {}

    def install(self) -> None:
        if self._old or threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except (ValueError, OSError):  # not the main thread of the main interpreter
                pass

    def restore(self) -> None:
        for sig, old in self._old.items():
            try:
                signal.signal(sig, old if old is not None else signal.SIG_DFL)
            except (ValueError, OSError):
                pass
        self._old = {}

    def check(self) -> None:
        """Raise :class:`SignalStop` if a signal was received."""
        if self.received is not None:
            raise SignalStop(self.received)

    def _handle(self, signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        if self.received is not None:  # a second signal: give up on a clean stop
            self.restore()
            raise KeyboardInterrupt(f"{name} received twice")
        self.received = name
        self._on_first(name)
        print(
            f"rig: {name} received: 0 V written; the run stops at its next step "
            "(send it again to force the exit)",
            file=sys.stderr,
        )


_LIVE: weakref.WeakSet[Any] = weakref.WeakSet()


def register_for_exit(backend: Any) -> None:
    """Close ``backend`` (0 V) at interpreter exit unless it was closed before."""
    _LIVE.add(backend)


def unregister_for_exit(backend: Any) -> None:
    _LIVE.discard(backend)


def close_all_at_exit() -> None:
    """Close every registered backend; run by ``atexit``."""
    for backend in list(_LIVE):
        try:
            backend.close()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass


atexit.register(close_all_at_exit)
