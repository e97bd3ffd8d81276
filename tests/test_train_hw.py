"""Training on mixed hardware (ballbeam.hardware_mix) and zero-initialised residuals (issue 10 item 2)."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from train_cli import train_argv  # noqa: E402

import agents  # noqa: E402
from ballbeam_env.params import ConfigError  # noqa: E402
from ballbeam_train import cli as train  # noqa: E402
from ballbeam_train.config import hardware_groups, parse_config  # noqa: E402
from ballbeam_train.vec import make_vec_env  # noqa: E402

EVAL = {"freq": 10**9, "episodes": 1, "seed": 9000, "duration": 2.0}
F32 = {"rtol": 1e-5, "atol": 1e-5}
HW = {"z_std": 0.002, "encoder_counts": 4096}
MIX = [{"input_delay_steps": 0}, {"input_delay_steps": 1, "z_std": 0.004, "theta_std": 0.001}]


def body(algo: str, n_envs: int = 3, **ballbeam) -> dict:
    out = {
        "n_timesteps": 192,
        "n_envs": n_envs,
        "policy_kwargs": {"net_arch": [16] if algo == "ppo" else {"pi": [16], "qf": [16]}},
        "env_kwargs": {
            "duration": 1.0,
            "termination_penalty": 1.0,
            "plant": "friction",
            "hardware": dict(HW),
        },
        "ballbeam": {"reward_scale": 100.0, "eval": dict(EVAL), "checkpoint_freq": 10**6, **ballbeam},
    }
    if algo == "ppo":
        out.update(n_steps=32, batch_size=32, n_epochs=1)
    else:
        out.update(learning_starts=32, batch_size=32, buffer_size=2000, train_freq=4, gradient_steps=1)
    return {"BallBeam-v0": out}


def train_run(tmp_path: Path, algo: str, data: dict, vec: str, out: str = "r") -> Path:
    path = tmp_path / f"{out}.yaml"
    path.write_text(yaml.safe_dump(data))
    assert train.main(train_argv(path, tmp_path / out, algo=algo, vec=vec)) == 0
    return tmp_path / out


# ---------------------------------------------------------------------------- configs
def test_hardware_mix_splits_the_envs_and_reads_back():
    cfg = parse_config(body("ppo", n_envs=5, hardware_mix=MIX), "ppo")
    groups = hardware_groups(cfg)
    assert [n for n, _ in groups] == [3, 2]
    assert groups[0][1]["hardware"] == {**HW, "input_delay_steps": 0}
    assert groups[1][1]["hardware"] == {**HW, **MIX[1]}
    assert cfg.env_kwargs["hardware"] == HW  # the agent's own env keeps the nominal hardware
    again = parse_config(cfg.to_yaml_dict(), "ppo")
    assert again.digest() == cfg.digest() and again.ballbeam.hardware_mix == cfg.ballbeam.hardware_mix
    plain = parse_config(body("ppo"), "ppo")
    assert hardware_groups(plain) == [(3, dict(plain.env_kwargs))]
    assert "hardware_mix" not in plain.to_yaml_dict()["BallBeam-v0"]["ballbeam"]  # older digests kept


@pytest.mark.parametrize(
    "mix, n_envs, match",
    [
        ([], 3, r"hardware_mix must be a non-empty list"),
        ({"z_std": 0.1}, 3, r"hardware_mix must be a non-empty list"),
        ([{"z_std": 0.01}, 5], 3, r"hardware_mix\[1\] must be a mapping"),
        ([{"z_sdt": 0.01}], 3, r"hardware_mix\[0\]: .*z_sdt"),
        ([{"input_delay_steps": -1}], 3, r"hardware_mix\[0\]: .*input_delay_steps"),
        ([{}, {}, {}, {}], 3, r"4 settings for n_envs = 3"),
    ],
)
def test_bad_hardware_mix_is_rejected(mix, n_envs, match):
    with pytest.raises(ConfigError, match=match):
        parse_config(body("ppo", n_envs=n_envs, hardware_mix=mix), "ppo")


def test_n_envs_below_the_mix_is_rejected(tmp_path, capsys):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(body("ppo", hardware_mix=MIX)))
    argv = ["--algo", "ppo", "--config", str(path), "--out", str(tmp_path / "r"), "--n-envs", "1"]
    assert train.main(argv) == 2
    assert "--n-envs 1" in capsys.readouterr().err and not (tmp_path / "r").exists()


def test_zero_init_is_a_residual_setting():
    cfg = parse_config(
        body("td3", residual={"agent": "preview_vc_hw", "scale": 0.5, "zero_init": True}), "td3"
    )
    assert cfg.ballbeam.residual.zero_init
    assert parse_config(cfg.to_yaml_dict(), "td3").digest() == cfg.digest()
    assert cfg.ballbeam.residual.penalty == 0.0
    pen = parse_config(body("td3", residual={"agent": "preview_vc_hw", "penalty": 0.01}), "td3")
    assert pen.ballbeam.residual.penalty == 0.01 and pen.digest() != cfg.digest()
    with pytest.raises(ConfigError, match=r"ballbeam.residual.penalty = -1 is out of range"):
        parse_config(body("td3", residual={"agent": "preview_vc_hw", "penalty": -1}), "td3")
    with pytest.raises(ConfigError, match=r"ballbeam.residual.zero_init must be"):
        parse_config(body("td3", residual={"agent": "preview_vc_hw", "zero_init": "yes"}), "td3")


# ---------------------------------------------------------------------------- envs
def test_mixed_native_env_is_the_subprocess_envs():
    """The native ConcatVecEnv and one gym env per setting step the same plants the same way
    (references, noise, delay, resets), and each part has its own hardware."""
    cfg = parse_config(body("ppo", n_envs=5, hardware_mix=MIX, residual={"agent": "preview_vc_hw"}), "ppo")
    native, dummy = make_vec_env(cfg, 0, "native"), make_vec_env(cfg, 0, "dummy")
    try:
        parts = native.venv.venv.parts  # VecMonitor > PolicyVecWrapper > ConcatVecEnv
        assert [p.venv.config.hardware.input_delay_steps for p in parts] == [0, 1]
        assert [p.venv.config.hardware.theta_std for p in parts] == [0.0, 0.001]
        rng = np.random.default_rng(0)
        a, b = native.reset(), dummy.reset()
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)
        for _ in range(150):  # 1 s episodes: the envs reset on the way
            act = rng.uniform(-0.3, 0.3, (5, 1)).astype(np.float32)
            a, ra, da, _ = native.step(act)
            b, rb, db, _ = dummy.step(act)
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)
            np.testing.assert_allclose(ra, rb, rtol=1e-6, atol=1e-9)
            np.testing.assert_array_equal(da, db)
    finally:
        native.close()
        dummy.close()


@pytest.mark.parametrize("vec", ["native", "dummy"])
def test_residual_penalty_is_taken_off_the_training_reward(vec):
    """The same plants and actions with and without ``penalty``: the rewards differ by penalty a**2."""
    res = {"agent": "preview_vc_hw", "scale": 0.5}
    plain = parse_config(body("ppo", residual=res), "ppo")
    pen = parse_config(body("ppo", residual={**res, "penalty": 0.25}), "ppo")
    envs = [make_vec_env(c, 0, vec) for c in (plain, pen)]
    try:
        for e in envs:
            e.reset()
        rng = np.random.default_rng(1)
        for _ in range(120):
            act = rng.uniform(-1.5, 1.5, (3, 1)).astype(np.float32)  # beyond the bound: clipped
            (_, r0, *_), (_, r1, *_) = (e.step(act) for e in envs)
            expected = r0 - 0.25 * np.clip(act[:, 0].astype(np.float64), -1, 1) ** 2
            np.testing.assert_allclose(r1, expected, rtol=1e-5, atol=1e-7)
    finally:
        for e in envs:
            e.close()


# ---------------------------------------------------------------------------- training
def base_and_agent_actions(agent, base, env, steps: int, seed: int):
    """The agent's and a separate base agent's voltages along the agent's own run."""
    obs, _ = env.reset(seed=seed)
    agent.reset()
    base.reset()
    out = []
    for k in range(steps):
        start = np.array([k == 0])
        act, _ = agent.predict(obs, episode_start=start)
        ref, _ = base.predict(obs, episode_start=start)
        out.append((float(np.asarray(act).reshape(-1)[0]), float(np.asarray(ref).reshape(-1)[0])))
        obs, *_ = env.step(act)
    return np.array(out)


@pytest.mark.parametrize("algo", ["td3", "sac", "ppo"])
def test_zero_init_residual_starts_as_its_base(tmp_path, algo, monkeypatch):
    """Without any update, a zero-initialised residual policy is its classical agent exactly."""
    import stable_baselines3

    cls = getattr(stable_baselines3, algo.upper())
    monkeypatch.setattr(cls, "train", lambda self, *a, **k: None)  # no gradient step at all
    data = body(algo, residual={"agent": "preview_vc_hw", "scale": 0.5, "zero_init": True})
    data["BallBeam-v0"]["n_timesteps"] = 64
    out = train_run(tmp_path, algo, data, "dummy")
    agent = agents.load(out, algo=algo)
    env = gym.make("BallBeam-v0", **{**agent.env_kwargs, "reference": "sine", "duration": 1.0})
    base = agents.make("preview_vc_hw", context=agent.context, safety=False)
    acts = base_and_agent_actions(agent, base, env, 60, seed=3)
    np.testing.assert_allclose(acts[:, 0], acts[:, 1], **F32)
    assert np.abs(acts[:, 1]).max() > 0.5  # the base does act: not a trivial comparison


@pytest.mark.parametrize("vec", ["native", "dummy"])
def test_mixed_hardware_td3_residual_trains_reloads_and_acts_identically(tmp_path, vec, monkeypatch):
    from ballbeam_train.run import RunFiles

    seen = []
    save = RunFiles.save_policy

    def keep(self, folder):
        seen.append(self)
        save(self, folder)

    monkeypatch.setattr(RunFiles, "save_policy", keep)
    data = body("td3", hardware_mix=MIX, residual={"agent": "preview_vc_hw", "scale": 0.5, "zero_init": True})
    data["BallBeam-v0"].update(noise_type="normal", noise_std=0.1)
    out = train_run(tmp_path, "td3", data, vec)
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "finished" and meta["timesteps"] >= 192
    assert meta["env_kwargs"]["hardware"] == HW  # the agent expects the nominal hardware
    files = seen[-1]  # the final policy's save
    memory = files.make_agent(files.model, files.normalizer())
    agent = agents.load(out)
    assert agent.algo == "td3" and agent.base_agent is not None
    env = gym.make("BallBeam-v0", **{**agent.env_kwargs, "reference": "sine", "duration": 1.0})
    base = agents.make("preview_vc_hw", context=agent.context, safety=False)
    loaded = base_and_agent_actions(agent, base, env, 60, seed=1)
    in_memory = base_and_agent_actions(memory, base, env, 60, seed=1)
    np.testing.assert_allclose(loaded, in_memory, **F32)  # the loaded model acts as the one in memory
    correction = np.abs(loaded[:, 0] - loaded[:, 1])
    assert 0.0 < correction.max() <= 0.5 + 1e-5  # trained off zero, within the residual's bound
