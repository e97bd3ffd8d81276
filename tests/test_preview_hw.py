"""The preview tracker for hardware-like plants (agents.preview_hw)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import agents
import ballbeam_env  # noqa: F401 - registers BallBeam-v0
from agents.base import AgentContext
from agents.common import discrete_model
from agents.preview import PreviewLQRAgent, PreviewLQRConfig
from agents.preview_hw import PreviewHWAgent, PreviewHWConfig, delay_integral_model
from ballbeam_env.params import ConfigError, PlantParams


def test_delay_model_is_the_plant_with_delayed_inputs():
    p = PlantParams()
    Ad, Bd = discrete_model(p, 0.01)
    rng = np.random.default_rng(0)
    u = rng.uniform(-3, 3, 50)
    r = rng.uniform(-0.1, 0.1, 50)
    for d in (0, 1, 3):
        A, B, E = delay_integral_model(Ad, Bd, 0.01, d)
        s = np.zeros(A.shape[0])
        x = np.zeros(4)
        xi = 0.0
        applied = np.concatenate((np.zeros(d), u))
        for k in range(50):
            s = A @ s + B[:, 0] * u[k] + E * r[k]
            xi += 0.01 * (x[0] - r[k])
            x = Ad @ x + Bd[:, 0] * applied[k]
            np.testing.assert_allclose(s[:4], x, atol=1e-12)
            assert s[-1] == pytest.approx(xi, abs=1e-12)
        A0, B0, E0 = delay_integral_model(Ad, Bd, 0.01, d, integral=False)
        assert A0.shape == (4 + d, 4 + d) and E0 is None


def test_without_delay_friction_and_integral_it_is_the_plain_preview_tracker():
    env = gym.make("BallBeam-v0", reference="sine", duration=2.0)
    ctx = AgentContext.from_env_config(env.unwrapped.config)
    hw = PreviewHWAgent(PreviewHWConfig(delay_steps=0, friction_gain=0.0, integral=0.0), ctx)
    plain = PreviewLQRAgent(PreviewLQRConfig(), ctx)
    obs, _ = env.reset(seed=0)
    for _ in range(100):
        a, _ = hw.predict(obs)
        b, _ = plain.predict(obs)
        assert a[0] == pytest.approx(b[0], rel=1e-6, abs=1e-9)
        obs, *_ = env.step(a)


@pytest.mark.parametrize(
    "key, value", [("delay_steps", -1), ("delay_steps", 1.5), ("friction_gain", 11.0), ("v_smooth", 0.0)]
)
def test_bad_config_names_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        PreviewHWConfig(**{key: value})


def _score(name: str, kw: dict) -> tuple[float, bool]:
    env = gym.make("BallBeam-v0", disable_env_checker=True, **kw)
    agent = agents.make(name, context=AgentContext.from_env_config(env.unwrapped.config), safety=True)
    obs, _ = env.reset(seed=0)
    agent.reset()
    safe = True
    while True:
        a, _ = agent.predict(obs)
        obs, _, terminated, truncated, info = env.step(a)
        safe &= info["safe"] or info["time"] <= 1.0
        if terminated or truncated:
            return info["episode_cost"]["total"], safe and not terminated


def test_behind_the_filter_on_a_friction_plant_with_delay_it_beats_the_integral_tracker():
    kw = {
        "reference": {"kind": "sine", "amplitude": 0.075, "period": 8.0},
        "duration": 8.0,
        "plant": "friction",
        "plant_params": {"mu_s": 0.15, "mu_r": 0.1},
        "hardware": {"z_std": 0.001, "encoder_counts": 4096, "input_delay_steps": 1},
    }
    ours, safe = _score("preview_hw", kw)
    theirs, _ = _score("preview_lqr_hw", kw)
    assert safe and ours < theirs


def test_deadzone_inverted_only_above_the_band():
    ctx = AgentContext(plant=PlantParams(u_deadzone=0.4))
    plain = PreviewHWAgent(PreviewHWConfig(delay_steps=0, deadzone_band=0.0), AgentContext())
    agent = PreviewHWAgent(PreviewHWConfig(delay_steps=0, deadzone_band=0.25), ctx)
    obs = np.zeros(ctx.obs.size)
    for z in (0.0005, 0.05):  # a small and a large correction
        obs[0] = z
        plain.reset()
        agent.reset()
        u0 = plain.predict(obs)[0][0]
        u = agent.predict(obs)[0][0]
        if abs(u0) > 0.25:
            assert abs(u) == pytest.approx(abs(u0) + 0.4 * np.tanh(abs(u0) / 0.2), rel=1e-6)
        else:
            assert u == pytest.approx(u0)
