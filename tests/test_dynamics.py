"""The plant integration against an accurate ODE solution, and the model's derivatives."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ballbeam_env import dynamics as D
from ballbeam_env.params import PlantParams

P = PlantParams()
DT = 0.01


def _reference_solution(x0, inputs, plant="ideal"):
    """solve_ivp (RK45, rtol 1e-10) of eq. (1) over each interval with the input held."""
    x = np.array(x0, float)
    out = [x.copy()]
    for u in inputs:
        sol = solve_ivp(
            lambda t, s, u=u: D.continuous_dynamics(s, u, P, plant),
            (0.0, DT),
            x,
            method="RK45",
            rtol=1e-10,
            atol=1e-12,
        )
        x = sol.y[:, -1]
        out.append(x.copy())
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 1])
def test_step_matches_solve_ivp_over_2s(seed):
    rng = np.random.default_rng(seed)
    inputs = rng.uniform(-4.0, 4.0, 200)  # random, piecewise-constant voltages
    x0 = [0.02, 0.0, math.radians(-55), 0.0]
    ref = _reference_solution(x0, inputs)
    x = np.array(x0)
    err = 0.0
    for k, u in enumerate(inputs):
        x = D.step(x, u, DT, P)
        err = max(err, abs(x[0] - ref[k + 1, 0]))
    assert err < 1e-6, f"ball position differs by {err:.2e} m"
    assert np.allclose(x[2:], ref[-1, 2:], atol=1e-9)  # the servo is integrated exactly


def test_closed_loop_like_trajectory_matches():
    """A bounded trajectory (ball staying on the beam) to 1e-6 m as well."""
    inputs = 1.5 * np.sin(np.arange(200) * DT * 2 * np.pi / 0.8)
    x0 = [0.0, 0.0, 0.0, 0.0]
    ref = _reference_solution(x0, inputs)
    xs = [np.array(x0)]
    for u in inputs:
        xs.append(D.step(xs[-1], u, DT, P))
    assert np.max(np.abs(np.array(xs)[:, 0] - ref[:, 0])) < 1e-6


def test_step_is_batch_shaped():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(5, 4)) * [0.05, 0.1, 0.3, 1.0]
    U = rng.uniform(-5, 5, 5)
    batch = D.step(X, U, DT, P)
    single = np.array([D.step(X[i], U[i], DT, P) for i in range(5)])
    assert batch.shape == (5, 4)
    np.testing.assert_array_equal(batch, single)


def test_servo_response_is_exact():
    th, dth = D.servo_response(0.1, -2.0, 3.0, np.array([0.0, 0.01, 0.05]), P)
    s = np.array([0.0, 0.01, 0.05])
    w = P.K * 3.0
    np.testing.assert_allclose(dth, w + (-2.0 - w) * np.exp(-s / P.tau))
    np.testing.assert_allclose(th, 0.1 + w * s + (-2.0 - w) * P.tau * (1 - np.exp(-s / P.tau)))


def test_jacobian_matches_finite_differences():
    x = np.array([0.05, -0.1, 0.3, 2.0])
    A, B = D.jacobian(x, P)
    eps = 1e-7
    for j in range(4):
        dx = np.zeros(4)
        dx[j] = eps
        num = (D.continuous_dynamics(x + dx, 0.7, P) - D.continuous_dynamics(x - dx, 0.7, P)) / (2 * eps)
        np.testing.assert_allclose(A[:, j], num, rtol=1e-6, atol=1e-8)
    numB = (D.continuous_dynamics(x, 0.7 + eps, P) - D.continuous_dynamics(x, 0.7 - eps, P)) / (2 * eps)
    np.testing.assert_allclose(B, numB, rtol=1e-6)


def test_linearization_at_origin_is_a_chain_of_integrators():
    A, B = D.linearize(P)
    expected = np.zeros((4, 4))
    expected[0, 1] = 1
    expected[1, 2] = 5 * 9.81 * 0.0254 / (7 * 0.4255)
    expected[2, 3] = 1
    expected[3, 3] = -1 / 0.025
    np.testing.assert_allclose(A, expected)
    np.testing.assert_allclose(B[:, 0], [0, 0, 0, 1.5 / 0.025])


def test_euler_step_is_report_eq2():
    x = np.array([0.01, 0.02, -0.5, 1.0])
    nxt = D.euler_step(x, 2.0, DT, P)
    r = P.r_g / P.L
    acc = 5 * P.g / 7 * r * math.sin(x[2]) - 5 / 7 * (P.L / 2 - x[0]) * r**2 * x[3] ** 2 * math.cos(x[2]) ** 2
    expected = [
        x[0] + x[1] * DT,
        x[1] + acc * DT,
        x[2] + x[3] * DT,
        x[3] + (-x[3] / P.tau + P.K / P.tau * 2.0) * DT,
    ]
    np.testing.assert_allclose(nxt, expected, rtol=1e-14)


def test_friction_holds_a_resting_ball_on_a_small_tilt():
    # Tilt below the static threshold atan(mu_s) keeps the ball at rest.
    x = np.array([0.0, 0.0, 0.1, 0.0])
    for _ in range(100):
        x = D.step(x, 0.0, DT, P, plant="friction")
    assert x[0] == 0.0 and x[1] == 0.0
    # The frictionless ball rolls away.
    y = np.array([0.0, 0.0, 0.1, 0.0])
    for _ in range(100):
        y = D.step(y, 0.0, DT, P)
    assert y[0] > 0.01


def test_friction_slows_a_rolling_ball_and_stops_it():
    x = np.array([0.0, 0.05, 0.0, 0.0])  # level beam, ball rolling at 5 cm/s
    v = [x[1]]
    for _ in range(200):
        x = D.step(x, 0.0, DT, P, plant="friction")
        v.append(x[1])
    decel = P.mu_r * 5 * P.g / 7 * P.r_g / P.L
    t_stop = 0.05 / decel  # about 1.2 s
    assert np.all(np.diff(v) <= 0)
    assert x[1] == 0.0  # stopped, not reversed
    assert abs(x[0] - 0.05 * t_stop / 2) < 1e-4  # distance of a uniformly decelerated ball


def test_unknown_plant_is_rejected():
    with pytest.raises(ValueError, match="unknown plant"):
        D.step(np.zeros(4), 0.0, DT, P, plant="magic")
