"""A guaranteed bound on the EKF's estimation error, computed from what an agent observes.

The safety filter sees the EKF's estimate ``x_hat_k`` and the voltage ``u_{k-1}`` commanded over
the last interval, not the state. The EKF's covariance recursion (:mod:`ballbeam_env.observer`)
depends only on the estimates and the known ``P0, Q, R``, so :class:`ErrorBound` replicates it
(calling the same functions) and knows the EKF's gain ``K_k`` exactly. With ``x_p`` the EKF's
prediction (the Euler step, eq. 2), ``Phi`` the exact flow of eq. (1) over ``dt`` under the held
input (:func:`ballbeam_env.dynamics.step`), ``u~`` the voltage the plant actually received (the
command ``d`` steps earlier with an input delay of ``d``) and ``n_k`` the measurement error, the
error ``e_k = x_k - x_hat_k`` obeys exactly::

    e_k = (I - K_k H) (x_k - x_p) - K_k n_k
    x_k - x_p = [Phi(x_{k-1}, u~) - Phi(x_hat_{k-1}, u~)] + [Phi(x_hat_{k-1}, u~) - x_p]
              =  J_k e_{k-1} + r_k                    +   o_k

with ``J_k`` the Jacobian of ``Phi`` at ``x_hat_{k-1}`` (by finite differences of
:func:`~ballbeam_env.dynamics.step_components`), ``o_k`` known (the EKF's model error at its own
estimate: Euler against the exact flow, the commanded against the applied voltage) and ``r_k``
the rest: the second-order remainder of ``Phi`` and an unmodelled ball acceleration ``|f| <= F``
(friction), bounded on the ball's rows by ``|r_z| <= dt^2 F / 2`` and
``|r_v| <= dt (F + sum_ij Hbar_ij sigma_i sigma_j)``, ``|r_z| <= dt |r_v| / 2`` (``Hbar`` bounds the Hessian of eq. (1)'s
ball acceleration over the current error box, counted twice for the flow over one interval).

The bound is an ellipsoid with a centre, ``e_k in c_k + {d : d' S_k^-1 d <= 1}``, propagated with
the exact linear part and outer ellipsoids of the Minkowski sums (for any ``beta > 0``,
``E(S1) + E(S2)`` lies in ``E((1 + beta) S1 + (1 + 1/beta) S2)``; ``beta`` minimises the trace; a
box of half-widths ``b`` in ``m`` coordinates lies in ``E(m diag(b^2))``; the rounding of the
replicated EKF and of the finite differences is covered by a relative ``1e-7`` of the box on
every entry)::

    c_k = (I - K H)(J c_{k-1} + o_k)
    S_k = (I - K H)[J S_{k-1} J' (+) box(r)](I - K H)'  (+)  K box(n) K'

*The measurement cut.* The EKF weighs its measurement with a small gain (``R = 0.01 m^2``), so
the recursion above forgets the start's unknown speed only with the EKF's own time constant
(about 2 s). But the measurement itself says more: the EKF's update ``x_hat_k = x_p + K_k nu_k``
gives back its innovation ``nu_k`` (``H K_k`` is invertible), so the filter knows
``y_k - H x_hat_k = (I - H K_k) nu_k`` and with it ``H e_k = y_k - H x_hat_k - n_k`` up to the
measurement error. Each of the two measured coordinates ``i`` (``z``, ``theta``) then cuts the
ellipsoid by the slab ``|e_i - m_i| <= delta_i`` (``delta_i`` = the noise bound plus ``1e-10``
for the rounding of the reconstruction): the points of ``c + E(S)`` with ``e_i - c_i = t`` form
the ellipsoid ``c + s t / g + E((1 - t^2 / g)(S - s s' / g))`` (``s = S e_i``, ``g = S_ii``), and
their union over the ``t`` the slab leaves, ``[lo, hi]``, lies in
``c + s mid / g + E((1 - t_min^2 / g)(S - s s' / g)) (+) segment(s half / g)`` (``mid``, ``half``:
centre and half-width of ``[lo, hi]``, ``t_min`` its smallest ``|t|``), which replaces the
ellipsoid when its trace is smaller. With exact measurements this finds the ball's and the servo's
speeds within a few samples (the correlation the dynamics builds between a speed and the next
position), instead of the EKF's seconds. The cut is applied only when the measurement errors are
bounded as assumed: exact measurements (no noise, no encoder in the env's context) or an explicit
``noise`` bound. A slab that misses the ellipsoid means the assumptions failed (counted in
:attr:`ErrorBound.inconsistent`; the cut is then skipped).

*Friction in the centre.* On a plant with friction (eqs. 17-18; the context's ``plant_model``
``"friction"``, its nominal ``mu_s, mu_r``) the EKF still predicts with eq. (2): a ball held by
static friction near a wall, on a beam tilted towards it, is a ball accelerating in the EKF's
model, and its velocity estimate settles at a bias (+2.4 cm/s on the hardware-like safety test,
the ball at rest). With ``model = "friction"`` the flow that carries the centre is eqs. (17)-(18)
(:func:`~ballbeam_env.dynamics.step_components`, the same integrator as the env's), so ``o_k``
holds the friction the model predicts at the centre and the corrected estimate ``x_hat + c`` is
no longer biased by it; the Jacobian stays that of eq. (1) (friction is not differentiable at
rest). What this leaves out is friction at the true state against friction at the centre, which
differ by at most ``2 F`` (``F = max(mu_s, mu_r) a``; a sign of ``dz`` or a stuck/rolling branch
the centre gets wrong): the remainder covers it when ``accel`` is given (the filter's
``friction_in_bound`` passes ``2 F``), and otherwise it is not bounded, as friction was not before.

It starts at the first estimate ``[y_z, 0, y_theta, 0]`` with ``S_0`` holding the documented start
set, ``(dz_0 / V0)^2 + (dtheta_0 / W0)^2 <= 1`` and the first measurement's error. The filter then
uses ``x_hat_k + c_k`` as its state and ``S_k`` for the margins (:func:`agents.cbf.row_margins`).

What the bound assumes: the plant is the bound's ``model`` up to the acceleration ``|f| <= F``, with the
parameters the filter knows; the measurement errors stay within ``noise`` (``|n_z| <= n_z``,
``|n_theta| <= n_theta``; noise-free measurements with the encoder's quantisation ``q / 2``
are covered exactly, Gaussian noise only up to the bound given); the filter knows the input delay;
and the true start lies in the start set.

The arithmetic is written once on components (each a Python float for one env, a NumPy array of
the envs for a batch, as :mod:`ballbeam_env.observer` is): plain floats make one env's step fast.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from numpy.typing import NDArray

from ballbeam_env import dynamics
from ballbeam_env.observer import ekf_predict_components, ekf_update_components, measurement_variances
from ballbeam_env.params import EKFParams, PlantParams

__all__ = ["ErrorBound", "minkowski_components", "section_components"]

_FD_STEP = 1e-6  # relative step of the finite-difference Jacobian
_RECON = 1e-10  # bound on the rounding of the reconstructed measurement residual, m or rad
_R4 = range(4)


def _weights(t1, t2, ops):
    """The factors ``(1 + beta, 1 + 1/beta)`` of :func:`minkowski_components` for traces ``t1, t2``."""
    both = (t1 > 0.0) & (t2 > 0.0)
    beta = ops.sqrt(ops.where(both, t2, 1.0) / ops.where(both, t1, 1.0))
    return ops.where(both, 1.0 + beta, 1.0), ops.where(both, 1.0 + 1.0 / beta, 1.0)


def minkowski_components(S1, S2, ops):
    """An outer ellipsoid of the Minkowski sum ``E(S1) + E(S2)``: ``(1 + beta) S1 + (1 + 1/beta) S2``
    with the trace-minimising ``beta = sqrt(tr S2 / tr S1)``, exact when either is zero; ``S1, S2``
    are 4x4 nested lists of components (floats or arrays)."""
    f1, f2 = _weights(sum(S1[i][i] for i in _R4), sum(S2[i][i] for i in _R4), ops)
    return [[f1 * S1[i][j] + f2 * S2[i][j] for j in _R4] for i in _R4]


def _diag_plus(S, d, ops):
    """:func:`minkowski_components` of ``S`` and the diagonal matrix ``d`` (4 components)."""
    f1, f2 = _weights(sum(S[i][i] for i in _R4), sum(d), ops)
    out = [[f1 * S[i][j] for j in _R4] for i in _R4]
    for i in _R4:
        out[i][i] = out[i][i] + f2 * d[i]
    return out


def _sandwich(A, S):
    """``A S A'`` for 4x4 nested lists of components (``S`` symmetric); exactly symmetric."""
    (S00, S01, S02, S03), (_, S11, S12, S13), (_, _, S22, S23), (_, _, _, S33) = S
    T = []
    for a0, a1, a2, a3 in A:  # the rows of A S
        T.append(
            (
                a0 * S00 + a1 * S01 + a2 * S02 + a3 * S03,
                a0 * S01 + a1 * S11 + a2 * S12 + a3 * S13,
                a0 * S02 + a1 * S12 + a2 * S22 + a3 * S23,
                a0 * S03 + a1 * S13 + a2 * S23 + a3 * S33,
            )
        )
    out = [[None] * 4 for _ in _R4]
    for i in _R4:
        t0, t1, t2, t3 = T[i]
        for j in range(i, 4):
            b0, b1, b2, b3 = A[j]
            out[i][j] = out[j][i] = t0 * b0 + t1 * b1 + t2 * b2 + t3 * b3
    return out


def section_components(c, S, m, delta, i, ops):
    """The error set ``c + E(S)`` cut by the slab ``|e_i - m| <= delta`` (module docstring).

    ``c`` (4 components), ``S`` (4x4 nested components), ``m`` and ``delta`` components, ``i`` the
    measured coordinate. Returns the new ``(c, S)`` and whether the slab missed the ellipsoid
    (the assumptions failed; the set is then left as it was)."""
    g = S[i][i]
    col = S[i]  # (S is symmetric: its row i is its column)
    nu = m - c[i]
    sq = ops.sqrt(ops.maximum(g, 0.0))
    lo = ops.maximum(nu - delta, -sq)
    hi = -ops.maximum(-(nu + delta), -sq)
    bad = lo > hi + 1e-9 * sq + 1e-15
    use = (g > 1e-300) & ops.logical_not(bad)
    scalar = ops is dynamics._ScalarOps
    if scalar and not use:
        return c, S, bad
    gs = ops.where(use, g, 1.0)
    lo = ops.where(use, lo, 0.0)
    hi = ops.where(use, ops.maximum(hi, lo), 0.0)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    straddle = (lo <= 0.0) & (hi >= 0.0)
    t_min = ops.where(straddle, 0.0, -ops.maximum(-abs(lo), -abs(hi)))
    scale = ops.maximum(1.0 - t_min * t_min / gs, 0.0)
    v = [col[k] / gs for k in _R4]  # s / g
    # The section scale (S - s s' / g) and the segment (half s / g)(half s / g)', summed as in
    # minkowski_components (their traces first).
    tr_S = S[0][0] + S[1][1] + S[2][2] + S[3][3]
    tr_v = v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + v[3] * v[3]
    tr_sec = scale * (tr_S - (col[0] * v[0] + col[1] * v[1] + col[2] * v[2] + col[3] * v[3]))
    f1, f2 = _weights(tr_sec, half * half * tr_v, ops)
    better = use & (f1 * tr_sec + f2 * half * half * tr_v < tr_S)
    if scalar and not better:
        return c, S, bad
    a1, a2 = f1 * scale, f2 * half * half
    new = [[None] * 4 for _ in _R4]
    for a in _R4:
        for b in range(a, 4):
            val = a1 * (S[a][b] - col[a] * v[b]) + a2 * (v[a] * v[b])
            new[a][b] = new[b][a] = val if scalar else ops.where(better, val, S[a][b])
    c = [ops.where(better, c[k] + mid * v[k], c[k]) for k in _R4]
    return c, new, bad


class ErrorBound:
    """The guaranteed error set ``c + E(S)`` of the EKF's estimate for ``n`` envs (module docstring).

    Parameters
    ----------
    plant : PlantParams
        The model of the plant (and of the EKF).
    tuning : EKFParams
        The env's EKF tuning (``P0``, ``Q``, ``R``, eq. 16).
    dt : float
        Control period, s.
    start : (float, float)
        ``V0, W0``: the start set's bound on the ball's and the servo's speed, m/s and rad/s.
    noise : (float, float)
        Bounds on the measurement errors of ``z`` (m) and ``theta`` (rad).
    accel : float
        ``F``: bound on an unmodelled ball acceleration (friction), m/s^2.
    delay : int
        The plant's input delay, steps.
    u_max : float
        Input bound, V (bounds the servo rate inside an interval).
    measured : bool
        Cut the set by the measurements (module docstring): only when their errors are within
        ``noise``.
    model : {"ideal", "friction"}
        The plant model of the flow ``Phi`` that carries the centre (``"friction"``: eqs. 17-18
        with the plant's nominal friction, so the centre holds the EKF's error from the friction
        its eq. (2) lacks; module docstring, "Friction in the centre"). The Jacobian is always
        that of eq. (1), smooth.
    z_stop : float
        The largest ``|z|`` of a run (``LimitParams.z_stop``: beyond it the run stops), m; it
        bounds the centripetal term's arm ``L/2 - z`` in the remainder.

    Attributes
    ----------
    c, S : ndarray
        The centre (n, 4) and shape (n, 4, 4) of every env's error set.
    inconsistent : int
        Measurement cuts that missed the set (the assumptions failed), since the last resize.
    """

    def __init__(
        self,
        plant: PlantParams,
        tuning: EKFParams,
        dt: float,
        start: tuple[float, float],
        noise: tuple[float, float] = (0.0, 0.0),
        accel: float = 0.0,
        delay: int = 0,
        u_max: float = 10.0,
        measured: bool = True,
        model: str = "ideal",
        z_stop: float = 0.25,
    ):
        if model not in dynamics.PLANTS:
            raise ValueError(f"model = {model!r}; known: {list(dynamics.PLANTS)}")
        self.model = model
        self.plant, self.tuning, self.dt = plant, tuning, dt
        self.start_speed, self.start_rate = float(start[0]), float(start[1])
        self.noise = (float(noise[0]), float(noise[1]))
        self.accel = float(accel)
        self.delay = int(delay)
        self.u_max = float(u_max)
        self.measured = bool(measured)
        self.z_stop = float(z_stop)
        self.resize(0)

    def resize(self, n: int) -> None:
        """Memory for ``n`` envs, none started."""
        self.n = n
        self.inconsistent = 0
        self.started = np.zeros(n, dtype=bool)
        zero = 0.0 if n == 1 else np.zeros(n)  # one env on floats, a batch on arrays
        self._x = [zero] * 4  # the last estimate
        self._y_z = zero  # the last ball measurement, recovered from the EKF's update (measurement)
        self._P = [zero] * 10  # the EKF's covariance, observer.P_UPPER order
        self._c = [zero] * 4
        self._S = [[zero] * 4 for _ in _R4]
        self.history = [deque([0.0] * self.delay) for _ in range(n)]

    # ---------------------------------------------------------------- views (arrays, (n, ...))
    @property
    def c(self) -> NDArray:
        arr = np.array(self._c, dtype=float)  # (4,) for one env, (4, n) for a batch
        return arr.reshape(1, 4) if self.n == 1 else arr.T.copy()

    @property
    def S(self) -> NDArray:
        arr = np.array(self._S, dtype=float)
        return arr.reshape(1, 4, 4) if self.n == 1 else np.ascontiguousarray(arr.transpose(2, 0, 1))

    @property
    def P(self) -> tuple[NDArray, ...]:
        return tuple(np.array(v, dtype=float).reshape(self.n) for v in self._P)

    def shape_entries(self) -> list:
        """The shape ``S`` as 4x4 nested components (floats for one env)."""
        return self._S

    def measurement_z(self):
        """The last ball-position measurement ``y_z`` (a float for one env, an array for a batch),
        recovered from the EKF's update (``x_hat = x_p + K nu``, ``y = H x_p + nu``; exact up to
        rounding): what :class:`agents.rest_estimate.RestEstimate` averages."""
        return self._y_z

    def centre(self) -> list:
        """The centre ``c`` as 4 components (floats for one env)."""
        return self._c

    # ---------------------------------------------------------------- the recursion
    def advance(self, x_hat, u_cmd, start) -> None:
        """Advance every env to its new estimate: ``x_hat`` 4 components, ``u_cmd`` the voltage the
        EKF was told was applied over the last interval, ``start`` whether the env starts its
        episode here (floats and a bool for one env; arrays of the envs for a batch). Envs that
        start take ``x_hat`` as their first estimate; the others run the recursion."""
        one = self.n == 1
        if one:
            if start:
                self._start_one(x_hat)
                self._y_z = x_hat[0]  # the first estimate is [y_z, 0, y_theta, 0]
            else:
                ua = self._applied(0, u_cmd)
                self._c, self._S, self._P, bad, self._y_z = self._step(u_cmd, ua, x_hat, dynamics._ScalarOps)
                self.inconsistent += int(bad)
            self._x = list(x_hat)
            self.started[0] = True
            return
        go = ~start
        y_z = np.array(x_hat[0], dtype=float)  # (the first estimate of a start is [y_z, 0, y_theta, 0])
        if go.any():
            ua = np.array([self._applied(i, float(u_cmd[i])) if go[i] else 0.0 for i in range(self.n)])
            c, S, P, bad, y_step = self._step(u_cmd, ua, x_hat, dynamics._ArrayOps)
            y_z = np.where(go, y_step, y_z)
            self.inconsistent += int((bad & go).sum())
            keep = lambda new, old: np.where(go, new, old)  # noqa: E731
            self._c = [keep(a, b) for a, b in zip(c, self._c, strict=True)]
            self._S = [[keep(S[i][j], self._S[i][j]) for j in _R4] for i in _R4]
            self._P = [keep(a, b) for a, b in zip(P, self._P, strict=True)]
        if start.any():
            self._start_rows(start)
        self._x = [np.array(v, dtype=float) for v in x_hat]
        self._y_z = y_z
        self.started[:] = True

    def _first_set(self):
        """``c_0, S_0, P_0`` of a start (module docstring), as floats."""
        nz, nth = self.noise
        S = [[0.0] * 4 for _ in _R4]
        S[1][1] = self.start_speed**2
        S[3][3] = self.start_rate**2
        S = _diag_plus(S, [2.0 * nz * nz, 0.0, 2.0 * nth * nth, 0.0], dynamics._ScalarOps)
        p0 = float(self.tuning.P0)
        P = [p0 if j in (0, 4, 7, 9) else 0.0 for j in range(10)]  # P0 I
        return [0.0] * 4, S, P

    def _start_one(self, x_hat) -> None:
        self._c, self._S, self._P = self._first_set()
        self.history[0] = deque([0.0] * self.delay)

    def _start_rows(self, rows: NDArray) -> None:
        c0, S0, P0 = self._first_set()
        self._c = [np.where(rows, a, b) for a, b in zip(c0, self._c, strict=True)]
        self._S = [[np.where(rows, S0[i][j], self._S[i][j]) for j in _R4] for i in _R4]
        self._P = [np.where(rows, a, b) for a, b in zip(P0, self._P, strict=True)]
        for i in np.flatnonzero(rows):
            self.history[i] = deque([0.0] * self.delay)

    def _applied(self, i: int, u: float) -> float:
        """The voltage the plant received over the last interval (the command ``delay`` steps ago)."""
        h = self.history[i]
        if not self.delay:
            return u
        h.append(u)
        return h.popleft()

    def _step(self, u, ua, x_hat, ops):
        """One step of the recursion (module docstring) on components, from the stored estimate,
        covariance and set; returns the new ``c, S, P`` and whether a measurement missed the set."""
        xp, P, c, S = self._x, self._P, self._c, self._S
        zero = 0.0 * xp[0]
        x_p, P_p = ekf_predict_components(tuple(xp), tuple(P), u, self.dt, self.plant, self.tuning)
        R_z, R_th = measurement_variances(xp[0], self.tuning)
        k_z, P_new = ekf_update_components((zero,) * 4, P_p, 1.0, 0.0, R_z, R_th)  # K times (1, 0)
        k_th, _ = ekf_update_components((zero,) * 4, P_p, 0.0, 1.0, R_z, R_th)  # K times (0, 1)
        xc = [xp[i] + c[i] for i in _R4]  # the centre of the last set: the flow is linearised there
        phi, J = self._flow(xc, ua, ops)
        r_z, r_v = self._remainder(xc, S, ops)
        S_pre = _sandwich(J, S)
        # Rounding in the replicated EKF and the finite differences: a relative 1e-7 of the
        # error box on every entry (measured below 1e-9 in the tests), plus 1e-12.
        rnd = [1e-7 * ops.sqrt(ops.maximum(S_pre[i][i], 0.0)) + 1e-12 for i in _R4]
        b = (r_z + rnd[0], r_v + rnd[1], rnd[2], rnd[3])
        S_pre = _diag_plus(S_pre, [4.0 * v * v for v in b], ops)  # a box of 4 lies in E(4 diag(b^2))
        IKH = [
            [(1.0 if i == j else 0.0) - (k_z[i] if j == 0 else k_th[i] if j == 2 else 0.0) for j in _R4]
            for i in _R4
        ]
        o = [phi[i] - x_p[i] for i in _R4]
        c = [IKH[i][0] * o[0] + IKH[i][1] * o[1] + IKH[i][2] * o[2] + IKH[i][3] * o[3] for i in _R4]
        S = _sandwich(IKH, S_pre)
        nz, nth = self.noise
        if nz or nth:
            N = [
                [2.0 * nz * nz * k_z[i] * k_z[j] + 2.0 * nth * nth * k_th[i] * k_th[j] for j in _R4]
                for i in _R4
            ]
            S = minkowski_components(S, N, ops)
        bad = zero != zero  # False, in the batch's shape
        # The innovation from x_hat - x_p = K nu (rows z and theta), then m = y - H x_hat.
        d0, d2 = x_hat[0] - x_p[0], x_hat[2] - x_p[2]
        a, b_, c_, d = k_z[0], k_th[0], k_z[2], k_th[2]
        det = a * d - b_ * c_
        nu0 = (d * d0 - b_ * d2) / det
        if self.measured:
            nu2 = (a * d2 - c_ * d0) / det
            for i, m, n in ((0, nu0 - d0, nz), (2, nu2 - d2, nth)):
                c, S, cut_bad = section_components(c, S, m, n + _RECON, i, ops)
                bad = bad | cut_bad
        return c, S, list(P_new), bad, x_p[0] + nu0  # (y_z = H x_p + nu)

    def _flow(self, xp, ua, ops):
        """The exact flow ``Phi(xp, u~)`` (4 components) of the bound's ``model`` and the
        Jacobian ``J`` (4x4 nested) of eq. (1)'s flow by forward differences of
        :func:`~ballbeam_env.dynamics.step_components`."""
        p, dt = self.plant, self.dt
        base = dynamics.step_components(*xp, ua, dt, p)
        flow = base if self.model == "ideal" else dynamics.step_components(*xp, ua, dt, p, self.model)
        J = [[None] * 4 for _ in _R4]
        for j in _R4:
            h = _FD_STEP * ops.maximum(1.0, abs(xp[j]))
            pert = list(xp)
            pert[j] = xp[j] + h
            out = dynamics.step_components(*pert, ua, dt, p)
            for i in _R4:
                J[i][j] = (out[i] - base[i]) / h
        return flow, J

    def _remainder(self, xc, S, ops):
        """Half-widths of ``r_k`` on ``z`` and ``dz`` (module docstring), from the last set
        (centre ``xc``, shape ``S``)."""
        p, dt, F = self.plant, self.dt, self.accel
        s_z, s_t, s_w = (ops.sqrt(ops.maximum(S[i][i], 0.0)) for i in (0, 2, 3))
        w_b = ops.maximum(abs(xc[3]) + s_w, p.K * self.u_max)
        cr = (5.0 / 7.0) * (p.r_g / p.L) ** 2
        arm = 0.5 * p.L + self.z_stop  # the largest |L/2 - z| of a running ball
        a = p.gain
        H_tt = a + 2.0 * cr * arm * w_b * w_b
        H_ww = 2.0 * cr * arm
        H_zw = 2.0 * cr * w_b
        H_tw = 2.0 * cr * arm * w_b
        H_zt = cr * w_b * w_b
        quad = (
            H_tt * s_t * s_t
            + H_ww * s_w * s_w
            + 2.0 * (H_zw * s_z * s_w + H_tw * s_t * s_w + H_zt * s_z * s_t)
        )
        r_v = dt * F + dt * quad + math.ulp(1.0)
        r_z = 0.5 * dt * dt * (F + quad)
        return r_z, r_v
