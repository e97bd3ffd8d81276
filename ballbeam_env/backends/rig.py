"""The real-rig backend: a fixed-rate real-time loop, a software watchdog and a run log.

:class:`RigBackend` drives any :class:`RigDriver` (the serial protocol of
:mod:`~ballbeam_env.backends.serial_driver`, Quanser's HIL API in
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

Safety. Every fault commands 0 V, marks the run stopped and raises :class:`BackendError` with a
message naming the cause: a measurement outside ``|z| <= z_max`` or ``|theta| <= theta_max``, a
rig that does not answer within ``read_timeout`` or whose link is lost, a malformed frame, a
non-finite voltage, SIGINT (Ctrl-C) or SIGTERM, and any other exception. ``close()`` writes 0 V
too, may be called any number of times, and also runs at interpreter exit. The rig's own
watchdog (the serial protocol's, or the Quanser card's) sets 0 V when the host goes silent.

Data. Each run (one reset) is logged to ``log_dir/rig_<time>_<n>.csv`` as it goes and flushed at
least every ``flush_interval`` seconds; the stop reason and a summary (duration, deadline
misses, jitter) end the file.
"""

from __future__ import annotations

import abc
import atexit
import csv
import dataclasses
import gc
import json
import math
import os
import signal
import sys
import threading
import time
import weakref
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ballbeam_env.backends.base import Backend, BackendError
from ballbeam_env.params import ConfigError, _check_range, from_mapping

__all__ = [
    "RigConfig",
    "RigDriver",
    "DriverError",
    "RigTimeout",
    "LinkLost",
    "FrameError",
    "RigStopped",
    "RigBackend",
    "RESET_MODES",
    "LOG_COLUMNS",
    "read_log",
]

RESET_MODES = ("auto", "set_state", "move", "none")
LOG_COLUMNS = (
    "phase", "k", "t", "lateness", "round_trip", "z", "theta", "u_cmd", "u_sent", "miss",
)


class DriverError(BackendError):
    """A rig driver cannot talk to its rig."""


class RigTimeout(DriverError):
    """The rig did not answer in time."""


class LinkLost(DriverError):
    """The link to the rig is gone (socket closed, cable pulled, device vanished)."""


class FrameError(DriverError):
    """The rig sent a malformed frame or an unexpected answer."""


class RigStopped(BackendError):
    """The rig backend stopped a run: 0 V was commanded. ``reason`` is a short tag."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class RigConfig:
    """Settings of a rig run: limits, timing, start-pose strategy and log.

    The voltage limit defaults below the simulator's 10 V: start low on a new rig
    (``docs/rig_setup.md``) and raise it once the sensors are calibrated.
    """

    u_max: float = 5.0  # voltage limit on the rig, V (the agent's voltage is clipped to it)
    z_max: float = 0.21  # watchdog: |z| beyond this stops the run, m (the ball's travel is about +-0.20 m)
    theta_max: float = math.radians(60.0)  # watchdog: |theta| beyond this stops the run, rad
    read_timeout: float = 0.05  # the rig must answer a read within this, s
    deadline_tolerance: float = 0.001  # a tick sampled later than this after schedule is a miss, s
    stall_timeout: float = 0.1  # a tick later than this stops the run, s
    spin: float = 0.002  # sleep until this long before a tick, then busy-wait to it, s
    flush_interval: float = 0.5  # the log is flushed at least this often, s
    log_dir: str = "runs/rig"  # one CSV per run is written here
    reset_mode: str = "auto"  # "auto", "set_state" (emulator), "move" (servo to theta0), "none"
    reset_u_max: float = 1.5  # voltage limit while moving the servo to the start angle, V
    reset_kp: float = 3.0  # proportional gain of that move, V/rad
    reset_kd: float = 0.1  # derivative gain of that move, V s/rad
    reset_tolerance: float = math.radians(1.5)  # start angle reached within this, rad
    reset_settle: float = 0.3  # ... and held for this long, s
    reset_timeout: float = 10.0  # give up the move after this long, s
    ball_wait: float = 60.0  # "move" reset: wait up to this long for the ball at z0 (0: do not wait), s
    ball_tolerance: float = 0.01  # the ball is at the start position within this, m
    ball_settle: float = 0.5  # ... for this long, s
    realtime_priority: int = 50  # SCHED_FIFO priority of the loop's thread while open (Linux; 0: do not ask)
    handle_signals: bool = True  # SIGINT/SIGTERM write 0 V and stop the run (main thread only)
    freeze_gc: bool = True  # gc.freeze() at reset so collections stay short during a run

    def __post_init__(self) -> None:
        _check_range("rig", "u_max", self.u_max, 0.0, 24.0, lo_open=True)
        _check_range("rig", "z_max", self.z_max, 0.0, 1.0, lo_open=True)
        _check_range("rig", "theta_max", self.theta_max, 0.0, math.pi, lo_open=True)
        _check_range("rig", "read_timeout", self.read_timeout, 0.0, 1.0, lo_open=True)
        _check_range("rig", "deadline_tolerance", self.deadline_tolerance, 0.0, 1.0)
        _check_range("rig", "stall_timeout", self.stall_timeout, 0.0, 10.0, lo_open=True)
        _check_range("rig", "spin", self.spin, 0.0, 0.1)
        _check_range("rig", "flush_interval", self.flush_interval, 0.0, 1.0, lo_open=True)
        if not isinstance(self.log_dir, (str, os.PathLike)) or not str(self.log_dir):
            raise ConfigError(f"rig.log_dir must be a folder path, got {self.log_dir!r}")
        if self.reset_mode not in RESET_MODES:
            raise ConfigError(f"rig.reset_mode = {self.reset_mode!r}; allowed: {list(RESET_MODES)}")
        _check_range("rig", "reset_u_max", self.reset_u_max, 0.0, self.u_max, lo_open=True)
        _check_range("rig", "reset_kp", self.reset_kp, 0.0, 100.0, lo_open=True)
        _check_range("rig", "reset_kd", self.reset_kd, 0.0, 10.0)
        _check_range("rig", "reset_tolerance", self.reset_tolerance, 0.0, 1.0, lo_open=True)
        _check_range("rig", "reset_settle", self.reset_settle, 0.0, 10.0)
        _check_range("rig", "reset_timeout", self.reset_timeout, 0.0, 600.0, lo_open=True)
        _check_range("rig", "ball_wait", self.ball_wait, 0.0, 600.0)
        _check_range("rig", "ball_tolerance", self.ball_tolerance, 0.0, 1.0, lo_open=True)
        _check_range("rig", "ball_settle", self.ball_settle, 0.0, 10.0)
        p = self.realtime_priority
        if isinstance(p, bool) or not isinstance(p, int) or not 0 <= p <= 99:
            raise ConfigError(f"rig.realtime_priority = {p!r}; allowed an integer in [0, 99]")
        for name in ("handle_signals", "freeze_gc"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"rig.{name} must be true or false, got {getattr(self, name)!r}")

    @classmethod
    def from_options(cls, options: Mapping[str, Any] | None) -> RigConfig:
        """Build from a mapping, rejecting unknown keys (``make_backend("rig", ..., u_max=3)``)."""
        return from_mapping(cls, dict(options or {}), "rig")


class RigDriver(abc.ABC):
    """The I/O of one rig: sample the two sensors, write the motor voltage.

    Drivers hold no timing and no safety logic (that is :class:`RigBackend`'s); they convert
    units, talk to the hardware and raise :class:`DriverError` subclasses on failure.
    """

    name: str = "driver"
    can_set_state: bool = False  # True for the emulator: reset may put it in any state

    @abc.abstractmethod
    def open(self) -> None:
        """Connect to the rig (idempotent)."""

    @abc.abstractmethod
    def read(self) -> tuple[float, float]:
        """Sample the sensors now: ``(z, theta)`` in m and rad."""

    @abc.abstractmethod
    def write(self, u: float) -> None:
        """Command the motor voltage ``u`` (V, already limited)."""

    def set_state(self, x: NDArray) -> tuple[float, float]:
        """Put the rig in the state ``x`` and return its measurement (emulator only)."""
        raise DriverError(f"the {self.name} rig cannot be put in a given state")

    def describe(self) -> dict[str, Any]:
        """What to record about the rig in the run's log header."""
        return {"driver": self.name}

    @abc.abstractmethod
    def close(self) -> None:
        """Release the connection (idempotent; the backend has written 0 V before)."""


class _RunLog:
    """One run's CSV log, written as it goes and flushed at least every ``interval`` seconds."""

    def __init__(self, path: Path, header: dict[str, Any], interval: float):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._f = open(path, "w", newline="", buffering=1 << 16)  # noqa: SIM115 - closed in close()
        self._w = csv.writer(self._f)
        self._interval = interval
        self._f.write(f"# ballbeam rig run {json.dumps(header, sort_keys=True)}\n")
        self._w.writerow(LOG_COLUMNS)
        self._f.flush()
        self._last_flush = time.monotonic()

    def row(self, values: tuple) -> None:
        self._w.writerow(values)
        now = time.monotonic()
        if now - self._last_flush >= self._interval:
            self.flush(now)

    def comment(self, text: str) -> None:
        self._f.write(f"# {text}\n")

    def flush(self, now: float | None = None) -> None:
        self._f.flush()
        self._last_flush = time.monotonic() if now is None else now

    @property
    def closed(self) -> bool:
        return self._f.closed

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()


def read_log(path: str | os.PathLike) -> tuple[dict[str, Any], list[dict[str, Any]], list[str]]:
    """Read a rig run log: ``(header, rows, comments)``; rows as dicts with numbers parsed."""
    header: dict[str, Any] = {}
    comments: list[str] = []
    lines: list[str] = []
    with open(path, newline="") as f:
        for line in f:
            if line.startswith("# ballbeam rig run "):
                header = json.loads(line[len("# ballbeam rig run "):])
            elif line.startswith("#"):
                comments.append(line[1:].strip())
            else:
                lines.append(line)
    rows = []
    for rec in csv.DictReader(lines):
        rows.append({k: (v if k == "phase" else (int(v) if k in ("k", "miss") else float(v)))
                     for k, v in rec.items()})
    return header, rows, comments


_LIVE: weakref.WeakSet[RigBackend] = weakref.WeakSet()


def _close_all_at_exit() -> None:
    for backend in list(_LIVE):
        try:
            backend.close()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass


atexit.register(_close_all_at_exit)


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

    Notes
    -----
    ``provides_state`` is False: the env scores the measured ball position and leaves
    ``info["state"]`` out. :meth:`info` adds ``rig_deadline_misses`` (count in this run),
    ``rig_lateness`` (this tick, s), ``rig_max_lateness`` (s), ``rig_round_trip`` (read time of
    this tick, s), ``rig_voltage`` (voltage sent, V) and ``rig_log`` (path of the run's log).
    """

    name = "rig"
    provides_state = False

    def __init__(self, driver: RigDriver, dt: float = 0.01, config: RigConfig | Mapping[str, Any] | None = None,
                 on_close: Any = None):
        _check_range("rig", "dt", dt, 1e-4, 1.0)
        self.driver = driver
        self.dt = float(dt)
        self.config = config if isinstance(config, RigConfig) else RigConfig.from_options(config)
        self.u_max = self.config.u_max
        self._on_close = on_close
        self._closed = False
        self._stopped: RigStopped | None = None  # set when a run was stopped
        self._signal: str | None = None  # "SIGINT"/"SIGTERM" once received
        self._old_handlers: dict[int, Any] = {}
        self._io_busy = False
        self._log: _RunLog | None = None
        self._runs = 0
        self._k = -1
        self._t0 = 0.0
        self._y = np.zeros(2)
        self._pending: tuple | None = None  # the last sample's log row, awaiting its voltage
        self.last_command: float | None = None  # last voltage written (or attempted), V
        self.last_command_ok = True
        self._stats_reset()
        self._main_thread = threading.current_thread() is threading.main_thread()
        self.driver.open()
        _LIVE.add(self)
        self._set_priority()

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
        if self._signal is not None:
            raise self._stopped or RigStopped(f"the rig was stopped by {self._signal}", "signal")
        self._finish_run()
        self._stopped = None
        self._install_signals()
        x0 = np.asarray(x0, dtype=float)
        self._runs += 1
        self._open_log(x0)
        self._stats_reset()
        try:
            mode = self.config.reset_mode
            if mode == "auto":
                mode = "set_state" if self.driver.can_set_state else "move"
            if mode == "set_state":
                self._write(0.0)
                y = self._io(lambda: self.driver.set_state(x0))
            elif mode == "move":
                y = self._move_to(float(x0[2]), float(x0[0]))
            else:
                self._write(0.0)
                y = self._io(self.driver.read)
            y = np.array(y, dtype=float)
            self._check_limits(y, 0.0, check_z=mode != "move")
            if self.config.freeze_gc:
                gc.collect()
                gc.freeze()
            self._t0 = time.perf_counter()
            self._k = 0
            self._y = y
            self._pending = ("run", 0, 0.0, 0.0, self._last_rtt, y[0], y[1])
            return y.copy()
        except BaseException as exc:  # noqa: BLE001 - every exit path writes 0 V
            raise self._fail(exc) from exc

    def apply(self, u: float) -> NDArray:
        """Write ``u`` now, wait for the next tick and return its measurement ``[z, theta]``."""
        if self._stopped is not None:
            raise RigStopped(f"{self._stopped} (call reset() to start a new run)", self._stopped.reason)
        self._check_open()
        if self._k < 0:
            raise BackendError("call reset() before apply()")
        try:
            self._check_signal()
            u_cmd = float(u)
            if not math.isfinite(u_cmd):
                raise RigStopped(f"rig stopped: non-finite voltage {u!r} requested at t = {self._k * self.dt:.2f} s; "
                                 "0 V written", "bad voltage")
            u_sent = min(max(u_cmd, -self.u_max), self.u_max)
            self._write(u_sent)
            self._log_pending(u_cmd, u_sent)
            self._k += 1
            tick = self._t0 + self._k * self.dt
            self._wait_until(tick)
            start = time.perf_counter()
            late = start - tick
            if late > self.config.stall_timeout:
                raise RigStopped(
                    f"rig stopped: the control loop stalled, tick {self._k} was sampled {late * 1e3:.0f} ms late "
                    f"(limit {self.config.stall_timeout * 1e3:.0f} ms); 0 V written", "stall")
            z, th = self._io(self.driver.read)
            rtt = time.perf_counter() - start
            y = np.array((z, th), dtype=float)
            self._account(late, rtt)
            self._y = y
            self._pending = ("run", self._k, self._k * self.dt, late, rtt, z, th)
            self._check_limits(y, self._k * self.dt)
            return y.copy()
        except BaseException as exc:  # noqa: BLE001 - every exit path writes 0 V
            raise self._fail(exc) from exc

    def info(self) -> dict[str, Any]:
        return {
            "rig_deadline_misses": self._misses,
            "rig_lateness": self._late,
            "rig_max_lateness": self._max_late,
            "rig_round_trip": self._last_rtt,
            "rig_voltage": self.last_command if self.last_command is not None else 0.0,
            "rig_log": str(self._log.path) if self._log is not None else None,
        }

    def stats(self) -> dict[str, Any]:
        """Timing statistics of the current (or last) run: ticks, misses, lateness and round trips."""
        n = self._n
        late = np.asarray(self._lates) if self._lates else np.zeros(1)
        rtt = np.asarray(self._rtts) if self._rtts else np.zeros(1)
        return {
            "ticks": n,
            "duration": (self._last_read - self._t0) if n else 0.0,
            "deadline_misses": self._misses,
            "miss_fraction": self._misses / n if n else 0.0,
            "lateness_mean": float(late.mean()),
            "lateness_std": float(late.std()),
            "lateness_p99": float(np.quantile(late, 0.99)),
            "lateness_max": float(late.max()),
            "round_trip_mean": float(rtt.mean()),
            "round_trip_max": float(rtt.max()),
            "voltage_clipped": self._clipped,
        }

    def close(self) -> None:
        """Write 0 V, end the log and release the rig. Safe to call any number of times."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._stopped is None and self._k >= 0:
                self._safe_stop("closed", "run closed by the host")
            else:
                self._zero()
            self._finish_run()
        finally:
            self._restore_signals()
            self._restore_priority()
            try:
                self.driver.close()
            finally:
                _LIVE.discard(self)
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

    # ------------------------------------------------------------------ timing
    def _wait_until(self, tick: float) -> None:
        spin = self.config.spin
        remaining = tick - time.perf_counter()
        if remaining > spin:
            time.sleep(remaining - spin)
        self._check_signal()
        while time.perf_counter() < tick:
            pass

    def _account(self, late: float, rtt: float) -> None:
        self._n += 1
        self._late = late
        self._last_rtt = rtt
        self._lates.append(late)
        self._rtts.append(rtt)
        self._max_late = max(self._max_late, late)
        self._last_read = self._t0 + self._k * self.dt + late
        if late > self.config.deadline_tolerance:
            self._misses += 1
            self._miss_now = 1
        else:
            self._miss_now = 0

    def _stats_reset(self) -> None:
        self._n = 0
        self._misses = 0
        self._miss_now = 0
        self._late = 0.0
        self._max_late = 0.0
        self._last_rtt = 0.0
        self._lates: list[float] = []
        self._rtts: list[float] = []
        self._clipped = 0
        self._last_read = 0.0

    # ------------------------------------------------------------------ start pose
    def _move_to(self, theta0: float, z0: float) -> NDArray:
        """Slow PD move of the servo to ``theta0`` at 100 Hz, then (optionally) wait for the ball."""
        cfg = self.config
        self._write(0.0)
        y = np.array(self._io(self.driver.read), dtype=float)
        self._check_limits(y, 0.0, check_z=False)
        t_start = time.perf_counter()
        tick = t_start
        prev_th = y[1]
        held = ball_held = 0.0
        k = 0
        phase = "servo"
        max_ticks = int(math.ceil((cfg.reset_timeout + cfg.ball_wait) / self.dt)) + 2
        for k in range(max_ticks):  # bounded: reset_timeout + ball_wait
            self._check_signal()
            th = y[1]
            rate = (th - prev_th) / self.dt if k else 0.0
            prev_th = th
            u = cfg.reset_kp * (theta0 - th) - cfg.reset_kd * rate
            u = min(max(u, -cfg.reset_u_max), cfg.reset_u_max)
            self._write(u)
            if self._log is not None:
                self._log.row(("reset", k, tick - t_start, 0.0, 0.0, y[0], y[1], u, u, 0))
            tick += self.dt
            self._wait_until(tick)
            y = np.array(self._io(self.driver.read), dtype=float)
            self._check_limits(y, 0.0, check_z=False)  # the ball may rest on an end stop meanwhile
            elapsed = tick - t_start
            if phase == "servo":
                held = held + self.dt if abs(y[1] - theta0) <= cfg.reset_tolerance else 0.0
                if held >= cfg.reset_settle:
                    if cfg.ball_wait <= 0:
                        return y
                    phase = "ball"
                    t_ball = elapsed
                    print(f"rig: servo at {math.degrees(theta0):.1f} deg; place the ball at z = {z0:+.3f} m",
                          file=sys.stderr)
                elif elapsed > cfg.reset_timeout:
                    raise RigStopped(
                        f"rig reset: the servo did not reach {math.degrees(theta0):.1f} deg within "
                        f"{cfg.reset_timeout:g} s (at {math.degrees(y[1]):.1f} deg); 0 V written", "reset")
            else:
                ball_held = ball_held + self.dt if abs(y[0] - z0) <= cfg.ball_tolerance else 0.0
                if ball_held >= cfg.ball_settle:
                    print("rig: ball in place; release it now", file=sys.stderr)
                    return y
                if elapsed - t_ball > cfg.ball_wait:
                    raise RigStopped(
                        f"rig reset: the ball was not held within {cfg.ball_tolerance * 100:g} cm of "
                        f"z = {z0:+.3f} m within {cfg.ball_wait:g} s (at {y[0]:+.3f} m); 0 V written", "reset")
        raise RigStopped("rig reset: gave up moving to the start pose; 0 V written", "reset")

    # ------------------------------------------------------------------ safety
    def _check_limits(self, y: NDArray, t: float, check_z: bool = True) -> None:
        z, th = float(y[0]), float(y[1])
        cfg = self.config
        if not (math.isfinite(z) and math.isfinite(th)):
            raise RigStopped(f"rig watchdog: non-finite reading z = {z!r}, theta = {th!r} at t = {t:.2f} s; "
                             "0 V written and the run stopped", "bad reading")
        if check_z and abs(z) > cfg.z_max:
            raise RigStopped(
                f"rig watchdog: ball position z = {z:+.4f} m is outside |z| <= {cfg.z_max:g} m at t = {t:.2f} s; "
                "0 V written and the run stopped", "z limit")
        if abs(th) > cfg.theta_max:
            raise RigStopped(
                f"rig watchdog: servo angle theta = {math.degrees(th):+.1f} deg is outside "
                f"|theta| <= {math.degrees(cfg.theta_max):.1f} deg at t = {t:.2f} s; 0 V written and the run "
                "stopped", "theta limit")

    def _fail(self, exc: BaseException) -> BackendError:
        """Stop the run after ``exc``: 0 V, log, flush; the error to raise."""
        t = max(self._k, 0) * self.dt
        if isinstance(exc, RigStopped):
            err = exc
        elif isinstance(exc, RigTimeout):
            err = RigStopped(f"rig watchdog: the rig stopped answering at t = {t:.2f} s ({exc}); "
                             "0 V written and the run stopped", "timeout")
        elif isinstance(exc, LinkLost):
            err = RigStopped(f"rig watchdog: the link to the rig was lost at t = {t:.2f} s ({exc}); "
                             "0 V written (if the rig can still hear it) and the run stopped", "link lost")
        elif isinstance(exc, FrameError):
            err = RigStopped(f"rig watchdog: malformed frame from the rig at t = {t:.2f} s ({exc}); "
                             "0 V written and the run stopped", "malformed frame")
        elif isinstance(exc, KeyboardInterrupt):
            self._signal = self._signal or "SIGINT"
            err = RigStopped(f"rig stopped by {self._signal} (Ctrl-C) at t = {t:.2f} s; 0 V written", "signal")
        elif isinstance(exc, _SignalStop):
            err = RigStopped(f"rig stopped by {self._signal} at t = {t:.2f} s; 0 V written", "signal")
        elif isinstance(exc, BackendError):
            err = RigStopped(f"rig stopped at t = {t:.2f} s: {exc}; 0 V written", "error")
        else:
            err = RigStopped(f"rig stopped by an exception at t = {t:.2f} s: {type(exc).__name__}: {exc}; "
                             "0 V written", "exception")
        self._safe_stop(err.reason, str(err))
        self._stopped = err
        self._restore_signals()  # no run to protect until the next reset
        return err

    def _safe_stop(self, reason: str, message: str) -> None:
        """0 V first, then the log: the pending sample's voltage is the 0 V just sent."""
        self._zero()
        if self._log is not None:
            try:
                if self._pending is None and self._k >= 0:  # the failed tick has no reading
                    nan = float("nan")
                    self._pending = ("stop", self._k, self._k * self.dt, nan, nan, nan, nan)
                self._log_pending(0.0, 0.0)
                self._log.comment(f"stop reason={reason}: {message}")
                self._log.comment(f"last command {self.last_command!r} V "
                                  f"({'sent' if self.last_command_ok else 'attempted; the link was down'})")
                self._log.flush()
            except Exception:  # noqa: BLE001 - the log must never mask the fault
                pass
        if self._stopped is None:
            self._stopped = RigStopped(message, reason)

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

    def _io(self, fn: Any) -> Any:
        self._io_busy = True
        try:
            return fn()
        finally:
            self._io_busy = False

    def _check_open(self) -> None:
        if self._closed:
            raise BackendError("the rig backend is closed; make a new one")

    # ------------------------------------------------------------------ signals
    def _install_signals(self) -> None:
        if not self.config.handle_signals or self._old_handlers:
            return
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old_handlers[sig] = signal.signal(sig, self._on_signal)
            except (ValueError, OSError):  # not the main thread of the main interpreter
                pass

    def _restore_signals(self) -> None:
        for sig, old in self._old_handlers.items():
            try:
                signal.signal(sig, old if old is not None else signal.SIG_DFL)
            except (ValueError, OSError):
                pass
        self._old_handlers = {}

    def _on_signal(self, signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        if self._signal is not None:  # a second signal: give up on a clean stop
            self._restore_signals()
            raise KeyboardInterrupt(f"{name} received twice")
        self._signal = name
        if not self._io_busy:  # outside driver I/O: safe to write 0 V right away
            self._zero()
        print(f"rig: {name} received: 0 V written; the run stops at its next step "
              "(send it again to force the exit)", file=sys.stderr)
        # The run stops at the next check in apply(); outside apply() (agent code), the next
        # apply() raises. Nothing is raised here, so a handler cannot break a frame in half.

    def _check_signal(self) -> None:
        if self._signal is not None:
            raise _SignalStop(self._signal)

    def _set_priority(self) -> None:
        """SCHED_FIFO for this thread while the backend is open (restored by close())."""
        prio = self.config.realtime_priority
        self.priority_note = "default scheduler"
        self._old_sched: tuple[int, Any] | None = None
        if not prio:
            return
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0))  # type: ignore[attr-defined]
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))  # type: ignore[attr-defined]
            self._old_sched = old
            self.priority_note = f"SCHED_FIFO priority {prio}"
        except (AttributeError, OSError) as exc:
            self.priority_note = f"SCHED_FIFO priority {prio} refused ({exc}); default scheduler"
            print(f"rig: {self.priority_note}: expect deadline misses on a busy computer "
                  "(docs/rig_setup.md, 'Real time')", file=sys.stderr)

    def _restore_priority(self) -> None:
        old, self._old_sched = self._old_sched, None
        if old is not None:
            try:
                os.sched_setscheduler(0, old[0], old[1])  # type: ignore[attr-defined]
            except OSError:
                pass

    # ------------------------------------------------------------------ log
    def _open_log(self, x0: NDArray) -> None:
        cfg = self.config
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S")
        path = Path(cfg.log_dir).resolve() / f"rig_{stamp}_{os.getpid()}_{self._runs:03d}.csv"
        header = {
            "backend": "rig",
            "started_utc": datetime.now(timezone.utc).isoformat(timespec="milliseconds"),
            "dt": self.dt,
            "x0": [float(v) for v in x0],
            "rig": dataclasses.asdict(cfg),
            "rig_hw": self.driver.describe(),
            "scheduler": self.priority_note,
        }
        self._log = _RunLog(path, header, cfg.flush_interval)

    def _log_pending(self, u_cmd: float, u_sent: float) -> None:
        if self._pending is None or self._log is None:
            return
        phase, k, t, late, rtt, z, th = self._pending
        if u_cmd != u_sent:
            self._clipped += 1
        miss = self._miss_now if k > 0 else 0
        self._log.row((phase, k, f"{t:.4f}", f"{late:.6f}", f"{rtt:.6f}", f"{z:.6f}", f"{th:.6f}",
                       f"{u_cmd:.4f}", f"{u_sent:.4f}", miss))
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


class _SignalStop(BaseException):
    """Raised inside the backend's own code after SIGINT/SIGTERM (never from the handler)."""
