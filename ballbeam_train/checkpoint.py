"""A run's checkpoint for ``--resume``, in files that load without unpickling anything.

``checkpoint/`` holds:

===================== ==================================================================
``model.json``        the model record and counters (:mod:`agents.model_file`)
``model.pt``          policy and optimizer state dicts (and SAC's entropy coefficient),
                      read with ``torch.load(..., weights_only=True)``
``vecnormalize.json`` ``VecNormalize``'s running statistics, clip values, gamma, epsilon
``replay_buffer.npz`` SAC/TD3: the replay buffer's arrays and position (``allow_pickle=False``)
``state.json``        timesteps, the last evaluation and the best validation score so far
===================== ==================================================================

Checkpoints written before this format (``model.zip``, ``vecnormalize.pkl``,
``replay_buffer.pkl``: SB3's pickles) are resumed only with ``--trust-model``.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.model_file import MODEL_JSON, UNSAFE_ZIP, read_model_record, restore_model, save_model
from agents.run_record import ModelFileError, read_json
from ballbeam_train import jsonio

__all__ = [
    "CKPT",
    "LEGACY_MODEL",
    "CheckpointState",
    "inspect_checkpoint",
    "write_checkpoint",
    "restore_vecnormalize",
    "restore_replay_buffer",
    "restore_checkpoint_model",
]

CKPT = "checkpoint"
VECNORM_JSON = "vecnormalize.json"
REPLAY_NPZ = "replay_buffer.npz"
STATE_JSON = "state.json"
LEGACY_MODEL, LEGACY_VECNORM, LEGACY_REPLAY = "model.zip", "vecnormalize.pkl", "replay_buffer.pkl"
_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


@dataclass(frozen=True)
class CheckpointState:
    """What ``inspect_checkpoint`` found: the kind of checkpoint and its validated ``state.json``."""

    folder: Path
    legacy: bool  # SB3 pickles: resumable only with --trust-model
    timesteps: int
    last_eval: int
    best: dict[str, Any] | None


def _state(folder: Path) -> tuple[int, int, dict[str, Any] | None]:
    path = folder / STATE_JSON
    if not path.is_file():
        return 0, 0, None
    data = read_json(path, "checkpoint state")
    where = str(path)
    if not isinstance(data, Mapping):
        raise ModelFileError(f"{where} must hold a JSON object, got {type(data).__name__}")
    out = []
    for key in ("timesteps", "last_eval"):
        v = data.get(key, 0)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ModelFileError(f"{where}: {key} must be an integer >= 0, got {v!r}")
        out.append(v)
    best = data.get("best")
    if best is not None and (not isinstance(best, Mapping) or not isinstance(best.get("failed", 0), int)):
        raise ModelFileError(f"{where}: best must be a validation summary or null, got {best!r}")
    return out[0], out[1], None if best is None else dict(best)


def inspect_checkpoint(out: Path, trust: bool = False) -> CheckpointState:
    """Validate ``out/checkpoint`` before anything is written: its record, its state, its kind.

    Raises :class:`ModelFileError` for a missing, corrupt or (without ``trust``) pickled checkpoint.
    """
    folder = Path(out) / CKPT
    if (folder / MODEL_JSON).is_file():
        read_model_record(folder)  # the tensors are read (weights_only) when the model is restored
        legacy = False
    elif (folder / LEGACY_MODEL).is_file():
        if not trust:
            raise ModelFileError(
                UNSAFE_ZIP.format(path=folder / LEGACY_MODEL).replace("agents.load(..., trusted=True), ", "")
                + f" (its {LEGACY_VECNORM} and {LEGACY_REPLAY} are pickles too)"
            )
        legacy = True
    else:
        raise ModelFileError(f"--resume: {out} has no checkpoint ({CKPT}/{MODEL_JSON}) to resume from")
    timesteps, last_eval, best = _state(folder)
    return CheckpointState(folder, legacy, timesteps, last_eval, best)


# ---------------------------------------------------------------------------- writing
def _vecnormalize_state(vn: Any) -> dict[str, Any]:
    def rms(r: Any) -> dict[str, Any]:
        return {
            "mean": np.asarray(r.mean).tolist(),
            "var": np.asarray(r.var).tolist(),
            "count": float(r.count),
        }

    return {
        "norm_obs": bool(vn.norm_obs),
        "norm_reward": bool(vn.norm_reward),
        "clip_obs": float(vn.clip_obs),
        "clip_reward": float(vn.clip_reward),
        "gamma": float(vn.gamma),
        "epsilon": float(vn.epsilon),
        "obs_rms": rms(vn.obs_rms),
        "ret_rms": rms(vn.ret_rms),
        "returns": np.asarray(vn.returns).tolist(),
    }


def _save_replay_buffer(model: Any, path: Path) -> None:
    buf = model.replay_buffer
    arrays = {k: getattr(buf, k) for k in _BUFFER_ARRAYS if getattr(buf, k, None) is not None}
    n = buf.buffer_size if buf.full else buf.pos
    arrays = {k: v[:n] for k, v in arrays.items()}
    with open(path, "wb") as fh:
        np.savez(fh, pos=np.int64(buf.pos), full=np.bool_(buf.full), **arrays)


def write_checkpoint(out: Path, model: Any, vecnorm: Any, state: Mapping[str, Any], replay: bool) -> Path:
    """Write ``out/checkpoint`` as a whole: into ``checkpoint.tmp``, then renamed over the old one."""
    ckpt = Path(out) / CKPT
    tmp = Path(out) / (CKPT + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    save_model(model, tmp, optimizers=True)
    if vecnorm is not None:
        (tmp / VECNORM_JSON).write_text(jsonio.dumps(_vecnormalize_state(vecnorm)) + "\n")
    if replay:
        _save_replay_buffer(model, tmp / REPLAY_NPZ)
    (tmp / STATE_JSON).write_text(jsonio.dumps(dict(state), indent=2) + "\n")
    if ckpt.exists():
        shutil.rmtree(ckpt)
    os.replace(tmp, ckpt)
    return ckpt


# ---------------------------------------------------------------------------- restoring
def _array(where: str, key: str, v: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ModelFileError(f"{where}: {key} is not an array of numbers") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ModelFileError(f"{where}: {key} has shape {a.shape}, expected {shape} finite numbers")
    return a


def restore_vecnormalize(vn: Any, folder: Path) -> None:
    """Load ``vecnormalize.json`` into a freshly built ``VecNormalize`` of the same run."""
    path = Path(folder) / VECNORM_JSON
    if not path.is_file():
        raise ModelFileError(f"{path} is missing: the run normalises, its checkpoint has no statistics")
    data = read_json(path, "normalisation state")
    where = str(path)
    if not isinstance(data, Mapping):
        raise ModelFileError(f"{where} must hold a JSON object, got {type(data).__name__}")
    missing = [
        f"{name}.{key}" if isinstance(data.get(name), Mapping) else name
        for name in ("obs_rms", "ret_rms")
        for key in (("mean", "var", "count") if isinstance(data.get(name), Mapping) else ("",))
        if not isinstance(data.get(name), Mapping) or key not in data[name]
    ]
    if missing:
        raise ModelFileError(
            f"{where}: malformed normalisation state: missing {', '.join(dict.fromkeys(missing))}"
        )
    try:
        for name in ("obs_rms", "ret_rms"):
            rms, saved = getattr(vn, name), data[name]
            rms.mean = _array(where, f"{name}.mean", saved["mean"], np.shape(rms.mean))
            rms.var = _array(where, f"{name}.var", saved["var"], np.shape(rms.var))
            count = float(saved["count"])
            if not (math.isfinite(count) and count > 0):
                raise ModelFileError(f"{where}: {name}.count = {count!r}; allowed a finite number > 0")
            rms.count = count
        returns = np.asarray(data.get("returns", []), dtype=np.float64)
        if returns.shape == np.shape(vn.returns):
            vn.returns = returns
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, ModelFileError):
            raise
        raise ModelFileError(
            f"{where}: malformed normalisation state ({type(exc).__name__}: {exc})"
        ) from None


def restore_replay_buffer(model: Any, folder: Path) -> None:
    """Load ``replay_buffer.npz`` (plain arrays, ``allow_pickle=False``) into ``model.replay_buffer``."""
    path = Path(folder) / REPLAY_NPZ
    if not path.is_file():
        return  # a checkpoint before the first sample: an empty buffer
    buf = model.replay_buffer
    try:
        with np.load(path, allow_pickle=False) as npz:
            pos, full = int(npz["pos"]), bool(npz["full"])
            n = buf.buffer_size if full else pos
            if not 0 <= pos <= buf.buffer_size:
                raise ModelFileError(f"{path}: position {pos} outside the buffer of {buf.buffer_size}")
            for k in _BUFFER_ARRAYS:
                target = getattr(buf, k, None)
                if target is None:
                    continue
                a = npz[k]
                if a.shape != (n, *target.shape[1:]):
                    raise ModelFileError(
                        f"{path}: {k} has shape {a.shape}, expected {(n, *target.shape[1:])}"
                    )
                target[:n] = a
    except (OSError, KeyError, ValueError) as exc:
        if isinstance(exc, ModelFileError):
            raise
        raise ModelFileError(f"{path}: cannot read the replay buffer ({type(exc).__name__}: {exc})") from None
    buf.pos, buf.full = pos % buf.buffer_size, full or pos == buf.buffer_size


def restore_checkpoint_model(model: Any, folder: Path, device: str) -> int:
    """Restore weights, optimizers and counters into ``model``; returns its timesteps."""
    return restore_model(model, folder, device).num_timesteps
