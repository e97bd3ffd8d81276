"""The simulated plant: eq. (1) (or eqs. 17-18), with optional hardware-like effects."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from ballbeam_env import dynamics
from ballbeam_env.backends.base import Backend
from ballbeam_env.kernels import PLANT_ROWS, plant_batch, plant_rows
from ballbeam_env.params import HardwareParams, PlantParams, RandomizationParams
from ballbeam_env.sensors import delay_line, delay_push, measure_rows, randomized_params

__all__ = ["SimBackend"]


class SimBackend(Backend):
    """The course simulator: eq. (1) integrated over each interval with the input held.

    The plant is a batch of one for the compiled integrator :func:`ballbeam_env.kernels.plant_batch`
    (the vector env's, checked against :func:`ballbeam_env.dynamics.step_components`).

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
        self._X = np.zeros((1, 4))  # the state, one row
        self._Y = np.zeros((1, 2))  # its measurement (exact or quantised)
        self._u = np.zeros(1)
        self._table = plant_rows(params, 1)
        self._nodes, self._decay = _servo_tables(dt, substeps, params.tau)
        self._friction = plant == "friction"
        self._quantum = 2.0 * math.pi / hardware.encoder_counts if hardware.encoder_counts else 0.0
        self._rng: np.random.Generator | None = None
        self._delay = delay_line(hardware.input_delay_steps)
        self._delayed = hardware.input_delay_steps > 0
        self._noisy = bool(hardware.z_std or hardware.z_std_servo_end or hardware.theta_std)
        self._head = 0

    @property
    def state(self) -> NDArray:
        return self._X[0].copy()

    def reset(self, x0: NDArray, rng: np.random.Generator) -> NDArray:
        self._rng = rng
        self.params = (
            randomized_params(self.nominal, self.randomize, rng) if self.randomize.active else self.nominal
        )
        if self.randomize.active:
            self._table[0] = [getattr(self.params, f) for f in PLANT_ROWS]
            self._nodes, self._decay = _servo_tables(self.dt, self.substeps, self.params.tau)
        self._X[0] = np.asarray(x0, dtype=float).reshape(4)
        self._delay[:] = 0.0
        return self._measure(exact=False)

    def apply(self, u: float) -> NDArray:
        if self._delayed:  # the voltage applied is the one commanded input_delay_steps ago
            u, self._head = delay_push(self._delay, self._head, u)
        self._u[0] = u
        plant_batch(
            self._X, self._u, self._table, self._nodes, self._decay, self.dt, self.substeps,
            self._friction, self._Y, self._quantum,
        )  # fmt: skip
        return self._measure(exact=True)

    def _measure(self, exact: bool) -> NDArray:
        """The measurement of the state: the kernel's (exact, or quantised by the encoder) when
        ``exact`` and there is no noise, else :func:`~ballbeam_env.sensors.measure_rows`."""
        if exact and not self._noisy:
            return self._Y[0].copy()
        X = self._X
        z, th = measure_rows(X[:, 0], X[:, 2], self.hardware, [self._rng])
        return np.array((z[0], th[0]))


def _servo_tables(dt: float, substeps: int, tau: float) -> tuple[NDArray, NDArray]:
    """The RK4 node times and the servo's decay there, one row: the integrator's own
    (``dynamics._servo_nodes``, NumPy's ``exp``) as the kernel's arrays."""
    nodes, decay = dynamics._servo_nodes(dt, substeps, tau)
    return np.array(nodes), np.array(decay).reshape(1, -1)
