"""Helpers of the training tests: a ``train.py`` command line and a shipped model's first seconds."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent


def train_argv(config: Path, out: Path, *extra: str, algo: str = "ppo", vec: str = "dummy") -> list[str]:
    """``train.py``'s arguments for a run of ``config`` into ``out`` without a progress bar."""
    return ["--algo", algo, "--config", str(config), "--out", str(out), "--vec", vec, "--no-progress", *extra]


def shipped_model(name: str) -> tuple[Any, dict[str, Any], Path]:
    """``pretrained/NAME`` loaded as PPO's, its run record and its folder (the test is skipped
    where the folder holds no model)."""
    import agents

    path = REPO / "pretrained" / name
    if not (path / "model.json").is_file():
        pytest.skip(f"pretrained/{name} is not there")
    agent = agents.load(path, algo="ppo")
    return agent, json.loads((path / "run.json").read_text()), path


def stops_in_the_first_seconds(agent: Any, episode_start: bool = True) -> bool:
    """Whether the agent's run of the sine course, cut to 2 s, ends by termination (the ball off
    the beam, a limit); ``episode_start`` passes the episode's first-step flags to ``predict``."""
    env = gym.make("BallBeam-v0", **{**agent.env_kwargs, "reference": "sine", "duration": 2.0})
    obs, _ = env.reset(seed=0)
    done, k = False, 0
    while not done:
        if episode_start:
            act, _ = agent.predict(obs, episode_start=np.array([k == 0]))
        else:
            act, _ = agent.predict(obs)
        obs, _, term, trunc, _ = env.step(act)
        done, k = term or trunc, k + 1
    return bool(term)
