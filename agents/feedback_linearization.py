"""Approximate feedback linearisation after Hauser, Sastry and Kokotovic (1992), the report's
Section III-C, with the friction-aware variant of its Section V-2.

The output ``y = z`` has no well-defined relative degree under eq. (1): the voltage reaches
``z'''`` through the centripetal term, with a coefficient that vanishes at ``dtheta = 0``. The
approximations drop that path so that the input appears first in ``y''''``::

    worse  : xi3 = a sin(theta)                      (the centripetal term dropped altogether)
    better : xi3 = a sin(theta) - b m dtheta^2 c^2   (the exact ball acceleration of eq. 1)
    both   : xi4 = L_f xi3 (drift only),   u = (v - L_f xi4) / L_g xi4

with ``a = 5 g r_g / (7 L)``, ``b = (5/7)(r_g / L)^2``, ``m = L/2 - z``, ``c = cos(theta)``.
The friction-aware variant adds the rolling / static friction of eqs. (17)-(18) to ``xi3`` as
``- sigma mu a cos(theta)`` with ``sigma`` the direction of motion (of the intended motion for a
ball at rest) and ``mu`` = ``mu_r`` rolling, ``mu_s`` at rest; ``L_g L_f^3 h = a K (cos(theta) +
sigma mu sin(theta)) / tau`` stays away from zero while ``tan|theta| < 1 / mu``, the report's
condition ``mu < 1/sqrt(2)`` for ``|theta| < 54.7 deg``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agents.base import ClassicalAgent, register_agent
from agents.common import (
    ReferenceDerivatives,
    ServoAngleLimit,
    VoltageRamp,
    check_number,
    check_ramp_fields,
    check_vector,
)
from ballbeam_env import dynamics
from ballbeam_env.params import ConfigError, PlantParams

__all__ = ["FLAgent", "FLConfig", "gains_from_poles", "model_constants", "output_derivatives", "output_terms"]


def output_derivatives(
    x: ArrayLike, p: PlantParams, better: bool = True, sigma_mu: ArrayLike = 0.0
) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray, NDArray]:
    """The approximate output derivatives and the Lie derivatives of the last one; batch-shaped.

    Parameters
    ----------
    x : array_like, shape (..., 4)
        State ``[z, dz, theta, dtheta]``.
    p : PlantParams
        The model.
    better : bool
        Keep the centripetal term in ``xi3`` (Hauser's better approximation) or drop it.
    sigma_mu : array_like, shape (...)
        Signed friction coefficient ``sigma mu`` (0: frictionless).

    Returns
    -------
    xi1, xi2, xi3, xi4, lf4, lg4 : ndarray, shape (...)
        ``z``, ``dz``, the approximate ``z''`` and ``z'''``, and ``L_f xi4``, ``L_g xi4`` so that
        ``d xi4 / dt = lf4 + lg4 u`` along eq. (1).
    """
    x = np.asarray(x, dtype=float)
    z, dz, th, w = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    sm = np.asarray(sigma_mu, dtype=float)
    xi3, xi4, lf4, lg4 = output_terms(z, dz, th, w, sm, model_constants(p, better), _ARRAY)
    return z, dz, xi3, xi4, lf4, lg4


def model_constants(p: PlantParams, better: bool) -> tuple[float, float, float, float, float]:
    """``(a, b, L/2, tau, K)`` for :func:`output_terms` (``b = 0``: the worse approximation)."""
    b = (5.0 / 7.0) * (p.r_g / p.L) ** 2 if better else 0.0
    return p.gain, b, 0.5 * p.L, p.tau, p.K


def output_terms(z, dz, th, w, sm, constants: tuple[float, float, float, float, float], ops):
    """``xi3, xi4, lf4, lg4`` of :func:`output_derivatives`, elementwise: plain floats for one
    state (``ops`` = the ``math`` namespace of :func:`ballbeam_env.dynamics.ops_for`) or arrays.

    ``constants`` = :func:`model_constants`: ``a = 5 g r_g / (7 L)``, ``b = (5/7)(r_g / L)^2``
    (0 for the worse approximation), ``L/2``, ``tau`` and ``K``.
    """
    a, b, half_L, tau, K = constants
    s, c = ops.sin(th), ops.cos(th)
    m = half_L - z
    w2 = w * w
    xi3 = a * (s - sm * c) - b * m * w2 * c * c
    xi4 = a * w * (c + sm * s) + b * (
        c * c * w2 * dz + 2.0 * m * s * c * w2 * w + (2.0 / tau) * m * c * c * w2
    )
    d1 = -b * (2.0 * s * c * w2 * w + (2.0 / tau) * c * c * w2)
    d2 = b * c * c * w2
    d3 = a * w * (sm * c - s) + b * (
        -2.0 * s * c * w2 * dz + 2.0 * m * w2 * w * (c * c - s * s) - (4.0 / tau) * m * s * c * w2
    )
    d4 = a * (c + sm * s) + b * (2.0 * c * c * w * dz + 6.0 * m * s * c * w2 + (4.0 / tau) * m * c * c * w)
    lf4 = d1 * dz + d2 * xi3 + d3 * w - d4 * w / tau
    lg4 = d4 * K / tau
    return xi3, xi4, lf4, lg4


_SCALAR = dynamics.ops_for(0.0)
_ARRAY = dynamics.ops_for(np.zeros(1))


def gains_from_poles(poles: tuple[float, ...]) -> NDArray:
    """``[k1, k2, k3, k4]`` of eq. (15): ``s^4 + k4 s^3 + k3 s^2 + k2 s + k1`` has roots ``poles``."""
    coeffs = np.real(np.poly(poles))  # [1, k4, k3, k2, k1]
    return coeffs[1:][::-1].copy()


@dataclass(frozen=True)
class FLConfig:
    """Approximate feedback linearisation; the defaults are the report's Table II.

    ``friction`` adds eqs. (17)-(18) to the model the controller inverts (``mu_s``, ``mu_r``:
    ``None`` takes the plant's). ``v_sat_max`` set turns on the ramp of eq. (19) (Table IV:
    0.5 V, 2.5 V/s, 3 V).
    """

    approximation: str = "better"  # "better" or "worse" (Hauser et al.)
    poles: tuple[float, float, float, float] = (-1.12, -2.7, -6.0, -32.5)  # closed-loop poles, 1/s
    friction: bool = False  # invert the friction model of eqs. (17)-(18)
    mu_s: float | None = None  # static friction coefficient (None: the plant's)
    mu_r: float | None = None  # rolling friction coefficient (None: the plant's)
    v_rest: float = 1e-3  # |dz| below this counts as at rest (friction variant), m/s
    theta_limit: float = math.radians(56.0)  # never drive the servo past +-this, rad
    jerk_max: float = 2.0  # larger differences of ddz_ref are discontinuities, m/s^3
    v_sat_initial: float = 0.5  # eq. (19) ramp start, V
    v_sat_rate: float = 2.5  # eq. (19) ramp slope, V/s
    v_sat_max: float | None = None  # eq. (19) ramp ceiling, V; None: no ramp

    def __post_init__(self) -> None:
        o = "fl"
        if self.approximation not in ("better", "worse"):
            raise ConfigError(f"fl.approximation = {self.approximation!r}; allowed 'better' or 'worse'")
        poles = check_vector(o, "poles", self.poles, 4, -1e4, 0.0, hi_open=True)
        object.__setattr__(self, "poles", poles)
        if not isinstance(self.friction, bool):
            raise ConfigError(f"fl.friction must be true or false, got {self.friction!r}")
        for name in ("mu_s", "mu_r"):
            v = getattr(self, name)
            if v is not None:
                check_number(o, name, v, 0.0, 1 / math.sqrt(2), hi_open=True)
        check_number(o, "v_rest", self.v_rest, 0.0, 1.0)
        check_number(o, "theta_limit", self.theta_limit, 0.0, math.pi / 2, lo_open=True, hi_open=True)
        check_number(o, "jerk_max", self.jerk_max, 0.0, 1e6, lo_open=True)
        check_ramp_fields(o, self)


@register_agent("fl")
class FLAgent(ClassicalAgent):
    """Approximate feedback linearisation (eq. 14) with pole placement (eq. 15)::

        v = r'''' - k1 (xi1 - r) - k2 (xi2 - r') - k3 (xi3 - r'') - k4 (xi4 - r''')
        u = (v - L_f xi4) / L_g xi4

    ``r'''`` and ``r''''`` come from differences of the observed ``ddz_ref``
    (:class:`~agents.common.ReferenceDerivatives`). See the module docstring for the approximations.
    """

    Config = FLConfig

    def __init__(self, config=None, context=None):
        super().__init__(config, context)
        c, p = self.config, self.context.plant
        self.k = gains_from_poles(c.poles)
        self._better = c.approximation == "better"
        self._mu_s = p.mu_s if c.mu_s is None else c.mu_s
        self._mu_r = p.mu_r if c.mu_r is None else c.mu_r
        self._ramp = VoltageRamp(c.v_sat_initial, c.v_sat_rate, c.v_sat_max)
        self._ref = self.obs_spec.ref.start
        self._time = self.obs_spec.time
        # What act needs, in plain floats.
        self._model = model_constants(p, self._better)
        self._gains = tuple(self.k.tolist())
        self._angle_limit = ServoAngleLimit(p, c.theta_limit)

    def reset_state(self) -> None:
        self._derivs = ReferenceDerivatives(self.context.dt, self.config.jerk_max)

    def act(self, obs: NDArray) -> float:
        c = self.config
        o = obs.tolist()
        z, dz, th, w = o[0:4]
        j = self._ref
        r, dr, ddr = o[j], o[j + 1], o[j + 2]
        dddr, ddddr = self._derivs.update(ddr)
        k0, k1, k2, k3 = self._gains
        sm = 0.0
        if c.friction:
            if abs(dz) > c.v_rest:
                sm = math.copysign(self._mu_r, dz)
            else:
                # At rest: friction opposes the motion the controller is about to start.
                want = ddr - k0 * (z - r) - k1 * (dz - dr)
                sm = math.copysign(self._mu_s, want) if want != 0.0 else 0.0
        xi3, xi4, lf4, lg4 = output_terms(z, dz, th, w, sm, self._model, _SCALAR)
        v = ddddr - k0 * (z - r) - k1 * (dz - dr) - k2 * (xi3 - ddr) - k3 * (xi4 - dddr)
        if abs(lg4) < 1e-6:
            return 0.0
        u = (v - lf4) / lg4
        # Keep the servo inside +-theta_limit (the linearisation degrades towards 90 deg).
        u = self._angle_limit.clip(u, th, w)
        return self._ramp(u, o[self._time])
