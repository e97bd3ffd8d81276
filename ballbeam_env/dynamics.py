"""The ball-and-beam model, written once as pure, batch-shaped functions.

State ``x = [z, dz, theta, dtheta]`` (m, m/s, rad, rad/s), input ``u`` (V). Every function takes
arrays of any leading batch shape: ``x`` of shape ``(..., 4)`` and ``u`` of shape ``(...)``, so the
single env (batch shape ``()``), the vector env, the EKF and the controllers' design all call the
same code.

The plant is the report's eq. (1)::

    dz/dt      = dz
    ddz/dt     = (5 g / 7)(r_g / L) sin(theta) - (5/7)(L/2 - z)(r_g / L)^2 dtheta^2 cos^2(theta)
    dtheta/dt  = dtheta
    ddtheta/dt = -dtheta / tau + (K / tau) u

A plant option of both plants, the servo motor's deadzone ``PlantParams.u_deadzone`` (0 by
default), replaces ``u`` by :func:`deadzone` ``(u)`` in the servo equation; memoryless, so the
held input stays constant over an interval. A second one, the beam-level offset
``PlantParams.theta_offset`` (0 by default), shifts the angle the ball feels: eq. (1)'s and eqs.
(17)-(18)'s ``theta`` become ``theta + theta_offset`` in the ball's acceleration. Both act in
:func:`step` and :func:`continuous_dynamics` (the plant); the model functions (:func:`ball_acceleration`,
the Euler model and the Jacobian of the report's EKF) keep eq. (1) without them.

The servo subsystem is linear, so :func:`step` integrates it exactly under the zero-order-held
input and integrates the ball with classical Runge-Kutta 4 driven by the exact servo trajectory.
This matches an adaptive RK4(5) solution of eq. (1) at rtol 1e-10 to well below a micrometre
over 2 s (``tests/test_dynamics.py``).
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ballbeam_env._jit import jitable, scalar_overload
from ballbeam_env.params import PlantParams

__all__ = [
    "PLANTS",
    "ball_acceleration",
    "ball_acceleration_friction",
    "friction_scale",
    "continuous_dynamics",
    "jacobian",
    "linearize",
    "euler_step",
    "euler_jacobian",
    "servo_response",
    "step",
    "step_components",
    "euler_step_components",
    "jacobian_terms",
    "accel_terms",
    "friction_acceleration",
    "friction_direction",
    "ops_for",
    "deadzone",
    "PlantRecord",
    "step_scalar",
]

PLANTS = ("ideal", "friction")

_FIVE_SEVENTHS = 5.0 / 7.0

PlantRecord = namedtuple(
    "PlantRecord", ["g", "r_g", "L", "K", "tau", "gain", "mu_s", "mu_r", "u_deadzone", "theta_offset"]
)
PlantRecord.__doc__ = """The fields of :class:`~ballbeam_env.params.PlantParams` the model functions read, as a
record numba can type: compiled kernels call the model functions with one (same units)."""


# Elementwise helpers for floats and arrays alike (the model's functions take either). Python
# calls dispatch on the type; compiled kernels get the float body (``_jit.scalar_overload``).
def _sign_float(v):
    return 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)


def _maximum_float(a, b):
    return a if a >= b else b


def _where_float(cond, a, b):
    return a if cond else b


def _sign(v):
    """``sign(v)`` (0 at 0) of a float or an array."""
    return np.sign(v) if isinstance(v, np.ndarray) else _sign_float(v)


def _maximum(a, b):
    """``max(a, b)`` elementwise, floats or arrays."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.maximum(a, b)
    return _maximum_float(a, b)


def _where(cond, a, b):
    """``a`` where ``cond`` else ``b``, floats or arrays."""
    if isinstance(cond, np.ndarray) or isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.where(cond, a, b)
    return _where_float(cond, a, b)


scalar_overload(_sign, _sign_float)
scalar_overload(_maximum, _maximum_float)
scalar_overload(_where, _where_float)


class _ScalarOps:
    """Elementwise functions for Python floats (one env): the ``math`` module, with the same
    results as NumPy's ufuncs on this platform for sin and cos (checked in the tests)."""

    sin = staticmethod(math.sin)
    cos = staticmethod(math.cos)
    sqrt = staticmethod(math.sqrt)

    @staticmethod
    def where(cond, a, b):
        return a if cond else b

    @staticmethod
    def sign(v):
        return 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)

    @staticmethod
    def maximum(a, b):
        return a if a >= b else b

    @staticmethod
    def logical_not(a):
        return not a


class _ArrayOps:
    """Elementwise functions for arrays (a batch of envs): NumPy's ufuncs."""

    sin = np.sin
    cos = np.cos
    sqrt = np.sqrt
    where = np.where
    sign = np.sign
    maximum = np.maximum
    logical_not = np.logical_not


def ops_for(*values) -> type:
    """The elementwise namespace for ``values``: :class:`_ArrayOps` if any is an ndarray,
    else the (much faster for one env) scalar one. Both give the same numbers."""
    nd = np.ndarray
    for v in values:
        if isinstance(v, nd):
            return _ArrayOps
    return _ScalarOps


@jitable
def deadzone(u, width, ops: type | None = None):
    """The voltage that moves the servo through a motor deadzone of half-width ``width`` (V).

    ``u_eff = sign(u) max(|u| - width, 0)``: no motion while ``|u| <= width`` (the motor and gear
    friction the voltage must overcome), the excess beyond it. Elementwise (floats or arrays;
    ``ops`` an elementwise namespace for other number types, e.g. symbolic ones).
    """
    if ops is not None:
        return ops.sign(u) * ops.maximum(abs(u) - width, 0.0)
    return _sign(u) * _maximum(abs(u) - width, 0.0)


@jitable(inline="always")
def accel_terms(s, c2, dtheta, p: PlantParams):
    """Eq. (1)'s ball acceleration split as ``ddz = G - (L/2 - z) C`` at a servo state.

    ``s`` = sin(theta), ``c2`` = cos^2(theta); returns ``G = (5 g / 7)(r_g / L) sin(theta)`` and
    ``C = (5/7)(r_g / L)^2 dtheta^2 cos^2(theta)``. Elementwise (floats or arrays).
    """
    ratio = p.r_g / p.L
    return _FIVE_SEVENTHS * p.g * ratio * s, _FIVE_SEVENTHS * ratio * ratio * dtheta * dtheta * c2


def ball_acceleration(z: ArrayLike, theta: ArrayLike, dtheta: ArrayLike, p: PlantParams) -> NDArray:
    """Ball acceleration of the frictionless model, eq. (1), in m/s^2."""
    c = np.cos(theta)
    G, C = accel_terms(np.sin(theta), c * c, dtheta, p)
    return G - (0.5 * p.L - z) * C


def friction_scale(theta: ArrayLike, p: PlantParams) -> NDArray:
    """(5 g / 7)(r_g / L) cos(theta): the normal-force factor of eqs. (17)-(18), in m/s^2."""
    return _FIVE_SEVENTHS * p.g * (p.r_g / p.L) * np.cos(theta)


def ball_acceleration_friction(
    z: ArrayLike,
    dz: ArrayLike,
    theta: ArrayLike,
    dtheta: ArrayLike,
    p: PlantParams,
    direction: ArrayLike | None = None,
    v_stick: float = 1e-6,
) -> NDArray:
    """Ball acceleration with static and rolling friction, eqs. (17)-(18), in m/s^2.

    A stationary ball (``|dz| <= v_stick``) starts to roll only when the frictionless acceleration
    exceeds the static-friction threshold, and then by the excess (eq. 17). A rolling ball is
    slowed by rolling friction opposite to its velocity (eq. 18). ``direction`` (-1, 0 or +1 per
    ball) overrides ``sign(dz)``, 0 meaning stationary: :func:`step` fixes it over a substep so
    that each RK4 stage sees the same, smooth, branch of the model.
    """
    a = ball_acceleration(z, theta, dtheta, p)
    n = np.abs(friction_scale(theta, p))
    if direction is None:
        direction = friction_direction(np.asarray(dz, dtype=float), _ArrayOps, v_stick)
    return friction_acceleration(a, n, direction, p, _ArrayOps)


@jitable
def friction_direction(dz, ops: type | None = None, v_stick: float = 1e-6):
    """The friction branch of a ball: 0 if stationary (``|dz| <= v_stick``), else ``sign(dz)``."""
    if ops is not None:
        return ops.where(abs(dz) <= v_stick, 0.0, ops.sign(dz))
    return _where(abs(dz) <= v_stick, 0.0, _sign(dz))


@jitable
def friction_acceleration(a, n, direction, p: PlantParams, ops: type | None = None):
    """Eqs. (17)-(18) from the frictionless acceleration ``a``, the normal-force factor
    ``n = |(5 g / 7)(r_g / L) cos(theta)|`` and the branch ``direction``; elementwise."""
    if ops is not None:
        stationary = ops.sign(a) * ops.maximum(0.0, abs(a) - p.mu_s * n)
        rolling = a - direction * p.mu_r * n
        return ops.where(direction == 0, stationary, rolling)
    stationary = _sign(a) * _maximum(0.0, abs(a) - p.mu_s * n)
    rolling = a - direction * p.mu_r * n
    return _where(direction == 0, stationary, rolling)


def continuous_dynamics(x: ArrayLike, u: ArrayLike, p: PlantParams, plant: str = "ideal") -> NDArray:
    """The right-hand side dx/dt = F(x, u) of eq. (1) (``plant="friction"``: eqs. 17-18), with the
    plant options ``u_deadzone`` and ``theta_offset`` of ``p``."""
    x = np.asarray(x, dtype=float)
    z, dz, th, dth = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    beam = th + p.theta_offset if p.theta_offset else th  # the angle the ball feels
    if plant == "ideal":
        a = ball_acceleration(z, beam, dth, p)
    elif plant == "friction":
        a = ball_acceleration_friction(z, dz, beam, dth, p)
    else:
        raise ValueError(f"unknown plant {plant!r}; known: {PLANTS}")
    u = np.asarray(u, dtype=float)
    if p.u_deadzone:
        u = deadzone(u, p.u_deadzone)
    ddth = (-dth + p.K * u) / p.tau
    return np.stack(np.broadcast_arrays(dz, a, dth, ddth), axis=-1)


def jacobian(x: ArrayLike, p: PlantParams) -> tuple[NDArray, NDArray]:
    """Partial derivatives of eq. (1): ``A = dF/dx`` of shape (..., 4, 4) and ``B = dF/du`` (..., 4).

    These are the report's Appendix A entries alpha, beta, gamma (with the gravity term of beta
    written as 5 g r_g / (7 L) cos(theta), the derivative of eq. 1).
    """
    x = np.asarray(x, dtype=float)
    z, th, dth = x[..., 0], x[..., 2], x[..., 3]
    alpha, beta, gamma = jacobian_terms(z, np.sin(th), np.cos(th), dth, p)
    A = np.zeros(x.shape[:-1] + (4, 4))
    A[..., 0, 1] = 1.0
    A[..., 1, 0] = alpha
    A[..., 1, 2] = beta
    A[..., 1, 3] = gamma
    A[..., 2, 3] = 1.0
    A[..., 3, 3] = -1.0 / p.tau
    B = np.zeros(x.shape[:-1] + (4,))
    B[..., 3] = p.K / p.tau
    return A, B


@jitable(inline="always")
def jacobian_terms(z, s, c, dtheta, p: PlantParams):
    """The non-trivial entries ``alpha = dF_2/dz``, ``beta = dF_2/dtheta``, ``gamma = dF_2/ddtheta``
    of :func:`jacobian` from ``z``, ``s`` = sin(theta), ``c`` = cos(theta); elementwise."""
    ratio2 = (p.r_g / p.L) ** 2
    arm = 0.5 * p.L - z
    alpha = _FIVE_SEVENTHS * ratio2 * dtheta * dtheta * c * c
    beta = p.gain * c + _FIVE_SEVENTHS * arm * ratio2 * dtheta * dtheta * 2.0 * s * c
    gamma = -2.0 * _FIVE_SEVENTHS * arm * ratio2 * dtheta * c * c
    return alpha, beta, gamma


def linearize(p: PlantParams, x0: ArrayLike = (0.0, 0.0, 0.0, 0.0)) -> tuple[NDArray, NDArray]:
    """Continuous-time linearisation (A, B) of eq. (1) at ``x0`` (the origin by default).

    At the origin ``A = [[0,1,0,0],[0,0,g',0],[0,0,0,1],[0,0,0,-1/tau]]``, ``B = [0,0,0,K/tau]``
    with ``g' = 5 g r_g / (7 L)``: a chain of four integrators (the last one leaky).
    """
    A, B = jacobian(np.asarray(x0, dtype=float), p)
    return A, B.reshape(4, 1)


def euler_step(x: ArrayLike, u: ArrayLike, dt: float, p: PlantParams) -> NDArray:
    """One explicit Euler step of eq. (1): the report's eq. (2), the EKF's prediction model.

    (Eq. (2) as printed has the sign of the input term flipped; this is the Euler step of eq. (1).)
    The plant options (deadzone, beam offset) are not part of this model.
    """
    x = np.asarray(x, dtype=float)
    th = x[..., 2]
    u = np.asarray(u, dtype=float)
    out = euler_step_components(x[..., 0], x[..., 1], th, x[..., 3], u, dt, p, np.sin(th), np.cos(th))
    return np.stack(np.broadcast_arrays(*out), axis=-1)


@jitable(inline="always")
def euler_step_components(z, dz, th, dth, u, dt: float, p: PlantParams, s, c):
    """:func:`euler_step` on components (floats or arrays), given ``s`` = sin(th), ``c`` = cos(th)."""
    G, C = accel_terms(s, c * c, dth, p)
    a = G - (0.5 * p.L - z) * C
    return z + dt * dz, dz + dt * a, th + dt * dth, dth + dt * ((-dth + p.K * u) / p.tau)


def euler_jacobian(x: ArrayLike, dt: float, p: PlantParams) -> NDArray:
    """``d euler_step / dx = I + dt A(x)``: the matrix A of the report's Appendix A."""
    A, _ = jacobian(x, p)
    return np.eye(4) + dt * A


def servo_response(
    theta0: ArrayLike, dtheta0: ArrayLike, u: ArrayLike, s: ArrayLike, p: PlantParams
) -> tuple[NDArray, NDArray]:
    """Exact servo angle and rate a time ``s`` after (theta0, dtheta0) under a constant input ``u``
    (the voltage reaching the motor: after :func:`deadzone` when the plant has one).

    ``theta0``, ``dtheta0`` and ``u`` broadcast together (batch shape ``S``); ``s`` is a 1-D array
    of times (shape ``(m,)``); the result has shape ``S + (m,)``.
    """
    s = np.asarray(s, dtype=float)
    w = (p.K * np.asarray(u, dtype=float))[..., None]  # steady-state rate, rad/s
    d = np.asarray(dtheta0, dtype=float)[..., None] - w
    e = np.exp(-s / p.tau)
    theta = np.asarray(theta0, dtype=float)[..., None] + w * s + d * p.tau * (1.0 - e)
    dtheta = w + d * e
    return theta, dtheta


def step(
    x: ArrayLike,
    u: ArrayLike,
    dt: float,
    p: PlantParams,
    plant: str = "ideal",
    substeps: int = 2,
) -> NDArray:
    """Advance the state by ``dt`` seconds with the input ``u`` held (zero-order hold).

    The servo is integrated exactly; the ball by RK4 with ``substeps`` steps driven by the exact
    servo trajectory (driven by :func:`deadzone` ``(u)`` when ``p.u_deadzone`` > 0; the ball feels
    ``theta + p.theta_offset``). With
    ``plant="friction"`` the friction branch of eqs. (17)-(18) is fixed
    over each substep (from the velocity at its start), and a rolling ball whose velocity crosses
    zero stops there (its velocity is set to 0; static friction decides whether it starts again).

    Parameters
    ----------
    x : array_like, shape (..., 4)
        State at the start of the interval.
    u : array_like, shape (...)
        Voltage held over the interval (already saturated).
    dt : float
        Interval length, s.
    p : PlantParams
        Plant parameters.
    plant : {"ideal", "friction"}
        Eq. (1), or eq. (1) with eqs. (17)-(18).
    substeps : int
        RK4 steps for the ball over the interval.

    Returns
    -------
    ndarray, shape (..., 4)
        State at the end of the interval.
    """
    if plant not in PLANTS:
        raise ValueError(f"unknown plant {plant!r}; known: {PLANTS}")
    x = np.asarray(x, dtype=float)
    if x.shape == (4,) and np.ndim(u) == 0:
        z, dz, th, dth = x.tolist()
        return np.array(step_components(z, dz, th, dth, float(u), dt, p, plant, substeps))
    out = step_components(
        x[..., 0], x[..., 1], x[..., 2], x[..., 3], np.asarray(u, dtype=float), dt, p, plant, substeps
    )
    return np.stack(np.broadcast_arrays(*out), axis=-1)


_NODE_CACHE: dict[tuple[float, int, float], tuple[list[float], list[float]]] = {}


def _servo_nodes(dt: float, substeps: int, tau):
    """RK4 node times ``s = 0, h/2, h, ..., dt`` and the servo's decay ``exp(-s / tau)`` there."""
    if isinstance(tau, np.ndarray):  # per-env (randomised) time constants
        nodes = np.arange(2 * substeps + 1) * (0.5 * (dt / substeps))
        return nodes.tolist(), [np.exp(-s / tau) for s in nodes.tolist()]
    key = (dt, substeps, tau)
    hit = _NODE_CACHE.get(key)
    if hit is None:
        nodes = np.arange(2 * substeps + 1) * (0.5 * (dt / substeps))
        hit = _NODE_CACHE[key] = (nodes.tolist(), np.exp(-nodes / tau).tolist())
    return hit


def step_components(z, dz, th, dth, u, dt: float, p: PlantParams, plant: str = "ideal", substeps: int = 2):
    """:func:`step` on the state's components: floats (one env) or arrays of one shape (a batch).

    Returns the tuple ``(z, dz, theta, dtheta)`` after ``dt``. This is the integrator itself;
    :func:`step`, the simulated backend and the vector env all call it. ``p`` may carry arrays
    for ``K`` and ``tau`` (per-env randomised plants).
    """
    friction = plant == "friction"
    nodes, decay = _servo_nodes(dt, substeps, p.tau)
    if ops_for(z, u, p.tau) is _ScalarOps:  # (the components of x are all floats or all arrays)
        return step_scalar(z, dz, th, dth, u, dt, p, friction, substeps, nodes, decay)
    h = dt / substeps
    width = p.u_deadzone
    if isinstance(width, np.ndarray) or width > 0.0:
        u = deadzone(u, width)
    w = p.K * u  # steady-state servo rate, rad/s
    offset = p.theta_offset  # the beam is level at theta = -offset
    d = dth - w
    dtau = d * p.tau
    half_L = 0.5 * p.L
    # The exact servo trajectory at every RK4 node, and eq. (1)'s G and C terms there, as one
    # (nodes, batch) array (the formulas of _node_terms).
    s_col = np.asarray(nodes)[:, None]
    e_col = np.asarray(decay)[:, None] if np.ndim(decay[0]) == 0 else np.stack(decay)
    th_n, dth_n = _servo_at(th, w, d, dtau, s_col, e_col)
    sn = np.sin(th_n + offset) if offset else np.sin(th_n)
    c2 = 1.0 - sn * sn
    G, C = accel_terms(sn, c2, dth_n, p)
    Nf = _FIVE_SEVENTHS * p.g * (p.r_g / p.L) * np.sqrt(c2) if friction else np.zeros(len(nodes))
    for i in range(substeps):
        j = 2 * i
        z, dz = _rk4_substep(
            z, dz, G[j], C[j], G[j + 1], C[j + 1], G[j + 2], C[j + 2], Nf[j], Nf[j + 1], Nf[j + 2],
            h, half_L, p, friction,
        )  # fmt: skip
    return z, dz, th_n[-1], dth_n[-1]


@jitable(inline="always")
def step_scalar(z, dz, th, dth, u, dt, p, friction, substeps, nodes, decay):
    """:func:`step_components` of one env on floats: the model's integrator itself, which the
    compiled kernels (:func:`ballbeam_env.kernels.plant_batch`) run for every env.

    ``p`` is a :class:`~ballbeam_env.params.PlantParams` or a :class:`PlantRecord`; ``friction``
    selects eqs. (17)-(18); ``nodes`` and ``decay`` are the RK4 node times and the servo's decay
    ``exp(-s / tau)`` there (:func:`_servo_nodes`, NumPy's ``exp``). Returns ``(z, dz, theta,
    dtheta)`` after ``dt``.
    """
    h = dt / substeps
    width = p.u_deadzone
    if width > 0.0:
        u = deadzone(u, width)
    w = p.K * u  # steady-state servo rate, rad/s
    offset = p.theta_offset  # the beam is level at theta = -offset
    d = dth - w
    dtau = d * p.tau
    half_L = 0.5 * p.L
    fs = _FIVE_SEVENTHS * p.g * (p.r_g / p.L)
    G0, C0, c2, th_e, dth_e = _node_terms(th, w, d, dtau, nodes[0], decay[0], offset, p)
    N0 = fs * math.sqrt(c2) if friction else 0.0
    for i in range(substeps):
        j = 2 * i
        G1, C1, c2, th_e, dth_e = _node_terms(th, w, d, dtau, nodes[j + 1], decay[j + 1], offset, p)
        N1 = fs * math.sqrt(c2) if friction else 0.0
        G2, C2, c2, th_e, dth_e = _node_terms(th, w, d, dtau, nodes[j + 2], decay[j + 2], offset, p)
        N2 = fs * math.sqrt(c2) if friction else 0.0
        z, dz = _rk4_substep(z, dz, G0, C0, G1, C1, G2, C2, N0, N1, N2, h, half_L, p, friction)
        G0, C0, N0 = G2, C2, N2
    return z, dz, th_e, dth_e


@jitable(inline="always")
def _node_terms(th, w, d, dtau, s, e, offset, p):
    """The exact servo at an RK4 node (time ``s``, decay ``e``), eq. (1)'s ``G``, ``C`` there
    and ``cos^2`` of the angle the ball feels (floats)."""
    th_j, dth_j = _servo_at(th, w, d, dtau, s, e)
    sn = math.sin(th_j + offset)
    c2 = 1.0 - sn * sn
    G, C = accel_terms(sn, c2, dth_j, p)
    return G, C, c2, th_j, dth_j


@jitable(inline="always")
def _rk4_substep(z, dz, G0, C0, G1, C1, G2, C2, N0, N1, N2, h, half_L, p, friction):
    """One RK4 step of length ``h`` for the ball, given eq. (1)'s ``G``, ``C`` (and the normal
    force factors ``N`` for friction) at the step's start, middle and end; floats or arrays.

    With friction the branch (stationary, rolling forward or back) is fixed over the step, and a
    rolling ball whose velocity crossed zero has stopped (static friction decides in the next
    step whether it starts again).
    """
    hh = 0.5 * h
    h6 = h / 6.0
    direction = friction_direction(dz) if friction else 0.0
    # RK4 stages; eq. (1) at the stage's ball position: ddz = G - (L/2 - z) C.
    k1v = G0 - (half_L - z) * C0
    if friction:
        k1v = friction_acceleration(k1v, N0, direction, p)
    k2z = dz + hh * k1v
    k2v = G1 - (half_L - (z + hh * dz)) * C1
    if friction:
        k2v = friction_acceleration(k2v, N1, direction, p)
    k3z = dz + hh * k2v
    k3v = G1 - (half_L - (z + hh * k2z)) * C1
    if friction:
        k3v = friction_acceleration(k3v, N1, direction, p)
    k4z = dz + h * k3v
    k4v = G2 - (half_L - (z + h * k3z)) * C2
    if friction:
        k4v = friction_acceleration(k4v, N2, direction, p)
    z_new = z + h6 * (dz + 2.0 * k2z + 2.0 * k3z + k4z)
    dz_new = dz + h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    if friction:
        dz_new = _where((direction != 0) & (_sign(dz_new) != direction), 0.0, dz_new)
    return z_new, dz_new


@jitable(inline="always")
def _servo_at(th, w, d, dtau, s, e):
    """The exact servo angle and rate a time ``s`` into the interval (``e = exp(-s / tau)``,
    ``w = K u``, ``d = dtheta0 - w``, ``dtau = d tau``); elementwise, as :func:`servo_response`."""
    return th + w * s + dtau * (1.0 - e), w + d * e
