"""Frozen parameter dataclasses: the plant, the EKF tuning, the score and the limits.

Every number of the benchmark lives here once, with its unit. The defaults are the course's
(``shared/facts/course_benchmark.md``) and the report's Table I / Table II.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ballbeam_env.validation import ConfigError, check_keys
from ballbeam_env.validation import check_int as _check_int
from ballbeam_env.validation import check_number as _check_range

__all__ = [
    "PlantParams",
    "EKFParams",
    "ScoreParams",
    "LimitParams",
    "HardwareParams",
    "RandomizationParams",
    "ConfigError",
    "from_mapping",
]


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters of the ball and beam, eq. (1) of the report (Table I).

    The friction coefficients are used only by the ``"friction"`` plant (eqs. 17-18).

    Two plant options of both plants (off by default), acting in the plant's integration and
    right-hand side (the Euler model and Jacobian of the report's EKF stay eq. 2):

    - ``u_deadzone``: the servo motor's deadzone (static friction of the SRV02's motor and gears);
      ``u_eff = sign(u) max(|u| - u_deadzone, 0)`` drives the servo (:func:`ballbeam_env.dynamics.deadzone`).
    - ``theta_offset``: the beam is level at the servo angle ``-theta_offset``, not at the encoder's
      zero (the zero is set at a stop or by eye); the ball's acceleration and friction use
      ``theta + theta_offset``.
    """

    g: float = 9.81  # gravitational acceleration, m/s^2
    r_g: float = 0.0254  # servo arm length, m
    L: float = 0.4255  # beam length, m
    K: float = 1.5  # servo (motor) gain, rad/(s V)
    tau: float = 0.025  # servo time constant, s
    mu_s: float = 0.15  # static friction coefficient, dimensionless (eq. 17)
    mu_r: float = 0.10  # rolling friction coefficient, dimensionless (eq. 18)
    u_deadzone: float = 0.0  # servo motor deadzone: |u| up to it moves nothing, V (0: none)
    theta_offset: float = 0.0  # beam level at servo angle -theta_offset (encoder zero error), rad

    def __post_init__(self) -> None:
        _check_range("plant", "g", self.g, 0.0, 100.0, lo_open=True)
        _check_range("plant", "r_g", self.r_g, 0.0, 1.0, lo_open=True)
        _check_range("plant", "L", self.L, 0.0, 10.0, lo_open=True)
        _check_range("plant", "K", self.K, 0.0, 100.0, lo_open=True)
        _check_range("plant", "tau", self.tau, 0.0, 10.0, lo_open=True)
        # Above 1/sqrt(2) the friction model loses its well-defined relative degree (report, V-2).
        _check_range("plant", "mu_s", self.mu_s, 0.0, 1 / math.sqrt(2), hi_open=True)
        _check_range("plant", "mu_r", self.mu_r, 0.0, 1 / math.sqrt(2), hi_open=True)
        _check_range("plant", "u_deadzone", self.u_deadzone, 0.0, 5.0)
        _check_range("plant", "theta_offset", self.theta_offset, -0.2, 0.2)

    @property
    def gain(self) -> float:
        """Ball acceleration per radian of servo angle at small angles, 5 g r_g / (7 L), m/s^2/rad."""
        return 5.0 * self.g * self.r_g / (7.0 * self.L)


@dataclass(frozen=True)
class EKFParams:
    """Tuning of the report's EKF (Section III-A, Appendix A, Table II).

    ``R_model = "sigmoid"`` uses the report's position-dependent ball-sensor variance, eq. (16):
    ``R_z = r_base + r_extra / (1 + exp(steepness (x1_hat + offset)))``.
    """

    P0: float = 0.1  # initial covariance, diagonal value (m^2, (m/s)^2, rad^2, (rad/s)^2)
    Q: tuple[float, float, float, float] = (0.01, 0.01, 0.01, 0.01)  # process noise variances
    R: tuple[float, float] = (0.01, 0.01)  # measurement variances: z (m^2), theta (rad^2)
    R_model: str = "constant"  # "constant" or "sigmoid" (eq. 16 for the z variance)
    r_base: float = 0.01  # eq. (16) base variance, m^2
    r_extra: float = 0.04  # eq. (16) extra variance at the servo end, m^2
    steepness: float = 30.0  # eq. (16) sigmoid steepness, 1/m
    offset: float = 0.1  # eq. (16) sigmoid centre at x1 = -offset, m

    def __post_init__(self) -> None:
        _check_range("ekf", "P0", self.P0, 0.0, 1e6, lo_open=True)
        object.__setattr__(self, "Q", _tuple_of("ekf", "Q", self.Q, 4))
        object.__setattr__(self, "R", _tuple_of("ekf", "R", self.R, 2))
        for i, q in enumerate(self.Q):
            _check_range("ekf", f"Q[{i}]", q, 0.0, 1e6)
        for i, r in enumerate(self.R):
            _check_range("ekf", f"R[{i}]", r, 0.0, 1e6, lo_open=True)
        if self.R_model not in ("constant", "sigmoid"):
            raise ConfigError(f"ekf.R_model = {self.R_model!r}; allowed 'constant' or 'sigmoid'")
        _check_range("ekf", "r_base", self.r_base, 0.0, 1e6, lo_open=True)
        _check_range("ekf", "r_extra", self.r_extra, 0.0, 1e6)
        _check_range("ekf", "steepness", self.steepness, 0.0, 1e4)
        _check_range("ekf", "offset", self.offset, -1.0, 1.0)


@dataclass(frozen=True)
class ScoreParams:
    """The course score J_total = w_t J_tracking + w_e J_energy + w_s J_safety."""

    tracking: float = 1800.0  # weight w_t on the mean squared tracking error, 1/m^2
    energy: float = 5.0  # weight w_e on the mean squared voltage, 1/V^2
    safety: float = 10.0  # weight w_s on the safety indicator
    z_unsafe: float = 0.19  # |z| >= this is unsafe, m
    theta_unsafe: float = math.radians(60.0)  # |theta| >= this is unsafe, rad
    safety_after: float = 1.0  # samples with t > this count for safety, s

    def __post_init__(self) -> None:
        for name in ("tracking", "energy", "safety"):
            _check_range("weights", name, getattr(self, name), 0.0, 1e9)
        _check_range("weights", "z_unsafe", self.z_unsafe, 0.0, 10.0, lo_open=True)
        _check_range("weights", "theta_unsafe", self.theta_unsafe, 0.0, math.pi, lo_open=True)
        _check_range("weights", "safety_after", self.safety_after, 0.0, 1e6)


@dataclass(frozen=True)
class LimitParams:
    """Saturation and the course simulator's stopping rule."""

    u_max: float = 10.0  # input saturation, V
    z_stop: float = 0.25  # the run stops when |z| exceeds this (ball off the beam), m
    theta_stop: float = math.pi / 2 - 0.01  # the run stops when |theta| exceeds this, rad

    def __post_init__(self) -> None:
        _check_range("limits", "u_max", self.u_max, 0.0, 1e3, lo_open=True)
        _check_range("limits", "z_stop", self.z_stop, 0.0, 10.0, lo_open=True)
        _check_range("limits", "theta_stop", self.theta_stop, 0.0, math.pi / 2, lo_open=True)


@dataclass(frozen=True)
class HardwareParams:
    """Hardware-like measurement and actuation effects of the simulated backend (off by default).

    The ball sensor's standard deviation grows towards the servo end of the beam, the shape the
    report found on the rig (Section V-1): ``std(z) = z_std + z_std_servo_end / (1 + exp(30 (z + 0.1)))``.
    """

    z_std: float = 0.0  # ball-sensor noise std far from the servo end, m
    z_std_servo_end: float = 0.0  # extra ball-sensor noise std at the servo end, m
    steepness: float = 30.0  # sigmoid steepness of the extra noise, 1/m
    offset: float = 0.1  # the extra noise is half-on at z = -offset, m
    theta_std: float = 0.0  # servo-angle noise std, rad
    encoder_counts: int = 0  # encoder counts per revolution for quantisation; 0 = none (rig: 4096)
    input_delay_steps: int = 0  # the voltage applied is the one commanded this many steps ago

    def __post_init__(self) -> None:
        _check_range("hardware", "z_std", self.z_std, 0.0, 1.0)
        _check_range("hardware", "z_std_servo_end", self.z_std_servo_end, 0.0, 1.0)
        _check_range("hardware", "steepness", self.steepness, 0.0, 1e4)
        _check_range("hardware", "offset", self.offset, -1.0, 1.0)
        _check_range("hardware", "theta_std", self.theta_std, 0.0, 1.0)
        _check_int("hardware", "encoder_counts", self.encoder_counts, 0, 10**9)
        _check_int("hardware", "input_delay_steps", self.input_delay_steps, 0, 1000)

    @property
    def active(self) -> bool:
        return bool(
            self.z_std
            or self.z_std_servo_end
            or self.theta_std
            or self.encoder_counts
            or self.input_delay_steps
        )

    @classmethod
    def rig_like(cls) -> HardwareParams:
        """Illustrative rig-like settings: 1 mm ball-sensor noise rising by 4 mm at the servo end,
        the SRV02's 4096-count encoder and one step of input delay."""
        return cls(z_std=0.001, z_std_servo_end=0.004, encoder_counts=4096, input_delay_steps=1)


@dataclass(frozen=True)
class RandomizationParams:
    """How the simulated plant differs from the model ``plant_params`` (off by default): a fixed
    mismatch of the servo and a per-episode randomisation for sim-to-real training.

    The EKF and the agents' design see ``plant_params``; the plant integrated is drawn at every
    reset: ``K`` uniformly from ``K K_scale [1 - K_rel, 1 + K_rel]``, ``tau`` from
    ``tau tau_scale [1 - tau_rel, 1 + tau_rel]``, ``mu_s`` from ``mu_s [1 - mu_s_rel, 1 + mu_s_rel]``
    and likewise ``mu_r``. ``K_scale`` and ``tau_scale`` are the true servo's gain and time
    constant relative to the model's (a rig's servo is not the datasheet's; ``configs/scenarios/*_hw.yaml``
    carry the values fitted to the report's hardware results), the ``_rel`` values relative half-widths.
    """

    K_rel: float = 0.0  # relative half-width for the servo gain K
    tau_rel: float = 0.0  # relative half-width for the servo time constant tau
    mu_s_rel: float = 0.0  # relative half-width for the static friction coefficient
    mu_r_rel: float = 0.0  # relative half-width for the rolling friction coefficient
    K_scale: float = 1.0  # true servo gain / model's K, dimensionless (centre of the K draw)
    tau_scale: float = 1.0  # true servo time constant / model's tau, dimensionless

    def __post_init__(self) -> None:
        for name in ("K_rel", "tau_rel", "mu_s_rel", "mu_r_rel"):
            _check_range("randomize", name, getattr(self, name), 0.0, 0.9)
        for name in ("K_scale", "tau_scale"):
            _check_range("randomize", name, getattr(self, name), 0.25, 4.0)

    @property
    def active(self) -> bool:
        rel = any((self.K_rel, self.tau_rel, self.mu_s_rel, self.mu_r_rel))
        return rel or self.K_scale != 1.0 or self.tau_scale != 1.0


def _tuple_of(owner: str, name: str, value: Any, n: int) -> tuple[float, ...]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return (float(value),) * n
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(
            f"{owner}.{name} must be a number or a list of {n} numbers, got {value!r}"
        ) from None
    if len(out) != n:
        raise ConfigError(f"{owner}.{name} must have {n} entries, got {len(out)}")
    return out


def from_mapping(cls: type, data: Mapping[str, Any] | Any, owner: str) -> Any:
    """Build the dataclass ``cls`` from a mapping, rejecting unknown keys with their names.

    An instance of ``cls`` is returned unchanged; ``None`` gives the defaults.
    """
    if data is None:
        return cls()
    if isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{owner} must be a mapping of {cls.__name__} fields, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    check_keys(owner, data, known)
    return cls(**dict(data))
