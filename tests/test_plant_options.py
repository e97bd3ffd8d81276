"""The hardware plant options: the servo deadzone, the servo mismatch (K_scale, tau_scale) and
their validation."""

import math

import gymnasium as gym
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import ballbeam_env  # noqa: F401  (registers BallBeam-v0)
from ballbeam_env import dynamics as D
from ballbeam_env.backends.sim import randomized_params
from ballbeam_env.params import ConfigError, PlantParams, RandomizationParams

DT = 0.01


def test_deadzone_hand_computed():
    assert D.deadzone(0.3, 0.5, D.ops_for(0.0)) == 0.0
    assert D.deadzone(-0.5, 0.5, D.ops_for(0.0)) == 0.0
    assert D.deadzone(2.0, 0.5, D.ops_for(0.0)) == pytest.approx(1.5)
    assert D.deadzone(-2.0, 0.5, D.ops_for(0.0)) == pytest.approx(-1.5)
    np.testing.assert_allclose(D.deadzone(np.array([-2.0, 0.1, 0.7]), 0.5), [-1.5, 0.0, 0.2])


def test_servo_inside_deadzone_coasts_down():
    """|u| <= deadzone: the servo decays as with u = 0, exactly (dtheta e^{-t/tau})."""
    p = PlantParams(u_deadzone=0.4)
    x = D.step(np.array([0.0, 0.0, 0.1, 2.0]), 0.35, DT, p)
    e = math.exp(-DT / p.tau)
    assert x[3] == pytest.approx(2.0 * e, rel=1e-12)
    assert x[2] == pytest.approx(0.1 + 2.0 * p.tau * (1 - e), rel=1e-12)


def test_deadzone_plant_matches_solve_ivp():
    """With a deadzone, the integrator against RK45 at rtol 1e-10 of eq. (1) driven by the
    deadzone's output (computed here by hand), over 1 s of random held voltages."""
    p = PlantParams(u_deadzone=0.6)
    rng = np.random.default_rng(3)
    inputs = rng.uniform(-2.0, 2.0, 100)
    x = np.array([0.05, 0.0, math.radians(-20), 0.0])
    ref = x.copy()
    for u in inputs:
        u_eff = math.copysign(max(abs(u) - 0.6, 0.0), u)
        # eq. (1) by hand, with the deadzone's output and no deadzone in the right-hand side
        sol = solve_ivp(
            lambda t, s, v=u_eff: D.continuous_dynamics(s, v, PlantParams(), "ideal"),
            (0.0, DT),
            ref,
            rtol=1e-10,
            atol=1e-12,
        )
        ref = sol.y[:, -1]
        x = D.step(x, u, DT, p, "ideal")
    assert abs(x[0] - ref[0]) < 1e-6
    np.testing.assert_allclose(x[2:], ref[2:], atol=1e-9)
    # the continuous right-hand side applies the same deadzone, for both plants
    for plant in ("ideal", "friction"):
        F = D.continuous_dynamics(np.zeros(4), 1.0, p, plant)
        assert F[3] == pytest.approx(p.K * 0.4 / p.tau)


def test_deadzone_batch_equals_single():
    p = PlantParams(u_deadzone=0.3)
    rng = np.random.default_rng(0)
    X = rng.normal(0.0, [0.05, 0.1, 0.3, 1.0], size=(6, 4))
    U = rng.uniform(-1.0, 1.0, 6)
    batch = D.step(X, U, DT, p, "friction")
    for i in range(6):
        np.testing.assert_allclose(batch[i], D.step(X[i], U[i], DT, p, "friction"), atol=1e-14)


def test_servo_mismatch_scales_the_true_plant_only():
    r = RandomizationParams(K_scale=0.8, tau_scale=1.5)
    assert r.active
    p = randomized_params(PlantParams(), r, np.random.default_rng(0))
    assert p.K == pytest.approx(1.2) and p.tau == pytest.approx(0.0375)
    env = gym.make(
        "BallBeam-v0", reference="sine", duration=1.0, randomize={"K_scale": 0.8, "tau_scale": 1.5}
    )
    env.reset(seed=0)
    assert env.unwrapped.backend.params.K == pytest.approx(1.2)
    assert env.unwrapped.ekf.plant.K == 1.5  # the EKF keeps the model's servo


def test_servo_mismatch_in_vector_env_matches_single():
    kw = dict(reference="sine", duration=0.5, randomize={"K_scale": 0.7, "tau_scale": 2.0, "K_rel": 0.1})
    venv = gym.make_vec("BallBeam-v0", num_envs=2, vectorization_mode="vector_entry_point", **kw)
    venv.reset(seed=5)
    for _ in range(20):
        _, _, _, _, info = venv.step(np.full((2, 1), 1.0))
    for i in range(2):
        env = gym.make("BallBeam-v0", **kw)
        env.reset(seed=5 + i)
        for _ in range(20):
            _, _, _, _, one = env.step(np.array([1.0]))
        np.testing.assert_allclose(info["state"][i], one["state"], atol=1e-12)


@pytest.mark.parametrize(
    ("make", "key"),
    [
        (lambda: PlantParams(u_deadzone=-0.1), "plant.u_deadzone"),
        (lambda: PlantParams(u_deadzone=7.0), "plant.u_deadzone"),
        (lambda: PlantParams(theta_offset=0.5), "plant.theta_offset"),
        (lambda: RandomizationParams(K_scale=0.1), "randomize.K_scale"),
        (lambda: RandomizationParams(tau_scale=9.0), "randomize.tau_scale"),
    ],
)
def test_plant_options_out_of_range_name_the_key(make, key):
    with pytest.raises(ConfigError, match=rf"{key}.*allowed"):
        make()


def test_beam_offset_shifts_the_angle_the_ball_feels():
    """theta_offset: the ball at rest on a servo at -offset does not move; the integration
    equals the offset-free plant with the servo angle shifted (hand-computed equivalence)."""
    off = math.radians(2.0)
    p = PlantParams(theta_offset=off)
    x = D.step(np.array([0.03, 0.0, -off, 0.0]), 0.0, DT, p)
    assert abs(x[0] - 0.03) < 1e-15 and x[1] == 0.0
    rng = np.random.default_rng(1)
    x = y = np.array([0.02, 0.05, -0.3, 0.4])
    for u in rng.uniform(-2, 2, 50):
        x = D.step(x, u, DT, p, "friction")
        y = D.step(y + [0, 0, off, 0], u, DT, PlantParams(), "friction") - [0, 0, off, 0]
    np.testing.assert_allclose(x, y, atol=1e-12)
    F = D.continuous_dynamics(np.array([0.0, 0.0, -off, 0.0]), 0.0, p, "ideal")
    assert abs(F[1]) < 1e-15
    # the model functions (EKF, agents' design) keep eq. (1) without the option
    assert D.ball_acceleration(0.0, -off, 0.0, p) == pytest.approx(-PlantParams().gain * math.sin(off))
    np.testing.assert_allclose(
        D.euler_step(np.zeros(4), 1.0, DT, p), D.euler_step(np.zeros(4), 1.0, DT, PlantParams())
    )


def test_euler_step_is_the_components_form():
    rng = np.random.default_rng(2)
    X = rng.normal(0.0, [0.05, 0.1, 0.3, 1.0], size=(5, 4))
    P = PlantParams()
    ref = X + DT * D.continuous_dynamics(X, 0.7, P)
    np.testing.assert_allclose(D.euler_step(X, 0.7, DT, P), ref, atol=1e-14)
