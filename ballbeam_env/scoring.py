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

from ballbeam_env._jit import jitable, scalar_overload
from ballbeam_env.params import LimitParams, ScoreParams

__all__ = ["episode_cost", "StepScore", "COST_KEYS", "score_sample"]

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


class StepScore:
    """The per-sample share of the course score, for one env (floats) or a batch (arrays).

    The single env and the vector env both call :meth:`step`, so their rewards are the same
    numbers. ``J_total``'s sums over the samples k = 0..N are accumulated as the episode runs.
    """

    def __init__(
        self,
        n_steps: int,
        dt: float,
        weights: ScoreParams = ScoreParams(),
        limits: LimitParams = LimitParams(),
        termination_penalty: float = 100.0,
    ):
        self.n_steps = n_steps
        span = n_steps * dt
        self.wt = weights.tracking * dt / span  # w dt / T per sample
        self.we = weights.energy * dt / span
        self.weights = weights
        self.limits = limits
        self.penalty = termination_penalty
        w, lim = weights, limits
        self.row = np.array(
            [n_steps, self.wt, self.we, w.safety, w.z_unsafe, w.theta_unsafe, w.safety_after]
            + [lim.z_stop, lim.theta_stop, termination_penalty],
            dtype=float,
        )
        """The constants of :func:`score_sample`: ``n_steps``, the tracking and energy weights per
        sample, the safety weight, ``z_unsafe``, ``theta_unsafe``, ``safety_after``, ``z_stop``,
        ``theta_stop``, the termination penalty."""

    def safe(self, z, th):
        """The sample is inside |z| < z_unsafe and |theta| < theta_unsafe."""
        w = self.weights
        return (abs(z) < w.z_unsafe) & (abs(th) < w.theta_unsafe)

    def start(self, z, th, z_ref):
        """Sample 0 of an episode: its squared tracking error (charged with sample 1) and whether
        it is safe."""
        e = z - z_ref
        return e * e, self.safe(z, th)

    def step(self, k, t, z, th, z_ref, u, e0, tracking_sum, energy_sum, unsafe):
        """Score sample ``k`` (time ``t``): ball ``z``, servo ``th``, reference ``z_ref`` and the
        input ``u`` applied over the interval that ended there; ``e0`` is sample 0's squared
        tracking error (charged at k = 1). Floats or arrays (:func:`score_sample`, which the
        compiled kernels run on floats).

        Returns ``(reward, safe, terminated, truncated, tracking_sum, energy_sum, unsafe)``.
        """
        return score_sample(k, t, z, th, z_ref, u, e0, tracking_sum, energy_sum, unsafe, self.row)

    def episode_cost(self, tracking_sum, energy_sum, unsafe, completed) -> dict:
        """``tracking``, ``energy``, ``safety`` and ``total`` (inf where not ``completed``) from the
        sums of :meth:`step`: floats for one env, arrays for a batch."""
        tracking = self.wt * tracking_sum
        energy = self.we * energy_sum
        safety = self.weights.safety * unsafe  # (a bool times a float: the float or 0.0)
        total = tracking + energy + safety
        if isinstance(total, np.ndarray):
            total = np.where(completed, total, math.inf)
        elif not completed:
            total = math.inf
        return {"tracking": tracking, "energy": energy, "safety": safety, "total": total}

    def stop_reason(self, z) -> str:
        """Why a run whose ball is at ``z`` stopped early."""
        return "ball off the beam" if abs(z) > self.limits.z_stop else "servo past its range"


def _not_bool(a):
    return not a


def _not(a):
    """Logical not of a bool or a bool array."""
    return np.logical_not(a) if isinstance(a, np.ndarray) else not a


scalar_overload(_not, _not_bool)


@jitable(inline="always")
def score_sample(k, t, z, th, z_ref, u, e0, tracking_sum, energy_sum, unsafe, S):
    """:meth:`StepScore.step` with its constants ``S`` (:attr:`StepScore.row`): floats or arrays
    in Python, floats in the compiled kernels (the one writing of the score's tests).

    Returns ``(reward, safe, terminated, truncated, tracking_sum, energy_sum, unsafe)``.
    """
    n_steps = S[0]
    # (A bool times a float is the float or 0.0, for Python floats and arrays alike.)
    e = z - z_ref
    e2 = e * e + e0 * (k == 1)
    u2 = u * u
    u2 = u2 + u2 * (k == n_steps)  # the sample k = N holds the last input
    cost = S[1] * e2 + S[2] * u2
    az, ath = abs(z), abs(th)
    safe = (az < S[4]) & (ath < S[5])  # (StepScore.safe, sharing |z| and |theta|)
    charge = _not(safe) & (t > S[6]) & _not(unsafe)
    cost = cost + S[3] * charge
    terminated = _not((az <= S[7]) & (ath <= S[8]))
    truncated = _not(terminated) & (k >= n_steps)
    reward = -cost - S[9] * terminated
    return reward, safe, terminated, truncated, tracking_sum + e2, energy_sum + u2, unsafe | charge
