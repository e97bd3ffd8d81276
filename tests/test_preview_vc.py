"""The velocity-corrected preview tracker for hardware-like plants (agents.preview_vc)."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import agents
import ballbeam_env  # noqa: F401 - registers BallBeam-v0
from agents.base import AgentContext
from agents.preview_hw import PreviewHWAgent, PreviewHWConfig
from agents.preview_vc import PreviewVCAgent, PreviewVCConfig, lead_matrix
from ballbeam_env.params import ConfigError, PlantParams
from ballbeam_eval.scenarios import resolve_scenarios


@pytest.mark.parametrize(
    "key, value",
    [("bias_time", -1.0), ("bias_time", "3"), ("lead", 1.5), ("deadzone_band", -0.1), ("delay_steps", 2.5)],
)
def test_bad_config_names_the_agent_and_the_key(key, value):
    with pytest.raises(ConfigError, match=f"preview_vc.*{key}|{key}.*preview_vc"):
        PreviewVCConfig(**{key: value})


def test_unknown_preset_field_is_rejected():
    with pytest.raises(ConfigError, match="bias_tme"):
        agents.make("preview_vc_hw", bias_tme=1.0)


def _ramp_obs(ctx: AgentContext, k: int, speed: float, bias: float) -> np.ndarray:
    """A ball rolling at ``speed`` (the reference with it), its velocity estimate off by ``bias``."""
    obs = np.zeros(ctx.obs.size)
    z = -0.05 + speed * ctx.dt * k
    obs[0], obs[1] = z, speed + bias
    obs[ctx.obs.ref] = (z + 0.002, speed, 0.0)
    obs[ctx.obs.preview] = z + 0.002 + speed * ctx.obs.preview_offsets
    return obs


def test_a_constant_velocity_bias_is_removed():
    # On biased velocity estimates the corrected tracker ends up acting as preview_hw does on
    # unbiased ones; without the correction it does not.
    ctx = AgentContext()
    cfg = {"delay_steps": 0, "friction_gain": 0.0}
    ref = PreviewHWAgent(PreviewHWConfig(**cfg), ctx)
    ours = PreviewVCAgent(PreviewVCConfig(bias_time=0.5, lead=0.0, **cfg), ctx)
    off = PreviewVCAgent(PreviewVCConfig(bias_time=0.0, lead=0.0, **cfg), ctx)
    for k in range(600):
        want = float(ref.predict(_ramp_obs(ctx, k, 0.02, 0.0))[0][0])
        got = float(ours.predict(_ramp_obs(ctx, k, 0.02, 0.015))[0][0])
        raw = float(off.predict(_ramp_obs(ctx, k, 0.02, 0.015))[0][0])
    assert got == pytest.approx(want, abs=0.01 * abs(raw - want))
    assert abs(raw - want) > 0.05


def test_nothing_is_sent_inside_the_deadzone_band():
    ctx = AgentContext(plant=PlantParams(u_deadzone=0.45))
    agent = PreviewVCAgent(PreviewVCConfig(delay_steps=0, bias_time=0.0, lead=0.0), ctx)
    hw = PreviewHWAgent(PreviewHWConfig(delay_steps=0, deadzone_band=0.3, deadzone_smooth=0.1), ctx)
    obs = np.zeros(ctx.obs.size)
    seen_small = seen_large = False
    for z in np.linspace(-0.02, 0.02, 41):
        obs[0] = z
        agent.reset()
        hw.reset()
        u_hw = hw.predict(obs)[0][0]
        u = agent.predict(obs)[0][0]
        if abs(u_hw) <= 0.3:
            seen_small = True
            assert u == 0.0
        else:
            seen_large = True
            assert u == pytest.approx(u_hw, rel=1e-6)  # above the band: preview_hw's inversion
    assert seen_small and seen_large


def test_the_lead_matrix_interpolates_the_preview_ahead():
    offsets = np.arange(1, 41) * 0.05
    knots = np.concatenate(([0.0], offsets))
    r = np.sin(1.3 * knots) + 0.2 * knots  # a smooth reference at the preview points
    S = lead_matrix(offsets, 0.15)
    inside = knots + 0.15 <= knots[-1]
    np.testing.assert_allclose(
        (S @ r)[inside], (np.sin(1.3 * (knots + 0.15)) + 0.2 * (knots + 0.15))[inside], atol=5e-3
    )
    np.testing.assert_allclose((S @ r)[~inside], r[-1])  # held beyond the preview
    np.testing.assert_allclose(
        lead_matrix(offsets, 0.1) @ r, np.concatenate((r[2:], [r[-1]] * 2)), atol=1e-12
    )
    np.testing.assert_allclose(S.sum(axis=1), 1.0)


def _hw_env(**randomize):
    env_kw = dict(resolve_scenarios(["sine_hw"])[0].env, duration=6.0)
    env_kw["randomize"] = {**env_kw["randomize"], **randomize}
    return gym.make("BallBeam-v0", disable_env_checker=True, **env_kw)


def test_closed_loop_on_a_hardware_like_plant_stays_safe():
    env = _hw_env()
    agent = agents.make("preview_vc_hw", context=AgentContext.from_env_config(env.unwrapped.config))
    obs, _ = env.reset(seed=9000)
    agent.reset()
    while True:
        a, _ = agent.predict(obs)
        obs, _, terminated, truncated, info = env.step(a)
        assert info["safe"] or info["time"] <= 1.0
        assert not terminated
        if truncated:
            break
    assert info["episode_cost"]["safety"] == 0.0


def test_it_gets_only_the_nominal_parameters():
    # Two plants that differ only in what is drawn (the true servo and friction): the agent's
    # context is the same, and so are its actions on the same observations.
    env_a = _hw_env()
    env_b = _hw_env(K_scale=0.8, tau_scale=1.5, mu_s_rel=0.5, mu_r_rel=0.5)
    assert env_a.unwrapped.config.randomize != env_b.unwrapped.config.randomize
    ctx_a = AgentContext.from_env_config(env_a.unwrapped.config)
    ctx_b = AgentContext.from_env_config(env_b.unwrapped.config)
    assert ctx_a == ctx_b
    assert "randomize" not in {f.name for f in dataclasses.fields(AgentContext)}
    a = agents.make("preview_vc_hw", context=ctx_a)
    b = agents.make("preview_vc_hw", context=ctx_b)
    obs, _ = env_b.reset(seed=1)
    for _ in range(200):
        ua, _ = a.predict(obs)
        ub, _ = b.predict(obs)
        assert ua[0] == ub[0]
        obs, *_ = env_b.step(ua)
