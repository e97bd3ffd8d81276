"""Run one episode of an agent in an env, for tests and quick looks (the project's runner and
leaderboards are ``ballbeam_eval``'s)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["Episode", "run_episode"]


@dataclass
class Episode:
    """Samples of one episode (k = 0..n) and its score."""

    t: NDArray
    z: NDArray  # true (or measured on a rig) ball position, m
    z_ref: NDArray
    theta: NDArray
    u: NDArray  # input applied after sample k (u[-1] = 0: none after the last sample), V
    cost: dict[str, float] = field(default_factory=dict)
    terminated: bool = False


def run_episode(agent: Any, env: Any, seed: int | None = None, options: dict | None = None) -> Episode:
    """Reset ``env`` and ``agent``, step until the episode ends, return the samples and score."""
    obs, info = env.reset(seed=seed, options=options)
    if hasattr(agent, "reset"):
        agent.reset()
    ts, zs, rs, ths, us = [], [], [], [], []

    def record(info: dict[str, Any]) -> None:
        x = info.get("state", None)
        y = info["measurement"]
        ts.append(info["time"])
        zs.append(float(x[0]) if x is not None else float(y[0]))
        ths.append(float(x[2]) if x is not None else float(y[1]))
        rs.append(info["reference"])

    record(info)
    start = True
    while True:
        action, _ = agent.predict(obs, episode_start=np.array([start]), deterministic=True)
        start = False
        obs, _, terminated, truncated, info = env.step(action)
        us.append(info["voltage"])
        record(info)
        if terminated or truncated:
            break
    us.append(0.0)
    a = np.asarray
    return Episode(a(ts), a(zs), a(rs), a(ths), a(us), dict(info.get("episode_cost", {})), bool(terminated))
