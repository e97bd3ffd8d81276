"""The simulated plant: eq. (1) (or eqs. 17-18), with optional hardware-like effects."""

from __future__ import annotations

import dataclasses
import math
from collections import deque

import numpy as np
from numpy.typing import NDArray

from ballbeam_env import dynamics
from ballbeam_env.backends.base import Backend
from ballbeam_env.params import HardwareParams, PlantParams, RandomizationParams

__all__ = ["SimBackend", "measure", "randomized_params"]


def randomized_params(p: PlantParams, r: RandomizationParams, rng: np.random.Generator) -> PlantParams:
    """Draw K, tau, mu_s and mu_r uniformly within their relative ranges around the true plant
    (``K K_scale``, ``tau tau_scale``, ``mu_s``, ``mu_r``); one draw each, always, so the random
    stream does not depend on which ranges are zero."""
    scale = rng.uniform(-1.0, 1.0, size=4)
    return dataclasses.replace(
        p,
        K=p.K * r.K_scale * (1.0 + r.K_rel * scale[0]),
        tau=p.tau * r.tau_scale * (1.0 + r.tau_rel * scale[1]),
        mu_s=min(p.mu_s * (1.0 + r.mu_s_rel * scale[2]), 0.7),
        mu_r=min(p.mu_r * (1.0 + r.mu_r_rel * scale[3]), 0.7),
    )


def measure(x: NDArray, hw: HardwareParams, rng: np.random.Generator | None) -> NDArray:
    """The measurement ``[z, theta]`` of the state ``x`` (batch-shaped), with noise and the
    encoder's quantisation when ``hw`` asks for them (``rng`` may be None when it does not)."""
    x = np.asarray(x, dtype=float)
    z = x[..., 0]
    th = x[..., 2]
    if hw.z_std or hw.z_std_servo_end:
        std = hw.z_std + hw.z_std_servo_end / (1.0 + np.exp(hw.steepness * (z + hw.offset)))
        z = z + std * rng.standard_normal(np.shape(z))
    if hw.theta_std:
        th = th + hw.theta_std * rng.standard_normal(np.shape(th))
    if hw.encoder_counts:
        q = 2.0 * math.pi / hw.encoder_counts
        th = np.round(th / q) * q
    return np.stack(np.broadcast_arrays(z, th), axis=-1)


class SimBackend(Backend):
    """The course simulator: eq. (1) integrated over each interval with the input held.

    Parameters
    ----------
    params : PlantParams
        Nominal plant parameters.
    plant : {"ideal", "friction"}
        The model integrated.
    dt : float
        Control period, s.
    hardware : HardwareParams
        Sensor noise, encoder quantisation and input delay (all off by default).
    randomize : RandomizationParams
        Per-episode randomisation of K, tau, mu_s, mu_r (off by default).
    substeps : int
        RK4 substeps for the ball per interval.
    """

    name = "sim"
    provides_state = True

    def __init__(
        self,
        params: PlantParams = PlantParams(),
        plant: str = "ideal",
        dt: float = 0.01,
        hardware: HardwareParams = HardwareParams(),
        randomize: RandomizationParams = RandomizationParams(),
        substeps: int = 2,
    ):
        if plant not in dynamics.PLANTS:
            raise ValueError(f"unknown plant {plant!r}; known: {dynamics.PLANTS}")
        self.nominal = params
        self.params = params
        self.plant = plant
        self.dt = dt
        self.hardware = hardware
        self.randomize = randomize
        self.substeps = substeps
        self._x: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # the state, as floats
        self._rng: np.random.Generator | None = None
        self._delay: deque[float] = deque()

    @property
    def state(self) -> NDArray:
        return np.array(self._x)

    def reset(self, x0: NDArray, rng: np.random.Generator) -> NDArray:
        self._rng = rng
        self.params = (
            randomized_params(self.nominal, self.randomize, rng) if self.randomize.active else self.nominal
        )
        self._x = tuple(np.asarray(x0, dtype=float).reshape(4).tolist())
        self._delay = deque([0.0] * self.hardware.input_delay_steps)
        return self._measure()

    def apply(self, u: float) -> NDArray:
        if self._delay:
            self._delay.append(u)
            u = self._delay.popleft()
        self._x = dynamics.step_components(
            *self._x, float(u), self.dt, self.params, self.plant, self.substeps
        )
        return self._measure()

    def _measure(self) -> NDArray:
        x = self._x
        if not self.hardware.active:
            return np.array((x[0], x[2]))
        return measure(np.array(x), self.hardware, self._rng)
