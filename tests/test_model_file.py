"""agents.model_file: the safe model format, and poisoned stable-baselines3 files that must not run.

A poisoned file holds, in every field SB3 would unpickle, a payload that writes a marker file and
then returns the real object (so a load that runs it succeeds quietly). Without the opt-in
(``trusted=True`` / ``--trust-model``) no marker may appear; with it, every one does, which
shows that the test can fail.
"""

from __future__ import annotations

import base64
import json
import pickle
import shutil
import zipfile
from collections import deque
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from helpers import tiny_ppo  # noqa: E402
from train_cli import train_argv  # noqa: E402

import agents  # noqa: E402
from agents.learned import LearnedAgent, ModelFileError  # noqa: E402
from agents.model_file import ModelRecord, load_policy, read_model_record, save_model  # noqa: E402
from ballbeam_eval import cli as evaluate  # noqa: E402
from ballbeam_train import cli as train  # noqa: E402

F32 = {"rtol": 1e-5, "atol": 1e-5}  # float32 inference: see tests/test_train.py
CFG = {"BallBeam-v0": tiny_ppo(timesteps=128, n_steps=64, net=16, eval_freq=10**9, reward_scale=100.0)}


class _Payload:
    """Unpickles by writing ``marker`` and returning ``pickle.loads(original)``: a working object."""

    def __init__(self, original: bytes, marker: Path):
        self.original, self.marker = original, str(marker)

    def __reduce__(self):
        expr = (
            f"(__import__('pathlib').Path({self.marker!r}).write_text('ran'), "
            f"__import__('pickle').loads({self.original!r}))[1]"
        )
        return (eval, (expr,))


def poison_zip(path: Path, markers: Path) -> list[str]:
    """Put a payload in every ``:serialized:`` field of an SB3 zip's data; returns the fields."""
    with zipfile.ZipFile(path) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    data = json.loads(members["data"])
    fields = []
    for key, value in data.items():
        if isinstance(value, dict) and ":serialized:" in value:
            original = base64.b64decode(value[":serialized:"])
            evil = pickle.dumps(_Payload(original, markers / f"zip-{key}"))
            value[":serialized:"] = base64.b64encode(evil).decode()
            fields.append(key)
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as zf:
        for name, blob in members.items():
            zf.writestr(name, blob)
    return fields


def poison_pickle(path: Path, markers: Path) -> str:
    path.write_bytes(pickle.dumps(_Payload(path.read_bytes(), markers / f"pkl-{path.stem}")))
    return path.stem


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny finished run (safe format) and its config file."""
    root = tmp_path_factory.mktemp("trained")
    cfg = root / "ppo.yaml"
    cfg.write_text(yaml.safe_dump(CFG))
    assert train.main(train_argv(cfg, root / "run")) == 0
    return root / "run", cfg


def sb3_checkpoint(run: Path, cfg: Path) -> None:
    """Rewrite ``run/checkpoint`` as the SB3 pickles train.py wrote before the safe format."""
    from ballbeam_train.run import RunOptions, _model, _normalized, plan_run
    from ballbeam_train.vec import make_vec_env

    plan = plan_run(RunOptions(algo="ppo", config=cfg, out=run, vec="dummy", resume=True, progress=False))
    venv = make_vec_env(plan.cfg, 0, "dummy")
    try:
        env, vecnorm = _normalized(plan, venv)
        model = _model(plan, env)
        model.ep_info_buffer = deque([{"r": -1.0, "l": 64, "t": 0.1}], maxlen=100)  # as after learn()
        model.ep_success_buffer = deque(maxlen=100)
        ckpt = run / "checkpoint"
        model.save(ckpt / "model.zip")
        vecnorm.save(str(ckpt / "vecnormalize.pkl"))
    finally:
        venv.close()
    for name in ("model.json", "model.pt", "vecnormalize.json"):
        (ckpt / name).unlink()


def sb3_folder(run: Path, cfg: Path, dest: Path) -> Path:
    """A run folder as it was before the safe format: run.json, normalization.json, model.zip."""
    shutil.copytree(run, dest)
    sb3_checkpoint(dest, cfg)
    shutil.rmtree(dest / "best")
    for name in ("model.json", "model.pt"):
        (dest / name).unlink()
    shutil.copy2(dest / "checkpoint" / "model.zip", dest / "model.zip")
    return dest


# ---------------------------------------------------------------------------- the format
def test_save_and_load_policy(tmp_path):
    from stable_baselines3 import PPO

    model = PPO(
        "MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs={"net_arch": [8, 8]}, seed=1, device="cpu"
    )
    save_model(model, tmp_path / "m")
    policy, record = load_policy(tmp_path / "m")
    assert record.algo == "ppo" and record.observation_size == 3 and record.state_dicts == ("policy",)
    obs = np.random.default_rng(0).normal(size=(64, 3)).astype(np.float32)
    want = model.predict(obs, deterministic=True)[0]
    np.testing.assert_allclose(policy.predict(obs, deterministic=True)[0], want, **F32)
    save_model(model, tmp_path / "ckpt", optimizers=True)
    assert read_model_record(tmp_path / "ckpt").state_dicts == ("policy", "policy.optimizer")


def test_record_is_validated(trained, tmp_path):
    run, _ = trained
    good = json.loads((run / "model.json").read_text())
    ModelRecord.from_dict(good)
    for patch, match in (
        ({"format": "sb3"}, "format"),
        ({"algo": "dqn"}, "algo"),
        ({"policy_kwargs": {"activation_fn": "os.system"}}, "activation_fn"),
        ({"policy_kwargs": {"features_extractor_class": "x"}}, "unknown key"),
        ({"policy_kwargs": {"net_arch": [16, -1]}}, "layer size"),
        ({"observation_size": "19"}, "observation_size"),
        ({"state_dicts": ["actor"]}, "include 'policy'"),
    ):
        with pytest.raises(ModelFileError, match=match):
            ModelRecord.from_dict({**good, **patch})


# ---------------------------------------------------------------------------- poisoned files
def test_agents_load_runs_no_payload(trained, tmp_path):
    run, cfg = trained
    markers = tmp_path / "markers"
    markers.mkdir()
    old = sb3_folder(run, cfg, tmp_path / "old")
    fields = poison_zip(old / "model.zip", markers)
    assert {
        "policy_class",
        "observation_space",
        "action_space",
        "ep_info_buffer",
        "ep_success_buffer",
    } <= set(fields)
    with pytest.raises(ModelFileError, match="pickled.*trusted=True"):
        agents.load(old)
    with pytest.raises(ModelFileError, match="pickled"):
        agents.load(f"ppo:{old / 'model.zip'}")
    # a poisoned zip beside a safe model is never opened
    beside = tmp_path / "beside"
    shutil.copytree(run, beside)
    shutil.copy2(old / "model.zip", beside / "model.zip")
    shutil.copy2(old / "model.zip", beside / "best" / "model.zip")
    assert isinstance(agents.load(beside), LearnedAgent)
    assert not list(markers.iterdir())
    # the opt-in loads it, and every payload runs: the test can fail
    agent = agents.load(old, trusted=True)
    assert agent.algo == "ppo"
    # (the schedules are replaced by constants on load, so SB3 does not unpickle those two)
    ran = set(fields) - {"clip_range", "lr_schedule"}
    assert sorted(p.name for p in markers.iterdir()) == sorted(f"zip-{f}" for f in ran)


def test_evaluate_with_jobs_runs_no_payload(trained, tmp_path, capsys):
    run, cfg = trained
    markers = tmp_path / "markers"
    markers.mkdir()
    old = sb3_folder(run, cfg, tmp_path / "old")
    poison_zip(old / "model.zip", markers)
    beside = tmp_path / "beside"
    shutil.copytree(run, beside)
    shutil.copy2(old / "model.zip", beside / "best" / "model.zip")

    def evaluate_main(path: Path, *extra: str) -> int:
        argv = ["--agents", f"ppo:{path}", "--scenarios", "sine", "--seeds", "0", "1", "--duration", "1"]
        argv += [
            "--db",
            str(tmp_path / "lb.sqlite"),
            "--no-plots",
            "--no-progress",
            "--no-oracle",
            "--jobs",
            "2",
            *extra,
        ]
        return evaluate.main(argv)

    assert evaluate_main(old) == 2
    assert "trust-model" in capsys.readouterr().err
    assert evaluate_main(beside) == 0
    assert not list(markers.iterdir())
    assert evaluate_main(old, "--trust-model") == 0
    assert list(markers.iterdir())


def test_train_resume_runs_no_payload(trained, tmp_path, capsys):
    run, cfg = trained
    markers = tmp_path / "markers"
    markers.mkdir()
    out = tmp_path / "run"
    shutil.copytree(run, out)
    sb3_checkpoint(out, cfg)
    fields = poison_zip(out / "checkpoint" / "model.zip", markers)
    fields.append(poison_pickle(out / "checkpoint" / "vecnormalize.pkl", markers))
    before = (out / "run.json").read_text()
    assert train.main(train_argv(cfg, out, "--resume", "--timesteps", "256")) == 2
    assert "--trust-model" in capsys.readouterr().err
    assert (out / "run.json").read_text() == before  # still "finished", nothing rewritten
    assert not list(markers.iterdir())
    assert train.main(train_argv(cfg, out, "--resume", "--timesteps", "256", "--trust-model")) == 0
    assert len(list(markers.iterdir())) == len(fields)
    # the resumed run now checkpoints in the safe format
    assert (out / "checkpoint" / "model.json").is_file() and not (out / "checkpoint" / "model.zip").exists()


@pytest.mark.parametrize(
    "algo, residual",
    [("ppo", None), ("ppo", "lqr"), ("sac", None), ("td3", None)],
)
def test_saved_run_acts_as_the_model_in_memory(tmp_path, algo, residual):
    """A policy saved by the run and reloaded by agents.load gives the in-memory policy's volts."""
    from ballbeam_train.run import RunOptions, plan_run, start_run
    from ballbeam_train.vec import make_vec_env

    cfg = json.loads(json.dumps(CFG))
    body = cfg["BallBeam-v0"]
    if algo != "ppo":
        for key in ("n_steps", "n_epochs"):
            del body[key]
        body.update(learning_starts=16, batch_size=16, buffer_size=500, train_freq=8)
        body["policy_kwargs"] = {"net_arch": {"pi": [16], "qf": [16]}}
    if residual:
        body["ballbeam"]["residual"] = {"agent": residual, "scale": 1.0}
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    opts = RunOptions(algo=algo, config=path, out=tmp_path / "r", vec="dummy", progress=False)
    plan = plan_run(opts)
    venv = make_vec_env(plan.cfg, 0, "dummy", plan.residual)
    try:
        files = start_run(plan, venv)
        files.model.learn(64)  # moved off its initial weights, the normalisation statistics too
        files.save_policy(plan.out)
        in_memory = files.make_agent(files.model, files.normalizer())
    finally:
        venv.close()
    loaded = agents.load(plan.out)
    assert loaded.algo == algo and (loaded.base_agent is not None) == bool(residual)
    env = gym.make("BallBeam-v0", **{**loaded.env_kwargs, "reference": "random", "duration": 1.0})
    obs, _ = env.reset(seed=7)
    for a in (in_memory, loaded):
        a.reset()
    for step in range(60):  # one episode step by step (the residual's base agent has state)
        start = np.array([step == 0])
        u_mem, _ = in_memory.predict(obs, episode_start=start)
        u_load, _ = loaded.predict(obs, episode_start=start)
        np.testing.assert_allclose(u_load, u_mem, **F32)
        obs, *_ = env.step(u_mem)
    batch = np.stack([obs * (1 + 0.05 * i) for i in range(8)])
    np.testing.assert_allclose(
        loaded.predict(batch, episode_start=np.ones(8, bool))[0],
        in_memory.predict(batch, episode_start=np.ones(8, bool))[0],
        **F32,
    )


def test_the_evaluation_digest_covers_the_weights(trained, tmp_path):
    """An evaluation's stored config hash changes with the weights of a safe model."""
    from ballbeam_eval.agent_specs import _file_digest

    run = tmp_path / "run"
    shutil.copytree(trained[0], run)
    before = (_file_digest(run), _file_digest(run / "best" / "model.json"))
    blob = bytearray((run / "best" / "model.pt").read_bytes())
    blob[-100] ^= 0xFF
    (run / "best" / "model.pt").write_bytes(bytes(blob))
    after = (_file_digest(run), _file_digest(run / "best" / "model.json"))
    assert before[0] != after[0] and before[1] != after[1]


# ---------------------------------------------------------------------------- randomised training
def test_tiny_randomised_residual_run_saves_reloads_and_evaluates(tmp_path):
    """A residual policy on ``preview_hw`` trained on randomised hardware-like plants (the shipped
    ``ppo_residual_hw`` config's env settings, a tiny budget, the native vector env) saves in the
    safe format, reloads through agents.load with its plant, noise and base agent, acts as the
    model in memory, and runs a hardware-like scenario to its end."""
    from ballbeam_configs import config_path
    from ballbeam_eval.scenarios import resolve_scenarios
    from ballbeam_train.config import load_config
    from ballbeam_train.evaluation import course_scores
    from ballbeam_train.run import RunOptions, plan_run, start_run
    from ballbeam_train.vec import make_vec_env

    shipped = load_config(config_path("ppo_residual_hw.yaml"), "ppo")
    rnd = shipped.env_kwargs["randomize"]
    assert shipped.ballbeam.residual is not None and shipped.ballbeam.residual.agent == "preview_hw"
    assert min(rnd["K_rel"], rnd["tau_rel"], rnd["mu_s_rel"], rnd["mu_r_rel"]) > 0
    cfg = json.loads(json.dumps(CFG))
    body = cfg["BallBeam-v0"]
    body["env_kwargs"] = {**dict(shipped.env_kwargs), "duration": 1.0, "preview_points": 10}
    body["ballbeam"]["residual"] = {"agent": "preview_hw", "scale": 1.0}
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    plan = plan_run(RunOptions(algo="ppo", config=path, out=tmp_path / "r", vec="native", progress=False))
    venv = make_vec_env(plan.cfg, 0, "native", plan.residual)
    try:
        files = start_run(plan, venv)
        files.model.learn(128)  # two rollouts of 64 steps: weights and normalisation moved
        files.save_policy(plan.out)
        in_memory = files.make_agent(files.model, files.normalizer())
    finally:
        venv.close()
    loaded = agents.load(plan.out)
    assert loaded.base_agent is not None and loaded.env_kwargs["randomize"] == rnd
    assert loaded.env_kwargs["hardware"] == shipped.env_kwargs["hardware"]
    env = gym.make("BallBeam-v0", **{**loaded.env_kwargs, "reference": "random", "duration": 1.0})
    obs, _ = env.reset(seed=3)
    for a in (in_memory, loaded):
        a.reset()
    for step in range(40):  # plants drawn at random, the base agent with its delay memory
        start = np.array([step == 0])
        u_mem, _ = in_memory.predict(obs, episode_start=start)
        np.testing.assert_allclose(loaded.predict(obs, episode_start=start)[0], u_mem, **F32)
        obs, *_ = env.step(u_mem)
    (sine_hw,) = resolve_scenarios(["sine_hw"])
    kw = {**sine_hw.env_kwargs(), "preview_points": 10}
    (res,) = course_scores(loaded, kw, [0], reference=kw["reference"], duration=2.0, x0=kw["x0"])
    assert "stop_reason" not in res and 0 < res["total"] < 100
