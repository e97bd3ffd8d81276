"""Velocity-corrected LQ preview tracking for the hardware-like plant.

:class:`~agents.preview_hw.PreviewHWAgent` (input delay, friction offset, nominal beam offset and
deadzone) with two changes, found by comparing its runs with the oracle's on the fitted ``_hw``
plants (``docs/agents.md``, "Hardware-like plants"); nominal parameters only, as on a rig:

- **The EKF's velocity bias is removed.** The report's EKF predicts with eq. (2): no beam offset,
  no friction. On the fitted plant its ball velocity ``dz_hat`` is then biased (+1.6 cm/s on
  ``sine_hw``), and the tracker's gain on it turned the bias into a steady position error of
  -1.2 cm, most of its tracking cost. The position estimate is not biased, so its difference
  quotient is an unbiased (noisy) velocity; the bias is their difference, low-passed::

      b_k = b_{k-1} + (dt / T_b) ((dz_hat_k - b_{k-1}) - (z_hat_k - z_hat_{k-1}) / dt)

  and the tracker uses ``dz_hat - b`` (``bias_time`` = T_b). Unlike integral action on the
  position error it acts on the cause: it does not wind up on a tracking error the preview
  would remove anyway.
- **The reference is led.** Even unbiased, the ball lags the reference by about 0.2 s on these
  plants (the deadzone band below, friction and the servo's mismatch delay each correction); the
  feedforward acts on the reference ``lead`` seconds ahead (0.15 s), by linear interpolation of
  the preview points, folded into the feedforward weights (no cost per step).
- **No voltage inside the deadzone band.** Where the tracker asks for less than
  ``deadzone_band`` (through the nominal deadzone) :class:`~agents.preview_hw.PreviewHWAgent`
  still sends that voltage: it moves nothing (it is inside the deadzone) but costs energy. Here it
  sends 0 V; above the band it inverts the deadzone as before (band 0.3 V, smoothing 0.1 V).
- **A ball held short of the filter's wall is parked.** Where the reference is one level at or
  beyond ``park_limit`` (the safety filter's wall, 0.18 m: the safety test's 0.19 m) the tracker
  cannot reach it, and near it its proportional action is below static friction: the ball stops
  short of the wall (about 1 cm; 6-8 mm since the filter credits rolling friction) while the
  tracker keeps firing small pulses. There, once the ball
  has been at rest (``rest_speed``, ``rest_time``) within ``park_reach`` of the target (the wall
  less ``park_gap``), the agent *creeps*: a servo angle loop (``servo_gain``, ``servo_damping``,
  through the nominal deadzone) leans the beam to ``max(mu_s, mu_r) + park_margin`` (nominal
  friction; effective angle, the nominal offset added) towards the target, so that the ball
  breaks away and rolls on at a crawl; within ``park_band`` of the target, or when a creep has
  brought it no nearer in ``park_check`` seconds of leaning (the filter holds it there), the
  agent *holds*: that position becomes the target, the loop levels the beam and, settled, sends
  0 V (static friction holds the ball, as in the oracle's run). A ball moving off (5
  ``rest_speed``) or a reference that changes hands back to the tracker. References inside the
  wall are tracked as before: parking them cost more than it gained (``docs/agents.md``). The
  three modes (track, creep, hold) are the state machine :class:`Parking`, which the agent steps
  after its tracker (``mode_steps`` counts the steps in each).

On a plant declared frictionless (``plant_model = "ideal"``) it does not offset the angle against
friction (``preview_hw`` does, and pays for it there). The step cost is that of the preview tracker plus a few multiplications.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
from numpy.typing import NDArray

from agents.base import register_agent
from agents.common import check_number
from agents.preview_hw import PreviewHWAgent, PreviewHWConfig
from ballbeam_env.config import ObservationSpec

__all__ = ["ParkMode", "Parking", "PreviewVCAgent", "PreviewVCConfig", "lead_matrix"]

ParkMode = Literal["track", "creep", "hold"]  # the modes of Parking


@dataclass(frozen=True)
class PreviewVCConfig(PreviewHWConfig):
    """:class:`~agents.preview_hw.PreviewHWConfig` with the velocity-bias filter (module docstring)."""

    bias_time: float = 3.0  # time constant T_b of the velocity-bias filter, s (0: no correction)
    lead: float = 0.15  # the feedforward acts on the reference this much ahead, s (0: none)
    deadzone_smooth: float = 0.1  # voltage scale of the inverted deadzone's tanh, V
    deadzone_band: float = 0.3  # below this the tracker's input is not sent (0 V), V
    park: bool = True  # park a ball at rest near a constant reference (module docstring; friction plants)
    park_limit: float = 0.18  # the park target is the reference clipped to +-this, m (the filter's wall)
    park_gap: float = 0.002  # ... less this, m
    park_band: float = 0.003  # parked (0 V) within this of the target; creep beyond it, m
    park_margin: float = 0.02  # creep at the nominal mu_s plus this (effective beam angle), rad
    rest_speed: float = 0.02  # the ball is at rest below this (bias-corrected estimate), m/s
    park_check: float = 2.0  # a creep no nearer its target after this long leaning parks where it is, s
    rest_time: float = 0.2  # ... for this long, s
    park_reach: float = 0.03  # the tracker hands over to the creep only this near the target, m
    servo_gain: float = 20.0  # the park modes' servo angle loop, V/rad
    servo_damping: float = 0.15  # ... and its gain on the servo rate, V s/rad

    owner: ClassVar[str] = "preview_vc"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number(self.owner, "bias_time", self.bias_time, 0.0, 1e4)
        check_number(self.owner, "lead", self.lead, 0.0, 1.0)
        o = self.owner
        check_number(o, "park_limit", self.park_limit, 0.0, 0.25, lo_open=True)
        check_number(o, "park_gap", self.park_gap, 0.0, 0.05)
        check_number(o, "park_band", self.park_band, 0.0, 0.05, lo_open=True)
        check_number(o, "park_margin", self.park_margin, 0.0, 0.5)
        check_number(o, "rest_speed", self.rest_speed, 0.0, 1.0, lo_open=True)
        check_number(o, "park_check", self.park_check, 0.0, 60.0, lo_open=True)
        check_number(o, "rest_time", self.rest_time, 0.0, 10.0)
        check_number(o, "park_reach", self.park_reach, 0.0, 0.5)
        check_number(o, "servo_gain", self.servo_gain, 0.0, 1e3, lo_open=True)
        check_number(o, "servo_damping", self.servo_damping, 0.0, 1e2)


class Parking:
    """The parking of a ball the filter's wall holds short of a level reference (module docstring).

    A state machine of three modes: ``"track"`` (the tracker's voltage), ``"creep"`` (the servo
    loop leans the beam towards :attr:`goal` past static friction) and ``"hold"`` (the loop levels
    the beam at :attr:`goal`). :meth:`step` takes one observation and returns this step's mode;
    the agent then drives its servo loop to :meth:`angle` and reports the creep's voltage with
    :meth:`sent`.

    Parameters
    ----------
    config : PreviewVCConfig
        The ``park_*``, ``rest_*`` and ``park_check`` settings.
    obs : ObservationSpec
        Where the reference, its preview and the previous input are in the observation.
    dt : float
        The control period, s.
    lean : float
        The creep's effective beam angle (the nominal ``max(mu_s, mu_r) + park_margin``), rad.
    offset : float
        The nominal beam offset (the ball feels ``theta + offset``), rad.

    Attributes
    ----------
    mode : ParkMode
        The mode of the last step.
    goal : float
        The park target of the current creep or hold, m.
    mode_steps : dict of ParkMode to int
        The steps spent in each mode since :meth:`reset`.
    """

    def __init__(self, config: PreviewVCConfig, obs: ObservationSpec, dt: float, lean: float, offset: float):
        self.config, self.obs, self.dt, self.lean, self.offset = config, obs, dt, lean, offset
        self._avg_gain = dt / max(config.rest_time, dt)  # the low-pass of the position over rest_time
        self.reset()

    def reset(self) -> None:
        """Start an episode: tracking, nothing at rest, no cap."""
        self.mode: ParkMode = "track"
        self.goal = 0.0
        self.mode_steps: dict[ParkMode, int] = {"track": 0, "creep": 0, "hold": 0}
        self._rest = 0  # steps the ball has been at rest
        self._sent: float | None = None  # the creep's last voltage (the filter may change it)
        self._z_avg: float | None = None  # the position estimate low-passed over rest_time, m
        self._creep_steps = 0  # steps of the current creep since its last check
        self._creep_from = 0.0  # the low-passed position at that check, m
        self._cap: tuple[float, float] | None = None  # (reference, position) where the filter stopped a creep

    def step(self, obs: NDArray, z: float, dz: float, th: float) -> ParkMode:
        """The mode for this step: park only while the reference and its whole preview are one level.

        Parameters
        ----------
        obs : ndarray
            The observation (its reference, preview and previous input are read).
        z, dz, th : float
            The ball position (m), its bias-corrected velocity (m/s) and the beam angle (rad).

        Returns
        -------
        ParkMode
            ``"track"``, ``"creep"`` or ``"hold"`` (also :attr:`mode`; counted in :attr:`mode_steps`).
        """
        c, spec = self.config, self.obs
        z_ref = obs.item(spec.ref.start)
        preview = obs[spec.preview]
        z_avg = z if self._z_avg is None else self._z_avg + self._avg_gain * (z - self._z_avg)
        self._z_avg = z_avg
        flat = abs(obs.item(spec.ref.start + 1)) < 1e-9 and (preview.size == 0 or np.ptp(preview) < 1e-9)
        beyond = abs(z_ref) >= c.park_limit  # the filter's wall stops the tracker short of it anyway
        if not (flat and beyond) or (preview.size and abs(preview[0] - z_ref) > 1e-9):
            self.mode, self._cap = "track", None
            self.mode_steps["track"] += 1
            return self.mode
        goal = math.copysign(c.park_limit - c.park_gap, z_ref)
        if self._cap is not None and self._cap[0] == z_ref:  # where a creep towards this level stopped
            goal = self._cap[1]
        e = goal - z_avg  # low-passed: the estimate's noise is as wide as the band
        self._rest = self._rest + 1 if abs(dz) < c.rest_speed else 0
        at_rest = self._rest * self.dt >= c.rest_time
        moving = abs(dz) > 5.0 * c.rest_speed
        if self.mode == "creep":
            mode = self._creep(e, z_avg, z_ref, th, obs.item(spec.u_prev), moving)
        elif self.mode == "hold":
            mode = self._hold(e, at_rest, moving)
        else:
            mode = self._track(e, at_rest)
        if mode == "creep" and self.mode != "creep":
            self._creep_steps, self._creep_from = 0, z_avg
        self.mode, self.goal, self._sent = mode, goal, None
        self.mode_steps[mode] += 1
        return mode

    def _track(self, e: float, at_rest: bool) -> ParkMode:
        """From tracking: a ball at rest within ``park_reach`` of the goal is held or crept to it."""
        c = self.config
        if at_rest and abs(e) <= c.park_reach:
            return "hold" if abs(e) <= c.park_band else "creep"
        return "track"

    def _creep(
        self, e: float, z_avg: float, z_ref: float, th: float, u_prev: float, moving: bool
    ) -> ParkMode:
        """From a creep: ``park_check`` s leaning (or cut by the filter) no nearer the goal holds there."""
        c = self.config
        mode: ParkMode = "creep"
        leaning = abs(th + self.offset - math.copysign(self.lean, self.goal - self._creep_from)) < 0.005
        cut = self._sent is not None and abs(u_prev - self._sent) > 1e-3
        self._creep_steps += leaning or cut
        if self._creep_steps * self.dt >= c.park_check:
            if (z_avg - self._creep_from) * math.copysign(1.0, e) < 0.001:
                self._cap = (z_ref, z_avg)
                mode = "hold"
            self._creep_steps, self._creep_from = 0, z_avg
        if moving or e * math.copysign(1.0, self.goal - self._creep_from) < 0.0:  # off, or past the goal
            return "track"
        if abs(e) <= c.park_band:
            return "hold"
        return mode

    def _hold(self, e: float, at_rest: bool, moving: bool) -> ParkMode:
        """From a hold: a ball moving off is tracked, one at rest beyond twice the band crept again."""
        if moving:
            return "track"
        if at_rest and abs(e) > 2.0 * self.config.park_band:
            return "creep"
        return "hold"

    def angle(self, z: float) -> float:
        """The beam angle the servo loop aims at in this step's (park) mode, rad.

        Parameters
        ----------
        z : float
            The ball position estimate, m.

        Returns
        -------
        float
            Level for a hold, :attr:`lean` towards :attr:`goal` for a creep (the nominal offset removed).
        """
        lean = math.copysign(self.lean, self.goal - z) if self.mode == "creep" else 0.0
        return -self.offset + lean

    def sent(self, u: float | None) -> None:
        """Record this step's creep voltage, V (``None``: not a creep).

        The next :meth:`step` compares it with the input the filter let through (a creep the filter
        cuts counts towards ``park_check``).
        """
        self._sent = u


@register_agent("preview_vc")
class PreviewVCAgent(PreviewHWAgent):
    """The hardware preview tracker on a bias-corrected velocity, silent in the deadzone band."""

    Config = PreviewVCConfig

    def __init__(self, config=None, context=None):
        super().__init__(config, context)
        if self.context.plant_model != "friction":  # no friction to compensate on the ideal plant
            self._friction = 0.0
        if self.config.lead > 0.0:
            self.ff_weights = self.ff_weights @ lead_matrix(self.obs_spec.preview_offsets, self.config.lead)
        mu_s = float(getattr(self.context.plant, "mu_s", 0.0))
        self._parks = self.config.park and self.context.plant_model == "friction" and mu_s > 0.0
        mu_r = float(getattr(self.context.plant, "mu_r", 0.0))
        lean = max(mu_s, mu_r) + self.config.park_margin  # the creep's effective beam angle, rad
        self.parking = Parking(self.config, self.obs_spec, self.context.dt, lean, self._offset)

    @property
    def mode_steps(self) -> dict[ParkMode, int]:
        """The steps spent in each parking mode (``"track"``, ``"creep"``, ``"hold"``) this episode."""
        return self.parking.mode_steps

    def reset_state(self) -> None:
        super().reset_state()
        self._bias = 0.0  # estimated bias of the EKF's ball velocity, m/s
        self._z_last: float | None = None
        self._creeping = False  # this step's voltage stage is the creep's
        if hasattr(self, "parking"):  # (not yet built when the base class's __init__ resets)
            self.parking.reset()

    def act(self, obs: NDArray) -> float:
        z, dz, th, w = obs[0:4].tolist()
        t_b = self.config.bias_time
        if t_b > 0.0:
            dt = self.context.dt
            if self._z_last is not None:
                slope = (z - self._z_last) / dt
                self._bias += (dt / t_b) * ((dz - self._bias) - slope)
            self._z_last = z
            dz -= self._bias
        self._creeping = False  # the voltage stage of this step: the tracker's (or the hold's)
        u_track = self._track(obs, z, dz, th, w)  # always run: it keeps the delay line and integral
        if not self._parks:
            return u_track
        mode = self.parking.step(obs, z, dz, th)
        if mode == "track":
            return u_track
        u = self.config.servo_gain * (self.parking.angle(z) - th) - self.config.servo_damping * w
        if self.config.delay_steps:
            self._past[-1] = u
        self._creeping = mode == "creep"
        u = self._voltage(u)
        self.parking.sent(u if self._creeping else None)
        return u

    def _voltage(self, u: float) -> float:
        if self._creeping:  # the creep's servo loop: past the deadzone, but nothing within 2 mrad
            return 0.0 if abs(u) < self.config.servo_gain * 0.002 else u + math.copysign(self._deadzone, u)
        if self._deadzone and abs(u) <= self.config.deadzone_band:
            return 0.0
        return super()._voltage(u)


def lead_matrix(offsets: NDArray, lead: float) -> NDArray:
    """``S`` with ``S @ [r(t), r(t + offsets)...] ~ [r(t + lead), r(t + lead + offsets)...]``: linear
    interpolation between the preview points, the last one held beyond the preview."""
    knots = np.concatenate(([0.0], np.asarray(offsets, dtype=float)))
    n = knots.size
    S = np.zeros((n, n))
    for i, t in enumerate(knots + lead):
        if n == 1 or t >= knots[-1]:
            S[i, -1] = 1.0
            continue
        j = int(np.searchsorted(knots, t, side="right")) - 1
        lam = (t - knots[j]) / (knots[j + 1] - knots[j])
        S[i, j] = 1.0 - lam
        S[i, j + 1] = lam
    return S
