"""The safe model format: a policy as validated JSON plus tensors loaded with ``weights_only``.

A stable-baselines3 ``model.zip`` keeps its ``data`` entries (``policy_class``,
``observation_space``, ``action_space``, ``ep_info_buffer``, ...) as cloudpickle, and loading it
runs whatever code those entries hold. This format never unpickles anything. A saved model is
two files in one folder:

============== =========================================================================
``model.json`` ``format``, ``version``, ``algo``, ``policy_kwargs`` (plain data, activations by
               name), ``observation_size``, ``action_bound``, ``num_timesteps``, ``n_updates``,
               the names of the saved state dicts and variables
``model.pt``   ``torch.save({"state_dicts": {name: state_dict}, "variables": {name: tensor}})``,
               read back with ``torch.load(..., weights_only=True)``: tensors, numbers, strings
               and containers only; anything else is refused by torch
============== =========================================================================

The policy is rebuilt from the record (stable-baselines3's ``MlpPolicy`` of ``algo`` with the
recorded keyword arguments) and its weights are loaded into it. A training checkpoint saves the
optimizers' state dicts too (and ``ballbeam_train`` the normalisation statistics as JSON and the
replay buffer as a ``.npz`` of plain arrays), so ``train.py --resume`` unpickles nothing either.

Loading a plain stable-baselines3 zip is still possible, explicitly: ``agents.load(path,
trusted=True)`` (``--trust-model`` on the command line). Do that only for files you made or trust.

torch and stable-baselines3 are imported only when a model is saved or loaded.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.run_record import ALGOS, ModelFileError, read_json
from ballbeam_env.validation import check_keys

__all__ = [
    "FORMAT",
    "VERSION",
    "MODEL_JSON",
    "MODEL_PT",
    "ACTIVATIONS",
    "POLICY_KWARGS",
    "ModelRecord",
    "validate_policy_kwargs",
    "save_model",
    "read_model_record",
    "load_tensors",
    "build_policy",
    "load_policy",
    "restore_model",
    "UNSAFE_ZIP",
    "torch_activations",
]

FORMAT = "ballbeam-model"
VERSION = 1
MODEL_JSON = "model.json"
MODEL_PT = "model.pt"
ACTIVATIONS = ("tanh", "relu", "elu", "leaky_relu", "gelu", "silu")
# The policy keyword arguments a config may set and a record may hold, per algorithm.
POLICY_KWARGS: dict[str, frozenset[str]] = {
    "ppo": frozenset(
        {
            "net_arch",
            "activation_fn",
            "log_std_init",
            "ortho_init",
            "squash_output",
            "full_std",
            "use_expln",
            "share_features_extractor",
        }
    ),
    "sac": frozenset(
        {"net_arch", "activation_fn", "log_std_init", "use_expln", "n_critics", "share_features_extractor"}
    ),
    "td3": frozenset({"net_arch", "activation_fn", "n_critics", "share_features_extractor"}),
}
_BOOL_KWARGS = ("ortho_init", "squash_output", "full_std", "use_expln", "share_features_extractor", "use_sde")
UNSAFE_ZIP = (
    "{path} is a stable-baselines3 zip: its 'data' entries are pickled, and unpickling them runs "
    "whatever code the file holds. It is loaded only when you trust it: agents.load(..., trusted=True), "
    "--trust-model on the command line. To convert a trusted run once: python -m ballbeam_train.export "
    "RUN DEST --trust-model (writes model.json + model.pt)"
)


def torch_activations() -> dict[str, Any]:
    """The torch module of each name in :data:`ACTIVATIONS`."""
    import torch.nn as nn

    return {
        "tanh": nn.Tanh,
        "relu": nn.ReLU,
        "elu": nn.ELU,
        "leaky_relu": nn.LeakyReLU,
        "gelu": nn.GELU,
        "silu": nn.SiLU,
    }


def _algo_class(algo: str) -> Any:
    from stable_baselines3 import PPO, SAC, TD3

    return {"ppo": PPO, "sac": SAC, "td3": TD3}[algo]


# ---------------------------------------------------------------------------- the record
def _layers(where: str, v: Any, empty: bool = False) -> list[int]:
    """Hidden layer sizes; ``empty``: no hidden layer is allowed (a linear actor or critic, as the
    random-search trainer's, :mod:`ballbeam_train.ars`)."""
    if not isinstance(v, list) or not (v or empty):
        raise ModelFileError(f"{where} must be a non-empty list of layer sizes, got {v!r}")
    for n in v:
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 4096:
            raise ModelFileError(f"{where}: layer size {n!r}; allowed integers in [1, 4096]")
    return list(v)


def validate_policy_kwargs(kwargs: Any, algo: str, where: str = "policy_kwargs") -> dict[str, Any]:
    """Plain-data policy keyword arguments, checked key by key; :class:`ModelFileError` otherwise."""
    if not isinstance(kwargs, Mapping):
        raise ModelFileError(f"{where} must be a mapping, got {type(kwargs).__name__}")
    allowed = POLICY_KWARGS[algo] | ({"use_sde"} if algo != "td3" else set())
    check_keys(where, kwargs, allowed, ModelFileError)
    out: dict[str, Any] = {}
    for k, v in kwargs.items():
        if k == "net_arch":
            if isinstance(v, Mapping):
                keys = {"pi", "vf"} if algo == "ppo" else {"pi", "qf"}
                if set(v) != keys:
                    raise ModelFileError(f"{where}.net_arch must have exactly the keys {sorted(keys)}")
                out[k] = {n: _layers(f"{where}.net_arch.{n}", v[n], empty=True) for n in sorted(keys)}
            else:
                out[k] = _layers(f"{where}.net_arch", v)
        elif k == "activation_fn":
            if v not in ACTIVATIONS:
                raise ModelFileError(f"{where}.activation_fn = {v!r}; allowed names: {list(ACTIVATIONS)}")
            out[k] = v
        elif k == "log_std_init":
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not -20.0 <= v <= 5.0:
                raise ModelFileError(f"{where}.log_std_init = {v!r}; allowed numbers in [-20, 5]")
            out[k] = float(v)
        elif k == "n_critics":
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 10:
                raise ModelFileError(f"{where}.n_critics = {v!r}; allowed integers in [1, 10]")
            out[k] = v
        else:  # one of _BOOL_KWARGS
            if not isinstance(v, bool):
                raise ModelFileError(f"{where}.{k} must be true or false, got {v!r}")
            out[k] = v
    return out


def _count(where: str, key: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ModelFileError(f"{where}: {key} must be an integer >= 0, got {v!r}")
    return v


def _names(where: str, key: str, v: Any) -> tuple[str, ...]:
    if not isinstance(v, list) or not all(isinstance(n, str) and n for n in v):
        raise ModelFileError(f"{where}: {key} must be a list of names, got {v!r}")
    return tuple(v)


@dataclass(frozen=True)
class ModelRecord:
    """The validated content of a ``model.json``."""

    algo: str
    policy_kwargs: dict[str, Any]
    observation_size: int
    action_bound: float
    num_timesteps: int = 0
    n_updates: int = 0
    state_dicts: tuple[str, ...] = ("policy",)
    variables: tuple[str, ...] = ()
    data: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_dict(cls, data: Any, where: str = MODEL_JSON) -> ModelRecord:
        if not isinstance(data, Mapping):
            raise ModelFileError(f"{where} must hold a JSON object, got {type(data).__name__}")
        if data.get("format") != FORMAT or data.get("version") != VERSION:
            raise ModelFileError(
                f"{where}: format {data.get('format')!r} version {data.get('version')!r}; "
                f"this version reads {FORMAT!r} version {VERSION}"
            )
        algo = data.get("algo")
        if algo not in ALGOS:
            raise ModelFileError(f"{where}: algo = {algo!r}; allowed: {list(ALGOS)}")
        if data.get("policy") != "MlpPolicy":
            raise ModelFileError(f"{where}: policy = {data.get('policy')!r}; allowed: ['MlpPolicy']")
        kwargs = validate_policy_kwargs(data.get("policy_kwargs", {}), algo, f"{where}: policy_kwargs")
        size = data.get("observation_size")
        if isinstance(size, bool) or not isinstance(size, int) or not 1 <= size <= 100_000:
            raise ModelFileError(f"{where}: observation_size = {size!r}; allowed integers in [1, 100000]")
        bound = data.get("action_bound")
        if isinstance(bound, bool) or not isinstance(bound, (int, float)) or not (0 < bound < math.inf):
            raise ModelFileError(f"{where}: action_bound = {bound!r}; allowed a finite number > 0")
        state_dicts = _names(where, "state_dicts", data.get("state_dicts", ["policy"]))
        if "policy" not in state_dicts:
            raise ModelFileError(f"{where}: state_dicts must include 'policy', got {list(state_dicts)}")
        return cls(
            algo=algo,
            policy_kwargs=kwargs,
            observation_size=size,
            action_bound=float(bound),
            num_timesteps=_count(where, "num_timesteps", data.get("num_timesteps", 0)),
            n_updates=_count(where, "n_updates", data.get("n_updates", 0)),
            state_dicts=state_dicts,
            variables=_names(where, "variables", data.get("variables", [])),
            data=dict(data),
        )


def read_model_record(folder: Path) -> ModelRecord:
    """Read and validate ``folder/model.json``."""
    path = Path(folder) / MODEL_JSON
    return ModelRecord.from_dict(read_json(path, "model record"), str(path))


# ---------------------------------------------------------------------------- saving
def _plain_policy_kwargs(model: Any) -> dict[str, Any]:
    names = {cls: name for name, cls in torch_activations().items()}
    kwargs = dict(model.policy_kwargs)
    if "activation_fn" in kwargs:
        fn = kwargs["activation_fn"]
        if fn not in names:
            raise ModelFileError(f"activation_fn {fn!r} has no name in {list(ACTIVATIONS)}")
        kwargs["activation_fn"] = names[fn]
    if "net_arch" in kwargs:
        arch = kwargs["net_arch"]
        kwargs["net_arch"] = (
            {k: list(v) for k, v in arch.items()} if isinstance(arch, Mapping) else list(arch)
        )
    algo = _algo_name(model)
    if algo == "ppo":  # on-policy algorithms pass use_sde to the policy beside its kwargs
        kwargs["use_sde"] = bool(model.use_sde)
    return validate_policy_kwargs(kwargs, algo)


def _algo_name(model: Any) -> str:
    for algo in ALGOS:
        if isinstance(model, _algo_class(algo)):
            return algo
    raise ModelFileError(f"cannot save a {type(model).__name__}: not one of {[a.upper() for a in ALGOS]}")


def _replace_write(path: Path, write: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def save_model(model: Any, folder: str | Path, optimizers: bool = False) -> Path:
    """Save an SB3 PPO/SAC/TD3 model in the safe format; ``optimizers=True`` for a checkpoint.

    Returns the folder. ``model.pt`` is written before ``model.json``, each through a temporary
    file, so a reader never finds a record without its tensors.
    """
    import json

    import torch
    from stable_baselines3.common.utils import get_device

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    algo = _algo_name(model)
    state_dict_names, variable_names = model._get_torch_save_params()
    params = model.get_parameters()
    names = list(state_dict_names) if optimizers else ["policy"]
    variables = {}
    if optimizers:
        from stable_baselines3.common.save_util import recursive_getattr

        variables = {n: recursive_getattr(model, n).detach().to(get_device("cpu")) for n in variable_names}
    blob = {"state_dicts": {n: params[n] for n in names}, "variables": variables}
    _replace_write(folder / MODEL_PT, lambda p: torch.save(blob, p))
    record = {
        "format": FORMAT,
        "version": VERSION,
        "algo": algo,
        "policy": "MlpPolicy",
        "policy_kwargs": _plain_policy_kwargs(model),
        "observation_size": int(model.observation_space.shape[0]),
        "action_bound": float(model.action_space.high[0]),
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(getattr(model, "_n_updates", 0)),
        "state_dicts": names,
        "variables": sorted(variables),
    }
    _replace_write(folder / MODEL_JSON, lambda p: p.write_text(json.dumps(record, indent=2) + "\n"))
    return folder


# ---------------------------------------------------------------------------- loading
def load_tensors(folder: Path, record: ModelRecord, device: str = "cpu") -> dict[str, Any]:
    """``model.pt`` read with ``weights_only=True``, checked against its record."""
    import torch

    path = Path(folder) / MODEL_PT
    if not path.is_file():
        raise ModelFileError(f"{path} is missing (its {MODEL_JSON} is there)")
    try:
        blob = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds on corrupt or refused content
        raise ModelFileError(f"{path}: cannot read the weights ({type(exc).__name__}: {exc})") from None
    if not isinstance(blob, dict) or not isinstance(blob.get("state_dicts"), dict):
        raise ModelFileError(f"{path} does not hold a ballbeam model's state dicts")
    missing = [n for n in record.state_dicts if n not in blob["state_dicts"]]
    missing += [n for n in record.variables if n not in blob.get("variables", {})]
    if missing:
        raise ModelFileError(f"{path} misses {missing}, which its {MODEL_JSON} lists")
    return blob


def build_policy(record: ModelRecord, device: str = "cpu") -> Any:
    """A fresh SB3 ``MlpPolicy`` of ``record.algo`` with the recorded shape and keyword arguments."""
    import numpy as np
    from gymnasium import spaces

    cls = _algo_class(record.algo).policy_aliases["MlpPolicy"]
    kwargs = dict(record.policy_kwargs)
    if "activation_fn" in kwargs:
        kwargs["activation_fn"] = torch_activations()[kwargs["activation_fn"]]
    obs_space = spaces.Box(-np.inf, np.inf, shape=(record.observation_size,), dtype=np.float32)
    b = record.action_bound
    act_space = spaces.Box(-b, b, shape=(1,), dtype=np.float32)
    policy = cls(obs_space, act_space, lambda _: 0.0, **kwargs)
    return policy.to(device)


def load_policy(folder: str | Path, device: str = "cpu") -> tuple[Any, ModelRecord]:
    """The policy saved in ``folder`` (in evaluation mode) and its record; nothing is unpickled."""
    folder = Path(folder)
    record = read_model_record(folder)
    blob = load_tensors(folder, record, device)
    policy = build_policy(record, device)
    try:
        policy.load_state_dict(blob["state_dicts"]["policy"])
    except (RuntimeError, KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(
            f"{folder / MODEL_PT}: the weights do not fit the policy its {MODEL_JSON} describes ({exc})"
        ) from None
    policy.set_training_mode(False)
    return policy, record


def restore_model(model: Any, folder: str | Path, device: str = "cpu") -> ModelRecord:
    """Load a checkpoint saved with ``save_model(..., optimizers=True)`` into a freshly built
    ``model`` of the same config: weights, optimizer states, variables and counters."""
    import torch

    folder = Path(folder)
    record = read_model_record(folder)
    if record.algo != _algo_name(model):
        raise ModelFileError(
            f"{folder / MODEL_JSON} holds a {record.algo.upper()} model, not {_algo_name(model).upper()}"
        )
    if record.observation_size != model.observation_space.shape[0]:
        raise ModelFileError(
            f"{folder / MODEL_JSON}: the checkpoint's policy takes {record.observation_size} inputs, "
            f"this run's {model.observation_space.shape[0]}"
        )
    blob = load_tensors(folder, record, device)
    names, variable_names = model._get_torch_save_params()
    if sorted(record.state_dicts) != sorted(names) or sorted(record.variables) != sorted(variable_names):
        raise ModelFileError(
            f"{folder / MODEL_JSON}: a checkpoint holds {sorted(names) + sorted(variable_names)}, "
            f"this one {sorted(record.state_dicts) + sorted(record.variables)}"
        )
    try:
        model.set_parameters(blob["state_dicts"], exact_match=True, device=device)
        from stable_baselines3.common.save_util import recursive_getattr

        with torch.no_grad():
            for n in variable_names:
                recursive_getattr(model, n).copy_(blob["variables"][n])
    except (RuntimeError, KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(
            f"{folder / MODEL_PT}: the checkpoint does not fit this run's model ({exc})"
        ) from None
    model.num_timesteps = record.num_timesteps
    model._n_updates = record.n_updates
    return record
