"""The settings of a rig run (:class:`RigConfig`): limits, timing, start pose, log."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ballbeam_env.params import ConfigError, from_mapping
from ballbeam_env.validation import check_int
from ballbeam_env.validation import check_number as _check_range

__all__ = ["RigConfig", "RESET_MODES"]

RESET_MODES = ("auto", "set_state", "move", "none")


@dataclass(frozen=True)
class RigConfig:
    """Settings of a rig run: limits, timing, start-pose strategy and log.

    The voltage limit defaults below the simulator's 10 V: start low on a new rig
    (``docs/rig_setup.md``) and raise it once the sensors are calibrated.
    """

    u_max: float = 5.0  # voltage limit on the rig, V (the agent's voltage is clipped to it)
    z_max: float = 0.21  # watchdog: |z| beyond this stops the run, m (the ball's travel is about +-0.20 m)
    theta_max: float = math.radians(60.0)  # watchdog: |theta| beyond this stops the run, rad
    lower_stop: float = math.radians(-56.0)  # the servo's lower hard stop (Quanser's THETA_OFF), rad
    upper_stop: float = math.radians(56.0)  # the servo's upper hard stop, rad
    stop_margin: float = math.radians(2.0)  # within this of a stop the servo counts as at the stop, rad
    pinned_voltage: float = 1.0  # pushing into a stop with at least this much voltage ..., V
    pinned_time: float = 0.5  # ... for this long without moving stops the run (0: no check), s
    ball_contact_band: float = 0.002  # readings this close to the sensor's no-contact value are suspect, m
    ball_jump: float = 0.03  # a jump of more than this in one tick onto a suspect reading: ball lost, m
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
    realtime_priority: int = (
        50  # SCHED_FIFO priority of the loop's thread while a run is in its loop (Linux; 0: off)
    )
    handle_signals: bool = True  # SIGINT/SIGTERM write 0 V and stop the run (main thread only)
    freeze_gc: bool = True  # gc.freeze() at reset so collections stay short during a run

    def __post_init__(self) -> None:
        _check_range("rig", "u_max", self.u_max, 0.0, 24.0, lo_open=True)
        _check_range("rig", "z_max", self.z_max, 0.0, 1.0, lo_open=True)
        _check_range("rig", "theta_max", self.theta_max, 0.0, math.pi, lo_open=True)
        _check_range("rig", "lower_stop", self.lower_stop, -math.pi, 0.0, hi_open=True)
        _check_range("rig", "upper_stop", self.upper_stop, 0.0, math.pi, lo_open=True)
        _check_range("rig", "stop_margin", self.stop_margin, 0.0, math.radians(10.0))
        _check_range("rig", "pinned_voltage", self.pinned_voltage, 0.0, 24.0, lo_open=True)
        _check_range("rig", "pinned_time", self.pinned_time, 0.0, 10.0)
        _check_range("rig", "ball_contact_band", self.ball_contact_band, 0.0, 0.05)
        _check_range("rig", "ball_jump", self.ball_jump, 0.0, 1.0, lo_open=True)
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
        check_int("rig", "realtime_priority", self.realtime_priority, 0, 99)
        for name in ("handle_signals", "freeze_gc"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"rig.{name} must be true or false, got {getattr(self, name)!r}")

    @classmethod
    def from_options(cls, options: Mapping[str, Any] | None) -> RigConfig:
        """Build from a mapping, rejecting unknown keys (``make_backend("rig", ..., u_max=3)``)."""
        return from_mapping(cls, dict(options or {}), "rig")
