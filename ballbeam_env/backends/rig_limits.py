"""The backend's checks on every measurement: limits, a servo pinned at a stop, a ball that lost contact.

Each check raises :class:`~ballbeam_env.backends.rig_errors.RigStopped`; the backend then writes
0 V and ends the run.
"""

from __future__ import annotations

import math

from ballbeam_env.backends.rig_config import RigConfig
from ballbeam_env.backends.rig_errors import RigStopped

__all__ = ["check_limits", "PinnedServo", "BallContact"]


def check_limits(config: RigConfig, z: float, theta: float, t: float, check_z: bool = True) -> None:
    """A finite reading within ``|z| <= z_max`` (if ``check_z``) and ``|theta| <= theta_max``."""
    if not (math.isfinite(z) and math.isfinite(theta)):
        raise RigStopped(
            f"rig watchdog: non-finite reading z = {z!r}, theta = {theta!r} at t = {t:.2f} s; "
            "0 V written and the run stopped",
            "bad reading",
        )
    if check_z and abs(z) > config.z_max:
        raise RigStopped(
            f"rig watchdog: ball position z = {z:+.4f} m is outside |z| <= {config.z_max:g} m at t = {t:.2f} s; "
            "0 V written and the run stopped",
            "z limit",
        )
    if abs(theta) > config.theta_max:
        raise RigStopped(
            f"rig watchdog: servo angle theta = {math.degrees(theta):+.1f} deg is outside "
            f"|theta| <= {math.degrees(config.theta_max):.1f} deg at t = {t:.2f} s; 0 V written and the run "
            "stopped",
            "theta limit",
        )


class PinnedServo:
    """Stops a servo held against one of its hard stops.

    The servo is *pinned* while it is within ``stop_margin`` of ``lower_stop`` (or
    ``upper_stop``), the voltage sent pushes it further into that stop with at least
    ``pinned_voltage``, and it has moved less than ``stop_margin / 4`` since that began. After
    ``pinned_time`` s of that the run stops: the motor would otherwise push against the stop,
    heating, for the rest of the run. ``pinned_time = 0`` turns the check off.
    """

    def __init__(self, config: RigConfig, dt: float):
        self.cfg = config
        self.dt = dt
        self.reset()

    def reset(self) -> None:
        self._held = 0.0
        self._theta0 = math.nan

    def update(self, theta: float, u: float, t: float) -> None:
        """The servo is at ``theta`` (rad) with ``u`` (V) applied over the last tick; raise if pinned."""
        cfg = self.cfg
        if cfg.pinned_time <= 0:
            return
        into_lower = theta <= cfg.lower_stop + cfg.stop_margin and u <= -cfg.pinned_voltage
        into_upper = theta >= cfg.upper_stop - cfg.stop_margin and u >= cfg.pinned_voltage
        if not (into_lower or into_upper) or abs(theta - self._theta0) > cfg.stop_margin / 4:
            self._held = 0.0
            self._theta0 = theta
            if not (into_lower or into_upper):
                return
        self._held += self.dt
        if self._held >= cfg.pinned_time:
            stop = "lower" if into_lower else "upper"
            raise RigStopped(
                f"rig watchdog: the servo was pushed against its {stop} stop (theta = {math.degrees(theta):+.1f} deg, "
                f"u = {u:+.2f} V) for {self._held:.2f} s at t = {t:.2f} s; 0 V written and the run stopped",
                "servo pinned",
            )


class BallContact:
    """Catches a ball sensor that reads the no-contact value instead of the ball.

    A BB01 ball that loses contact with the sensor's wire reads 0 V, which maps to the position
    ``z_no_contact`` (the beam's centre after the calibration offset): a position like any other.
    A reading is *suspect* when it is within ``ball_contact_band`` of ``z_no_contact``. During a
    run, a jump of more than ``ball_jump`` in one tick onto a suspect reading stops the run (a
    ball cannot move that fast; a lifted ball does). When the ball is placed, only a ball seen
    away from the suspect band counts as present (:attr:`seen`).
    """

    def __init__(self, config: RigConfig, z_no_contact: float | None):
        self.cfg = config
        self.z_nc = z_no_contact
        self.seen = z_no_contact is None  # the rig can tell (or there is no such value)
        self._z = math.nan

    def suspect(self, z: float) -> bool:
        return self.z_nc is not None and abs(z - self.z_nc) <= self.cfg.ball_contact_band

    def place(self, z: float) -> None:
        """A reading while the ball is being placed: clears :attr:`seen` after a jump onto a suspect value."""
        if self.z_nc is None:
            return
        if self.suspect(z):
            if math.isfinite(self._z) and abs(z - self._z) > self.cfg.ball_jump:
                self.seen = False
        else:
            self.seen = True
        self._z = z

    def start(self, z: float) -> None:
        self._z = z

    def update(self, z: float, t: float) -> None:
        """A reading during the run: raise if the ball jumped onto the no-contact value."""
        prev, self._z = self._z, z
        if self.suspect(z) and math.isfinite(prev) and abs(z - prev) > self.cfg.ball_jump:
            raise RigStopped(
                f"rig watchdog: the ball sensor jumped from z = {prev:+.4f} m to {z:+.4f} m, its no-contact "
                f"reading, at t = {t:.2f} s: the ball lost contact (lifted or bouncing); 0 V written and the run "
                "stopped",
                "ball lost",
            )
