"""Course evaluation of any agent on seeded ``random`` trajectories, all episodes stepped together.

Used by the training callback (model selection on validation seeds) and by the tests; the
leaderboard numbers come from ``evaluate.py``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

import ballbeam_env  # noqa: F401  (registers BallBeam-v0)
from agents.rollout import run_episodes
from ballbeam_train.config import ENV_ID

__all__ = ["course_scores", "summarize"]


def course_scores(
    agent: Any,
    env_kwargs: Mapping[str, Any],
    seeds: Sequence[int],
    reference: Any = "random",
    duration: float = 90.0,
    x0: Sequence[float] | None = None,
) -> list[dict[str, float]]:
    """Run ``agent`` once per seed (deterministic actions) and return each run's ``episode_cost``.

    All runs start from the course's ``[0, 0, -55 deg, 0]`` unless ``x0`` is given; a run that
    stops early has ``total = inf`` and ``stop_reason`` / ``stop_time`` set.
    """
    kw = {**dict(env_kwargs), "reference": reference, "duration": duration}
    if x0 is not None:
        kw["x0"] = list(x0)
    n = len(seeds)
    if n == 0:
        return []
    n_steps = ballbeam_env.EnvConfig.from_kwargs(**kw).n_steps
    envs = []
    try:
        for _ in range(n):
            envs.append(gym.make(ENV_ID, max_episode_steps=n_steps, disable_env_checker=True, **kw))
        results = []
        for ep in run_episodes(agent, envs, seeds):
            res = dict(ep.cost)
            if ep.terminated:
                res["stop_reason"] = ep.stop_reason
                res["stop_time"] = float(ep.t[-1])
            results.append(res)
        return results
    finally:
        for e in envs:
            e.close()


def summarize(results: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Mean and standard deviation of the totals (inf if any run stopped), and the failures."""
    totals = np.array([r["total"] for r in results], dtype=float)
    failed = int(np.sum(~np.isfinite(totals)))
    finite = totals[np.isfinite(totals)]
    return {
        "mean": float(totals.mean()) if failed == 0 else math.inf,
        "std": float(totals.std()) if failed == 0 else math.inf,
        "finite_mean": float(finite.mean()) if finite.size else math.inf,
        "failed": failed,
        "n": int(totals.size),
    }
