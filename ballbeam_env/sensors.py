"""What lies between the model and the agent on a real rig: sensor noise, the encoder, the input
delay, and the per-episode spread of the plant's parameters.

Pure functions of arrays (and the env's generators), shared by the simulator backend (one env,
arrays of shape ``(1,)`` or floats), the vector env (arrays of shape ``(N,)``) and the rig
emulator, so every plant path draws the same numbers from the same streams.

=================== =====================================================================
effect              model (:class:`~ballbeam_env.params.HardwareParams`)
=================== =====================================================================
ball sensor noise   ``z + sigma(z) n``, ``sigma(z) = z_std + z_std_servo_end / (1 + exp(s (z + o)))``
servo angle noise   ``theta + theta_std n``
encoder             ``theta`` rounded to a multiple of ``2 pi / encoder_counts``
input delay         the voltage applied is the one commanded ``input_delay_steps`` steps ago
randomisation       K, tau, mu_s, mu_r scaled by ``1 + rel U[-1, 1]`` per episode
=================== =====================================================================
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ballbeam_env.params import HardwareParams, PlantParams, RandomizationParams

__all__ = [
    "RANDOMIZED_FIELDS",
    "ball_noise_std",
    "measure",
    "measure_rows",
    "randomized_params",
    "randomize_rows",
    "delay_line",
    "delay_push",
]

RANDOMIZED_FIELDS = ("K", "tau", "mu_s", "mu_r")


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


def randomize_rows(
    plant: Any,
    nominal: PlantParams,
    r: RandomizationParams,
    rngs: Sequence[np.random.Generator],
    rows: NDArray,
) -> None:
    """:func:`randomized_params` for the envs ``rows``, each from its own generator ``rngs[i]``,
    written into the per-env arrays ``plant.K``, ``plant.tau``, ``plant.mu_s``, ``plant.mu_r``."""
    for i in rows:
        p = randomized_params(nominal, r, rngs[i])
        for f in RANDOMIZED_FIELDS:
            getattr(plant, f)[i] = getattr(p, f)


def ball_noise_std(z, hw: HardwareParams, exp=np.exp):
    """The ball sensor's standard deviation at ``z`` (float or array), m:
    ``z_std + z_std_servo_end / (1 + exp(steepness (z + offset)))`` (``exp``: ``math.exp`` for a
    float, the default ``np.exp`` for either)."""
    return hw.z_std + hw.z_std_servo_end / (1.0 + exp(hw.steepness * (z + hw.offset)))


def measure(x: NDArray, hw: HardwareParams, rng: np.random.Generator | None) -> NDArray:
    """The measurement ``[z, theta]`` of the state ``x`` (batch-shaped), with noise and the
    encoder's quantisation when ``hw`` asks for them (``rng`` may be None when it does not)."""
    x = np.asarray(x, dtype=float)
    z = x[..., 0]
    th = x[..., 2]
    if hw.z_std or hw.z_std_servo_end:
        z = z + ball_noise_std(z, hw) * rng.standard_normal(np.shape(z))
    if hw.theta_std:
        th = th + hw.theta_std * rng.standard_normal(np.shape(th))
    if hw.encoder_counts:
        q = 2.0 * math.pi / hw.encoder_counts
        th = np.round(th / q) * q
    return np.stack(np.broadcast_arrays(z, th), axis=-1)


def measure_rows(
    z: NDArray, th: NDArray, hw: HardwareParams, rngs: Sequence[np.random.Generator | None]
) -> tuple[NDArray, NDArray]:
    """The measurements ``(z, theta)`` of envs with true ``z``, ``theta`` (shape ``(m,)``), env
    ``a`` drawing its noise from ``rngs[a]`` in the order of :func:`measure` for one env (so a
    batch and one env alone draw the same numbers). Without ``hw`` effects, ``z`` and ``th``."""
    if not hw.active:
        return z, th
    if not (hw.z_std or hw.z_std_servo_end or hw.theta_std):  # encoder quantisation only: no draws
        y = measure(np.stack((z, np.zeros_like(z), th, np.zeros_like(th)), axis=-1), hw, None)
        return y[:, 0], y[:, 1]
    if not len(rngs):  # no env to measure (every one of a batch is being reset)
        return np.asarray(z, dtype=float)[:0], np.asarray(th, dtype=float)[:0]
    y = np.array([measure(np.array([z[a], 0.0, th[a], 0.0]), hw, rng) for a, rng in enumerate(rngs)])
    return y[:, 0], y[:, 1]


def delay_line(steps: int, n: int | None = None) -> NDArray:
    """An input delay of ``steps`` samples holding zeros: shape ``(steps,)`` for one env,
    ``(steps, n)`` for ``n`` envs (a ring buffer driven by :func:`delay_push`)."""
    return np.zeros(steps if n is None else (steps, n))


def delay_push(line: NDArray, head: int, u: Any) -> tuple[Any, int]:
    """Push the commanded ``u`` (a float, or one per env) into the ring ``line`` at ``head``;
    return the input applied now (the one pushed ``len(line)`` steps ago) and the next head.
    ``line`` must have at least one slot."""
    applied = line[head].copy() if line.ndim > 1 else float(line[head])
    line[head] = u
    return applied, (head + 1) % line.shape[0]
