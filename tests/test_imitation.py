"""ballbeam_train.imitation (train.py --algo dagger): config checks, a tiny run, reload, identical actions."""

from __future__ import annotations

import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

import agents  # noqa: E402
import ballbeam_env  # noqa: E402
from agents.base import AgentContext  # noqa: E402
from agents.learned import LearnedAgent, ModelFileError  # noqa: E402
from ballbeam_env.params import ConfigError  # noqa: E402
from ballbeam_train import cli as train  # noqa: E402
from ballbeam_train.evaluation import course_scores, summarize  # noqa: E402
from ballbeam_train.imitation import (  # noqa: E402
    ExpertCollector,
    load_dagger_config,
    parse_dagger_config,
)
from ballbeam_train.run import RunOptions  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
F32 = {"rtol": 1e-5, "atol": 1e-5}  # float32 inference: different BLAS kernels for other batch sizes


def tiny(**imitation) -> dict:
    body = {
        "n_timesteps": 400,
        "n_envs": 4,
        "policy_kwargs": {"net_arch": {"pi": [16], "vf": [8]}},
        "env_kwargs": {"duration": 1.0, "preview_points": 10},
        "ballbeam": {"eval": {"episodes": 1, "seed": 9000, "duration": 2.0}},
        "imitation": {"iterations": 2, "gradient_steps": 20, "batch_size": 32, **imitation},
    }
    return {"BallBeam-v0": body}


def dagger(tmp_path: Path, cfg: dict, out: str = "run", *extra: str) -> int:
    path = tmp_path / "dagger.yaml"
    path.write_text(yaml.safe_dump(cfg))
    argv = ["--algo", "dagger", "--config", str(path), "--out", str(tmp_path / out), "--no-progress", *extra]
    return train.main(argv)


# ---------------------------------------------------------------------------- configs
def test_shipped_config_validates():
    cfg = load_dagger_config(REPO / "configs" / "dagger.yaml")
    assert cfg.imitation.expert == "preview_lqr" and cfg.train.ballbeam.residual is None
    assert cfg.train.ballbeam.eval.seed >= 9000  # model selection on validation seeds only


@pytest.mark.parametrize(
    "change, message",
    [
        ({"imitation": {"beta": 0.5}}, "unknown key(s) ['beta'] in imitation"),
        ({"imitation": {"beta_decay": 1.5}}, "imitation.beta_decay"),
        ({"imitation": {"iterations": 0}}, "imitation.iterations"),
        ({"imitation": {"learning_rate": 0}}, "imitation.learning_rate"),
        ({"imitation": {"expert": "nobody"}}, "imitation.expert = 'nobody'"),
        ({"n_epochs": 3}, "PPO's hyperparameters"),
        ({"ballbeam": {"residual": {"agent": "preview_lqr"}}}, "plain policies only"),
        ({"wat": 1}, "unknown key(s) ['wat']"),
    ],
)
def test_bad_configs_are_rejected_naming_the_key(change, message):
    data = tiny()
    body = data["BallBeam-v0"]
    for key, value in change.items():
        body[key] = {**body[key], **value} if isinstance(body.get(key), dict) else value
    with pytest.raises(ConfigError) as exc:
        parse_dagger_config(data)
    assert message in str(exc.value)


def test_bad_config_writes_nothing(tmp_path, capsys):
    cfg = tiny(action_noise=-1.0)
    assert dagger(tmp_path, cfg) == 2
    assert "imitation.action_noise" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_options_dagger_does_not_take_are_refused(tmp_path, capsys):
    assert dagger(tmp_path, tiny(), "run", "--eval-freq", "100") == 2
    assert "--eval-freq" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------------------- the expert
def test_the_expert_acts_on_the_observation_alone():
    """DAgger's labels must be a function of what the policy sees: preview_lqr on one observation
    gives the same voltage whatever it saw before."""
    env = gym.make("BallBeam-v0", reference="random", duration=3.0)
    ctx = AgentContext.from_env_config(env.unwrapped.config)
    expert = agents.make("preview_lqr", context=ctx, safety=False)
    obs, _ = env.reset(seed=3)
    seen = []
    for _ in range(200):
        u, _ = expert.predict(obs)
        seen.append((obs.copy(), float(u[0])))
        obs, *_ = env.step(u)
    fresh = agents.make("preview_lqr", context=ctx, safety=False)
    for o, u in seen[::-1]:
        assert float(fresh.predict(o)[0][0]) == u


def test_collector_labels_with_the_expert_on_the_learners_path():
    cfg = parse_dagger_config(tiny()).train
    col = ExpertCollector(cfg, "preview_lqr", seed=0)
    rng = np.random.default_rng(0)
    x0, y0 = col.collect(40, None, 1.0, 0.0, rng)
    col2 = ExpertCollector(cfg, "preview_lqr", seed=0)
    x1, y1 = col2.collect(40, lambda f: np.zeros(len(f)), 0.0, 0.0, rng)  # the learner drives (0 V)
    assert x0.shape == (40, col.iface.size) and y0.shape == (40,)
    np.testing.assert_array_equal(x0[:4], x1[:4])  # the same first observations
    assert not np.allclose(x0[8:], x1[8:])  # then other states: the learner's
    assert np.abs(y1[8:]).max() > 0.1  # still labelled with the expert's voltage, not 0 V
    col.close()
    col2.close()


# ---------------------------------------------------------------------------- a tiny run
def test_a_better_validation_with_non_finite_parameters_is_refused(tmp_path, monkeypatch, capsys):
    """The second (last) iteration's policy scores better than the first, then its parameters are
    NaN: its row of evaluations.csv says best 0, best/ and run.json keep the first, and run.json's
    best_refused and stderr say what was refused and why; the final model is not written (the run
    ends as diverged)."""
    import csv

    import torch

    from ballbeam_train import imitation
    from ballbeam_train.callbacks import NON_FINITE

    totals = iter([3.0, 2.0])

    def course(agent, env_kwargs, seeds, duration):
        total = next(totals)
        if total == 2.0:  # scored well, then the parameters are NaN
            with torch.no_grad():
                for p in agent.model.parameters():
                    p.fill_(math.nan)
        return [{"total": total, "tracking": 1.0, "energy": 2.0} for _ in seeds]

    monkeypatch.setattr(imitation, "course_scores", course)
    assert dagger(tmp_path, tiny()) == 3
    out = tmp_path / "run"
    assert not (out / "model.json").exists() and not (out / "model.pt").exists()
    with (out / "evaluations.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["iteration"], r["mean_total"], r["best"]) for r in rows] == [
        ("0", "3.0", "1"),
        ("1", "2.0", "0"),
    ]
    meta = json.loads((out / "run.json").read_text())
    score = json.loads((out / "best" / "score.json").read_text())
    assert meta["best"] == score and score["iteration"] == 0 and score["finite_mean"] == 3.0
    assert meta["status"] == "diverged" and meta["diverged"].startswith(
        f"{NON_FINITE} when saving the policy"
    )
    assert meta["best_refused"] == [
        {"iteration": 1, "timesteps": meta["timesteps"], "mean": 2.0, "failed": 0, "finite_mean": 2.0,
         "reason": NON_FINITE}
    ]  # fmt: skip
    assert f"but not kept in best/: {NON_FINITE}" in capsys.readouterr().err
    assert all(bool(torch.isfinite(p).all()) for p in agents.load(out / "best").model.parameters())


@pytest.mark.parametrize("at", [0, 1])
def test_a_fit_to_non_finite_parameters_stops_the_run_as_diverged(tmp_path, monkeypatch, capsys, at):
    """The fit of iteration ``at`` makes the actor's parameters NaN: the run stops there as PPO's
    does (exit code 3, run.json's status and reason, a line on stderr), before that policy is
    validated or written anywhere; best/ keeps the earlier best (none if there was none) and there
    is no final model."""
    import csv

    import torch

    from ballbeam_train import imitation
    from ballbeam_train.callbacks import NON_FINITE

    real_fit = imitation.fit_actor
    fits: list[int] = []

    def fit(f, x, y, steps, rng):
        loss = real_fit(f, x, y, steps, rng)
        if len(fits) == at:
            with torch.no_grad():
                next(iter(imitation.actor_parameters(f.policy))).fill_(math.inf)
        fits.append(len(fits))
        return loss

    monkeypatch.setattr(imitation, "fit_actor", fit)
    assert dagger(tmp_path, tiny()) == 3
    out = tmp_path / "run"
    err = capsys.readouterr().err
    assert f"training diverged: {NON_FINITE} after the fit of iteration {at}" in err
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "diverged" and "finished" not in meta
    assert meta["diverged"].startswith(f"{NON_FINITE} after the fit of iteration {at} (")
    assert not (out / "model.json").exists() and not (out / "model.pt").exists()
    if at == 0:  # nothing was validated: nothing to load
        assert "no validation was kept in best/" in err
        assert meta["best"] is None and not (out / "best").exists() and not (out / "evaluations.csv").exists()
        with pytest.raises(ModelFileError, match="holds no trained model"):
            agents.load(out)
        return
    with (out / "evaluations.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["iteration"], r["best"]) for r in rows] == [("0", "1")]  # the NaN policy never validated
    assert meta["best"] == json.loads((out / "best" / "score.json").read_text())
    assert f"the best model is in {out / 'best'}" in err
    assert all(bool(torch.isfinite(p).all()) for p in agents.load(out).model.parameters())


def test_ctrl_c_before_the_first_fit_says_nothing_was_saved(tmp_path, monkeypatch, capsys):
    """Interrupted while collecting the first samples, the run is marked interrupted, says that no
    policy was saved (it used to say "the policy so far is saved") and leaves no model file."""
    from ballbeam_train import imitation
    from ballbeam_train.run import EXIT_INTERRUPTED

    def interrupted(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(imitation.ExpertCollector, "collect", interrupted)
    assert dagger(tmp_path, tiny()) == EXIT_INTERRUPTED
    out = tmp_path / "run"
    said = capsys.readouterr().out
    assert "interrupted: no policy was fitted yet, nothing was saved" in said
    assert "is saved in" not in said
    assert json.loads((out / "run.json").read_text())["status"] == "interrupted"
    assert not (out / "model.json").exists() and not (out / "model.pt").exists()


def test_tiny_run_trains_saves_reloads_and_evaluates(tmp_path, capsys):
    assert dagger(tmp_path, tiny()) == 0
    out = tmp_path / "run"
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("dagger ")]
    assert len(lines) == 2  # progress: one line per iteration
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "finished" and meta["algo"] == "ppo" and meta["trainer"] == "dagger"
    assert meta["timesteps"] >= 400 and meta["best"]["failed"] in (0, 1)
    rows = (out / "evaluations.csv").read_text().splitlines()
    assert len(rows) == 3  # header and one row per iteration, written as the run went
    for folder in (out, out / "best"):
        assert (folder / "model.json").is_file() and (folder / "model.pt").is_file()
        assert (folder / "normalization.json").is_file()
    agent = agents.load(out)
    assert isinstance(agent, LearnedAgent) and agent.base_agent is None
    res = course_scores(agent, agent.env_kwargs, [9100], duration=2.0)
    assert len(res) == 1 and (math.isfinite(res[0]["total"]) or "stop_reason" in res[0])
    filtered = agents.load(out, safety=True)
    res = course_scores(filtered, agent.env_kwargs, [9100], duration=2.0)
    assert summarize(res)["n"] == 1
    before = (out / "model.pt").read_bytes()
    assert dagger(tmp_path, tiny()) == 2  # the folder holds this run: kept, --force offered
    err = capsys.readouterr().err
    assert "--force" in err and "--resume" not in err
    assert (out / "model.pt").read_bytes() == before


def test_loaded_model_acts_like_the_one_in_memory(tmp_path):
    from ballbeam_train.imitation import ExpertCollector as Collector
    from ballbeam_train.imitation import _iterate, start_dagger

    path = tmp_path / "dagger.yaml"
    path.write_text(yaml.safe_dump(tiny()))
    opts = RunOptions(algo="dagger", config=path, out=tmp_path / "run", progress=False, argv=[])
    run = start_dagger(opts)
    col = Collector(run.cfg.train, "preview_lqr", 0)
    _iterate(run, col, np.random.default_rng(0))
    col.close()
    run.save_policy(run.out)
    in_memory = run.agent()
    loaded = agents.load(run.out / "model.json")
    env = gym.make("BallBeam-v0", **{**loaded.env_kwargs, "reference": "tester", "duration": 1.0})
    obs, _ = env.reset(seed=0)
    batch = []
    for _ in range(60):
        a, _ = in_memory.predict(obs)
        b, _ = loaded.predict(obs)
        np.testing.assert_allclose(a, b, **F32)
        batch.append(obs)
        obs, *_ = env.step(a)
    a, _ = in_memory.predict(np.stack(batch))
    b, _ = loaded.predict(np.stack(batch))
    np.testing.assert_allclose(a, b, **F32)
    assert np.ptp(a) > 0  # the actions vary: the comparison is not of constants


@pytest.mark.slow
def test_dagger_learns_the_expert(tmp_path):
    """A short real run: the learner scores within 25% of its expert on a validation run."""
    cfg = tiny(iterations=3, gradient_steps=1500, batch_size=256)
    body = cfg["BallBeam-v0"]
    body.update(n_timesteps=60_000, n_envs=16, env_kwargs={"duration": 20.0})
    body["policy_kwargs"] = {"net_arch": {"pi": [64, 64], "vf": [8]}}
    body["ballbeam"]["eval"] = {"episodes": 1, "seed": 9001, "duration": 30.0}
    assert dagger(tmp_path, cfg) == 0
    agent = agents.load(tmp_path / "run")
    env_cfg = ballbeam_env.EnvConfig.from_kwargs(**agent.env_kwargs)
    expert = agents.make("preview_lqr", context=AgentContext.from_env_config(env_cfg), safety=False)
    mine = course_scores(agent, agent.env_kwargs, [9002], duration=30.0)[0]["total"]
    ref = course_scores(expert, agent.env_kwargs, [9002], duration=30.0)[0]["total"]
    assert mine < 1.25 * ref, (mine, ref)


def test_the_shipped_policy_acts_like_its_expert_on_its_own_path():
    """pretrained/dagger (a plain network) stays near preview_lqr's voltage on the states it
    reaches itself, from the course's start on a square wave (the transient included)."""
    path = REPO / "pretrained" / "dagger"
    agent = agents.load(path)
    meta = json.loads((path / "run.json").read_text())
    assert meta["trainer"] == "dagger" and meta["expert"] == "preview_lqr" and agent.base_agent is None
    env = gym.make("BallBeam-v0", **{**agent.env_kwargs, "reference": "square", "duration": 10.0})
    expert = agents.make("preview_lqr", AgentContext.from_env_config(env.unwrapped.config), safety=False)
    obs, _ = env.reset(seed=0)
    gaps, done = [], False
    while not done:
        u, _ = agent.predict(obs)
        gaps.append(abs(float(u[0]) - float(expert.predict(obs)[0][0])))
        obs, _, term, trunc, _ = env.step(u)
        done = term or trunc
    assert not term and len(gaps) == 1000
    assert max(gaps) < 0.5 and np.mean(gaps) < 0.05, (max(gaps), np.mean(gaps))
