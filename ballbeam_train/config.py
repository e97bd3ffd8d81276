"""Training configuration: YAML files keyed like rl-baselines3-zoo's, validated into dataclasses.

A file looks like the zoo's hyperparameter files, one top-level key per env id::

    BallBeam-v0:
      n_timesteps: 2.0e6
      policy: MlpPolicy
      n_envs: 4
      normalize: {norm_obs: true, norm_reward: false}
      policy_kwargs: {net_arch: {pi: [64, 64], vf: [64, 64]}, activation_fn: tanh, log_std_init: -1.0}
      env_kwargs: {duration: 20, termination_penalty: 1.0}
      learning_rate: lin_3e-4        # a float, or "lin_<float>" for a linear decay to 0
      n_steps: 1024
      ...
      ballbeam:                      # what the zoo has no key for (see BallBeamSettings)
        reward_scale: 2000
        start: {course: 0.5, tester: 0.1, uniform: 0.4}

Unlike the zoo, nothing is ``eval``-ed: ``policy_kwargs`` is a mapping, ``activation_fn`` a name
from :data:`ACTIVATIONS`, schedules are ``lin_<float>`` strings parsed as numbers. Unknown keys and
values of the wrong type or out of range raise :class:`~ballbeam_env.ConfigError` naming the key.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.features import RESIDUAL_ON, HistorySpec
from agents.model_file import ACTIVATIONS, POLICY_KWARGS
from agents.run_record import ALGOS
from ballbeam_env.config import EnvConfig
from ballbeam_env.params import ConfigError
from ballbeam_env.validation import check_bool, check_int, check_keys, check_number
from ballbeam_env.validation import key_name as _where
from ballbeam_env.yaml_io import read_yaml

__all__ = [
    "ALGOS",
    "ACTIVATIONS",
    "ENV_ID",
    "StartStates",
    "FeatureSettings",
    "ResidualSettings",
    "EvalSettings",
    "BallBeamSettings",
    "TrainConfig",
    "load_config",
    "parse_config",
    "linear_schedule",
    "TRAINING_ONLY_ENV_KEYS",
    "hardware_groups",
    "check_hardware_mix",
    "section_mapping",
    "section_number",
    "config_digest",
]

ENV_ID = "BallBeam-v0"
POLICIES = ("MlpPolicy",)
# Env options that only shape the training episodes; the agent's ``env_kwargs`` (the env it
# expects at evaluation) leave them out, so that evaluation runs are the course's.
TRAINING_ONLY_ENV_KEYS = (
    "duration",
    "x0",
    "reference",
    "reference_params",
    "amplitude",
    "period",
    "level",
    "termination_penalty",
)


# ---------------------------------------------------------------------------- value checks
# PyYAML (YAML 1.1) reads 1e6 and 1.0e6 as strings; YAML 1.2 and the zoo's files mean numbers.
_SCI = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$")


def _sci(v: Any) -> Any:
    return float(v) if isinstance(v, str) and _SCI.match(v.strip()) else v


def _float(
    owner: str,
    key: str,
    v: Any,
    lo: float = -math.inf,
    hi: float = math.inf,
    lo_open: bool = False,
    hi_open: bool = False,
) -> float:
    return check_number(owner, key, _sci(v), lo, hi, lo_open=lo_open, hi_open=hi_open)


def _int(owner: str, key: str, v: Any, lo: int, hi: int) -> int:
    v = _sci(v)
    if isinstance(v, float) and v.is_integer():  # YAML reads 2e6 as a float
        v = int(v)
    return check_int(owner, key, v, lo, hi)


def _bool(owner: str, key: str, v: Any) -> bool:
    return check_bool(owner, key, v)


def section_mapping(owner: str, data: Any, cls: type) -> Mapping[str, Any]:
    """A trainer's own config section (``imitation:``, ``ars:``) holding fields of the dataclass
    ``cls``: ``None`` reads as empty; not a mapping, or a key that is no field, is a :class:`ConfigError`."""
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{owner} must be a mapping, got {type(data).__name__}")
    check_keys(owner, data, {f.name for f in dataclasses.fields(cls)})
    return data


def section_number(
    owner: str,
    key: str,
    value: Any,
    int_ranges: Mapping[str, tuple[int, int]],
    float_ranges: Mapping[str, tuple[float, float, bool]],
) -> int | float:
    """A number of a trainer's section, checked against its range.

    ``int_ranges[key] = (lo, hi)`` for integers (an integral float such as ``1e4`` is taken as
    one), ``float_ranges[key] = (lo, hi, lo_open)`` otherwise; a string that reads as a float is
    one (YAML 1.1 reads ``1e-3`` as a string).
    """
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            pass
    if key in int_ranges:
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        lo, hi = int_ranges[key]
        return check_int(owner, key, value, lo, hi)
    lo, hi, lo_open = float_ranges[key]
    return check_number(owner, key, value, lo, hi, lo_open=lo_open)


def _mapping(owner: str, key: str, v: Any, allowed: set[str] | None = None) -> dict[str, Any]:
    if v is None:
        return {}
    if not isinstance(v, Mapping):
        raise ConfigError(f"{_where(owner, key)} must be a mapping, got {type(v).__name__} {v!r}")
    for k in v:
        if not isinstance(k, str):
            raise ConfigError(f"{_where(owner, key)}: keys must be strings, got {k!r}")
    if allowed is not None:
        check_keys(_where(owner, key), v, allowed)
    return dict(v)


def _schedule(owner: str, key: str, v: Any, lo: float, hi: float) -> float | str:
    """A positive number, or ``"lin_<number>"`` (linear decay from that number to 0)."""
    if isinstance(v, str):
        if not v.startswith("lin_"):
            raise ConfigError(f"{_where(owner, key)} = {v!r}: a schedule string must be 'lin_<number>'")
        try:
            start = float(v[4:])
        except ValueError:
            raise ConfigError(f"{_where(owner, key)} = {v!r}: 'lin_' must be followed by a number") from None
        _float(owner, key, start, lo, hi, lo_open=True)
        return f"lin_{start!r}"
    return _float(owner, key, v, lo, hi, lo_open=True)


def linear_schedule(value: float | str):
    """A number, or the SB3 schedule ``progress_remaining -> start * progress_remaining`` for ``lin_X``."""
    if isinstance(value, str):
        start = float(value[4:])

        def schedule(progress_remaining: float) -> float:
            return progress_remaining * start

        return schedule
    return value


def _train_freq(owner: str, key: str, v: Any) -> int | list:
    if isinstance(v, (list, tuple)):
        if len(v) != 2 or v[1] not in ("step", "episode"):
            raise ConfigError(f"{_where(owner, key)} must be an integer or [n, 'step'|'episode'], got {v!r}")
        return [_int(owner, key, v[0], 1, 10**9), v[1]]
    return _int(owner, key, v, 1, 10**9)


def _auto_or_float(owner: str, key: str, v: Any, lo: float, hi: float, allow_auto_init: bool) -> float | str:
    if isinstance(v, str):
        if v == "auto":
            return v
        if allow_auto_init and v.startswith("auto_"):
            try:
                init = float(v[5:])
            except ValueError:
                raise ConfigError(
                    f"{_where(owner, key)} = {v!r}: expected 'auto' or 'auto_<number>'"
                ) from None
            _float(owner, key, init, 0.0, hi, lo_open=True)
            return v
        raise ConfigError(f"{_where(owner, key)} = {v!r}: expected a number or 'auto'")
    return _float(owner, key, v, lo, hi)


def _opt_float(owner, key, v, lo, hi, lo_open=False):
    return None if v is None else _float(owner, key, v, lo, hi, lo_open=lo_open)


# The algorithms' own hyperparameters (keyword arguments of the SB3 class), with their checks.
_COMMON = {
    "learning_rate": lambda o, k, v: _schedule(o, k, v, 0.0, 1.0),
    "gamma": lambda o, k, v: _float(o, k, v, 0.0, 1.0),
    "stats_window_size": lambda o, k, v: _int(o, k, v, 1, 10**6),
}
_SDE = {  # generalised state-dependent exploration: PPO and SAC (TD3 has none)
    "use_sde": _bool,
    "sde_sample_freq": lambda o, k, v: _int(o, k, v, -1, 10**9),
}
_OFF_POLICY = {
    "buffer_size": lambda o, k, v: _int(o, k, v, 1, 10**8),
    "learning_starts": lambda o, k, v: _int(o, k, v, 0, 10**9),
    "batch_size": lambda o, k, v: _int(o, k, v, 1, 10**7),
    "tau": lambda o, k, v: _float(o, k, v, 0.0, 1.0),
    "train_freq": _train_freq,
    "gradient_steps": lambda o, k, v: _int(o, k, v, -1, 10**6),
    "optimize_memory_usage": _bool,
}
HYPERPARAMS: dict[str, dict[str, Any]] = {
    "ppo": {
        **_COMMON,
        **_SDE,
        "n_steps": lambda o, k, v: _int(o, k, v, 2, 10**7),
        "batch_size": lambda o, k, v: _int(o, k, v, 2, 10**7),
        "n_epochs": lambda o, k, v: _int(o, k, v, 1, 10**4),
        "gae_lambda": lambda o, k, v: _float(o, k, v, 0.0, 1.0),
        "clip_range": lambda o, k, v: _schedule(o, k, v, 0.0, 10.0),
        "clip_range_vf": lambda o, k, v: _opt_float(o, k, v, 0.0, 1e6, lo_open=True),
        "normalize_advantage": _bool,
        "ent_coef": lambda o, k, v: _float(o, k, v, 0.0, 10.0),
        "vf_coef": lambda o, k, v: _float(o, k, v, 0.0, 100.0),
        "max_grad_norm": lambda o, k, v: _float(o, k, v, 0.0, 1e6, lo_open=True),
        "target_kl": lambda o, k, v: _opt_float(o, k, v, 0.0, 1e3, lo_open=True),
    },
    "sac": {
        **_COMMON,
        **_SDE,
        **_OFF_POLICY,
        "ent_coef": lambda o, k, v: _auto_or_float(o, k, v, 0.0, 10.0, True),
        "target_update_interval": lambda o, k, v: _int(o, k, v, 1, 10**9),
        "target_entropy": lambda o, k, v: _auto_or_float(o, k, v, -1e3, 1e3, False),
        "use_sde_at_warmup": _bool,
    },
    "td3": {
        **_COMMON,
        **_OFF_POLICY,
        "policy_delay": lambda o, k, v: _int(o, k, v, 1, 10**6),
        "target_policy_noise": lambda o, k, v: _float(o, k, v, 0.0, 10.0),
        "target_noise_clip": lambda o, k, v: _float(o, k, v, 0.0, 10.0),
    },
}
_POLICY_KWARGS = POLICY_KWARGS  # the one list, shared with the model record (agents.model_file)
_ZOO_KEYS = {
    "n_timesteps",
    "policy",
    "n_envs",
    "normalize",
    "policy_kwargs",
    "env_kwargs",
    "ballbeam",
    "noise_type",
    "noise_std",
}


@functools.cache
def sb3_keywords(algo: str) -> frozenset[str]:
    """The keyword arguments SB3's class for ``algo`` takes, read from its signature (so that a
    hyperparameter name is accepted only if this SB3 version has it)."""
    try:
        from stable_baselines3 import PPO, SAC, TD3
    except ImportError:  # no SB3: the checks' own names (training will need SB3 anyway)
        return frozenset(HYPERPARAMS[algo])
    cls = {"ppo": PPO, "sac": SAC, "td3": TD3}[algo]
    return frozenset(inspect.signature(cls.__init__).parameters)


def _net_arch(owner: str, v: Any, algo: str) -> list[int] | dict[str, list[int]]:
    def layers(key: str, lst: Any) -> list[int]:
        if not isinstance(lst, (list, tuple)) or not lst:
            raise ConfigError(f"{owner}.{key} must be a non-empty list of layer sizes, got {lst!r}")
        return [_int(owner, key, n, 1, 4096) for n in lst]

    if isinstance(v, Mapping):
        allowed = {"pi", "vf"} if algo == "ppo" else {"pi", "qf"}
        m = _mapping(owner, "net_arch", v, allowed)
        missing = sorted(allowed - set(m))
        if missing:
            raise ConfigError(f"{owner}.net_arch is missing {missing}")
        return {k: layers(f"net_arch.{k}", m[k]) for k in sorted(m)}
    return layers("net_arch", v)


def _policy_kwargs(v: Any, algo: str) -> dict[str, Any]:
    owner = "policy_kwargs"
    m = _mapping("", owner, v, _POLICY_KWARGS[algo])
    out: dict[str, Any] = {}
    for k, val in m.items():
        if k == "net_arch":
            out[k] = _net_arch(owner, val, algo)
        elif k == "activation_fn":
            if val not in ACTIVATIONS:
                raise ConfigError(f"{owner}.activation_fn = {val!r}; allowed names: {list(ACTIVATIONS)}")
            out[k] = val
        elif k == "log_std_init":
            out[k] = _float(owner, k, val, -20.0, 5.0)
        elif k == "n_critics":
            out[k] = _int(owner, k, val, 1, 10)
        else:
            out[k] = _bool(owner, k, val)
    return out


# ---------------------------------------------------------------------------- our section
@dataclass(frozen=True)
class StartStates:
    """Distribution of the training episodes' initial states.

    With probability ``course`` the course's start ``[0, 0, -55 deg, 0]``, with ``tester`` the
    tester's ``[-0.19, 0, 0, 0]``, otherwise uniform in the box ``|z| <= z``, ``|dz| <= dz``,
    ``|theta| <= theta``, ``|dtheta| <= dtheta`` (m, m/s, rad, rad/s).
    """

    course: float = 0.5
    tester: float = 0.1
    z: float = 0.05
    dz: float = 0.05
    theta: float = 0.1
    dtheta: float = 0.2

    @classmethod
    def from_mapping(cls, data: Any) -> StartStates:
        o = "ballbeam.start"
        m = _mapping("ballbeam", "start", data, {f.name for f in dataclasses.fields(cls)})
        kw = {}
        for k, hi in (
            ("course", 1.0),
            ("tester", 1.0),
            ("z", 0.25),
            ("dz", 5.0),
            ("theta", 1.5),
            ("dtheta", 50.0),
        ):
            if k in m:
                kw[k] = _float(o, k, m[k], 0.0, hi)
        s = cls(**kw)
        if s.course + s.tester > 1.0 + 1e-12:
            raise ConfigError(f"{o}: course + tester = {s.course + s.tester} must be <= 1")
        return s


@dataclass(frozen=True)
class FeatureSettings:
    """How the env's observation becomes the policy's input (see :mod:`agents.features`).

    ``preview_stride`` keeps every k-th preview point; ``relative`` gives the reference as the
    tracking error ``z_hat - z_ref`` and the preview relative to ``z_ref(t)``. The time entry is
    always dropped, so that a policy trained on short episodes is the same at t = 85 s.
    """

    preview_stride: int = 1
    relative: bool = True
    velocity_error: bool = False
    action_scale: float | None = None  # V; None: the env's u_max
    history: HistorySpec | None = None  # features with memory (agents.features.HistorySpec)

    @classmethod
    def from_mapping(cls, data: Any) -> FeatureSettings:
        m = _mapping(
            "ballbeam",
            "features",
            data,
            {"preview_stride", "relative", "velocity_error", "action_scale", "history"},
        )
        kw = {}
        if "preview_stride" in m:
            kw["preview_stride"] = _int("ballbeam.features", "preview_stride", m["preview_stride"], 1, 10_000)
        if "relative" in m:
            kw["relative"] = _bool("ballbeam.features", "relative", m["relative"])
        if "velocity_error" in m:
            kw["velocity_error"] = _bool("ballbeam.features", "velocity_error", m["velocity_error"])
        if m.get("action_scale") is not None:
            kw["action_scale"] = _float(
                "ballbeam.features", "action_scale", m["action_scale"], 0.0, 100.0, lo_open=True
            )
        if m.get("history") is not None:
            try:
                kw["history"] = HistorySpec.from_mapping(m["history"], "ballbeam.features.history")
            except ValueError as exc:
                raise ConfigError(str(exc)) from None
        return cls(**kw)


def refuse_history(cfg: Any, trainer: str) -> None:
    """:class:`ConfigError` if the config has history features (only ARS keeps their memory in
    training) or a command residual (only ARS splits its agent's voltage stage)."""
    if cfg.ballbeam.features.history is not None:
        raise ConfigError(
            f"ballbeam.features.history: {trainer} does not keep the history features' memory in its "
            "training envs; only train.py --algo ars does"
        )
    res = cfg.ballbeam.residual
    if res is not None and res.acts_on != "voltage":
        raise ConfigError(
            f"ballbeam.residual.acts_on = {res.acts_on!r}: only train.py --algo ars trains a command residual"
        )


@dataclass(frozen=True)
class ResidualSettings:
    """A residual policy: ``u = u_agent + scale * a`` with ``a`` in [-1, 1] (``agent`` a preset name).

    ``zero_init`` zeroes the policy's last layer (and its target's) before training, so that the
    deterministic correction starts at exactly 0 V: the first policy is the classical agent.
    ``penalty`` subtracts ``penalty * a**2`` from every training reward (after ``reward_scale``;
    not part of the score), so that the correction moves off zero only where it pays.
    """

    agent: str
    scale: float = 3.0  # V
    zero_init: bool = False
    penalty: float = 0.0  # per step, per unit of a**2
    deadband: float = 0.0  # V; a total voltage below this is sent as 0 V (agents.features)
    acts_on: str = "voltage"  # "command": the correction enters before the agent's voltage stage

    @classmethod
    def from_mapping(cls, data: Any) -> ResidualSettings | None:
        if data is None:
            return None
        m = _mapping(
            "ballbeam", "residual", data, {"agent", "scale", "zero_init", "penalty", "deadband", "acts_on"}
        )
        if "agent" not in m or not isinstance(m["agent"], str) or not m["agent"]:
            raise ConfigError("ballbeam.residual.agent must be the name of a classical agent preset")
        kw: dict[str, Any] = {"agent": m["agent"]}
        if "scale" in m:
            kw["scale"] = _float("ballbeam.residual", "scale", m["scale"], 0.0, 20.0, lo_open=True)
        if "zero_init" in m:
            kw["zero_init"] = _bool("ballbeam.residual", "zero_init", m["zero_init"])
        if "penalty" in m:
            kw["penalty"] = _float("ballbeam.residual", "penalty", m["penalty"], 0.0, 1e6)
        if "deadband" in m:
            kw["deadband"] = _float("ballbeam.residual", "deadband", m["deadband"], 0.0, 5.0)
        if "acts_on" in m:
            if m["acts_on"] not in RESIDUAL_ON:
                raise ConfigError(
                    f"ballbeam.residual.acts_on = {m['acts_on']!r}; allowed: {list(RESIDUAL_ON)}"
                )
            kw["acts_on"] = m["acts_on"]
        return cls(**kw)


@dataclass(frozen=True)
class EvalSettings:
    """Periodic evaluation on held-out ``random`` trajectories from the course's start.

    Seeds ``seed, seed + 1, ...`` (the validation set; the training envs draw their references
    from seeds >= 10**6, and the leaderboard's evaluation seeds are reported separately). ``duration``
    is 90 s, the course's; shorter values are for smoke tests only.
    """

    freq: int = 100_000  # timesteps between evaluations
    episodes: int = 5
    seed: int = 9000
    duration: float = 90.0  # s

    @classmethod
    def from_mapping(cls, data: Any) -> EvalSettings:
        o = "ballbeam.eval"
        m = _mapping("ballbeam", "eval", data, {f.name for f in dataclasses.fields(cls)})
        kw: dict[str, Any] = {}
        if "freq" in m:
            kw["freq"] = _int(o, "freq", m["freq"], 1, 10**10)
        if "episodes" in m:
            kw["episodes"] = _int(o, "episodes", m["episodes"], 1, 1000)
        if "seed" in m:
            kw["seed"] = _int(o, "seed", m["seed"], 0, 2**31 - 1)
        if "duration" in m:
            kw["duration"] = _float(o, "duration", m["duration"], 0.0, 1e5, lo_open=True)
        return cls(**kw)


@dataclass(frozen=True)
class BallBeamSettings:
    """The ``ballbeam:`` section: what the zoo's format has no key for.

    ``reward_scale`` multiplies the env's reward during training: the env's reward is each
    sample's share of the episode score (order 1e-4 per step), so a scale of the number of steps
    per training episode makes the per-step reward the score's instantaneous cost rate
    ``-(1800 e^2 + 5 u^2)`` (order 1). ``checkpoint_freq`` is in timesteps.

    ``hardware_mix`` is a list of ``hardware:`` mappings (sensor noise, encoder, input delay),
    each laid over ``env_kwargs.hardware``; the training envs are split into that many groups of
    (nearly) equal size, group ``k`` on the ``k``-th setting, so that one run trains on several
    sensor and delay levels at once. The trained agent's env (validation, ``agent.env_kwargs``)
    keeps ``env_kwargs``' own hardware.
    """

    reward_scale: float = 1.0
    start: StartStates = StartStates()
    features: FeatureSettings = FeatureSettings()
    residual: ResidualSettings | None = None
    eval: EvalSettings = EvalSettings()
    checkpoint_freq: int = 50_000
    # hardware settings spread over the training envs (see hardware_groups); () = env_kwargs' only
    hardware_mix: tuple[Mapping[str, Any], ...] = ()

    @classmethod
    def from_mapping(cls, data: Any) -> BallBeamSettings:
        m = _mapping("", "ballbeam", data, {f.name for f in dataclasses.fields(cls)})
        kw: dict[str, Any] = {}
        if "reward_scale" in m:
            kw["reward_scale"] = _float("ballbeam", "reward_scale", m["reward_scale"], 0.0, 1e9, lo_open=True)
        if "start" in m:
            kw["start"] = StartStates.from_mapping(m["start"])
        if "features" in m:
            kw["features"] = FeatureSettings.from_mapping(m["features"])
        if "residual" in m:
            kw["residual"] = ResidualSettings.from_mapping(m["residual"])
        if "eval" in m:
            kw["eval"] = EvalSettings.from_mapping(m["eval"])
        if "checkpoint_freq" in m:
            kw["checkpoint_freq"] = _int("ballbeam", "checkpoint_freq", m["checkpoint_freq"], 1, 10**10)
        if m.get("hardware_mix") is not None:
            mix = m["hardware_mix"]
            if not isinstance(mix, (list, tuple)) or not mix:
                raise ConfigError(f"ballbeam.hardware_mix must be a non-empty list of mappings, got {mix!r}")
            kw["hardware_mix"] = tuple(
                _mapping("ballbeam", f"hardware_mix[{i}]", h) for i, h in enumerate(mix)
            )
        return cls(**kw)


# ---------------------------------------------------------------------------- the whole file
@dataclass(frozen=True)
class TrainConfig:
    """One validated training configuration (one algorithm on ``BallBeam-v0``)."""

    algo: str
    n_timesteps: int = 1_000_000
    policy: str = "MlpPolicy"
    n_envs: int = 4
    normalize: Mapping[str, Any] = field(default_factory=lambda: {"norm_obs": True, "norm_reward": False})
    policy_kwargs: Mapping[str, Any] = field(default_factory=dict)
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    hyperparams: Mapping[str, Any] = field(default_factory=dict)
    noise_type: str | None = None  # "normal" or "ornstein-uhlenbeck" (SAC, TD3)
    noise_std: float = 0.1
    ballbeam: BallBeamSettings = BallBeamSettings()

    def to_yaml_dict(self) -> dict[str, Any]:
        """The resolved config in the file format (every default written out)."""
        body: dict[str, Any] = {
            "n_timesteps": self.n_timesteps,
            "policy": self.policy,
            "n_envs": self.n_envs,
            "normalize": dict(self.normalize),
            "policy_kwargs": _plain(self.policy_kwargs),
            "env_kwargs": _plain(self.env_kwargs),
        }
        if self.algo in ("sac", "td3") and self.noise_type is not None:
            body["noise_type"] = self.noise_type
            body["noise_std"] = self.noise_std
        body.update(_plain(self.hyperparams))
        bb = dataclasses.asdict(self.ballbeam)
        # options added later are written only when set, so that older configs keep their digest
        feats = bb["features"]
        if not feats["velocity_error"]:
            del feats["velocity_error"]
        if feats["action_scale"] is None:
            del feats["action_scale"]
        if self.ballbeam.features.history is None:
            del feats["history"]
        else:
            feats["history"] = self.ballbeam.features.history.describe()
        for key in ("zero_init", "penalty", "deadband"):
            if bb["residual"] is not None and not bb["residual"][key]:
                del bb["residual"][key]
        if bb["residual"] is not None and bb["residual"]["acts_on"] == "voltage":
            del bb["residual"]["acts_on"]
        if bb["hardware_mix"]:
            bb["hardware_mix"] = [_plain(h) for h in bb["hardware_mix"]]
        else:
            del bb["hardware_mix"]
        body["ballbeam"] = bb
        return {ENV_ID: body}

    def digest(self) -> str:
        """A short hash of the resolved config (to recognise a run's folder)."""
        return config_digest(self.algo, self.to_yaml_dict())

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def with_ballbeam(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, ballbeam=dataclasses.replace(self.ballbeam, **changes))


def _plain(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _normalize(v: Any) -> dict[str, Any]:
    if isinstance(v, bool):
        return {"norm_obs": v, "norm_reward": v}
    m = _mapping("", "normalize", v, {"norm_obs", "norm_reward", "clip_obs", "clip_reward"})
    out: dict[str, Any] = {"norm_obs": True, "norm_reward": False}
    for k in ("norm_obs", "norm_reward"):
        if k in m:
            out[k] = _bool("normalize", k, m[k])
    for k in ("clip_obs", "clip_reward"):
        if k in m:
            out[k] = _float("normalize", k, m[k], 0.0, 1e9, lo_open=True)
    return out


def parse_config(data: Any, algo: str, source: str = "config") -> TrainConfig:
    """Validate a loaded YAML document (``{"BallBeam-v0": {...}}``) for ``algo``."""
    if algo not in ALGOS:
        raise ConfigError(f"unknown algorithm {algo!r}; allowed: {list(ALGOS)}")
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a mapping with the key {ENV_ID!r}, got {type(data).__name__}")
    unknown = sorted(set(data) - {ENV_ID})
    if unknown or ENV_ID not in data:
        raise ConfigError(f"{source}: the top level must have exactly the key {ENV_ID!r}, got {sorted(data)}")
    body = _mapping("", ENV_ID, data[ENV_ID])
    hp_checks = {k: check for k, check in HYPERPARAMS[algo].items() if k in sb3_keywords(algo)}
    allowed = _ZOO_KEYS | set(hp_checks)
    check_keys(f"{source} ({algo})", body, allowed)
    kw: dict[str, Any] = {"algo": algo}
    if "n_timesteps" in body:
        kw["n_timesteps"] = _int("", "n_timesteps", body["n_timesteps"], 1, 10**11)
    if "policy" in body:
        if body["policy"] not in POLICIES:
            raise ConfigError(f"policy = {body['policy']!r}; allowed: {list(POLICIES)}")
        kw["policy"] = body["policy"]
    if "n_envs" in body:
        kw["n_envs"] = _int("", "n_envs", body["n_envs"], 1, 4096)
    if "normalize" in body:
        kw["normalize"] = _normalize(body["normalize"])
    if "policy_kwargs" in body:
        kw["policy_kwargs"] = _policy_kwargs(body["policy_kwargs"], algo)
    if "env_kwargs" in body:
        env_kwargs = _mapping("", "env_kwargs", body["env_kwargs"])
        try:
            EnvConfig.from_kwargs(**env_kwargs)
        except ConfigError as exc:
            raise ConfigError(f"{source}: env_kwargs: {exc}") from None
        kw["env_kwargs"] = env_kwargs
    if "noise_type" in body or "noise_std" in body:
        if algo == "ppo":
            raise ConfigError("noise_type / noise_std are for off-policy algorithms (sac, td3), not ppo")
        nt = body.get("noise_type")
        if nt not in (None, "normal", "ornstein-uhlenbeck"):
            raise ConfigError(f"noise_type = {nt!r}; allowed: ['normal', 'ornstein-uhlenbeck']")
        kw["noise_type"] = nt
        if "noise_std" in body:
            kw["noise_std"] = _float("", "noise_std", body["noise_std"], 0.0, 10.0)
    hp = {k: hp_checks[k]("", k, body[k]) for k in body if k in hp_checks}
    kw["hyperparams"] = hp
    if "ballbeam" in body:
        kw["ballbeam"] = BallBeamSettings.from_mapping(body["ballbeam"])
    cfg = TrainConfig(**kw)
    check_hardware_mix(cfg, source)
    if algo == "ppo":
        n_steps = hp.get("n_steps", 2048)
        batch = hp.get("batch_size", 64)
        if batch > n_steps * cfg.n_envs:
            raise ConfigError(
                f"batch_size = {batch} exceeds n_steps * n_envs = {n_steps * cfg.n_envs} (one rollout)"
            )
    return cfg


def hardware_groups(cfg: TrainConfig) -> list[tuple[int, dict[str, Any]]]:
    """The training envs' settings: ``(number of envs, env_kwargs)`` per ``ballbeam.hardware_mix``
    entry (its mapping laid over ``env_kwargs.hardware``), in env order; one group without a mix."""
    base = dict(cfg.env_kwargs)
    mix = cfg.ballbeam.hardware_mix
    if not mix:
        return [(cfg.n_envs, base)]
    k = len(mix)
    sizes = [cfg.n_envs // k + (1 if i < cfg.n_envs % k else 0) for i in range(k)]
    hw = dict(base.get("hardware") or {})
    return [(n, {**base, "hardware": {**hw, **dict(h)}}) for n, h in zip(sizes, mix, strict=True)]


def check_hardware_mix(cfg: TrainConfig, source: str = "config") -> None:
    """Raise :class:`ConfigError` unless every ``hardware_mix`` setting is a valid env and each has an env."""
    mix = cfg.ballbeam.hardware_mix
    if not mix:
        return
    if len(mix) > cfg.n_envs:
        raise ConfigError(
            f"{source}: ballbeam.hardware_mix has {len(mix)} settings for n_envs = {cfg.n_envs}; "
            "allowed at most one setting per env"
        )
    for i, (_, kwargs) in enumerate(hardware_groups(cfg)):
        try:
            EnvConfig.from_kwargs(**kwargs)
        except ConfigError as exc:
            raise ConfigError(f"{source}: ballbeam.hardware_mix[{i}]: {exc}") from None


def load_config(path: str | Path, algo: str) -> TrainConfig:
    """Read and validate a YAML config file for ``algo`` (strict ``safe_load``, never ``eval``):
    a file that is not UTF-8 or gives a key twice is a :class:`ConfigError` naming the key."""
    return parse_config(read_yaml(path), algo, str(path))


def config_digest(algo: str, document: Mapping[str, Any]) -> str:
    """The short hash that names a trainer's resolved config (``algo`` and its YAML document).

    PPO's, DAgger's and ARS's configs all digest through here, so that one run folder's hash
    is computed the same way whichever trainer wrote it.
    """
    text = json.dumps({"algo": algo, **document}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
