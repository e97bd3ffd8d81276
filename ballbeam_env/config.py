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
from ballbeam_env.references import Reference, random_segment_bound, validate_reference_spec
from ballbeam_env.scoring import StepScore
from ballbeam_env.validation import check_int, check_keys, check_number

__all__ = [
    "EnvConfig",
    "ObservationSpec",
    "OBSERVATIONS",
    "DEFAULT_X0",
    "MAX_STEPS",
    "MAX_SEGMENTS",
    "check_x0",
    "check_start_states",
]

OBSERVATIONS = ("estimate", "measurement", "state")
DEFAULT_X0 = (0.0, 0.0, math.radians(-55.0), 0.0)  # the servo starts at its lower stop
MAX_STEPS = 100_000_000  # steps per episode (duration / dt)
MAX_SEGMENTS = 1 << 22  # segments of the random references held by one env (or a vector env)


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
        object.__setattr__(self, "preview_points", _int("preview_points", self.preview_points, 0, 10_000))
        h = check_number("", "preview_horizon", self.preview_horizon, 0.0, 100.0)
        object.__setattr__(self, "preview_horizon", h)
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


def _int(name: str, value: Any, lo: int, hi: int) -> int:
    return check_int("", name, value, lo, hi)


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
        its kind, a string). Numbers may be Python or NumPy scalars.

        Sizes are bounded so that an env fits in memory: an episode has at most
        :data:`MAX_STEPS` steps (``duration / dt``), and a random reference at most
        :data:`MAX_SEGMENTS` segments (``(duration + preview_horizon) / period_min``).
        """
        kw = dict(kw)
        check_keys("the BallBeam-v0 options", kw, _KNOWN_KEYS)
        out: dict[str, Any] = {
            "reference_params": _reference_params(kw),
            "observation": _observation(kw),
        }
        for name, typ in _PARAM_FIELDS:
            if name in kw:
                out[name] = from_mapping(typ, kw.pop(name), name)
        for name, lo, hi, lo_open in _NUMBERS:
            if name in kw:
                out[name] = _num(name, kw.pop(name), lo, hi, lo_open)
        if "substeps" in kw:
            out["substeps"] = _int("substeps", kw.pop("substeps"), 1, 1000)
        if "plant" in kw:
            plant = kw.pop("plant")
            if plant not in ("ideal", "friction"):
                raise ConfigError(f"plant = {plant!r}; allowed: ['ideal', 'friction']")
            out["plant"] = plant
        if "reference" in kw:
            out["reference"] = kw.pop("reference")
        x0 = kw.pop("x0", None)
        cfg = cls(**out)
        if x0 is not None:
            cfg = dataclasses.replace(cfg, x0=check_x0(x0, "x0", cfg.limits))
        cfg._check_sizes()
        ref = cfg.reference
        if not (isinstance(ref, Reference) or isinstance(ref, Callable) and not isinstance(ref, str)):
            validate_reference_spec(ref, cfg.reference_params)
        return cfg

    def _check_sizes(self) -> None:
        n = self.duration / self.dt
        if abs(n - round(n)) > 1e-6 * max(1.0, n):
            raise ConfigError(f"duration ({self.duration} s) must be a whole number of dt ({self.dt} s)")
        if self.n_steps > MAX_STEPS:
            raise ConfigError(
                f"duration / dt = {self.duration:g} s / {self.dt:g} s = {self.n_steps:.3g} steps; allowed at "
                f"most {MAX_STEPS:.0e} steps per episode (shorten duration or lengthen dt)"
            )
        self.check_reference_size(1)

    def check_reference_size(self, n_envs: int) -> None:
        """Raise :class:`ConfigError` if the random references of ``n_envs`` envs would hold more
        than :data:`MAX_SEGMENTS` segments (they are drawn and kept for a whole episode)."""
        segments = random_segment_bound(
            self.reference, self.reference_params, self.duration + self.observation.preview_horizon
        )
        if segments is not None and n_envs * segments > MAX_SEGMENTS:
            who = "" if n_envs == 1 else f"num_envs ({n_envs}) x "
            raise ConfigError(
                f"reference 'random': {who}about {segments} segments per episode (duration "
                f"{self.duration:g} s / period_min) is over the limit of {MAX_SEGMENTS} segments held in "
                "memory; shorten duration, raise period_min or use fewer envs"
            )


_KNOWN_KEYS = {f.name for f in dataclasses.fields(EnvConfig)} | {
    "amplitude",
    "period",
    "level",
    "preview_horizon",
    "preview_points",
}

# name, low, high, low bound open
_NUMBERS = (
    ("duration", 0.0, 1e6, True),
    ("dt", 1e-5, 1.0, False),
    ("termination_penalty", 0.0, 1e9, False),
)


def _reference_params(kw: dict[str, Any]) -> dict[str, Any]:
    """``reference_params`` with ``amplitude``, ``period`` and ``level`` folded in (popped from ``kw``)."""
    rparams = kw.pop("reference_params", None) or {}
    if not isinstance(rparams, Mapping):
        raise ConfigError(f"reference_params must be a mapping, got {rparams!r}")
    rparams = dict(rparams)
    for key in ("amplitude", "period", "level"):
        value = kw.pop(key, None)
        if value is not None:
            rparams[key] = value
    return rparams


def _observation(kw: dict[str, Any]) -> ObservationSpec:
    """The :class:`ObservationSpec` of ``observation``, ``preview_horizon``, ``preview_points``."""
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
    return obs


def check_x0(
    x0: Any, where: str = "x0", limits: LimitParams | None = None
) -> tuple[float, float, float, float]:
    """Validate an initial state: four finite numbers, with the ball on the beam and the servo in
    its range (``|z| <= limits.z_stop``, ``|theta| <= limits.theta_stop``; the defaults if None)."""
    return tuple(check_start_states(x0, None, where, limits).tolist())  # type: ignore[return-value]


def check_start_states(
    x0: Any, n: int | None, where: str = "x0", limits: LimitParams | None = None
) -> np.ndarray:
    """Validate initial states: shape ``(4,)`` (``n`` None), or ``(4,)`` for every env or
    ``(n, 4)`` one per env (returned as ``(n, 4)``); finite, the ball on the beam and the servo in
    its range."""
    limits = LimitParams() if limits is None else limits
    per_env = "" if n is None else f" or ({n}, 4), one per env"
    try:
        arr = np.asarray(x0)
        if arr.dtype.kind not in "iuf":
            raise TypeError
        arr = arr.astype(float)
    except (TypeError, ValueError):
        raise ConfigError(
            f"{where} must be four numbers [z, dz, theta, dtheta]{per_env}, got {x0!r}"
        ) from None
    if arr.shape != (4,) and (n is None or arr.shape != (n, 4)):
        raise ConfigError(
            f"{where} must have shape (4,) [z, dz, theta, dtheta]{per_env}, got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{where} must be finite, got {arr.tolist()}")
    z, th = arr[..., 0], arr[..., 2]
    if np.any(np.abs(z) > limits.z_stop):
        raise ConfigError(
            f"{where}: the ball is off the beam (z = {z.tolist()}); allowed |z| <= {limits.z_stop} m"
        )
    if np.any(np.abs(th) > limits.theta_stop):
        raise ConfigError(
            f"{where}: the servo is past its range (theta = {th.tolist()}); allowed |theta| <= {limits.theta_stop:.4f} rad"
        )
    return arr if n is None else np.broadcast_to(arr, (n, 4)).copy()
