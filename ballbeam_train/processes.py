"""Signals of ``train.py``'s studies: :class:`InterruptGate`, signals that interrupt only inside
:meth:`InterruptGate.open` blocks (a study's training), and are otherwise noted for the caller to
stop at its next clean point (never inside a database commit).

SIGTERM as Ctrl-C, child processes started with SIGINT ignored and workers that die with their
parent are :mod:`ballbeam_env.processes`', shared with the evaluation (this package does not
import ``ballbeam_eval``: layers).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any

__all__ = ["InterruptGate"]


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
