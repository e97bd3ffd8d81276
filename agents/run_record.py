"""The run record (``run.json``): what a trained policy needs to act, as validated plain data.

``train.py`` writes one into every run folder, ``ballbeam_train.export`` copies it into a
pretrained folder, and :func:`agents.load` reads it. The loader trusts nothing in it: every entry
it uses is checked here, and a file that is not UTF-8 JSON, not a mapping, or misses an entry
gives a :class:`ModelFileError` naming the file and the entry.

=================== ===================================================================
``algo``            ``"ppo"``, ``"sac"`` or ``"td3"`` (:data:`ALGOS`)
``interface``       the policy's observation features and action scaling
                    (:meth:`agents.features.PolicyInterface.describe`)
``env_kwargs``      the ``BallBeam-v0`` settings the agent expects (validated by ``EnvConfig``)
``residual``        the classical agent preset under a residual policy, or ``null``
``normalize_obs``   whether ``normalization.json`` holds observation statistics to apply
``name``            the agent's name on a leaderboard (optional)
=================== ===================================================================

The rest (command, versions, status, timesteps, best validation score, ...) is the run's history.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.features import PolicyInterface
from ballbeam_env.config import EnvConfig
from ballbeam_env.params import ConfigError

__all__ = ["ALGOS", "RUN_FILE", "NORM_FILE", "ModelFileError", "RunRecord", "read_json", "read_run_record"]

ALGOS = ("ppo", "sac", "td3")  # the stable-baselines3 algorithms train.py trains and agents.load reads
RUN_FILE = "run.json"
NORM_FILE = "normalization.json"


class ModelFileError(ConfigError):
    """A model file is missing, corrupt, unsafe to load, or not what was asked for."""


def read_json(path: Path, what: str = "file") -> Any:
    """The JSON content of ``path``; :class:`ModelFileError` if unreadable, not UTF-8 or not JSON."""
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise ModelFileError(f"cannot read the {what} {path}: {exc.strerror or exc}") from None
    try:
        return json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ModelFileError(
            f"the {what} {path} is not UTF-8 text ({exc.reason} at byte {exc.start})"
        ) from None
    except ValueError as exc:
        raise ModelFileError(f"the {what} {path} is corrupt (not JSON: {exc})") from None


@dataclass(frozen=True)
class RunRecord:
    """The validated entries of a run record that loading a policy uses."""

    algo: str
    interface: PolicyInterface
    env_kwargs: dict[str, Any]
    residual: str | None = None
    normalize_obs: bool = False
    name: str | None = None
    data: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)  # the whole record

    @classmethod
    def from_dict(cls, data: Any, where: str = RUN_FILE) -> RunRecord:
        """Validate a loaded record; :class:`ModelFileError` names ``where`` and the entry."""
        if not isinstance(data, Mapping):
            raise ModelFileError(f"{where} must hold a JSON object (a run record), got {type(data).__name__}")
        algo = data.get("algo")
        if algo not in ALGOS:
            raise ModelFileError(f"{where}: algo = {algo!r}; allowed: {list(ALGOS)}")
        try:
            iface = PolicyInterface.from_description(data["interface"])
        except KeyError as exc:
            raise ModelFileError(f"{where}: the interface entry misses {exc}") from None
        except (TypeError, ValueError) as exc:
            raise ModelFileError(f"{where}: malformed interface entry ({exc})") from None
        env_kwargs = data.get("env_kwargs")
        if not isinstance(env_kwargs, Mapping) or not all(isinstance(k, str) for k in env_kwargs):
            raise ModelFileError(f"{where}: env_kwargs must be a mapping of BallBeam-v0 options")
        try:
            env_cfg = EnvConfig.from_kwargs(**env_kwargs)
        except (ConfigError, TypeError) as exc:
            raise ModelFileError(f"{where}: env_kwargs: {exc}") from None
        if env_cfg.observation.size != iface.obs.size:
            raise ModelFileError(
                f"{where}: env_kwargs give observations of size {env_cfg.observation.size}, "
                f"the interface {iface.obs.size}"
            )
        residual = data.get("residual")
        if residual is not None and (not isinstance(residual, str) or not residual):
            raise ModelFileError(f"{where}: residual must be an agent preset name or null, got {residual!r}")
        if (residual is None) == iface.residual:
            raise ModelFileError(
                f"{where}: residual = {residual!r} but the interface's residual_scale disagrees"
            )
        normalize = data.get("normalize_obs", False)
        if not isinstance(normalize, bool):
            raise ModelFileError(f"{where}: normalize_obs must be true or false, got {normalize!r}")
        name = data.get("name")
        if name is not None and not isinstance(name, str):
            raise ModelFileError(f"{where}: name must be a string, got {name!r}")
        return cls(algo, iface, dict(env_kwargs), residual, normalize, name, dict(data))


def read_run_record(path: Path) -> RunRecord:
    """Read and validate the run record at ``path``."""
    return RunRecord.from_dict(read_json(path, "run record"), str(path))
