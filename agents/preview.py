"""LQ preview tracking: the optimal linear tracker given the reference the env shows ahead.

For the zero-order-hold model linearised at the origin, ``x+ = A x + B u + E r`` (``E = 0``
unless the state carries the integral of the position error, below), and the stage cost of the
course score, ``q (z_k - r_k)^2 + rho u_k^2``, the value function is ``x' P x - 2 s_k' x + const``
with ``P`` the DARE solution and ``s_k = A_cl' (s_{k+1} - P E r_k) + C' q r_k``
(``A_cl = A - B K``). The optimal input is therefore::

    u_k = -K x_k + g' (s_{k+1} - P E r_k),      g = B / (rho + B' P B)
    s_{k+1} = sum_{j<N} (A_cl')^j m r_{k+1+j}  +  (A_cl')^N (I - A_cl')^-1 m r_{k+N},
    m = C' q - A_cl' P E

where the preview covers ``N`` steps and, beyond it, the reference is taken as constant at its last
previewed value. The reference at each step comes from the observation's preview points by linear
interpolation; the whole feedforward is one precomputed weight vector applied to
``[z_ref(t), preview...]``, so a step costs two dot products.

With ``integral > 0`` the state is augmented by ``xi_{k+1} = xi_k + dt (z_k - r_k)`` weighted by
``integral * xi^2``: integral action against the offsets that friction and model errors leave
(the rig, the ``friction`` plant), at a small price on the ideal plant. ``xi`` is clipped to
``+-integral_limit`` (anti-windup).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.base import ClassicalAgent, register_agent
from agents.common import ServoAngleLimit, check_number, discrete_model, dlqr
from agents.lqr import score_lqr
from ballbeam_env.params import ConfigError

__all__ = ["PreviewLQRAgent", "PreviewLQRConfig", "integral_model", "preview_gains", "preview_weights"]


def preview_gains(
    Ad: NDArray,
    Bd: NDArray,
    K: NDArray,
    P: NDArray,
    q: float,
    rho: float,
    n_steps: int,
    E: NDArray | None = None,
) -> tuple[NDArray, float, float]:
    """Feedforward weights of the LQ preview tracker (module docstring).

    Returns ``f`` (shape ``(n_steps,)``, on ``r_{k+1} .. r_{k+N}``), the tail weight on
    ``r_{k+N}`` and the weight on ``r_k`` (nonzero only when ``E`` is given). The tracked output is
    the first state, ``C = e_1``.
    """
    n = Ad.shape[0]
    B = Bd.reshape(n)
    g = B / (rho + B @ P @ B)
    Acl_T = (Ad - np.outer(B, K.reshape(n))).T
    m = np.zeros(n)
    m[0] = q
    now = 0.0
    if E is not None:
        PE = P @ np.asarray(E, dtype=float).reshape(n)
        m = m - Acl_T @ PE
        now = -float(g @ PE)
    f = np.empty(n_steps)
    v = m.copy()  # (A_cl')^j m
    for j in range(n_steps):
        f[j] = g @ v
        v = Acl_T @ v
    s_inf = np.linalg.solve(np.eye(n) - Acl_T, m)
    tail = float(g @ np.linalg.matrix_power(Acl_T, n_steps) @ s_inf)
    return f, tail, now


def integral_model(Ad: NDArray, Bd: NDArray, dt: float) -> tuple[NDArray, NDArray, NDArray]:
    """The model augmented by ``xi+ = xi + dt (z - r)``: ``(A, B, E)`` of size 5."""
    A = np.zeros((5, 5))
    A[:4, :4] = Ad
    A[4, 0] = dt
    A[4, 4] = 1.0
    B = np.zeros((5, 1))
    B[:4] = Bd.reshape(4, 1)
    E = np.zeros(5)
    E[4] = -dt
    return A, B, E


@dataclass(frozen=True)
class PreviewLQRConfig:
    """LQ preview tracker; ``None`` weights take the score's (1800 and 5), ``None`` horizon the
    observation's whole preview; ``integral > 0`` adds integral action (module docstring)."""

    q_tracking: float | None = None  # weight on (z - z_ref)^2, 1/m^2
    r_energy: float | None = None  # weight on u^2, 1/V^2
    horizon: float | None = None  # preview used, s (at most the observation's preview_horizon)
    integral: float = 0.0  # weight on the squared integral of the position error, 1/(m s)^2
    integral_limit: float = 0.05  # anti-windup clip of that integral, m s
    theta_limit: float = math.radians(56.0)  # never drive the servo past +-this, rad

    def __post_init__(self) -> None:
        o = "preview_lqr"
        check_tracker_fields(o, self)
        check_number(o, "integral", self.integral, 0.0, 1e9)
        check_number(o, "integral_limit", self.integral_limit, 0.0, 10.0, lo_open=True)
        check_number(o, "theta_limit", self.theta_limit, 0.0, math.pi / 2, lo_open=True, hi_open=True)


def preview_weights(f: NDArray, tail: float, now: float, n: int, dt: float, offsets: NDArray) -> NDArray:
    """Weights on ``[z_ref(t), preview points...]`` of the feedforward ``f`` on r_{k+1..k+n}
    (linear interpolation between the points), its tail and its weight on r_k.

    The reference at steps 1..n is interpolated linearly in ``[z_ref(t), preview points]`` (whose
    time offsets are ``offsets``, s): ``r = W p``; the weights are ``f W``, plus ``tail`` on the
    last step's row and ``now`` on ``z_ref(t)``.
    """
    knots = np.concatenate(([0.0], offsets))
    W = np.zeros((n, knots.size))
    for j in range(n):
        t = (j + 1) * dt
        i = min(int(np.searchsorted(knots, t, side="right")) - 1, knots.size - 2)
        lam = min(max((t - knots[i]) / (knots[i + 1] - knots[i]), 0.0), 1.0)
        W[j, i] += 1.0 - lam
        W[j, i + 1] += lam
    w = f @ W if n else np.zeros(knots.size)
    if n:
        w = w + tail * W[-1]
    else:
        w[0] += tail
    w[0] += now
    return w


def check_tracker_fields(owner: str, config) -> None:
    """Range checks of the fields every LQ preview tracker's config has (weights and horizon)."""
    if config.q_tracking is not None:
        check_number(owner, "q_tracking", config.q_tracking, 0.0, 1e9, lo_open=True)
    if config.r_energy is not None:
        check_number(owner, "r_energy", config.r_energy, 0.0, 1e9, lo_open=True)
    if config.horizon is not None:
        check_number(owner, "horizon", config.horizon, 0.0, 100.0)


def tracker_weights_and_horizon(config, context, spec, name: str) -> tuple[float, float, float]:
    """The tracking weight, the energy weight and the preview horizon (s) of an LQ preview tracker.

    The weights are the score's own unless the preset sets ``q_tracking`` / ``r_energy``; the
    horizon is the observation's preview unless the preset sets a shorter ``horizon``. A longer one
    is a ``ConfigError`` naming ``NAME.horizon`` and the allowed range.
    """
    q = context.weights.tracking if config.q_tracking is None else config.q_tracking
    rho = context.weights.energy if config.r_energy is None else config.r_energy
    horizon = spec.preview_horizon if config.horizon is None else config.horizon
    if horizon > spec.preview_horizon + 1e-9:
        raise ConfigError(
            f"{name}.horizon = {horizon} s is out of range; allowed [0, {spec.preview_horizon}] "
            "(the observation's preview_horizon)"
        )
    return q, rho, horizon


@register_agent("preview_lqr")
class PreviewLQRAgent(ClassicalAgent):
    """Infinite-horizon LQ tracker with finite preview (module docstring) on the EKF estimate."""

    Config = PreviewLQRConfig

    def __init__(self, config=None, context=None):
        super().__init__(config, context)
        c, ctx, spec = self.config, self.context, self.obs_spec
        q, rho, horizon = tracker_weights_and_horizon(c, ctx, spec, "preview_lqr")
        n = int(round(horizon / ctx.dt)) if spec.preview_points else 0
        if c.integral > 0.0:
            A, B, E = integral_model(*discrete_model(ctx.plant, ctx.dt), ctx.dt)
            Q = np.diag([q, 0.0, 0.0, 0.0, c.integral])
            K, P = dlqr(A, B, Q, np.array([[rho]]))
            self.K = K.reshape(5)
            f, tail, now = preview_gains(A, B, self.K, P, q, rho, n, E)
        else:
            self.K, P, Ad, Bd = score_lqr(ctx.plant, ctx.dt, q, rho)
            f, tail, now = preview_gains(Ad, Bd, self.K, P, q, rho, n)
        # the feedforward's weights on [z_ref(t), z_ref(t + h/n_p), ..., z_ref(t + h)]
        self.ff_weights = preview_weights(f, tail, now, n, ctx.dt, spec.preview_offsets)
        s = spec.ref.start
        self._idx = np.concatenate(([s], np.arange(spec.preview.start, spec.preview.stop)))
        self._x = np.zeros(self.K.size)
        self._integral = self.K.size == 5
        self._angle_limit = ServoAngleLimit(ctx.plant, c.theta_limit)

    def reset_state(self) -> None:
        self._xi = 0.0

    def act(self, obs: NDArray) -> float:
        z, _, th, w = obs[0:4].tolist()
        if self._integral:
            x = self._x
            x[0:4] = obs[0:4]
            x[4] = xi = self._xi
            lim = self.config.integral_limit
            xi = xi + self.context.dt * (z - obs.item(self._idx[0]))
            self._xi = -lim if xi < -lim else (lim if xi > lim else xi)
            kx = self.K.dot(x)
        else:
            kx = self.K.dot(obs[0:4])
        u = float(self.ff_weights.dot(obs[self._idx]) - kx)
        return self._angle_limit.clip(u, th, w)
