"""BallBeam-v0: registration, check_env, determinism, the score as reward, options and bad input."""

import math
import warnings

import control
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.signal import cont2discrete

import ballbeam_env
from ballbeam_env import BallBeamEnv, ConfigError, ObservationSpec
from ballbeam_env.backends import Backend
from ballbeam_env.dynamics import linearize
from ballbeam_env.scoring import episode_cost

SPEC = ObservationSpec()


def lqr_gain(dt=0.01):
    """A stabilising state-feedback gain, designed on the documented model (not the env)."""
    A, B = linearize(ballbeam_env.PlantParams())
    Ad, Bd, *_ = cont2discrete((A, B, np.eye(4), np.zeros((4, 1))), dt)
    K, _, _ = control.dlqr(Ad, Bd, np.diag([1800.0, 1.0, 1.0, 0.01]), np.array([[5.0]]))
    return K[0]


K_LQR = lqr_gain()


def lqr_action(obs, spec=SPEC):
    """Tracking LQR written against the documented observation: estimate minus reference."""
    x = obs[spec.state].copy()
    x[0] -= obs[spec.ref][0]
    x[1] -= obs[spec.ref][1]
    return np.array([-K_LQR @ x], dtype=np.float32)


def run_episode(env, policy=lqr_action, seed=0):
    obs, info = env.reset(seed=seed)
    rewards, samples = [], [(info["time"], info["state"][0], info["reference"], info["state"][2])]
    voltages = []
    while True:
        obs, r, term, trunc, info = env.step(policy(obs))
        rewards.append(r)
        voltages.append(info["voltage"])
        samples.append((info["time"], info["state"][0], info["reference"], info["state"][2]))
        if term or trunc:
            return np.array(rewards), np.array(samples), np.array(voltages), term, trunc, info


def test_registered_under_both_ids():
    env = gym.make("BallBeam-v0")
    assert isinstance(env.unwrapped, BallBeamEnv)
    assert env.spec.max_episode_steps is None  # the env truncates itself at its horizon
    env2 = gym.make("ballbeam_env:BallBeam-v0")
    assert isinstance(env2.unwrapped, BallBeamEnv)
    assert env.observation_space.shape == (49,)
    assert env.action_space.low[0] == -10 and env.action_space.high[0] == 10


def test_check_env_gives_only_the_action_space_advice():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(gym.make("BallBeam-v0").unwrapped)
    messages = [str(w.message) for w in caught]
    others = [m for m in messages if "symmetric and normalized space" not in m]
    assert others == [], others


def test_full_sine_episode_rewards_sum_to_minus_the_score():
    env = gym.make("BallBeam-v0", reference="sine")
    rewards, samples, voltages, term, trunc, info = run_episode(env)
    assert not term and trunc and len(rewards) == 9000
    cost = info["episode_cost"]
    assert set(cost) >= {"tracking", "energy", "safety", "total"}
    assert math.isfinite(cost["total"]) and cost["safety"] == 0.0
    assert np.sum(rewards) == pytest.approx(-cost["total"], rel=1e-9)
    # The same score from the recorded samples k = 0..N, with u_k the input computed at t_k and
    # the documented convention u_N = u_{N-1}.
    t, z, zr, th = samples.T
    u = np.append(voltages, voltages[-1])
    ref = episode_cost(t, z, zr, th, u)
    for key in ("tracking", "energy", "safety", "total"):
        assert cost[key] == pytest.approx(ref[key], rel=1e-9)
    assert cost["total"] < 1.0  # a reasonable LQR tracks the sine well


def test_seeded_episodes_are_identical_bit_for_bit():
    kw = dict(
        hardware={"z_std": 0.002, "z_std_servo_end": 0.004, "encoder_counts": 4096},
        randomize={"K_rel": 0.1, "tau_rel": 0.2},
        duration=3.0,
    )

    def trace(seed):
        env = gym.make("BallBeam-v0", **kw)
        out = [env.reset(seed=seed)[0]]
        for _ in range(300):
            obs, r, term, trunc, _ = env.step(lqr_action(out[-1]))
            out.append(np.append(obs, r))
            if term or trunc:
                break
        return np.concatenate(out)

    a, b, c = trace(7), trace(7), trace(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_random_reference_is_drawn_at_reset_from_np_random():
    env = gym.make("BallBeam-v0")
    env.reset(seed=1)
    z1 = env.unwrapped.reference(np.arange(0, 90, 0.5))[0]
    env.reset()
    z2 = env.unwrapped.reference(np.arange(0, 90, 0.5))[0]
    env.reset(seed=1)
    z3 = env.unwrapped.reference(np.arange(0, 90, 0.5))[0]
    assert not np.array_equal(z1, z2)
    assert np.array_equal(z1, z3)


def test_early_stop_scores_infinity_with_a_finite_penalty():
    env = gym.make("BallBeam-v0", reference="sine")
    rewards, _, _, term, trunc, info = run_episode(env, policy=lambda obs: np.zeros(1))
    assert term and not trunc
    assert info["episode_cost"]["total"] == math.inf
    assert info["stop_reason"] == "ball off the beam"
    assert abs(info["state"][0]) > 0.25
    assert -110 < rewards[-1] <= -100  # the penalty (100) plus the step's cost share
    assert np.all(np.isfinite(rewards))


def test_safety_is_charged_once_after_one_second():
    # Hold the ball far out (unsafe) from the start: the 10 points arrive at the first sample after 1 s.
    env = gym.make("BallBeam-v0", reference="constant", level=0.2, x0=[0.2, 0, 0, 0], duration=2.0)
    obs, _ = env.reset(seed=0)
    rewards, times = [], []
    while True:
        obs, r, term, trunc, info = env.step(lqr_action(obs))
        rewards.append(r)
        times.append(info["time"])
        assert info["safe"] == (abs(info["state"][0]) < 0.19)
        if term or trunc:
            break
    big = [t for t, r in zip(times, rewards, strict=True) if r < -5]
    assert big == [pytest.approx(1.01)]
    assert info["episode_cost"]["safety"] == 10.0


def test_info_keys_and_voltage_saturation():
    env = gym.make("BallBeam-v0", reference="sine", duration=1.0)
    obs, info = env.reset(seed=0)
    keys = {"state", "time", "reference", "voltage", "estimate", "safe"}
    assert keys <= set(info)
    assert info["voltage"] == 0.0 and info["time"] == 0.0
    np.testing.assert_allclose(info["state"], ballbeam_env.DEFAULT_X0)
    obs, r, term, trunc, info = env.step(np.array([50.0]))
    assert keys <= set(info)
    assert info["voltage"] == 10.0 and info["time"] == pytest.approx(0.01)
    assert obs[SPEC.u_prev] == 10.0 and obs[SPEC.time] == pytest.approx(0.01)
    assert info["state"].shape == (4,) and info["estimate"].shape == (4,)
    np.testing.assert_array_equal(obs[:4], info["estimate"])
    _, _, _, _, info = env.step(np.array([-12.0]))
    assert info["voltage"] == -10.0


def test_observation_carries_reference_and_preview():
    env = gym.make("BallBeam-v0", reference="sine", preview_horizon=1.0, preview_points=10)
    spec = env.unwrapped.obs_spec
    assert spec.size == 19 and env.observation_space.shape == (19,)
    obs, _ = env.reset(seed=0)
    for _ in range(37):
        obs, *_ = env.step(lqr_action(obs, spec))
    t = obs[spec.time]
    ref = env.unwrapped.reference
    z, dz, ddz = ref(t)
    np.testing.assert_allclose(obs[spec.ref], [z, dz, ddz])
    np.testing.assert_allclose(obs[spec.preview], ref(t + np.arange(1, 11) * 0.1)[0])
    assert env.observation_space.contains(obs)
    assert len(spec.names()) == spec.size


def test_observation_modes():
    env = gym.make("BallBeam-v0", observation="state", reference="sine")
    obs, info = env.reset(seed=0)
    obs, _, _, _, info = env.step(np.array([1.0]))
    np.testing.assert_array_equal(obs[:4], info["state"])
    env = gym.make("BallBeam-v0", observation="measurement", reference="sine")
    assert env.observation_space.shape == (47,)
    obs, info = env.reset(seed=0)
    obs, _, _, _, info = env.step(np.array([1.0]))
    np.testing.assert_array_equal(obs[:2], info["state"][[0, 2]])


def test_x0_option_and_reset_option():
    env = gym.make("BallBeam-v0", x0=[-0.19, 0, 0, 0], reference="tester")
    _, info = env.reset(seed=0)
    np.testing.assert_array_equal(info["state"], [-0.19, 0, 0, 0])
    np.testing.assert_array_equal(info["estimate"], [-0.19, 0, 0, 0])
    _, info = env.reset(options={"x0": [0.05, 0, 0.1, 0]})
    np.testing.assert_array_equal(info["state"], [0.05, 0, 0.1, 0])


def test_duration_dt_and_weights_are_configurable():
    env = gym.make(
        "BallBeam-v0", reference="sine", duration=2.0, dt=0.02, weights={"tracking": 100.0, "energy": 0.0}
    )
    rewards, samples, voltages, term, trunc, info = run_episode(env, policy=lambda o: lqr_action(o))
    assert trunc and len(rewards) == 100
    assert info["episode_cost"]["energy"] == 0.0
    t, z, zr, th = samples.T
    assert info["episode_cost"]["tracking"] == pytest.approx(100 * np.sum((z - zr) ** 2) * 0.02 / 2.0)


def test_friction_plant_and_hardware_options():
    env = gym.make(
        "BallBeam-v0",
        plant="friction",
        reference="sine",
        hardware={"z_std": 0.001, "encoder_counts": 4096, "input_delay_steps": 1},
    )
    obs, info = env.reset(seed=0)
    q = 2 * math.pi / 4096
    assert info["measurement"][1] / q == pytest.approx(round(info["measurement"][1] / q), abs=1e-9)
    assert info["measurement"][0] != info["state"][0]
    obs, _, _, _, info = env.step(np.array([10.0]))
    assert info["state"][3] == 0.0  # the first command arrives one step late
    obs, _, _, _, info = env.step(np.array([10.0]))
    assert info["state"][3] > 0.0


def test_per_episode_randomisation():
    env = gym.make("BallBeam-v0", randomize={"K_rel": 0.2, "tau_rel": 0.2})
    ks = set()
    for s in range(5):
        env.reset(seed=s)
        p = env.unwrapped.backend.params
        assert 1.2 <= p.K <= 1.8 and 0.02 <= p.tau <= 0.03
        ks.add(p.K)
    assert len(ks) == 5


@pytest.mark.parametrize(
    "action, match",
    [
        (np.array([np.nan]), "finite voltage"),
        (np.array([np.inf]), "finite voltage"),
        (np.array([1.0, 2.0]), "shape"),
        (np.array([1.0, 2.0, 3.0]), r"shape \(1,\), got shape \(3,\)"),
        ([[0.5]], "shape"),
    ],
)
def test_bad_actions_raise_value_error(action, match):
    env = gym.make("BallBeam-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.unwrapped.step(action)


@pytest.mark.parametrize("action", ["abc", "1", ["2"], True, np.array([True]), None, [1.0, None], b"1", 1j])
def test_non_numeric_actions_are_not_voltages(action):
    env = gym.make("BallBeam-v0")
    env.reset(seed=0)
    with pytest.raises(TypeError, match="must be numbers"):
        env.unwrapped.step(action)
    # nothing was applied: the episode is still at its first sample
    assert env.unwrapped._k == 0


@pytest.mark.parametrize("action", [np.int64(3), 3, 3.0, np.float32(3.0), [3], np.array([3], dtype=np.int32)])
def test_numeric_actions_of_any_kind_are_the_same_voltage(action):
    ref = gym.make("BallBeam-v0").unwrapped
    ref.reset(seed=0)
    obs_ref = ref.step(np.array([3.0], dtype=np.float32))[0]
    env = gym.make("BallBeam-v0").unwrapped
    env.reset(seed=0)
    np.testing.assert_array_equal(env.step(action)[0], obs_ref)


def test_env_leniency_is_refused_with_config_errors():
    with pytest.raises(ConfigError, match="backend = 'junk'"):
        gym.make("BallBeam-v0", backend="junk")
    with pytest.raises(ConfigError, match="render_mode = 3"):
        gym.make("BallBeam-v0", render_mode=3)
    with pytest.raises(ConfigError, match="render_mode = 3"):
        gym.make_vec("BallBeam-v0", num_envs=2, render_mode=3)
    with pytest.raises(ConfigError, match="off the beam"):
        gym.make("BallBeam-v0", x0=[0.3, 0.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="servo is past its range"):
        gym.make("BallBeam-v0", x0=[0.0, 0.0, 2.0, 0.0])
    env = BallBeamEnv()
    with pytest.raises(ConfigError, match="reset options must be a mapping"):
        env.reset(options=[1, 2])
    with pytest.raises(ConfigError, match=r"options\['x0'\]: the ball is off the beam"):
        env.reset(options={"x0": [-0.26, 0.0, 0.0, 0.0]})
    # a callable reference outside the beam is refused when it is evaluated
    env = BallBeamEnv(reference=lambda t: (100.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="outside the beam"):
        env.reset(seed=0)
    # the rendering modes of Gymnasium still work
    assert gym.make("BallBeam-v0", render_mode="rgb_array_list").render_mode == "rgb_array_list"


def test_numpy_scalars_are_numbers_in_the_config():
    a = BallBeamEnv(
        duration=np.int64(5), dt=np.float64(0.01), substeps=np.int32(2), preview_points=np.int64(4)
    )
    b = BallBeamEnv(duration=5, dt=0.01, substeps=2, preview_points=4)
    assert a.config == b.config and a.n_steps == 500
    assert type(a.config.duration) is float and type(a.config.substeps) is int
    with pytest.raises(ConfigError, match="duration must be a number"):
        BallBeamEnv(duration=np.bool_(True))


def test_sizes_that_exhaust_memory_are_refused_or_bounded():
    # 1e9 steps: refused at configuration, naming the keys and the limit
    with pytest.raises(ConfigError, match=r"duration / dt .* 1e\+09 steps; allowed at most 1e\+08"):
        gym.make("BallBeam-v0", dt=1e-5, duration=1e4)
    # a long fixed reference is evaluated in windows, not for the whole episode
    env = BallBeamEnv(reference="sine", duration=1e6)
    env.reset(seed=0)
    grid = env._grid
    assert grid.zp.nbytes + grid.dz.nbytes + grid.ddz.nbytes < 1 << 20
    # random references: the segments held are bounded (a vector env holds one per env)
    BallBeamEnv(duration=1e5)  # 16669 segments
    with pytest.raises(ConfigError, match=r"num_envs \(1024\) x about 16669 segments .* limit of 4194304"):
        gym.make_vec("BallBeam-v0", num_envs=1024, duration=1e5)
    with pytest.raises(ConfigError, match="period_min"):
        BallBeamEnv(duration=1e5, reference={"kind": "random", "period_min": 0.01})


def test_a_windowed_fixed_reference_gives_the_same_observations():
    """An episode too long to precompute its reference sees the same numbers as a short one."""
    from ballbeam_env.core import MAX_GRID_SAMPLES

    kw = {"reference": "sine", "x0": [0.0, 0.0, 0.0, 0.0]}  # (at rest: no episode ends early)
    long = BallBeamEnv(duration=2 * MAX_GRID_SAMPLES * 0.01, **kw)
    short = BallBeamEnv(duration=90.0, **kw)
    assert long._windowed and not short._windowed
    a = np.array([0.0])
    for episode in range(2):  # the window is evaluated anew at each reset
        o_long, _ = long.reset(seed=episode)
        o_short, _ = short.reset(seed=episode)
        np.testing.assert_array_equal(o_long, o_short)
        for _ in range(300):  # past the first window (128 samples) and its doubling
            o_long, _, term, _, _ = long.step(a)
            o_short = short.step(a)[0]
            np.testing.assert_array_equal(o_long, o_short)
            assert not term


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"colour": "red"}, r"unknown key\(s\) \['colour'\] in the BallBeam-v0 options"),
        ({"duration": -1}, r"duration = -1 is out of range"),
        ({"dt": 0}, r"dt = 0 is out of range"),
        ({"duration": 1.005}, "whole number of dt"),
        ({"preview_points": -3}, "preview_points"),
        ({"observation": "pixels"}, "observation = 'pixels'"),
        ({"plant": "quantum"}, "plant = 'quantum'"),
        ({"plant_params": {"K": 0}}, r"plant.K = 0 is out of range"),
        ({"plant_params": {"mass": 1}}, r"unknown key\(s\) \['mass'\] in plant_params"),
        ({"weights": {"tracking": -1}}, r"weights.tracking = -1 is out of range"),
        ({"ekf": {"R": [0.01]}}, "ekf.R must have 2 entries"),
        ({"hardware": {"z_std": 5}}, r"hardware.z_std = 5 is out of range"),
        ({"randomize": {"K_rel": 2}}, r"randomize.K_rel = 2 is out of range"),
        ({"reference": "sinus"}, "unknown reference 'sinus'"),
        ({"reference": "sine", "amplitude": 1.0}, "amplitude = 1.0 is out of range"),
        ({"x0": [0, 0, 0]}, r"x0 must have shape \(4,\)"),
        ({"x0": [0, 0, float("nan"), 0]}, "x0 must be finite"),
    ],
)
def test_bad_options_are_rejected_with_the_key(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        gym.make("BallBeam-v0", **kwargs)


def test_order_and_reset_errors():
    env = BallBeamEnv(duration=0.02)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(1))
    env.reset(seed=0)
    env.step(np.zeros(1))
    _, _, _, trunc, _ = env.step(np.zeros(1))
    assert trunc
    with pytest.raises(RuntimeError, match="ended"):
        env.step(np.zeros(1))
    with pytest.raises(ValueError, match=r"unknown key\(s\) .* in the reset options"):
        env.reset(options={"x1": 0})
    with pytest.raises(ConfigError, match="options\\['x0'\\]"):
        env.reset(options={"x0": [1, 2]})


def test_render_rgb_array_is_not_blank_and_moves():
    env = gym.make("BallBeam-v0", render_mode="rgb_array", reference="sine")
    env.reset(seed=0)
    f1 = env.render()
    assert f1.shape == (400, 600, 3) and f1.dtype == np.uint8
    assert (f1 < 250).any(axis=2).mean() > 0.01  # something is drawn on the white canvas
    for _ in range(30):
        env.step(np.array([5.0]))
    f2 = env.render()
    assert not np.array_equal(f1, f2)
    env.close()


class MeasuredOnlyBackend(Backend):
    """A stand-in for a rig: it knows no true state."""

    name = "fake-rig"
    provides_state = False

    def reset(self, x0, rng):
        self.z = float(x0[0])
        return np.array([self.z, 0.0])

    def apply(self, u):
        self.z += 0.001
        return np.array([self.z, 0.0])


def test_a_backend_without_state_is_scored_on_measurements():
    env = BallBeamEnv(
        backend=MeasuredOnlyBackend(), reference="constant", level=0.0, duration=0.05, x0=[0.01, 0, 0, 0]
    )
    _, info = env.reset(seed=0)
    assert "state" not in info
    total = 0.0
    for _ in range(5):
        _, r, _, trunc, info = env.step(np.zeros(1))
        total += r
    assert trunc and "state" not in info
    z = 0.01 + 0.001 * np.arange(6)
    assert info["episode_cost"]["tracking"] == pytest.approx(1800 * np.sum(z**2) * 0.01 / 0.05)
    assert total == pytest.approx(-info["episode_cost"]["total"], rel=1e-12)


def test_the_state_observation_needs_a_backend_with_a_state():
    with pytest.raises(ConfigError, match="observation = 'state'.*'estimate' or 'measurement'"):
        BallBeamEnv(backend=MeasuredOnlyBackend(), observation="state")
    env = BallBeamEnv(backend=MeasuredOnlyBackend(), observation="measurement", duration=0.05)
    obs, _ = env.reset(seed=0)
    assert obs[:2].tolist() == [0.0, 0.0]


def test_bad_backend_measurement_is_reported():
    class Broken(MeasuredOnlyBackend):
        def apply(self, u):
            return np.array([np.nan, 0.0])

    env = BallBeamEnv(backend=Broken())
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match="invalid measurement"):
        env.step(np.zeros(1))


def test_render_human_opens_a_window_on_a_dummy_display(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = gym.make("BallBeam-v0", render_mode="human", reference="sine", duration=0.05)
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.array([1.0]))  # "human" draws at every step
    assert env.unwrapped._renderer.window is not None
    env.close()
    assert env.unwrapped._renderer is None


def test_env_config_built_directly_validates_its_mappings():
    cfg = ballbeam_env.EnvConfig(limits={"u_max": 5}, observation="state")
    assert cfg.limits == ballbeam_env.LimitParams(u_max=5.0)
    assert cfg.observation.kind == "state"
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['volts'\] in limits"):
        ballbeam_env.EnvConfig(limits={"volts": 5})


@pytest.mark.parametrize(
    "kwargs, steps", [({"duration": 120.0}, 12000), ({"duration": 1.0, "dt": 0.005}, 200)]
)
def test_gym_make_truncates_at_the_horizon_with_the_score(kwargs, steps):
    """No TimeLimit from the registration: a horizon longer than 90 s (or a finer dt) runs to its
    end and reports its score (a fixed 9000-step limit cut it short, without one)."""
    env = gym.make("BallBeam-v0", reference="constant", level=0.0, x0=[0.0, 0.0, 0.0, 0.0], **kwargs)
    env.reset(seed=0)
    n, done = 0, False
    while not done:
        _, _, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))
        n += 1
        done = term or trunc
    assert trunc and not term and n == steps
    assert math.isfinite(info["episode_cost"]["total"])
