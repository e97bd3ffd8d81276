"""The real-rig backend: a fixed-rate real-time loop, a software watchdog and a run log.

:class:`RigBackend` drives any :class:`~ballbeam_env.backends.rig_driver.RigDriver` (the serial
protocol of :mod:`~ballbeam_env.backends.serial_driver`, Quanser's HIL API in
:mod:`~ballbeam_env.backends.quanser`, or the emulator through the serial driver) at the env's
control period, so that the same env, EKF, score and agents run on hardware::

    backend = make_backend("rig", env_config, rig="serial:/dev/ttyACM0")
    env = gym.make("BallBeam-v0", backend=backend, limits={"u_max": backend.u_max})

Timing. :meth:`RigBackend.reset` returns the measurement of tick 0 and starts the clock
``t_k = t_0 + k dt``. ``apply(u)`` writes ``u`` at once, sleeps until just before the next tick,
spins to it, samples the sensors and returns that measurement, so the env's time ``k dt`` is
wall-clock time. A tick sampled later than ``deadline_tolerance`` after its scheduled time is a
deadline miss; every tick's lateness (the jitter) is logged, and a tick later than
``stall_timeout`` stops the run. Ticks are never skipped or re-anchored: after a stall the loop
catches up on the original grid, and the misses are counted.

Safety. Every fault commands 0 V, marks the run stopped and raises
:class:`~ballbeam_env.backends.rig_errors.RigStopped` with a message naming the cause: a
measurement outside ``|z| <= z_max`` or ``|theta| <= theta_max``, a rig that does not answer
within ``read_timeout`` or whose link is lost, a malformed frame, a non-finite voltage, SIGINT
(Ctrl-C) or SIGTERM, and any other exception. ``close()`` writes 0 V too, may be called any
number of times, and also runs at interpreter exit. The rig's own watchdog (the serial
protocol's, or the Quanser card's) sets 0 V when the host goes silent.

Data. Each run (one reset) is logged to ``log_dir/rig_<time>_<n>.csv`` as it goes and flushed at
least every ``flush_interval`` seconds; the stop reason and a summary (duration, deadline
misses, jitter) end the file.

The pieces live beside this module: settings (:mod:`.rig_config`), errors (:mod:`.rig_errors`),
the driver interface (:mod:`.rig_driver`), the log (:mod:`.rig_log`), the tick timing and
scheduler priority (:mod:`.rig_realtime`), signals and exit (:mod:`.rig_signals`) and the
start-pose move (:mod:`.rig_start_pose`).
"""

from __future__ import annotations

import dataclasses
import gc
import itertools
import json
import math
import os
from collections.abc import Callable, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ballbeam_env.backends import rig_realtime
from ballbeam_env.backends.base import Backend, BackendError
from ballbeam_env.backends.rig_config import RESET_MODES, RigConfig
from ballbeam_env.backends.rig_driver import RigDriver
from ballbeam_env.backends.rig_errors import (
    DriverError,
    FrameError,
    LinkLost,
    RigInterrupted,
    RigStopped,
    RigTimeout,
    stop_error,
)
from ballbeam_env.backends.rig_limits import BallContact, PinnedServo, check_limits
from ballbeam_env.backends.rig_log import LOG_COLUMNS, RunLog, read_log
from ballbeam_env.backends.rig_realtime import Clock, RealtimePriority, TickStats, wait_until
from ballbeam_env.backends.rig_signals import SignalGuard, register_for_exit, unregister_for_exit
from ballbeam_env.backends.rig_start_pose import PoseIO, StartPoseMove
from ballbeam_env.validation import check_number as _check_range

_RUN_NUMBERS = itertools.count(1)  # run logs of this process

__all__ = [
    "RigConfig",
    "RigDriver",
    "DriverError",
    "RigTimeout",
    "LinkLost",
    "FrameError",
    "RigStopped",
    "RigInterrupted",
    "RigBackend",
    "RESET_MODES",
    "LOG_COLUMNS",
    "read_log",
]


class RigBackend(Backend):
    """A real (or emulated) rig driven in real time at the env's control period.

    Parameters
    ----------
    driver : RigDriver
        The rig's I/O.
    dt : float
        Control period, s (the env's ``dt``; 0.01 s in the course).
    config : RigConfig or mapping, optional
        Limits, timing, start-pose strategy and log settings.
    on_close : callable, optional
        Called once at the end of :meth:`close` (e.g. to stop an emulator process).
    clock : Clock, optional
        The loop's clock (default: ``time.perf_counter`` and ``time.sleep``; tests pass a
        simulated one).

    Notes
    -----
    ``provides_state`` is False: the env scores the measured ball position and leaves
    ``info["state"]`` out. :meth:`info` adds ``rig_deadline_misses`` (count in this run),
    ``rig_lateness`` (this tick, s), ``rig_max_lateness`` (s), ``rig_round_trip`` (read time of
    this tick, s), ``rig_voltage`` (voltage sent, V) and ``rig_log`` (path of the run's log).

    One backend runs any number of runs, one per :meth:`reset`. Each run arms the rig's own
    watchdog (:meth:`RigDriver.start_run`) and takes ``SCHED_FIFO`` priority; each stop writes
    0 V, then disarms the watchdog and gives the priority back, so nothing expires and no thread
    runs at real-time priority between runs. Ctrl-C and SIGTERM raise
    :class:`~ballbeam_env.backends.rig_errors.RigInterrupted`, which is both a
    :class:`~ballbeam_env.backends.rig_errors.RigStopped` and a ``KeyboardInterrupt``.
    """

    name = "rig"
    provides_state = False

    def __init__(
        self,
        driver: RigDriver,
        dt: float = 0.01,
        config: RigConfig | Mapping[str, Any] | None = None,
        on_close: Callable[[], None] | None = None,
        clock: Clock | None = None,
    ):
        _check_range("rig", "dt", dt, 1e-4, 1.0)
        self.driver = driver
        self.dt = float(dt)
        self.config = config if isinstance(config, RigConfig) else RigConfig.from_options(config)
        self.u_max = self.config.u_max
        self._on_close = on_close
        self.clock = clock if clock is not None else rig_realtime.SYSTEM_CLOCK
        self._closed = False
        self._stopped: RigStopped | None = None  # set when a run was stopped
        self._signals = SignalGuard(self._on_signal)
        self._io_busy = False
        self._log: RunLog | None = None
        self._runs = 0
        self._k = -1
        self._y = np.zeros(2)
        self._pending: tuple | None = None  # the last sample's log row, awaiting its voltage
        self.last_command: float | None = None  # last voltage written (or attempted), V
        self.last_command_ok = True
        self._ticks = TickStats(self.dt, self.config.deadline_tolerance)
        self._priority = RealtimePriority(self.config.realtime_priority)
        self._pinned = PinnedServo(self.config, self.dt)
        self._contact = BallContact(self.config, None)
        self._u_sent = 0.0  # the voltage applied over the tick being waited for, V
        self.driver.open()
        register_for_exit(self)

    # ------------------------------------------------------------------ Backend API
    def reset(self, x0: NDArray, rng: np.random.Generator) -> NDArray:
        """Bring the rig to the start pose and return the measurement of tick 0.

        With ``reset_mode="set_state"`` (or ``"auto"`` on the emulator) the state is set to
        ``x0``. On hardware (``"move"``, or ``"auto"``) the servo is moved to ``theta0 = x0[2]`` by
        a slow PD loop limited to ``reset_u_max``, held there for ``reset_settle`` s, and, if
        ``ball_wait > 0``, held until the ball has been within ``ball_tolerance`` of ``x0[0]``
        for ``ball_settle`` s (place it by hand). The ball position and the rates in ``x0``
        cannot be forced on hardware. ``"none"`` starts wherever the rig is.
        """
        self._check_open()
        if self._signals.received is not None:
            name = self._signals.received
            raise self._stopped or RigInterrupted(f"the rig was stopped by {name}", name)
        self._finish_run()
        self._stopped = None
        if self.config.handle_signals:
            self._signals.install()
        x0 = np.asarray(x0, dtype=float)
        self._runs += 1
        self._open_log(x0)
        self._ticks.reset(0.0)
        self._pinned.reset()
        self._contact = BallContact(self.config, self.driver.z_no_contact)
        try:
            self._io(self.driver.start_run)  # the rig's watchdog: armed for this run
            self._priority.acquire()
            y = self._start_pose(x0)
            if self.config.freeze_gc:
                gc.collect()
                gc.freeze()
            self._contact.start(float(y[0]))
            self._u_sent = 0.0
            self._ticks.reset(self.clock.now())
            self._k = 0
            self._y = y
            self._pending = ("run", 0, 0.0, 0.0, self._ticks.last_rtt, y[0], y[1])
            return y.copy()
        except BaseException as exc:  # noqa: BLE001 - every exit path writes 0 V
            raise self._fail(exc) from exc

    def apply(self, u: float) -> NDArray:
        """Write ``u`` now, wait for the next tick and return its measurement ``[z, theta]``."""
        if isinstance(self._stopped, RigInterrupted):
            raise self._stopped
        if self._stopped is not None:
            raise RigStopped(f"{self._stopped} (call reset() to start a new run)", self._stopped.reason)
        self._check_open()
        if self._k < 0:
            raise BackendError("call reset() before apply()")
        try:
            self._signals.check()
            u_cmd = float(u)
            if not math.isfinite(u_cmd):
                raise RigStopped(
                    f"rig stopped: non-finite voltage {u!r} requested at t = {self._k * self.dt:.2f} s; "
                    "0 V written",
                    "bad voltage",
                )
            u_sent = min(max(u_cmd, -self.u_max), self.u_max)
            self._write(u_sent)
            self._u_sent = u_sent
            self._log_pending(u_cmd, u_sent)
            self._k += 1
            return self._sample_tick()
        except BaseException as exc:  # noqa: BLE001 - every exit path writes 0 V
            raise self._fail(exc) from exc

    def info(self) -> dict[str, Any]:
        t = self._ticks
        return {
            "rig_deadline_misses": t.misses,
            "rig_lateness": t.late,
            "rig_max_lateness": t.max_late,
            "rig_round_trip": t.last_rtt,
            "rig_voltage": self.last_command if self.last_command is not None else 0.0,
            "rig_log": str(self._log.path) if self._log is not None else None,
        }

    def stats(self) -> dict[str, Any]:
        """Timing statistics of the current (or last) run: ticks, misses, lateness and round trips."""
        return self._ticks.summary()

    def close(self) -> None:
        """Write 0 V, end the log and release the rig. Safe to call any number of times."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._stopped is None and self._k >= 0:
                self._safe_stop("closed", "run closed by the host")
            else:
                self._end_run()
            self._finish_run()
        finally:
            self._signals.restore()
            self._priority.release()
            try:
                self.driver.close()
            finally:
                unregister_for_exit(self)
                if self._on_close is not None:
                    cb, self._on_close = self._on_close, None
                    cb()

    def __enter__(self) -> RigBackend:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def log_path(self) -> Path | None:
        """Path of the current (or last) run's log."""
        return self._log.path if self._log is not None else None

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def priority_note(self) -> str:
        """The scheduler the loop runs on (``"SCHED_FIFO priority 50"``, ``"default scheduler"``, ...)."""
        return self._priority.note

    # ------------------------------------------------------------------ the loop
    def _start_pose(self, x0: NDArray) -> NDArray:
        mode = self.config.reset_mode
        if mode == "auto":
            mode = "set_state" if self.driver.can_set_state else "move"
        if mode == "set_state":
            self._write(0.0)
            y = self._io(lambda: self.driver.set_state(x0))
        elif mode == "move":
            io = PoseIO(
                write=self._write,
                sample=self._sample_servo,
                wait=self._wait_until,
                log=self._log_row,
                now=self.clock.now,
            )
            y = StartPoseMove(self.config, self.dt, io, self._contact).run(float(x0[2]), float(x0[0]))
        else:
            self._write(0.0)
            y = self._io(self.driver.read)
        y = np.array(y, dtype=float)
        check_limits(self.config, float(y[0]), float(y[1]), 0.0, check_z=mode != "move")
        return y

    def _sample_tick(self) -> NDArray:
        """Wait for tick ``k``, sample it, account for its timing and check the limits."""
        tick = self._ticks.t0 + self._k * self.dt
        self._wait_until(tick)
        start = self.clock.now()
        late = start - tick
        if late > self.config.stall_timeout:
            raise RigStopped(
                f"rig stopped: the control loop stalled, tick {self._k} was sampled {late * 1e3:.0f} ms late "
                f"(limit {self.config.stall_timeout * 1e3:.0f} ms); 0 V written",
                "stall",
            )
        z, th = self._io(self.driver.read)
        rtt = self.clock.now() - start
        y = np.array((z, th), dtype=float)
        self._ticks.account(self._k, late, rtt)
        self._y = y
        self._pending = ("run", self._k, self._k * self.dt, late, rtt, z, th)
        t = self._k * self.dt
        check_limits(self.config, float(z), float(th), t)
        self._pinned.update(float(th), self._u_sent, t)
        self._contact.update(float(z), t)
        return y.copy()

    def _sample_servo(self) -> NDArray:
        y = np.array(self._io(self.driver.read), dtype=float)
        check_limits(
            self.config, float(y[0]), float(y[1]), 0.0, check_z=False
        )  # the ball may rest on an end stop
        return y

    def _wait_until(self, tick: float) -> None:
        wait_until(tick, self.config.spin, self._signals.check, self.clock)

    # ------------------------------------------------------------------ safety
    def _fail(self, exc: BaseException) -> BackendError:
        """Stop the run after ``exc``: 0 V, log, flush; the error to raise."""
        if isinstance(exc, KeyboardInterrupt) and self._signals.received is None:
            self._signals.received = "SIGINT"
        err = stop_error(exc, max(self._k, 0) * self.dt, self._signals.received)
        self._safe_stop(err.reason, str(err))
        self._stopped = err
        self._signals.restore()  # no run to protect until the next reset
        return err

    def _safe_stop(self, reason: str, message: str) -> None:
        """0 V first, then the rig's watchdog off and the priority back, then the log: the pending
        sample's voltage is the 0 V just sent."""
        self._end_run()
        if self._log is not None:
            try:
                if self._pending is None and self._k >= 0:  # the failed tick has no reading
                    nan = float("nan")
                    self._pending = ("stop", self._k, self._k * self.dt, nan, nan, nan, nan)
                self._log_pending(0.0, 0.0)
                self._log.comment(f"stop reason={reason}: {message}")
                self._log.comment(
                    f"last command {self.last_command!r} V "
                    f"({'sent' if self.last_command_ok else 'attempted; the link was down'})"
                )
                self._log.flush()
            except Exception:  # noqa: BLE001 - the log must never mask the fault
                pass
        if self._stopped is None:
            self._stopped = RigStopped(message, reason)

    def _end_run(self) -> None:
        """0 V, the rig's watchdog disarmed and the scheduler restored; never raising."""
        self._zero()
        try:
            self._io(self.driver.end_run)
        except Exception:  # noqa: BLE001 - the card may be gone; its watchdog then still zeroes it
            pass
        self._priority.release()

    def _zero(self) -> None:
        """Command 0 V, never raising (the link may be gone)."""
        try:
            self._write(0.0)
        except Exception:  # noqa: BLE001 - recorded in last_command_ok
            pass

    def _write(self, u: float) -> None:
        self.last_command = float(u)
        self.last_command_ok = False
        self._io_busy = True
        try:
            self.driver.write(u)
            self.last_command_ok = True
        finally:
            self._io_busy = False

    def _io(self, fn: Callable[[], Any]) -> Any:
        self._io_busy = True
        try:
            return fn()
        finally:
            self._io_busy = False

    def _on_signal(self, name: str) -> None:
        if not self._io_busy:  # outside driver I/O: safe to write 0 V right away
            self._zero()

    def _check_open(self) -> None:
        if self._closed:
            raise BackendError("the rig backend is closed; make a new one")

    # ------------------------------------------------------------------ log
    def _open_log(self, x0: NDArray) -> None:
        cfg = self.config
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
        # numbered across the process: each episode of an evaluation builds a new backend
        path = Path(cfg.log_dir).resolve() / f"rig_{stamp}_{os.getpid()}_{next(_RUN_NUMBERS):03d}.csv"
        header = {
            "backend": "rig",
            "started_utc": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
            "dt": self.dt,
            "x0": [float(v) for v in x0],
            "rig": dataclasses.asdict(cfg),
            "rig_hw": self.driver.describe(),
            "scheduler": self.priority_note,
        }
        self._log = RunLog(path, header, cfg.flush_interval, self.clock.now)

    def _log_row(self, row: tuple) -> None:
        if self._log is not None:
            self._log.row(row)

    def _log_pending(self, u_cmd: float, u_sent: float) -> None:
        if self._pending is None or self._log is None:
            return
        phase, k, t, late, rtt, z, th = self._pending
        if u_cmd != u_sent:
            self._ticks.clipped += 1
        miss = self._ticks.miss_now if k > 0 else 0
        self._log.row(
            (
                phase,
                k,
                f"{t:.4f}",
                f"{late:.6f}",
                f"{rtt:.6f}",
                f"{z:.6f}",
                f"{th:.6f}",
                f"{u_cmd:.4f}",
                f"{u_sent:.4f}",
                miss,
            )
        )
        self._pending = None

    def _finish_run(self) -> None:
        """Write the summary of the run in progress (if any) and close its log."""
        if self._log is None or self._log.closed:
            return
        try:
            if self._stopped is None and self._k >= 0:
                self._safe_stop("reset", "a new run was started")
            self._log.comment("summary " + json.dumps(self.stats(), sort_keys=True))
            self._log.close()
        finally:
            self._k = -1
            if self.config.freeze_gc:
                gc.unfreeze()
