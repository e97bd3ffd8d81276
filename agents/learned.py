"""Policies trained by ``train.py`` (stable-baselines3) behind the agents' ``predict`` protocol.

>>> import agents, gymnasium as gym
>>> agent = agents.load("pretrained/ppo")            # or "runs/ppo-0", "sac:runs/sac-0", a model.zip
>>> env = gym.make("BallBeam-v0", **{**agent.env_kwargs, "reference": "sine"})
>>> obs, info = env.reset(seed=0)
>>> action, _ = agent.predict(obs, deterministic=True)   # volts, shape (1,)

The agent takes the env's own observation: the features the policy was trained on (see
:mod:`agents.features`) and the saved normalisation are applied inside, and the policy's
action in [-1, 1] is turned back into volts (for residual policies, added to the classical agent's).
``agent.env_kwargs`` holds the ``BallBeam-v0`` settings it expects (observation, plant, noise); the
horizon and start are left at the course's.
"""

from __future__ import annotations

import json
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.base import Agent, AgentContext
from agents.features import LayoutError, Normalizer, PolicyInterface
from agents.run_record import ALGOS, NORM_FILE, RUN_FILE, ModelFileError, read_run_record
from ballbeam_env.config import EnvConfig, ObservationSpec
from ballbeam_env.params import ConfigError

__all__ = [
    "LearnedAgent",
    "load",
    "make_base_agent",
    "ModelFileError",
    "ALGOS",
    "RUN_FILE",
    "MODEL_FILE",
    "NORM_FILE",
]

MODEL_FILE = "model.zip"


def make_base_agent(name: str, env_config: EnvConfig) -> Agent:
    """The classical agent under a residual policy (no safety filter: it would hide the correction)."""
    from agents.presets import available, make

    known = available()
    if name not in known:
        raise ConfigError(f"residual agent {name!r} is not a classical agent preset; available: {known}")
    return make(name, context=AgentContext.from_env_config(env_config), safety=False)


class LearnedAgent(Agent):
    """A stable-baselines3 policy with its feature map, normalisation and (residual) base agent.

    Parameters
    ----------
    model : stable_baselines3.common.base_class.BaseAlgorithm
        The trained model; only ``model.predict`` is used.
    algo : str
        ``"ppo"``, ``"sac"`` or ``"td3"``.
    interface : agents.features.PolicyInterface
        Observation layout, feature map and action scaling the policy was trained with.
    normalizer : agents.features.Normalizer, optional
        Observation normalisation statistics (``None``: the policy takes raw features).
    base_agent : Agent, optional
        The classical agent of a residual policy.
    env_kwargs : Mapping, optional
        The ``BallBeam-v0`` settings the agent expects.
    """

    def __init__(
        self,
        model: Any,
        algo: str,
        interface: PolicyInterface,
        normalizer: Normalizer | None = None,
        base_agent: Agent | None = None,
        env_kwargs: Mapping[str, Any] | None = None,
        name: str | None = None,
        meta: Mapping[str, Any] | None = None,
    ):
        if interface.residual and base_agent is None:
            raise ValueError("a residual policy needs its base agent")
        self.model = model
        self.algo = algo
        self.interface = interface
        self.normalizer = normalizer
        self.base_agent = base_agent
        self.env_kwargs: dict[str, Any] = dict(env_kwargs or {})
        self.name = name or algo
        self.meta = dict(meta or {})
        self.obs_spec: ObservationSpec = interface.obs

    @property
    def context(self) -> AgentContext:
        """The :class:`AgentContext` of the env the agent expects (for a safety filter)."""
        return AgentContext.from_env_config(EnvConfig.from_kwargs(**self.env_kwargs))

    def reset(self) -> None:
        if self.base_agent is not None:
            self.base_agent.reset()

    def predict(
        self,
        observation: NDArray,
        state: Any = None,
        episode_start: NDArray | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray, Any]:
        single = np.ndim(observation) == 1
        obs = self.interface.check(observation)  # LayoutError naming both layouts
        n = obs.shape[0]
        finite = np.all(np.isfinite(obs), axis=1)
        if not finite.all():
            bad = [self.obs_spec.names()[i] for i in np.flatnonzero(~np.isfinite(obs[~finite][0]))[:5]]
            warnings.warn(
                f"{self.name}: non-finite observation entries {bad}; commanding 0 V",
                RuntimeWarning,
                stacklevel=2,
            )
            obs = np.where(np.isfinite(obs), obs, 0.0)
        u_agent = None
        if self.base_agent is not None:
            start = None if episode_start is None else np.asarray(episode_start, bool).reshape(n)
            base_in = obs[0] if single else obs
            base_start = None if start is None else (start[:1] if single else start)
            act, _ = self.base_agent.predict(base_in, episode_start=base_start, deterministic=True)
            u_agent = np.asarray(act, dtype=np.float64).reshape(n)
        x = self.interface.features(obs, u_agent)
        if self.normalizer is not None:
            x = self.normalizer(x)
        a, _ = self.model.predict(x, deterministic=deterministic)
        a = np.asarray(a, dtype=np.float64).reshape(n, 1)
        if not np.all(np.isfinite(a)):
            warnings.warn(
                f"{self.name}: the policy returned a non-finite action; commanding 0 V",
                RuntimeWarning,
                stacklevel=2,
            )
            a = np.where(np.isfinite(a), a, 0.0)
        u = self.interface.volts(a, u_agent)
        u[~finite] = 0.0
        out = u.astype(np.float32).reshape(n, 1)
        return (out[0] if single else out), state


# ---------------------------------------------------------------------------- loading
def _zip_algo(path: Path) -> str | None:
    """The algorithm that wrote an SB3 model zip, from its policy class's module."""
    try:
        with zipfile.ZipFile(path) as zf:
            data = json.loads(zf.read("data").decode())
    except (zipfile.BadZipFile, KeyError, ValueError, OSError) as exc:
        raise ModelFileError(f"{path} is not a stable-baselines3 model file ({exc})") from None
    module = str((data.get("policy_class") or {}).get("__module__", ""))
    for algo in ALGOS:
        if f"stable_baselines3.{algo}." in module:
            return algo
    # PPO's policy class lives in stable_baselines3.common; its hyperparameters tell it apart
    if "stable_baselines3.common" in module:
        if "clip_range" in data and "n_epochs" in data:
            return "ppo"
    return None


def _resolve(path: Path) -> tuple[Path, Path]:
    """(model file, run folder) for a run folder, a ``best/`` folder or a model zip."""
    if path.is_dir():
        if (path / "best" / MODEL_FILE).is_file():
            return path / "best" / MODEL_FILE, path
        if (path / MODEL_FILE).is_file():
            return path / MODEL_FILE, path if (path / RUN_FILE).is_file() else path.parent
        raise ModelFileError(
            f"{path} holds no trained model ({MODEL_FILE} or best/{MODEL_FILE}); is it a train.py run folder?"
        )
    if path.is_file():
        run = path.parent if (path.parent / RUN_FILE).is_file() else path.parent.parent
        return path, run
    raise ModelFileError(f"no such model file or run folder: {path}")


def load(
    path: str | Path, algo: str | None = None, safety: bool | Mapping[str, Any] = False, device: str = "cpu"
) -> Agent:
    """Load a policy trained by ``train.py`` as an agent with the ``predict`` protocol.

    Parameters
    ----------
    path : str or Path
        A run folder (its ``best/`` model if there is one, else its final ``model.zip``), a model
        zip inside one, or ``"ppo:PATH"`` / ``"sac:PATH"`` / ``"td3:PATH"``.
    algo : str, optional
        The algorithm the file must hold (also given by the ``algo:`` prefix).
    safety : bool or Mapping
        Wrap the agent in the CBF safety filter (``agents.safety.SafetyFilter``); a mapping gives
        the filter's options.
    device : str
        Torch device for the policy.

    Raises
    ------
    ModelFileError
        Missing or corrupt files, or a model of another algorithm or observation layout than
        asked or than its run records (the message names both).
    """
    spec = str(path)
    head, sep, rest = spec.partition(":")
    if sep and head.lower() in ALGOS:
        if algo is not None and algo.lower() != head.lower():
            raise ModelFileError(f"{spec!r} names {head} but algo={algo!r} was asked")
        algo, path = head.lower(), rest
    elif algo is not None and algo.lower() not in ALGOS:
        raise ModelFileError(f"unknown algorithm {algo!r}; allowed: {list(ALGOS)}")
    algo = algo.lower() if algo else None
    model_path, run_dir = _resolve(Path(path))
    run_file = run_dir / RUN_FILE
    if not run_file.is_file():
        raise ModelFileError(
            f"{model_path}: no {RUN_FILE} in {run_dir}; a train.py run folder keeps one "
            "beside its model (it records the algorithm, features and env)"
        )
    record = read_run_record(run_file)
    meta, iface, env_kwargs = record.data, record.interface, record.env_kwargs
    desc = meta["interface"]
    run_algo = record.algo
    file_algo = _zip_algo(model_path)
    if file_algo is not None and file_algo != run_algo:
        raise ModelFileError(
            f"{model_path} holds a {file_algo.upper()} model but its run {run_file} "
            f"records {str(run_algo).upper()}"
        )
    found = file_algo or run_algo
    if algo is not None and found != algo:
        raise ModelFileError(
            f"{model_path} holds a {str(found).upper()} model, not {algo.upper()} as asked "
            f"(use {found}:{path})"
        )
    algo = found

    from stable_baselines3 import PPO, SAC, TD3

    cls = {"ppo": PPO, "sac": SAC, "td3": TD3}[algo]
    custom = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0, "clip_range": lambda _: 0.0}
    try:
        model = cls.load(str(model_path), device=device, custom_objects=custom)
    except Exception as exc:  # SB3 raises many kinds on a corrupt or foreign zip
        raise ModelFileError(f"{model_path}: cannot load as a {algo.upper()} model: {exc}") from None
    shape = tuple(model.observation_space.shape)
    if shape != (iface.size,):
        raise ModelFileError(
            f"{model_path}: the policy takes {shape[0] if shape else shape} inputs, but the observation layout "
            f"of its run ({desc['observation']!r}, {desc['preview_points']} preview points over "
            f"{desc['preview_horizon']} s, stride {desc['preview_stride']}) gives {iface.size}"
        )
    normalizer = None
    norm_file = model_path.parent / NORM_FILE
    if record.normalize_obs:
        try:
            normalizer = Normalizer.from_dict(json.loads(norm_file.read_text()), iface.size, str(norm_file))
        except OSError:
            raise ModelFileError(
                f"{model_path}: its run normalises observations but {norm_file} is missing"
            ) from None
        except (ValueError, LayoutError) as exc:
            raise ModelFileError(f"{norm_file}: {exc}") from None
    base = None
    if record.residual:
        base = make_base_agent(record.residual, EnvConfig.from_kwargs(**env_kwargs))
    name = record.name or f"{algo}:{Path(path)}"
    agent: Agent = LearnedAgent(model, algo, iface, normalizer, base, env_kwargs, name=name, meta=meta)
    if safety:
        from agents.safety import SafetyFilter

        opts = dict(safety) if isinstance(safety, Mapping) else {}
        wrapped = SafetyFilter(agent, agent.context, **opts)
        wrapped.env_kwargs = agent.env_kwargs
        return wrapped
    return agent
