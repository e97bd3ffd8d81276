"""The EKF against a hand-computed predict/update step, and filterpy against the batch equations."""

import math

import numpy as np
import pytest

from ballbeam_env.observer import EKF, ekf_init, ekf_predict, ekf_update, measurement_covariance
from ballbeam_env.params import EKFParams, PlantParams

P = PlantParams()
TUNING = EKFParams()
DT = 0.01


def _hand_step(x, Pm, u, y, R):
    """The report's eqs. (10)-(11) with Appendix A's matrices, written out by hand."""
    g, rg, L, K, tau = P.g, P.r_g, P.L, P.K, P.tau
    z, dz, th, dth = x
    r = rg / L
    alpha = 5 / 7 * r**2 * dth**2 * math.cos(th) ** 2
    beta = 5 * g * rg / (7 * L) * math.cos(th) + 5 / 7 * (L / 2 - z) * r**2 * dth**2 * math.sin(2 * th)
    gamma = -10 / 7 * (L / 2 - z) * r**2 * dth * math.cos(th) ** 2
    A = np.array(
        [[1, DT, 0, 0], [alpha * DT, 1, beta * DT, gamma * DT], [0, 0, 1, DT], [0, 0, 0, 1 - DT / tau]]
    )
    acc = 5 * g / 7 * r * math.sin(th) - 5 / 7 * (L / 2 - z) * r**2 * dth**2 * math.cos(th) ** 2
    xp = np.array([z + dz * DT, dz + acc * DT, th + dth * DT, dth + (-dth / tau + K / tau * u) * DT])
    Pp = A @ Pm @ A.T + 0.01 * np.eye(4)
    Hm = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    S = Hm @ Pp @ Hm.T + R
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    Sinv = np.array([[S[1, 1], -S[0, 1]], [-S[1, 0], S[0, 0]]]) / det
    Kg = Pp @ Hm.T @ Sinv
    xn = xp + Kg @ (y - Hm @ xp)
    IKH = np.eye(4) - Kg @ Hm
    Pn = IKH @ Pp @ IKH.T + Kg @ R @ Kg.T
    return xn, Pn


def test_initialisation_as_the_report():
    ekf = EKF(P, TUNING, DT)
    x = ekf.reset([0.03, math.radians(-55)])
    np.testing.assert_array_equal(x, [0.03, 0.0, math.radians(-55), 0.0])
    np.testing.assert_array_equal(ekf.P, 0.1 * np.eye(4))


def test_one_step_against_hand_computation():
    ekf = EKF(P, TUNING, DT)
    ekf.reset([0.02, -0.9])
    y = np.array([0.021, -0.93])
    x_hat = ekf.step(2.5, y)
    x0 = np.array([0.02, 0.0, -0.9, 0.0])
    xn, Pn = _hand_step(x0, 0.1 * np.eye(4), 2.5, y, np.diag([0.01, 0.01]))
    np.testing.assert_allclose(x_hat, xn, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(ekf.P, Pn, rtol=1e-12, atol=1e-14)
    # A second step from a state with non-zero rates exercises alpha, beta and gamma.
    y2 = np.array([0.019, -0.85])
    x_hat2 = ekf.step(-1.0, y2)
    xn2, Pn2 = _hand_step(xn, Pn, -1.0, y2, np.diag([0.01, 0.01]))
    np.testing.assert_allclose(x_hat2, xn2, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(ekf.P, Pn2, rtol=1e-12, atol=1e-14)


def test_sigmoid_measurement_variance_is_eq16():
    t = EKFParams(R_model="sigmoid")
    for x1 in (-0.2, -0.1, 0.0, 0.1):
        R = measurement_covariance(np.array([x1, 0, 0, 0]), t)
        assert R[0, 0] == pytest.approx(0.01 + 0.04 / (1 + math.exp(30 * (x1 + 0.1))))
        assert R[1, 1] == 0.01 and R[0, 1] == 0.0


@pytest.mark.parametrize("tuning", [EKFParams(), EKFParams(R_model="sigmoid", Q=(1e-4, 1e-2, 1e-5, 1e-1))])
def test_filterpy_ekf_equals_batch_equations(tuning):
    rng = np.random.default_rng(1)
    ekf = EKF(P, tuning, DT)
    y = np.array([0.01, -0.95])
    ekf.reset(y)
    x, Pm = ekf_init(y, tuning)
    for _ in range(300):
        u = rng.uniform(-3, 3)
        y = y + rng.normal(0, [0.002, 0.01])
        R = measurement_covariance(x, tuning)
        xp, Pp = ekf_predict(x, Pm, u, DT, P, tuning)
        x, Pm = ekf_update(xp, Pp, y, R)
        np.testing.assert_allclose(ekf.step(u, y), x, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ekf.P, Pm, rtol=1e-9, atol=1e-13)


def test_batch_equations_are_batch_shaped():
    rng = np.random.default_rng(2)
    Y = rng.normal(size=(6, 2)) * 0.05
    X, Ps = ekf_init(Y, TUNING)
    U = rng.uniform(-2, 2, 6)
    Xp, Pp = ekf_predict(X, Ps, U, DT, P, TUNING)
    Xn, Pn = ekf_update(Xp, Pp, Y + 0.01, measurement_covariance(X, TUNING))
    for i in range(6):
        xp, pp = ekf_predict(X[i], Ps[i], U[i], DT, P, TUNING)
        xn, pn = ekf_update(xp, pp, Y[i] + 0.01, measurement_covariance(X[i], TUNING))
        np.testing.assert_allclose(Xn[i], xn, rtol=1e-13, atol=1e-15)
        np.testing.assert_allclose(Pn[i], pn, rtol=1e-13, atol=1e-15)


def test_ekf_tracks_the_plant():
    """With exact measurements the estimate's rates converge to the true rates."""
    from ballbeam_env.dynamics import step

    ekf = EKF(P, TUNING, DT)
    x = np.array([0.0, 0.0, math.radians(-20), 0.0])
    ekf.reset(x[[0, 2]])
    for k in range(300):
        u = 1.0 * math.sin(k * DT * 3)
        x = step(x, u, DT, P)
        est = ekf.step(u, x[[0, 2]])
    assert abs(est[1] - x[1]) < 0.02 and abs(est[3] - x[3]) < 0.2
