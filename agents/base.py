"""The agent protocol, the registry of agent classes, and ``make`` / ``available``.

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
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import yaml
from numpy.typing import NDArray

from ballbeam_configs import config_path
from ballbeam_env.config import EnvConfig, ObservationSpec
from ballbeam_env.params import ConfigError, PlantParams, ScoreParams

__all__ = [
    "Agent",
    "ClassicalAgent",
    "AgentContext",
    "register_agent",
    "agent_classes",
    "available",
    "make",
    "load_preset",
    "config_dir",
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

    @classmethod
    def from_env_config(cls, cfg: EnvConfig) -> AgentContext:
        """The context matching an env's configuration (``env.unwrapped.config``)."""
        return cls(cfg.plant_params, cfg.observation, cfg.dt, cfg.limits.u_max, cfg.weights, cfg.duration)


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


def agent_classes() -> dict[str, type[ClassicalAgent]]:
    """Registered agent classes by kind."""
    _import_builtin()
    return {k: v[0] for k, v in _REGISTRY.items()}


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


# ---------------------------------------------------------------------------- presets
def config_dir() -> Path:
    """The folder of agent presets: ``$BALLBEAM_CONFIGS/agents`` or the shipped ``configs/agents``."""
    return config_path("agents")


def available() -> list[str]:
    """Names of the agent presets (the files ``configs/agents/*.yaml``)."""
    d = config_dir()
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


def load_preset(name: str) -> dict[str, Any]:
    """Read a preset file: ``{"agent": kind, "params": {...}, "safety": {...} or false, ...}``."""
    names = available()
    if name not in names:
        raise ConfigError(f"unknown agent {name!r}; available: {names}")
    path = config_dir() / f"{name}.yaml"
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: malformed YAML: {exc}") from None
    if not isinstance(data, Mapping) or "agent" not in data:
        raise ConfigError(f"{path}: a preset must be a mapping with an 'agent' key")
    allowed = {"agent", "description", "params", "safety"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    return dict(data)


def _import_builtin() -> None:
    # Importing the modules registers their classes.
    import agents.classical  # noqa: F401


def make(
    name: str,
    context: AgentContext | None = None,
    safety: bool | Mapping[str, Any] = True,
    **overrides: Any,
) -> Agent:
    """Build the agent of preset ``name``, behind the CBF safety filter unless ``safety=False``.

    Parameters
    ----------
    name : str
        A preset of :func:`available`.
    context : AgentContext, optional
        Plant parameters and observation layout (default: the env's defaults).
    safety : bool or Mapping
        ``False`` for no filter; a mapping overrides the preset's filter settings.
    **overrides
        Fields of the agent's config; unknown fields are an error.
    """
    _import_builtin()
    preset = load_preset(name)
    kind = preset["agent"]
    if kind not in _REGISTRY:
        raise ConfigError(f"preset {name!r} names agent class {kind!r}; known: {sorted(_REGISTRY)}")
    cls, cfg_cls = _REGISTRY[kind]
    params = dict(preset.get("params") or {})
    params.update(overrides)
    fields = {f.name for f in dataclasses.fields(cfg_cls)}
    unknown = sorted(set(params) - fields)
    if unknown:
        raise ConfigError(f"unknown field(s) {unknown} for agent {name!r}; allowed: {sorted(fields)}")
    try:
        cfg = cfg_cls(**params)
    except TypeError as exc:
        raise ConfigError(f"agent {name!r}: {exc}") from None
    ctx = context if context is not None else AgentContext()
    agent: Agent = cls(cfg, ctx)
    agent.name = name
    preset_safety = preset.get("safety", {})
    if safety is False or preset_safety is False and safety is True:
        return agent
    from agents.safety import SafetyFilter

    sopts = dict(preset_safety or {})
    if isinstance(safety, Mapping):
        sopts.update(safety)
    return SafetyFilter(agent, ctx, **sopts)
