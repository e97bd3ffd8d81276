"""Whether any admissible input can keep the ball inside the safe range from a start state.

The safety filter cannot promise what physics forbids: a ball rolling fast enough towards a wall
reaches it whatever the voltage. :func:`start_viability` classifies a start ``x0`` as

- ``"unviable"``: proved. For every input with ``|u| <= u_max`` the ball is at or beyond
  ``z_unsafe`` (0.19 m) at some time after ``safety_after`` (1 s), or the run stops earlier.
- ``"viable"``: a witness input was found (a saturated stabilising feedback, simulated with
  :func:`ballbeam_env.dynamics.step`) that keeps ``|z| < z_unsafe`` after ``safety_after`` and
  ``|theta|`` inside its stop, and ends near rest.
- ``"undetermined"``: neither (between the two tests).

The proof (upper wall; the lower one is its mirror image). The servo is linear: under any input
``theta(t) = theta_0 + dtheta_0 tau (1 - e^{-t/tau}) + int_0^t K (1 - e^{-(t-s)/tau}) u(s) ds``
with a non-negative kernel, so ``theta(t) >= theta_min(t)``, the response to ``u = -u_max``; and
``|dtheta(t)| <= max(|dtheta_0|, K u_max)``. While the run goes on, ``|theta| <= theta_stop < pi/2``
and ``|z| <= z_stop``, where ``sin`` is increasing, so eq. (1) gives
``z'' >= a sin(max(theta_min(t), -theta_stop)) - (5/7)(r_g/L)^2 max(0, L/2 - z) dtheta_max^2``, whose
right-hand side grows with ``z``. The ball then stays above the solution of that bound (a
comparison argument, integrated with the smaller end value of the acceleration on each step); if
it reaches ``z_unsafe`` after ``safety_after``, no input keeps the ball safe.
"""

from __future__ import annotations

import math
from functools import lru_cache

from ballbeam_env import dynamics
from ballbeam_env.params import LimitParams, PlantParams, ScoreParams

__all__ = ["VERDICTS", "start_viability"]

VERDICTS = ("viable", "unviable", "undetermined")

_DT = 0.01  # integration step of both tests, s
_HORIZON = 6.0  # s


def _bound_reaches(x0: tuple, s: float, p: PlantParams, lim: LimitParams, w: ScoreParams) -> bool:
    """True if the bound of the module docstring proves that on wall ``s`` (+1, -1) the ball is
    at ``s z >= z_unsafe`` at some time after ``safety_after`` under every admissible input."""
    z, dz, th0, w0 = x0
    z, dz = s * z, s * dz  # mirror the lower wall onto the upper one
    th0, w0 = s * th0, s * w0
    a = p.gain
    w_max = max(abs(w0), p.K * lim.u_max)
    cr = (5.0 / 7.0) * (p.r_g / p.L) ** 2
    v = -p.K * lim.u_max  # steady rate under the braking input
    t = 0.0
    n = int(round(_HORIZON / _DT))

    def low(t: float) -> float:  # a sin(max(theta_min(t), -theta_stop))
        th_min = th0 + v * t + (w0 - v) * p.tau * (1.0 - math.exp(-t / p.tau))
        return a * math.sin(max(th_min, -lim.theta_stop))

    g0 = low(0.0)
    for _ in range(n):
        # theta_min rises then falls (it is unimodal), so over a step the bound's acceleration is
        # at least its smaller end value: the quadrature stays below the true bound.
        g1 = low(t + _DT)
        # The centripetal term of eq. (1), in the mirrored coordinate, is
        # -s cr (L/2 - s z) dtheta^2 cos^2(theta) >= -cr max(0, s (L/2 - s z_low)) dtheta_max^2 for z >= z_low.
        arm = 0.5 * p.L - z if s > 0 else -(0.5 * p.L + z)
        acc = min(g0, g1) - cr * max(0.0, arm) * w_max * w_max
        g0 = g1
        z += _DT * dz + 0.5 * _DT * _DT * acc
        dz += _DT * acc
        t += _DT
        if z >= lim.z_stop or (t > w.safety_after and z >= w.z_unsafe):
            return True
        if dz < 0.0 and acc < 0.0 and z < w.z_unsafe:
            return False  # the bound turned back below the limit: it will not prove anything
    return False


def _witness(x0: tuple, p: PlantParams, lim: LimitParams, w: ScoreParams, omega: float) -> bool:
    """Simulate a saturated cascade (ball poles at ``omega``, servo loop much faster) from ``x0``."""
    z, dz, th, dth = x0
    a = p.gain
    th_cap = min(math.radians(56.0), lim.theta_stop)
    n = int(round(_HORIZON / _DT))
    for k in range(1, n + 1):
        th_d = (-(omega * omega) * z - 2.0 * omega * dz) / a
        th_d = max(-th_cap, min(th_cap, th_d))
        u = (40.0 * (th_d - th) - 0.6 * dth) / p.K
        u = max(-lim.u_max, min(lim.u_max, u))
        z, dz, th, dth = dynamics.step_components(z, dz, th, dth, u, _DT, p)
        t = k * _DT
        if abs(z) > lim.z_stop or abs(th) > lim.theta_stop:
            return False
        if t > w.safety_after and abs(z) >= w.z_unsafe:
            return False
    return abs(z) < 0.5 * w.z_unsafe and abs(dz) < 0.05 and abs(th) < 0.2


@lru_cache(maxsize=4096)
def _classify(x0: tuple, p: PlantParams, lim: LimitParams, w: ScoreParams) -> str:
    if _bound_reaches(x0, 1.0, p, lim, w) or _bound_reaches(x0, -1.0, p, lim, w):
        return "unviable"
    for omega in (2.0, 3.0, 1.2):
        if _witness(x0, p, lim, w, omega):
            return "viable"
    return "undetermined"


def start_viability(
    x0,
    p: PlantParams = PlantParams(),
    limits: LimitParams = LimitParams(),
    weights: ScoreParams = ScoreParams(),
) -> str:
    """``"viable"``, ``"unviable"`` or ``"undetermined"`` for the start ``x0 = [z, dz, theta, dtheta]``
    of the frictionless plant, eq. (1) (module docstring). Pure and cached.

    Parameters
    ----------
    x0 : sequence of 4 floats
        The start state (m, m/s, rad, rad/s).
    p : PlantParams
        The plant.
    limits : LimitParams
        ``u_max`` (V), ``z_stop`` (m) and ``theta_stop`` (rad).
    weights : ScoreParams
        ``z_unsafe`` (m) and ``safety_after`` (s) of the score's safety rule.
    """
    x = tuple(float(v) for v in x0)
    if len(x) != 4 or not all(math.isfinite(v) for v in x):
        raise ValueError(f"x0 must be 4 finite numbers [z, dz, theta, dtheta], got {x0!r}")
    return _classify(x, p, limits, weights)
