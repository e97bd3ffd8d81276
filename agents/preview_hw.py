"""LQ preview tracking for the hardware-like plant: input delay, friction and model error.

:class:`~agents.preview.PreviewLQRAgent` designed on a model that holds what the rig adds to
eq. (1), given only the nominal parameters (never the plant drawn for a run):

- **Input delay.** The voltage commanded at step k acts from step k + d (``delay_steps``, the
  rig's known latency, 1 step). The LQ design runs on the zero-order-hold model augmented by
  the d inputs already sent and not yet applied, ``s = [x, u_{k-d}, ..., u_{k-1}, xi]``; the
  latest of them is the observation's last voltage (after the safety filter), older ones the
  agent's memory. The preview feedforward of that model accounts for the delay exactly.
- **Rolling and static friction.** Eqs. (17)-(18) slow a rolling ball by ``mu_r n sign(dz)``,
  ``n ~ (5 g / 7)(r_g / L)``: to the ball this is a servo angle off by ``mu_r sign(dz)`` rad
  (``mu_s`` to start a ball at rest). The tracker regulates the *effective* angle
  ``theta - c tanh(v / v_s)`` (``c = friction_gain * mu_r``, mu_r the nominal one), with ``v``
  a blend of the reference's velocity and the EKF's estimate (``velocity_blend``). Because the
  other state feedback partly undoes the offset, the best ``c`` is above mu_r: 2.5 mu_r, with
  ``v_s = 0.05`` m/s and a blend of 0.25, chosen on ``sine_hw``, ``square_hw`` (seed 0) and
  checked on ``eval_random_hw``; the randomised ``robust_hw`` group was not used to choose.
- **Nominal plant options.** A beam-level offset (``PlantParams.theta_offset``: the ball feels
  ``theta + offset``) is added to the effective angle; a servo deadzone (``u_deadzone`` = w) is
  inverted, ``u + w tanh(u / deadzone_smooth)``, but only where the tracker asks for more than
  ``deadzone_band``: every volt costs energy, and crossing the deadzone for each small
  correction costs more than the correction is worth (on a plant with the fitted 0.45 V
  deadzone, a 30 s sine: 1.412 always inverted, 1.062 with a band of 0.25 V).
- **Parameter error.** The LQ design is robust to the +-20 % servo errors of ``robust_hw``
  without further help; integral action on the position error (weight ``integral``, clipped at
  ``integral_limit``) is available but off: on these plants it cost more than it gained
  (sine_hw 1.29x against 1.22x of the oracle with a weight of 30).

The step cost is two dot products, as for the plain preview tracker.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from agents.base import ClassicalAgent, register_agent
from agents.common import ServoAngleLimit, check_number, discrete_model, dlqr
from agents.preview import check_tracker_fields, preview_gains, preview_weights, tracker_weights_and_horizon
from ballbeam_env.dynamics import deadzone, ops_for
from ballbeam_env.params import ConfigError
from ballbeam_env.validation import check_int

__all__ = ["PreviewHWAgent", "PreviewHWConfig", "delay_integral_model"]


def delay_integral_model(
    Ad: NDArray, Bd: NDArray, dt: float, delay: int, integral: bool = True
) -> tuple[NDArray, NDArray, NDArray | None]:
    """The model ``x+ = Ad x + Bd u_{k-d}`` with the state ``s = [x, u_{k-d}, ..., u_{k-1}, xi]``
    (``xi+ = xi + dt (z - r)``, left out unless ``integral``): ``(A, B, E)`` of size
    ``4 + d (+ 1)``, ``s+ = A s + B u_k + E r_k`` (``E`` None without the integral)."""
    n = 4 + delay + int(integral)
    A = np.zeros((n, n))
    B = np.zeros((n, 1))
    A[:4, :4] = Ad
    b = Bd.reshape(4)
    if delay:
        A[:4, 4] = b  # the oldest input still in the line acts now
        for i in range(delay - 1):  # the line shifts by one
            A[4 + i, 5 + i] = 1.0
        B[4 + delay - 1, 0] = 1.0  # the new input enters at its end
    else:
        B[:4, 0] = b
    if not integral:
        return A, B, None
    A[n - 1, 0] = dt
    A[n - 1, n - 1] = 1.0
    E = np.zeros(n)
    E[n - 1] = -dt
    return A, B, E


@dataclass(frozen=True)
class PreviewHWConfig:
    """Preview tracker for the hardware-like plant (module docstring); ``None`` weights take the
    score's, ``None`` horizon the observation's whole preview."""

    q_tracking: float | None = None  # weight on (z - z_ref)^2, 1/m^2
    r_energy: float | None = None  # weight on u^2, 1/V^2
    horizon: float | None = None  # preview used, s
    delay_steps: int = 1  # input delay of the plant, control steps (the rig's: 1)
    integral: float = 0.0  # weight on the squared integral of the position error, 1/(m s)^2 (0: none)
    integral_limit: float = 0.05  # anti-windup clip of that integral, m s
    friction_gain: float = 2.5  # angle offset against friction, in units of the nominal mu_r
    v_smooth: float = 0.05  # velocity scale of the tanh replacing sign(v), m/s
    deadzone_smooth: float = 0.2  # voltage scale of the inverted deadzone's tanh, V
    deadzone_band: float = 0.25  # the deadzone is inverted only for |u| above this, V
    velocity_blend: float = 0.25  # v = blend * dz_ref + (1 - blend) * dz_hat
    theta_limit: float = math.radians(56.0)  # never drive the servo past +-this, rad

    owner: ClassVar[str] = "preview_hw"  # the name in error messages

    def __post_init__(self) -> None:
        o = self.owner
        check_tracker_fields(o, self)
        check_int(o, "delay_steps", self.delay_steps, 0, 20)
        check_number(o, "integral", self.integral, 0.0, 1e9)
        check_number(o, "integral_limit", self.integral_limit, 0.0, 10.0, lo_open=True)
        check_number(o, "friction_gain", self.friction_gain, 0.0, 10.0)
        check_number(o, "deadzone_smooth", self.deadzone_smooth, 0.0, 10.0, lo_open=True)
        check_number(o, "deadzone_band", self.deadzone_band, 0.0, 10.0)
        check_number(o, "v_smooth", self.v_smooth, 0.0, 10.0, lo_open=True)
        check_number(o, "velocity_blend", self.velocity_blend, 0.0, 1.0)
        check_number(o, "theta_limit", self.theta_limit, 0.0, math.pi / 2, lo_open=True, hi_open=True)


@register_agent("preview_hw")
class PreviewHWAgent(ClassicalAgent):
    """LQ preview tracker with delay, friction compensation and integral action (module docstring)."""

    Config = PreviewHWConfig

    def __init__(self, config=None, context=None):
        super().__init__(config, context)
        c, ctx, spec = self.config, self.context, self.obs_spec
        q, rho, horizon = tracker_weights_and_horizon(c, ctx, spec, c.owner)
        if spec.n_state != 4:
            raise ConfigError(f"{c.owner} needs a state estimate in the observation ('estimate' or 'state')")
        d = c.delay_steps
        self._integral = c.integral > 0.0
        A, B, E = delay_integral_model(*discrete_model(ctx.plant, ctx.dt), ctx.dt, d, self._integral)
        Q = np.zeros((A.shape[0],) * 2)
        Q[0, 0] = q
        if self._integral:
            Q[-1, -1] = c.integral
        K, P = dlqr(A, B, Q, np.array([[rho]]))
        self.K = K.reshape(-1)
        n = int(round(horizon / ctx.dt)) if spec.preview_points else 0
        f, tail, now = preview_gains(A, B, self.K, P, q, rho, n, E)
        self.ff_weights = preview_weights(f, tail, now, n, ctx.dt, spec.preview_offsets)
        s = spec.ref.start
        self._idx = np.concatenate(([s], np.arange(spec.preview.start, spec.preview.stop)))
        self._s = np.zeros(self.K.size)
        self._angle_limit = ServoAngleLimit(ctx.plant, c.theta_limit)
        self._friction = min(c.friction_gain * ctx.plant.mu_r, 0.7)  # rad
        self._offset = float(getattr(ctx.plant, "theta_offset", 0.0))  # the ball feels theta + this
        self._deadzone = float(getattr(ctx.plant, "u_deadzone", 0.0))  # V

    def reset_state(self) -> None:
        self._xi = 0.0
        self._past: deque[float] = deque([0.0] * self.config.delay_steps)

    def act(self, obs: NDArray) -> float:
        z, dz, th, w = obs[0:4].tolist()
        return self._track(obs, z, dz, th, w)

    def _track(self, obs: NDArray, z: float, dz: float, th: float, w: float) -> float:
        """The voltage for the state estimate ``(z, dz, th, w)`` and the observation's reference."""
        c, spec = self.config, self.obs_spec
        z_ref, dz_ref = obs.item(spec.ref.start), obs.item(spec.ref.start + 1)
        d = c.delay_steps
        if d:  # the input the filter let through, in the line now (as the motor sees it)
            u_last = obs.item(spec.u_prev)
            if self._deadzone:
                u_last = deadzone(u_last, self._deadzone, ops_for(u_last))
            self._past[-1] = u_last
        v = c.velocity_blend * dz_ref + (1.0 - c.velocity_blend) * dz
        s = self._s
        s[0], s[1], s[2], s[3] = z, dz, th + self._offset - self._friction * math.tanh(v / c.v_smooth), w
        for i, u_old in enumerate(self._past):
            s[4 + i] = u_old
        if self._integral:
            s[-1] = self._xi
        lim = c.integral_limit
        xi = self._xi + self.context.dt * (z - z_ref)
        self._xi = -lim if xi < -lim else (lim if xi > lim else xi)
        u = float(self.ff_weights.dot(obs[self._idx]) - self.K.dot(s))
        u = self._angle_limit.clip(u, th, w)
        if d:
            self._past.popleft()
            self._past.append(u)
        return self._voltage(u)

    def _voltage(self, u: float) -> float:
        """The voltage commanded for the tracker's input ``u`` (what should pass the deadzone)."""
        c = self.config
        if self._deadzone and abs(u) > c.deadzone_band:  # the voltage whose output through the deadzone is u
            u += self._deadzone * math.tanh(u / c.deadzone_smooth)
        return u
