"""The native vector env against N single envs, its autoreset modes, and the SB3 adapter."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from scipy.linalg import expm

import ballbeam_env  # noqa: F401 - registers BallBeam-v0
from ballbeam_env import dynamics
from ballbeam_env.params import PlantParams
from ballbeam_env.vector_env import INFO_KEYS, BallBeamVectorEnv

TOL = 1e-12


def _lqr_gain() -> np.ndarray:
    """A stabilising discrete LQR gain for the linearised plant (keeps the ball on the beam)."""
    control = pytest.importorskip("control")
    A, B = dynamics.linearize(PlantParams())
    M = expm(np.block([[A, B], [np.zeros((1, 5))]]) * 0.01)
    K, _, _ = control.dlqr(M[:4, :4], M[:4, 4:], np.diag([1800.0, 1.0, 1.0, 0.01]), np.array([[5.0]]))
    return np.asarray(K)[0]


GAIN = _lqr_gain()


def _policy(obs: np.ndarray) -> np.ndarray:
    """LQR on the observed estimate and z_ref, as float32 volts of shape (N, 1)."""
    err = obs[:, :4].copy()
    err[:, 0] -= obs[:, 4]
    return np.clip(-err @ GAIN, -10, 10).astype(np.float32)[:, None]


def _side_by_side(kwargs, n=3, steps=400, seed=7, kick=(1, 120)):
    """Step the vector env and n single envs on the same seeds and actions; env ``kick[0]`` gets
    +10 V from step ``kick[1]`` on, which drives its ball off the beam (an early termination)."""
    venv = gym.make_vec("BallBeam-v0", num_envs=n, **kwargs)
    envs = [gym.make("BallBeam-v0", **kwargs) for _ in range(n)]
    vobs, vinfo = venv.reset(seed=seed)
    single = [env.reset(seed=seed + i) for i, env in enumerate(envs)]
    np.testing.assert_allclose(vobs, np.array([o for o, _ in single]), rtol=0, atol=TOL)
    for i, (_, info) in enumerate(single):
        for key in INFO_KEYS:
            np.testing.assert_allclose(vinfo[key][i], info[key], rtol=0, atol=TOL)
    done = [False] * n
    counts = {"terminated": 0, "truncated": 0, "autoreset": 0}
    for k in range(steps):
        actions = _policy(vobs)
        if kick is not None and k >= kick[1]:
            actions[kick[0]] = 10.0
        vobs, vrew, vterm, vtrunc, vinfo = venv.step(actions)
        for i, env in enumerate(envs):
            if done[i]:  # next-step autoreset: the single env is reset, its action ignored
                obs, info = env.reset()
                rew, term, trunc = 0.0, False, False
                counts["autoreset"] += 1
            else:
                obs, rew, term, trunc, info = env.step(actions[i])
            np.testing.assert_allclose(vobs[i], obs, rtol=0, atol=TOL, err_msg=f"step {k}, env {i}")
            assert abs(vrew[i] - rew) <= TOL * max(1.0, abs(rew)), (k, i, vrew[i], rew)
            assert (bool(vterm[i]), bool(vtrunc[i])) == (term, trunc), (k, i)
            for key in INFO_KEYS:
                np.testing.assert_allclose(vinfo[key][i], info[key], rtol=0, atol=TOL, err_msg=key)
            if "episode_cost" in info:
                assert vinfo["_episode_cost"][i]
                for key, value in info["episode_cost"].items():
                    assert vinfo["episode_cost"][key][i] == pytest.approx(value, rel=TOL, abs=TOL)
            else:
                assert "_episode_cost" not in vinfo or not vinfo["_episode_cost"][i]
            if "stop_reason" in info:
                assert vinfo["stop_reason"][i] == info["stop_reason"]
            counts["terminated"] += term
            counts["truncated"] += trunc
            done[i] = term or trunc
    venv.close()
    return counts


@pytest.mark.parametrize(
    "kwargs",
    [
        {},  # the default random reference, a different one per env
        {"duration": 3.5},  # random, episodes longer than a reference window (256 samples)
        {"reference": "sine"},
        {"reference": "square"},
        {"reference": "tester", "x0": [-0.19, 0.0, 0.0, 0.0]},
    ],
    ids=["random", "random-long", "sine", "square", "tester"],
)
def test_vector_env_equals_single_envs(kwargs):
    # A 2 s horizon: each env is truncated and reset automatically within 400 steps, and env 1
    # is driven off the beam (terminated, then reset) as well.
    counts = _side_by_side({"duration": 2.0, **kwargs})
    assert counts["terminated"] >= 1 and counts["truncated"] >= 2 and counts["autoreset"] >= 3


@pytest.mark.parametrize(
    "kwargs",
    [
        {"plant": "friction", "reference": "sine"},
        {"ekf": {"R_model": "sigmoid"}},
        {"observation": "measurement"},
        {"observation": "state", "reference": "square"},
        {"preview_horizon": 1.0, "preview_points": 3},  # preview between samples: exact times
        {
            "hardware": {
                "z_std": 0.001,
                "z_std_servo_end": 0.004,
                "encoder_counts": 4096,
                "input_delay_steps": 2,
            }
        },
        {"randomize": {"K_rel": 0.2, "tau_rel": 0.2, "mu_s_rel": 0.1, "mu_r_rel": 0.1}, "plant": "friction"},
        {"reference": lambda t: (0.05 * math.sin(t), 0.05 * math.cos(t), -0.05 * math.sin(t))},
        {"reference": "sine", "duration": 1400.0},  # too long to precompute: per-env windows
    ],
    ids=[
        "friction",
        "sigmoid-R",
        "measurement",
        "state",
        "off-grid-preview",
        "hardware",
        "randomize",
        "callable",
        "sine-windowed",
    ],
)
def test_vector_env_equals_single_envs_with_options(kwargs):
    _side_by_side({"duration": 1.5, **kwargs}, n=2, steps=200, kick=(0, 100))


def test_make_vec_uses_the_native_vector_env():
    venv = gym.make_vec("BallBeam-v0", num_envs=4)
    assert isinstance(venv.unwrapped, BallBeamVectorEnv)
    assert venv.max_episode_steps is None  # each env truncates at its own horizon
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    obs, info = venv.reset(seed=0)
    assert obs.shape == (4, 49) and venv.observation_space.contains(obs)
    assert venv.action_space.shape == (4, 1)
    obs2, rew, term, trunc, info = venv.step(venv.action_space.sample())
    assert rew.shape == (4,) and term.dtype == bool and trunc.dtype == bool
    assert info["estimate"].shape == (4, 4) and info["_estimate"].all()
    # Different envs draw different random references; the same seed repeats them.
    assert len({float(v) for v in obs[:, 20]}) > 1
    again, _ = venv.reset(seed=0)
    np.testing.assert_array_equal(again, obs)


def test_max_episode_steps_truncates_without_an_episode_cost():
    venv = BallBeamVectorEnv(num_envs=2, max_episode_steps=5, reference="sine")
    venv.reset(seed=0)
    for _ in range(4):
        assert not venv.step(np.zeros((2, 1)))[3].any()
    _, _, term, trunc, info = venv.step(np.zeros((2, 1)))
    assert trunc.all() and not term.any()
    assert "episode_cost" not in info  # as the single env under TimeLimit: the horizon is 90 s
    obs, rew, term, trunc, info = venv.step(np.zeros((2, 1)))
    assert (rew == 0).all() and (obs[:, -1] == 0).all()  # reset: time 0


def test_same_step_autoreset_returns_the_final_observation_in_info():
    kw = {"duration": 0.5, "reference": "sine"}
    nxt = BallBeamVectorEnv(num_envs=2, **kw)
    same = BallBeamVectorEnv(num_envs=2, autoreset_mode="SameStep", **kw)
    o1, _ = nxt.reset(seed=3)
    o2, _ = same.reset(seed=3)
    for _ in range(49):
        a = _policy(o1)
        o1, *_ = nxt.step(a)
        o2, *_ = same.step(a)
    a = _policy(o1)
    last, r1, _, t1, i1 = nxt.step(a)
    first, r2, _, t2, i2 = same.step(a)
    assert t1.all() and t2.all()
    np.testing.assert_array_equal(r1, r2)
    assert i2["_final_obs"].all()
    np.testing.assert_array_equal(np.stack(i2["final_obs"]), last)
    assert i2["final_info"]["episode_cost"]["total"] == pytest.approx(i1["episode_cost"]["total"])
    restarted, *_ = nxt.step(a)  # next-step mode resets now
    np.testing.assert_array_equal(first, restarted)
    assert (first[:, -1] == 0).all()


def test_rewards_sum_to_minus_the_episode_cost():
    venv = BallBeamVectorEnv(num_envs=3, duration=1.0)
    obs, _ = venv.reset(seed=1)
    total = np.zeros(3)
    for _ in range(100):
        obs, rew, term, trunc, info = venv.step(_policy(obs))
        total += rew
    assert trunc.all()
    np.testing.assert_allclose(total, -info["episode_cost"]["total"], rtol=1e-9)


def test_reset_mask_and_seed_list():
    venv = BallBeamVectorEnv(num_envs=3)
    a, _ = venv.reset(seed=[5, 6, 7])
    b, _ = BallBeamVectorEnv(num_envs=3).reset(seed=5)
    np.testing.assert_array_equal(a, b)
    for _ in range(3):
        venv.step(np.ones((3, 1)))
    obs, _ = venv.reset(options={"reset_mask": np.array([False, True, False])})
    assert obs[1, -1] == 0.0 and obs[0, -1] == pytest.approx(0.03)


def test_bad_input_is_rejected_clearly():
    venv = BallBeamVectorEnv(num_envs=2)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((2, 1)))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"env\(s\) \[1\]"):
        venv.step(np.array([[0.0], [np.nan]]))
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((3, 1)))
    with pytest.raises(ValueError, match="backend"):
        BallBeamVectorEnv(num_envs=2, backend=object())
    with pytest.raises(ValueError, match="ekf_impl"):
        BallBeamVectorEnv(num_envs=2, ekf_impl="filterpy")
    with pytest.raises(ValueError, match="num_envs"):
        BallBeamVectorEnv(num_envs=0)
    with pytest.raises(ballbeam_env.ConfigError, match="amplitude"):
        BallBeamVectorEnv(num_envs=2, reference="sine", amplitude=5.0)
    with pytest.raises(ValueError, match="reset option"):
        venv.reset(options={"x1": 0})
    with pytest.raises(ballbeam_env.ConfigError, match="reset options must be a mapping"):
        venv.reset(options=[1, 2])
    with pytest.raises(ballbeam_env.ConfigError, match="seed"):
        venv.reset(seed="0")
    for bad in ([["1"], ["2"]], np.array([[True], [False]]), [None, None], "12"):
        with pytest.raises(TypeError, match="must be numbers"):
            venv.step(bad)
    with pytest.raises(ballbeam_env.ConfigError, match=r"\(2, 4\), one per env"):
        venv.reset(options={"x0": np.zeros((3, 4))})
    with pytest.raises(ballbeam_env.ConfigError, match="off the beam"):
        venv.reset(options={"x0": [[0.0, 0.0, 0.0, 0.0], [0.3, 0.0, 0.0, 0.0]]})


def test_per_env_start_states():
    x0 = np.array([[0.01, 0.0, 0.0, 0.0], [0.02, 0.0, 0.1, 0.0], [-0.05, 0.1, 0.0, 0.0]])
    venv = BallBeamVectorEnv(num_envs=3, reference="sine")
    _, info = venv.reset(seed=0, options={"x0": x0})
    np.testing.assert_array_equal(info["state"], x0)
    # with a mask only the envs reset take their row
    _, info = venv.reset(options={"x0": x0[::-1], "reset_mask": np.array([True, False, False])})
    np.testing.assert_array_equal(info["state"], [x0[2], x0[1], x0[2]])
    # (4,) is every env's start
    _, info = venv.reset(options={"x0": x0[1]})
    np.testing.assert_array_equal(info["state"], [x0[1]] * 3)


def test_start_state_sampler_draws_each_envs_own_stream():
    """Every reset and autoreset of env i draws from start_state_rng(seed + i), as a single env
    (a training wrapper) reset with seed + i draws its start states."""
    from ballbeam_env.start_states import StartStateSampler, start_state_rng

    sampler = StartStateSampler(course=0.3, tester=0.2)
    venv = BallBeamVectorEnv(num_envs=4, start_states=sampler, duration=0.05, reference="sine")
    rngs = [start_state_rng(10 + i) for i in range(4)]
    _, info = venv.reset(seed=10)
    np.testing.assert_array_equal(info["state"], [sampler.draw(r) for r in rngs])
    zeros = np.zeros((4, 1))
    kinds = set()
    for _ in range(6):
        for _ in range(5):
            _, _, term, trunc, info = venv.step(zeros)
        assert trunc.all() and not term.any()
        _, _, _, _, info = venv.step(zeros)  # the next-step autoreset
        expected = np.array([sampler.draw(r) for r in rngs])
        np.testing.assert_array_equal(info["state"], expected)
        kinds |= {("course" if x[2] < -0.5 else "tester" if x[0] == -0.19 else "box") for x in expected}
    assert kinds == {"course", "tester", "box"}
    with pytest.raises(ballbeam_env.ConfigError, match="course"):
        StartStateSampler(course=0.8, tester=0.5)


def test_fast_ekf_equals_filterpy_over_a_full_episode():
    """The default EKF (shared batch equations on floats) against filterpy, 9000 steps."""
    fast = gym.make("BallBeam-v0", reference="tester")
    ref = gym.make("BallBeam-v0", reference="tester", ekf_impl="filterpy")
    o1, _ = fast.reset(seed=0)
    o2, _ = ref.reset(seed=0)
    worst = 0.0
    for _ in range(9000):
        a = _policy(o1[None])[0]
        o1, r1, *_ = fast.step(a)
        o2, r2, *_ = ref.step(a)
        worst = max(worst, float(np.max(np.abs(o1 - o2))), abs(r1 - r2))
    assert worst < TOL
    np.testing.assert_allclose(fast.unwrapped.ekf.P, ref.unwrapped.ekf.P, rtol=0, atol=TOL)


def test_sb3_adapter_trains_and_reports_terminal_observations():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from ballbeam_train.sb3 import make_sb3_vec_env

    venv = make_sb3_vec_env(num_envs=2, seed=0, duration=0.2, reference="sine")
    obs = venv.reset()
    assert obs.shape == (2, 49)
    for _ in range(19):
        obs, rew, done, infos = venv.step(np.zeros((2, 1), np.float32))
        assert not done.any() and infos == [{}, {}]
    obs, rew, done, infos = venv.step(np.zeros((2, 1), np.float32))
    assert done.all() and rew.dtype == np.float32
    for info in infos:
        assert info["TimeLimit.truncated"] and info["terminal_observation"][-1] == pytest.approx(0.2)
        assert info["episode"]["l"] == 20 and info["episode_cost"]["total"] > 0
    assert (obs[:, -1] == 0).all()  # already the next episode's first observation
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(64)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (2, 1)


def test_random_reference_draws_are_the_segment_by_segment_loop():
    """random_segments takes its draws as one block: the same numbers, and the generator ends
    where the course's loop (kind, amplitude, period per segment) leaves it."""
    from ballbeam_env.references import KIND_SINE, KIND_SQUARE, random_segments

    for seed in range(20):
        for duration in (92.0, 5.0, 0.3):
            rng, loop = np.random.default_rng(seed), np.random.default_rng(seed)
            ref = random_segments(rng, duration)
            starts, kinds, amps, periods, t = [], [], [], [], 0.0
            while t < duration:
                is_sine = loop.random() < 0.5
                amps.append(loop.uniform(0.0, 0.15 if is_sine else 0.10))
                periods.append(loop.uniform(6.0, 10.0))
                kinds.append(KIND_SINE if is_sine else KIND_SQUARE)
                starts.append(t)
                t += periods[-1]
            np.testing.assert_array_equal(ref.starts, starts)
            np.testing.assert_array_equal(ref.phase_origins, starts)
            np.testing.assert_array_equal(ref.kinds, kinds)
            np.testing.assert_array_equal(ref.amplitudes, amps)
            np.testing.assert_array_equal(ref.periods, periods)
            assert ref.end == t
            assert rng.random() == loop.random()  # the stream goes on identically
    # Drawn for several generators at once (the vector env's resets): the same references.
    from ballbeam_env.references import random_segments_batch

    batch = random_segments_batch([np.random.default_rng(s) for s in range(8)], 92.0)
    for s, ref in enumerate(batch):
        one = random_segments(np.random.default_rng(s), 92.0)
        for f in ("starts", "kinds", "amplitudes", "periods", "phase_origins", "offsets"):
            np.testing.assert_array_equal(getattr(ref, f), getattr(one, f))
        assert ref.end == one.end


def test_preview_is_the_reference_of_the_future_samples():
    """Preview point i at step k is z_ref at sample k + i (h / n) / dt: the value that sample's
    observation shows as z_ref now (and the score uses), to the bit."""
    env = gym.make("BallBeam-v0", reference="square", period=2.0, x0=[0.0, 0.0, 0.0, 0.0])
    spec = env.unwrapped.obs_spec
    stride = 5  # 2 s / 40 points = 0.05 s = 5 samples
    obs, _ = env.reset(seed=0)
    history = [obs]
    for _ in range(600):
        obs, *_ = env.step(np.zeros(1, np.float32))
        history.append(obs)
    history = np.array(history)
    now = history[:, spec.ref.start]
    for k in range(0, 400, 7):
        np.testing.assert_array_equal(history[k, spec.preview], now[k + stride : k + 201 : stride])


@pytest.mark.parametrize("n", [1, 3])
def test_noisy_sensors_through_an_autoreset_of_every_env(n):
    """Next-step autoreset with sensor noise when every env ends on the same step (a fixed
    horizon): the resetting step measures no env, and the run goes on into the next episode."""
    kw = {"duration": 0.05, "reference": "sine", "hardware": {"z_std": 0.001, "z_std_servo_end": 0.002}}
    venv = BallBeamVectorEnv(num_envs=n, **kw)
    venv.reset(seed=0)
    for _ in range(4):
        venv.step(np.zeros((n, 1)))
    _, _, term, trunc, _ = venv.step(np.zeros((n, 1)))
    assert trunc.all() and not term.any()
    obs, rew, term, trunc, _ = venv.step(np.zeros((n, 1)))  # every env resets here
    assert (rew == 0).all() and not (term | trunc).any() and (obs[:, -1] == 0).all()
    obs, *_ = venv.step(np.zeros((n, 1)))
    assert np.isfinite(obs).all()
