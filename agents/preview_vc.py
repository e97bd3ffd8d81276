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

On a plant declared frictionless (``plant_model = "ideal"``) it does not offset the angle against
friction (``preview_hw`` does, and pays for it there). The step cost is that of the preview tracker plus a few multiplications.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from agents.base import register_agent
from agents.common import check_number
from agents.preview_hw import PreviewHWAgent, PreviewHWConfig

__all__ = ["PreviewVCAgent", "PreviewVCConfig", "lead_matrix"]


@dataclass(frozen=True)
class PreviewVCConfig(PreviewHWConfig):
    """:class:`~agents.preview_hw.PreviewHWConfig` with the velocity-bias filter (module docstring)."""

    bias_time: float = 3.0  # time constant T_b of the velocity-bias filter, s (0: no correction)
    lead: float = 0.15  # the feedforward acts on the reference this much ahead, s (0: none)
    deadzone_smooth: float = 0.1  # voltage scale of the inverted deadzone's tanh, V
    deadzone_band: float = 0.3  # below this the tracker's input is not sent (0 V), V

    owner: ClassVar[str] = "preview_vc"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_number(self.owner, "bias_time", self.bias_time, 0.0, 1e4)
        check_number(self.owner, "lead", self.lead, 0.0, 1.0)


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

    def reset_state(self) -> None:
        super().reset_state()
        self._bias = 0.0  # estimated bias of the EKF's ball velocity, m/s
        self._z_last: float | None = None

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
        return self._track(obs, z, dz, th, w)

    def _voltage(self, u: float) -> float:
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
