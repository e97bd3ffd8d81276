"""The agent protocol, the context an agent may know, and the registry of agent classes.

Every agent, classical or learned, has stable-baselines3's signature::

    action, state = agent.predict(observation, state=None, episode_start=None, deterministic=True)
    agent.reset()

Classical agents read only the observation the env documents (EKF estimate, reference and its
preview, last voltage, time; see :class:`ballbeam_env.ObservationSpec`) plus the parameters in an
:class:`AgentContext`. They never see the true state or an env object.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from ballbeam_env.config import EnvConfig, ObservationSpec
from ballbeam_env.params import EKFParams, HardwareParams, PlantParams, ScoreParams

__all__ = [
    "Agent",
    "ClassicalAgent",
    "AgentContext",
    "register_agent",
    "registered",
]


@dataclass(frozen=True)
class AgentContext:
    """What an agent may know besides its observation: the plant model and the env's layout."""

    plant: PlantParams = PlantParams()
    obs: ObservationSpec = ObservationSpec()
    dt: float = 0.01  # control period, s
    u_max: float = 10.0  # input saturation, V
    weights: ScoreParams = ScoreParams()
    duration: float = 90.0  # episode horizon, s
    ekf: EKFParams = EKFParams()  # the env's EKF tuning (the safety filter replicates its covariance)
    plant_model: str = "ideal"  # the env's plant: "ideal" (eq. 1) or "friction" (eqs. 17-18)
    hardware: HardwareParams = HardwareParams()  # the env's sensor noise, encoder and input delay
    z_stop: float = 0.25  # the run stops when |z| exceeds this (LimitParams.z_stop), m

    @classmethod
    def from_env_config(cls, cfg: EnvConfig) -> AgentContext:
        """The context matching an env's configuration (``env.unwrapped.config``)."""
        return cls(
            cfg.plant_params, cfg.observation, cfg.dt, cfg.limits.u_max, cfg.weights, cfg.duration,
            cfg.ekf, cfg.plant, cfg.hardware, cfg.limits.z_stop,
        )  # fmt: skip


class Agent:
    """Base of every agent: stable-baselines3's ``predict`` protocol and ``reset``."""

    name: str = "agent"

    def predict(
        self,
        observation: NDArray,
        state: Any = None,
        episode_start: NDArray | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray, Any]:
        raise NotImplementedError

    def reset(self) -> None:
        """Forget everything about the current episode (integrators, filters, warm starts)."""


_REGISTRY: dict[str, tuple[type[ClassicalAgent], type]] = {}


def register_agent(kind: str) -> Callable[[type[ClassicalAgent]], type[ClassicalAgent]]:
    """Class decorator: register an agent class under ``kind`` (the ``agent:`` key of presets)."""

    def deco(cls: type[ClassicalAgent]) -> type[ClassicalAgent]:
        if not dataclasses.is_dataclass(cls.Config):
            raise TypeError(f"{cls.__name__}.Config must be a dataclass")
        _REGISTRY[kind] = (cls, cls.Config)
        cls.kind = kind
        return cls

    return deco


def registered() -> dict[str, tuple[type[ClassicalAgent], type]]:
    """The registered ``kind -> (agent class, config class)`` (a copy; see :mod:`agents.presets`)."""
    return dict(_REGISTRY)


class ClassicalAgent(Agent):
    """An agent computed from one observation at a time, with per-episode state.

    Subclasses define a frozen dataclass ``Config`` (validated in its ``__post_init__``),
    :meth:`act` for one observation and :meth:`reset_state`. This base class validates
    shapes, handles batches (one copy of the per-episode state per env), ``episode_start`` and
    non-finite observations (0 V and a warning, never NaN).
    """

    Config: ClassVar[type] = object
    kind: ClassVar[str] = "classical"

    def __init__(self, config: Any = None, context: AgentContext | None = None):
        self.config = config if config is not None else self.Config()
        self.context = context if context is not None else AgentContext()
        self.obs_spec = self.context.obs
        self.name = self.kind
        self._clones: list[ClassicalAgent] | None = None
        self._obs_shape = (self.obs_spec.size,)
        self.reset_state()

    # -- to implement
    def act(self, obs: NDArray) -> float:
        """The voltage for one (finite) observation, in V."""
        raise NotImplementedError

    def reset_state(self) -> None:
        """Reset per-episode state."""

    # -- protocol
    def reset(self) -> None:
        self._clones = None
        self.reset_state()

    def predict(
        self,
        observation: NDArray,
        state: Any = None,
        episode_start: NDArray | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray, Any]:
        obs = np.asarray(observation, dtype=float)
        if obs.shape == self._obs_shape:
            if episode_start is not None and _first_flag(episode_start):
                self.reset_state()
            return np.array([self._safe_act(obs)], dtype=np.float32), state
        d = self._obs_shape[0]
        if obs.ndim == 2 and obs.shape[1] == d:
            n = obs.shape[0]
            if self._clones is None or len(self._clones) != n:
                self._clones = [copy.deepcopy(self) for _ in range(n)]
                for c in self._clones:
                    c._clones = None
                    c.reset_state()
            starts = (
                np.zeros(n, bool) if episode_start is None else np.asarray(episode_start, bool).reshape(n)
            )
            out = np.empty((n, 1), dtype=np.float32)
            for i, c in enumerate(self._clones):
                if starts[i]:
                    c.reset_state()
                out[i, 0] = c._safe_act(obs[i])
            return out, state
        raise ValueError(
            f"{self.name}: observation must have shape ({d},) or (n_envs, {d}) for the layout "
            f"{self.obs_spec}, got shape {obs.shape}"
        )

    def _safe_act(self, obs: NDArray) -> float:
        # A finite sum means every entry is finite; a non-finite one (an entry, or an overflow of
        # the sum) is checked entry by entry.
        if not math.isfinite(sum(obs.tolist())) and not np.all(np.isfinite(obs)):
            bad = [self.obs_spec.names()[i] for i in np.flatnonzero(~np.isfinite(obs))[:5]]
            warnings.warn(
                f"{self.name}: non-finite observation entries {bad}; commanding 0 V",
                RuntimeWarning,
                stacklevel=3,
            )
            return 0.0
        u = float(self.act(obs))
        if not math.isfinite(u):
            warnings.warn(
                f"{self.name}: computed a non-finite voltage; commanding 0 V", RuntimeWarning, stacklevel=3
            )
            return 0.0
        u_max = self.context.u_max
        return -u_max if u < -u_max else (u_max if u > u_max else u)


def _first_flag(flags: Any) -> bool:
    """The first entry of an ``episode_start`` flag array, as a bool."""
    if type(flags) is np.ndarray:
        return bool(flags.item(0))
    return bool(np.asarray(flags).reshape(-1)[0])
