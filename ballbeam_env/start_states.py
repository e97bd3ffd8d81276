"""Start states drawn at random at every reset (training's start-state distribution).

One sampler for every way an env is stepped: :class:`~ballbeam_env.env.BallBeamEnv` under a
training wrapper (``reset(options={"x0": sampler.draw(rng)})``) and
:class:`~ballbeam_env.vector_env.BallBeamVectorEnv` (``start_states=sampler``, drawn at every
reset and autoreset). Each env draws from a stream of its own, :func:`start_state_rng` of the
env's seed, so env ``i`` of a vector env reset with seed ``s`` starts where a single env reset
with seed ``s + i`` starts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ballbeam_env.config import DEFAULT_X0
from ballbeam_env.params import ConfigError

__all__ = ["TESTER_X0", "StartStateSampler", "start_state_rng"]

TESTER_X0 = (-0.19, 0.0, 0.0, 0.0)  # the course tester's start: the ball at the safe edge, level
_STREAM_TAG = 0x5EED  # the start states' stream of an env seeded s: default_rng([s, 0x5EED])


def start_state_rng(seed: int | None) -> np.random.Generator:
    """The start-state generator of an env reset with ``seed`` (fresh entropy for None)."""
    return np.random.default_rng(None if seed is None else [int(seed), _STREAM_TAG])


@dataclass(frozen=True)
class StartStateSampler:
    """With probability ``course`` the course's start ``[0, 0, -55 deg, 0]``, with ``tester`` the
    tester's ``[-0.19, 0, 0, 0]``, otherwise uniform in the box ``|x_j| <= box[j]`` (m, m/s,
    rad, rad/s)."""

    course: float = 0.5
    tester: float = 0.1
    box: tuple[float, float, float, float] = (0.05, 0.05, 0.1, 0.2)

    def __post_init__(self) -> None:
        if not (0.0 <= self.course <= 1.0 and 0.0 <= self.tester <= 1.0 and self.course + self.tester <= 1.0):
            raise ConfigError(
                f"start states: course = {self.course!r}, tester = {self.tester!r}; allowed "
                "probabilities in [0, 1] with course + tester <= 1"
            )
        box = tuple(float(v) for v in self.box)
        if len(box) != 4 or not all(0.0 <= v < np.inf for v in box):
            raise ConfigError(f"start states: box = {self.box!r}; allowed four finite half-widths >= 0")
        object.__setattr__(self, "box", box)

    def draw(self, rng: np.random.Generator) -> tuple[float, float, float, float]:
        """One start state from ``rng`` (one uniform draw, and four more for a box state)."""
        p = rng.random()
        if p < self.course:
            return tuple(DEFAULT_X0)  # type: ignore[return-value]
        if p < self.course + self.tester:
            return TESTER_X0
        return tuple(float(v) for v in rng.uniform(-np.array(self.box), np.array(self.box)))  # type: ignore[return-value]
