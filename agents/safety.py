"""A control-barrier-function safety filter that wraps any agent with SB3's ``predict``.

The filter keeps the ball inside ``|z| <= z_max`` (default 0.18 m, 1 cm inside the score's 0.19 m)
and the servo inside ``|theta| <= theta_max`` (default 56 deg, its range on the rig), changing the
nominal voltage only when it has to, and then as little as possible (the closest voltage that
satisfies every barrier condition: a one-dimensional quadratic programme, solved exactly).

Why the report's filter fails
-----------------------------
The report's CBF acts as if the voltage set the ball's acceleration. Under eq. (1) it sets the
servo's angular acceleration: it first appears in the fourth derivative of ``z``. A barrier on
``z`` needs the whole chain ``z -> dz -> z'' -> z''' -> u``.

The barrier chain
-----------------
Write eq. (1) as a chain of four integrators plus one term (the worse approximation of Hauser et
al., :func:`agents.feedback_linearization.output_derivatives`)::

    z'' = zeta3 - d,    zeta3 = a sin(theta),   zeta4 = d zeta3/dt = a cos(theta) dtheta,
    d zeta4/dt = lf(x) + lg(x) u,               lg = a K cos(theta) / tau  (> 0 for |theta| < 90 deg)

with ``a = 5 g r_g / (7 L)`` and ``d = (5/7)(L/2 - z)(r_g/L)^2 dtheta^2 cos^2(theta)`` the
centripetal term. For each wall ``s = +1, -1`` and ``h = z_max - s z`` the filter builds the
exponential-CBF cascade (Nguyen and Sreenath 2016; Xiao and Belta 2019) with rates
``lambda_1..4 > 0``::

    psi_1 = h' + l1 h
    psi_2 = -s zeta3 + (l1 + l2) h' + l1 l2 h - [s=-1] D
    psi_3 = -s zeta4 - (l1 + l2) s zeta3 + l1 l2 h' - [s=-1] (l1 + l2) D + l3 psi_2

and enforces ``d psi_3/dt + l4 psi_3 >= 0`` with ``d`` at its worst (0 for ``s = +1``, ``D`` for
``s = -1``), affine in ``u`` with the coefficient ``-s lg``, which never vanishes. Defaults:
``l = (3, 3, 10, 40)`` 1/s (slow outer rates bound the approach to the wall; fast inner ones leave
the servo free away from it), ``W = 10`` rad/s, angle rates ``(20, 20)`` 1/s. The neglected term ``d`` enters every level with the sign ``+s``: it is
``>= 0``, so it can only help against the upper wall (``s = +1``); against the lower wall it is
bounded by ``D = (5/7)(L/2 + z_max)(r_g/L)^2 W^2``, because a second barrier keeps the servo
rate ``|dtheta| <= W`` (exact, relative degree 1). A third keeps ``|theta| <= theta_max``
(exact, relative degree 2: ``h_th'' + (m1 + m2) h_th' + m1 m2 h_th >= 0``).

Guarantee and its assumptions
-----------------------------
If (i) the plant is eq. (1) (the frictionless model; the friction of eqs. 17-18 adds a term of
either sign relative to a wall, which the bound ``D`` does not cover), (ii) the filter's state
``x`` is the true state, (iii) the input acts continuously (the filter runs every dt = 10 ms
with a zero-order hold; z_max = 0.18 m leaves 1 cm of the score's 0.19 m for sampling and
estimation), (iv) the filtered voltage meets every constraint within ``|u| <= u_max`` at all
times, and (v) ``psi_1, psi_2, psi_3 >= 0``, ``|dtheta| <= W`` and the angle cascade are
non-negative at the start, then ``|z| <= z_max``, ``|dtheta| <= W`` and ``|theta| <= theta_max``
for all time (forward invariance of the cascaded safe set). Started outside it, the negative part
of each ``psi`` decays exponentially (rate ``l4``, then ``l3``, ...) while the constraints are feasible,
so the state returns to the safe set instead of the filter failing. When the constraints cannot
all be met within ``|u| <= u_max`` the filter keeps them in the priority order position walls,
servo rate, servo angle, and records an infeasible step in :attr:`SafetyFilter.stats`.

Assumption (ii) is where the EKF enters: the filter sees the estimate. If the estimate is not
finite the filter propagates its last finite estimate with the model (``dynamics.step``) and
filters 0 V against it, with a warning.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.base import Agent, AgentContext
from agents.common import check_number, check_vector, servo_angle_rows
from ballbeam_env import dynamics
from ballbeam_env.params import ConfigError

__all__ = [
    "SafetyConfig",
    "SafetyFilter",
    "centripetal_bound",
    "position_cascade",
    "worse_chain",
]


@dataclass(frozen=True)
class SafetyConfig:
    """Settings of the CBF filter (units in the comments)."""

    z_max: float = 0.18  # position wall, m
    theta_max: float = math.radians(56.0)  # servo angle wall, rad
    rate_max: float = 10.0  # servo rate bound W, rad/s (bounds the centripetal term)
    rates: tuple[float, float, float, float] = (3.0, 3.0, 10.0, 40.0)  # l1..l4 of the position cascade, 1/s
    theta_rates: tuple[float, float] = (20.0, 20.0)  # m1, m2 of the angle cascade, 1/s
    rate_gain: float = 40.0  # k of the servo-rate barrier, 1/s

    def __post_init__(self) -> None:
        o = "safety"
        check_number(o, "z_max", self.z_max, 0.0, 0.25, lo_open=True)
        check_number(o, "theta_max", self.theta_max, 0.0, math.pi / 2, lo_open=True, hi_open=True)
        check_number(o, "rate_max", self.rate_max, 0.0, 1e3, lo_open=True)
        object.__setattr__(self, "rates", check_vector(o, "rates", self.rates, 4, 0.0, 1e3, lo_open=True))
        object.__setattr__(
            self, "theta_rates", check_vector(o, "theta_rates", self.theta_rates, 2, 0.0, 1e4, lo_open=True)
        )
        check_number(o, "rate_gain", self.rate_gain, 0.0, 1e4, lo_open=True)

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> SafetyConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigError(f"unknown safety option(s) {unknown}; allowed: {sorted(known)}")
        try:
            return cls(**dict(options))
        except TypeError as exc:
            raise ConfigError(f"safety: {exc}") from None


def worse_chain(theta: float, dtheta: float, p) -> tuple[float, float, float, float]:
    """``zeta3, zeta4, lf, lg`` of the worse approximation for one state, in plain floats.

    The same expressions as :func:`agents.feedback_linearization.output_derivatives` with
    ``better=False`` (a test checks that they agree), written with ``math`` for speed.
    """
    a = p.gain
    s, c = math.sin(theta), math.cos(theta)
    return a * s, a * c * dtheta, -a * s * dtheta * dtheta - a * c * dtheta / p.tau, a * c * p.K / p.tau


def centripetal_bound(p, cfg: SafetyConfig) -> float:
    """``D``: the largest centripetal deceleration for ``|z| <= z_max``, ``|dtheta| <= W``, m/s^2."""
    return -float(dynamics.ball_acceleration(-cfg.z_max, 0.0, cfg.rate_max, p))


def _position_rows(x: NDArray, p, cfg: SafetyConfig, D: float) -> list[tuple[float, ...]]:
    """Per wall ``s = +1, -1``: ``(h, psi1, psi2, psi3, A_u, B)``, the constraint being
    ``A_u u + B >= 0`` (module docstring)."""
    l1, l2, l3, l4 = cfg.rates
    c1, c0 = l1 + l2, l1 * l2
    zeta3, zeta4, lf, lg = worse_chain(float(x[2]), float(x[3]), p)
    z, dz = float(x[0]), float(x[1])
    out = []
    for s, marg in ((1.0, 0.0), (-1.0, D)):
        h = cfg.z_max - s * z
        h1 = -s * dz
        psi1 = h1 + l1 * h
        psi2 = -s * zeta3 + c1 * h1 + c0 * h - marg
        psi3 = -s * zeta4 - c1 * s * zeta3 + c0 * h1 - c1 * marg + l3 * psi2
        h2w = -s * zeta3 - marg  # worst-case h''
        dpsi2w = -s * zeta4 + c1 * h2w + c0 * h1
        B = -s * lf - c1 * s * zeta4 + c0 * h2w + l3 * dpsi2w + l4 * psi3
        out.append((h, psi1, psi2, psi3, -s * lg, B))
    return out


def position_cascade(x: NDArray, p, cfg: SafetyConfig) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """The cascade of both walls at ``x`` (shape (4,)): ``h, psi1, psi2, psi3`` (each shape (2,),
    for ``s = +1, -1``) and the constraint rows ``(A_u, B)`` stacked as shape (2, 2), meaning
    ``A_u u + B >= 0``."""
    rows = np.array(_position_rows(np.asarray(x, dtype=float), p, cfg, centripetal_bound(p, cfg)))
    return rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3], rows[:, 4:6]


class SafetyFilter(Agent):
    """Wrap ``agent`` (anything with SB3's ``predict``) with the CBF filter of this module.

    Parameters
    ----------
    agent : object with ``predict(obs, state, episode_start, deterministic)``
        The nominal policy: a classical agent, a stable-baselines3 model, a learned agent.
    context : AgentContext, optional
        Plant parameters, observation layout, dt and u_max (default: the env's defaults).
    **options
        Fields of :class:`SafetyConfig`; unknown names and out-of-range values raise ``ConfigError``.

    Attributes
    ----------
    stats : dict
        ``steps``, ``interventions`` (steps where the output differs from the nominal),
        ``infeasible`` (steps where not every constraint could be met) and ``max_correction`` (V)
        since the last :meth:`reset`.
    """

    def __init__(self, agent: Any, context: AgentContext | None = None, **options: Any):
        if not callable(getattr(agent, "predict", None)):
            raise TypeError(f"SafetyFilter wraps an object with a predict method, got {type(agent).__name__}")
        self.agent = agent
        self.context = ctx = context if context is not None else AgentContext()
        self.config = SafetyConfig.from_options(options)
        if ctx.obs.kind == "measurement":
            raise ConfigError(
                "the safety filter needs a state estimate; observation = 'measurement' has no "
                "velocities (use 'estimate' or 'state')"
            )
        self.name = getattr(agent, "name", type(agent).__name__)
        self._plant = ctx.plant
        self._D = centripetal_bound(ctx.plant, self.config)
        self._rows: list[dict[str, Any]] = []
        self.reset_stats()

    # ------------------------------------------------------------------ protocol
    def reset(self) -> None:
        if callable(getattr(self.agent, "reset", None)):
            self.agent.reset()
        self._rows = []
        self.reset_stats()

    def reset_stats(self) -> None:
        self.stats: dict[str, float] = {
            "steps": 0,
            "interventions": 0,
            "infeasible": 0,
            "max_correction": 0.0,
        }

    def predict(
        self,
        observation: NDArray,
        state: Any = None,
        episode_start: NDArray | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray, Any]:
        obs = np.asarray(observation, dtype=float)
        d = self.context.obs.size
        if obs.shape == (d,):
            batch = obs[None]
        elif obs.ndim == 2 and obs.shape[1] == d:
            batch = obs
        else:
            raise ValueError(
                f"{self.name} (safety filter): observation must have shape ({d},) or (n_envs, {d}), "
                f"got shape {obs.shape}"
            )
        n = batch.shape[0]
        if len(self._rows) != n:
            self._rows = [{} for _ in range(n)]
        if episode_start is not None:
            starts = np.asarray(episode_start, bool).reshape(-1)
            for i in range(n):
                if starts[i if starts.size == n else 0]:
                    self._rows[i] = {}
        action, state = self.agent.predict(observation, state, episode_start, deterministic)
        act = np.asarray(action, dtype=float).reshape(n, -1)
        out = np.empty((n, 1), dtype=np.float32)
        for i in range(n):
            out[i, 0] = self._filter_row(batch[i], float(act[i, 0]), self._rows[i])
        return (out[0] if obs.ndim == 1 else out), state

    # ------------------------------------------------------------------ the filter
    def safe_input(self, x: NDArray, u_nom: float) -> tuple[float, bool]:
        """The voltage closest to ``u_nom`` meeting every barrier condition at state ``x``, and
        whether all of them could be met within ``|u| <= u_max``."""
        cfg, p, u_max = self.config, self._plant, self.context.u_max
        groups: list[list[tuple[float, float]]] = [[(r[4], r[5]) for r in _position_rows(x, p, cfg, self._D)]]
        w, th = float(x[3]), float(x[2])
        k_tau = p.K / p.tau
        # Servo rate |dtheta| <= W: d/dt (W - s w) + k (W - s w) >= 0, w' = (K u - w) / tau.
        rate = [(-s * k_tau, s * w / p.tau + cfg.rate_gain * (cfg.rate_max - s * w)) for s in (1.0, -1.0)]
        groups += [rate, servo_angle_rows(th, w, p, cfg.theta_max, cfg.theta_rates)]
        lo, hi = -u_max, u_max
        feasible = True
        for group in groups:
            glo, ghi = lo, hi
            for a_u, b in group:
                if a_u > 0.0:
                    glo = max(glo, -b / a_u)
                elif a_u < 0.0:
                    ghi = min(ghi, -b / a_u)
                elif b < 0.0:
                    feasible = False
            if glo <= ghi:
                lo, hi = glo, ghi
                continue
            feasible = False
            # Meet this group as nearly as the interval allows; later groups are dropped.
            if glo > hi:
                lo = hi
            elif ghi < lo:
                hi = lo
            else:  # the group conflicts within itself: split the difference
                lo = hi = min(max(0.5 * (glo + ghi), lo), hi)
            break
        return min(max(u_nom, lo), hi), feasible

    def _filter_row(self, obs: NDArray, u_nom: float, row: dict[str, Any]) -> float:
        st = self.stats
        st["steps"] += 1
        x = obs[0:4]
        if not (math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2]) and math.isfinite(x[3])):
            last = row.get("x")
            warnings.warn(
                f"{self.name} (safety filter): non-finite state estimate; filtering 0 V against "
                + (
                    "the model's prediction from the last finite estimate" if last is not None else "no state"
                ),
                RuntimeWarning,
                stacklevel=3,
            )
            if last is None:
                return 0.0
            x = dynamics.step(last, row.get("u", 0.0), self.context.dt, self._plant)
            u_nom = 0.0
        if not math.isfinite(u_nom):
            warnings.warn(
                f"{self.name} (safety filter): the nominal action is not finite; filtering 0 V",
                RuntimeWarning,
                stacklevel=3,
            )
            u_nom = 0.0
        u_nom = min(max(u_nom, -self.context.u_max), self.context.u_max)
        u, feasible = self.safe_input(x, u_nom)
        if abs(u - u_nom) > 1e-6:  # (not float32 rounding at a bound the agent already met)
            st["interventions"] += 1
            st["max_correction"] = max(st["max_correction"], abs(u - u_nom))
        if not feasible:
            st["infeasible"] += 1
        row["x"] = x.copy()
        row["u"] = u
        return u
