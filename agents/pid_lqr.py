"""The report's PID-wrapped LQR (Section III-B, eq. 12)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.base import ClassicalAgent, register_agent
from agents.common import VoltageRamp, check_number, check_ramp_fields, check_vector, discrete_model, dlqr

__all__ = ["PIDLQRAgent", "PIDLQRConfig", "servo_lqr_gain"]


def servo_lqr_gain(plant, dt: float, Q: tuple[float, float], R: float) -> NDArray:
    """The discrete LQR gain ``G`` (shape (2,)) of the servo subsystem ``[theta, dtheta]``.

    The servo block of the zero-order-hold model of eq. (1) (from ``dynamics.linearize``) with
    ``control.dlqr`` and weights ``diag(Q)``, ``R``.
    """
    Ad, Bd = discrete_model(plant, dt)
    G, _ = dlqr(Ad[2:, 2:], Bd[2:], np.diag(Q), np.array([[R]]))
    return G.reshape(2)


@dataclass(frozen=True)
class PIDLQRConfig:
    """Gains of eq. (12); the defaults are the report's simulation values (Table II).

    ``v_sat_max`` set turns on the voltage ramp of eq. (19), ``min(v_sat_initial + v_sat_rate t,
    v_sat_max)`` (Table IV: 0.5 V, 10 V/s, 3 V).
    """

    kp1: float = 1.2  # position P gain, 1/s
    ki1: float = 0.0  # position I gain, 1/s^2
    kd1: float = 0.0  # position D gain, dimensionless
    kp2: float = 3.0  # velocity P gain, 1/s
    ki2: float = 0.0  # velocity I gain, 1/s^2
    kd2: float = 0.0  # velocity D gain
    kp3: float = 1.0  # angle P gain, 1/s
    ki3: float = 0.0  # angle I gain, 1/s^2
    kd3: float = 0.0  # angle D gain
    Q: tuple[float, float] = (1000.0, 100.0)  # LQR weights on the servo angle and rate errors
    R: float = 1.0  # LQR weight on the voltage
    theta_limit: float = math.radians(56.0)  # the desired angle x3_d is clipped to +-this, rad
    v_sat_initial: float = 0.5  # eq. (19) ramp start, V
    v_sat_rate: float = 10.0  # eq. (19) ramp slope, V/s
    v_sat_max: float | None = None  # eq. (19) ramp ceiling, V; None: no ramp

    def __post_init__(self) -> None:
        o = "pid_lqr"
        for name in ("kp1", "ki1", "kd1", "kp2", "ki2", "kd2", "kp3", "ki3", "kd3"):
            object.__setattr__(self, name, check_number(o, name, getattr(self, name), 0.0, 1e4))
        object.__setattr__(self, "Q", check_vector(o, "Q", self.Q, 2, 0.0, 1e9))
        object.__setattr__(self, "R", check_number(o, "R", self.R, 0.0, 1e9, lo_open=True))
        check_number(o, "theta_limit", self.theta_limit, 0.0, math.pi / 2, lo_open=True)
        check_ramp_fields(o, self)


@register_agent("pid_lqr")
class PIDLQRAgent(ClassicalAgent):
    """PID-wrapped LQR, the report's eq. (12)::

        x2_d = dr - kp1 e1 - ki1 int e1 - kd1 de1                     e1 = x1 - r
        x3_d = (ddr - kp2 e2 - ki2 int e2 - kd2 de2) / g'              e2 = x2 - x2_d
        x4_d = -kp3 e3 - ki3 int e3 - kd3 de3                          e3 = x3 - x3_d
        u    = -G [e3, e4]                                             e4 = x4 - x4_d

    with ``g' = 5 g r_g / (7 L)`` and ``G`` the discrete LQR gain of the servo subsystem
    (``control.dlqr``). ``de1 = x2 - dr`` exactly; ``de2``, ``de3`` are backward differences.
    Integrals are forward-Euler sums. ``x3_d`` is clipped to ``theta_limit``.
    """

    Config = PIDLQRConfig

    def __init__(self, config=None, context=None):
        super().__init__(config, context)
        c, ctx = self.config, self.context
        self.G = servo_lqr_gain(ctx.plant, ctx.dt, c.Q, c.R)
        self._inv_gain = 1.0 / ctx.plant.gain
        self._ramp = VoltageRamp(c.v_sat_initial, c.v_sat_rate, c.v_sat_max)
        self._ref = self.obs_spec.ref.start
        self._time = self.obs_spec.time
        # Everything act needs, as plain floats (one step is a few dozen float operations).
        self._c = (
            c.kp1, c.ki1, c.kd1, c.kp2, c.ki2, c.kd2, c.kp3, c.ki3, c.kd3,
            self._inv_gain, c.theta_limit, *self.G.tolist(), ctx.dt,
        )  # fmt: skip

    def reset_state(self) -> None:
        self._i1 = self._i2 = self._i3 = 0.0
        self._e2_prev: float | None = None
        self._e3_prev: float | None = None

    def act(self, obs: NDArray) -> float:
        kp1, ki1, kd1, kp2, ki2, kd2, kp3, ki3, kd3, inv_gain, theta_limit, g0, g1, dt = self._c
        o = obs.tolist()
        x1, x2, x3, x4 = o[0:4]
        j = self._ref
        r, dr, ddr = o[j], o[j + 1], o[j + 2]
        e1 = x1 - r
        x2d = dr - kp1 * e1 - ki1 * self._i1 - kd1 * (x2 - dr)
        e2 = x2 - x2d
        de2 = 0.0 if self._e2_prev is None else (e2 - self._e2_prev) / dt
        x3d = inv_gain * (ddr - kp2 * e2 - ki2 * self._i2 - kd2 * de2)
        if x3d < -theta_limit:
            x3d = -theta_limit
        elif x3d > theta_limit:
            x3d = theta_limit
        e3 = x3 - x3d
        de3 = 0.0 if self._e3_prev is None else (e3 - self._e3_prev) / dt
        x4d = -kp3 * e3 - ki3 * self._i3 - kd3 * de3
        e4 = x4 - x4d
        u = -(g0 * e3 + g1 * e4)
        self._i1 += e1 * dt
        self._i2 += e2 * dt
        self._i3 += e3 * dt
        self._e2_prev, self._e3_prev = e2, e3
        return self._ramp(u, o[self._time])
