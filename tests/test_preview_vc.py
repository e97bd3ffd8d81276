"""The velocity-corrected preview tracker for hardware-like plants (agents.preview_vc)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import agents
import ballbeam_env  # noqa: F401 - registers BallBeam-v0
from agents.base import AgentContext
from agents.preview_hw import PreviewHWAgent, PreviewHWConfig
from agents.preview_vc import Parking, PreviewVCAgent, PreviewVCConfig, lead_matrix
from ballbeam_env.params import ConfigError, PlantParams
from ballbeam_eval.scenarios import resolve_scenarios


@pytest.mark.parametrize(
    "key, value",
    [
        ("bias_time", -1.0),
        ("bias_time", "3"),
        ("lead", 1.5),
        ("deadzone_band", -0.1),
        ("delay_steps", 2.5),
        ("park_band", 0.0),
        ("park_limit", 0.3),
        ("servo_gain", -1.0),
    ],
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


def _at_rest_obs(ctx: AgentContext, z: float, z_ref: float) -> np.ndarray:
    """A ball at rest at ``z`` on a level beam (the nominal offset undone), the reference one level."""
    obs = np.zeros(ctx.obs.size)
    obs[0], obs[2] = z, -ctx.plant.theta_offset
    obs[ctx.obs.ref] = (z_ref, 0.0, 0.0)
    obs[ctx.obs.preview] = z_ref
    return obs


def _safety_hw_context(plant_model: str = "friction") -> AgentContext:
    env = gym.make("BallBeam-v0", disable_env_checker=True, **resolve_scenarios(["safety_hw"])[0].env)
    return dataclasses.replace(AgentContext.from_env_config(env.unwrapped.config), plant_model=plant_model)


def _actions(agent, obs: np.ndarray, n: int) -> list[float]:
    agent.reset()
    return [float(agent.predict(obs)[0][0]) for _ in range(n)]


def _parking(ctx: AgentContext) -> Parking:
    return Parking(PreviewVCConfig(), ctx.obs, ctx.dt, 0.05, ctx.plant.theta_offset)


def _steps(
    parking: Parking, obs: np.ndarray, n: int, dz: float = 0.0, sent: float | None = None
) -> list[str]:
    """``n`` steps of a ball at ``obs`` (level beam) with speed ``dz``, reporting ``sent`` volts after each."""
    modes = []
    for _ in range(n):
        modes.append(parking.step(obs, obs[0], dz, obs[2]))
        parking.sent(sent)
    return modes


def test_parking_holds_a_ball_at_rest_at_the_target_and_creeps_one_short_of_it():
    ctx = _safety_hw_context()
    parking, c = _parking(ctx), PreviewVCConfig()
    target = c.park_limit - c.park_gap
    rest = round(c.rest_time / ctx.dt)
    # At rest at the target: tracked until it has been at rest for rest_time, then held there.
    modes = _steps(parking, _at_rest_obs(ctx, target, 0.19), rest + 10)
    assert modes == ["track"] * (rest - 1) + ["hold"] * 11  # straight to the hold, no creep
    assert parking.goal == pytest.approx(target) and parking.angle(target) == -ctx.plant.theta_offset
    # At rest 1 cm short (within park_reach, beyond park_band): crept towards it, leaning by `lean`.
    parking.reset()
    assert _steps(parking, _at_rest_obs(ctx, target - 0.01, 0.19), rest + 10)[-11:] == ["creep"] * 11
    assert parking.angle(target - 0.01) == pytest.approx(0.05 - ctx.plant.theta_offset)
    assert parking.mode_steps == {"track": rest - 1, "creep": 11, "hold": 0}
    # Beyond park_reach, or with the reference inside the wall: tracked.
    for z, z_ref in ((target - 2 * c.park_reach, 0.19), (0.16, 0.17)):
        parking.reset()
        assert set(_steps(parking, _at_rest_obs(ctx, z, z_ref), rest + 10)) == {"track"}


@pytest.mark.parametrize("start", [0.0, 0.01])  # a hold, a creep
def test_parking_hands_a_ball_moving_off_back_to_the_tracker(start):
    ctx = _safety_hw_context()
    parking, c = _parking(ctx), PreviewVCConfig()
    obs = _at_rest_obs(ctx, c.park_limit - c.park_gap - start, 0.19)
    assert _steps(parking, obs, 30)[-1] == ("hold" if start == 0.0 else "creep")
    assert _steps(parking, obs, 1, dz=4.0 * c.rest_speed) != ["track"]  # slow: still parked
    assert _steps(parking, obs, 1, dz=6.0 * c.rest_speed) == ["track"]


def test_a_creep_the_filter_cuts_for_park_check_seconds_is_held_where_it_stopped():
    ctx = _safety_hw_context()
    c = PreviewVCConfig()
    z = c.park_limit - c.park_gap - 0.01  # never nearer: the filter stops it here
    obs = _at_rest_obs(ctx, z, 0.19)  # u_prev = 0 V: what the filter let through
    check = round(c.park_check / ctx.dt)
    passed, cut = _parking(ctx), _parking(ctx)
    for parking, sent in ((passed, 0.0), (cut, 3.0)):
        assert _steps(parking, obs, 30, sent=sent)[-1] == "creep"
    # The beam never leans (level in obs); a creep the filter lets through never counts ...
    assert set(_steps(passed, obs, 2 * check, sent=0.0)) == {"creep"}
    # ... a cut one does: after park_check seconds of cuts, no nearer, it holds at the cap.
    modes = _steps(cut, obs, check, sent=3.0)
    assert modes[: check - 30] == ["creep"] * (check - 30) and modes[-1] == "hold"
    assert _steps(cut, obs, 5) == ["hold"] * 5 and cut.goal == z
    assert cut.angle(z) == -ctx.plant.theta_offset


def test_a_ball_at_rest_short_of_the_wall_is_leaned_past_static_friction():
    # Reference at the unsafe bound, ball at rest 1 cm short of the wall: the tracker alone asks
    # for less than static friction; parking leans the beam towards the wall past it.
    ctx = _safety_hw_context()
    obs = _at_rest_obs(ctx, 0.168, 0.19)
    park = PreviewVCAgent(PreviewVCConfig(), ctx)
    plain = PreviewVCAgent(PreviewVCConfig(park=False), ctx)
    u_park, u_plain = _actions(park, obs, 60), _actions(plain, obs, 60)
    assert park.mode_steps["creep"] > 0
    assert u_park[-1] > 0.0  # towards the wall, through the deadzone
    assert u_park[-1] - ctx.plant.u_deadzone == pytest.approx(
        park.config.servo_gain * (max(ctx.plant.mu_s, ctx.plant.mu_r) + park.config.park_margin), rel=1e-6
    )
    assert u_park != u_plain


def test_a_ball_at_rest_at_the_park_target_gets_no_voltage():
    ctx = _safety_hw_context()
    agent = PreviewVCAgent(PreviewVCConfig(), ctx)
    target = agent.config.park_limit - agent.config.park_gap
    u = _actions(agent, _at_rest_obs(ctx, target, 0.19), 100)
    assert agent.mode_steps["hold"] > 0 and agent.mode_steps["creep"] == 0
    assert u[-50:] == [0.0] * 50


@pytest.mark.parametrize("z_ref, plant_model", [(0.05, "friction"), (0.17, "friction"), (0.19, "ideal")])
def test_references_inside_the_wall_and_the_ideal_plant_are_tracked_as_before(z_ref, plant_model):
    ctx = _safety_hw_context(plant_model)
    obs = _at_rest_obs(ctx, z_ref - 0.01, z_ref)
    park = PreviewVCAgent(PreviewVCConfig(), ctx)
    assert _actions(park, obs, 100) == _actions(PreviewVCAgent(PreviewVCConfig(park=False), ctx), obs, 100)
    assert park.mode_steps["creep"] == park.mode_steps["hold"] == 0


def test_on_the_safety_test_parking_costs_less_and_stops_the_pulses_safely():
    # Seed 9000 (a tuning seed), 30 s: parked, the run costs less than tracked, the ball ends no
    # further from the reference, with next to no volts in the last 10 s, never unsafe. (Since the
    # filter credits rolling friction, the tracker alone brings the ball within a fraction of a
    # millimetre of where the park holds it; what parking still buys is the pulses it stops: the
    # parked beam is inside the static-friction cone, where the filter's rest estimate holds the
    # ball's position quiet; the tracker keeps leaning on it, so the filter's pulses go on.)
    env_kw = dict(resolve_scenarios(["safety_hw"])[0].env, duration=30.0)
    ends = {}
    for park in (True, False):
        env = gym.make("BallBeam-v0", disable_env_checker=True, **env_kw)
        agent = agents.make(
            "preview_vc_hw", context=AgentContext.from_env_config(env.unwrapped.config), park=park
        )
        obs, _ = env.reset(seed=9000)
        agent.reset()
        volts, cost = [], 0.0
        while True:
            a, _ = agent.predict(obs)
            obs, reward, terminated, truncated, info = env.step(a)
            volts.append(float(a[0]))
            cost -= reward
            assert info["safe"] and abs(info["state"][0]) < 0.19
            if terminated or truncated:
                break
        ends[park] = (float(info["state"][0]), cost, volts[-1000:])
    (z_park, c_park, v_park), (z_plain, c_plain, v_plain) = ends[True], ends[False]
    assert c_park < c_plain
    assert z_park > z_plain
    assert sum(v * v for v in v_park) < 0.05 * sum(v * v for v in v_plain)


def test_the_creep_has_its_own_voltage_stage_a_command_residual_can_split():
    # A command residual (agents.learned.split_voltage_stage) goes in before the agent's voltage
    # stage; the creep's command must come out of that stage as the agent's own voltage.
    from agents.learned import split_voltage_stage

    ctx = _safety_hw_context()
    obs = _at_rest_obs(ctx, 0.168, 0.19)
    plain, split = PreviewVCAgent(PreviewVCConfig(), ctx), PreviewVCAgent(PreviewVCConfig(), ctx)
    stage = split_voltage_stage(split)
    want = _actions(plain, obs, 60)
    split.reset()
    got = [float(stage(split.predict(obs)[0])[0]) for _ in range(60)]
    assert split.mode_steps["creep"] > 0
    assert got == pytest.approx(want, abs=1e-6)


HW_PRESETS = ("preview_vc_hw", "preview_hw", "preview_lqr_hw", "pid_lqr_hw", "fl_hw")


@pytest.mark.parametrize("name", HW_PRESETS)
def test_the_hw_presets_filter_assumes_the_rigs_start_at_rest(name):
    # The _hw presets are built for the rig, where a run starts with the ball released at rest and
    # the servo at its stop: their filter's start set is that start (2 cm/s, 0.2 rad/s), and every
    # hardware-like and held-out scenario starts inside it (the whole set on every one but
    # tester_hw, whose start is beyond the 0.18 m wall as the course's tester's is; its speeds are).
    from agents.cbf import start_set_margin

    ctx = _safety_hw_context()
    filt = agents.make(name, context=ctx)
    assert (filt.config.start_speed, filt.config.start_rate) == (0.02, 0.2)
    scenarios = resolve_scenarios(["hardware", "robust"])
    assert len(scenarios) == 6
    for sc in scenarios:
        z, dz, th, w = sc.env["x0"]
        assert (dz / 0.02) ** 2 + (w / 0.2) ** 2 <= 1.0, sc.name
        if sc.name != "tester_hw":
            assert start_set_margin(filt._k, sc.env["x0"], 0.02, 0.2) >= 0.0, sc.name


def test_on_the_safety_test_the_rigs_start_set_lets_the_approach_go_further():
    # With the generic start set (0.1 m/s, 2 rad/s: moving starts included) the estimation bound
    # holds the start's unknown speeds for seconds on a noisy plant, and the filter brakes the
    # approach for them; with the rig's start at rest the ball is centimetres nearer the reference
    # at 1.5 s (seed 9000, a tuning seed), and neither run is unsafe.
    env_kw = dict(resolve_scenarios(["safety_hw"])[0].env, duration=1.5)
    z = {}
    for start in ({}, {"start_speed": 0.1, "start_rate": 2.0}):
        env = gym.make("BallBeam-v0", disable_env_checker=True, **env_kw)
        agent = agents.make(
            "preview_vc_hw", context=AgentContext.from_env_config(env.unwrapped.config), safety=start
        )
        obs, _ = env.reset(seed=9000)
        agent.reset()
        while True:
            obs, _, terminated, truncated, info = env.step(agent.predict(obs)[0])
            assert info["safe"]
            if terminated or truncated:
                break
        z[bool(start)] = float(info["state"][0])
    assert z[False] > z[True] + 0.015


def test_a_residual_on_a_hw_preset_runs_behind_its_base_presets_filter(tmp_path):
    # A residual policy on a _hw preset is built for the rig as its base is: agents.load and the
    # evaluator put it behind the base preset's filter settings (the rig's start set); a plain
    # policy gets the generic filter; a mapping given to load overrides.
    pytest.importorskip("stable_baselines3")
    from agents.learned import base_safety_options
    from agents.safety import SafetyConfig
    from ballbeam_env.config import EnvConfig
    from ballbeam_eval.agent_specs import build_agent, parse_agent

    assert base_safety_options("preview_vc_hw") == {
        "start_speed": 0.02,
        "start_rate": 0.2,
        "rest_estimate": True,
    }
    assert base_safety_options("preview_lqr") == {}
    cfg = EnvConfig.from_kwargs(**resolve_scenarios(["safety_hw"])[0].env)
    generic = SafetyConfig()
    repo = Path(__file__).resolve().parent.parent
    for model, start in (("ars_vc_hw", (0.02, 0.2)), ("dagger", (generic.start_speed, generic.start_rate))):
        path = repo / "pretrained" / model
        if not (path / "run.json").is_file():
            pytest.skip(f"pretrained/{model} is not there")
        filt = build_agent(parse_agent(f"ppo:{path}"), cfg, safety=True)
        assert (filt.config.start_speed, filt.config.start_rate) == start
        loaded = agents.load(path, safety=True)
        assert (loaded.config.start_speed, loaded.config.start_rate) == start
    over = agents.load(repo / "pretrained" / "ars_vc_hw", safety={"start_speed": 0.1})
    assert (over.config.start_speed, over.config.start_rate) == (0.1, 0.2)
