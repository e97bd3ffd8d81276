"""The zero agent: u = 0 V (for tests and as the floor of the leaderboard)."""

from __future__ import annotations

from dataclasses import dataclass

from numpy.typing import NDArray

from agents.base import ClassicalAgent, register_agent

__all__ = ["ZeroAgent", "ZeroConfig"]


@dataclass(frozen=True)
class ZeroConfig:
    """No settings."""


@register_agent("zero")
class ZeroAgent(ClassicalAgent):
    """Always 0 V: the servo coasts to rest and the ball rolls off (the run stops early)."""

    Config = ZeroConfig

    def act(self, obs: NDArray) -> float:
        return 0.0
