"""The report's Extended Kalman Filter (Section III-A, Appendix A).

The EKF predicts with the Euler step of eq. (1) (the report's eq. 2) and its Jacobian, and is
updated with the measured ball position and servo angle::

    x_p = F_euler(x[k-1], u[k-1]);   P_p = A P A^T + Q                 (eq. 10, J = I)
    K = P_p H^T (H P_p H^T + R)^-1;  x = x_p + K (y - H x_p)           (eq. 11, M = I)
    P = (I - K H) P_p (I - K H)^T + K R K^T                            (Joseph form, eq. 11)

It starts at ``x_hat[0] = [y_z(0), 0, y_theta(0), 0]`` (the first measurement, zero rates) with
``P[0] = P0 I``. With ``R_model="sigmoid"`` the ball-sensor variance follows eq. (16), evaluated at
the previous estimate.

:func:`ekf_predict` and :func:`ekf_update` are the equations, batch-shaped, used by the vector env;
:class:`EKF` runs the same model functions through filterpy's ``ExtendedKalmanFilter`` for one env.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import ArrayLike, NDArray

from ballbeam_env import dynamics
from ballbeam_env.params import EKFParams, PlantParams

__all__ = ["H", "measurement_covariance", "ekf_init", "ekf_predict", "ekf_update", "EKF"]

H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])  # y = H x: ball position, servo angle


def measurement_covariance(x_prev: ArrayLike, tuning: EKFParams) -> NDArray:
    """The measurement covariance R (shape (..., 2, 2)) for the estimate ``x_prev`` (eq. 16)."""
    x_prev = np.asarray(x_prev, dtype=float)
    shape = x_prev.shape[:-1]
    R = np.zeros(shape + (2, 2))
    if tuning.R_model == "sigmoid":
        R[..., 0, 0] = tuning.r_base + tuning.r_extra / (
            1.0 + np.exp(tuning.steepness * (x_prev[..., 0] + tuning.offset))
        )
    else:
        R[..., 0, 0] = tuning.R[0]
    R[..., 1, 1] = tuning.R[1]
    return R


def ekf_init(y0: ArrayLike, tuning: EKFParams) -> tuple[NDArray, NDArray]:
    """Initial estimate ``[y_z, 0, y_theta, 0]`` and covariance ``P0 I`` from the first measurement."""
    y0 = np.asarray(y0, dtype=float)
    x = np.zeros(y0.shape[:-1] + (4,))
    x[..., 0] = y0[..., 0]
    x[..., 2] = y0[..., 1]
    P = np.broadcast_to(tuning.P0 * np.eye(4), y0.shape[:-1] + (4, 4)).copy()
    return x, P


def ekf_predict(
    x: ArrayLike, P: ArrayLike, u: ArrayLike, dt: float, plant: PlantParams, tuning: EKFParams
) -> tuple[NDArray, NDArray]:
    """Prediction of eq. (10): Euler step of eq. (1) and ``A P A^T + Q``; batch-shaped."""
    A = dynamics.euler_jacobian(x, dt, plant)
    x_p = dynamics.euler_step(x, u, dt, plant)
    P_p = A @ P @ np.swapaxes(A, -1, -2) + np.diag(tuning.Q)
    return x_p, P_p


def ekf_update(x_p: ArrayLike, P_p: ArrayLike, y: ArrayLike, R: ArrayLike) -> tuple[NDArray, NDArray]:
    """Measurement update of eq. (11) in Joseph form; batch-shaped."""
    x_p = np.asarray(x_p, dtype=float)
    P_p = np.asarray(P_p, dtype=float)
    PHT = P_p @ H.T
    S = H @ PHT + R
    K = PHT @ np.linalg.inv(S)
    innovation = np.asarray(y, dtype=float) - x_p @ H.T
    x = x_p + (K @ innovation[..., None])[..., 0]
    I_KH = np.eye(4) - K @ H
    P = I_KH @ P_p @ np.swapaxes(I_KH, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)
    return x, P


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


class EKF:
    """The report's EKF for one ball and beam, on filterpy.

    Parameters
    ----------
    plant : PlantParams
        The model the filter predicts with.
    tuning : EKFParams
        P0, Q, R (and the eq. 16 option).
    dt : float
        Control period, s.
    """

    def __init__(self, plant: PlantParams, tuning: EKFParams, dt: float):
        self.plant = plant
        self.tuning = tuning
        self.dt = dt
        self._kf = _EulerEKF(plant, dt)
        self._kf.Q = np.diag(tuning.Q)

    @property
    def x(self) -> NDArray:
        """The current estimate, shape (4,)."""
        return self._kf.x[:, 0].copy()

    @property
    def P(self) -> NDArray:
        """The current covariance, shape (4, 4)."""
        return self._kf.P.copy()

    def reset(self, y0: ArrayLike) -> NDArray:
        """Start from the first measurement ``y0 = [z, theta]``; return the estimate."""
        x, P = ekf_init(y0, self.tuning)
        self._kf.x = x[:, None]
        self._kf.P = P
        return self.x

    def step(self, u_prev: float, y: ArrayLike) -> NDArray:
        """Predict with the input applied over the last interval, update with ``y``; return x_hat."""
        kf = self._kf
        x_prev = kf.x[:, 0]
        R = measurement_covariance(x_prev, self.tuning)
        kf.F = dynamics.euler_jacobian(x_prev, self.dt, self.plant)
        kf.predict(u=float(u_prev))
        kf.update(np.asarray(y, dtype=float)[:, None], _hjac, _hx, R=R)
        return self.x
