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
on the components of ``x`` and ``P`` so that they run on Python floats and on arrays alike;
:func:`ekf_predict` and :func:`ekf_update` wrap them for arrays of shape (..., 4) and (..., 4, 4).
:func:`ekf_step_row` and :func:`ekf_batch` are the same functions compiled (numba, from this
source), the EKF of the envs (:class:`EKF`, one row; the vector env, ``N``).
``EKF(impl="filterpy")`` runs the same model functions through filterpy's
``ExtendedKalmanFilter``, the reference the compiled path is tested against.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import ArrayLike, NDArray

from ballbeam_env import dynamics
from ballbeam_env._jit import jitable, njit, refresh_caches
from ballbeam_env.params import ConfigError, EKFParams, PlantParams

__all__ = [
    "H",
    "P_UPPER",
    "measurement_covariance",
    "measurement_variances",
    "ekf_init",
    "ekf_predict",
    "ekf_update",
    "ekf_predict_components",
    "ekf_predict_terms",
    "ekf_update_components",
    "ekf_start_components",
    "ekf_step_components",
    "ekf_constants",
    "sigmoid_terms",
    "ekf_step_row",
    "ekf_batch",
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
    xs, Ps = ekf_start_components(y0[..., 0], y0[..., 1], float(tuning.P0))
    x = np.stack(np.broadcast_arrays(*xs), axis=-1)
    P = np.broadcast_to(join_covariance(Ps), y0.shape[:-1] + (4, 4)).copy()
    return x, P


def ekf_predict_components(x, P, u, dt: float, plant: PlantParams, tuning: EKFParams):
    """Prediction of eq. (10) on components: ``x = (z, dz, theta, dtheta)`` and the 10 entries
    ``P`` (order :data:`P_UPPER`), floats for one filter or arrays for a batch.

    ``x_p`` is the Euler step of eq. (1); ``P_p = A P A^T + Q`` with ``A = I + dt dF/dx`` written
    out for its sparsity (rows 0, 2 and 3 of ``A`` are constant): :func:`ekf_predict_terms`.
    """
    th = x[2]
    ops = dynamics.ops_for(x[0], u)
    return ekf_predict_terms(x, P, u, dt, plant, tuning.Q, ops.sin(th), ops.cos(th))


@jitable(inline="always")
def ekf_predict_terms(x, P, u, dt: float, plant, Q, s, c):
    """:func:`ekf_predict_components` given ``s`` = sin(theta), ``c`` = cos(theta) and the
    process noise variances ``Q``; elementwise arithmetic only (also compiled into the kernels)."""
    z, v, th, w = x
    P00, P01, P02, P03, P11, P12, P13, P22, P23, P33 = P
    alpha, beta, gamma = dynamics.jacobian_terms(z, s, c, w, plant)
    x_p = dynamics.euler_step_components(z, v, th, w, u, dt, plant, s, c)
    a = dt * alpha
    b = dt * beta
    g = dt * gamma
    e = 1.0 + dt * (-1.0 / plant.tau)
    Q0, Q1, Q2, Q3 = Q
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


@jitable
def ekf_update_components(x_p, P_p, y_z, y_theta, R_z, R_theta, R_zt=None):
    """Measurement update of eq. (11), Joseph form, on components (see
    :func:`ekf_predict_components`); ``H`` selects z and theta, ``R = [[R_z, R_zt], [R_zt, R_theta]]``
    (diagonal when ``R_zt`` is None). Written out entry by entry: for one filter on floats this
    is several times faster than 4x4 matrix products, and for a batch it is one NumPy operation
    per entry."""
    P00, P01, P02, P03, P11, P12, P13, P22, P23, P33 = P_p
    S00 = P00 + R_z
    S01 = P02 if R_zt is None else P02 + R_zt
    S11 = P22 + R_theta
    det = S00 * S11 - S01 * S01
    i00 = S11 / det
    i01 = -S01 / det
    i11 = S00 / det
    # K = P H^T S^-1; the rows of P H^T are (P_i0, P_i2). Column 0 weighs the z innovation.
    K00 = P00 * i00 + P02 * i01
    K01 = P00 * i01 + P02 * i11
    K10 = P01 * i00 + P12 * i01
    K11 = P01 * i01 + P12 * i11
    K20 = P02 * i00 + P22 * i01
    K21 = P02 * i01 + P22 * i11
    K30 = P03 * i00 + P23 * i01
    K31 = P03 * i01 + P23 * i11
    r0 = y_z - x_p[0]
    r1 = y_theta - x_p[2]
    x = (
        x_p[0] + (K00 * r0 + K01 * r1),
        x_p[1] + (K10 * r0 + K11 * r1),
        x_p[2] + (K20 * r0 + K21 * r1),
        x_p[3] + (K30 * r0 + K31 * r1),
    )
    # N = (I - K H) P_p, the entries needed: N_ij = P_ij - K_i0 P_0j - K_i1 P_2j.
    N00 = P00 - K00 * P00 - K01 * P02
    N01 = P01 - K00 * P01 - K01 * P12
    N02 = P02 - K00 * P02 - K01 * P22
    N03 = P03 - K00 * P03 - K01 * P23
    N10 = P01 - K10 * P00 - K11 * P02
    N11 = P11 - K10 * P01 - K11 * P12
    N12 = P12 - K10 * P02 - K11 * P22
    N13 = P13 - K10 * P03 - K11 * P23
    N20 = P02 - K20 * P00 - K21 * P02
    N22 = P22 - K20 * P02 - K21 * P22
    N23 = P23 - K20 * P03 - K21 * P23
    N30 = P03 - K30 * P00 - K31 * P02
    N32 = P23 - K30 * P02 - K31 * P22
    N33 = P33 - K30 * P03 - K31 * P23
    # Joseph form P = N (I - K H)^T + K R K^T, i.e. P_ik = N_ik - K_k0 a_i - K_k1 b_i with
    # (a_i, b_i) = (N_i0, N_i2) - (K R)_i.
    if R_zt is None:
        a0, b0 = N00 - R_z * K00, N02 - R_theta * K01
        a1, b1 = N10 - R_z * K10, N12 - R_theta * K11
        a2, b2 = N20 - R_z * K20, N22 - R_theta * K21
        a3, b3 = N30 - R_z * K30, N32 - R_theta * K31
    else:
        a0, b0 = N00 - (R_z * K00 + R_zt * K01), N02 - (R_zt * K00 + R_theta * K01)
        a1, b1 = N10 - (R_z * K10 + R_zt * K11), N12 - (R_zt * K10 + R_theta * K11)
        a2, b2 = N20 - (R_z * K20 + R_zt * K21), N22 - (R_zt * K20 + R_theta * K21)
        a3, b3 = N30 - (R_z * K30 + R_zt * K31), N32 - (R_zt * K30 + R_theta * K31)
    P = (
        N00 - K00 * a0 - K01 * b0,
        N01 - K10 * a0 - K11 * b0,
        N02 - K20 * a0 - K21 * b0,
        N03 - K30 * a0 - K31 * b0,
        N11 - K10 * a1 - K11 * b1,
        N12 - K20 * a1 - K21 * b1,
        N13 - K30 * a1 - K31 * b1,
        N22 - K20 * a2 - K21 * b2,
        N23 - K30 * a2 - K31 * b2,
        N33 - K30 * a3 - K31 * b3,
    )
    return x, P


@jitable(inline="always")
def ekf_start_components(y_z, y_theta, P0: float):
    """The filter's start in component form: ``x = (y_z, 0, y_theta, 0)`` (the first measurement,
    zero rates) and ``P = P0 I`` (order :data:`P_UPPER`). Floats for one env, arrays for a batch
    (the zero entries are then scalars, to broadcast)."""
    return (y_z, 0.0, y_theta, 0.0), (P0, 0.0, 0.0, 0.0, P0, 0.0, 0.0, P0, 0.0, P0)


def ekf_step_components(x, P, u, y_z, y_theta, dt: float, plant: PlantParams, tuning: EKFParams):
    """One EKF step in component form: the measurement variances at the previous estimate
    (eq. 16), the prediction with the input ``u`` applied over the interval (eq. 10) and the
    update with the measurement ``(y_z, y_theta)`` (eq. 11). Floats or arrays."""
    R_z, R_theta = measurement_variances(x[0], tuning)
    x_p, P_p = ekf_predict_components(x, P, u, dt, plant, tuning)
    return ekf_update_components(x_p, P_p, y_z, y_theta, R_z, R_theta)


def ekf_constants(plant: PlantParams, tuning: EKFParams) -> NDArray:
    """The constants of the compiled EKF (:func:`ekf_step_row`) as one array: the model's
    ``g, r_g, L, K, tau, gain`` (a :class:`~ballbeam_env.dynamics.PlantRecord`), ``Q0..Q3``,
    ``R_z, R_theta``, eq. (16)'s ``r_base, r_extra`` and 1 for ``R_model="sigmoid"`` (else 0)."""
    p = plant
    return np.array(
        [p.g, p.r_g, p.L, p.K, p.tau, p.gain, *tuning.Q, *tuning.R, tuning.r_base, tuning.r_extra]
        + [1.0 if tuning.R_model == "sigmoid" else 0.0],
        dtype=float,
    )


def sigmoid_terms(z_prev: NDArray, tuning: EKFParams, out: NDArray) -> NDArray:
    """``exp(steepness (z_prev + offset))`` of eq. (16) into ``out`` (what
    :func:`measurement_variances` computes, with NumPy's ``exp``; the compiled EKF takes it
    ready-made); left as it is with ``R_model="constant"``."""
    if tuning.R_model == "sigmoid":
        np.exp(tuning.steepness * (z_prev + tuning.offset), out=out)
    return out


@njit(inline="always")
def ekf_step_row(xh, ph, u, y_z, y_theta, E, e_sig, dt):
    """:func:`ekf_step_components` compiled, for one filter's estimate ``xh`` (4,) and covariance
    ``ph`` (10,) (in place, e.g. an env's row of a batch): the variances at the previous estimate
    (eq. 16 from ``e_sig`` = :func:`sigmoid_terms`), the prediction with ``u`` and the update with
    ``(y_z, y_theta)``, through the same :func:`ekf_predict_terms` and
    :func:`ekf_update_components`. ``E``: :func:`ekf_constants`."""
    x = (xh[0], xh[1], xh[2], xh[3])
    P = (ph[0], ph[1], ph[2], ph[3], ph[4], ph[5], ph[6], ph[7], ph[8], ph[9])
    R_z = E[12] + E[13] / (1.0 + e_sig) if E[14] != 0.0 else E[10]
    plant = dynamics.PlantRecord(E[0], E[1], E[2], E[3], E[4], E[5], 0.0, 0.0, 0.0, 0.0)
    s = math.sin(x[2])
    c = math.cos(x[2])
    x_p, P_p = ekf_predict_terms(x, P, u, dt, plant, (E[6], E[7], E[8], E[9]), s, c)
    x, P = ekf_update_components(x_p, P_p, y_z, y_theta, R_z, E[11])
    for j in range(4):
        xh[j] = x[j]
    for j in range(10):
        ph[j] = P[j]


@njit
def ekf_batch(XH, PH, u, Y, E, e_sig, dt):
    """:func:`ekf_step_row` for every row: estimates ``XH`` (N, 4), covariances ``PH`` (N, 10),
    inputs ``u`` (N,), measurements ``Y`` (N, 2)."""
    for i in range(XH.shape[0]):
        ekf_step_row(XH[i], PH[i], u[i], Y[i, 0], Y[i, 1], E, e_sig[i], dt)


# numba's cache notices a change of this file only; the model's dynamics are compiled in too.
refresh_caches((ekf_step_row, ekf_batch), (__file__, dynamics.__file__))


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
_DIAGONAL = tuple(k for k, (i, j) in enumerate(P_UPPER) if i == j)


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
        ``"fast"`` (default) runs the compiled :func:`ekf_batch` on one row (the
        :func:`ekf_predict_terms` / :func:`ekf_update_components` the NumPy path runs, compiled),
        as the vector env does on ``N``. ``"filterpy"`` runs
        the same model functions through filterpy's ``ExtendedKalmanFilter``: the reference
        implementation, equal to the compiled path to 1e-12 (``tests/test_vector_env.py``) and
        about ten times slower.
    """

    def __init__(self, plant: PlantParams, tuning: EKFParams, dt: float, impl: str = "fast"):
        if impl not in EKF_IMPLS:
            raise ConfigError(f"EKF implementation (ekf_impl) = {impl!r}; allowed: {list(EKF_IMPLS)}")
        self.plant = plant
        self.tuning = tuning
        self.dt = dt
        self.impl = impl
        if impl == "filterpy":
            self._kf = _EulerEKF(plant, dt)
            self._kf.Q = np.diag(tuning.Q)
        else:
            # The estimate and covariance in component form, one row (the compiled batch EKF
            # of one filter); the env passes them to its step kernel, updated in place.
            self.xc = np.zeros((1, 4))
            self.Pc = np.zeros((1, 10))
            self.Pc[0, list(_DIAGONAL)] = tuning.P0
            self.constants = ekf_constants(plant, tuning)
            self.e_sig = np.zeros(1)
            self._u = np.zeros(1)
            self._y = np.zeros((1, 2))

    @property
    def x(self) -> NDArray:
        """The current estimate, shape (4,)."""
        if self.impl == "filterpy":
            return self._kf.x[:, 0].copy()
        return self.xc[0].copy()

    @property
    def P(self) -> NDArray:
        """The current covariance, shape (4, 4)."""
        if self.impl == "filterpy":
            return self._kf.P.copy()
        return join_covariance(self.Pc[0])

    def reset(self, y0: ArrayLike) -> NDArray:
        """Start from the first measurement ``y0 = [z, theta]``; return the estimate."""
        x, P = ekf_init(y0, self.tuning)
        if self.impl == "filterpy":
            self._kf.x = x[:, None]
            self._kf.P = P
        else:
            xs, Ps = ekf_start_components(float(x[0]), float(x[2]), float(self.tuning.P0))
            self.xc[0] = xs
            self.Pc[0] = Ps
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
        self._u[0] = u_prev
        self._y[0] = y
        sigmoid_terms(self.xc[:, 0], self.tuning, self.e_sig)
        ekf_batch(self.xc, self.Pc, self._u, self._y, self.constants, self.e_sig, self.dt)
        return self.xc[0].copy()
