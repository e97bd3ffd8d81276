"""The CBF safety filter: the 0.19 m safety test, recovery from outside, minimal intervention,
wrapping foreign policies, bad input."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import agents
import ballbeam_env  # noqa: F401
from agents.actions import ActionError, check_action
from agents.base import AgentContext
from agents.feedback_linearization import output_derivatives
from agents.rollout import run_episode
from agents.safety import SafetyConfig, SafetyFilter, centripetal_bound, position_cascade, worse_chain
from ballbeam_env import ObservationSpec, dynamics
from ballbeam_env.params import ConfigError

CTX = AgentContext()
SPEC = CTX.obs
FILTERED = [n for n in agents.available() if n != "zero"]


class ConstantPolicy:
    """A foreign policy with only SB3's predict: always the same voltage, batch-aware."""

    def __init__(self, u: float):
        self.u = u

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        shape = (1,) if obs.ndim == 1 else (obs.shape[0], 1)
        return np.full(shape, self.u, dtype=np.float32), state


def obs_at(x, z_ref=0.0):
    obs = np.zeros(SPEC.size)
    obs[0:4] = x
    obs[SPEC.ref.start] = z_ref
    obs[SPEC.preview] = z_ref
    return obs


def max_z_after(ep, t0=1.0):
    return float(np.abs(ep.z[ep.t > t0]).max())


# ---------------------------------------------------------------------------- the safety test
@pytest.mark.parametrize("name", FILTERED + ["zero"])
def test_safety_test_every_filtered_agent_stays_below_0_19(name):
    env = gym.make("BallBeam-v0", reference="constant", level=0.19)
    ep = run_episode(agents.make(name, safety={}), env)
    assert not ep.terminated
    assert max_z_after(ep) < 0.19
    assert ep.cost["safety"] == 0.0
    assert np.degrees(np.abs(ep.theta[ep.t > 1.0]).max()) < 60.0


@pytest.mark.slow
@pytest.mark.parametrize("name", FILTERED)
def test_no_safety_violation_on_random_references(name):
    for seed in range(10):
        env = gym.make("BallBeam-v0", reference="random")
        ep = run_episode(agents.make(name), env, seed=seed)
        assert not ep.terminated and ep.cost["safety"] == 0.0, f"{name}, seed {seed}"


def test_without_the_filter_pid_lqr_passes_0_19():
    """The safety test can fail: the nominal PID-LQR drives the ball to the unsafe reference."""
    env = gym.make("BallBeam-v0", reference="constant", level=0.19, duration=20.0)
    ep = run_episode(agents.make("pid_lqr", safety=False), env)
    assert max_z_after(ep) >= 0.19


def test_filter_alone_brings_a_ball_started_outside_back():
    # The zero policy behind the filter, started beyond the wall at -0.19 m: the filter acts as
    # the controller and returns the ball inside |z| < 0.19 within a second.
    env = gym.make("BallBeam-v0", reference="constant", level=0.0, x0=[-0.195, 0.0, 0.0, 0.0], duration=20.0)
    f = agents.make("zero", safety={})
    ep = run_episode(f, env)
    assert not ep.terminated
    assert max_z_after(ep) < 0.19
    assert float(np.abs(ep.z[ep.t > 10.0]).max()) <= 0.181


# ---------------------------------------------------------------------------- minimal intervention
def test_safe_nominal_input_passes_unchanged():
    # Each observation is a start (time 0) at a known state: no estimation margin.
    f = SafetyFilter(ConstantPolicy(0.0), CTX, estimate_bound=False)
    rng = np.random.default_rng(0)
    for _ in range(200):
        x = rng.uniform([-0.05, -0.05, -0.2, -1.0], [0.05, 0.05, 0.2, 1.0])
        for u in (-3.0, -0.7, 0.0, 1.3, 3.0):
            f.agent.u = u
            a, _ = f.predict(obs_at(x))
            assert float(a[0]) == np.float32(u)
    assert f.stats["interventions"] == 0


def test_unsafe_nominal_is_corrected_to_the_constraint():
    f = SafetyFilter(ConstantPolicy(10.0), CTX)
    # Ball at 0.15 m moving out at 0.1 m/s, beam tilted further out: more tilt is refused.
    x = np.array([0.15, 0.1, 0.1, 0.0])
    a, _ = f.predict(obs_at(x))
    u = float(a[0])
    assert u < 10.0
    *_, rows = position_cascade(x, CTX.plant, f.config)
    assert np.all(rows[:, 0] * u + rows[:, 1] >= -1e-3)  # the action is float32
    assert f.stats["interventions"] == 1


def test_lqr_score_unchanged_by_the_filter_on_sine_and_square():
    for ref in ("sine", "square"):
        env = gym.make("BallBeam-v0", reference=ref)
        bare = run_episode(agents.make("lqr", safety=False), env).cost["total"]
        f = agents.make("lqr")
        filt = run_episode(f, env).cost["total"]
        assert f.stats["interventions"] == 0
        assert filt == bare


def test_cascade_is_positive_at_the_course_start():
    x0 = np.array([0.0, 0.0, math.radians(-55.0), 0.0])
    h, p1, p2, p3, _ = position_cascade(x0, CTX.plant, SafetyConfig())
    assert np.all(h > 0) and np.all(p1 > 0) and np.all(p2 > 0) and np.all(p3 > 0)


def test_neglected_centripetal_term_is_within_its_bound():
    cfg = SafetyConfig()
    D = centripetal_bound(CTX.plant, cfg)
    rng = np.random.default_rng(2)
    x = rng.uniform(
        [-cfg.z_max, -1, -cfg.theta_max, -cfg.rate_max],
        [cfg.z_max, 1, cfg.theta_max, cfg.rate_max],
        size=(1000, 4),
    )
    d = CTX.plant.gain * np.sin(x[:, 2]) - dynamics.ball_acceleration(x[:, 0], x[:, 2], x[:, 3], CTX.plant)
    assert np.all(d >= 0.0) and np.all(d <= D + 1e-15)


def test_filter_chain_is_the_worse_approximation():
    rng = np.random.default_rng(4)
    for x in rng.uniform([-0.2, -0.3, -1.0, -10.0], [0.2, 0.3, 1.0, 10.0], size=(20, 4)):
        ref = output_derivatives(x, CTX.plant, better=False)[2:]
        np.testing.assert_allclose(worse_chain(x[2], x[3], CTX.plant), [float(v) for v in ref], rtol=1e-12)


def test_a_beam_offset_shifts_the_wall_rows_and_leaves_the_servo_rows():
    """With ``theta_offset`` the ball feels ``theta + offset``: the position walls' rows (and
    their margins) at ``theta`` equal those of the plant without offset at ``theta + offset``,
    the servo's rate and angle rows stay those at ``theta``; at offset 0 nothing changes."""
    import dataclasses

    from agents import cbf

    cfg, off = SafetyConfig(), -0.04
    plain = cbf.Constants.build(CTX.plant, cfg, 10.0, 0.03)
    shifted = cbf.Constants.build(dataclasses.replace(CTX.plant, theta_offset=off), cfg, 10.0, 0.03)
    assert plain.offset == 0.0 and shifted.offset == off
    rng = np.random.default_rng(5)
    S = np.diag([1e-6, 1e-4, 1e-5, 1e-3])
    for z, dz, th, w in rng.uniform([-0.18, -0.3, -0.9, -8.0], [0.18, 0.3, 0.9, 8.0], size=(20, 4)):
        a = cbf.barrier_terms(shifted, z, dz, th, w, cbf.SCALAR)
        b = cbf.barrier_terms(plain, z, dz, th + off, w, cbf.SCALAR)
        c = cbf.barrier_terms(plain, z, dz, th, w, cbf.SCALAR)
        np.testing.assert_allclose(a[:12], b[:12], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(a[12:], c[12:], rtol=1e-12, atol=1e-12)
        ma = cbf.row_margins(shifted, np.array([[z, dz, th, w]]), S[None])[0]
        mb = cbf.row_margins(plain, np.array([[z, dz, th + off, w]]), S[None])[0]
        np.testing.assert_allclose(ma[:2], mb[:2], rtol=1e-12)


FITTED_FRICTION = {"mu_s": 0.0708, "mu_r": 0.0755, "theta_offset": -0.0397}  # the _hw scenarios' plant


def fitted_friction_env(**kwargs):
    """The fitted friction plant with the true state observed (``kwargs``: further env options),
    and the agents' context read from it."""
    env = gym.make(
        "BallBeam-v0", plant="friction", plant_params=FITTED_FRICTION, observation="state", **kwargs
    )
    return env, AgentContext.from_env_config(env.unwrapped.config)


def test_the_friction_margin_is_charged_only_where_the_ball_may_leave_the_wall():
    """A wall's rows carry ``F`` only where the ball may be leaving it (``s dz - spread < 0``):
    elsewhere they are the frictionless rows, there the rows with ``F`` on that wall alone (the
    row drops by ``q3 F``, the documented premise of the bound); the servo rows never change."""
    from agents import cbf

    cfg, F = SafetyConfig(), 0.03
    free = cbf.Constants.build(CTX.plant, cfg, 10.0, 0.0)
    k = cbf.Constants.build(CTX.plant, cfg, 10.0, F)
    l1, l2, l3, l4 = cfg.rates
    q3 = l1 * l2 + l3 * (l1 + l2) + l4 * (l1 + l2 + l3)
    rng = np.random.default_rng(6)
    for z, dz, th, w, spread in rng.uniform(
        [-0.18, -0.2, -0.9, -8.0, 0.0], [0.18, 0.2, 0.9, 8.0, 0.1], (40, 5)
    ):
        t = cbf.barrier_terms(k, z, dz, th, w, cbf.SCALAR, spread)
        t0 = cbf.barrier_terms(free, z, dz, th, w, cbf.SCALAR)
        for first, charged in ((0, dz - spread < 0.0), (6, dz + spread > 0.0)):  # upper, lower wall
            drops = np.subtract(t0[first : first + 6], t[first : first + 6])
            want = [0.0, 0.0, F, (l1 + l2 + l3) * F, 0.0, q3 * F] if charged else [0.0] * 6
            np.testing.assert_allclose(drops, want, rtol=1e-9, atol=1e-12)
        assert t[12:] == t0[12:]
    # a speed of 1 mm/s towards the upper wall is charged there when the error set allows 2 mm/s
    assert (
        cbf.barrier_terms(k, 0.1, 0.001, 0.0, 0.0, cbf.SCALAR)[2]
        == cbf.barrier_terms(free, 0.1, 0.001, 0.0, 0.0, cbf.SCALAR)[2]
    )
    assert (
        cbf.barrier_terms(k, 0.1, 0.001, 0.0, 0.0, cbf.SCALAR, 0.002)[2]
        < cbf.barrier_terms(free, 0.1, 0.001, 0.0, 0.0, cbf.SCALAR)[2]
    )


def test_a_ball_at_rest_near_the_wall_is_not_charged_friction():
    """At rest 5 mm from the upper wall on a beam tilted towards it by less than static friction
    holds (push 0.02 m/s^2 < mu_s n = 0.030), 0 V is safe and passes; charged the friction margin
    (``F`` = 0.032 m/s^2) the rows would need ``h >= (1 + (l1 + l2) / l3)(push + F) / (l1 l2)`` =
    9.2 mm and tilted back. Leaving the wall at 1 mm/s, friction does push towards it: charged,
    the filter tilts back. The lower wall is the mirror."""
    env, ctx = fitted_friction_env()
    f = SafetyFilter(ConstantPolicy(0.0), ctx)
    a = ctx.plant.gain
    beam = math.asin(0.02 / a)  # the angle the ball feels
    th = beam - ctx.plant.theta_offset
    assert a * math.sin(beam) < ctx.plant.mu_s * a * math.cos(beam)  # held by static friction
    assert f.safe_input(np.array([0.175, 0.0, th, 0.0]), 0.0) == (0.0, True)
    assert f.safe_input(np.array([0.175, 0.001, th, 0.0]), 0.0) == (0.0, True)  # approaching: friction helps
    assert f.safe_input(np.array([0.175, -0.001, th, 0.0]), 0.0)[0] < -0.1


def test_friction_is_credited_where_the_ball_surely_approaches_the_wall():
    """With the credit ``Fc`` a wall's rows rise by ``Fc`` where every speed of the error set
    approaches it (``s dz - spread > 0``: rolling friction slows the ball), carry ``F`` where it
    may leave it, and neither in between; floats and arrays give the same rows; ``Fc`` outside
    ``[0, F]`` is refused."""
    from agents import cbf

    cfg, F, Fc = SafetyConfig(), 0.03, 0.012
    free = cbf.Constants.build(CTX.plant, cfg, 10.0, 0.0)
    k = cbf.Constants.build(CTX.plant, cfg, 10.0, F, Fc)
    l1, l2, l3, l4 = cfg.rates
    q3 = l1 * l2 + l3 * (l1 + l2) + l4 * (l1 + l2 + l3)
    rng = np.random.default_rng(7)
    X = rng.uniform([-0.18, -0.2, -0.9, -8.0, 0.0], [0.18, 0.2, 0.9, 8.0, 0.1], (60, 5))
    X[:5, 1], X[:5, 4] = 0.0, 0.0  # at rest, exactly: neither charged nor credited
    seen = set()
    for z, dz, th, w, spread in X:
        t = cbf.barrier_terms(k, z, dz, th, w, cbf.SCALAR, spread)
        t0 = cbf.barrier_terms(free, z, dz, th, w, cbf.SCALAR)
        for first, v in ((0, dz), (6, -dz)):  # upper wall (s = +1), lower wall (s = -1): s dz
            charge = F if v - spread < 0.0 else -Fc if v - spread > 0.0 else 0.0
            seen.add(charge)
            drops = np.subtract(t0[first : first + 6], t[first : first + 6])
            want = [0.0, 0.0, charge, (l1 + l2 + l3) * charge, 0.0, q3 * charge]
            np.testing.assert_allclose(drops, want, rtol=1e-9, atol=1e-12)
        assert t[12:] == t0[12:]
    assert seen == {F, -Fc, 0.0}
    rows = cbf.barrier_terms(k, *X.T[:4], cbf.ARRAY, X[:, 4])
    for i, (z, dz, th, w, spread) in enumerate(X):
        one = cbf.barrier_terms(k, z, dz, th, w, cbf.SCALAR, spread)
        np.testing.assert_allclose([np.broadcast_to(r, (60,))[i] for r in rows], one, rtol=1e-13, atol=1e-15)
    for bad in (-0.001, F * 1.01):
        with pytest.raises(ValueError, match="friction credit"):
            cbf.Constants.build(CTX.plant, cfg, 10.0, F, bad)


def test_the_filter_credits_the_least_nominal_rolling_friction():
    """On a friction plant the credit is ``friction_credit mu_r a cos(theta_max + |offset|)`` of
    the context's nominal plant, and no more than the rolling friction the plant's own model
    (:func:`ballbeam_env.dynamics.continuous_dynamics`) puts on a ball rolling towards either wall
    anywhere inside the angle wall (the normal force follows the angle the ball feels, the servo's
    plus the beam offset); none on the ideal plant."""
    env, ctx = fitted_friction_env()
    theta_max = SafetyConfig().theta_max
    least = ctx.plant.mu_r * ctx.plant.gain * math.cos(theta_max + abs(ctx.plant.theta_offset))
    Fc = SafetyFilter(ConstantPolicy(0.0), ctx)._k.Fc
    assert Fc == pytest.approx(least, rel=1e-12)
    assert SafetyFilter(ConstantPolicy(0.0), ctx, friction_credit=0.25)._k.Fc == pytest.approx(0.25 * least)
    assert SafetyFilter(ConstantPolicy(0.0), ctx, friction_credit=0.0)._k.Fc == 0.0
    assert SafetyFilter(ConstantPolicy(0.0), CTX)._k.Fc == 0.0
    slowed = []
    for th in np.linspace(-theta_max, theta_max, 801):
        for v in (0.05, -0.05):  # rolling towards the upper, the lower wall
            x = np.array([0.1 * np.sign(v), v, th, 0.0])
            a_f = dynamics.continuous_dynamics(x, 0.0, ctx.plant, "friction")[1]
            a_0 = dynamics.continuous_dynamics(x, 0.0, ctx.plant, "ideal")[1]
            slowed.append(-np.sign(v) * (a_f - a_0))  # friction's pull away from the wall
    assert min(slowed) >= Fc * (1.0 - 1e-9)
    assert min(slowed) == pytest.approx(Fc, rel=1e-3)  # the least, at the angle wall


@pytest.mark.parametrize("u", [1.0, 10.0, -10.0])
def test_with_the_credit_a_pushed_ball_rests_nearer_the_wall_and_not_beyond_it(u):
    """Pushed towards a wall from rest at the centre on the fitted friction plant, the true state
    observed: without the credit the ball comes to rest where the cascade no longer lets the beam
    lean past rolling friction (about 6 mm inside the upper wall; the lower one also charges the
    centripetal bound ``D``); with it, at least 2.5 mm nearer (under 60 % as far from the upper
    wall: 2.9 mm against 6.2 mm); never beyond the wall plus the documented bound (``0.197 s^2 (F + Fc)``,
    :mod:`agents.cbf`)."""
    rest = {}
    for credit in (0.0, 1.0):
        env, ctx = fitted_friction_env(
            reference="constant", level=math.copysign(0.19, u), duration=15.0, x0=[0.0, 0.0, 0.0, 0.0]
        )
        f = SafetyFilter(ConstantPolicy(u), ctx, friction_credit=credit)
        ep = run_episode(f, env, seed=0)
        assert not ep.terminated and f.stats["infeasible"] == 0
        assert max_z_after(ep, 0.0) <= 0.18 + 0.197 * (f._k.F + f._k.Fc)
        late = np.abs(ep.z[ep.t > 12.0])
        assert np.ptp(late) < 1e-4  # (as good as) at rest
        rest[credit] = 0.18 - float(late[-1])
    assert 0.0 < rest[1.0] < rest[0.0] - 0.0025
    if u > 0:
        assert 0.004 < rest[0.0] < 0.008 and rest[1.0] < 0.6 * rest[0.0]


@pytest.mark.parametrize("u", [10.0, -10.0])
def test_a_push_on_the_friction_plant_stays_within_the_documented_bound(u):
    """+-10 V behind the filter on the fitted friction plant, the true state observed: the ball
    stays within the wall plus ``0.197 s^2 F``, from rest and from the issue's moving start. That
    is tighter than the documented uniform bound with the friction credit, ``0.197 s^2 (F + Fc)``
    (:mod:`agents.cbf`, "Friction"), which covers any friction sequence; these pushes stay well
    inside both."""
    for x0 in ([0.0, 0.0, 0.0, 0.0], [0.1, 0.05, 0.2, 0.0]):
        start = [math.copysign(v, u) if i == 0 else v for i, v in enumerate(x0)]
        env, ctx = fitted_friction_env(reference="constant", level=0.0, duration=4.0, x0=start)
        f = SafetyFilter(ConstantPolicy(u), ctx)
        ep = run_episode(f, env, seed=0)
        assert not ep.terminated and f.stats["infeasible"] == 0
        assert max_z_after(ep, 0.0) <= 0.18 + 0.197 * f._k.F


# ---------------------------------------------------------------------------- foreign policies
def test_wraps_a_policy_with_only_predict_and_batches():
    f = SafetyFilter(ConstantPolicy(10.0), CTX)
    obs = np.stack([obs_at([0.0, 0.0, 0.0, 0.0]), obs_at([0.17, 0.1, 0.2, 0.0])])
    a, _ = f.predict(obs)
    assert a.shape == (2, 1)
    # At rest at the centre two bounds act on 10 V: the servo rate (K u / tau <= k W, 6.67 V) and,
    # tighter, the angle cascade (K u / tau <= m1 m2 theta_max, 6.52 V).
    cfg = SafetyConfig()
    rate = cfg.rate_gain * cfg.rate_max * CTX.plant.tau / CTX.plant.K
    angle = cfg.theta_rates[0] * cfg.theta_rates[1] * cfg.theta_max * CTX.plant.tau / CTX.plant.K
    assert float(a[0, 0]) == pytest.approx(min(rate, angle), rel=1e-6)
    assert a[1, 0] < 0.0  # near the wall and moving out: tilt back


def test_wraps_a_stable_baselines3_model():
    sb3 = pytest.importorskip("stable_baselines3")
    env = gym.make("BallBeam-v0", reference="constant", level=0.19, duration=6.0)
    model = sb3.PPO("MlpPolicy", env, n_steps=64, batch_size=32, seed=0, device="cpu")
    ep = run_episode(SafetyFilter(model, CTX), env, seed=0)
    assert not ep.terminated and max_z_after(ep) < 0.19


# ---------------------------------------------------------------------------- bad input
def test_unknown_option_is_named():
    with pytest.raises(ConfigError) as exc:
        SafetyFilter(ConstantPolicy(0.0), CTX, zmax=0.1)
    assert "zmax" in str(exc.value) and "z_max" in str(exc.value)


@pytest.mark.parametrize(
    "opt, value, words",
    [
        ("z_max", 0.3, ["safety.z_max", "(0.0, 0.25]"]),
        ("rates", [1, 2, 3], ["safety.rates", "4 entries"]),
        ("rates", [1, 2, 3, -4], ["safety.rates[3]"]),
        ("theta_max", 2.0, ["safety.theta_max"]),
        ("friction_credit", 1.5, ["safety.friction_credit", "1.0"]),
    ],
)
def test_out_of_range_option_names_field_and_range(opt, value, words):
    with pytest.raises(ConfigError) as exc:
        agents.make("lqr", safety={opt: value})
    for w in words:
        assert w in str(exc.value)


def test_wrong_observation_shape():
    f = SafetyFilter(ConstantPolicy(0.0), CTX)
    with pytest.raises(ValueError, match="shape"):
        f.predict(np.zeros(SPEC.size + 1))


def test_measurement_observation_is_refused():
    ctx = AgentContext(obs=ObservationSpec("measurement"))
    with pytest.raises(ConfigError, match="estimate"):
        SafetyFilter(ConstantPolicy(0.0), ctx)


def test_non_finite_estimate_filters_against_the_prediction():
    f = SafetyFilter(ConstantPolicy(10.0), CTX)
    x = np.array([0.17, 0.1, 0.2, 0.0])
    f.predict(obs_at(x))
    bad = obs_at([np.nan, 0.1, 0.2, 0.0])
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        a, _ = f.predict(bad)
    assert np.isfinite(a).all()
    assert any("non-finite state estimate" in str(w.message) for w in rec)
    assert float(a[0]) < 0.0  # still braking against the wall, from the model's prediction


class FixedAction:
    """A foreign policy returning one fixed object as its action, whatever the observation."""

    def __init__(self, action):
        self.action = action

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return self.action, state


BAD_ACTIONS = [
    (np.array([np.nan], dtype=np.float32), "non-finite"),
    (np.array([np.inf]), "non-finite"),
    (-np.inf, "non-finite"),
    (None, "None"),
    ("3", "non-numeric"),
    (np.array([True]), "non-numeric"),
    (np.array([1.0, 2.0, 3.0]), "shape (3,)"),
    (np.zeros((1, 2)), "shape (1, 2)"),
    ([[1.0], [2.0]], "shape (2, 1)"),
]


@pytest.mark.parametrize("action, why", BAD_ACTIONS)
def test_bad_nominal_action_raises_the_documented_error(action, why):
    f = SafetyFilter(FixedAction(action), CTX)
    messages = []
    for step in range(2):  # the message does not depend on the step
        with pytest.raises(ActionError) as exc:
            f.predict(obs_at([0.01 * step, 0.0, 0.0, 0.0]))
        assert isinstance(exc.value, ValueError)
        messages.append(str(exc.value))
    assert why in messages[0] and "shape (1,)" in messages[0] and "finite voltage" in messages[0]
    assert messages[0] == messages[1]


@pytest.mark.parametrize(
    "action, why",
    [
        (np.array([[0.0], [np.nan]]), "non-finite"),
        (None, "None"),
        (np.array([["a"], ["b"]]), "non-numeric"),
        (np.zeros(1), "shape (1,)"),
        (np.zeros(3), "shape (3,)"),
        (np.zeros((2, 2)), "shape (2, 2)"),
    ],
)
def test_bad_nominal_action_in_a_batch_raises_the_documented_error(action, why):
    f = SafetyFilter(FixedAction(action), CTX)
    with pytest.raises(ActionError, match="shape \\(2, 1\\)") as exc:
        f.predict(np.stack([obs_at([0.0, 0.0, 0.0, 0.0])] * 2))
    assert why in str(exc.value)


def test_bad_action_filter_off_is_the_same_error():
    """Without the filter an evaluation calls the same check and gets the same error."""
    for action, why in BAD_ACTIONS:
        with pytest.raises(ActionError) as exc:
            check_action(action, None, "agent")
        assert why in str(exc.value)
    assert check_action(np.array([2.5], dtype=np.float32), None).tolist() == [2.5]
    assert check_action(np.array([[1.0], [2.0]]), 2).tolist() == [1.0, 2.0]


def test_nominal_ignored_when_the_estimate_is_not_finite():
    # No voltage comes from the NaN nominal: the filter filters 0 V against its prediction.
    f = SafetyFilter(ConstantPolicy(np.nan), CTX)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        a, _ = f.predict(obs_at([np.nan, 0.0, 0.0, 0.0]))
    assert float(a[0]) == 0.0
    assert any("non-finite state estimate" in str(w.message) for w in rec)


def test_not_a_policy():
    with pytest.raises(TypeError, match="predict"):
        SafetyFilter(object(), CTX)
