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
history                optional (``history``, :class:`HistorySpec`): for each of its signals,
                       ``x(t) - x(t - L)`` for every lag ``L`` (steps) and ``lp_T(x)(t) - x(t)``
                       for every low-pass time constant ``T`` (steps)
====================== =====================================================================

The history features need memory: a :class:`FeatureHistory` per batch of envs, made by
:meth:`PolicyInterface.new_history` and passed to :meth:`PolicyInterface.features` with the
episode starts (at a start the past is the present, so every history feature is 0). The loaded
agent keeps one for the envs it acts in, the trainers one per vector env.

The time since the start is dropped: the task is the same at every time, and a policy trained
on 20 s episodes must not see an input it never saw at t = 85 s.

Actions: the policy acts in [-1, 1]; ``u = u_max * a``, or for a residual policy
``u = clip(u_agent + scale * a, -u_max, u_max)``. With ``action_scale`` (V) set, a plain policy
acts in ``[-u_max / action_scale, u_max / action_scale]`` and ``u = action_scale * a``: the same
voltage range, but the policy's unit (and its Gaussian exploration noise) is ``action_scale`` volts.

A residual policy with ``residual_on = "command"`` corrects the classical agent's command before
its voltage stage (for the hardware trackers: before the deadzone band and the deadzone's
inversion, :func:`agents.learned.split_voltage_stage`), so that the correction decides with the
agent whether a deadzone-crossing pulse is sent; ``u_agent`` is then that command.

A residual policy with ``residual_deadband`` (V) sends 0 V wherever ``|u_agent + scale * a|`` is
below it: a voltage that would not pass the servo's deadzone moves nothing and costs energy, so a
correction can cancel a classical agent's pulse (or stay quiet between them) without paying for it.

Runs saved before ``velocity_error``, ``action_scale``, ``history``, ``residual_deadband`` and
``residual_on`` existed have none of them in their description; they load with the defaults (off,
``u_max``, none, 0 V, ``"voltage"``), which is what they were trained with.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ballbeam_env.config import ObservationSpec
from ballbeam_env.validation import check_bool, check_int, check_keys, check_number

__all__ = [
    "PolicyInterface",
    "HistorySpec",
    "FeatureHistory",
    "HISTORY_SIGNALS",
    "RESIDUAL_ON",
    "Normalizer",
    "LayoutError",
]


class LayoutError(ValueError):
    """An observation does not have the layout a policy was trained on."""


def _number(key: str, v: Any) -> float:
    return check_number("", key, v, -math.inf, math.inf, lo_open=True, hi_open=True)  # finite


def _integer(key: str, v: Any) -> int:
    return check_int("", key, v, 1, sys.maxsize)


def _boolean(key: str, v: Any) -> bool:
    return check_bool("", key, v)


HISTORY_SIGNALS = ("z", "dz", "theta", "dtheta", "error", "u_prev", "u_agent")
"""Signals a :class:`HistorySpec` may name: the state estimate's entries, the tracking error
``z_hat - z_ref``, the last voltage and (residual policies) the classical agent's voltage."""
MAX_LAG = 1000  # steps
RESIDUAL_ON = ("voltage", "command")
MAX_LOWPASS = 10_000.0  # steps


@dataclass(frozen=True)
class HistorySpec:
    """Which past of which signals the policy sees (module docstring).

    ``signals`` are names from :data:`HISTORY_SIGNALS`; ``lags`` are steps ``L >= 1`` (feature
    ``x(t) - x(t - L)``); ``lowpass`` are time constants ``T >= 1`` in steps of a first-order
    filter ``lp <- lp + (x - lp) / T`` (feature ``lp(t) - x(t)``). Voltages enter divided by
    ``u_max``, like the other features.
    """

    signals: tuple[str, ...]
    lags: tuple[int, ...] = ()
    lowpass: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not self.signals:
            raise ValueError("history.signals must name at least one signal")
        for name in self.signals:
            if name not in HISTORY_SIGNALS:
                raise ValueError(
                    f"history.signals: unknown signal {name!r}; allowed: {list(HISTORY_SIGNALS)}"
                )
        if len(set(self.signals)) != len(self.signals):
            raise ValueError(f"history.signals = {list(self.signals)} names a signal twice")
        if not (self.lags or self.lowpass):
            raise ValueError("history needs lags or lowpass (or both)")
        for lag in self.lags:
            if isinstance(lag, bool) or not isinstance(lag, int) or not 1 <= lag <= MAX_LAG:
                raise ValueError(f"history.lags: {lag!r} must be an integer in [1, {MAX_LAG}] (steps)")
        for tc in self.lowpass:
            if isinstance(tc, bool) or not isinstance(tc, int | float) or not 1.0 <= tc <= MAX_LOWPASS:
                raise ValueError(f"history.lowpass: {tc!r} must be a number in [1, {MAX_LOWPASS:g}] (steps)")

    @property
    def size(self) -> int:
        return len(self.signals) * (len(self.lags) + len(self.lowpass))

    @property
    def depth(self) -> int:
        """Steps of past kept (the longest lag)."""
        return max(self.lags, default=0)

    def describe(self) -> dict:
        return {"signals": list(self.signals), "lags": list(self.lags), "lowpass": list(self.lowpass)}

    @classmethod
    def from_mapping(cls, data: Any, where: str = "history") -> HistorySpec:
        """A spec from plain data (a config section or a run's description); ``ValueError`` naming
        the key on anything else."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where} must be a mapping, got {type(data).__name__}")
        check_keys(where, data, ("signals", "lags", "lowpass"), ValueError)
        out = {}
        for key in ("signals", "lags", "lowpass"):
            v = data.get(key, [])
            if not isinstance(v, list | tuple):
                raise ValueError(f"{where}.{key} must be a list, got {v!r}")
            out[key] = tuple(v)
        try:
            return cls(out["signals"], out["lags"], out["lowpass"])
        except ValueError as exc:
            raise ValueError(str(exc).replace("history", where, 1)) from None


class FeatureHistory:
    """The memory of the history features of ``n`` envs (one row each): the last ``depth`` values
    of every signal (a ring buffer) and the low-pass filters' states."""

    def __init__(self, spec: HistorySpec, n: int):
        self.spec = spec
        self.n = int(n)
        m = len(spec.signals)
        self._past = np.zeros((max(spec.depth, 1), self.n, m))  # _past[(k - j) % depth]: x(t - j)
        self._lp = np.zeros((len(spec.lowpass), self.n, m))
        self._k = 0  # steps pushed
        self._alpha = np.array([1.0 / t for t in spec.lowpass])
        self._fresh = np.ones(self.n, bool)  # no past yet: the next call is an episode start

    def step(self, x: NDArray, start: NDArray | None) -> NDArray[np.float64]:
        """History features (n, size) for the signals ``x`` (n, m) now; ``start`` marks the envs
        whose episode starts with this observation (their past is reset to ``x``)."""
        spec = self.spec
        restart = self._fresh if start is None else (self._fresh | np.asarray(start, bool).reshape(self.n))
        if restart.any():
            self._past[:, restart] = x[restart]
            self._lp[:, restart] = x[restart]
        self._fresh = np.zeros(self.n, bool)
        depth = self._past.shape[0]
        out = [x - self._past[(self._k - lag) % depth] for lag in spec.lags]  # x(t - L): pushed L steps ago
        if spec.lowpass:
            self._lp += self._alpha[:, None, None] * (x[None] - self._lp)
            out.extend(lp - x for lp in self._lp)
        if spec.depth:
            self._past[self._k % depth] = x
        self._k += 1
        return np.concatenate(out, axis=1)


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
    history: HistorySpec | None = None  # features with memory; None: of the observation alone
    residual_deadband: float = 0.0  # V; a residual's total voltage below this is sent as 0 V
    residual_on: str = "voltage"  # "command": the correction enters before the agent's voltage stage

    def __post_init__(self) -> None:
        if self.residual_on not in RESIDUAL_ON:
            raise ValueError(f"residual_on = {self.residual_on!r}; allowed: {list(RESIDUAL_ON)}")
        if self.residual_on != "voltage" and not self.residual:
            raise ValueError("residual_on is for residual policies")
        if not (np.isfinite(self.residual_deadband) and 0.0 <= self.residual_deadband < self.u_max):
            raise ValueError(
                f"residual_deadband = {self.residual_deadband!r} V must be in [0, u_max = {self.u_max})"
            )
        if self.residual_deadband > 0.0 and not self.residual:
            raise ValueError("residual_deadband is for residual policies")
        if self.history is not None:
            if "u_agent" in self.history.signals and not self.residual:
                raise ValueError("history signal 'u_agent' is for residual policies")
            n_state = self.obs.n_state
            for name in self.history.signals:
                if (
                    name in ("dz", "theta", "dtheta")
                    and ("z", "dz", "theta", "dtheta").index(name) >= n_state
                ):
                    raise ValueError(f"history signal {name!r}: the observation has {n_state} state entries")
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
        base = self.obs.n_state + 3 + len(self.preview_index) + 1 + (1 if self.residual else 0)
        return base + (0 if self.history is None else self.history.size)

    def new_history(self, n: int) -> FeatureHistory | None:
        """The memory of the history features for a batch of ``n`` envs (``None`` without history)."""
        return None if self.history is None else FeatureHistory(self.history, n)

    def describe(self) -> dict:
        """The layout as plain data (saved with a run; compared when a model is loaded); the
        options added later are written only when set, so that older layouts describe as before."""
        out = {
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
        if self.history is not None:
            out["history"] = self.history.describe()
        if self.residual_deadband:
            out["residual_deadband"] = self.residual_deadband
        if self.residual_on != "voltage":
            out["residual_on"] = self.residual_on
        return out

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
            history=None if desc.get("history") is None else HistorySpec.from_mapping(desc["history"]),
            residual_deadband=_number("residual_deadband", desc.get("residual_deadband", 0.0)),
            residual_on=desc.get("residual_on", "voltage"),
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

    def features(
        self,
        obs: NDArray,
        u_agent: NDArray | None = None,
        history: FeatureHistory | None = None,
        start: NDArray | None = None,
    ) -> NDArray[np.float32]:
        """Policy input for a (n, d) batch of observations (``u_agent``: (n,) volts, residual only).

        With ``history`` (:meth:`new_history`) the history features are appended and the memory
        advanced by one step; ``start`` (n,) marks the envs whose episode begins with ``obs``.
        """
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
        if self.history is not None:
            if history is None or history.n != n:
                raise ValueError(
                    f"a policy with history features needs its FeatureHistory for {n} env(s) "
                    "(PolicyInterface.new_history)"
                )
            base = s + 4 + m + (1 if self.residual else 0)
            out[:, base:] = history.step(self._signals(obs, u_agent), start)
        return out.astype(np.float32)

    def _signals(self, obs: NDArray, u_agent: NDArray | None) -> NDArray[np.float64]:
        """The history's signals (n, m) now, from the observation and the agent's voltage."""
        s = self.obs.n_state
        cols = []
        for name in self.history.signals:
            if name == "error":
                cols.append(obs[:, 0] - obs[:, s])
            elif name == "u_prev":
                cols.append(obs[:, self.obs.u_prev] / self.u_max)
            elif name == "u_agent":
                cols.append(np.asarray(u_agent, dtype=np.float64).reshape(-1) / self.u_max)
            else:
                cols.append(obs[:, ("z", "dz", "theta", "dtheta").index(name)])
        return np.stack(cols, axis=1)

    def volts(
        self,
        action: NDArray,
        u_agent: NDArray | None = None,
        stage: Callable[[NDArray], NDArray] | None = None,
    ) -> NDArray[np.float64]:
        """Voltages (n,) for policy actions (n, 1) in ``[-action_bound, action_bound]``.

        With ``residual_on = "command"``, ``u_agent`` is the agent's command before its voltage
        stage and ``stage`` that stage (commands (n,) to volts (n,)): ``u = stage(u_agent + scale a)``.
        """
        b = self.action_bound
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -b, b)
        if self.residual:
            if u_agent is None:
                raise ValueError("a residual policy needs the classical agent's voltage")
            u = np.asarray(u_agent, dtype=np.float64).reshape(-1) + self.residual_scale * a
            if self.residual_on == "command":
                if stage is None:
                    raise ValueError("a command residual needs its agent's voltage stage")
                u = np.asarray(stage(u), dtype=np.float64).reshape(-1)
            if self.residual_deadband:
                u = np.where(np.abs(u) < self.residual_deadband, 0.0, u)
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
        except KeyError as exc:
            raise LayoutError(f"{where}: malformed normalisation statistics: no {exc} entry") from None
        except (TypeError, ValueError) as exc:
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
