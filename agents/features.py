"""The policy's side of the env: observation features and the action's scaling to volts.

The same :class:`PolicyInterface` is used by the training wrappers and by the loaded agent
(:mod:`agents.learned`), so that a trained policy sees at evaluation exactly what it saw in training.
It lives in the agents layer: ``ballbeam_train`` imports it from here, never the reverse.

Features, from one env observation (layout :class:`ballbeam_env.ObservationSpec`):

====================== =====================================================================
state                  ``[z_hat, dz_hat, theta_hat, dtheta_hat]`` (or the measurement)
reference              ``relative``: ``z_hat - z_ref``, else ``z_ref``; then ``dz_ref``
                       (``velocity_error``: ``dz_hat - dz_ref`` instead), ``ddz_ref``
preview                every ``preview_stride``-th preview point; ``relative``: minus ``z_ref(t)``
u_prev / u_max         the last voltage, scaled to [-1, 1]
u_agent / u_max        residual policies only: the classical agent's voltage now
====================== =====================================================================

The time since the start is dropped: the task is the same at every time, and a policy trained
on 20 s episodes must not see an input it never saw at t = 85 s.

Actions: the policy acts in [-1, 1]; ``u = u_max * a``, or for a residual policy
``u = clip(u_agent + scale * a, -u_max, u_max)``. With ``action_scale`` (V) set, a plain policy
acts in ``[-u_max / action_scale, u_max / action_scale]`` and ``u = action_scale * a``: the same
voltage range, but the policy's unit (and its Gaussian exploration noise) is ``action_scale`` volts.

Runs saved before ``velocity_error`` and ``action_scale`` existed have neither in their
description; they load with the defaults (off, ``u_max``), which is what they were trained with.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ballbeam_env.config import ObservationSpec
from ballbeam_env.validation import check_bool, check_int, check_number

__all__ = ["PolicyInterface", "Normalizer", "LayoutError"]


class LayoutError(ValueError):
    """An observation does not have the layout a policy was trained on."""


def _number(key: str, v: Any) -> float:
    return check_number("", key, v, -math.inf, math.inf, lo_open=True, hi_open=True)  # finite


def _integer(key: str, v: Any) -> int:
    return check_int("", key, v, 1, sys.maxsize)


def _boolean(key: str, v: Any) -> bool:
    return check_bool("", key, v)


@dataclass(frozen=True)
class PolicyInterface:
    """Maps env observations to policy features and policy actions to volts."""

    obs: ObservationSpec
    u_max: float = 10.0
    preview_stride: int = 1
    relative: bool = True
    residual_scale: float | None = None  # V; None: not a residual policy
    velocity_error: bool = False  # dz_hat - dz_ref in place of dz_ref
    action_scale: float | None = None  # V per unit of a plain policy's action; None: u_max

    def __post_init__(self) -> None:
        if self.action_scale is not None:
            if not (np.isfinite(self.action_scale) and 0.0 < self.action_scale <= self.u_max):
                raise ValueError(
                    f"action_scale = {self.action_scale!r} V must be in (0, u_max = {self.u_max}]"
                )
            if self.residual:
                raise ValueError("action_scale is for plain policies; a residual policy has residual_scale")

    @property
    def volts_per_unit(self) -> float:
        """Volts per unit of a plain policy's action."""
        return self.u_max if self.action_scale is None else float(self.action_scale)

    @property
    def action_bound(self) -> float:
        """The policy's action space is ``[-action_bound, action_bound]``."""
        return 1.0 if self.residual else self.u_max / self.volts_per_unit

    @property
    def residual(self) -> bool:
        return self.residual_scale is not None

    @property
    def preview_index(self) -> NDArray[np.intp]:
        sl = self.obs.preview
        idx = np.arange(sl.start, sl.stop)
        stride = self.preview_stride
        # keep every stride-th point counted from the far end, so the horizon is always included
        return idx[::-1][::stride][::-1].copy()

    @property
    def size(self) -> int:
        return self.obs.n_state + 3 + len(self.preview_index) + 1 + (1 if self.residual else 0)

    def describe(self) -> dict:
        """The layout as plain data (saved with a run; compared when a model is loaded)."""
        return {
            "observation": self.obs.kind,
            "preview_horizon": self.obs.preview_horizon,
            "preview_points": self.obs.preview_points,
            "obs_size": self.obs.size,
            "preview_stride": self.preview_stride,
            "relative": self.relative,
            "residual_scale": self.residual_scale,
            "velocity_error": self.velocity_error,
            "action_scale": self.action_scale,
            "u_max": self.u_max,
            "feature_size": self.size,
        }

    @classmethod
    def from_description(cls, desc: Mapping[str, Any]) -> PolicyInterface:
        """The interface :meth:`describe` wrote (a run's ``interface`` entry); raises ``KeyError``,
        ``TypeError`` or ``ValueError`` on a malformed description."""
        if not isinstance(desc, Mapping):
            raise TypeError(f"the interface must be a mapping, got {type(desc).__name__}")

        def opt_float(key: str) -> float | None:
            v = desc.get(key)
            return None if v is None else _number(key, v)

        return cls(
            obs=ObservationSpec(
                desc["observation"],
                _number("preview_horizon", desc["preview_horizon"]),
                desc["preview_points"],  # validated by ObservationSpec
            ),
            u_max=_number("u_max", desc["u_max"]),
            preview_stride=_integer("preview_stride", desc["preview_stride"]),
            relative=_boolean("relative", desc["relative"]),
            residual_scale=opt_float("residual_scale"),
            velocity_error=_boolean("velocity_error", desc.get("velocity_error", False)),
            action_scale=opt_float("action_scale"),
        )

    def check(self, obs: NDArray) -> NDArray[np.float64]:
        """The observation as a (n, d) float array, or :class:`LayoutError` naming both layouts."""
        a = np.asarray(obs, dtype=np.float64)
        d = self.obs.size
        if a.ndim == 1 and a.shape[0] == d:
            return a[None, :]
        if a.ndim == 2 and a.shape[1] == d:
            return a
        raise LayoutError(
            f"observation of shape {a.shape} does not match the layout the policy was trained on: "
            f"observation={self.obs.kind!r}, preview_points={self.obs.preview_points}, "
            f"preview_horizon={self.obs.preview_horizon} s, i.e. shape ({d},) or (n_envs, {d})"
        )

    def features(self, obs: NDArray, u_agent: NDArray | None = None) -> NDArray[np.float32]:
        """Policy input for a (n, d) batch of observations (``u_agent``: (n,) volts, residual only)."""
        spec = self.obs
        s = spec.n_state
        n = obs.shape[0]
        out = np.empty((n, self.size), dtype=np.float64)
        out[:, :s] = obs[:, :s]
        z_ref = obs[:, s]
        if self.relative:
            out[:, s] = obs[:, 0] - z_ref
        else:
            out[:, s] = z_ref
        out[:, s + 1 : s + 3] = obs[:, s + 1 : s + 3]
        if self.velocity_error:
            out[:, s + 1] = obs[:, 1] - obs[:, s + 1]
        idx = self.preview_index
        m = len(idx)
        prev = obs[:, idx]
        out[:, s + 3 : s + 3 + m] = prev - z_ref[:, None] if self.relative else prev
        out[:, s + 3 + m] = obs[:, spec.u_prev] / self.u_max
        if self.residual:
            if u_agent is None:
                raise ValueError("a residual policy needs the classical agent's voltage")
            out[:, s + 4 + m] = np.asarray(u_agent, dtype=np.float64).reshape(n) / self.u_max
        return out.astype(np.float32)

    def volts(self, action: NDArray, u_agent: NDArray | None = None) -> NDArray[np.float64]:
        """Voltages (n,) for policy actions (n, 1) in ``[-action_bound, action_bound]``."""
        b = self.action_bound
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -b, b)
        if self.residual:
            if u_agent is None:
                raise ValueError("a residual policy needs the classical agent's voltage")
            u = np.asarray(u_agent, dtype=np.float64).reshape(-1) + self.residual_scale * a
        else:
            u = self.volts_per_unit * a
        return np.clip(u, -self.u_max, self.u_max)


@dataclass(frozen=True)
class Normalizer:
    """Observation normalisation as SB3's ``VecNormalize`` applies it, from saved statistics."""

    mean: NDArray[np.float64]
    var: NDArray[np.float64]
    clip: float = 10.0
    epsilon: float = 1e-8

    def __call__(self, x: NDArray) -> NDArray[np.float32]:
        y = (np.asarray(x, dtype=np.float64) - self.mean) / np.sqrt(self.var + self.epsilon)
        return np.clip(y, -self.clip, self.clip).astype(np.float32)

    def to_dict(self) -> dict:
        return {
            "mean": self.mean.tolist(),
            "var": self.var.tolist(),
            "clip": self.clip,
            "epsilon": self.epsilon,
        }

    @classmethod
    def from_dict(cls, d: dict, size: int, where: str = "normalization") -> Normalizer:
        try:
            mean = np.asarray(d["mean"], dtype=np.float64)
            var = np.asarray(d["var"], dtype=np.float64)
            clip = float(d.get("clip", 10.0))
            eps = float(d.get("epsilon", 1e-8))
        except (KeyError, TypeError, ValueError) as exc:
            raise LayoutError(f"{where}: malformed normalisation statistics ({exc})") from None
        if mean.shape != (size,) or var.shape != (size,):
            raise LayoutError(
                f"{where}: normalisation statistics of size {mean.shape} / {var.shape} do not match the "
                f"policy's {size} features"
            )
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var >= 0)):
            raise LayoutError(f"{where}: normalisation statistics are not finite")
        return cls(mean, var, clip, eps)

    @classmethod
    def from_vecnormalize(cls, vn) -> Normalizer | None:
        if vn is None or not vn.norm_obs:
            return None
        rms = vn.obs_rms
        return cls(
            np.array(rms.mean, dtype=np.float64),
            np.array(rms.var, dtype=np.float64),
            float(vn.clip_obs),
            float(vn.epsilon),
        )
