"""The real-time side of the rig loop: waiting for a tick, timing statistics, SCHED_FIFO priority."""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["Clock", "SYSTEM_CLOCK", "wait_until", "TickStats", "RealtimePriority"]


class Clock:
    """The loop's clock: :meth:`now` (s, monotonic) and :meth:`sleep`. Tests pass a simulated one."""

    def now(self) -> float:
        return time.perf_counter()

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)


SYSTEM_CLOCK = Clock()


def wait_until(
    tick: float, spin: float, check: Callable[[], None] = lambda: None, clock: Clock = SYSTEM_CLOCK
) -> None:
    """Sleep until ``spin`` s before ``tick`` (a ``clock.now()`` time), call ``check``, then
    busy-wait to ``tick``: a sleeping process may wake late, a spinning one does not."""
    remaining = tick - clock.now()
    if remaining > spin:
        clock.sleep(remaining - spin)
    check()
    while clock.now() < tick:
        pass


class TickStats:
    """Lateness, deadline misses and read round trips of one run's ticks.

    Parameters
    ----------
    dt : float
        Control period, s.
    deadline_tolerance : float
        A tick sampled later than this after its scheduled time is a deadline miss, s.
    """

    def __init__(self, dt: float, deadline_tolerance: float):
        self.dt = dt
        self.tolerance = deadline_tolerance
        self.reset(0.0)

    def reset(self, t0: float) -> None:
        """Start a new run whose tick 0 is at ``t0`` (``perf_counter`` time, s)."""
        self.t0 = t0
        self.n = 0
        self.misses = 0
        self.miss_now = 0  # 1 if the last tick was a miss
        self.late = 0.0  # lateness of the last tick, s
        self.max_late = 0.0
        self.last_rtt = 0.0  # read round trip of the last tick, s
        self.lates: list[float] = []
        self.rtts: list[float] = []
        self.clipped = 0  # voltages clipped to the rig's limit
        self.last_read = 0.0

    def account(self, k: int, late: float, rtt: float) -> None:
        """Record tick ``k``, sampled ``late`` s after schedule, whose read took ``rtt`` s."""
        self.n += 1
        self.late = late
        self.last_rtt = rtt
        self.lates.append(late)
        self.rtts.append(rtt)
        self.max_late = max(self.max_late, late)
        self.last_read = self.t0 + k * self.dt + late
        self.miss_now = int(late > self.tolerance)
        self.misses += self.miss_now

    def summary(self) -> dict[str, Any]:
        """Ticks, duration, misses, lateness and round-trip statistics (s)."""
        n = self.n
        late = np.asarray(self.lates) if self.lates else np.zeros(1)
        rtt = np.asarray(self.rtts) if self.rtts else np.zeros(1)
        return {
            "ticks": n,
            "duration": (self.last_read - self.t0) if n else 0.0,
            "deadline_misses": self.misses,
            "miss_fraction": self.misses / n if n else 0.0,
            "lateness_mean": float(late.mean()),
            "lateness_std": float(late.std()),
            "lateness_p99": float(np.quantile(late, 0.99)),
            "lateness_max": float(late.max()),
            "round_trip_mean": float(rtt.mean()),
            "round_trip_max": float(rtt.max()),
            "voltage_clipped": self.clipped,
        }


class RealtimePriority:
    """``SCHED_FIFO`` for the calling thread between :meth:`acquire` and :meth:`release` (Linux).

    ``note`` says what the thread runs on, for the log header.
    """

    def __init__(self, priority: int):
        self.priority = priority
        self.note = "default scheduler"
        self._old: tuple[int, Any] | None = None

    @property
    def held(self) -> bool:
        return self._old is not None

    def acquire(self) -> None:
        """Ask for ``SCHED_FIFO`` (no-op at priority 0 or if already held); a refusal is reported once."""
        prio = self.priority
        if not prio or self._old is not None:
            return
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0))  # type: ignore[attr-defined]
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))  # type: ignore[attr-defined]
            self._old = old
            self.note = f"SCHED_FIFO priority {prio}"
        except (AttributeError, OSError) as exc:
            refused = f"SCHED_FIFO priority {prio} refused ({exc}); default scheduler"
            if self.note != refused:
                print(
                    f"rig: {refused}: expect deadline misses on a busy computer "
                    "(docs/rig_setup.md, 'Real time')",
                    file=sys.stderr,
                )
            self.note = refused

    def release(self) -> None:
        """Restore the scheduler the thread had before :meth:`acquire`."""
        old, self._old = self._old, None
        if old is not None:
            try:
                os.sched_setscheduler(0, old[0], old[1])  # type: ignore[attr-defined]
            except OSError:
                pass
