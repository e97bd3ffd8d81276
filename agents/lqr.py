"""LQR on the linearised model with the score's own weights, and reference feedforward."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.base import ClassicalAgent, register_agent
from agents.common import ReferenceDerivatives, ServoAngleLimit, check_number, discrete_model, dlqr
from ballbeam_env.params import ConfigError

__all__ = ["LQRAgent", "LQRConfig", "score_lqr"]


def score_lqr(
    plant, dt: float, q_tracking: float, r_energy: float
) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """``(K, P, Ad, Bd)``: the discrete LQR of the zero-order-hold model linearised at the origin
    for the stage cost ``q_tracking (z - z_ref)^2 + r_energy u^2``, the course score's per-sample
    terms (``control.dlqr``). ``K`` has shape (4,)."""
    Ad, Bd = discrete_model(plant, dt)
    Q = np.zeros((4, 4))
    Q[0, 0] = q_tracking
    K, P = dlqr(Ad, Bd, Q, np.array([[r_energy]]))
    return K.reshape(4), P, Ad, Bd


@dataclass(frozen=True)
class LQRConfig:
    """LQR weights (``None``: the score's weights of the context, 1800 and 5) and feedforward."""

    q_tracking: float | None = None  # weight on (z - z_ref)^2, 1/m^2
    r_energy: float | None = None  # weight on u^2, 1/V^2
    feedforward: bool = True  # track [r, r', r''/a, r'''/a] with the servo feedforward voltage
    jerk_max: float = 2.0  # larger differences of ddz_ref are discontinuities, m/s^3
    theta_limit: float = math.radians(56.0)  # never drive the servo past +-this, rad

    def __post_init__(self) -> None:
        if self.q_tracking is not None:
            check_number("lqr", "q_tracking", self.q_tracking, 0.0, 1e9, lo_open=True)
        if self.r_energy is not None:
            check_number("lqr", "r_energy", self.r_energy, 0.0, 1e9, lo_open=True)
        if not isinstance(self.feedforward, bool):
            raise ConfigError(f"lqr.feedforward must be true or false, got {self.feedforward!r}")
        check_number("lqr", "jerk_max", self.jerk_max, 0.0, 1e6, lo_open=True)
        check_number("lqr", "theta_limit", self.theta_limit, 0.0, math.pi / 2, lo_open=True, hi_open=True)


@register_agent("lqr")
class LQRAgent(ClassicalAgent):
    """``u = u_ff - K (x_hat - x_ref)`` with ``K`` from :func:`score_lqr`.

    With feedforward, ``x_ref = [r, r', r''/a, r'''/a]`` (``a = 5 g r_g / (7 L)``: the state the
    linear model needs to follow ``r`` exactly) and ``u_ff = (r''' + tau r'''') / (a K)``; ``r'''``
    and ``r''''`` are differences of the observed ``ddz_ref``. Without, ``x_ref = [r, 0, 0, 0]``.
    """

    Config = LQRConfig

    def __init__(self, config=None, context=None):
        super().__init__(config, context)
        c, ctx = self.config, self.context
        q = ctx.weights.tracking if c.q_tracking is None else c.q_tracking
        r = ctx.weights.energy if c.r_energy is None else c.r_energy
        self.K, _, _, _ = score_lqr(ctx.plant, ctx.dt, q, r)
        self._a = ctx.plant.gain
        self._ref = self.obs_spec.ref.start
        self._e = np.zeros(4)  # x_hat - x_ref, filled in place each step
        self._aK = self._a * ctx.plant.K
        self._angle_limit = ServoAngleLimit(ctx.plant, c.theta_limit)

    def reset_state(self) -> None:
        self._derivs = ReferenceDerivatives(self.context.dt, self.config.jerk_max)

    def act(self, obs: NDArray) -> float:
        o = obs.tolist()
        z, dz, th, w = o[0:4]
        j = self._ref
        r, dr, ddr = o[j], o[j + 1], o[j + 2]
        e = self._e
        if self.config.feedforward:
            dddr, ddddr = self._derivs.update(ddr)
            a = self._a
            e[0], e[1], e[2], e[3] = z - r, dz - dr, th - ddr / a, w - dddr / a
            u_ff = (dddr + self.context.plant.tau * ddddr) / self._aK
        else:
            e[0], e[1], e[2], e[3] = z - r, dz, th, w
            u_ff = 0.0
        u = u_ff - float(self.K.dot(e))
        return self._angle_limit.clip(u, th, w)
