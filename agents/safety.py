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
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from agents.base import Agent, AgentContext, _first_flag
from agents.common import angle_barrier_terms, check_number, check_vector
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


class _Constants(NamedTuple):
    """Everything the barrier conditions need besides the state, computed once per filter."""

    z_max: float
    l1: float
    c1: float  # l1 + l2
    c0: float  # l1 l2
    l3: float
    l4: float
    D: float  # centripetal_bound
    c1D: float  # c1 D
    a: float  # 5 g r_g / (7 L)
    K: float
    tau: float
    k_tau: float  # K / tau
    rate_max: float
    rate_gain: float
    theta_max: float
    m_sum: float  # m1 + m2
    m_prod: float  # m1 m2
    u_max: float

    @classmethod
    def build(cls, p, cfg: SafetyConfig, u_max: float) -> _Constants:
        l1, l2, l3, l4 = cfg.rates
        m1, m2 = cfg.theta_rates
        c1 = l1 + l2
        D = centripetal_bound(p, cfg)
        k_tau = p.K / p.tau
        return cls(
            cfg.z_max, l1, c1, l1 * l2, l3, l4, D, c1 * D, p.gain, p.K, p.tau, k_tau,
            cfg.rate_max, cfg.rate_gain, cfg.theta_max, m1 + m2, m1 * m2, float(u_max),
        )  # fmt: skip


def _barrier_terms(k: _Constants, z, dz, th, w, ops):
    """Every barrier quantity at the state ``(z, dz, th, w)``, elementwise: floats for one state
    (``ops`` = the ``math`` namespace of :func:`ballbeam_env.dynamics.ops_for`) or arrays.

    Returns ``(h, psi1, psi2, psi3, A_u, B)`` of the upper wall (``s = +1``), the same of the lower
    wall (``s = -1``, with the margin ``D``), then ``(A_u, B)`` of the servo-rate rows and of the
    servo-angle rows (``s = +1`` then ``-1``): 20 values, each constraint being ``A_u u + B >= 0``
    (module docstring). The walls' expressions are the cascade with ``s`` written out.
    """
    (z_max, l1, c1, c0, l3, l4, D, c1D, a, K, tau, k_tau, rate_max, rate_gain, theta_max, m_sum, m_prod, _) = k  # fmt: skip
    # The worse approximation's chain (worse_chain): z'' = zeta3 - d, d zeta4/dt = lf + lg u.
    ac = a * ops.cos(th)
    zeta3 = a * ops.sin(th)
    zeta4 = ac * w
    lf = -zeta3 * w * w - zeta4 / tau
    lg = ac * K / tau
    # Upper wall, h = z_max - z, d at its worst (0).
    h_u = z_max - z
    h1_u = -dz
    psi2_u = -zeta3 + c1 * h1_u + c0 * h_u
    psi3_u = -zeta4 - c1 * zeta3 + c0 * h1_u + l3 * psi2_u
    h2_u = -zeta3  # worst-case h''
    dpsi2_u = -zeta4 + c1 * h2_u + c0 * h1_u
    b_u = -lf - c1 * zeta4 + c0 * h2_u + l3 * dpsi2_u + l4 * psi3_u
    # Lower wall, h = z_max + z, d at its worst (D).
    h_l = z_max + z
    h1_l = dz
    psi2_l = zeta3 + c1 * h1_l + c0 * h_l - D
    psi3_l = zeta4 + c1 * zeta3 + c0 * h1_l - c1D + l3 * psi2_l
    h2_l = zeta3 - D
    dpsi2_l = zeta4 + c1 * h2_l + c0 * h1_l
    b_l = lf + c1 * zeta4 + c0 * h2_l + l3 * dpsi2_l + l4 * psi3_l
    # Servo rate |w| <= W: d/dt (W - s w) + k (W - s w) >= 0 with w' = (K u - w) / tau.
    wt = w / tau
    rate_u = wt + rate_gain * (rate_max - w)
    rate_l = -wt + rate_gain * (rate_max + w)
    # Servo angle |theta| <= theta_max (agents.common.angle_barrier_terms).
    ang_u, ang_l = angle_barrier_terms(th, w, tau, m_sum, m_prod, theta_max)
    return (
        h_u, h1_u + l1 * h_u, psi2_u, psi3_u, -lg, b_u,
        h_l, h1_l + l1 * h_l, psi2_l, psi3_l, lg, b_l,
        -k_tau, rate_u, k_tau, rate_l,
        -k_tau, ang_u, k_tau, ang_l,
    )  # fmt: skip


def _safe_input_scalar(
    k: _Constants, z: float, dz: float, th: float, w: float, u_nom: float
) -> tuple[float, bool]:
    """The filter for one state in plain floats (:meth:`SafetyFilter.safe_input`)."""
    t = _barrier_terms(k, z, dz, th, w, _SCALAR)
    u_max = k.u_max
    lo, hi = -u_max, u_max
    feasible = True
    # Groups in priority order: position walls, servo rate, servo angle (two rows each).
    for g in (4, 12, 16):
        a1, b1, a2, b2 = (t[4], t[5], t[10], t[11]) if g == 4 else t[g : g + 4]
        glo, ghi = lo, hi
        if a1 > 0.0:
            v = -b1 / a1
            if v > glo:
                glo = v
        elif a1 < 0.0:
            v = -b1 / a1
            if v < ghi:
                ghi = v
        elif b1 < 0.0:
            feasible = False
        if a2 > 0.0:
            v = -b2 / a2
            if v > glo:
                glo = v
        elif a2 < 0.0:
            v = -b2 / a2
            if v < ghi:
                ghi = v
        elif b2 < 0.0:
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
            mid = 0.5 * (glo + ghi)
            if lo > mid:
                mid = lo
            if hi < mid:
                mid = hi
            lo = hi = mid
        break
    u = u_nom
    if lo > u:
        u = lo
    if hi < u:
        u = hi
    return u, feasible


def _safe_input_array(
    k: _Constants, z: NDArray, dz: NDArray, th: NDArray, w: NDArray, u_nom: NDArray
) -> tuple[NDArray, NDArray]:
    """The filter for a batch of states (arrays of shape (n,)): the same numbers as
    :func:`_safe_input_scalar` row by row (a test checks it), with NumPy."""
    t = _barrier_terms(k, z, dz, th, w, _ARRAY)
    n = np.shape(z)
    lo = np.full(n, -k.u_max)
    hi = np.full(n, k.u_max)
    feasible = np.ones(n, dtype=bool)
    active = np.ones(n, dtype=bool)  # rows whose earlier groups were all met
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for a1, b1, a2, b2 in ((t[4], t[5], t[10], t[11]), t[12:16], t[16:20]):
            glo, ghi = lo, hi
            for a, b in ((a1, b1), (a2, b2)):
                a = np.asarray(a, dtype=float)
                v = -b / a
                pos, neg = a > 0.0, a < 0.0
                glo = np.where(pos & (v > glo), v, glo)
                ghi = np.where(neg & (v < ghi), v, ghi)
                feasible &= ~(active & ~pos & ~neg & (b < 0.0))
            met = glo <= ghi
            bad = active & ~met
            feasible &= ~bad
            mid = 0.5 * (glo + ghi)
            mid = np.where(lo > mid, lo, mid)
            mid = np.where(hi < mid, hi, mid)
            over = bad & (glo > hi)
            under = bad & ~over & (ghi < lo)
            split = bad & ~over & ~under
            take = active & met
            lo, hi = (
                np.where(take, glo, np.where(over, hi, np.where(split, mid, lo))),
                np.where(take, ghi, np.where(under, lo, np.where(split, mid, hi))),
            )
            active &= met
    u = np.where(lo > u_nom, lo, u_nom)
    u = np.where(hi < u, hi, u)
    return u, feasible


_SCALAR = dynamics.ops_for(0.0)
_ARRAY = dynamics.ops_for(np.zeros(1))


def position_cascade(x: NDArray, p, cfg: SafetyConfig) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
    """The cascade of both walls at ``x`` (shape (..., 4)): ``h, psi1, psi2, psi3`` (each shape
    (..., 2), for ``s = +1, -1``) and the constraint rows ``(A_u, B)`` stacked as shape
    (..., 2, 2), meaning ``A_u u + B >= 0``."""
    x = np.asarray(x, dtype=float)
    t = _barrier_terms(_Constants.build(p, cfg, 1.0), x[..., 0], x[..., 1], x[..., 2], x[..., 3], _ARRAY)
    h, p1, p2, p3, a, b = (np.stack(np.broadcast_arrays(t[i], t[i + 6]), axis=-1) for i in range(6))
    return h, p1, p2, p3, np.stack([a, b], axis=-1)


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

    Notes
    -----
    One observation (shape ``(d,)`` or ``(1, d)``) is filtered in plain floats; a batch
    ``(n_envs, d)`` with NumPy, all rows at once. Both give the same numbers (a test checks it).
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
        self._k = _Constants.build(ctx.plant, self.config, ctx.u_max)
        self._d = ctx.obs.size
        self._forget(0)
        self.reset_stats()

    # ------------------------------------------------------------------ protocol
    def reset(self) -> None:
        if callable(getattr(self.agent, "reset", None)):
            self.agent.reset()
        self._forget(0)
        self.reset_stats()

    def reset_stats(self) -> None:
        self.stats: dict[str, float] = {
            "steps": 0,
            "interventions": 0,
            "infeasible": 0,
            "max_correction": 0.0,
        }

    def _forget(self, n: int) -> None:
        """Per-env memory (the last filtered state and voltage) for ``n`` envs, all empty."""
        self._n = n
        self._last1: tuple[float, float, float, float, float] | None = None  # one env
        self._last_x = np.zeros((n, 4)) if n > 1 else None  # a batch
        self._last_u = np.zeros(n) if n > 1 else None
        self._has_last = np.zeros(n, dtype=bool) if n > 1 else None

    def predict(
        self,
        observation: NDArray,
        state: Any = None,
        episode_start: NDArray | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray, Any]:
        obs = np.asarray(observation, dtype=float)
        d = self._d
        shape = obs.shape
        if shape == (d,) or shape == (1, d):
            n = 1
        elif obs.ndim == 2 and shape[1] == d:
            n = shape[0]
        else:
            raise ValueError(
                f"{self.name} (safety filter): observation must have shape ({d},) or (n_envs, {d}), "
                f"got shape {shape}"
            )
        if self._n != n:
            self._forget(n)
        if n == 1:
            if episode_start is not None and _first_flag(episode_start):
                self._last1 = None
            action, state = self.agent.predict(observation, state, episode_start, deterministic)
            if type(action) is np.ndarray and action.dtype.kind == "f":
                u_nom = action.item(0)
            else:
                u_nom = float(np.asarray(action, dtype=float).reshape(1, -1)[0, 0])
            z, dz, th, w = (obs if obs.ndim == 1 else obs[0])[0:4].tolist()
            u = self._filter_one(z, dz, th, w, u_nom)
            return np.array([u] if obs.ndim == 1 else [[u]], dtype=np.float32), state
        if episode_start is not None:
            starts = np.asarray(episode_start, bool).reshape(-1)
            if starts.size == n:
                self._has_last[starts] = False
            elif starts[0]:
                self._has_last[:] = False
        action, state = self.agent.predict(observation, state, episode_start, deterministic)
        act = np.asarray(action, dtype=float).reshape(n, -1)
        return self._filter_batch(obs[:, 0:4].copy(), act[:, 0].copy()), state

    # ------------------------------------------------------------------ the filter
    def safe_input(self, x: NDArray, u_nom: float) -> tuple[float, bool]:
        """The voltage closest to ``u_nom`` meeting every barrier condition at state ``x``, and
        whether all of them could be met within ``|u| <= u_max``."""
        return _safe_input_scalar(self._k, float(x[0]), float(x[1]), float(x[2]), float(x[3]), float(u_nom))

    def safe_inputs(self, x: NDArray, u_nom: NDArray) -> tuple[NDArray, NDArray]:
        """:meth:`safe_input` for a batch: ``x`` of shape (n, 4), ``u_nom`` of shape (n,)."""
        x = np.asarray(x, dtype=float)
        return _safe_input_array(self._k, x[:, 0], x[:, 1], x[:, 2], x[:, 3], np.asarray(u_nom, dtype=float))

    def _warn_state(self, have_last: bool) -> None:
        warnings.warn(
            f"{self.name} (safety filter): non-finite state estimate; filtering 0 V against "
            + ("the model's prediction from the last finite estimate" if have_last else "no state"),
            RuntimeWarning,
            stacklevel=4,
        )

    def _warn_nominal(self) -> None:
        warnings.warn(
            f"{self.name} (safety filter): the nominal action is not finite; filtering 0 V",
            RuntimeWarning,
            stacklevel=4,
        )

    def _filter_one(self, z: float, dz: float, th: float, w: float, u_nom: float) -> float:
        st = self.stats
        st["steps"] += 1
        isfinite = math.isfinite
        if not (isfinite(z) and isfinite(dz) and isfinite(th) and isfinite(w)):
            last = self._last1
            self._warn_state(last is not None)
            if last is None:
                return 0.0
            x = dynamics.step(np.array(last[0:4]), last[4], self.context.dt, self._plant)
            z, dz, th, w = np.asarray(x, dtype=float).tolist()
            u_nom = 0.0
        if not isfinite(u_nom):
            self._warn_nominal()
            u_nom = 0.0
        u_max = self._k.u_max
        if u_nom < -u_max:
            u_nom = -u_max
        elif u_nom > u_max:
            u_nom = u_max
        u, feasible = _safe_input_scalar(self._k, z, dz, th, w, u_nom)
        if abs(u - u_nom) > 1e-6:  # (not float32 rounding at a bound the agent already met)
            st["interventions"] += 1
            st["max_correction"] = max(st["max_correction"], abs(u - u_nom))
        if not feasible:
            st["infeasible"] += 1
        self._last1 = (z, dz, th, w, u)
        return u

    def _filter_batch(self, x: NDArray, u_nom: NDArray) -> NDArray:
        n = x.shape[0]
        st = self.stats
        st["steps"] += n
        use = np.ones(n, dtype=bool)
        finite = np.isfinite(x).all(axis=1)
        for i in np.flatnonzero(~(finite & np.isfinite(u_nom))):  # the rare rows, in order
            if not finite[i]:
                have = bool(self._has_last[i])
                self._warn_state(have)
                if not have:
                    use[i] = False
                    continue
                x[i] = dynamics.step(
                    self._last_x[i].copy(), float(self._last_u[i]), self.context.dt, self._plant
                )
                u_nom[i] = 0.0
            if not math.isfinite(u_nom[i]):
                self._warn_nominal()
                u_nom[i] = 0.0
        u_max = self._k.u_max
        u_nom = np.where(u_nom < -u_max, -u_max, np.where(u_nom > u_max, u_max, u_nom))
        out = np.zeros((n, 1), dtype=np.float32)
        if not use.any():
            return out
        xs, un = x[use], u_nom[use]
        u, feasible = _safe_input_array(self._k, xs[:, 0], xs[:, 1], xs[:, 2], xs[:, 3], un)
        corr = np.abs(u - un)
        moved = corr > 1e-6
        if moved.any():
            st["interventions"] += int(moved.sum())
            st["max_correction"] = max(st["max_correction"], float(corr[moved].max()))
        st["infeasible"] += int((~feasible).sum())
        self._last_x[use] = xs
        self._last_u[use] = u
        self._has_last[use] = True
        out[use, 0] = u
        return out
