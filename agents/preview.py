"""LQ preview tracking: the optimal linear tracker given the reference the env shows ahead.

For the zero-order-hold model ``x+ = A x + B u`` linearised at the origin and the stage cost of the
course score, ``q (z_k - r_k)^2 + rho u_k^2``, the value function is ``x' P x - 2 s_k' x + const``
with ``P`` the DARE solution and ``s_k = A_cl' s_{k+1} + C' q r_k`` (``A_cl = A - B K``). The
optimal input is therefore::

    u_k = -K x_k + g' s_{k+1},      g = B / (rho + B' P B)
    s_{k+1} = sum_{j<N} (A_cl')^j C' q r_{k+1+j}  +  (A_cl')^N s_inf(r_{k+N})

where the preview covers ``N`` steps and, beyond it, the reference is taken as constant at its last
previewed value (``s_inf(r) = (I - A_cl')^-1 C' q r``). The reference at each step comes from the
observation's preview points by linear interpolation; the whole feedforward is one precomputed
weight vector applied to ``[z_ref(t), preview...]``, so a step costs two dot products.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.base import ClassicalAgent, register_agent
from agents.common import check_number
from agents.lqr import score_lqr
from ballbeam_env.params import ConfigError

__all__ = ["PreviewLQRAgent", "PreviewLQRConfig", "preview_gains"]


def preview_gains(
    Ad: NDArray, Bd: NDArray, K: NDArray, P: NDArray, q: float, rho: float, n_steps: int
) -> tuple[NDArray, float]:
    """Feedforward weights ``f`` (shape ``(n_steps,)``, on ``r_{k+1} .. r_{k+N}``) and the tail
    weight on ``r_{k+N}`` of the LQ preview tracker (module docstring)."""
    B = Bd.reshape(4)
    g = B / (rho + B @ P @ B)
    Acl_T = (Ad - np.outer(B, K)).T
    Cq = np.array([q, 0.0, 0.0, 0.0])
    f = np.empty(n_steps)
    v = Cq.copy()  # (A_cl')^j C' q
    for j in range(n_steps):
        f[j] = g @ v
        v = Acl_T @ v
    s_inf = np.linalg.solve(np.eye(4) - Acl_T, Cq)
    tail = float(g @ np.linalg.matrix_power(Acl_T, n_steps) @ s_inf)
    return f, tail


@dataclass(frozen=True)
class PreviewLQRConfig:
    """LQ preview tracker; ``None`` weights take the score's (1800 and 5), ``None`` horizon the
    observation's whole preview."""

    q_tracking: float | None = None  # weight on (z - z_ref)^2, 1/m^2
    r_energy: float | None = None  # weight on u^2, 1/V^2
    horizon: float | None = None  # preview used, s (at most the observation's preview_horizon)

    def __post_init__(self) -> None:
        if self.q_tracking is not None:
            check_number("preview_lqr", "q_tracking", self.q_tracking, 0.0, 1e9, lo_open=True)
        if self.r_energy is not None:
            check_number("preview_lqr", "r_energy", self.r_energy, 0.0, 1e9, lo_open=True)
        if self.horizon is not None:
            check_number("preview_lqr", "horizon", self.horizon, 0.0, 100.0)


@register_agent("preview_lqr")
class PreviewLQRAgent(ClassicalAgent):
    """Infinite-horizon LQ tracker with finite preview (module docstring) on the EKF estimate."""

    Config = PreviewLQRConfig

    def __init__(self, config=None, context=None):
        super().__init__(config, context)
        c, ctx, spec = self.config, self.context, self.obs_spec
        q = ctx.weights.tracking if c.q_tracking is None else c.q_tracking
        rho = ctx.weights.energy if c.r_energy is None else c.r_energy
        horizon = spec.preview_horizon if c.horizon is None else c.horizon
        if horizon > spec.preview_horizon + 1e-9:
            raise ConfigError(
                f"preview_lqr.horizon = {horizon} s is out of range; allowed [0, {spec.preview_horizon}] "
                "(the observation's preview_horizon)"
            )
        self.K, P, Ad, Bd = score_lqr(ctx.plant, ctx.dt, q, rho)
        n = int(round(horizon / ctx.dt)) if spec.preview_points else 0
        f, tail = preview_gains(Ad, Bd, self.K, P, q, rho, n)
        # Reference at steps 1..n by linear interpolation of [z_ref(t), preview points]: r = W p.
        knots = np.concatenate(([0.0], spec.preview_offsets))
        W = np.zeros((n, knots.size))
        for j in range(n):
            t = (j + 1) * ctx.dt
            i = min(int(np.searchsorted(knots, t, side="right")) - 1, knots.size - 2)
            lam = (t - knots[i]) / (knots[i + 1] - knots[i])
            lam = min(max(lam, 0.0), 1.0)
            W[j, i] += 1.0 - lam
            W[j, i + 1] += lam
        w = f @ W if n else np.zeros(knots.size)
        if n:
            w = w + tail * W[-1]
        else:
            w[0] += tail
        self.ff_weights = w  # on [z_ref(t), z_ref(t + h/n_p), ..., z_ref(t + h)]
        s = spec.ref.start
        self._idx = np.concatenate(([s], np.arange(spec.preview.start, spec.preview.stop)))

    def act(self, obs: NDArray) -> float:
        return float(self.ff_weights @ obs[self._idx] - self.K @ obs[0:4])
