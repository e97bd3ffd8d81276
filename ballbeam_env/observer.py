"""The report's Extended Kalman Filter (Section III-A, Appendix A).

The EKF predicts with the Euler step of eq. (1) (the report's eq. 2) and its Jacobian, and is
updated with the measured ball position and servo angle::

    x_p = F_euler(x[k-1], u[k-1]);   P_p = A P A^T + Q                 (eq. 10, J = I)
    K = P_p H^T (H P_p H^T + R)^-1;  x = x_p + K (y - H x_p)           (eq. 11, M = I)
    P = (I - K H) P_p (I - K H)^T + K R K^T                            (Joseph form, eq. 11)

It starts at ``x_hat[0] = [y_z(0), 0, y_theta(0), 0]`` (the first measurement, zero rates) with
``P[0] = P0 I``. With ``R_model="sigmoid"`` the ball-sensor variance follows eq. (16), evaluated at
the previous estimate.

:func:`ekf_predict_components` and :func:`ekf_update_components` are the equations, written once
on the components of ``x`` and ``P`` so that they run on Python floats (one env, :class:`EKF`) and
on arrays (the vector env) alike; :func:`ekf_predict` and :func:`ekf_update` wrap them for arrays of
shape (..., 4) and (..., 4, 4). ``EKF(impl="filterpy")`` runs the same model functions through
filterpy's ``ExtendedKalmanFilter``, the reference the fast path is tested against.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import ArrayLike, NDArray

from ballbeam_env import dynamics
from ballbeam_env.params import EKFParams, PlantParams

__all__ = [
    "H",
    "P_UPPER",
    "measurement_covariance",
    "measurement_variances",
    "ekf_init",
    "ekf_predict",
    "ekf_update",
    "ekf_predict_components",
    "ekf_update_components",
    "split_covariance",
    "join_covariance",
    "EKF",
    "EKF_IMPLS",
]

H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])  # y = H x: ball position, servo angle


P_UPPER = ((0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3))
"""Index pairs of the 10 independent entries of a symmetric 4x4 covariance, the order of the
component form ``(P00, P01, P02, P03, P11, P12, P13, P22, P23, P33)`` used by the kernels."""


def measurement_variances(z_prev, tuning: EKFParams):
    """The diagonal ``(R_z, R_theta)`` of the measurement covariance for the previous estimate's
    ball position ``z_prev`` (float or array; eq. 16 with ``R_model="sigmoid"``)."""
    if tuning.R_model == "sigmoid":
        e = np.exp(tuning.steepness * (z_prev + tuning.offset))
        if not isinstance(z_prev, np.ndarray):
            e = float(e)
        return tuning.r_base + tuning.r_extra / (1.0 + e), tuning.R[1]
    return tuning.R[0], tuning.R[1]


def measurement_covariance(x_prev: ArrayLike, tuning: EKFParams) -> NDArray:
    """The measurement covariance R (shape (..., 2, 2)) for the estimate ``x_prev`` (eq. 16)."""
    x_prev = np.asarray(x_prev, dtype=float)
    shape = x_prev.shape[:-1]
    R = np.zeros(shape + (2, 2))
    R[..., 0, 0], R[..., 1, 1] = measurement_variances(x_prev[..., 0], tuning)
    return R


def ekf_init(y0: ArrayLike, tuning: EKFParams) -> tuple[NDArray, NDArray]:
    """Initial estimate ``[y_z, 0, y_theta, 0]`` and covariance ``P0 I`` from the first measurement."""
    y0 = np.asarray(y0, dtype=float)
    x = np.zeros(y0.shape[:-1] + (4,))
    x[..., 0] = y0[..., 0]
    x[..., 2] = y0[..., 1]
    P = np.broadcast_to(tuning.P0 * np.eye(4), y0.shape[:-1] + (4, 4)).copy()
    return x, P


def ekf_predict_components(x, P, u, dt: float, plant: PlantParams, tuning: EKFParams):
    """Prediction of eq. (10) on components: ``x = (z, dz, theta, dtheta)`` and the 10 entries
    ``P`` (order :data:`P_UPPER`), floats for one filter or arrays for a batch.

    ``x_p`` is the Euler step of eq. (1); ``P_p = A P A^T + Q`` with ``A = I + dt dF/dx`` written
    out for its sparsity (rows 0, 2 and 3 of ``A`` are constant).
    """
    z, v, th, w = x
    P00, P01, P02, P03, P11, P12, P13, P22, P23, P33 = P
    ops = dynamics.ops_for(z, th, w, u)
    s = ops.sin(th)
    c = ops.cos(th)
    alpha, beta, gamma = dynamics.jacobian_terms(z, s, c, w, plant)
    x_p = dynamics.euler_step_components(z, v, th, w, u, dt, plant, s, c)
    a = dt * alpha
    b = dt * beta
    g = dt * gamma
    e = 1.0 + dt * (-1.0 / plant.tau)
    Q0, Q1, Q2, Q3 = tuning.Q
    # M = A P (the entries needed), then P_p = M A^T + Q (upper triangle).
    M00 = P00 + dt * P01
    M01 = P01 + dt * P11
    M02 = P02 + dt * P12
    M03 = P03 + dt * P13
    M10 = a * P00 + P01 + b * P02 + g * P03
    M11 = a * P01 + P11 + b * P12 + g * P13
    M12 = a * P02 + P12 + b * P22 + g * P23
    M13 = a * P03 + P13 + b * P23 + g * P33
    M22 = P22 + dt * P23
    M23 = P23 + dt * P33
    P_p = (
        M00 + dt * M01 + Q0,
        a * M00 + M01 + b * M02 + g * M03,
        M02 + dt * M03,
        e * M03,
        a * M10 + M11 + b * M12 + g * M13 + Q1,
        M12 + dt * M13,
        e * M13,
        M22 + dt * M23 + Q2,
        e * M23,
        e * (e * P33) + Q3,
    )
    return x_p, P_p


def ekf_update_components(x_p, P_p, y_z, y_theta, R_z, R_theta, R_zt=None):
    """Measurement update of eq. (11), Joseph form, on components (see
    :func:`ekf_predict_components`); ``H`` selects z and theta, ``R = [[R_z, R_zt], [R_zt, R_theta]]``
    (diagonal when ``R_zt`` is None)."""
    Pf = _full(P_p)
    P0, P2 = Pf[0], Pf[2]
    S00 = P0[0] + R_z
    S01 = P0[2] if R_zt is None else P0[2] + R_zt
    S11 = P2[2] + R_theta
    det = S00 * S11 - S01 * S01
    i00 = S11 / det
    i01 = -S01 / det
    i11 = S00 / det
    # K = P H^T S^-1: column 0 (gain on the z innovation) and column 1 (on theta's).
    K0 = [Pi[0] * i00 + Pi[2] * i01 for Pi in Pf]
    K1 = [Pi[0] * i01 + Pi[2] * i11 for Pi in Pf]
    r0 = y_z - x_p[0]
    r1 = y_theta - x_p[2]
    x = tuple(x_p[i] + (K0[i] * r0 + K1[i] * r1) for i in range(4))
    # Joseph form: P = (I - K H) P_p (I - K H)^T + K R K^T, with N = (I - K H) P_p.
    N = [[Pf[i][j] - K0[i] * P0[j] - K1[i] * P2[j] for j in range(4)] for i in range(4)]
    out = []
    for i, k in P_UPPER:
        Ni = N[i]
        v = Ni[k] - K0[k] * Ni[0] - K1[k] * Ni[2] + R_z * K0[i] * K0[k] + R_theta * K1[i] * K1[k]
        if R_zt is not None:
            v = v + R_zt * (K0[i] * K1[k] + K1[i] * K0[k])
        out.append(v)
    return x, tuple(out)


def _full(P):
    """The rows of the symmetric matrix from its 10 components."""
    P00, P01, P02, P03, P11, P12, P13, P22, P23, P33 = P
    return ((P00, P01, P02, P03), (P01, P11, P12, P13), (P02, P12, P22, P23), (P03, P13, P23, P33))


def split_covariance(P: ArrayLike) -> tuple:
    """The 10 components (order :data:`P_UPPER`) of covariances of shape (..., 4, 4)."""
    P = np.asarray(P, dtype=float)
    return tuple(P[..., i, j] for i, j in P_UPPER)


def join_covariance(comps) -> NDArray:
    """Covariances of shape (..., 4, 4) from their 10 components."""
    comps = np.broadcast_arrays(*[np.asarray(c, dtype=float) for c in comps])
    P = np.empty(comps[0].shape + (4, 4))
    for (i, j), c in zip(P_UPPER, comps, strict=True):
        P[..., i, j] = c
        P[..., j, i] = c
    return P


def ekf_predict(
    x: ArrayLike, P: ArrayLike, u: ArrayLike, dt: float, plant: PlantParams, tuning: EKFParams
) -> tuple[NDArray, NDArray]:
    """Prediction of eq. (10): Euler step of eq. (1) and ``A P A^T + Q``; batch-shaped."""
    x = np.asarray(x, dtype=float)
    xs = tuple(x[..., i] for i in range(4))
    x_p, P_p = ekf_predict_components(xs, split_covariance(P), np.asarray(u, dtype=float), dt, plant, tuning)
    return np.stack(np.broadcast_arrays(*x_p), axis=-1), join_covariance(P_p)


def ekf_update(x_p: ArrayLike, P_p: ArrayLike, y: ArrayLike, R: ArrayLike) -> tuple[NDArray, NDArray]:
    """Measurement update of eq. (11) in Joseph form; batch-shaped (``R`` symmetric, (..., 2, 2))."""
    x_p = np.asarray(x_p, dtype=float)
    y = np.asarray(y, dtype=float)
    R = np.asarray(R, dtype=float)
    xs = tuple(x_p[..., i] for i in range(4))
    x, P = ekf_update_components(
        xs, split_covariance(P_p), y[..., 0], y[..., 1], R[..., 0, 0], R[..., 1, 1], R[..., 0, 1]
    )
    return np.stack(np.broadcast_arrays(*x), axis=-1), join_covariance(P)


class _EulerEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the prediction of eq. (2) instead of a linear ``F x + B u``."""

    def __init__(self, plant: PlantParams, dt: float):
        super().__init__(dim_x=4, dim_z=2)
        self._plant = plant
        self._dt = dt

    def predict_x(self, u: float = 0.0) -> None:
        self.x = dynamics.euler_step(self.x[:, 0], u, self._dt, self._plant)[:, None]


def _hx(x: NDArray) -> NDArray:
    return H @ x


def _hjac(x: NDArray) -> NDArray:
    return H


EKF_IMPLS = ("fast", "filterpy")


class EKF:
    """The report's EKF for one ball and beam.

    Parameters
    ----------
    plant : PlantParams
        The model the filter predicts with.
    tuning : EKFParams
        P0, Q, R (and the eq. 16 option).
    dt : float
        Control period, s.
    impl : {"fast", "filterpy"}
        ``"fast"`` (default) runs :func:`ekf_predict_components` / :func:`ekf_update_components`
        on Python floats, the same functions the vector env runs on arrays. ``"filterpy"`` runs
        the same model functions through filterpy's ``ExtendedKalmanFilter``: the reference
        implementation, equal to the fast path to 1e-12 (``tests/test_vector_env.py``) and
        about ten times slower.
    """

    def __init__(self, plant: PlantParams, tuning: EKFParams, dt: float, impl: str = "fast"):
        if impl not in EKF_IMPLS:
            raise ValueError(f"EKF impl = {impl!r}; allowed: {list(EKF_IMPLS)}")
        self.plant = plant
        self.tuning = tuning
        self.dt = dt
        self.impl = impl
        if impl == "filterpy":
            self._kf = _EulerEKF(plant, dt)
            self._kf.Q = np.diag(tuning.Q)
        else:
            self._xc: tuple = (0.0, 0.0, 0.0, 0.0)
            self._Pc: tuple = (tuning.P0, 0.0, 0.0, 0.0, tuning.P0, 0.0, 0.0, tuning.P0, 0.0, tuning.P0)

    @property
    def x(self) -> NDArray:
        """The current estimate, shape (4,)."""
        if self.impl == "filterpy":
            return self._kf.x[:, 0].copy()
        return np.array(self._xc)

    @property
    def P(self) -> NDArray:
        """The current covariance, shape (4, 4)."""
        if self.impl == "filterpy":
            return self._kf.P.copy()
        return join_covariance(self._Pc)

    def reset(self, y0: ArrayLike) -> NDArray:
        """Start from the first measurement ``y0 = [z, theta]``; return the estimate."""
        x, P = ekf_init(y0, self.tuning)
        if self.impl == "filterpy":
            self._kf.x = x[:, None]
            self._kf.P = P
        else:
            self._xc = tuple(x.tolist())
            Pl = P.tolist()
            self._Pc = tuple(Pl[i][j] for i, j in P_UPPER)
        return self.x

    def step(self, u_prev: float, y: ArrayLike) -> NDArray:
        """Predict with the input applied over the last interval, update with ``y``; return x_hat."""
        if self.impl == "filterpy":
            kf = self._kf
            x_prev = kf.x[:, 0]
            R = measurement_covariance(x_prev, self.tuning)
            kf.F = dynamics.euler_jacobian(x_prev, self.dt, self.plant)
            kf.predict(u=float(u_prev))
            kf.update(np.asarray(y, dtype=float)[:, None], _hjac, _hx, R=R)
            return self.x
        y_z, y_theta = (float(v) for v in y)
        R_z, R_theta = measurement_variances(self._xc[0], self.tuning)
        x_p, P_p = ekf_predict_components(self._xc, self._Pc, float(u_prev), self.dt, self.plant, self.tuning)
        self._xc, self._Pc = ekf_update_components(x_p, P_p, y_z, y_theta, R_z, R_theta)
        return np.array(self._xc)
