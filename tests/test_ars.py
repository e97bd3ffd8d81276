"""ballbeam_train.ars (train.py --algo ars): config checks, the update rule, iteration 0 being the
classical agent, a tiny run that saves, reloads through agents.load and acts identically."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from train_cli import REPO, shipped_model, stops_in_the_first_seconds  # noqa: E402

import agents  # noqa: E402
import ballbeam_env  # noqa: E402
from agents.learned import LearnedAgent, make_base_agent  # noqa: E402
from ballbeam_env.params import ConfigError  # noqa: E402
from ballbeam_eval.agent_specs import _shipped_models, parse_agent  # noqa: E402
from ballbeam_train import cli as train  # noqa: E402
from ballbeam_train.ars import (  # noqa: E402
    RunningStats,
    ars_step,
    linear_actions,
    load_ars_config,
    parse_ars_config,
    run_ars,
)
from ballbeam_train.run import RunOptions  # noqa: E402

F32 = {"rtol": 1e-5, "atol": 1e-5}  # float32 inference


def tiny(**ars) -> dict:
    body = {
        "env_kwargs": {"duration": 0.3, "preview_points": 10, "plant": "friction"},
        "ballbeam": {
            "residual": {"agent": "preview_vc_hw", "scale": 1.0},
            "eval": {"episodes": 1, "seed": 9000, "duration": 0.5},
        },
        "ars": {
            "iterations": 2,
            "directions": 2,
            "top": 1,
            "episodes": 1,
            "eval_every": 1,
            "hardware": [{"z_std": 0.003}, {"z_std": 0.003, "input_delay_steps": 1}],
            **ars,
        },
    }
    return {"BallBeam-v0": body}


def write(tmp_path: Path, cfg: dict) -> Path:
    path = tmp_path / "ars.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


# ---------------------------------------------------------------------------- configs
def test_shipped_config_validates_and_selects_on_validation_seeds():
    cfg = load_ars_config(REPO / "configs" / "ars_vc_hw.yaml")
    assert cfg.train.ballbeam.residual.agent == "preview_vc_hw"
    ev = cfg.train.ballbeam.eval
    assert 9000 <= ev.seed and ev.seed + ev.episodes <= 10000
    assert len(cfg.configurations()) == len(cfg.ars.hardware) >= 2


@pytest.mark.parametrize(
    "change, message",
    [
        ({"ars": {"wat": 1}}, "unknown key(s) ['wat'] in ars"),
        ({"ars": {"top": 3}}, "ars.top = 3 exceeds ars.directions = 2"),
        ({"ars": {"noise": 0}}, "ars.noise"),
        ({"ars": {"directions": 0}}, "ars.directions"),
        ({"ars": {"hardware": [{"z_std": -1.0}]}}, "ars.hardware[0]"),
        ({"ballbeam": {"eval": {"episodes": 1, "seed": 1000}}}, "validation seeds 9000-9999"),
        ({"ballbeam": {"residual": None}}, "ballbeam.residual is required"),
        ({"ballbeam": {"residual": {"agent": "nobody"}}}, "'nobody' is not a classical agent preset"),
        ({"n_timesteps": 1000}, "n_timesteps is not an ARS setting"),
        ({"policy_kwargs": {"net_arch": [8]}}, "policy_kwargs is not an ARS setting"),
        ({"learning_rate": 1e-3}, "PPO's hyperparameters"),
    ],
)
def test_bad_configs_are_rejected_naming_the_key(change, message):
    data = tiny()
    body = data["BallBeam-v0"]
    for key, value in change.items():
        if key == "ars":
            body["ars"] = {**body["ars"], **value}
        elif key == "ballbeam":
            body["ballbeam"] = {**body["ballbeam"], **value}
            if value.get("residual", 0) is None:
                del body["ballbeam"]["residual"]
        else:
            body[key] = value
    with pytest.raises(ConfigError) as exc:
        parse_ars_config(data)
    assert message in str(exc.value)


# ---------------------------------------------------------------------------- the search
def test_ars_step_climbs_a_noisy_quadratic():
    rng = np.random.default_rng(0)
    target = np.linspace(-1.0, 1.0, 6)

    def ret(th: np.ndarray) -> np.ndarray:  # common random numbers: one noise draw for both signs
        return -np.sum((th - target) ** 2, axis=-1)

    theta = np.zeros(6)
    for _ in range(300):
        d = rng.standard_normal((8, 6))
        shift = rng.normal(0.0, 5.0)  # the episode's difficulty, shared by every run of the iteration
        theta, sigma = ars_step(
            theta, d, ret(theta + 0.03 * d) + shift, ret(theta - 0.03 * d) + shift, 4, 0.02
        )
        assert sigma > 0
    assert np.linalg.norm(theta - target) < 0.2 * np.linalg.norm(target)


def test_ars_step_keeps_the_top_directions_only():
    deltas = np.eye(3)
    r_plus, r_minus = np.array([1.0, 0.0, -5.0]), np.array([0.0, 2.0, -6.0])
    theta, sigma = ars_step(np.zeros(3), deltas, r_plus, r_minus, top=2, step_size=1.0)
    kept = np.array([1.0, 0.0, 0.0, 2.0])
    np.testing.assert_allclose(sigma, kept.std())
    np.testing.assert_allclose(theta, np.array([1.0, -2.0, 0.0]) / (2 * kept.std()))
    flat, _ = ars_step(np.ones(3), deltas, np.zeros(3), np.zeros(3), top=2, step_size=1.0)
    np.testing.assert_array_equal(flat, np.ones(3))  # no spread in the returns: no step


def test_running_stats_match_numpy():
    rng = np.random.default_rng(1)
    x = rng.normal(3.0, 2.0, (500, 4))
    st = RunningStats(4)
    st.add(x[:200])
    st.add(x[200:])
    nz = st.normalizer()
    np.testing.assert_allclose(nz.mean, x.mean(axis=0))
    np.testing.assert_allclose(nz.var, x.var(axis=0))
    np.testing.assert_allclose(linear_actions(x[:2], np.zeros((2, 5))), 0.0)


# ---------------------------------------------------------------------------- a tiny run
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ars")
    opts = RunOptions(algo="ars", config=write(tmp, tiny()), out=tmp / "run", seed=3, progress=False)
    return run_ars(opts)


def test_tiny_run_writes_its_folder_as_it_goes(tiny_run):
    out = tiny_run.out
    rec = json.loads((out / "run.json").read_text())
    assert rec["status"] == "finished" and rec["trainer"] == "ars" and rec["algo"] == "ppo"
    assert rec["residual"] == "preview_vc_hw" and rec["iterations_done"] == 2
    for name in ("model.json", "model.pt", "normalization.json", "best/model.json", "best/score.json"):
        assert (out / name).is_file(), name
    assert len((out / "iterations.csv").read_text().splitlines()) == 1 + 2
    assert len((out / "evaluations.csv").read_text().splitlines()) == 1 + 3  # iterations 0, 1, 2
    assert np.linalg.norm(tiny_run.theta) > 0  # the search moved


def test_an_update_to_non_finite_parameters_stops_the_run_as_diverged(tmp_path, monkeypatch, capsys):
    """The second (last) step makes the search's parameters NaN: the run stops there as PPO's does
    (exit code 3, run.json's status and reason, a line on stderr), before that policy is
    validated or written anywhere; best/ keeps the earlier best and there is no final model."""
    import csv

    from ballbeam_train import ars
    from ballbeam_train.callbacks import NON_FINITE

    real_step = ars.ars_step
    steps: list[int] = []

    def step(theta, *args):
        steps.append(len(steps))
        new, sigma = real_step(theta, *args)
        return (np.full_like(new, np.nan) if len(steps) == 2 else new), sigma

    monkeypatch.setattr(ars, "ars_step", step)
    out = tmp_path / "run"
    argv = ["--algo", "ars", "--config", str(write(tmp_path, tiny())), "--out", str(out), "--seed", "3"]
    assert train.main(argv) == 3
    err = capsys.readouterr().err
    assert f"training diverged: {NON_FINITE} after the update of iteration 2" in err
    assert f"no final model was saved, the best model is in {out / 'best'}" in err
    rec = json.loads((out / "run.json").read_text())
    assert rec["status"] == "diverged" and rec["iterations_done"] == 2 and "finished" not in rec
    assert rec["diverged"].startswith(f"{NON_FINITE} after the update of iteration 2 (timestep ")
    with (out / "evaluations.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["iteration"] for r in rows] == ["0", "1"]  # the NaN policy was never validated
    assert len((out / "iterations.csv").read_text().splitlines()) == 1 + 1
    score = json.loads((out / "best" / "score.json").read_text())
    assert rec["best"] == score and score["iteration"] == max(
        int(r["iteration"]) for r in rows if r["best"] == "1"
    )
    for name in ("model.json", "model.pt", "normalization.json"):
        assert not (out / name).exists(), name  # no final model (the last validated one removed)
    loaded = agents.load(out)  # best/
    assert all(bool(np.isfinite(p.detach().numpy()).all()) for p in loaded.model.parameters())
    assert np.isfinite(loaded.normalizer.mean).all() and np.isfinite(loaded.normalizer.var).all()


def test_loaded_model_acts_identically(tiny_run):
    mem = tiny_run.agent()
    loaded = agents.load(tiny_run.out / "model.json")
    assert isinstance(loaded, LearnedAgent) and loaded.base_agent is not None
    env = gym.make("BallBeam-v0", **{**loaded.env_kwargs, "duration": 1.0, "reference": "random"})
    obs, _ = env.reset(seed=9100)
    mem.reset(), loaded.reset()
    for k in range(60):
        a_mem, _ = mem.predict(obs, episode_start=np.array([k == 0]))
        a_load, _ = loaded.predict(obs, episode_start=np.array([k == 0]))
        np.testing.assert_allclose(a_load, a_mem, **F32)
        obs, *_ = env.step(a_mem)
    # and the training rollout's own numpy policy gives the same voltages as the agent
    iface, nz = tiny_run.iface, tiny_run.normalizer
    base = make_base_agent("preview_vc_hw", ballbeam_env.EnvConfig.from_kwargs(**loaded.env_kwargs))
    u_agent, _ = base.predict(obs, episode_start=np.array([True]))
    batch = obs[None, :]
    feats = iface.features(batch, np.asarray(u_agent).reshape(1))
    u_np = iface.volts(linear_actions(nz(feats), tiny_run.theta[None, :])[:, None], np.asarray(u_agent))
    loaded.reset()
    u_ag, _ = loaded.predict(obs, episode_start=np.array([True]))
    np.testing.assert_allclose(u_ag.reshape(1), u_np, **F32)


def test_iteration_zero_is_the_classical_agent(tiny_run):
    tiny_run_theta = tiny_run.theta.copy()
    try:
        tiny_run.theta = np.zeros_like(tiny_run_theta)
        agent = tiny_run.agent()
        env_kwargs = {**agent.env_kwargs, "duration": 1.0, "reference": "random"}
        env = gym.make("BallBeam-v0", **env_kwargs)
        base = make_base_agent("preview_vc_hw", env.unwrapped.config)
        obs, _ = env.reset(seed=9200)
        agent.reset(), base.reset()
        for k in range(80):
            a, _ = agent.predict(obs, episode_start=np.array([k == 0]))
            b, _ = base.predict(obs, episode_start=np.array([k == 0]))
            np.testing.assert_allclose(a, np.clip(b, -10.0, 10.0), rtol=1e-6, atol=1e-6)
            obs, *_ = env.step(a)
    finally:
        tiny_run.theta = tiny_run_theta


def test_cli_runs_and_the_leaderboard_finds_a_shipped_copy(tmp_path, capsys):
    cfg = write(tmp_path, tiny(iterations=1))
    argv = ["--algo", "ars", "--config", str(cfg), "--out", str(tmp_path / "run"), "--seed", "1"]
    assert train.main(argv) == 0
    head = (tmp_path / "run" / "config.yaml").read_text().splitlines()[0]
    assert head == "# resolved config of this run (ars, seed 1); the command is in run.json"
    capsys.readouterr()
    assert train.main(argv) == 2  # the folder holds this run: refused without --force
    err = capsys.readouterr().err
    assert "pass --force" in err and "--resume" not in err  # an ARS run is not resumable
    assert train.main([*argv, "--timesteps", "10", "--force"]) == 2  # not an ARS option
    shipped = tmp_path / "pretrained" / "ars_tiny"
    shipped.mkdir(parents=True)
    for name in ("model.json", "model.pt", "normalization.json"):
        (shipped / name).write_bytes((tmp_path / "run" / "best" / name).read_bytes())
    (shipped / "run.json").write_bytes((tmp_path / "run" / "run.json").read_bytes())
    (spec,) = _shipped_models(tmp_path / "pretrained")
    assert spec.startswith("ppo:") and spec.endswith("ars_tiny")
    assert parse_agent(spec).kind == "ppo"


@pytest.mark.parametrize("name", ["ars_vc_hw", "ars_vc_hist_hw"])
def test_the_shipped_model_loads_and_acts(name):
    agent, meta, path = shipped_model(name)
    assert meta["trainer"] == "ars" and meta["exported"]["model"] == "best"
    ev = yaml.safe_load((path / "config.yaml").read_text())["BallBeam-v0"]["ballbeam"]["eval"]
    assert 9000 <= ev["seed"] and ev["seed"] + ev["episodes"] <= 10000  # selected on validation seeds
    assert not stops_in_the_first_seconds(agent)  # survives the course's start


# ---------------------------------------------------------------------------- history features
def tiny_history(on: str = "voltage") -> dict:
    cfg = tiny()
    bb = cfg["BallBeam-v0"]["ballbeam"]
    bb["residual"].update({"deadband": 0.45} if on == "voltage" else {"acts_on": on})
    cfg["BallBeam-v0"]["env_kwargs"]["plant_params"] = {"u_deadzone": 0.453}  # a voltage stage that matters
    bb["features"] = {
        "history": {"signals": ["z", "dtheta", "u_prev", "u_agent"], "lags": [2, 5], "lowpass": [3]}
    }
    return cfg


@pytest.fixture(scope="module", params=["voltage", "command", "command-mlp"])
def history_run(request, tmp_path_factory):
    """A tiny run with history features: a voltage residual with a deadband, a command residual,
    a command residual of a tanh MLP."""
    tmp = tmp_path_factory.mktemp("ars_hist")
    data = tiny_history(request.param.split("-")[0])
    if request.param.endswith("mlp"):
        data["BallBeam-v0"]["ars"]["hidden"] = [4]
    cfg = write(tmp, data)
    return run_ars(RunOptions(algo="ars", config=cfg, out=tmp / "run", seed=4, progress=False))


def test_history_run_saves_reloads_and_acts_identically(history_run):
    rec = json.loads((history_run.out / "run.json").read_text())
    model = json.loads((history_run.out / "model.json").read_text())
    assert model["policy_kwargs"]["net_arch"]["pi"] == list(history_run.cfg.ars.hidden)
    assert rec["interface"]["history"]["lags"] == [2, 5]
    if history_run.iface.residual_on == "voltage":
        assert rec["interface"]["residual_deadband"] == 0.45
    else:
        assert rec["interface"]["residual_on"] == "command"
    mem = history_run.agent()
    loaded = agents.load(history_run.out / "model.json")
    assert loaded.interface == mem.interface and loaded.interface.history is not None
    env = gym.make("BallBeam-v0", **{**loaded.env_kwargs, "duration": 1.0, "reference": "random"})
    for seed in (9100, 9101):  # two episodes: the memory is reset at the second one's start
        obs, _ = env.reset(seed=seed)
        for k in range(60):
            a_mem, _ = mem.predict(obs, episode_start=np.array([k == 0]))
            a_load, _ = loaded.predict(obs, episode_start=np.array([k == 0]))
            np.testing.assert_allclose(a_load, a_mem, **F32)
            obs, *_ = env.step(a_mem)


def test_history_rollout_scores_as_the_loaded_agent(history_run):
    """The trainer's numpy rollout and the saved agent run the same policy, memory included."""
    from ballbeam_train.ars import ResidualRollout

    loaded = agents.load(history_run.out / "model.json")
    kw = {**loaded.env_kwargs, "duration": 1.0}
    ro = ResidualRollout(kw, 1, history_run.iface, "preview_vc_hw", 10.0, history_run.shape)
    (score,), _ = ro.run(history_run.theta[None, :], history_run.normalizer, [9300])
    ro.close()
    env = gym.make("BallBeam-v0", **kw)
    obs, _ = env.reset(seed=9300)
    loaded.reset()
    done, k = False, 0
    while not done:
        act, _ = loaded.predict(obs, episode_start=np.array([k == 0]))
        obs, _, term, trunc, info = env.step(act)
        done, k = term or trunc, k + 1
    assert info["episode_cost"]["total"] == pytest.approx(score, rel=1e-4)


def test_history_is_refused_by_the_trainers_that_keep_no_memory(tmp_path, capsys):
    cfg = tiny_history()["BallBeam-v0"]
    del cfg["ars"]
    body = {**cfg, "n_timesteps": 64, "n_envs": 2}
    path = write(tmp_path, {"BallBeam-v0": body})
    argv = ["--algo", "ppo", "--config", str(path), "--out", str(tmp_path / "run")]
    assert train.main(argv) == 2
    assert "ballbeam.features.history: --algo ppo does not keep" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_zero_command_residual_is_its_agent(history_run):
    if history_run.iface.residual_on != "command":
        pytest.skip("a deadband changes the agent's voltages below it")
    theta = history_run.theta.copy()
    try:
        history_run.theta = history_run.shape.initial(np.random.default_rng(5))  # output layer 0
        agent = history_run.agent()
        env = gym.make("BallBeam-v0", **{**agent.env_kwargs, "duration": 1.0, "reference": "random"})
        base = make_base_agent("preview_vc_hw", env.unwrapped.config)
        obs, _ = env.reset(seed=9201)
        agent.reset(), base.reset()
        pulses = silent = 0
        for k in range(100):
            a, _ = agent.predict(obs, episode_start=np.array([k == 0]))
            b, _ = base.predict(obs, episode_start=np.array([k == 0]))
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
            pulses += int(abs(float(b[0])) > 0.7)
            silent += int(float(b[0]) == 0.0)
            obs, *_ = env.step(a)
        assert pulses > 0 and silent > 0  # the deadzone stage was exercised
    finally:
        history_run.theta = theta


def test_policy_shape_matches_the_saved_mlp():
    """The search's numpy forward pass is the saved PPO policy's deterministic action."""
    import torch
    from stable_baselines3.common.policies import ActorCriticPolicy

    from ballbeam_train.ars import PolicyShape, set_policy

    shape = PolicyShape(5, (3, 2))
    assert shape.n_params == (3 * 5 + 3) + (2 * 3 + 2) + (2 + 1)
    rng = np.random.default_rng(2)
    theta = rng.normal(size=shape.n_params)
    space = gym.spaces.Box(-np.inf, np.inf, (5,), np.float32)
    policy = ActorCriticPolicy(
        space, gym.spaces.Box(-1, 1, (1,), np.float32), lambda _: 0.0, **shape.policy_kwargs()
    )
    set_policy(policy, theta, shape)
    x = rng.normal(size=(7, 5)).astype(np.float32)
    with torch.no_grad():
        a, _ = policy.predict(x, deterministic=True)
    np.testing.assert_allclose(a[:, 0], shape.actions(x, np.tile(theta, (7, 1))), **F32)
    init = shape.initial(np.random.default_rng(0))
    np.testing.assert_array_equal(shape.actions(x, np.tile(init, (7, 1))), 0.0)  # starts at its agent


def test_bad_hidden_is_rejected_naming_the_key():
    for bad in ([0], [300], [2.5], "8"):
        with pytest.raises(
            ConfigError, match=r"ars.hidden must be a list of layer sizes, integers in \[1, 256\]"
        ):
            parse_ars_config(tiny(hidden=bad))
