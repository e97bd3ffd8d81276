"""Policies trained by ``train.py`` (stable-baselines3) behind the agents' ``predict`` protocol.

>>> import agents, gymnasium as gym
>>> agent = agents.load("pretrained/ppo")            # or "runs/ppo-0", "sac:runs/sac-0"
>>> env = gym.make("BallBeam-v0", **{**agent.env_kwargs, "reference": "sine"})
>>> obs, info = env.reset(seed=0)
>>> action, _ = agent.predict(obs, deterministic=True)   # volts, shape (1,)

The agent takes the env's own observation: the features the policy was trained on (see
:mod:`agents.features`) and the saved normalisation are applied inside, and the policy's
action in [-1, 1] is turned back into volts (for residual policies, added to the classical agent's).
``agent.env_kwargs`` holds the ``BallBeam-v0`` settings it expects (observation, plant, noise); the
horizon and start are left at the course's.

Loading unpickles nothing (:mod:`agents.model_file`); a plain stable-baselines3 ``model.zip``
needs ``agents.load(path, trusted=True)``, because SB3's own loader unpickles its data entries.
"""

from __future__ import annotations

import json
import warnings
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.base import Agent, AgentContext
from agents.features import LayoutError, Normalizer, PolicyInterface
from agents.model_file import MODEL_JSON, MODEL_PT, UNSAFE_ZIP, load_policy
from agents.run_record import (
    ALGOS,
    NORM_FILE,
    RUN_FILE,
    ModelFileError,
    RunRecord,
    read_json,
    read_run_record,
)
from ballbeam_env.config import EnvConfig, ObservationSpec
from ballbeam_env.params import ConfigError

__all__ = [
    "LearnedAgent",
    "load",
    "base_safety_options",
    "make_base_agent",
    "split_voltage_stage",
    "load_sb3_zip",
    "zip_algo",
    "ModelFileError",
    "ALGOS",
    "RUN_FILE",
    "MODEL_FILE",
    "MODEL_JSON",
    "MODEL_PT",
    "NORM_FILE",
]

MODEL_FILE = "model.zip"  # a stable-baselines3 zip: loaded only with trusted=True


def make_base_agent(name: str, env_config: EnvConfig) -> Agent:
    """The classical agent under a residual policy (no safety filter: it would hide the correction)."""
    from agents.presets import available, make

    known = available()
    if name not in known:
        raise ConfigError(f"residual agent {name!r} is not a classical agent preset; available: {known}")
    return make(name, context=AgentContext.from_env_config(env_config), safety=False)


def base_safety_options(name: str) -> dict[str, Any]:
    """The filter settings of the classical preset ``name`` (``{}`` when it has none or refuses the
    filter), which a residual policy on it runs behind by default."""
    from agents.presets import load_preset

    opts = load_preset(name).get("safety", {})
    return dict(opts) if isinstance(opts, Mapping) else {}


def _command(u: float) -> float:
    return u


def split_voltage_stage(agent: Agent) -> Callable[[NDArray], NDArray]:
    """Make ``agent.predict`` return its command before its voltage stage; return that stage.

    The hardware trackers (:class:`~agents.preview_hw.PreviewHWAgent` and its subclasses) turn
    their command into a voltage in ``_voltage`` (the deadzone band, the deadzone's inversion); a
    command residual (``residual_on = "command"``) adds its correction in between. The agent's own
    method is used, never a copy of it: ``stage(agent.predict(obs))`` is the agent's voltage.
    """
    stage = getattr(type(agent), "_voltage", None)
    if stage is None:
        raise ConfigError(
            f"{getattr(agent, 'name', agent)!r} has no voltage stage to put a command residual before"
        )
    agent._voltage = _command  # the instance's (and its batch clones') stage is the identity

    def volts(u: NDArray) -> NDArray:
        return np.array([stage(agent, x) for x in np.asarray(u, dtype=np.float64).reshape(-1).tolist()])

    return volts


class LearnedAgent(Agent):
    """A stable-baselines3 policy with its feature map, normalisation and (residual) base agent.

    Parameters
    ----------
    model : stable_baselines3.common.policies.BasePolicy or BaseAlgorithm
        The trained policy (or an SB3 model); only ``model.predict(x, deterministic=...)`` is used.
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
    name : str, optional
        The name on the leaderboard (default: ``algo``).
    meta : Mapping, optional
        The run record's data.
    safety_options : Mapping, optional
        The safety filter's settings for this agent (:class:`agents.safety.SafetyConfig` fields;
        :func:`load` gives a residual its base preset's).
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
        safety_options: Mapping[str, Any] | None = None,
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
        # The filter settings it runs behind by default: a residual's base preset's (a residual on
        # a _hw preset is built for the rig, as its base is: the rig's start set); none for a plain policy.
        self.safety_options: dict[str, Any] = dict(safety_options or {})
        self.obs_spec: ObservationSpec = interface.obs
        self._stage = split_voltage_stage(base_agent) if interface.residual_on == "command" else None
        self._history = None  # the history features' memory (agents.features.FeatureHistory)

    @property
    def context(self) -> AgentContext:
        """The :class:`AgentContext` of the env the agent expects (for a safety filter)."""
        return AgentContext.from_env_config(EnvConfig.from_kwargs(**self.env_kwargs))

    def reset(self) -> None:
        self._history = None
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
        start = None if episode_start is None else np.asarray(episode_start, bool).reshape(n)
        if self.base_agent is not None:
            base_in = obs[0] if single else obs
            base_start = None if start is None else (start[:1] if single else start)
            act, _ = self.base_agent.predict(base_in, episode_start=base_start, deterministic=True)
            u_agent = np.asarray(act, dtype=np.float64).reshape(n)
        history = self._history
        if self.interface.history is not None and (history is None or history.n != n):
            history = self._history = self.interface.new_history(n)  # a new batch: every env starts
        x = self.interface.features(obs, u_agent, history, start)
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
        u = self.interface.volts(a, u_agent, self._stage)
        u[~finite] = 0.0
        out = u.astype(np.float32).reshape(n, 1)
        return (out[0] if single else out), state


# ---------------------------------------------------------------------------- loading
def zip_algo(path: Path) -> str | None:
    """The algorithm that wrote an SB3 model zip, from its policy class's module (read as JSON text,
    never unpickled)."""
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


def _resolve(path: Path) -> tuple[Path, Path, bool]:
    """(model folder or zip, run folder, safe) for a run folder, a ``best/`` folder or a model file.

    A folder's safe model (``model.json`` + ``model.pt``) is preferred to an SB3 ``model.zip``, its
    ``best/`` model to its final one.
    """
    if path.is_dir():
        for folder in (path / "best", path):
            if (folder / MODEL_JSON).is_file():
                return folder, path if folder != path or (path / RUN_FILE).is_file() else path.parent, True
            if (folder / MODEL_FILE).is_file():
                run = path if folder != path or (path / RUN_FILE).is_file() else path.parent
                return folder / MODEL_FILE, run, False
        raise ModelFileError(
            f"{path} holds no trained model ({MODEL_JSON} + {MODEL_PT}, best/{MODEL_JSON}, or a "
            f"stable-baselines3 {MODEL_FILE}); is it a train.py run folder?"
        )
    if path.is_file():
        run = path.parent if (path.parent / RUN_FILE).is_file() else path.parent.parent
        if path.name in (MODEL_JSON, MODEL_PT):
            return path.parent, run, True
        return path, run, False
    raise ModelFileError(f"no such model file or run folder: {path}")


def load_sb3_zip(path: Path, algo: str, device: str) -> Any:
    """A stable-baselines3 zip through SB3's own ``load``: this unpickles; trusted files only."""
    from stable_baselines3 import PPO, SAC, TD3

    cls = {"ppo": PPO, "sac": SAC, "td3": TD3}[algo]
    custom = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0, "clip_range": lambda _: 0.0}
    try:
        return cls.load(str(path), device=device, custom_objects=custom)
    except Exception as exc:  # noqa: BLE001 - SB3 raises many kinds on a corrupt or foreign zip
        raise ModelFileError(f"{path}: cannot load as a {algo.upper()} model: {exc}") from None


def _parse_spec(path: str | Path, algo: str | None) -> tuple[str, str | None]:
    """``"ppo:PATH"`` or a path, and the asked algorithm, checked."""
    spec = str(path)
    head, sep, rest = spec.partition(":")
    if sep and head.lower() in ALGOS:
        if algo is not None and algo.lower() != head.lower():
            raise ModelFileError(f"{spec!r} names {head} but algo={algo!r} was asked")
        return rest, head.lower()
    if algo is not None and algo.lower() not in ALGOS:
        raise ModelFileError(f"unknown algorithm {algo!r}; allowed: {list(ALGOS)}")
    return spec, algo.lower() if algo else None


def _policy(target: Path, safe: bool, record: RunRecord, asked: str | None, trusted: bool, device: str):
    """The policy (or SB3 model) at ``target``, checked against the run record and the asked algorithm."""
    run_file = f"its run's {RUN_FILE}"
    if safe:
        policy, mrec = load_policy(target, device)
        found, size = mrec.algo, mrec.observation_size
        if mrec.action_bound != record.interface.action_bound:
            raise ModelFileError(
                f"{target / MODEL_JSON}: action bound {mrec.action_bound}, but {run_file} interface "
                f"gives {record.interface.action_bound}"
            )
    else:
        found = zip_algo(target)
        if not trusted:
            raise ModelFileError(UNSAFE_ZIP.format(path=target))
    if found is not None and found != record.algo:
        raise ModelFileError(
            f"{target} holds a {found.upper()} model but {run_file} records {record.algo.upper()}"
        )
    found = found or record.algo
    if asked is not None and found != asked:
        raise ModelFileError(
            f"{target} holds a {found.upper()} model, not {asked.upper()} as asked (use {found}:PATH)"
        )
    if not safe:
        policy = load_sb3_zip(target, found, device)
        size = policy.observation_space.shape[0]
    if size != record.interface.size:
        d = record.data["interface"]
        raise ModelFileError(
            f"{target}: the policy takes {size} inputs, but the observation layout "
            f"of its run ({d['observation']!r}, {d['preview_points']} preview points over "
            f"{d['preview_horizon']} s, stride {d['preview_stride']}) gives {record.interface.size}"
        )
    return policy, found


def _normalizer(folder: Path, record: RunRecord) -> Normalizer | None:
    if not record.normalize_obs:
        return None
    norm_file = folder / NORM_FILE
    if not norm_file.is_file():
        raise ModelFileError(f"{folder}: its run normalises observations but {norm_file} is missing")
    try:
        return Normalizer.from_dict(
            read_json(norm_file, "normalisation file"), record.interface.size, str(norm_file)
        )
    except LayoutError as exc:  # (its message starts with the file's path)
        raise ModelFileError(str(exc)) from None


def _require_rl_stack() -> None:
    try:
        import stable_baselines3  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        raise ImportError(
            f"agents.load needs torch and stable-baselines3 ({exc}); install the RL extra "
            "(the CPU torch build first): pip install -e '.[rl]'"
        ) from None


def load(
    path: str | Path,
    algo: str | None = None,
    safety: bool | Mapping[str, Any] = False,
    device: str = "cpu",
    trusted: bool = False,
) -> Agent:
    """Load a policy trained by ``train.py`` as an agent with the ``predict`` protocol.

    Nothing is unpickled: the policy is rebuilt from the run's ``run.json`` and the model's
    ``model.json`` (validated JSON) and its weights read from ``model.pt`` with ``weights_only``
    (:mod:`agents.model_file`).

    Parameters
    ----------
    path : str or Path
        A run folder (its ``best/`` model if there is one, else its final model), a model folder
        or file inside one, or ``"ppo:PATH"`` / ``"sac:PATH"`` / ``"td3:PATH"``.
    algo : str, optional
        The algorithm the file must hold (also given by the ``algo:`` prefix).
    safety : bool or Mapping
        Wrap the agent in the CBF safety filter (``agents.safety.SafetyFilter``), with the
        agent's ``safety_options`` (a residual's base preset's settings); a mapping overrides them.
    device : str
        Torch device for the policy.
    trusted : bool
        Also load a plain stable-baselines3 ``model.zip`` (runs saved before the safe format, or
        made elsewhere) through SB3's ``load``. **That unpickles the zip's data entries, which can
        run any code the file's author chose.** Only for files you made or trust; without it such
        a zip is refused with a :class:`ModelFileError`.

    Raises
    ------
    ModelFileError
        Missing, corrupt or (without ``trusted``) unsafe files, or a model of another algorithm or
        observation layout than asked or than its run records (the message names both).
    """
    path, asked = _parse_spec(path, algo)
    target, run_dir, safe = _resolve(Path(path))
    _require_rl_stack()
    run_file = run_dir / RUN_FILE
    if not run_file.is_file():
        raise ModelFileError(
            f"{target}: no {RUN_FILE} in {run_dir}; a train.py run folder keeps one "
            "beside its model (it records the algorithm, features and env)"
        )
    record = read_run_record(run_file)
    policy, found = _policy(target, safe, record, asked, trusted, device)
    normalizer = _normalizer(target if safe else target.parent, record)
    env_kwargs = record.env_kwargs
    base = make_base_agent(record.residual, EnvConfig.from_kwargs(**env_kwargs)) if record.residual else None
    name = record.name or f"{found}:{Path(path)}"
    agent = LearnedAgent(
        policy, found, record.interface, normalizer, base, env_kwargs, name=name, meta=record.data,
        safety_options=base_safety_options(record.residual) if record.residual else None,
    )  # fmt: skip
    if safety:
        from agents.safety import SafetyFilter

        opts = dict(agent.safety_options)
        if isinstance(safety, Mapping):
            opts.update(safety)
        wrapped = SafetyFilter(agent, agent.context, **opts)
        wrapped.env_kwargs = agent.env_kwargs
        return wrapped
    return agent
