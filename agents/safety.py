"""A control-barrier-function safety filter that wraps any agent with SB3's ``predict``.

The filter keeps the ball inside ``|z| <= z_max`` (default 0.18 m, 1 cm inside the score's 0.19 m)
and the servo inside ``|theta| <= theta_max`` (default 56 deg, its range on the rig), changing the
nominal voltage only when it has to, and then as little as possible (the closest voltage that
satisfies every barrier condition: a one-dimensional quadratic programme, solved exactly). The
barrier math (the order-4 cascade through the servo, its margins, the interval it leaves for the
voltage) is :mod:`agents.cbf`; this module applies it to an agent's observations and actions.

Guarantee and its assumptions
-----------------------------
With the true state as its input, for the frictionless model (eq. 1), the input acting
continuously, the constraints feasible within ``|u| <= u_max`` and the cascade non-negative at the
start, the cascaded safe set ``|z| <= z_max``, ``|dtheta| <= W``, ``|theta| <= theta_max`` is forward
invariant (:mod:`agents.cbf`). Started outside it, the negative part of each ``psi`` decays
exponentially while the constraints are feasible, so the state returns instead of the filter
failing. When the constraints cannot all be met the filter keeps them in the priority order
position walls, servo rate, servo angle, and counts an infeasible step in
:attr:`SafetyFilter.stats`.

With the EKF estimate as its input (the env's default observation) the filter does not take the
estimate for the state: :class:`agents.estimate_bound.ErrorBound` replicates the EKF's covariance
recursion and bounds the error by an ellipsoid ``c + E(S)``, cut by what each measurement
says (with exact measurements the speeds are known within a few samples), and every row is
enforced at ``x_hat + c`` with the margin :func:`agents.cbf.row_margins` that covers the whole
ellipsoid, so it holds at the true state. A measurement outside the set (an assumption failed) is
counted in ``stats["bound_inconsistent"]``. The guarantee above then holds for the true state when, in addition, the
plant and the EKF are those of the filter's context, the measurement errors stay within the
``noise`` bounds (exact measurements by default), and the true start is in the documented start
set (:func:`agents.cbf.start_set_margin`: the cascade non-negative and
``(dz_0 / V0)^2 + (dtheta_0 / W0)^2 <= 1``). Where the tightened rows cannot be met, the filter
scales the margins down to the largest fraction it can meet and counts the step as infeasible. Not covered:
the zero-order hold (the 1 cm between 0.18 m and 0.19 m absorbs it), input delay, unbounded noise,
friction unless ``friction_in_bound``, mismatched parameters (``docs/agents.md``). The rows charge
the friction margin to a wall only where the ball may be leaving it (for every speed of the error
set): with the true state that is exact where charged and where friction opposes the approach,
and leaves two gaps with a bounded excursion; where every speed of the set approaches a wall they
credit the least rolling friction of the nominal plant (``friction_credit``, :mod:`agents.cbf`,
"Friction"), which lets a ball come to rest nearer the wall. On a plant
with friction the bound carries its centre with the context's friction model, which removes the
EKF's friction bias from the filter's estimate (:mod:`agents.estimate_bound`, "Friction in the
centre").

*A ball held at rest* (``rest_estimate``, off by default; on in the ``_hw`` presets). On a plant
with static friction, while the beam is inside a quarter of the nominal static-friction cone and
the servo is still, the filter takes the ball's position from the mean of its measurements
(recovered from the EKF's update) and its speed as zero, instead of the EKF's estimate, whose
noise at rest crosses a near wall and turns the friction margin's side: each crossing was a pulse
(:mod:`agents.rest_estimate`: when it enters and leaves, what it assumes). Nothing bounds that
mean, as nothing bounds Gaussian noise in the EKF's estimate: the 1 cm between the wall and the
score's bound covers both.

If the estimate is not finite the filter propagates its last finite estimate with the model
(``dynamics.step``) and filters 0 V against it, with a warning.

Bad actions
-----------
The filter never turns a bad nominal action into a voltage: ``None``, a non-numeric value, a NaN
or infinity, or a shape other than ``(1,)`` (one observation) or ``(n_envs, 1)`` (a batch) raises
:class:`agents.actions.ActionError` (a ``ValueError``) naming the agent, the value and the expected
shape, as an evaluation without the filter does (:func:`agents.actions.check_action`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents import cbf
from agents.actions import ActionError, check_action
from agents.base import Agent, AgentContext, _first_flag
from agents.cbf import centripetal_bound as _centripetal_bound
from agents.cbf import position_cascade, worse_chain
from agents.common import check_number, check_vector
from agents.estimate_bound import ErrorBound
from agents.rest_estimate import RestEstimate
from ballbeam_env import dynamics
from ballbeam_env.params import ConfigError
from ballbeam_env.validation import check_keys

__all__ = [
    "ActionError",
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
    estimate_bound: bool = True  # margins from the EKF's guaranteed error bound (estimate observation)
    start_speed: float = 0.1  # V0 of the start set (dz0/V0)^2 + (dtheta0/W0)^2 <= 1, m/s
    start_rate: float = 2.0  # W0 of the start set, rad/s
    noise: tuple[float, float] = (0.0, 0.0)  # bounds on the z (m) and theta (rad) measurement errors
    friction_in_bound: bool = False  # count friction as EKF model error in the bound (conservative)
    friction_credit: float = 1.0  # share of the least nominal rolling friction credited (agents.cbf)
    rest_estimate: bool = False  # a ball at rest: the mean of its measurements (agents.rest_estimate)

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
        for name in ("estimate_bound", "friction_in_bound", "rest_estimate"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"safety.{name} must be true or false, got {getattr(self, name)!r}")
        check_number(o, "start_speed", self.start_speed, 0.0, 10.0)
        check_number(o, "start_rate", self.start_rate, 0.0, 100.0)
        object.__setattr__(self, "noise", check_vector(o, "noise", self.noise, 2, 0.0, 1.0))
        check_number(o, "friction_credit", self.friction_credit, 0.0, 1.0)

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> SafetyConfig:
        check_keys("safety", options, (f.name for f in fields(cls)))
        try:
            return cls(**dict(options))
        except TypeError as exc:
            raise ConfigError(f"safety: {exc}") from None


def centripetal_bound(p, cfg: SafetyConfig) -> float:
    """``D``: the largest centripetal deceleration for ``|z| <= z_max``, ``|dtheta| <= W``, m/s^2
    (:func:`agents.cbf.centripetal_bound`)."""
    return _centripetal_bound(p, cfg.z_max, cfg.rate_max)


def _safe_input(k: cbf.Constants, z, dz, th, w, u_nom, ops, margins=None, spread=0.0):
    """The filtered voltage and whether every row was met, for floats (``ops`` =
    :data:`agents.cbf.SCALAR`) or arrays (:data:`agents.cbf.ARRAY`); ``margins`` (6 floats or
    arrays, :func:`agents.cbf.row_margins`) tighten the rows; ``spread`` is the half-width of the
    ball speed's error set (:func:`agents.cbf.barrier_terms`, the friction margin's side).

    Where the rows tightened by the whole margins cannot be met, the margins are scaled by the
    largest fraction (to 1/256, by bisection) for which they can, so the input stays as robust as
    the voltage limit allows; ``feasible`` is then False.
    """
    t = cbf.barrier_terms(k, z, dz, th, w, ops, spread)
    if margins is None:
        lo, hi, feasible = cbf.safe_interval(t, k.u_max, ops)
        return cbf.clip_to(u_nom, lo, hi, ops), feasible

    def tightened(frac):
        rows = list(t)
        for j, m in zip((5, 11, 13, 15, 17, 19), margins, strict=True):
            rows[j] = t[j] - frac * m
        return cbf.safe_interval(rows, k.u_max, ops)

    lo, hi, feasible = tightened(1.0)
    if bool(feasible.all()) if ops is cbf.ARRAY else feasible:
        return cbf.clip_to(u_nom, lo, hi, ops), feasible
    good = ops.where(feasible, 1.0, 0.0)  # a fraction known feasible (or 0: the exact rows)
    bad = ops.where(feasible, 1.0, 1.0)
    for _ in range(8):
        mid = 0.5 * (good + bad)
        ok = tightened(mid)[2]
        good = ops.where(ok, mid, good)
        bad = ops.where(ok, bad, mid)
    lo, hi, _ = tightened(good)
    return cbf.clip_to(u_nom, lo, hi, ops), feasible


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
        ``infeasible`` (steps where not every constraint could be met), ``max_correction`` (V),
        ``bound_inconsistent`` (measurements that contradicted the estimation bound: its
        assumptions failed, :mod:`agents.estimate_bound`) and ``at_rest`` (steps filtered at the
        rest estimate's mean, ``rest_estimate``) since the last :meth:`reset`.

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
        self._who = f"{self.name} (nominal action, safety filter)"
        self._plant = ctx.plant
        # Friction (eqs. 17-18) is a ball acceleration of either sign up to mu a |cos(theta)|.
        friction = ctx.plant_model == "friction"
        F = max(ctx.plant.mu_s, ctx.plant.mu_r) * ctx.plant.gain if friction else 0.0
        # A ball rolling towards a wall is slowed by mu_r (5 g / 7)(r_g / L) |cos(theta + offset)|
        # (the angle the ball feels), at least its value at the angle wall plus the offset's size:
        # that much, times friction_credit, is credited (agents.cbf, "Friction").
        offset = float(getattr(ctx.plant, "theta_offset", 0.0))
        tilt = self.config.theta_max + abs(offset)
        least = ctx.plant.mu_r * ctx.plant.gain * math.cos(tilt) if friction else 0.0
        self._k = cbf.Constants.build(
            ctx.plant, self.config, ctx.u_max, F, self.config.friction_credit * least
        )
        self._bound = None
        if self.config.estimate_bound and ctx.obs.kind == "estimate":
            cfg, hw = self.config, ctx.hardware
            exact = not (hw.z_std or hw.z_std_servo_end or hw.theta_std or hw.encoder_counts)
            # The centre is carried with the context's plant model (friction included), so the
            # remainder for friction is its mismatch between the state and the centre: 2 F.
            self._bound = ErrorBound(
                ctx.plant, ctx.ekf, ctx.dt, (cfg.start_speed, cfg.start_rate), cfg.noise,
                2.0 * F if cfg.friction_in_bound else 0.0, hw.input_delay_steps, ctx.u_max,
                exact or any(cfg.noise), ctx.plant_model, ctx.z_stop,
            )  # fmt: skip
        self._rest = None
        if self._bound is not None and self.config.rest_estimate and friction and ctx.plant.mu_s > 0.0:
            self._rest = RestEstimate(ctx.plant.mu_s, offset, ctx.hardware, ctx.dt)
        self._i_u, self._i_t = ctx.obs.u_prev, ctx.obs.time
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
            "bound_inconsistent": 0,
            "at_rest": 0,
        }

    def _forget(self, n: int) -> None:
        """Per-env memory (the last filtered state and voltage) for ``n`` envs, all empty."""
        self._n = n
        self._last1: tuple[float, float, float, float, float] | None = None  # one env
        self._last_x = np.zeros((n, 4)) if n > 1 else None  # a batch
        self._last_u = np.zeros(n) if n > 1 else None
        self._has_last = np.zeros(n, dtype=bool) if n > 1 else None
        if self._bound is not None:
            self._bound.resize(n)
        if self._rest is not None:
            self._rest.resize(n)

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
            restart = episode_start is not None and _first_flag(episode_start)
            if restart:
                self._last1 = None
            action, state = self.agent.predict(observation, state, episode_start, deterministic)
            z, dz, th, w = (obs if obs.ndim == 1 else obs[0])[0:4].tolist()
            known = math.isfinite(z + dz + th + w)  # (else the nominal is ignored: see _filter_one)
            if type(action) is np.ndarray and action.shape == (1,) and action.dtype.kind == "f":
                u_nom = action.item(0)  # the common case, checked without temporary arrays
                if not math.isfinite(u_nom) and known:
                    check_action(action, None, self._who)  # raises ActionError
            else:
                u_nom = float(check_action(action, None, self._who, skip=None if known else True)[0])
            margins, spread = None, 0.0
            if self._bound is not None and known:
                z, dz, th, w, margins, spread = self._bounded_one(z, dz, th, w, obs.reshape(d), restart)
            elif self._bound is not None:
                self._bound.started[:] = False  # restarted at the next finite estimate
            u = self._filter_one(z, dz, th, w, u_nom, margins, spread)
            return np.array([u] if obs.ndim == 1 else [[u]], dtype=np.float32), state
        restart = np.zeros(n, dtype=bool)
        if episode_start is not None:
            starts = np.asarray(episode_start, bool).reshape(-1)
            if starts.size == n:
                restart = starts.copy()
            elif starts[0]:
                restart[:] = True
            self._has_last[restart] = False
        action, state = self.agent.predict(observation, state, episode_start, deterministic)
        x = obs[:, 0:4].copy()
        known = np.isfinite(x).all(axis=1)
        u_nom = check_action(action, n, self._who, skip=None if known.all() else ~known).copy()
        margins, spread = None, 0.0
        if self._bound is not None:
            self._bound.started[~known] = False  # restarted at the next finite estimate
            xs = np.where(known[:, None], x, 0.0)
            xc, m, spread = self._bounded(xs, obs, restart)
            x = np.where(known[:, None], xc, x)
            margins = np.where(known, m.T, 0.0)  # (a row without an estimate: no margins, as one env)
            spread = np.where(known, spread, 0.0)
            self._bound.started[~known] = False  # ... and its bound restarts at its next finite estimate
        return self._filter_batch(x, u_nom, margins, spread), state

    def _bounded(self, x: NDArray, obs: NDArray, restart: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """Advance the error bound to the estimates ``x`` (n, 4) of ``obs`` (n, d); rows in
        ``restart``, never started or at time 0 start again. Returns the corrected estimates
        ``x + c``, the rows' margins (n, 6) and the half-width of the ball speed's error set (n,),
        which decides the friction margin's side (:func:`agents.cbf.barrier_terms`)."""
        b = self._bound
        start = restart | ~b.started | (obs[:, self._i_t] <= 0.5 * self.context.dt)
        before = b.inconsistent
        b.advance([x[:, j] for j in range(4)], obs[:, self._i_u], start)
        self.stats["bound_inconsistent"] += b.inconsistent - before
        xc = x + b.c
        S = b.shape_entries()
        m = cbf.row_margins_components(self._k, [xc[:, j] for j in range(4)], S, cbf.ARRAY)
        spread = np.sqrt(np.maximum(S[1][1], 0.0))
        if self._rest is not None:  # (rows without a finite estimate start again)
            gone = start | ~np.isfinite(obs[:, 0:4]).all(axis=1)
            xc[:, 0], xc[:, 1], rest = self._rest.step(*xc.T, b.measurement_z(), gone)
            spread = np.where(rest, 0.0, spread)
            self.stats["at_rest"] += int(rest.sum())
        return xc, np.stack(np.broadcast_arrays(*m), axis=-1), spread

    def _bounded_one(self, z: float, dz: float, th: float, w: float, obs: NDArray, restart: bool):
        """:meth:`_bounded` for one env on floats: the corrected estimate, its 6 margins and the
        ball speed's half-width."""
        b = self._bound
        t, u_prev = obs[self._i_t].item(), obs[self._i_u].item()
        start = bool(restart or not b.started[0] or t <= 0.5 * self.context.dt)
        before = b.inconsistent
        b.advance((z, dz, th, w), u_prev, start)
        self.stats["bound_inconsistent"] += b.inconsistent - before
        c = b.centre()
        xc = (z + c[0], dz + c[1], th + c[2], w + c[3])
        S = b.shape_entries()
        margins = cbf.row_margins_components(self._k, xc, S, cbf.SCALAR)
        spread = math.sqrt(max(S[1][1], 0.0))
        if self._rest is not None:
            z_r, dz_r, rest = self._rest.step(*xc, b.measurement_z(), start)
            if rest:
                xc = (z_r, dz_r, xc[2], xc[3])
                spread = 0.0
                self.stats["at_rest"] += 1
        return (*xc, margins, spread)

    # ------------------------------------------------------------------ the filter
    def safe_input(self, x: NDArray, u_nom: float) -> tuple[float, bool]:
        """The voltage closest to ``u_nom`` meeting every barrier condition at state ``x``, and
        whether all of them could be met within ``|u| <= u_max``."""
        u, feasible = _safe_input(
            self._k, float(x[0]), float(x[1]), float(x[2]), float(x[3]), float(u_nom), cbf.SCALAR
        )
        return u, bool(feasible)

    def safe_inputs(self, x: NDArray, u_nom: NDArray) -> tuple[NDArray, NDArray]:
        """:meth:`safe_input` for a batch: ``x`` of shape (n, 4), ``u_nom`` of shape (n,)."""
        x = np.asarray(x, dtype=float)
        return _safe_input(
            self._k, x[:, 0], x[:, 1], x[:, 2], x[:, 3], np.asarray(u_nom, dtype=float), cbf.ARRAY
        )

    def _warn_state(self, have_last: bool) -> None:
        warnings.warn(
            f"{self.name} (safety filter): non-finite state estimate; filtering 0 V against "
            + ("the model's prediction from the last finite estimate" if have_last else "no state"),
            RuntimeWarning,
            stacklevel=4,
        )

    def _filter_one(
        self, z: float, dz: float, th: float, w: float, u_nom: float, margins=None, spread: float = 0.0
    ) -> float:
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
        u_max = self._k.u_max
        if u_nom < -u_max:
            u_nom = -u_max
        elif u_nom > u_max:
            u_nom = u_max
        u, feasible = _safe_input(self._k, z, dz, th, w, u_nom, cbf.SCALAR, margins, spread)
        if abs(u - u_nom) > 1e-6:  # (not float32 rounding at a bound the agent already met)
            st["interventions"] += 1
            st["max_correction"] = max(st["max_correction"], abs(u - u_nom))
        if not feasible:
            st["infeasible"] += 1
        self._last1 = (z, dz, th, w, u)
        return u

    def _filter_batch(
        self, x: NDArray, u_nom: NDArray, margins: NDArray | None = None, spread: NDArray | float = 0.0
    ) -> NDArray:
        n = x.shape[0]
        st = self.stats
        st["steps"] += n
        use = np.ones(n, dtype=bool)
        finite = np.isfinite(x).all(axis=1)
        for i in np.flatnonzero(~finite):  # the rare rows, in order
            have = bool(self._has_last[i])
            self._warn_state(have)
            if not have:
                use[i] = False
                continue
            x[i] = dynamics.step(self._last_x[i].copy(), float(self._last_u[i]), self.context.dt, self._plant)
            u_nom[i] = 0.0
        u_max = self._k.u_max
        u_nom = np.where(u_nom < -u_max, -u_max, np.where(u_nom > u_max, u_max, u_nom))
        out = np.zeros((n, 1), dtype=np.float32)
        if not use.any():
            return out
        xs, un = x[use], u_nom[use]
        mg = None if margins is None else margins[:, use]
        sp = spread[use] if np.ndim(spread) else spread
        u, feasible = _safe_input(self._k, xs[:, 0], xs[:, 1], xs[:, 2], xs[:, 3], un, cbf.ARRAY, mg, sp)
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
