"""The simulated plant: eq. (1) (or eqs. 17-18), with optional hardware-like effects."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ballbeam_env import dynamics
from ballbeam_env.backends.base import Backend
from ballbeam_env.params import HardwareParams, PlantParams, RandomizationParams
from ballbeam_env.sensors import delay_line, delay_push, measure_rows, randomized_params

__all__ = ["SimBackend"]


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
        self._delay = delay_line(hardware.input_delay_steps)
        self._delayed = hardware.input_delay_steps > 0
        self._sensed = bool(
            hardware.z_std or hardware.z_std_servo_end or hardware.theta_std or hardware.encoder_counts
        )
        self._head = 0

    @property
    def state(self) -> NDArray:
        return np.array(self._x)

    def reset(self, x0: NDArray, rng: np.random.Generator) -> NDArray:
        self._rng = rng
        self.params = (
            randomized_params(self.nominal, self.randomize, rng) if self.randomize.active else self.nominal
        )
        self._x = tuple(np.asarray(x0, dtype=float).reshape(4).tolist())
        self._delay[:] = 0.0
        return self._measure()

    def apply(self, u: float) -> NDArray:
        if self._delayed:  # the voltage applied is the one commanded input_delay_steps ago
            u, self._head = delay_push(self._delay, self._head, u)
        self._x = dynamics.step_components(
            *self._x, float(u), self.dt, self.params, self.plant, self.substeps
        )
        return self._measure()

    def _measure(self) -> NDArray:
        x = self._x
        if not self._sensed:  # exact measurements
            return np.array((x[0], x[2]))
        z, th = measure_rows(np.array(x[:1]), np.array(x[2:3]), self.hardware, [self._rng])
        return np.array((z[0], th[0]))
