"""The env's settings as one validated, frozen dataclass, and the observation layout.

``gym.make("BallBeam-v0", **kwargs)``, the vector env and YAML scenarios all go through
:meth:`EnvConfig.from_kwargs`, which rejects unknown keys and out-of-range values with a message
naming the key and its allowed range.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ballbeam_env.params import (
    ConfigError,
    EKFParams,
    HardwareParams,
    LimitParams,
    PlantParams,
    RandomizationParams,
    ScoreParams,
    from_mapping,
)
from ballbeam_env.references import Reference, validate_reference_spec
from ballbeam_env.scoring import StepScore
from ballbeam_env.validation import check_number

__all__ = ["EnvConfig", "ObservationSpec", "OBSERVATIONS", "DEFAULT_X0"]

OBSERVATIONS = ("estimate", "measurement", "state")
DEFAULT_X0 = (0.0, 0.0, math.radians(-55.0), 0.0)  # the servo starts at its lower stop


@dataclass(frozen=True)
class ObservationSpec:
    """Layout of the observation vector: which entries, how many preview points, and their slices.

    The table of entries (index, unit, meaning) is in :class:`~ballbeam_env.env.BallBeamEnv`'s
    docstring, "Observation Space", the one copy. ``kind`` chooses the first entries (the EKF
    estimate, the measurement ``[z, theta]`` or the true state); ``preview_horizon`` and
    ``preview_points`` the reference preview.
    """

    kind: str = "estimate"
    preview_horizon: float = 2.0  # s
    preview_points: int = 40

    def __post_init__(self) -> None:
        if self.kind not in OBSERVATIONS:
            raise ConfigError(f"observation = {self.kind!r}; allowed: {list(OBSERVATIONS)}")
        if (
            isinstance(self.preview_points, bool)
            or not isinstance(self.preview_points, int)
            or not (0 <= self.preview_points <= 10_000)
        ):
            raise ConfigError(f"preview_points = {self.preview_points!r}; allowed an integer in [0, 10000]")
        h = self.preview_horizon
        if isinstance(h, bool) or not isinstance(h, (int, float)) or not (0.0 <= h <= 100.0):
            raise ConfigError(f"preview_horizon = {h!r}; allowed [0, 100] s")
        if self.preview_points and h <= 0:
            raise ConfigError("preview_horizon must be > 0 when preview_points > 0")

    @property
    def n_state(self) -> int:
        return 2 if self.kind == "measurement" else 4

    @property
    def size(self) -> int:
        return self.n_state + 5 + self.preview_points

    @property
    def state(self) -> slice:
        return slice(0, self.n_state)

    @property
    def ref(self) -> slice:
        """``[z_ref, dz_ref, ddz_ref]`` now."""
        return slice(self.n_state, self.n_state + 3)

    @property
    def preview(self) -> slice:
        s = self.n_state + 3
        return slice(s, s + self.preview_points)

    @property
    def u_prev(self) -> int:
        return self.n_state + 3 + self.preview_points

    @property
    def time(self) -> int:
        return self.n_state + 4 + self.preview_points

    @property
    def preview_offsets(self) -> np.ndarray:
        """Times of the preview points after now, s."""
        n = self.preview_points
        return np.arange(1, n + 1) * (self.preview_horizon / n) if n else np.zeros(0)

    def bounds(self, u_max: float, duration: float) -> tuple[np.ndarray, np.ndarray]:
        """Finite, generous bounds of each entry (for the observation space; not limits)."""
        first = {
            "estimate": [1.0, 50.0, np.pi, 500.0],
            "measurement": [1.0, np.pi],
            "state": [1.0, 50.0, np.pi, 500.0],
        }[self.kind]
        high = np.array(first + [1.0, 1e3, 1e6] + [1.0] * self.preview_points + [u_max, duration])
        low = -high
        low[self.time] = 0.0
        return low, high

    def names(self) -> list[str]:
        """One name per entry of the observation vector."""
        first = {
            "estimate": ["z_hat", "dz_hat", "theta_hat", "dtheta_hat"],
            "measurement": ["z_meas", "theta_meas"],
            "state": ["z", "dz", "theta", "dtheta"],
        }[self.kind]
        prev = [f"z_ref(t+{o:g})" for o in self.preview_offsets]
        return first + ["z_ref", "dz_ref", "ddz_ref"] + prev + ["u_prev", "t"]


def _num(name: str, value: Any, lo: float, hi: float, lo_open: bool = False) -> float:
    return check_number("", name, value, lo, hi, lo_open=lo_open)


_PARAM_FIELDS = (
    ("plant_params", PlantParams),
    ("ekf", EKFParams),
    ("weights", ScoreParams),
    ("limits", LimitParams),
    ("hardware", HardwareParams),
    ("randomize", RandomizationParams),
)


@dataclass(frozen=True)
class EnvConfig:
    """All settings of one ball-and-beam env; the defaults are the course benchmark."""

    reference: Any = "random"  # name, mapping, Reference or callable t -> (z, dz, ddz)
    reference_params: Mapping[str, Any] = field(default_factory=dict)  # amplitude, period, level, ...
    duration: float = 90.0  # horizon T, s
    dt: float = 0.01  # control period, s
    x0: tuple[float, float, float, float] = DEFAULT_X0  # initial true state
    plant: str = "ideal"  # "ideal" (eq. 1) or "friction" (eqs. 17-18)
    plant_params: PlantParams = PlantParams()
    ekf: EKFParams = EKFParams()
    weights: ScoreParams = ScoreParams()
    limits: LimitParams = LimitParams()
    hardware: HardwareParams = HardwareParams()
    randomize: RandomizationParams = RandomizationParams()
    observation: ObservationSpec = ObservationSpec()
    termination_penalty: float = 100.0  # reward penalty when the run stops early
    substeps: int = 2  # RK4 substeps of the ball per control period

    def __post_init__(self) -> None:
        # Built directly (EnvConfig(limits={"u_max": 5})), mappings become their dataclasses,
        # validated as in from_kwargs.
        for name, typ in _PARAM_FIELDS:
            value = getattr(self, name)
            if not isinstance(value, typ):
                object.__setattr__(self, name, from_mapping(typ, value, name))
        if isinstance(self.observation, str):
            object.__setattr__(self, "observation", ObservationSpec(self.observation))
        elif isinstance(self.observation, Mapping):
            object.__setattr__(
                self, "observation", from_mapping(ObservationSpec, self.observation, "observation")
            )

    @property
    def n_steps(self) -> int:
        """Steps per episode, N = round(T / dt)."""
        return int(round(self.duration / self.dt))

    def step_score(self) -> StepScore:
        """The per-step reward share of this config's score (the single and the vector env's)."""
        return StepScore(self.n_steps, self.dt, self.weights, self.limits, self.termination_penalty)

    @classmethod
    def from_kwargs(cls, **kw: Any) -> EnvConfig:
        """Validate env keyword arguments (as given to ``gym.make``) into a config.

        Besides the fields, ``amplitude``, ``period`` and ``level`` go into ``reference_params``,
        and ``preview_horizon`` / ``preview_points`` into ``observation`` (which may be given as
        its kind, a string).
        """
        kw = dict(kw)
        known = {f.name for f in dataclasses.fields(cls)} | {
            "amplitude",
            "period",
            "level",
            "preview_horizon",
            "preview_points",
        }
        unknown = sorted(set(kw) - known)
        if unknown:
            raise ConfigError(f"unknown BallBeam-v0 option(s) {unknown}; allowed: {sorted(known)}")
        rparams = dict(kw.pop("reference_params", None) or {})
        for key in ("amplitude", "period", "level"):
            if kw.get(key) is not None:
                rparams[key] = kw.pop(key)
            else:
                kw.pop(key, None)
        obs = kw.pop("observation", "estimate")
        ph = kw.pop("preview_horizon", None)
        pp = kw.pop("preview_points", None)
        if isinstance(obs, str):
            obs = ObservationSpec(obs)
        elif isinstance(obs, Mapping):
            obs = from_mapping(ObservationSpec, obs, "observation")
        elif not isinstance(obs, ObservationSpec):
            raise ConfigError(f"observation must be one of {list(OBSERVATIONS)}, got {obs!r}")
        if ph is not None or pp is not None:
            obs = dataclasses.replace(
                obs,
                preview_horizon=obs.preview_horizon if ph is None else ph,
                preview_points=obs.preview_points if pp is None else pp,
            )
        out: dict[str, Any] = {"reference_params": rparams, "observation": obs}
        for name, typ in _PARAM_FIELDS:
            if name in kw:
                out[name] = from_mapping(typ, kw.pop(name), name)
        if "duration" in kw:
            out["duration"] = _num("duration", kw.pop("duration"), 0.0, 1e6, lo_open=True)
        if "dt" in kw:
            out["dt"] = _num("dt", kw.pop("dt"), 1e-5, 1.0)
        if "termination_penalty" in kw:
            out["termination_penalty"] = _num("termination_penalty", kw.pop("termination_penalty"), 0.0, 1e9)
        if "substeps" in kw:
            s = kw.pop("substeps")
            if isinstance(s, bool) or not isinstance(s, int) or not 1 <= s <= 1000:
                raise ConfigError(f"substeps = {s!r}; allowed an integer in [1, 1000]")
            out["substeps"] = s
        if "x0" in kw:
            out["x0"] = check_x0(kw.pop("x0"))
        if "plant" in kw:
            plant = kw.pop("plant")
            if plant not in ("ideal", "friction"):
                raise ConfigError(f"plant = {plant!r}; allowed: ['ideal', 'friction']")
            out["plant"] = plant
        if "reference" in kw:
            out["reference"] = kw.pop("reference")
        cfg = cls(**out)
        ref = cfg.reference
        if not (isinstance(ref, Reference) or isinstance(ref, Callable) and not isinstance(ref, str)):
            validate_reference_spec(ref, cfg.reference_params)
        n = cfg.duration / cfg.dt
        if abs(n - round(n)) > 1e-6 * max(1.0, n):
            raise ConfigError(f"duration ({cfg.duration} s) must be a whole number of dt ({cfg.dt} s)")
        return cfg


def check_x0(x0: Any, where: str = "x0") -> tuple[float, float, float, float]:
    """Validate an initial state: four finite numbers."""
    try:
        arr = np.asarray(x0, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where} must be four numbers [z, dz, theta, dtheta], got {x0!r}") from None
    if arr.shape != (4,):
        raise ConfigError(f"{where} must have shape (4,) [z, dz, theta, dtheta], got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{where} must be finite, got {arr.tolist()}")
    return tuple(float(v) for v in arr)  # type: ignore[return-value]
