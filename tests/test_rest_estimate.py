"""The safety filter's rest estimate (agents.rest_estimate): the measurement it averages, when it
takes a ball for at rest and when not, floats and arrays alike, and the filter with it."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from adversaries import STARTS_AT_REST, fitted_plant, run

import agents
import ballbeam_env  # noqa: F401 - registers BallBeam-v0
from agents.base import AgentContext
from agents.rest_estimate import ENTRY_TIME, RestEstimate
from agents.safety import SafetyFilter
from ballbeam_env.params import HardwareParams
from ballbeam_eval.scenarios import resolve_scenarios

MU_S, OFFSET, SIGMA, DT = 0.0708, -0.0397, 0.00267, 0.01  # the fitted plant's
HW = HardwareParams(z_std=SIGMA)  # the fitted sensor far from the servo end
LEVEL = -OFFSET  # the servo angle at which the ball feels a level beam


def _rest(n: int = 1) -> RestEstimate:
    r = RestEstimate(MU_S, OFFSET, HW, DT)
    r.resize(n)
    return r


def _feed(r: RestEstimate, ys, th=LEVEL, w=0.0, dz=0.0, z_hat=None):
    """Steps of one env with the measurements ``ys``; returns the outputs ``(z, dz, at_rest)``."""
    out = []
    for k, y in enumerate(ys):
        out.append(r.step(y if z_hat is None else z_hat, dz, th, w, y, k == 0))
    return out


def _feed_on(r: RestEstimate, ys):
    """:func:`_feed` without an episode start."""
    return [r.step(y, 0.0, LEVEL, 0.0, y, False) for y in ys]


def test_the_filter_recovers_the_ball_measurement_from_the_ekf_update():
    env = gym.make("BallBeam-v0", **resolve_scenarios(["safety_hw"])[0].env)
    ctx = AgentContext.from_env_config(env.unwrapped.config)
    f = SafetyFilter(agents.make("preview_vc_hw", context=ctx, safety=False), ctx, rest_estimate=True)
    obs, info = env.reset(seed=3)
    f.reset()
    for _ in range(300):
        a, _ = f.predict(obs)
        assert f._bound.measurement_z() == pytest.approx(float(info["measurement"][0]), abs=1e-9)
        obs, _, _, _, info = env.step(a)


def test_a_ball_at_rest_gets_the_mean_of_its_measurements_and_zero_speed():
    rng = np.random.default_rng(0)
    ys = 0.175 + SIGMA * rng.standard_normal(600)
    out = _feed(_rest(), ys)
    entry = round(ENTRY_TIME / DT)
    assert not any(o[2] for o in out[: entry - 1]) and all(o[2] for o in out[entry:])
    assert all(o[1] == 0.0 for o in out[entry:])
    z_end = out[-1][0]
    assert abs(z_end - 0.175) < 4 * SIGMA / math.sqrt(600 - entry)  # the mean, not one sample
    est = np.array([o[0] for o in out[entry + 100 :]])
    assert np.std(est) < 0.1 * SIGMA  # quiet: the samples' noise is averaged away


def test_a_ball_that_starts_to_roll_is_seen_within_a_second():
    rng = np.random.default_rng(1)
    n_rest, speed = 300, 0.005  # at rest for 3 s, then rolling at 5 mm/s towards the wall
    t = np.arange(400) * DT
    ys = (
        0.175
        + np.where(np.arange(400) < n_rest, 0.0, speed * (t - t[n_rest]))
        + SIGMA * rng.standard_normal(400)
    )
    out = _feed(_rest(), ys)
    assert out[n_rest - 1][2]
    left = next(k for k in range(n_rest, 400) if not out[k][2])
    assert (left - n_rest) * DT < 1.0  # seen after it has moved less than 5 mm
    assert not any(o[2] for o in out[left : left + round(ENTRY_TIME / DT) - 1])  # and a new hold begins


@pytest.mark.parametrize(
    "kw",
    [
        {"th": LEVEL + 0.05},  # the beam outside a quarter of the static-friction cone (tan 0.05 > 0.018)
        {"w": 0.2},  # the servo moving
        {"dz": 0.05},  # a ball that entered the cone at 5 cm/s
    ],
)
def test_no_rest_outside_the_cone_with_the_servo_moving_or_a_fast_ball(kw):
    rng = np.random.default_rng(2)
    ys = 0.1 + SIGMA * rng.standard_normal(200)
    z_hat = None if "dz" not in kw else 0.1
    assert not any(o[2] for o in _feed(_rest(), ys, z_hat=z_hat, **kw))


def test_the_entry_speed_is_the_one_when_the_hold_began():
    # A ball that entered the cone at 5 cm/s and whose estimate then reads zero is not taken at rest
    # while that hold lasts (it may still be rolling: nothing said it stopped); once the servo
    # moves and a new hold begins at a low speed, it is, after the entry time.
    rng = np.random.default_rng(5)
    r = _rest()
    out = [r.step(0.1, 0.05 if k == 1 else 0.0, LEVEL, 0.0, 0.1 + SIGMA * rng.standard_normal(), k == 0)
           for k in range(200)]  # fmt: skip
    assert not any(o[2] for o in out)
    r.step(0.1, 0.0, LEVEL, 0.2, 0.1, False)  # the servo moves: the hold ends
    out = _feed_on(r, 0.1 + SIGMA * rng.standard_normal(100))
    assert out[-1][2] and not out[round(ENTRY_TIME / DT) - 2][2]


def test_leaving_the_cone_ends_the_rest_at_once_and_a_start_forgets_it():
    rng = np.random.default_rng(3)
    r = _rest()
    out = _feed(r, 0.12 + SIGMA * rng.standard_normal(100))
    assert out[-1][2]
    z, dz, rest = r.step(0.13, 0.01, LEVEL + 0.1, 0.0, 0.12, False)
    assert not rest and (z, dz) == (0.13, 0.01)
    _feed(r, 0.12 + SIGMA * rng.standard_normal(100))
    assert r.step(0.12, 0.0, LEVEL, 0.0, 0.12, True)[2] is False  # an episode start


def test_it_is_off_without_static_friction_or_sensor_noise():
    for mu_s, sigma in ((0.0, SIGMA), (MU_S, 0.0)):
        r = RestEstimate(mu_s, OFFSET, HardwareParams(z_std=sigma), DT)
        r.resize(1)
        assert not r.active
        assert not any(o[2] for o in _feed(r, np.full(200, 0.1)))


def test_one_env_on_floats_and_a_batch_on_arrays_give_the_same_numbers():
    rng = np.random.default_rng(4)
    n, steps = 4, 400
    singles = [_rest() for _ in range(n)]
    batch = _rest(n)
    th = LEVEL + np.array([0.0, 0.01, 0.06, 0.0])  # inside, inside, outside the cone, inside
    dz0 = np.array([0.0, 0.01, 0.0, 0.04])
    seen = set()
    for k in range(steps):
        y = (
            0.15
            + SIGMA * rng.standard_normal(n)
            + np.where(np.arange(n) == 0, 0.004 * max(0, k - 250) * DT, 0.0)
        )
        w = np.where(rng.random(n) < 0.01, 0.3, 0.0)  # the servo moves now and then
        dz = np.where(k < 5, dz0, 0.0)
        zb, dzb, rb = batch.step(y + 0.001, dz, th, w, y, np.full(n, k == 0))
        for i, r in enumerate(singles):
            zs, dzs, rs = r.step(
                float(y[i] + 0.001), float(dz[i]), float(th[i]), float(w[i]), float(y[i]), k == 0
            )
            assert (zs, dzs, rs) == (zb[i], dzb[i], bool(rb[i]))
            seen.add(rs)
    assert seen == {True, False}


def test_the_filter_with_it_one_env_and_a_batch_agree():
    """On the fitted friction plant, balls at rest and a policy that holds the beam level: the single
    envs and a batch give the same voltages and rest steps, and every ball is taken at rest."""
    kw = dict(reference="constant", level=0.19, duration=6.0, **fitted_plant())
    starts = [[0.15, 0.0, LEVEL, 0.0], [-0.12, 0.0, LEVEL + 0.01, 0.0], [0.1, 0.0, LEVEL, 0.0]]
    envs = [gym.make("BallBeam-v0", x0=x0, **kw) for x0 in starts]
    ctx = AgentContext.from_env_config(envs[0].unwrapped.config)

    class Hold:
        """Holds the servo where it started (inside the cone), then tilts it out of it after 3 s."""

        def predict(self, observation, state=None, episode_start=None, deterministic=True):
            obs = np.asarray(observation, dtype=float).reshape(-1, np.shape(observation)[-1])
            u = 3.0 * (LEVEL - obs[:, 2]) - 0.1 * obs[:, 3] + np.where(obs[:, -1] > 3.0, 1.5, 0.0)
            return (u if np.ndim(observation) == 1 else u.reshape(-1, 1)).astype(np.float32), state

    singles = [
        SafetyFilter(Hold(), ctx, rest_estimate=True, start_speed=0.02, start_rate=0.2) for _ in starts
    ]
    batch = SafetyFilter(Hold(), ctx, rest_estimate=True, start_speed=0.02, start_rate=0.2)
    obs = [env.reset(seed=i)[0] for i, env in enumerate(envs)]
    for k in range(600):
        a_batch, _ = batch.predict(np.stack(obs), episode_start=np.full(3, k == 0))
        for i, (env, f) in enumerate(zip(envs, singles, strict=True)):
            a, _ = f.predict(obs[i], episode_start=np.array([k == 0]))
            np.testing.assert_allclose(a[0], a_batch[i, 0], rtol=1e-6, atol=1e-6)
            obs[i], _, _, _, info = env.step(a)
            assert abs(info["state"][0]) < 0.19
    assert batch.stats["at_rest"] == sum(f.stats["at_rest"] for f in singles)
    assert all(f.stats["at_rest"] > 100 for f in singles)
    assert batch.stats["interventions"] == sum(f.stats["interventions"] for f in singles)


@pytest.mark.parametrize("adversary", ["push +10 V", "chase the ends", "switch at the worst moment"])
def test_adversaries_from_rest_near_the_wall_stay_below_0_19_with_it(adversary):
    out = run(adversary, "fitted", STARTS_AT_REST[4], seed=0, duration=3.0, rest_estimate=True)
    assert not out.terminated and out.max_z_after_1s < 0.19
