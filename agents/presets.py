"""Agent presets: the files ``configs/agents/NAME.yaml``, and ``make`` / ``available``.

A preset names a registered agent class (``agent:``), its parameters and the safety filter's
settings (``safety:``, or ``false`` for none). Importing this module registers the built-in
classical agents (:mod:`agents.classical`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import agents.classical  # noqa: F401  (importing it registers the built-in agent classes)
from agents.base import Agent, AgentContext, ClassicalAgent, registered
from agents.safety import SafetyFilter
from ballbeam_configs import config_path
from ballbeam_env.params import ConfigError
from ballbeam_env.validation import check_keys
from ballbeam_env.yaml_io import read_yaml

__all__ = ["agent_classes", "available", "config_dir", "load_preset", "make", "preset_config"]


def agent_classes() -> dict[str, type[ClassicalAgent]]:
    """Registered agent classes by kind."""
    return {k: v[0] for k, v in registered().items()}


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
    data = read_yaml(path)  # ConfigError naming the file on malformed YAML or a key given twice
    if not isinstance(data, Mapping) or "agent" not in data:
        raise ConfigError(f"{path}: a preset must be a mapping with an 'agent' key")
    check_keys(str(path), data, {"agent", "description", "params", "safety"})
    return dict(data)


def preset_config(name: str, **overrides: Any) -> tuple[dict[str, Any], type[ClassicalAgent], Any]:
    """Read preset ``name`` and validate its parameters, without building the agent.

    Parameters
    ----------
    name : str
        A preset of :func:`available`.
    **overrides
        Fields of the agent's config, over the preset's ``params``.

    Returns
    -------
    tuple
        The preset (:func:`load_preset`), its registered agent class, and the agent's config:
        the class's config dataclass built from the parameters (what :func:`make` builds the
        agent from).

    Raises
    ------
    ConfigError
        An unknown agent class or parameter, or a parameter of the wrong type or out of range
        (the message names the key).
    """
    preset = load_preset(name)
    kind = preset["agent"]
    registry = registered()
    if kind not in registry:
        raise ConfigError(f"preset {name!r} names agent class {kind!r}; known: {sorted(registry)}")
    cls, cfg_cls = registry[kind]
    params = dict(preset.get("params") or {})
    params.update(overrides)
    fields = {f.name for f in dataclasses.fields(cfg_cls)}
    check_keys(f"the parameters of agent {name!r}", params, fields)
    try:
        cfg = cfg_cls(**params)
    except TypeError as exc:
        raise ConfigError(f"agent {name!r}: {exc}") from None
    return preset, cls, cfg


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
    preset, cls, cfg = preset_config(name, **overrides)
    ctx = context if context is not None else AgentContext()
    agent: Agent = cls(cfg, ctx)
    agent.name = name
    preset_safety = preset.get("safety", {})
    if safety is False or preset_safety is False and safety is True:
        return agent
    sopts = dict(preset_safety or {})
    if isinstance(safety, Mapping):
        sopts.update(safety)
    return SafetyFilter(agent, ctx, **sopts)
