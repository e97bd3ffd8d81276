"""Small pieces the classical agents share: config checks, the linear model, reference
derivatives and the report's voltage ramp (eq. 19).

Nothing here knows the physics: the linear model comes from :func:`ballbeam_env.dynamics.linearize`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import control
import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from ballbeam_env import dynamics
from ballbeam_env.params import PlantParams
from ballbeam_env.validation import check_number, check_vector

__all__ = [
    "check_number",
    "check_vector",
    "discrete_model",
    "dlqr",
    "ReferenceDerivatives",
    "angle_barrier_terms",
    "servo_angle_interval",
    "servo_angle_rows",
    "ServoAngleLimit",
    "VoltageRamp",
    "check_ramp_fields",
]


def discrete_model(
    p: PlantParams, dt: float, x0: Sequence[float] = (0.0, 0.0, 0.0, 0.0)
) -> tuple[NDArray, NDArray]:
    """Zero-order-hold discretisation ``(Ad, Bd)`` of the linearisation of eq. (1) at ``x0``."""
    A, B = dynamics.linearize(p, x0)
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A * dt
    M[:n, n:] = B * dt
    E = scipy.linalg.expm(M)
    return E[:n, :n], E[:n, n:]


def dlqr(A: NDArray, B: NDArray, Q: NDArray, R: NDArray) -> tuple[NDArray, NDArray]:
    """Discrete LQR gain ``K`` (``u = -K x``) and Riccati solution ``P`` by ``control.dlqr``."""
    K, P, _ = control.dlqr(np.atleast_2d(A), np.atleast_2d(B), np.atleast_2d(Q), np.atleast_2d(R))
    return np.asarray(K, dtype=float), np.asarray(P, dtype=float)


def angle_barrier_terms(theta, dtheta, tau: float, m_sum: float, m_prod: float, theta_max: float):
    """``B`` of the two angle-barrier rows ``A_u u + B >= 0`` (``s = +1`` then ``s = -1``), whose
    ``A_u`` are ``-K / tau`` and ``+K / tau``; elementwise, for floats or arrays.

    ``h = theta_max - s theta``, ``h'' + (m1 + m2) h' + m1 m2 h >= 0`` with
    ``theta'' = (K u - dtheta) / tau``; ``m_sum = m1 + m2``, ``m_prod = m1 m2``.
    """
    wt = dtheta / tau
    m = m_sum * dtheta
    return wt - m + m_prod * (theta_max - theta), -wt + m + m_prod * (theta_max + theta)


def servo_angle_rows(
    theta: float, dtheta: float, p, theta_max: float, rates: tuple[float, float]
) -> list[tuple[float, float]]:
    """The exact angle barrier of relative degree 2 for ``|theta| <= theta_max``: per side
    ``s = +1, -1`` the row ``(A_u, B)`` of ``A_u u + B >= 0``, from
    ``h'' + (m1 + m2) h' + m1 m2 h >= 0`` with ``h = theta_max - s theta`` and
    ``theta'' = (K u - dtheta) / tau`` (:func:`angle_barrier_terms`)."""
    m1, m2 = rates
    k_tau = p.K / p.tau
    b_up, b_lo = angle_barrier_terms(theta, dtheta, p.tau, m1 + m2, m1 * m2, theta_max)
    return [(-k_tau, b_up), (k_tau, b_lo)]


def servo_angle_interval(
    theta: float, dtheta: float, p, theta_max: float, rates: tuple[float, float] = (20.0, 20.0)
) -> tuple[float, float]:
    """The voltages ``[lo, hi]`` that keep ``|theta| <= theta_max`` by :func:`servo_angle_rows`
    (for agents that must not drive the servo past its range even without the filter).
    :class:`ServoAngleLimit` gives the same interval faster, for one state at a time."""
    lo, hi = -math.inf, math.inf
    for a_u, b in servo_angle_rows(theta, dtheta, p, theta_max, rates):
        if a_u > 0.0:
            lo = max(lo, -b / a_u)
        elif a_u < 0.0:
            hi = min(hi, -b / a_u)
    return lo, hi


class ServoAngleLimit:
    """``limit(theta, dtheta) -> (lo, hi)``: :func:`servo_angle_interval` for one state in plain
    floats, with the constants computed once (the agents call it every step).

    Parameters
    ----------
    p : PlantParams
        The model (``K / tau > 0``).
    theta_max : float
        The angle bound, rad.
    rates : (float, float)
        ``m1, m2`` of the angle cascade, 1/s.
    """

    def __init__(self, p: PlantParams, theta_max: float, rates: tuple[float, float] = (20.0, 20.0)):
        m1, m2 = rates
        k_tau = p.K / p.tau
        if not k_tau > 0.0:  # (PlantParams keeps K and tau positive)
            raise ValueError(f"ServoAngleLimit needs K / tau > 0, got {k_tau}")
        self._c = (p.tau, m1 + m2, m1 * m2, theta_max, k_tau)

    def __call__(self, theta: float, dtheta: float) -> tuple[float, float]:
        tau, m_sum, m_prod, theta_max, k_tau = self._c
        b_up, b_lo = angle_barrier_terms(theta, dtheta, tau, m_sum, m_prod, theta_max)
        # The rows (-K/tau, b_up) and (K/tau, b_lo), as in servo_angle_interval (a NaN bound is none).
        hi = -b_up / -k_tau
        lo = -b_lo / k_tau
        return (lo if lo > -math.inf else -math.inf), (hi if hi < math.inf else math.inf)

    def clip(self, u: float, theta: float, dtheta: float) -> float:
        """``u`` clipped into the interval at ``(theta, dtheta)``; where the bounds cross, the
        upper one wins (a NaN ``u`` stays NaN)."""
        lo, hi = self(theta, dtheta)
        if lo > u:
            u = lo
        if hi < u:
            u = hi
        return u


class ReferenceDerivatives:
    """Third and fourth derivatives of z_ref by backward differences of the observed ``ddz_ref``.

    The observation carries ``z_ref``, ``dz_ref`` and ``ddz_ref``; feedforward through the servo needs
    two more. Differences of ``ddz_ref`` are exact up to one step of lag for the smooth (sine) parts.
    A jump of ``ddz_ref`` (a new segment, a square edge) would give a spike; the course takes the
    derivatives as zero at such points, and so does this class: a difference above ``jerk_max``
    (m/s^3) is treated as a discontinuity, and the estimates restart from zero.
    """

    def __init__(self, dt: float, jerk_max: float = 2.0):
        self.dt = dt
        self.jerk_max = jerk_max
        self.reset()

    def reset(self) -> None:
        self._dd: float | None = None
        self._ddd: float | None = None

    def update(self, ddz_ref: float) -> tuple[float, float]:
        """Feed this step's ``ddz_ref``; return ``(dddz_ref, ddddz_ref)``."""
        ddd = dddd = 0.0
        if self._dd is not None:
            d = (ddz_ref - self._dd) / self.dt
            if abs(d) <= self.jerk_max:
                ddd = d
                if self._ddd is not None:
                    dddd = (ddd - self._ddd) / self.dt
                self._ddd = ddd
            else:
                self._ddd = None
        self._dd = ddz_ref
        return ddd, dddd


class VoltageRamp:
    """The report's saturation ramp, eq. (19): ``|u| <= min(initial + rate t, maximum)``.

    ``maximum = None`` turns it off (only the env's own saturation then applies).
    """

    def __init__(self, initial: float, rate: float, maximum: float | None):
        self.initial, self.rate, self.maximum = initial, rate, maximum

    def __call__(self, u: float, t: float) -> float:
        if self.maximum is None:
            return u
        lim = min(self.initial + self.rate * t, self.maximum)
        return min(max(u, -lim), lim)


def check_ramp_fields(owner: str, config) -> None:
    """Range checks of the fields of an agent config's :class:`VoltageRamp` (``v_sat_initial``,
    ``v_sat_rate``, ``v_sat_max``; ``v_sat_max = None`` is no ramp)."""
    check_number(owner, "v_sat_initial", config.v_sat_initial, 0.0, 1e3)
    check_number(owner, "v_sat_rate", config.v_sat_rate, 0.0, 1e6)
    if config.v_sat_max is not None:
        check_number(owner, "v_sat_max", config.v_sat_max, 0.0, 1e3, lo_open=True)
