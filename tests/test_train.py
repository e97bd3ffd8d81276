"""train.py and ballbeam_train: configs, tiny training runs, reload, resume and every bad input."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import yaml

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from train_cli import REPO, shipped_model, stops_in_the_first_seconds, train_argv  # noqa: E402

import agents  # noqa: E402
import ballbeam_env  # noqa: E402, F401
from agents.features import LayoutError  # noqa: E402
from agents.learned import LearnedAgent, ModelFileError  # noqa: E402
from ballbeam_env.params import ConfigError  # noqa: E402
from ballbeam_train import cli as train  # noqa: E402
from ballbeam_train.config import load_config, parse_config  # noqa: E402
from ballbeam_train.envs import TrainingWrapper, make_interface  # noqa: E402
from ballbeam_train.evaluation import course_scores  # noqa: E402

EVAL = {"freq": 10**9, "episodes": 1, "seed": 9000, "duration": 2.0}  # smoke tests: one short run
# What float32 inference can promise: a batch and a single observation (or a saved and an
# in-memory policy) may run different BLAS kernels, whose sums differ in the last bits (1.9e-7
# relative was seen across batch sizes); through a few layers and the 10 V scale, 1e-5 V bounds it.
F32 = {"rtol": 1e-5, "atol": 1e-5}


def tiny(algo: str, **extra) -> dict:
    body = {
        "n_timesteps": 256,
        "n_envs": 2,
        "policy_kwargs": {"net_arch": [16] if algo == "ppo" else {"pi": [16], "qf": [16]}},
        "env_kwargs": {"duration": 1.0, "termination_penalty": 1.0, "preview_points": 10},
        "ballbeam": {"reward_scale": 100.0, "eval": dict(EVAL), "checkpoint_freq": 64},
    }
    if algo == "ppo":
        body.update(n_steps=64, batch_size=64, n_epochs=1)
    else:
        body.update(learning_starts=32, batch_size=32, buffer_size=2000, train_freq=8, gradient_steps=1)
    body.update(extra)
    return {"BallBeam-v0": body}


def write(tmp_path: Path, name: str, data) -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return p


def run(tmp_path, algo="ppo", out="run", *extra, cfg=None):
    path = write(tmp_path, f"{algo}.yaml", cfg if cfg is not None else tiny(algo))
    return train.main(train_argv(path, tmp_path / out, *extra, algo=algo))


# ---------------------------------------------------------------------------- configs
def test_shipped_configs_validate():
    shipped = (
        ("ppo", "ppo"),
        ("ppo", "ppo_residual"),
        ("ppo", "ppo_residual_hw"),
        ("ppo", "ppo_residual_vc_hw"),
        ("ppo", "ppo_residual_vc_mix_hw"),
        ("sac", "sac"),
        ("sac", "sac_residual_vc_hw"),
        ("td3", "td3"),
        ("td3", "td3_residual_vc_hw"),
    )
    for algo, name in shipped:
        cfg = load_config(REPO / "configs" / f"{name}.yaml", algo)
        assert cfg.algo == algo and cfg.n_timesteps > 0
        assert cfg.ballbeam.eval.duration == 90.0  # the course's runs
        again = parse_config(cfg.to_yaml_dict(), algo)  # the resolved form reads back the same
        assert again.digest() == cfg.digest()


@pytest.mark.parametrize(
    "patch, match",
    [
        ({"n_stepz": 64}, r"unknown key\(s\) \['n_stepz'\]"),
        ({"ballbeam": {"reward_scal": 1.0}}, r"unknown key\(s\) \['reward_scal'\] in ballbeam"),
        ({"policy_kwargs": {"net_arch": [16], "activaton_fn": "tanh"}}, r"activaton_fn"),
        ({"n_steps": "64"}, r"n_steps must be an integer"),
        ({"gamma": 1.5}, r"gamma = 1.5 is out of range"),
        ({"learning_rate": "lambda x: x"}, r"learning_rate.*lin_<number>"),
        ({"policy_kwargs": "dict(net_arch=[64])"}, r"policy_kwargs must be a mapping"),
        ({"policy_kwargs": {"activation_fn": "nn.ReLU"}}, r"activation_fn = 'nn.ReLU'; allowed names"),
        ({"normalize": "{'norm_obs': True}"}, r"normalize must be a mapping"),
        (
            {"env_kwargs": {"duration": 1.0, "observaton": "state"}},
            r"env_kwargs: unknown key\(s\) \['observaton'\] in the BallBeam-v0 options",
        ),
        ({"ballbeam": {"start": {"course": 0.8, "tester": 0.5}}}, r"course \+ tester"),
        ({"batch_size": 1000}, r"batch_size = 1000 exceeds"),
    ],
)
def test_bad_configs_are_rejected(patch, match):
    data = tiny("ppo")
    data["BallBeam-v0"].update(patch)
    with pytest.raises(ConfigError, match=match):
        parse_config(data, "ppo")


def test_config_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="malformed YAML"):
        load_config(write(tmp_path, "bad.yaml", "BallBeam-v0: {n_steps: [1, 2\n"), "ppo")
    with pytest.raises(ConfigError, match="top level"):
        parse_config({"CartPole-v1": {}}, "ppo")
    with pytest.raises(ConfigError, match="noise_type"):
        parse_config({"BallBeam-v0": {"noise_type": "normal"}}, "ppo")
    # schedules and YAML 1.1 scientific notation are numbers, not code
    cfg = parse_config(yaml.safe_load("BallBeam-v0: {n_timesteps: 1e5, learning_rate: lin_3e-4}"), "ppo")
    assert cfg.n_timesteps == 100_000 and cfg.hyperparams["learning_rate"] == "lin_0.0003"


def test_bad_config_through_main(tmp_path, capsys):
    data = tiny("ppo")
    data["BallBeam-v0"]["clip_rnage"] = 0.1
    assert run(tmp_path, "ppo", "r", cfg=data) == 2
    assert "clip_rnage" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # nothing written for a rejected config


# ---------------------------------------------------------------------------- the training env
def test_training_wrapper_features_and_starts():
    cfg = parse_config(tiny("ppo"), "ppo")
    iface = make_interface(cfg)
    env = TrainingWrapper(
        gym.make("BallBeam-v0", duration=1.0, preview_points=10), iface, cfg.ballbeam.start, 100.0
    )
    x0s = []
    for i in range(30):
        obs, info = env.reset(seed=i)
        assert obs.shape == (iface.size,) and np.all(np.isfinite(obs))
        x0s.append(tuple(env.unwrapped.backend.state))
    course = sum(abs(x[2] - math.radians(-55)) < 1e-9 and x[0] == 0 for x in x0s)
    assert 0 < course < 30  # a mixture of the course's start and others
    obs, r, *_ = env.step(np.array([1.0], np.float32))  # +1 is +10 V
    assert env.unwrapped._u == pytest.approx(10.0)
    obs, info = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs, again)  # seeded starts


# ---------------------------------------------------------------------------- tiny runs
def test_ppo_train_load_evaluate_resume(tmp_path):
    assert run(tmp_path, "ppo", "ppo-0") == 0
    out = tmp_path / "ppo-0"
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "finished" and meta["timesteps"] >= 256 and meta["seed"] == 0
    for f in (
        "config.yaml",
        "model.json",
        "model.pt",
        "normalization.json",
        "best/model.json",
        "best/model.pt",
        "evaluations.csv",
        "checkpoint/model.json",
        "checkpoint/model.pt",
        "checkpoint/vecnormalize.json",
        "checkpoint/state.json",
    ):
        assert (out / f).is_file(), f
    assert not list(out.rglob("*.zip")) and not list(out.rglob("*.pkl"))  # no pickles anywhere
    assert "--out" in meta["command"] and meta["versions"]["stable_baselines3"]
    assert list((out / "tb").rglob("events.out.tfevents.*"))

    agent = agents.load(out)
    assert isinstance(agent, LearnedAgent) and agent.algo == "ppo"
    assert agent.env_kwargs["preview_points"] == 10 and "duration" not in agent.env_kwargs
    env = gym.make("BallBeam-v0", **{**agent.env_kwargs, "reference": "sine", "duration": 1.0})
    obs, _ = env.reset(seed=0)
    act, state = agent.predict(obs, deterministic=True)
    assert act.shape == (1,) and abs(act[0]) <= 10.0 and state is None
    batch, _ = agent.predict(np.stack([obs, obs]), episode_start=np.array([True, True]))
    assert batch.shape == (2, 1)
    np.testing.assert_allclose(batch[0], act, **F32)
    with pytest.raises(LayoutError, match="preview_points=10"):
        agent.predict(np.zeros(49))  # the default layout (40 preview points) is not this policy's
    res = course_scores(agent, agent.env_kwargs, [1], duration=1.0)
    assert set(res[0]) >= {"tracking", "energy", "safety", "total"}

    # resume: a complete run stays as it is; a larger budget continues from the checkpoint
    assert run(tmp_path, "ppo", "ppo-0", "--resume") == 0
    assert run(tmp_path, "ppo", "ppo-0", "--timesteps", "384") == 2  # exists: --resume or --force
    assert run(tmp_path, "ppo", "ppo-0", "--resume", "--timesteps", "384") == 0
    meta = json.loads((out / "run.json").read_text())
    assert meta["timesteps"] >= 384 and meta["status"] == "finished" and len(meta["resumed"]) == 2


def test_ppo_resume_after_interrupt(tmp_path, monkeypatch):
    from ballbeam_train import callbacks

    orig = callbacks.CheckpointCallback._on_step

    def interrupt(self):
        if self.num_timesteps >= 160:
            raise KeyboardInterrupt
        return orig(self)

    monkeypatch.setattr(callbacks.CheckpointCallback, "_on_step", interrupt)
    assert run(tmp_path, "ppo", "r") == 130
    meta = json.loads((tmp_path / "r" / "run.json").read_text())
    assert meta["status"] == "interrupted" and meta["checkpoint_timesteps"] >= 160
    monkeypatch.setattr(callbacks.CheckpointCallback, "_on_step", orig)
    assert run(tmp_path, "ppo", "r") == 2  # the run exists: --resume or --force needed
    assert run(tmp_path, "ppo", "r", "--resume") == 0
    meta = json.loads((tmp_path / "r" / "run.json").read_text())
    assert meta["status"] == "finished" and meta["timesteps"] >= 256 and len(meta["resumed"]) == 1
    assert agents.load(tmp_path / "r").algo == "ppo"


def test_sac_train_load(tmp_path):
    assert run(tmp_path, "sac", "sac-0") == 0
    agent = agents.load(tmp_path / "sac-0")
    assert agent.algo == "sac"
    assert agents.load(f"sac:{tmp_path / 'sac-0'}").algo == "sac"
    env = gym.make("BallBeam-v0", **{**agent.env_kwargs, "duration": 1.0})
    obs, _ = env.reset(seed=0)
    act, _ = agent.predict(obs)
    assert act.shape == (1,) and np.isfinite(act).all()
    assert run(tmp_path, "sac", "sac-0", "--resume", "--timesteps", "320") == 0  # replay buffer reloaded
    assert json.loads((tmp_path / "sac-0" / "run.json").read_text())["timesteps"] >= 320
    with pytest.raises(ModelFileError, match=r"holds a SAC model, not PPO"):
        agents.load(f"ppo:{tmp_path / 'sac-0'}")
    with pytest.raises(ModelFileError, match=r"holds a SAC model, not TD3"):
        agents.load(tmp_path / "sac-0", algo="td3")


def test_evaluate_py_runs_a_trained_agent(tmp_path):
    evaluate = pytest.importorskip("ballbeam_eval.cli")
    assert run(tmp_path, "ppo", "ppo-0") == 0
    out = tmp_path / "ppo-0"
    rc = evaluate.main(
        [
            "--agents",
            f"ppo:{out}",
            "--scenarios",
            "sine",
            "--duration",
            "1",
            "--db",
            str(tmp_path / "lb.sqlite"),
            "--json",
            str(tmp_path / "runs.json"),
            "--no-plots",
            "--jobs",
            "0",
            "--no-progress",
            "--safety-filter",
            "off",
        ]
    )
    assert rc == 0
    rows = json.loads((tmp_path / "runs.json").read_text())
    assert rows and all(r["scenario"] == "sine" for r in rows)
    assert all(math.isfinite(r["total"]) or r["total"] is None or r["total"] == math.inf for r in rows)


# ---------------------------------------------------------------------------- bad input
def test_out_holding_a_different_run_is_refused(tmp_path, capsys):
    assert run(tmp_path, "ppo", "r") == 0
    before = (tmp_path / "r" / "model.pt").read_bytes()
    assert run(tmp_path, "ppo", "r", "--seed", "1") == 2
    assert "holds a different run" in capsys.readouterr().err
    assert (tmp_path / "r" / "model.pt").read_bytes() == before  # nothing lost
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    assert run(tmp_path, "ppo", "other") == 2
    assert "holds no train.py run" in capsys.readouterr().err
    assert run(tmp_path, "ppo", "r", "--seed", "1", "--force") == 0
    assert json.loads((tmp_path / "r" / "run.json").read_text())["seed"] == 1
    assert run(tmp_path, "ppo", "missing", "--resume") == 2


def test_foreign_or_corrupt_model_files(tmp_path):
    assert run(tmp_path, "ppo", "r") == 0
    out = tmp_path / "r"
    with pytest.raises(ModelFileError, match=r"holds a PPO model, not SAC"):
        agents.load(out, algo="sac")
    meta = json.loads((out / "run.json").read_text())
    # a run record that claims another observation layout than the model was trained on
    bad = {**meta, "interface": {**meta["interface"], "preview_points": 40}}
    (out / "run.json").write_text(json.dumps(bad))
    with pytest.raises(ModelFileError, match=r"env_kwargs give observations of size 19, the interface 49"):
        agents.load(out)
    bad["env_kwargs"] = {**meta["env_kwargs"], "preview_points": 40}
    (out / "run.json").write_text(json.dumps(bad))
    with pytest.raises(ModelFileError, match=r"takes \d+ inputs.*40 preview points"):
        agents.load(out)
    (out / "run.json").write_text(json.dumps({**meta, "algo": "sac"}))
    with pytest.raises(ModelFileError, match=r"holds a PPO model but its run.s run.json records SAC"):
        agents.load(out)
    (out / "run.json").write_text(json.dumps(meta))
    (out / "best" / "model.pt").write_bytes(b"not torch")
    with pytest.raises(ModelFileError, match="cannot read the weights"):
        agents.load(out)
    (out / "best" / "model.json").write_bytes(b"\xff\xfe{")
    with pytest.raises(ModelFileError, match="not UTF-8"):
        agents.load(out)
    (out / "best" / "model.json").write_text("[1, 2]")
    with pytest.raises(ModelFileError, match="must hold a JSON object"):
        agents.load(out)
    (out / "run.json").write_text("[]")
    with pytest.raises(ModelFileError, match="must hold a JSON object"):
        agents.load(out / "model.json")
    with pytest.raises(ModelFileError, match="no such model"):
        agents.load(tmp_path / "nothing")


def test_nan_loss_stops_with_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    import torch
    from stable_baselines3 import PPO

    orig = PPO.train
    calls = {"n": 0}

    def poisoned(self):
        orig(self)
        calls["n"] += 1
        if calls["n"] >= 2:
            with torch.no_grad():
                for p in self.policy.parameters():
                    p.fill_(float("nan"))

    monkeypatch.setattr(PPO, "train", poisoned)
    assert run(tmp_path, "ppo", "r") == 3
    assert "diverged" in capsys.readouterr().err
    out = tmp_path / "r"
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "diverged" and meta["checkpoint_timesteps"] > 0
    assert not (out / "model.json").exists()  # no final model from a diverged run
    from agents.model_file import load_policy

    policy, record = load_policy(out / "checkpoint")
    assert record.num_timesteps == meta["checkpoint_timesteps"]
    assert all(torch.isfinite(p).all() for p in policy.parameters())


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_nan_parameters_within_an_update_stop_as_diverged(tmp_path, monkeypatch, capsys, algo):
    """An optimizer step makes its parameters NaN (PPO's first; SAC's third, the actor's after
    the entropy coefficient's and the critic's): torch's Normal refuses them (a
    ValueError) at PPO's next minibatch or SAC's next gradient step of the same update, before
    DivergenceGuard looks (after the update). The
    run ends as diverged (exit 3, the reason in run.json) all the same; a ValueError with finite
    parameters is a defect and surfaces."""
    import torch

    orig = torch.optim.Adam.step
    calls = {"n": 0}
    nth = 1 if algo == "ppo" else 3

    def poisoned(self, *args, **kwargs):
        loss = orig(self, *args, **kwargs)
        calls["n"] += 1
        if calls["n"] == nth:
            with torch.no_grad():
                for group in self.param_groups:
                    for p in group["params"]:
                        p.fill_(float("nan"))
        return loss

    monkeypatch.setattr(torch.optim.Adam, "step", poisoned)
    cfg = tiny(algo) if algo == "ppo" else tiny(algo, gradient_steps=2)
    assert run(tmp_path, algo, "r", cfg=cfg) == 3
    meta = json.loads((tmp_path / "r" / "run.json").read_text())
    assert meta["status"] == "diverged"
    assert re.fullmatch(
        r"non-finite policy parameters at timestep \d+ \(Expected parameter .*\)", meta["diverged"]
    )
    assert f"training diverged: {meta['diverged']}" in capsys.readouterr().err
    assert not (tmp_path / "r" / "model.json").exists()

    def defect(self, *args, **kwargs):
        raise ValueError("a defect of the code")

    monkeypatch.setattr(torch.optim.Adam, "step", defect)
    with pytest.raises(ValueError, match="a defect of the code"):
        run(tmp_path, algo, "d", cfg=cfg)


def test_native_vector_env_training(tmp_path):
    pytest.importorskip("ballbeam_train.sb3")
    from ballbeam_train.native import StartStateVectorEnv

    cfg = tiny("ppo")
    cfg["BallBeam-v0"]["n_envs"] = 4
    cfg["BallBeam-v0"]["n_steps"] = 32
    path = write(tmp_path, "ppo.yaml", cfg)
    assert train.main(train_argv(path, tmp_path / "n", vec="native")) == 0
    agent = agents.load(tmp_path / "n")
    assert agent.algo == "ppo" and agent.interface.size == make_interface(parse_config(cfg, "ppo")).size
    # the start-state distribution reaches the native env's resets
    venv = StartStateVectorEnv(num_envs=64, start=parse_config(cfg, "ppo").ballbeam.start, duration=1.0)
    _, info = venv.reset(seed=0)
    theta = np.asarray(info["state"])[:, 2]
    assert 0 < np.sum(np.isclose(theta, math.radians(-55))) < 64


def test_export_makes_a_small_loadable_folder(tmp_path):
    from ballbeam_train.export import main as export_main

    assert run(tmp_path, "ppo", "r") == 0
    dest = tmp_path / "pre"
    assert export_main([str(tmp_path / "r"), str(dest)]) == 0
    assert sorted(p.name for p in dest.iterdir()) == sorted(
        [
            "model.json",
            "model.pt",
            "normalization.json",
            "run.json",
            "config.yaml",
            "evaluations.csv",
            "score.json",
        ]
    )
    agent = agents.load(dest)
    assert agent.meta["exported"]["model"] == "best"
    assert export_main([str(tmp_path / "r"), str(dest)]) == 2  # not empty: refused without --force


def test_export_of_a_run_without_best_points_to_final(tmp_path, capsys):
    from ballbeam_train.export import main as export_main

    assert run(tmp_path, "ppo", "r") == 0
    shutil.rmtree(tmp_path / "r" / "best")  # no validation saved a best model (e.g. all diverged)
    assert export_main([str(tmp_path / "r"), str(tmp_path / "pre")]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'r'} has no best/ folder" in err and "use --final" in err
    assert not (tmp_path / "pre").exists()
    assert export_main([str(tmp_path / "r"), str(tmp_path / "pre"), "--final"]) == 0


@pytest.mark.parametrize("argv", [["--help"], ["optimize", "--help"]])
def test_help_shows_only_real_defaults(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        train.main(argv)
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert exc.value.code == 0 and "(default: None)" not in out
    assert "(default: False)" not in out  # an on/off flag says nothing of its default
    assert "(default: 0)" in out  # --seed: a default that is a value is still shown
    if argv == ["--help"]:
        assert "hyperparameter YAML (default configs/ALGO.yaml) --seed" in out


@pytest.mark.parametrize("name", ["ppo", "ppo_residual", "dagger", "ppo_residual_hw"])
def test_pretrained_models_load_and_act(name):
    agent, meta, _ = shipped_model(name)
    assert meta["status"] == "finished" and meta["exported"]["model"] == "best"
    assert not stops_in_the_first_seconds(agent, episode_start=False)  # survives the course's start


def test_residual_policy_on_a_classical_agent(tmp_path, capsys):
    assert run(tmp_path, "ppo", "bad", "--residual", "no_such_agent") == 2
    assert "available" in capsys.readouterr().err
    assert run(tmp_path, "ppo", "res", "--residual", "lqr", "--residual-scale", "0.5") == 0
    agent = agents.load(tmp_path / "res")
    assert agent.base_agent is not None and agent.interface.residual_scale == 0.5
    env = gym.make("BallBeam-v0", **{**agent.env_kwargs, "duration": 1.0})
    obs, _ = env.reset(seed=0)
    base, _ = agent.base_agent.predict(obs, episode_start=np.array([True]))
    act, _ = agent.predict(obs, episode_start=np.array([True]))
    assert abs(float(act[0]) - float(base[0])) <= 0.5 + 1e-5  # a bounded correction


def test_velocity_error_and_action_scale(tmp_path):
    feats = {"velocity_error": True, "action_scale": 2.0}
    base = tiny("ppo")
    cfg = tiny("ppo")
    cfg["BallBeam-v0"]["ballbeam"]["features"] = feats
    old, new = make_interface(parse_config(base, "ppo")), make_interface(parse_config(cfg, "ppo"))
    assert new.size == old.size and new.action_bound == pytest.approx(5.0) and old.action_bound == 1.0
    # a config without the new options keeps its digest (older runs still resume)
    assert (
        "velocity_error"
        not in parse_config(base, "ppo").to_yaml_dict()["BallBeam-v0"]["ballbeam"]["features"]
    )
    obs = np.random.default_rng(0).normal(size=(3, old.obs.size))
    s = old.obs.n_state
    np.testing.assert_allclose(new.features(obs)[:, s + 1], obs[:, 1] - obs[:, s + 1], rtol=1e-6)
    np.testing.assert_allclose(old.features(obs)[:, s + 1], obs[:, s + 1], rtol=1e-6)
    # one unit of action is 2 V; the full voltage range stays reachable and clipped at u_max
    np.testing.assert_allclose(new.volts(np.array([[0.5], [5.0], [-9.0]])), [1.0, 10.0, -10.0])
    np.testing.assert_allclose(old.volts(np.array([[0.5], [5.0]])), [5.0, 10.0])
    bad = tiny("ppo")
    bad["BallBeam-v0"]["ballbeam"]["features"] = {"action_scale": 20.0}
    with pytest.raises(ConfigError, match="action_scale"):
        make_interface(parse_config(bad, "ppo"))
    # trained and reloaded: the run records both, the loaded agent applies them
    path = write(tmp_path, "ppo.yaml", cfg)
    assert train.main(train_argv(path, tmp_path / "v", vec="native")) == 0
    desc = json.loads((tmp_path / "v" / "run.json").read_text())["interface"]
    assert desc["velocity_error"] is True and desc["action_scale"] == 2.0
    agent = agents.load(tmp_path / "v")
    assert agent.interface == new
    u, _ = agent.predict(np.zeros(old.obs.size, np.float32))
    assert abs(float(u[0])) <= 10.0


# ---------------------------------------------------------------------------- issue 14 item 8
def test_yaml_that_is_not_utf8_or_repeats_a_key_is_rejected(tmp_path, capsys):
    text = yaml.safe_dump(tiny("ppo"))
    latin = write(tmp_path, "latin.yaml", "x")
    latin.write_bytes(("# r\xe9glage\n" + text).encode("latin-1"))
    with pytest.raises(ConfigError, match=r"latin.yaml is not UTF-8 text \(byte 0xe9"):
        load_config(latin, "ppo")
    dup = write(tmp_path, "dup.yaml", "BallBeam-v0:\n  n_steps: 64\n  n_envs: 2\n  n_steps: 128\n")
    with pytest.raises(ConfigError, match=r"duplicate key 'n_steps' \(line 4; first on line 2\)"):
        load_config(dup, "ppo")
    nested = write(tmp_path, "nested.yaml", "BallBeam-v0:\n  ballbeam:\n    eval: {freq: 1, freq: 2}\n")
    with pytest.raises(ConfigError, match=r"duplicate key 'freq'"):
        load_config(nested, "ppo")
    for path in (latin, dup):  # through train.py: exit 2, a message, nothing written
        argv = ["--config", str(path), "--out", str(tmp_path / "r"), "--no-progress"]
        assert train.main(argv) == 2
        assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    "flags, match",
    [
        (["--seed", "-1"], r"--seed -1; allowed an integer in \[0, 4294967295\]"),
        (["--seed", str(2**32)], r"--seed 4294967296"),
        (["--device", "junk"], r"--device 'junk' is not a torch device"),
        (["--eval-freq", "0"], r"--eval-freq 0: ballbeam.eval.freq = 0 is out of range"),
        (["--eval-episodes", "-3"], r"--eval-episodes -3: ballbeam.eval.episodes = -3 is out of range"),
        (["--threads", "0"], r"--threads 0"),
    ],
)
def test_bad_flags_are_rejected_before_anything_is_written(tmp_path, capsys, flags, match):
    assert run(tmp_path, "ppo", "r", *flags) == 2
    assert re.search(match, capsys.readouterr().err)
    assert not (tmp_path / "r").exists()


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("finished")
    assert run(root, "ppo", "r") == 0
    return root


def _copy_run(finished_run, tmp_path) -> Path:
    shutil.copy2(finished_run / "ppo.yaml", tmp_path / "ppo.yaml")
    shutil.copytree(finished_run / "r", tmp_path / "r")
    return tmp_path / "r"


def _resume(tmp_path, *extra) -> int:
    argv = train_argv(tmp_path / "ppo.yaml", tmp_path / "r", "--resume", "--timesteps", "384", *extra)
    return train.main(argv)


def _drop_stat(path: Path, *keys: str) -> None:
    """Remove ``keys`` from the observation statistics of a checkpoint's ``vecnormalize.json``."""
    data = json.loads(path.read_text())
    for key in keys:
        del data["obs_rms"][key]
    path.write_text(json.dumps(data))


@pytest.mark.parametrize(
    "damage, match",
    [
        (
            lambda r: (r / "checkpoint" / "model.pt").write_bytes(b"\x00garbage"),
            r"model.pt: cannot read the weights",
        ),
        (lambda r: (r / "checkpoint" / "model.json").write_text("{"), r"model.json is corrupt \(not JSON"),
        (lambda r: (r / "checkpoint" / "model.json").unlink(), r"no checkpoint \(checkpoint/model.json\)"),
        (lambda r: (r / "checkpoint" / "state.json").write_text("[1, 2"), r"state.json is corrupt"),
        (lambda r: (r / "checkpoint" / "state.json").write_text('{"timesteps": -5}'), r"timesteps must be"),
        (
            lambda r: (r / "checkpoint" / "vecnormalize.json").write_text('{"obs_rms": 1}'),
            r"vecnormalize.json: malformed normalisation state: missing obs_rms, ret_rms$",
        ),
        (
            lambda r: _drop_stat(r / "checkpoint" / "vecnormalize.json", "var", "count"),
            r"vecnormalize.json: malformed normalisation state: missing obs_rms.var, obs_rms.count$",
        ),
        (lambda r: (r / "run.json").write_text("[1, 2, 3]"), r"run.json is not a run record \(a JSON list"),
        (lambda r: (r / "run.json").write_bytes(b"\xff{}"), r"run.json is not UTF-8"),
    ],
)
def test_corrupt_resume_is_a_clear_error_and_keeps_the_record(finished_run, tmp_path, capsys, damage, match):
    out = _copy_run(finished_run, tmp_path)
    damage(out)
    before = (out / "run.json").read_bytes()
    assert _resume(tmp_path) == 2
    err = capsys.readouterr().err
    assert re.search(match, err, re.MULTILINE), err
    assert "Traceback" not in err
    assert err.count("vecnormalize.json") <= 1  # a file is named once
    assert (out / "run.json").read_bytes() == before  # a failed resume leaves "finished" as it was


def test_failed_resume_with_a_bad_device_keeps_finished(finished_run, tmp_path, capsys):
    out = _copy_run(finished_run, tmp_path)
    assert _resume(tmp_path, "--device", "junk") == 2
    assert json.loads((out / "run.json").read_text())["status"] == "finished"
    assert _resume(tmp_path) == 0  # the same folder, resumed properly
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "finished" and meta["timesteps"] >= 384 and len(meta["resumed"]) == 1


def test_hyperparameter_names_are_sb3s_own():
    """Every hyperparameter and policy keyword the config accepts is one SB3's constructors take."""
    import inspect

    from stable_baselines3 import PPO, SAC, TD3

    from agents.model_file import POLICY_KWARGS
    from ballbeam_train.config import HYPERPARAMS

    for algo, cls in (("ppo", PPO), ("sac", SAC), ("td3", TD3)):
        algo_params = set(inspect.signature(cls.__init__).parameters)
        assert set(HYPERPARAMS[algo]) <= algo_params, set(HYPERPARAMS[algo]) - algo_params
        policy_params = set(inspect.signature(cls.policy_aliases["MlpPolicy"].__init__).parameters)
        assert POLICY_KWARGS[algo] <= policy_params, POLICY_KWARGS[algo] - policy_params


@pytest.mark.parametrize("vec", ["dummy", "native"])
def test_randomised_run_trains_reloads_and_evaluates(tmp_path, vec):
    """Issue 10 item 5: a tiny run on randomised hardware-like plants, reloaded and evaluated."""
    cfg = tiny("ppo")
    cfg["BallBeam-v0"]["env_kwargs"].update(
        plant="friction",
        hardware={"z_std": 0.002, "encoder_counts": 4096, "input_delay_steps": 1},
        randomize={"K_rel": 0.2, "tau_rel": 0.2, "mu_s_rel": 0.5, "mu_r_rel": 0.5},
    )
    path = write(tmp_path, "ppo.yaml", cfg)
    assert train.main(train_argv(path, tmp_path / "r", vec=vec)) == 0
    agent = agents.load(tmp_path / "r")
    assert agent.env_kwargs["randomize"]["K_rel"] == 0.2 and agent.env_kwargs["plant"] == "friction"
    res = course_scores(agent, agent.env_kwargs, [5, 6], duration=1.0)
    assert len(res) == 2 and all(set(r) >= {"tracking", "energy", "total"} for r in res)


def test_a_trainer_run_keeps_a_better_finite_policy_as_its_best(tmp_path, capsys):
    """ARS's and DAgger's runs (:class:`ballbeam_train.run.TrainerRun`): fewer stopped runs first,
    then a lower mean of the others; a policy with non-finite parameters is never kept, and
    keep_if_best says so (False) and records it in the run's ``best_refused``."""
    from ballbeam_train.callbacks import NON_FINITE
    from ballbeam_train.run import TrainerRun

    saved: list[Path] = []

    class Run(TrainerRun):
        def __init__(self) -> None:
            self.out, self.meta, self.best = tmp_path, {}, None

        def save_policy(self, folder: Path) -> None:
            folder.mkdir(exist_ok=True)
            saved.append(folder)

    def summary(iteration: int, failed: int, finite_mean: float) -> dict:
        return {"iteration": iteration, "timesteps": 10 * iteration, "mean": finite_mean, "std": 0.0,
                "failed": failed, "finite_mean": finite_mean, "totals": [finite_mean], "seconds": 1.0}  # fmt: skip

    run = Run()
    assert run.keep_if_best(summary(0, 1, 5.0), finite=True)  # the first is the best so far
    assert not run.keep_if_best(summary(1, 1, 6.0), finite=True)  # a higher mean
    assert run.keep_if_best(summary(2, 0, 9.0), finite=True)  # fewer stopped beats a lower mean
    capsys.readouterr()
    assert not run.keep_if_best(summary(3, 0, 8.0), finite=False)  # better, but refused
    said = "at 30 timesteps: better than the best so far (8, 0 runs stopped) but not kept in best/"
    assert f"{said}: {NON_FINITE}" in capsys.readouterr().err
    assert not run.keep_if_best(summary(4, 0, 9.5), finite=False)  # not better: not refused either
    assert run.best == {k: v for k, v in summary(2, 0, 9.0).items() if k != "seconds"}
    assert run.meta["best"] == run.best and saved == [tmp_path / "best"] * 2
    assert json.loads((tmp_path / "best" / "score.json").read_text()) == run.best
    assert run.meta["best_refused"] == [
        {"iteration": 3, "timesteps": 30, "mean": 8.0, "failed": 0, "finite_mean": 8.0, "reason": NON_FINITE}
    ]


@pytest.mark.parametrize("algo", ["ppo", "sac", "td3"])
def test_a_better_validation_with_non_finite_parameters_is_refused(tmp_path, monkeypatch, capsys, algo):
    """The SB3 trainers' validation (CourseEvalCallback): the second of four validations scores
    best so far, but the policy's parameters are NaN when it is checked (the validation hook puts
    them back, so training goes on). Its row says best 0, best/ and run.json keep the first until
    the third (better than the first) is kept, and run.json and stderr say what was refused."""
    import csv

    import torch

    from ballbeam_train import callbacks
    from ballbeam_train.callbacks import NON_FINITE
    from ballbeam_train.run import RunOptions
    from ballbeam_train.run import train as run_train

    totals = iter([3.0, 2.0, 2.5, 4.0])  # the validations at 64, 128, 192 and 256 timesteps
    calls: list[Any] = []  # the model of each validation
    saved: list[torch.Tensor] = []

    def course(agent, env_kwargs, seeds, duration):
        calls.append(agent.model)
        if len(calls) == 2:  # scored well, then the parameters are NaN
            saved.extend(p.detach().clone() for p in agent.model.policy.parameters())
            with torch.no_grad():
                for p in agent.model.policy.parameters():
                    p.fill_(math.nan)
        return [{"total": next(totals), "tracking": 1.0, "energy": 2.0} for _ in seeds]

    def restore(summary: dict) -> None:
        if saved:
            with torch.no_grad():
                for p, v in zip(calls[-1].policy.parameters(), saved, strict=True):
                    p.copy_(v)
            saved.clear()

    monkeypatch.setattr(callbacks, "course_scores", course)
    cfg = tiny(algo)
    cfg["BallBeam-v0"]["ballbeam"]["eval"] = {**EVAL, "freq": 64}
    out = tmp_path / "run"
    opts = RunOptions(algo=algo, config=write(tmp_path, f"{algo}.yaml", cfg), out=out, vec="dummy",
                      progress=False, argv=[], on_evaluation=restore)  # fmt: skip
    assert run_train(opts) == 0 and len(calls) == 4
    with (out / "evaluations.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["timesteps"], r["mean_total"], r["best"]) for r in rows] == [
        ("64", "3.0", "1"), ("128", "2.0", "0"), ("192", "2.5", "1"), ("256", "4.0", "0")
    ]  # fmt: skip
    meta = json.loads((out / "run.json").read_text())
    score = json.loads((out / "best" / "score.json").read_text())
    state = json.loads((out / "checkpoint" / "state.json").read_text())
    assert meta["status"] == "finished" and meta["best"] == score == state["best"]
    assert score["timesteps"] == 192 and score["finite_mean"] == 2.5
    assert meta["best_refused"] == [
        {"timesteps": 128, "mean": 2.0, "failed": 0, "finite_mean": 2.0, "reason": NON_FINITE}
    ]
    said = "validation at 128 timesteps: better than the best so far (2, 0 runs stopped) but not kept"
    assert f"{said} in best/: {NON_FINITE}" in capsys.readouterr().err
    assert all(bool(torch.isfinite(p).all()) for p in agents.load(out / "best", algo=algo).model.parameters())


def test_a_wrong_configs_folder_is_a_usage_error(tmp_path, monkeypatch, capsys):
    """`$BALLBEAM_CONFIGS` pointing nowhere: train.py says so (exit 2), no traceback."""
    from ballbeam_train import cli as train_cli

    monkeypatch.setenv("BALLBEAM_CONFIGS", str(tmp_path / "nowhere"))
    code = train_cli.main(["--algo", "ppo", "--out", str(tmp_path / "run"), "--timesteps", "10"])
    err = capsys.readouterr().err
    assert code == 2
    assert "BALLBEAM_CONFIGS" in err and "nowhere" in err
    assert not (tmp_path / "run").exists()


def test_a_trainer_run_never_saves_a_non_finite_policy_and_ends_as_diverged(tmp_path, capsys):
    """TrainerRun (ARS, DAgger): non-finite parameters or normalisation statistics are refused by
    save_policy before anything is written; diverged() records the reason, removes the final
    model and leaves best/ alone, and returns PPO's exit code for a diverged run."""
    import time
    from types import SimpleNamespace

    import torch

    from agents.features import Normalizer
    from ballbeam_train.callbacks import NON_FINITE, TrainingDiverged
    from ballbeam_train.run import EXIT_DIVERGED, TrainerRun

    class Run(TrainerRun):
        def __init__(self) -> None:
            self.out, self.meta, self.best = tmp_path, {}, None
            self.model = SimpleNamespace(policy=torch.nn.Linear(2, 1), num_timesteps=7)
            self.normalizer = Normalizer(np.zeros(2), np.ones(2))
            self.wall0, self.cpu0 = time.perf_counter(), time.process_time()

    run = Run()
    assert run.finite()
    run.normalizer = Normalizer(np.zeros(2), np.array([1.0, math.inf]))
    assert not run.finite()
    with pytest.raises(TrainingDiverged, match=f"^{NON_FINITE} when saving the policy in "):
        run.save_policy(tmp_path / "best")
    run.normalizer = Normalizer(np.zeros(2), np.ones(2))
    with torch.no_grad():
        run.model.policy.bias.fill_(math.nan)
    with pytest.raises(TrainingDiverged):
        run.check_finite("after the update of iteration 1")
    assert not (tmp_path / "best").exists()
    for name in ("model.json", "model.pt", "normalization.json"):
        (tmp_path / name).write_text("{}")
    (tmp_path / "best").mkdir()
    (tmp_path / "best" / "model.json").write_text("{}")
    assert run.diverged(TrainingDiverged(f"{NON_FINITE} after the update of iteration 1")) == EXIT_DIVERGED
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best", "run.json"]
    assert (tmp_path / "best" / "model.json").read_text() == "{}"
    meta = json.loads((tmp_path / "run.json").read_text())
    assert (
        meta["status"] == "diverged" and meta["diverged"] == f"{NON_FINITE} after the update of iteration 1"
    )
    assert meta["timesteps"] == 7
    err = capsys.readouterr().err
    assert "training diverged: non-finite policy parameters after the update of iteration 1" in err
    assert "no validation was kept in best/" in err
