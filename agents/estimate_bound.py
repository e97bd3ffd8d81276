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

It starts at the first estimate ``[y_z, 0, y_theta, 0]`` with ``S_0`` holding the documented start
set, ``(dz_0 / V0)^2 + (dtheta_0 / W0)^2 <= 1`` and the first measurement's error. The filter then
uses ``x_hat_k + c_k`` as its state and ``S_k`` for the margins (:func:`agents.cbf.row_margins`).

What the bound assumes: the plant is eq. (1) up to the acceleration ``|f| <= F``, with the
parameters the filter knows; the measurement errors stay within ``noise`` (``|n_z| <= n_z``,
``|n_theta| <= n_theta``; noise-free measurements with the encoder's quantisation ``q / 2``
are covered exactly, Gaussian noise only up to the bound given); the filter knows the input delay;
and the true start lies in the start set.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from numpy.typing import NDArray

from ballbeam_env import dynamics
from ballbeam_env.observer import ekf_predict_components, ekf_update_components, measurement_variances
from ballbeam_env.params import EKFParams, PlantParams

__all__ = ["ErrorBound", "minkowski"]

_FD_STEP = 1e-6  # relative step of the finite-difference Jacobian


def minkowski(S1: NDArray, S2: NDArray) -> NDArray:
    """An outer ellipsoid of the Minkowski sum ``E(S1) + E(S2)`` (shapes (n, 4, 4)):
    ``(1 + beta) S1 + (1 + 1/beta) S2`` with the trace-minimising ``beta = sqrt(tr S2 / tr S1)``;
    exact when either is zero."""
    t1 = np.trace(S1, axis1=1, axis2=2)
    t2 = np.trace(S2, axis1=1, axis2=2)
    both = (t1 > 0.0) & (t2 > 0.0)
    beta = np.sqrt(np.where(both, t2, 1.0) / np.where(both, t1, 1.0))
    f1 = np.where(both, 1.0 + beta, 1.0)[:, None, None]
    f2 = np.where(both, 1.0 + 1.0 / beta, 1.0)[:, None, None]
    return f1 * S1 + f2 * S2


def _box(b0: NDArray, b1: NDArray, i0: int, i1: int) -> NDArray:
    """``E(2 diag(b^2))`` of a box with half-widths ``b0`` on entry ``i0`` and ``b1`` on ``i1``."""
    S = np.zeros((b0.shape[0], 4, 4))
    S[:, i0, i0] = 2.0 * b0 * b0
    S[:, i1, i1] = 2.0 * b1 * b1
    return S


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
    ):
        self.plant, self.tuning, self.dt = plant, tuning, dt
        self.start_speed, self.start_rate = float(start[0]), float(start[1])
        self.noise = (float(noise[0]), float(noise[1]))
        self.accel = float(accel)
        self.delay = int(delay)
        self.u_max = float(u_max)
        self.resize(0)

    def resize(self, n: int) -> None:
        """Memory for ``n`` envs, none started."""
        self.n = n
        self.started = np.zeros(n, dtype=bool)
        self.x_prev = np.zeros((n, 4))
        self.P = tuple(np.zeros(n) for _ in range(10))  # the EKF's covariance, observer.P_UPPER order
        self.c = np.zeros((n, 4))
        self.S = np.zeros((n, 4, 4))
        self.history = [deque([0.0] * self.delay) for _ in range(n)]

    def start(self, rows: NDArray, x_hat: NDArray) -> None:
        """Start the episodes of ``rows`` (bool, shape (n,)) at their first estimates."""
        p0 = float(self.tuning.P0)
        for j, comp in enumerate(self.P):
            comp[rows] = p0 if j in (0, 4, 7, 9) else 0.0  # P0 I
        self.x_prev[rows] = x_hat[rows]
        self.c[rows] = 0.0
        m = int(rows.sum())
        S = np.zeros((m, 4, 4))
        S[:, 1, 1] = self.start_speed**2
        S[:, 3, 3] = self.start_rate**2
        nz, nth = self.noise
        self.S[rows] = minkowski(S, _box(np.full(m, nz), np.full(m, nth), 0, 2))
        for i in np.flatnonzero(rows):
            self.history[i] = deque([0.0] * self.delay)
        self.started[rows] = True

    def update(self, x_hat: NDArray, u_cmd: NDArray, rows: NDArray) -> None:
        """Advance the bound of ``rows`` (started, bool (n,)) to the new estimates ``x_hat`` (n, 4),
        ``u_cmd`` (n,) being the voltage the EKF was told was applied over the last interval."""
        if not rows.any():
            return
        idx = np.flatnonzero(rows)
        xp = self.x_prev[idx]
        u = u_cmd[idx].astype(float)
        u_applied = np.array([self._applied(i, float(u_cmd[i])) for i in idx])
        P = tuple(comp[idx] for comp in self.P)
        x_p, K, P_new, J, phi = self._ekf_and_flow(xp, P, u, u_applied)
        o = phi - x_p
        S_pre = J @ self.S[idx] @ np.swapaxes(J, 1, 2)
        r_z, r_v = self._remainder(xp, idx)
        # Rounding in the replicated EKF and the finite differences: a relative 1e-7 of the
        # error box on every entry (measured below 1e-9 in the tests), plus 1e-12.
        sig = np.sqrt(np.maximum(np.diagonal(S_pre, axis1=1, axis2=2), 0.0))
        rnd = 1e-7 * sig + 1e-12
        D = np.zeros_like(S_pre)
        for j, b in enumerate((r_z + rnd[:, 0], r_v + rnd[:, 1], rnd[:, 2], rnd[:, 3])):
            D[:, j, j] = 4.0 * b * b  # a box of four half-widths lies in E(4 diag(b^2))
        S_pre = minkowski(S_pre, D)
        IKH = np.broadcast_to(np.eye(4), (len(idx), 4, 4)).copy()
        IKH[:, :, 0] -= K[:, :, 0]
        IKH[:, :, 2] -= K[:, :, 1]
        c = (IKH @ ((J @ self.c[idx][:, :, None])[:, :, 0] + o)[:, :, None])[:, :, 0]
        S = IKH @ S_pre @ np.swapaxes(IKH, 1, 2)
        nz, nth = self.noise
        if nz or nth:
            N = _box(np.full(len(idx), nz), np.full(len(idx), nth), 0, 1)[:, :2, :2]
            S = minkowski(S, K @ N @ np.swapaxes(K, 1, 2))
        self.c[idx] = c
        self.S[idx] = 0.5 * (S + np.swapaxes(S, 1, 2))
        self.x_prev[idx] = x_hat[idx]
        for comp, new in zip(self.P, P_new, strict=True):
            comp[idx] = new

    def _applied(self, i: int, u: float) -> float:
        """The voltage the plant received over the last interval (the command ``delay`` steps ago)."""
        h = self.history[i]
        if not self.delay:
            return u
        h.append(u)
        return h.popleft()

    def _ekf_and_flow(self, xp: NDArray, P: tuple, u: NDArray, u_applied: NDArray):
        """The EKF's prediction ``x_p`` (m, 4), gain ``K`` (m, 4, 2) and new covariance (10
        components) from the last estimates ``xp`` (m, 4) and covariances ``P``, and the exact flow
        ``Phi(xp, u~)`` (m, 4) with its Jacobian ``J`` (m, 4, 4) by forward differences.

        The EKF's own functions and the integrator run on floats for one env (much faster) and on
        arrays for a batch: the same code.
        """
        one = xp.shape[0] == 1
        if one:
            comps, P, u, ua = (
                tuple(xp[0].tolist()),
                tuple(float(v[0]) for v in P),
                float(u[0]),
                float(u_applied[0]),
            )
            zero = 0.0
        else:
            comps, ua, zero = tuple(xp[:, j] for j in range(4)), u_applied, np.zeros(xp.shape[0])
        x_p, P_p = ekf_predict_components(comps, P, u, self.dt, self.plant, self.tuning)
        R_z, R_th = measurement_variances(comps[0], self.tuning)
        k_z, _ = ekf_update_components((zero,) * 4, P_p, 1.0, 0.0, R_z, R_th)  # K times (1, 0)
        k_th, _ = ekf_update_components((zero,) * 4, P_p, 0.0, 1.0, R_z, R_th)  # K times (0, 1)
        _, P_new = ekf_update_components(x_p, P_p, x_p[0], x_p[2], R_z, R_th)
        p, dt = self.plant, self.dt
        base = dynamics.step_components(*comps, ua, dt, p)
        cols = []
        for j in range(4):
            h = _FD_STEP * (max(1.0, abs(comps[j])) if one else np.maximum(1.0, np.abs(comps[j])))
            pert = list(comps)
            pert[j] = comps[j] + h
            out = dynamics.step_components(*pert, ua, dt, p)
            cols.append([(o - b) / h for o, b in zip(out, base, strict=True)])
        if one:  # (plain lists to arrays of a batch of one)
            J = np.array(cols).T[None]
            K = np.array([k_z, k_th]).T[None]
            return np.array([x_p]), K, tuple(np.array([v]) for v in P_new), J, np.array([base])
        shape = (xp.shape[0],)
        J = np.stack([np.stack(np.broadcast_arrays(*c), axis=-1) for c in cols], axis=-1)
        K = np.stack([np.stack(k_z, axis=-1), np.stack(k_th, axis=-1)], axis=-1)
        x_p = np.stack(np.broadcast_arrays(*x_p), axis=-1)
        phi = np.stack(np.broadcast_arrays(*base), axis=-1)
        return x_p, K, tuple(np.reshape(v, shape) for v in P_new), J, phi

    def _remainder(self, xp: NDArray, idx: NDArray) -> tuple[NDArray, NDArray]:
        """Half-widths of ``r_k`` on ``z`` and ``dz`` (module docstring)."""
        p, dt, F = self.plant, self.dt, self.accel
        sig = np.sqrt(np.maximum(np.diagonal(self.S[idx], axis1=1, axis2=2), 0.0))
        w_b = np.maximum(np.abs(xp[:, 3] + self.c[idx, 3]) + sig[:, 3], p.K * self.u_max)
        cr = (5.0 / 7.0) * (p.r_g / p.L) ** 2
        arm = 0.5 * p.L + 0.25  # (the ball is on the beam)
        a = p.gain
        H_tt = a + 2.0 * cr * arm * w_b * w_b
        H_ww = 2.0 * cr * arm
        H_zw = 2.0 * cr * w_b
        H_tw = 2.0 * cr * arm * w_b
        H_zt = cr * w_b * w_b
        s_z, s_t, s_w = sig[:, 0], sig[:, 2], sig[:, 3]
        quad = (
            H_tt * s_t * s_t
            + H_ww * s_w * s_w
            + 2.0 * (H_zw * s_z * s_w + H_tw * s_t * s_w + H_zt * s_z * s_t)
        )
        r_v = dt * F + dt * quad + math.ulp(1.0)
        r_z = 0.5 * dt * dt * (F + quad)
        return r_z, r_v
