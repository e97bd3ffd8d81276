"""The course score J_total and its per-step shares (the env's reward).

From the samples ``(t_k, z_k, zr_k, theta_k, u_k)``, ``k = 0..N``, ``u_k`` being the input
computed at ``t_k`` (facts page)::

    J_tracking = sum_k (z_k - zr_k)^2 dt / (t_N - t_0)
    J_energy   = sum_k u_k^2 dt / (t_N - t_0)
    J_safety   = 1 if any sample with t_k > 1 s has |z_k| >= 0.19 m or |theta_k| >= 60 deg
    J_total    = 1800 J_tracking + 5 J_energy + 10 J_safety

Convention for the last sample: an episode of N steps computes the inputs u_0..u_{N-1}; no input
is computed at t_N, so the sample k = N counts the input the zero-order hold applies there,
u_N = u_{N-1}. A run that stops early (ball off the beam, servo past its range) scores infinity,
as in the course.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from ballbeam_env.params import ScoreParams

__all__ = ["episode_cost", "COST_KEYS"]

COST_KEYS = ("tracking", "energy", "safety", "total")


def episode_cost(
    t: ArrayLike,
    z: ArrayLike,
    z_ref: ArrayLike,
    theta: ArrayLike,
    u: ArrayLike,
    weights: ScoreParams = ScoreParams(),
    completed: bool = True,
) -> dict[str, float]:
    """The course score of one run from its samples k = 0..N.

    Parameters
    ----------
    t, z, z_ref, theta, u : array_like, shape (N + 1,)
        Sample times (s, uniformly spaced), ball position and reference (m), servo angle (rad)
        and the input computed at each sample (V). Pass ``u[N] = u[N-1]`` for the env's
        convention.
    weights : ScoreParams
        Weights and safety thresholds.
    completed : bool
        False for a run that stopped early: its total is infinite.

    Returns
    -------
    dict
        ``tracking`` (w_t J_tracking), ``energy`` (w_e J_energy), ``safety`` (w_s J_safety) and
        ``total``.
    """
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError("episode_cost needs at least two samples")
    dt = t[1] - t[0]
    span = t[-1] - t[0]
    e = np.asarray(z, dtype=float) - np.asarray(z_ref, dtype=float)
    u = np.asarray(u, dtype=float)
    tracking = weights.tracking * float(np.sum(e * e)) * dt / span
    energy = weights.energy * float(np.sum(u * u)) * dt / span
    late = t > weights.safety_after
    unsafe = (np.abs(np.asarray(z)[late]) >= weights.z_unsafe) | (
        np.abs(np.asarray(theta)[late]) >= weights.theta_unsafe
    )
    safety = weights.safety * float(bool(np.any(unsafe)))
    total = tracking + energy + safety if completed else math.inf
    return {"tracking": tracking, "energy": energy, "safety": safety, "total": total}
