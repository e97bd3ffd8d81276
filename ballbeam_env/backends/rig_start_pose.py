"""The start pose on hardware: a slow PD move of the servo to ``theta0``, then the ball placed by hand.

The start state ``x0`` cannot be forced on a rig. :class:`StartPoseMove` moves the servo to
``theta0 = x0[2]`` at the control rate, limited to ``reset_u_max``, holds it there for
``reset_settle`` s and, if ``ball_wait > 0``, keeps holding until the ball has been within
``ball_tolerance`` of ``z0 = x0[0]`` for ``ball_settle`` s (the operator places it). A ball
sensor that reads its no-contact value does not count as a ball until the ball has been seen
elsewhere (:class:`~ballbeam_env.backends.rig_limits.BallContact`): roll the ball in from an end.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass

from numpy.typing import NDArray

from ballbeam_env.backends.rig_config import RigConfig
from ballbeam_env.backends.rig_errors import RigStopped
from ballbeam_env.backends.rig_limits import BallContact

__all__ = ["PoseIO", "StartPoseMove"]


@dataclass(frozen=True)
class PoseIO:
    """What the move needs from the backend."""

    write: Callable[[float], None]  # command a voltage, V
    sample: Callable[[], NDArray]  # read [z, theta] and check the servo's limits
    wait: Callable[[float], None]  # wait until a time of ``now`` (and check for signals)
    now: Callable[[], float]  # the loop's clock, s
    log: Callable[
        [tuple], None
    ]  # one log row: (phase, k, t, lateness, round_trip, z, theta, u_cmd, u_sent, miss)


class StartPoseMove:
    """One move to the start pose (see the module docstring); :meth:`run` returns the last measurement."""

    def __init__(self, config: RigConfig, dt: float, io: PoseIO, contact: BallContact | None = None):
        self.cfg = config
        self.dt = dt
        self.io = io
        self.contact = contact if contact is not None else BallContact(config, None)
        self.k = 0
        self.t_start = self.tick = 0.0
        self.prev_th = 0.0

    def run(self, theta0: float, z0: float) -> NDArray:
        self.io.write(0.0)
        y = self.io.sample()
        self.t_start = self.tick = self.io.now()
        self.k = 0
        self.prev_th = y[1]
        y = self._servo(theta0, y)
        if self.cfg.ball_wait <= 0:
            return y
        print(
            f"rig: servo at {math.degrees(theta0):.1f} deg; place the ball at z = {z0:+.3f} m",
            file=sys.stderr,
        )
        y = self._ball(theta0, z0, y)
        print("rig: ball in place; release it now", file=sys.stderr)
        return y

    def _hold(self, theta0: float, y: NDArray) -> NDArray:
        """One tick of the PD loop at ``theta0``: write, log, wait for the next tick, sample."""
        cfg = self.cfg
        th = y[1]
        rate = (th - self.prev_th) / self.dt if self.k else 0.0
        self.prev_th = th
        u = cfg.reset_kp * (theta0 - th) - cfg.reset_kd * rate
        u = min(max(u, -cfg.reset_u_max), cfg.reset_u_max)
        self.io.write(u)
        self.io.log(("reset", self.k, self.tick - self.t_start, 0.0, 0.0, y[0], y[1], u, u, 0))
        self.k += 1
        self.tick += self.dt
        self.io.wait(self.tick)
        y = self.io.sample()
        self.contact.place(float(y[0]))  # the ball may be rolled in while the servo still moves
        return y

    def _servo(self, theta0: float, y: NDArray) -> NDArray:
        cfg = self.cfg
        held = 0.0
        for _ in range(int(math.ceil(cfg.reset_timeout / self.dt)) + 2):  # bounded: reset_timeout
            y = self._hold(theta0, y)
            held = held + self.dt if abs(y[1] - theta0) <= cfg.reset_tolerance else 0.0
            if held >= cfg.reset_settle:
                return y
            if self.tick - self.t_start > cfg.reset_timeout:
                break
        raise RigStopped(
            f"rig reset: the servo did not reach {math.degrees(theta0):.1f} deg within "
            f"{cfg.reset_timeout:g} s (at {math.degrees(y[1]):.1f} deg); 0 V written",
            "reset",
        )

    def _ball(self, theta0: float, z0: float, y: NDArray) -> NDArray:
        cfg = self.cfg
        t_ball = self.tick - self.t_start
        held = 0.0
        for _ in range(int(math.ceil(cfg.ball_wait / self.dt)) + 2):  # bounded: ball_wait
            y = self._hold(theta0, y)
            present = self.contact.seen and abs(y[0] - z0) <= cfg.ball_tolerance
            held = held + self.dt if present else 0.0
            if held >= cfg.ball_settle:
                return y
            if self.tick - self.t_start - t_ball > cfg.ball_wait:
                break
        if not self.contact.seen:
            raise RigStopped(
                f"rig reset: no ball seen within {cfg.ball_wait:g} s: the sensor reads z = {y[0]:+.4f} m, its "
                "no-contact value (a lifted ball reads 0 V); roll the ball in from an end of the beam to "
                f"z = {z0:+.3f} m; 0 V written",
                "reset",
            )
        raise RigStopped(
            f"rig reset: the ball was not held within {cfg.ball_tolerance * 100:g} cm of "
            f"z = {z0:+.3f} m within {cfg.ball_wait:g} s (at {y[0]:+.3f} m); 0 V written",
            "reset",
        )
