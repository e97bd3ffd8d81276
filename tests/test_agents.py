"""The classical agents: gains against closed forms, model consistency, full episodes, bad input."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import agents
import ballbeam_env  # noqa: F401  (registers BallBeam-v0)
from agents.base import AgentContext
from agents.common import ReferenceDerivatives, discrete_model, dlqr
from agents.feedback_linearization import gains_from_poles, output_derivatives
from agents.lqr import score_lqr
from agents.pid_lqr import servo_lqr_gain
from agents.preview import PreviewLQRAgent, integral_model, preview_gains
from agents.rollout import run_episode
from ballbeam_env import dynamics
from ballbeam_env.params import ConfigError, PlantParams

P = PlantParams()
DT = 0.01
CTX = AgentContext()
# Every preset except the zero agent, which lets the ball roll off by design.
CONTROLLERS = [n for n in agents.available() if n != "zero"]
RUNS = {
    "sine": {"reference": "sine"},
    "square": {"reference": "square"},
    "tester": {"reference": "tester", "x0": [-0.19, 0.0, 0.0, 0.0]},
}


def dare_residual(A, B, Q, R, Pm):
    BtP = B.T @ Pm
    return A.T @ Pm @ A - Pm + Q - A.T @ Pm @ B @ np.linalg.solve(R + BtP @ B, BtP @ A)


# ---------------------------------------------------------------------------- linear model and LQR
def test_discrete_model_matches_closed_form_servo():
    Ad, Bd = discrete_model(P, DT)
    e = math.exp(-DT / P.tau)
    # The servo block is theta'' = (-theta' + K u) / tau: closed-form zero-order hold.
    np.testing.assert_allclose(Ad[2:, 2:], [[1.0, P.tau * (1 - e)], [0.0, e]], rtol=1e-12)
    np.testing.assert_allclose(Bd[2:, 0], [P.K * (DT - P.tau * (1 - e)), P.K * (1 - e)], rtol=1e-10)
    # The ball block: z'' = g' theta, so the first column is a double integrator.
    np.testing.assert_allclose(Ad[0:2, 0:2], [[1.0, DT], [0.0, 1.0]], atol=1e-14)


def test_scalar_lqr_matches_hand_solved_dare():
    # x+ = a x + b u, cost q x^2 + r u^2: P solves b^2 P^2 + (r - a^2 r - q b^2) P - q r = 0 and
    # K = a b P / (r + b^2 P). The plant's own servo-rate mode: w+ = e w + K (1 - e) u.
    e = math.exp(-DT / P.tau)
    a, b = e, P.K * (1 - e)
    for q, r in ((100.0, 1.0), (1.0, 81.0), (1800.0, 5.0)):
        c = r - a * a * r - q * b * b
        p_hand = (-c + math.sqrt(c * c + 4 * b * b * q * r)) / (2 * b * b)
        k_hand = a * b * p_hand / (r + b * b * p_hand)
        K, Pm = dlqr(a, b, q, r)
        assert Pm[0, 0] == pytest.approx(p_hand, rel=1e-9)
        assert K[0, 0] == pytest.approx(k_hand, rel=1e-9)
    # An unstable plant, a = 2, b = 1, q = r = 1: P^2 - 4 P - 1 = 0, so P = 2 + sqrt(5).
    K, Pm = dlqr(2.0, 1.0, 1.0, 1.0)
    assert Pm[0, 0] == pytest.approx(2 + math.sqrt(5), rel=1e-9)
    assert K[0, 0] == pytest.approx(2 * Pm[0, 0] / (1 + Pm[0, 0]), rel=1e-9)


def test_servo_and_score_lqr_solve_their_dare():
    Ad, Bd = discrete_model(P, DT)
    G = servo_lqr_gain(P, DT, (1000.0, 100.0), 1.0)
    import scipy.linalg

    Ps = scipy.linalg.solve_discrete_are(Ad[2:, 2:], Bd[2:], np.diag([1000.0, 100.0]), np.array([[1.0]]))
    np.testing.assert_allclose(
        G, np.linalg.solve(1.0 + Bd[2:].T @ Ps @ Bd[2:], Bd[2:].T @ Ps @ Ad[2:, 2:])[0]
    )
    K, Pm, A, B = score_lqr(P, DT, 1800.0, 5.0)
    Q = np.diag([1800.0, 0, 0, 0])
    R = np.array([[5.0]])
    assert np.abs(dare_residual(A, B, Q, R, Pm)).max() < 1e-6 * np.abs(Pm).max()
    assert np.all(np.abs(np.linalg.eigvals(A - B @ K[None])) < 1.0)


@pytest.mark.parametrize("integral", [0.0, 1e4])
def test_preview_gains_equal_the_batch_least_squares_optimum(integral):
    """u_0 of the preview tracker equals the optimum of the stacked finite problem with the exact
    tail value x'Px - 2 s_inf' x (the reference held after the preview); with ``integral`` the
    state carries xi+ = xi + dt (z - r), so the reference also drives the model."""
    q, rho, N = 1800.0, 5.0, 60
    if integral:
        A, B, E = integral_model(*discrete_model(P, DT), DT)
        Q = np.diag([q, 0.0, 0.0, 0.0, integral])
        K, Pm = dlqr(A, B, Q, np.array([[rho]]))
        K = K.reshape(5)
    else:
        K, Pm, A, B = score_lqr(P, DT, q, rho)
        E = np.zeros(4)
        Q = np.diag([q, 0.0, 0.0, 0.0])
    n = A.shape[0]
    f, tail, now = preview_gains(A, B, K, Pm, q, rho, N, E if integral else None)
    rng = np.random.default_rng(3)
    x0 = rng.normal(size=n) * ([0.05, 0.05, 0.1, 0.5] + [0.01] * (n - 4))
    r = 0.1 * np.sin(np.arange(N + 1) * 0.07) + 0.02 * rng.normal(size=N + 1)  # r_0 .. r_N
    # Stack x_i = A^i x0 + sum_{j<i} A^(i-1-j) (B u_j + E r_j), i = 0..N.
    Bv = B.reshape(n)
    Phi = np.stack([np.linalg.matrix_power(A, i) for i in range(N + 1)])
    Gam = np.zeros((N + 1, n, N))
    off = np.zeros((N + 1, n))
    for i in range(1, N + 1):
        off[i] = A @ off[i - 1] + E * r[i - 1]
        for j in range(i):
            Gam[i, :, j] = Phi[i - 1 - j] @ Bv
    Acl_T = (A - np.outer(Bv, K)).T
    m = np.zeros(n)
    m[0] = q
    m = m - Acl_T @ Pm @ E
    s_N = np.linalg.solve(np.eye(n) - Acl_T, m) * r[N]
    c = np.zeros(n)
    c[0] = q
    # Cost: sum_{i<N} x_i'Q x_i - 2 q r_i z_i + rho u_i^2 + x_N' P x_N - 2 s_N' x_N (quadratic in U).
    H = rho * np.eye(N)
    g = np.zeros(N)
    for i in range(N):
        base = Phi[i] @ x0 + off[i]
        H += Gam[i].T @ Q @ Gam[i]
        g += Gam[i].T @ (Q @ base) - Gam[i].T @ c * r[i]
    base = Phi[N] @ x0 + off[N]
    H += Gam[N].T @ Pm @ Gam[N]
    g += Gam[N].T @ (Pm @ base) - Gam[N].T @ s_N
    U = np.linalg.solve(H, -g)
    u0 = -K @ x0 + now * r[0] + f @ r[1:] + tail * r[N]
    assert u0 == pytest.approx(U[0], rel=1e-6, abs=1e-9)
    assert (now != 0.0) == bool(integral)


def test_integral_action_removes_the_friction_offset():
    # Friction plant, constant reference: static friction parks the ball short of it; only the
    # integrating tracker pushes on to the reference.
    env = gym.make("BallBeam-v0", reference="constant", level=0.05, plant="friction", duration=30.0)
    errs = {}
    for name in ("preview_lqr", "preview_lqr_hw"):
        ep = run_episode(agents.make(name), env)
        errs[name] = float(np.abs(ep.z[ep.t > 20.0] - 0.05).mean())
    assert errs["preview_lqr_hw"] < 0.5 * errs["preview_lqr"]


def test_preview_tracker_has_no_offset_on_a_constant_reference():
    ag = PreviewLQRAgent(None, CTX)
    assert ag.ff_weights.sum() == pytest.approx(ag.K[0], rel=1e-9)
    spec = CTX.obs
    obs = np.zeros(spec.size)
    obs[0] = 0.07
    obs[spec.ref.start] = 0.07
    obs[spec.preview] = 0.07
    assert ag.act(obs) == pytest.approx(0.0, abs=1e-9)


# ---------------------------------------------------------------------------- feedback linearisation
def test_fl_output_derivatives_agree_with_dynamics():
    rng = np.random.default_rng(0)
    x = rng.uniform([-0.2, -0.3, -0.9, -8.0], [0.2, 0.3, 0.9, 8.0], size=(50, 4))
    u = rng.uniform(-10, 10, size=50)
    _, _, xi3, xi4, lf4, lg4 = output_derivatives(x, P, better=True)
    np.testing.assert_allclose(xi3, dynamics.ball_acceleration(x[:, 0], x[:, 2], x[:, 3], P), atol=1e-12)
    A, _ = dynamics.jacobian(x, P)
    F0 = dynamics.continuous_dynamics(x, 0.0, P)
    np.testing.assert_allclose(xi4, np.einsum("ni,ni->n", A[:, 1, :], F0), rtol=1e-10, atol=1e-12)
    # d xi4/dt along eq. (1) by a central difference of xi4 along the flow.
    h = 1e-6
    F = dynamics.continuous_dynamics(x, u, P)
    _, _, _, xp, _, _ = output_derivatives(x + h * F, P, better=True)
    _, _, _, xm, _, _ = output_derivatives(x - h * F, P, better=True)
    np.testing.assert_allclose(lf4 + lg4 * u, (xp - xm) / (2 * h), rtol=1e-5, atol=1e-6)
    # The worse approximation: xi3 = a sin(theta), L_g L_f^3 h = a K cos(theta) / tau (report).
    _, _, w3, w4, _, wg = output_derivatives(x, P, better=False)
    np.testing.assert_allclose(w3, P.gain * np.sin(x[:, 2]))
    np.testing.assert_allclose(wg, P.gain * P.K * np.cos(x[:, 2]) / P.tau)


def test_fl_friction_xi3_is_the_rolling_friction_acceleration():
    x = np.array([[0.05, 0.1, 0.2, 0.0], [-0.05, -0.2, -0.3, 0.0]])
    sm = np.sign(x[:, 1]) * P.mu_r
    _, _, xi3, _, _, _ = output_derivatives(x, P, better=True, sigma_mu=sm)
    ref = dynamics.ball_acceleration_friction(x[:, 0], x[:, 1], x[:, 2], x[:, 3], P)
    np.testing.assert_allclose(xi3, ref, atol=1e-12)


def test_fl_gains_from_poles():
    k = gains_from_poles((-1.0, -2.0, -3.0, -4.0))
    # (s+1)(s+2)(s+3)(s+4) = s^4 + 10 s^3 + 35 s^2 + 50 s + 24
    np.testing.assert_allclose(k, [24.0, 50.0, 35.0, 10.0])


def test_reference_derivatives_differentiate_a_sine_and_ignore_jumps():
    w = 2 * np.pi / 8
    d = ReferenceDerivatives(DT)
    for k in range(300):
        t = k * DT
        ddd, dddd = d.update(-0.075 * w * w * math.sin(w * t))
    t_mid = (299 - 0.5) * DT
    assert ddd == pytest.approx(-0.075 * w**3 * math.cos(w * t_mid), rel=1e-3)
    assert dddd == pytest.approx(0.075 * w**4 * math.sin(w * (299 - 1) * DT), rel=1e-2)
    assert d.update(5.0) == (0.0, 0.0)  # a jump of ddz_ref is a discontinuity, not a spike


# ---------------------------------------------------------------------------- full episodes
@pytest.mark.parametrize("run", sorted(RUNS))
@pytest.mark.parametrize("name", CONTROLLERS)
def test_every_filtered_agent_completes_90_s_safely(name, run):
    env = gym.make("BallBeam-v0", **RUNS[run])
    ep = run_episode(agents.make(name), env, seed=0)
    assert not ep.terminated
    assert ep.t[-1] == pytest.approx(90.0)
    assert math.isfinite(ep.cost["total"])
    assert ep.cost["safety"] == 0.0, f"{name} on {run}: safety violation"
    # The course's good controllers land far below the zero agent's infinity; a sanity ceiling:
    assert ep.cost["total"] < {"sine": 2.0, "square": 8.0, "tester": 10.0}[run]


def test_scores_near_the_independent_reimplementation():
    """The facts page (ideal plant, noise-free, report's EKF): PID-LQR 0.25 sine, LQR 0.224 sine,
    preview tracker (full state, whole reference) 0.884 square. Unfiltered, with the env's EKF."""
    env = gym.make("BallBeam-v0", reference="sine")
    assert run_episode(agents.make("pid_lqr", safety=False), env).cost["total"] == pytest.approx(
        0.25, abs=0.03
    )
    assert run_episode(agents.make("lqr", safety=False), env).cost["total"] == pytest.approx(0.224, abs=0.02)
    env = gym.make("BallBeam-v0", reference="square")
    assert run_episode(agents.make("preview_lqr", safety=False), env).cost["total"] == pytest.approx(
        0.9, abs=0.05
    )


def test_zero_agent_lets_the_ball_roll_off():
    env = gym.make("BallBeam-v0", reference="sine")
    ag = agents.make("zero")
    assert not hasattr(ag, "stats")  # the zero preset is unfiltered
    ep = run_episode(ag, env)
    assert ep.terminated and ep.cost["total"] == math.inf
    assert np.all(ep.u == 0.0)


def test_hardware_ramp_limits_the_voltage():
    ag = agents.make("pid_lqr_hw", safety=False)
    spec = CTX.obs
    obs = np.zeros(spec.size)
    obs[2] = math.radians(-55)
    obs[spec.time] = 0.1
    a, _ = ag.predict(obs)
    assert abs(float(a[0])) <= 0.5 + 10 * 0.1 + 1e-6
    obs[spec.time] = 5.0
    a, _ = ag.predict(obs)
    assert abs(float(a[0])) <= 3.0 + 1e-6


def test_batch_predict_matches_single_and_keeps_state_per_env():
    ag = agents.make("pid_lqr_hw", safety=False)  # has integrators
    spec = CTX.obs
    rng = np.random.default_rng(1)
    obs = np.zeros((3, spec.size))
    obs[:, 0] = rng.uniform(-0.1, 0.1, 3)
    obs[:, spec.time] = 2.0
    batch = [ag.predict(obs)[0] for _ in range(3)]
    singles = []
    for i in range(3):
        s = agents.make("pid_lqr_hw", safety=False)
        singles.append([s.predict(obs[i])[0][0] for _ in range(3)])
    np.testing.assert_allclose(np.array(batch)[:, :, 0].T, singles, rtol=1e-6)


# ---------------------------------------------------------------------------- bad input
def test_unknown_agent_lists_available():
    with pytest.raises(ConfigError) as exc:
        agents.make("nope")
    assert "nope" in str(exc.value)
    for n in agents.available():
        assert n in str(exc.value)


@pytest.mark.parametrize(
    "name, field, value, words",
    [
        ("pid_lqr", "kp1", -1.0, ["pid_lqr.kp1", "[0.0, 10000.0]"]),
        ("pid_lqr", "Q", [1.0], ["pid_lqr.Q", "2 entries"]),
        ("pid_lqr", "v_sat_max", 0.0, ["pid_lqr.v_sat_max", "(0.0, 1000.0]"]),
        ("fl", "poles", [-1.0, -2.0, -3.0, 4.0], ["fl.poles[3]", "allowed"]),
        ("fl", "approximation", "best", ["fl.approximation", "better"]),
        ("fl", "mu_s", 0.8, ["fl.mu_s", "allowed"]),
        ("fl", "v_sat_rate", -1.0, ["fl.v_sat_rate", "[0.0, 1000000.0]"]),
        ("lqr", "r_energy", 0.0, ["lqr.r_energy", "(0.0"]),
        ("preview_lqr", "horizon", 5.0, ["preview_lqr.horizon", "[0, 2.0]"]),
    ],
)
def test_out_of_range_fields_name_the_field_and_range(name, field, value, words):
    with pytest.raises(ConfigError) as exc:
        agents.make(name, **{field: value})
    for w in words:
        assert w in str(exc.value)


def test_unknown_field_is_rejected_with_the_allowed_ones():
    with pytest.raises(ConfigError) as exc:
        agents.make("lqr", q_trackin=3.0)
    assert "q_trackin" in str(exc.value) and "q_tracking" in str(exc.value)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_wrong_observation_shape_is_an_error(name):
    ag = agents.make(name, safety=False)
    with pytest.raises(ValueError, match="shape"):
        ag.predict(np.zeros(7))


@pytest.mark.parametrize("name", CONTROLLERS)
def test_non_finite_estimate_gives_a_finite_action_and_a_warning(name):
    ag = agents.make(name)
    obs = np.zeros(CTX.obs.size)
    ag.predict(obs)  # one finite step first
    obs[1] = np.nan
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        a, _ = ag.predict(obs)
    assert np.all(np.isfinite(a)) and a.shape == (1,)
    assert any("non-finite" in str(w.message) for w in rec)
