"""The safety filter under estimation error: the EKF's error bound holds, the margins cover it,
the filter stays safe from moving starts, and starts outside the viable set are named."""

from __future__ import annotations

import dataclasses
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import ballbeam_env  # noqa: F401
from agents import cbf
from agents.base import AgentContext
from agents.rollout import run_episode
from agents.safety import SafetyConfig, SafetyFilter
from ballbeam_env import dynamics
from ballbeam_env.params import HardwareParams
from ballbeam_env.viability import start_viability

ISSUE_START = [0.1, 0.05, 0.2, 0.0]  # reached 0.2001 m with the estimate taken as the state


class Volts:
    """A foreign policy: a voltage from a function of the observation."""

    def __init__(self, fn):
        self.fn = fn

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.array([self.fn(np.asarray(observation))], dtype=np.float32), state


def run(policy, x0, duration=4.0, observation="estimate", **options):
    env = gym.make(
        "BallBeam-v0", reference="constant", level=0.0, x0=x0, duration=duration, observation=observation
    )
    ctx = AgentContext.from_env_config(env.unwrapped.config)
    f = SafetyFilter(policy, ctx, **options)
    obs, info = env.reset(seed=0)
    f.reset()
    rows, done = [], False
    while not done:
        a, _ = f.predict(obs)  # (the bound is now that of this observation's estimate)
        b = f._bound
        bound = None if b is None else (b.c[0].copy(), b.S[0].copy())
        rows.append((info["time"], info["state"], info["estimate"], bound))
        obs, _, term, trunc, info = env.step(a)
        done = term or trunc
    return rows, f, env


@pytest.mark.parametrize("u", [lambda o: 10.0, lambda o: 10.0 if o[0] >= 0 else -10.0])
def test_issue_start_stays_inside_with_the_estimate(u):
    rows, f, _ = run(Volts(u), ISSUE_START)
    z = max(abs(s[0]) for t, s, _, _ in rows if t > 1.0)
    assert z < 0.19
    assert z <= 0.1805  # the 0.18 m wall, up to sampling
    assert f.stats["infeasible"] == 0  # the certificate held at every step


def test_without_the_bound_the_issue_start_passes_0_19():
    """The test can fail: trusting the estimate as the state lets the ball reach 0.2 m."""
    rows, _, _ = run(Volts(lambda o: 10.0), ISSUE_START, estimate_bound=False)
    assert max(abs(s[0]) for t, s, _, _ in rows if t > 1.0) >= 0.19


@pytest.mark.parametrize("seed", [0, 1])
def test_the_error_bound_contains_the_true_error(seed):
    rng = np.random.default_rng(seed)
    levels = rng.choice([-10.0, 10.0, 3.0, -5.0], 40)
    x0 = [0.05 * (seed - 0.5), 0.08 * (1 - 2 * seed), 0.1, 1.0]
    rows, _, env = run(Volts(lambda o: levels[int(o[-1] / 0.1) % 40]), x0, duration=3.0)
    k = cbf.Constants.build(env.unwrapped.config.plant_params, SafetyConfig(), 10.0)
    worst = 0.0
    for _, state, est, (c, S) in rows:
        e = state - est - c
        g = cbf.row_margins(k, (est + c)[None], S[None])  # (the margins are finite)
        assert np.isfinite(g).all()
        dirs = list(np.eye(4)) + [np.array([3600.0, 2850.0, 100.0, 6.7]), rng.standard_normal(4)]
        for d in dirs:
            support = math.sqrt(max(d @ S @ d, 0.0))
            worst = max(worst, abs(d @ e) / support if support > 0 else 0.0)
            assert abs(d @ e) <= support * (1.0 + 1e-9) + 1e-12
    assert worst > 0.05  # the bound is not vacuous far above the error


def test_the_measurement_cut_finds_the_speeds_within_a_few_samples():
    """From the issue's start (0.05 m/s the first estimate cannot see) the cut by the exact
    measurements bounds the speeds to micrometres per second within 0.1 s; the EKF's own
    recursion alone still allows about 0.09 m/s then."""
    rows, f, _ = run(Volts(lambda o: 10.0), ISSUE_START, duration=0.2)
    sig = np.sqrt(np.maximum(np.diag(rows[10][3][1]), 0.0))  # at t = 0.1 s
    assert sig[1] < 1e-4 and sig[3] < 1e-3, sig
    assert f.stats["bound_inconsistent"] == 0
    f._bound.measured = False
    rows, _ = run_with(f, ISSUE_START, duration=0.2)
    sig = np.sqrt(np.maximum(np.diag(rows[10][3][1]), 0.0))
    assert sig[1] > 0.05, sig


def run_with(f, x0, duration):
    """Run the filter ``f`` (already built for the default ideal env) from ``x0``."""
    env = gym.make("BallBeam-v0", reference="constant", level=0.0, x0=x0, duration=duration)
    obs, info = env.reset(seed=0)
    f.reset()
    rows, done = [], False
    while not done:
        a, _ = f.predict(obs)
        b = f._bound
        rows.append((info["time"], info["state"], info["estimate"], (b.c[0].copy(), b.S[0].copy())))
        obs, _, term, trunc, info = env.step(a)
        done = term or trunc
    return rows, f


def test_the_cut_is_off_for_unbounded_noise_and_on_with_a_noise_bound():
    env = gym.make("BallBeam-v0", hardware={"z_std": 0.003})
    ctx = AgentContext.from_env_config(env.unwrapped.config)
    assert not SafetyFilter(Volts(lambda o: 0.0), ctx)._bound.measured
    assert SafetyFilter(Volts(lambda o: 0.0), ctx, noise=(0.012, 0.0))._bound.measured
    assert SafetyFilter(Volts(lambda o: 0.0), AgentContext())._bound.measured  # exact by default


def test_a_measurement_that_contradicts_the_bound_is_counted():
    """The filter is told the measurements are exact while the sensor is noisy: the
    measurements soon fall outside the bound, and the filter says so."""
    env = gym.make("BallBeam-v0", reference="constant", level=0.0, duration=1.0, hardware={"z_std": 0.003})
    ctx = dataclasses.replace(AgentContext.from_env_config(env.unwrapped.config), hardware=HardwareParams())
    f = SafetyFilter(Volts(lambda o: 0.0), ctx)
    run_episode(f, env, seed=0)
    assert f.stats["bound_inconsistent"] > 0


class BatchVolts:
    """A voltage per observation row, from the row's time and index."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        obs = np.asarray(observation)
        rows = obs.reshape(-1, obs.shape[-1])
        u = [8.0 * math.sin(7.0 * r[-1] + 1.3 * r[0] * 100.0) for r in rows]
        if obs.ndim == 1:
            return np.array(u, dtype=np.float32), state
        return np.array(u, dtype=np.float32).reshape(-1, 1), state


def test_one_env_on_floats_and_a_batch_on_arrays_give_the_same_bound():
    starts = [ISSUE_START, [0.0, 0.0, math.radians(-55.0), 0.0], [-0.05, -0.08, 0.1, 1.0]]
    envs = [gym.make("BallBeam-v0", reference="sine", x0=x0, duration=1.0) for x0 in starts]
    ctx = AgentContext.from_env_config(envs[0].unwrapped.config)
    singles = [SafetyFilter(BatchVolts(), ctx) for _ in starts]
    batch = SafetyFilter(BatchVolts(), ctx)
    obs = [env.reset(seed=0)[0] for env in envs]
    for k in range(80):
        a_batch, _ = batch.predict(np.stack(obs), episode_start=np.full(3, k == 0))
        for i, (env, f) in enumerate(zip(envs, singles, strict=True)):
            a, _ = f.predict(obs[i], episode_start=np.array([k == 0]))
            np.testing.assert_allclose(a[0], a_batch[i, 0], rtol=1e-6)
            np.testing.assert_allclose(f._bound.c[0], batch._bound.c[i], rtol=1e-9, atol=1e-15)
            np.testing.assert_allclose(f._bound.S[0], batch._bound.S[i], rtol=1e-9, atol=1e-18)
            obs[i] = env.step(a)[0]
    assert batch.stats["steps"] == sum(f.stats["steps"] for f in singles)


def test_on_a_friction_plant_one_env_and_a_batch_charge_friction_alike():
    """The friction margin's side follows each env's speed and error set: a batch on arrays gives
    the single envs' voltages on the fitted friction plant (noise, encoder, offset), where the
    charge switches with the sign of the speed."""
    kw = dict(
        reference="constant", level=0.19, duration=3.0, plant="friction",
        plant_params={"mu_s": 0.0708, "mu_r": 0.0755, "theta_offset": -0.0397},
        hardware={"z_std": 0.00267, "encoder_counts": 4096},
    )  # fmt: skip
    starts = [[0.05, 0.0, math.radians(-55.0), 0.0], [0.15, -0.05, 0.1, 0.0], [-0.1, 0.04, -0.1, 0.5]]
    envs = [gym.make("BallBeam-v0", x0=x0, **kw) for x0 in starts]
    ctx = AgentContext.from_env_config(envs[0].unwrapped.config)
    singles = [SafetyFilter(BatchVolts(), ctx) for _ in starts]
    batch = SafetyFilter(BatchVolts(), ctx)
    obs = [env.reset(seed=i)[0] for i, env in enumerate(envs)]
    signs = set()
    for k in range(150):
        a_batch, _ = batch.predict(np.stack(obs), episode_start=np.full(3, k == 0))
        for i, (env, f) in enumerate(zip(envs, singles, strict=True)):
            a, _ = f.predict(obs[i], episode_start=np.array([k == 0]))
            np.testing.assert_allclose(a[0], a_batch[i, 0], rtol=1e-6, atol=1e-6)
            signs.add(bool(obs[i][1] + f._bound.centre()[1] < 0.0))
            obs[i] = env.step(a)[0]
    assert signs == {True, False}  # both sides of the charge were met
    assert batch.stats["interventions"] == sum(f.stats["interventions"] for f in singles) > 0


def test_a_batch_row_without_an_estimate_restarts_its_bound_and_rest_as_one_env_does():
    """A non-finite estimate in one row of a batch: the row is filtered without margins against the
    prediction, and its bound (and rest estimate) start again at its next finite estimate, as for
    one env; the batch gives the single envs' voltages and rest steps exactly. (The batch used to
    start the row's bound from a zero estimate at the non-finite step and carry it on: up to 2.3 V
    apart at that step and a few mV for seconds after, and one rest step more.)"""
    level = 0.0397  # the servo angle at which the ball feels a level beam (the offset's opposite)
    kw = dict(
        reference="constant", level=0.19, duration=8.0, plant="friction",
        plant_params={"mu_s": 0.0708, "mu_r": 0.0755, "theta_offset": -level},
        hardware={"z_std": 0.00267, "encoder_counts": 4096},
    )  # fmt: skip
    starts = [[0.17, 0.0, level, 0.0], [-0.17, 0.0, level + 0.02, 0.0], [0.1, 0.0, level, 0.0]]
    envs = [gym.make("BallBeam-v0", x0=x0, **kw) for x0 in starts]
    ctx = AgentContext.from_env_config(envs[0].unwrapped.config)

    class Level:
        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            o = np.asarray(observation, dtype=float)
            rows = np.nan_to_num(o.reshape(-1, o.shape[-1]))
            u = 3.0 * (level - rows[:, 2]) - 0.1 * rows[:, 3]
            return (u if o.ndim == 1 else u.reshape(-1, 1)).astype(np.float32), state

    seqs = []  # the observations of each env under the policy alone (the filter sees the same ones)
    for i, env in enumerate(envs):
        o = env.reset(seed=i)[0]
        seq = [o]
        for _ in range(500):
            o = env.step(Level().predict(o)[0])[0]
            seq.append(o)
        seqs.append(seq)
    obs = np.stack([np.array(s) for s in seqs], axis=1)
    obs[300, 1, 0:4] = np.nan  # a row without an estimate, during the rest
    obs[301:303, 0, 0:4] = np.nan
    opts = dict(rest_estimate=True, start_speed=0.02, start_rate=0.2)
    batch = SafetyFilter(Level(), ctx, **opts)
    singles = [SafetyFilter(Level(), ctx, **opts) for _ in starts]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # (the non-finite estimates' warnings)
        for k in range(obs.shape[0]):
            a_batch, _ = batch.predict(obs[k], episode_start=np.full(3, k == 0))
            for i, f in enumerate(singles):
                a, _ = f.predict(obs[k, i], episode_start=np.array([k == 0]))
                assert a[0] == a_batch[i, 0], (k, i)
    assert batch.stats["at_rest"] == sum(f.stats["at_rest"] for f in singles)
    assert all(f.stats["at_rest"] > 50 for f in singles)


def test_the_bound_replicates_the_ekf_covariance():
    env = gym.make("BallBeam-v0", reference="sine", x0=ISSUE_START, duration=1.0)
    ctx = AgentContext.from_env_config(env.unwrapped.config)
    f = SafetyFilter(Volts(lambda o: 2.0 * math.sin(o[-1] * 7.0)), ctx)
    obs, _ = env.reset(seed=0)
    f.reset()
    for _ in range(60):
        a, _ = f.predict(obs)
        obs, *_ = env.step(a)
    f.predict(obs)  # the bound advances to this estimate
    from ballbeam_env.observer import join_covariance

    P = join_covariance([c[0] for c in f._bound.P])
    np.testing.assert_allclose(P, env.unwrapped.ekf.P, rtol=1e-12, atol=1e-15)


def test_margins_cover_every_state_of_the_ellipsoid():
    rng = np.random.default_rng(3)
    k = cbf.Constants.build(AgentContext().plant, SafetyConfig(), 10.0)
    for _ in range(200):
        x = rng.uniform([-0.18, -0.3, -0.9, -8.0], [0.18, 0.3, 0.9, 8.0])
        A = rng.standard_normal((4, 4)) * np.array([1e-3, 0.05, 5e-3, 0.5])[:, None]
        S = A @ A.T
        m = cbf.row_margins(k, x[None], S[None])[0]
        t0 = cbf.barrier_terms(k, *x, cbf.SCALAR)
        L = np.linalg.cholesky(S + 1e-18 * np.eye(4))
        for _ in range(20):
            d = rng.standard_normal(4)
            d = L @ (d / np.linalg.norm(d) * rng.uniform(0.5, 1.0) ** 0.25)
            t1 = cbf.barrier_terms(k, *(x + d), cbf.SCALAR)
            for j, (ia, ib) in enumerate(((4, 5), (10, 11), (12, 13), (14, 15), (16, 17), (18, 19))):
                for u in (-10.0, 0.0, 10.0):
                    assert t1[ia] * u + t1[ib] >= t0[ia] * u + t0[ib] - m[j] - 1e-9 * (1 + abs(t0[ib]))


def test_state_observation_needs_no_margin():
    """With the true state as observation there is no estimation error: the filter is the exact one."""
    env = gym.make("BallBeam-v0", observation="state")
    ctx = AgentContext.from_env_config(env.unwrapped.config)
    f = SafetyFilter(Volts(lambda o: 10.0), ctx)
    g = SafetyFilter(Volts(lambda o: 10.0), ctx, estimate_bound=False)
    assert f._bound is None
    obs = np.zeros(ctx.obs.size)
    obs[0:4] = [0.15, 0.1, 0.1, 0.0]
    assert f.predict(obs)[0] == g.predict(obs)[0]


def test_documented_start_set():
    k = cbf.Constants.build(AgentContext().plant, SafetyConfig(), 10.0)
    assert cbf.start_set_margin(k, ISSUE_START, 0.1, 2.0) > 0.0
    assert cbf.start_set_margin(k, [0.0, 0.0, math.radians(-55.0), 0.0], 0.1, 2.0) > 0.0
    assert cbf.start_set_margin(k, [0.1, 0.2, 0.0, 0.0], 0.1, 2.0) < 0.0  # too fast
    assert cbf.start_set_margin(k, [0.179, 0.05, 0.0, 0.0], 0.1, 2.0) < 0.0  # psi_1 < 0


# ---------------------------------------------------------------------------- viability
@pytest.mark.parametrize("x0", [[0.15, 0.3, 0.0, 0.0], [-0.1, -0.6, 0.0, 0.0], [0.18, 0.5, 0.3, 0.0]])
def test_unviable_start_is_named_and_no_input_saves_it(x0):
    env = gym.make("BallBeam-v0", reference="constant", level=0.0, x0=x0, duration=4.0)
    _, info = env.reset(seed=0)
    assert info["viability"] == "unviable"
    p, dt = env.unwrapped.config.plant_params, 0.01
    for u_of in (
        lambda x: -10.0,
        lambda x: 10.0,
        lambda x: 0.0,
        lambda x: -10.0 * np.sign(x[0] + 0.3 * x[1]),
    ):
        x, worst = np.array(x0, dtype=float), 0.0
        for k in range(1, 400):
            x = dynamics.step(x, u_of(x), dt, p)
            if abs(x[2]) > math.pi / 2 - 0.01 or abs(x[0]) > 0.25:
                worst = 1.0
                break
            if k * dt > 1.0:
                worst = max(worst, abs(x[0]))
        assert worst >= 0.19


@pytest.mark.parametrize("x0", [ISSUE_START, [0.0, 0.0, math.radians(-55.0), 0.0], [-0.19, 0.0, 0.0, 0.0]])
def test_viable_starts_are_named(x0):
    _, info = gym.make("BallBeam-v0", x0=x0).reset(seed=0)
    assert info["viability"] == "viable"
    assert start_viability(x0) == "viable"


def test_viability_rejects_bad_input():
    with pytest.raises(ValueError, match="x0"):
        start_viability([0.0, math.nan, 0.0, 0.0])


def _stuck_ball_velocities(model: str | None) -> np.ndarray:
    """The filter's corrected ball-velocity estimate ``dz_hat + c_dz`` over 8 s for a ball held at
    rest by static friction on a beam tilted 3 deg towards the upper wall (friction plant, 2 mm of
    ball-sensor noise, 0 V); ``model`` overrides the bound's flow model (None: the filter's own)."""
    env = gym.make(
        "BallBeam-v0", reference="constant", level=0.0, x0=[0.1, 0.0, math.radians(3.0), 0.0],
        duration=8.0, plant="friction", plant_params={"mu_s": 0.15, "mu_r": 0.1},
        hardware={"z_std": 0.002},
    )  # fmt: skip
    ctx = AgentContext.from_env_config(env.unwrapped.config)
    f = SafetyFilter(Volts(lambda o: 0.0), ctx)
    if model is not None:
        f._bound.model = model
    obs, info = env.reset(seed=0)
    f.reset()
    out, done = [], False
    while not done:
        a, _ = f.predict(obs)
        out.append((obs[1] + f._bound.centre()[1], info["state"][1]))
        obs, _, term, trunc, info = env.step(a)
        done = term or trunc
    return np.array(out)


def test_friction_in_the_centre_removes_the_ekf_friction_bias():
    """On a friction plant the bound carries its centre with the friction model (the context's
    plant model), so most of the bias the friction the EKF's eq. (2) lacks puts on the velocity
    estimate of a ball stuck by static friction is removed (measured: 0.016 against 0.056 m/s;
    what is left comes from the noisy centre taking the stuck ball for a rolling one)."""
    own, ideal = _stuck_ball_velocities(None), _stuck_ball_velocities("ideal")
    assert np.all(own[:, 1] == 0.0)  # the ball never moves
    late = slice(len(own) // 2, None)  # the last 4 s, after the EKF's transient
    bias_ideal = abs(ideal[late, 0].mean())
    bias_own = abs(own[late, 0].mean())
    assert bias_ideal > 5e-3  # m/s: the EKF sees a ball accelerating at a sin(3 deg)
    assert bias_own < 0.5 * bias_ideal


def test_the_bound_takes_the_run_s_off_beam_limit_from_the_context():
    """The remainder's centripetal arm is L/2 + z_stop: a scenario that lets the ball run further
    (``limits: {z_stop: ...}``) gets a wider remainder, never the default's."""
    env = gym.make("BallBeam-v0", reference="sine", limits={"z_stop": 0.3})
    ctx = AgentContext.from_env_config(env.unwrapped.config)
    assert ctx.z_stop == 0.3
    f = SafetyFilter(Volts(lambda o: 0.0), ctx)
    assert f._bound.z_stop == 0.3
    plain = AgentContext.from_env_config(gym.make("BallBeam-v0").unwrapped.config)
    default = SafetyFilter(Volts(lambda o: 0.0), plain)
    assert default._bound.z_stop == 0.25
    x = [0.1, 0.2, 0.3, 5.0]
    S = [[1e-6 if i == j else 0.0 for j in range(4)] for i in range(4)]
    wide = f._bound._remainder(x, S, dynamics.ops_for(0.0))
    narrow = default._bound._remainder(x, S, dynamics.ops_for(0.0))
    assert wide[0] > narrow[0] and wide[1] > narrow[1]
