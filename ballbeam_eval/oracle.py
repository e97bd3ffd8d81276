"""The oracle of a run: the best course score found for it with full knowledge of the run.

For one scenario, seed and horizon, the oracle knows everything a controller on the rig does not:
the whole reference, the exact plant drawn for that run (parameters after randomisation,
friction, input delay) and the true state, without noise. It is the solution of the optimal
control problem::

    minimise   1800/N sum_{k=0..N} (z_k - r_k)^2  +  5/N (sum_{k=0..N-1} u_k^2 + u_{N-1}^2)
    subject to x_{k+1} = F(x_k, u_{k-d})  (u_j = 0 for j < 0: the delay line starts empty)
               x_0 = the run's initial state,  |u_k| <= u_max,
               |z_k| <= 0.19 m - margin and |theta_k| <= 60 deg - margin for t_k > 1 s,
               |z_k| <= 0.25 m and |theta_k| <= pi/2 - 0.01 before,

the course score of a safe run (``u_N = u_{N-1}``, the env's convention), by direct multiple
shooting with CasADi and IPOPT. ``F`` is :func:`ballbeam_env.dynamics.step_components` written
on CasADi symbols from the same pure functions (exact servo, RK4 for the ball with
``substeps`` steps per interval, the input held); it equals the NumPy step to 1e-12
(``tests/test_oracle.py``).

Friction (eqs. 17-18) is not smooth; the oracle optimises a smooth approximation of it::

    ddz = a - n (mu_r + (mu_s - mu_r) exp(-(dz / v_s)^2)) tanh(dz / v_eps)

with ``a`` the frictionless acceleration, ``n = (5 g / 7)(r_g / L)|cos(theta)|``,
``v_eps = 1 mm/s`` and ``v_s = 5 v_eps``: rolling friction with a tanh in place of the sign,
and static friction as a Stribeck-like bump near rest (a "stuck" ball creeps at about v_eps).
It equals the true model wherever |dz| >> v_s. A servo deadzone is smoothed at ``u_eps = 1 mV``
(``sign`` by a tanh, ``max(., 0)`` by a softplus). The optimal inputs are then replayed
open-loop in the true plant (the env's NumPy model, the run's delay); both numbers are kept,
and the leaderboard's reference is the lower of the two (the replay is reached in the true
plant, so the true optimum is at most the replay).

**Continuation.** At these scales the problem is stiff (a tanh of 1 mm/s, a softplus of 1 mV):
solved directly from a tracker's inputs, IPOPT regularises its Hessian at every iteration and
crawls (the fitted 90 s hardware plants stopped at 2 x 200 iterations; on a 20 s ``sine_hw``
run to convergence it took 446 iterations to reach 1.045, a poor local optimum). So a smoothed
model is solved first with every smoothing scale ``continuation[0] = 50`` times larger, then
each next factor (20, 10, 5, 2, 1) from the previous primal-dual solution (IPOPT's warm start):
the smooth first stages move far from the warm start (at most ``stage_iter`` iterations each),
the last ones take 3-5 iterations each; only the last stage, the problem above, decides the
status. The same 20 s problem: 0.914 in 95 iterations. The NLP is built once with the factor
as its parameter. The warm start is ``preview_hw`` (``agents/preview_hw.py``) on a plant with
friction, a deadzone or a beam offset, ``preview_lqr`` on the ideal plant, each on the true
state in the drawn plant. The problem is not convex: what is found is a local optimum (paths
through other stages found optima within about 1 % of it on ``sine_hw``), so the reference is the
best score found with full knowledge, and a ratio slightly below 1 is possible.

**Budget.** Every problem gets a time budget (``OracleSettings.max_cpu_time``, seconds; in an
evaluation ``--oracle-budget``, default :data:`DEFAULT_BUDGET`): it bounds the solve over all
stages (building the problem and the warm start included; an iteration callback stops IPOPT at
it), and the evaluation stops the solver process if it overruns. A problem IPOPT did not solve
within it is stored with the status ``"not converged"`` and its budget: it gives no ratio (the
leaderboard says "oracle not converged"; an unconverged iterate or its replay is no bound), and
a later run with a larger budget solves it again (``python -m ballbeam_eval.oracle solve
--scenarios hardware --budget 1800`` fills the cache once). The budget is not part of the cache
key.

**Shipped.** The solved oracles of the built-in scenarios and seeds (groups course, hardware,
robust) ship as data, ``configs/oracles.json`` (:func:`shipped_rows`), written by ``python -m
ballbeam_eval.oracle solve --scenarios course hardware robust --fresh --export
configs/oracles.json``: a problem the store has not solved is seeded from the row of its key
hash, so a fresh clone solves nothing for them; a changed plant, reference, setting or
:data:`ORACLE_VERSION` changes the key and the shipped row is ignored (solved again).

What the oracle is not: a controller. It knows the future and the drawn plant; it is a bound on
what full knowledge buys, so that every score can be read as a ratio to it.

CasADi is an optional dependency (``pip install ballbeam-env[oracle]``); without it
:func:`solve` raises :class:`OracleUnavailable` and the leaderboard shows no ratios.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ballbeam_env import dynamics
from ballbeam_env.params import PlantParams

__all__ = [
    "ORACLE_VERSION",
    "OracleUnavailable",
    "OracleSettings",
    "OracleProblem",
    "OracleResult",
    "OracleTask",
    "casadi_step",
    "problem_for",
    "solve",
    "solve_task",
    "replay",
    "replay_states",
    "reference_total",
    "plan",
    "store_result",
    "stored_oracles",
    "OracleJobs",
    "available",
    "latest_by_run",
    "DEFAULT_BUDGET",
    "main",
]

WARM_WALL_GAP = 5e-3  # the warm start tracks a reference held this far inside the unsafe bound, m

DEFAULT_BUDGET = 20.0  # s per problem in an evaluation: the course scenarios' oracles take 3-15 s

ORACLE_VERSION = 2  # bump when the problem or the solver changes the numbers (part of the cache key)


class OracleUnavailable(RuntimeError):
    """CasADi (with IPOPT) is not installed."""


def _casadi():
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - depends on the installation
        raise OracleUnavailable(
            f"the oracle needs CasADi with IPOPT (pip install 'ballbeam-env[oracle]'): {exc}"
        ) from None
    return casadi


@dataclass(frozen=True)
class OracleSettings:
    """The smoothing of friction and IPOPT's settings (all part of the cache key)."""

    v_eps: float = 1e-3  # velocity scale of the tanh replacing sign(dz), m/s
    v_static: float = 5e-3  # velocity scale of the static-friction bump, m/s
    u_eps: float = 1e-3  # voltage scale of the smoothed servo deadzone (when the plant has one), V
    safety_margin: float = 1e-4  # kept inside the unsafe bounds (m for z, rad for theta)
    tol: float = 1e-8  # IPOPT's tolerance
    max_iter: int = 200  # IPOPT's iteration limit (of the continuation's last stage)
    continuation: tuple[float, ...] = (50.0, 20.0, 10.0, 5.0, 2.0, 1.0)  # smoothing factors, in turn
    stage_iter: int = 60  # iteration limit of the continuation's stages before the last
    max_cpu_time: float = (
        600.0  # the budget: IPOPT's CPU and wall limits over both solves, s (not in the key)
    )
    linear_solver: str = "mumps"


@dataclass(frozen=True)
class OracleProblem:
    """Everything the oracle of one run depends on (see :meth:`key`)."""

    plant: PlantParams  # the plant drawn for the run
    plant_kind: str  # "ideal" or "friction"
    dt: float  # s
    substeps: int
    delay: int  # input delay, steps
    u_max: float  # V
    x0: tuple[float, float, float, float]
    r: NDArray = field(repr=False)  # reference at t_k, k = 0..N, m
    weights: Mapping[str, float] = field(default_factory=dict)  # the score's weights and thresholds
    limits: Mapping[str, float] = field(default_factory=dict)  # stop limits
    warm: tuple[NDArray, NDArray] | None = field(default=None, repr=False, compare=False)

    @property
    def n_steps(self) -> int:
        return int(self.r.size - 1)

    def key(self, settings: OracleSettings) -> dict[str, Any]:
        """The cache key: plant, reference (digest), horizon, x0, delay, limits, weights, solver
        settings and :data:`ORACLE_VERSION`."""
        return {
            "version": ORACLE_VERSION,
            "plant": dataclasses.asdict(self.plant),
            "plant_kind": self.plant_kind,
            "dt": self.dt,
            "substeps": self.substeps,
            "delay": self.delay,
            "u_max": self.u_max,
            "x0": list(self.x0),
            "n_steps": self.n_steps,
            "reference_sha256": hashlib.sha256(
                np.ascontiguousarray(self.r, dtype="<f8").tobytes()
            ).hexdigest(),
            "weights": dict(self.weights),
            "limits": dict(self.limits),
            "settings": {k: v for k, v in dataclasses.asdict(settings).items() if k != "max_cpu_time"},
        }

    def key_hash(self, settings: OracleSettings) -> str:
        blob = json.dumps(self.key(settings), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:20]


@dataclass
class OracleResult:
    """The oracle of one run."""

    key_hash: str
    key: dict[str, Any]
    status: str  # "solved", "not converged" (IPOPT stopped: the value is still an upper bound) or "error"
    total: float  # score of the optimal inputs in the oracle's (smoothed) model
    tracking: float
    energy: float
    replay_total: float  # the same inputs applied open-loop in the true plant
    replay_status: str
    iterations: int
    solve_time: float  # s (wall, this process)
    message: str = ""
    u: NDArray | None = field(default=None, repr=False)
    scenario: str = ""
    scenario_hash: str = ""
    seed: int = 0
    duration: float = 0.0
    budget: float = math.inf  # the time budget it was solved with, s

    @property
    def reference_total(self) -> float:
        """The leaderboard's limit: the lower of the optimum and its replay in the true plant
        (only the replay, a score reached in the true plant, when IPOPT did not converge)."""
        return reference_total(self.status, self.total, self.replay_total)


def reference_total(status: str, total: float | None, replay_total: float | None) -> float:
    """See :attr:`OracleResult.reference_total` (inf when there is none)."""
    vals = [replay_total] if status != "solved" else [total, replay_total]
    vals = [float(v) for v in vals if v is not None and math.isfinite(v)]
    return min(vals) if vals and status != "error" else math.inf


# ---------------------------------------------------------------------------- the model on symbols
def _smooth_ball_acceleration(a, N, v, p: PlantParams, settings: OracleSettings, ca, scale=1.0):
    """The smoothed eqs. (17)-(18) (module docstring) at ball velocity ``v``, the velocity
    scales multiplied by ``scale`` (the continuation's factor, a number or a symbol)."""
    mu = p.mu_r + (p.mu_s - p.mu_r) * ca.exp(-((v / (scale * settings.v_static)) ** 2))
    return a - N * mu * ca.tanh(v / (scale * settings.v_eps))


def _smooth_ops(eps: float, ca) -> type:
    """Elementwise functions for :func:`ballbeam_env.dynamics.deadzone` on CasADi symbols, smooth
    at the scale ``eps``: ``sign(u) = tanh(u / eps)``, ``max(a, 0) = eps log(1 + exp(a / eps))``."""

    class SmoothOps:
        @staticmethod
        def sign(v):
            return ca.tanh(v / eps)

        @staticmethod
        def maximum(a, b):
            # (written as max + softplus of minus the gap: no overflow, the same smooth function)
            return ca.fmax(a, b) + eps * ca.log1p(ca.exp(-ca.fabs(a - b) / eps))

    return SmoothOps


_MODELLED = {"g", "r_g", "L", "K", "tau", "mu_s", "mu_r", "u_deadzone", "theta_offset"}


def _check_plant_options(p: PlantParams) -> None:
    """Refuse a plant option the oracle's model does not have (rather than a wrong optimum)."""
    default = PlantParams()
    for f in dataclasses.fields(p):
        if f.name not in _MODELLED and getattr(p, f.name) != getattr(default, f.name):
            raise ValueError(f"the oracle does not model the plant option {f.name} = {getattr(p, f.name)!r}")


def casadi_step(
    p: PlantParams,
    dt: float,
    plant: str = "ideal",
    substeps: int = 2,
    settings: OracleSettings = OracleSettings(),
    continuation: bool = False,
):
    """``F(x, u) -> x+``: :func:`ballbeam_env.dynamics.step_components` as a CasADi function
    (SX), built from the same pure functions (``_servo_nodes``, ``_servo_at``, ``accel_terms``);
    friction is the smooth approximation of the module docstring. With ``continuation``,
    ``F(x, u, s)``: every smoothing scale (``v_eps``, ``v_static``, ``u_eps``) times ``s``."""
    ca = _casadi()
    _check_plant_options(p)
    x = ca.SX.sym("x", 4)
    u_sym = u = ca.SX.sym("u")
    s_sym = ca.SX.sym("s") if continuation else None
    scale = s_sym if continuation else 1.0
    z, dz, th, dth = x[0], x[1], x[2], x[3]
    friction = plant == "friction"
    h = dt / substeps
    hh, h6 = 0.5 * h, h / 6.0
    nodes, decay = dynamics._servo_nodes(dt, substeps, p.tau)
    if p.u_deadzone > 0.0:
        u = dynamics.deadzone(u, p.u_deadzone, _smooth_ops(scale * settings.u_eps, ca))
    w = p.K * u
    d = dth - w
    dtau = d * p.tau
    half_L = 0.5 * p.L
    G, C, Nf = [], [], []
    fs = 5.0 / 7.0 * p.g * (p.r_g / p.L)
    offset = getattr(p, "theta_offset", 0.0)  # the beam is level at theta = -offset
    for s, e in zip(nodes, decay, strict=True):
        th_end, dth_end = dynamics._servo_at(th, w, d, dtau, s, e)
        sn = ca.sin(th_end + offset) if offset else ca.sin(th_end)
        c2 = 1.0 - sn * sn
        g_j, c_j = dynamics.accel_terms(sn, c2, dth_end, p)
        G.append(g_j)
        C.append(c_j)
        Nf.append(fs * ca.sqrt(c2))

    def acc(j, zz, v):
        a = G[j] - (half_L - zz) * C[j]
        return _smooth_ball_acceleration(a, Nf[j], v, p, settings, ca, scale) if friction else a

    for i in range(substeps):
        j = 2 * i
        k1v = acc(j, z, dz)
        k2z = dz + hh * k1v
        k2v = acc(j + 1, z + hh * dz, k2z)
        k3z = dz + hh * k2v
        k3v = acc(j + 1, z + hh * k2z, k3z)
        k4z = dz + h * k3v
        k4v = acc(j + 2, z + h * k3z, k4z)
        z = z + h6 * (dz + 2.0 * k2z + 2.0 * k3z + k4z)
        dz = dz + h6 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    inputs = [x, u_sym, s_sym] if continuation else [x, u_sym]
    return ca.Function("F", inputs, [ca.vertcat(z, dz, th_end, dth_end)])


# ---------------------------------------------------------------------------- the problem of a run
def _env(kwargs: Mapping[str, Any]):
    import gymnasium as gym

    import ballbeam_env  # noqa: F401 - registers BallBeam-v0

    return gym.make("BallBeam-v0", disable_env_checker=True, **dict(kwargs)).unwrapped


def problem_for(env_kwargs: Mapping[str, Any], seed: int, warm_start: bool = True) -> OracleProblem:
    """The oracle problem of the run of a scenario with ``seed``: the env is built and reset with
    the seed exactly as a run does, and the plant, reference, x0 and delay are read from it (the
    drawn parameters of a randomised plant included). The warm start is the preview tracker
    (with integral action on a friction plant) on the true state, noise-free, in the same plant."""
    env = _env(env_kwargs)
    env.reset(seed=seed)
    cfg = env.config
    n = cfg.n_steps
    t = np.arange(n + 1) * cfg.dt
    r = np.asarray(env.reference(t)[0], dtype=float)
    backend = env.backend
    plant = backend.params
    prob = OracleProblem(
        plant=plant,
        plant_kind=cfg.plant,
        dt=cfg.dt,
        substeps=cfg.substeps,
        delay=cfg.hardware.input_delay_steps,
        u_max=cfg.limits.u_max,
        x0=tuple(float(v) for v in backend.state),
        r=r,
        weights=dataclasses.asdict(cfg.weights),
        limits={"z_stop": cfg.limits.z_stop, "theta_stop": cfg.limits.theta_stop},
    )
    env.close()
    if warm_start:
        prob = dataclasses.replace(prob, warm=_warm_start(env_kwargs, seed, prob))
    return prob


def _warm_start(env_kwargs: Mapping[str, Any], seed: int, prob: OracleProblem) -> tuple[NDArray, NDArray]:
    """States and inputs of the preview tracker in the run's plant, on the true state:
    ``preview_hw`` (designed for the run's delay, friction and deadzone compensated) on a plant
    with friction, a deadzone or a beam offset, the plain ``preview_lqr`` on the ideal plant
    (each is the closer to the optimum there); both are given the drawn plant. ``preview_hw``
    sees the reference held within ``z_unsafe - WARM_WALL_GAP`` (:func:`_below_wall`): on the
    hardware-like safety test (``z_ref = 0.19 m``, the unsafe bound) the plain warm start
    overshot the bound by 2.5 cm and stuck 1.7 cm short of it, and IPOPT did not converge from
    it within 2 x 200 iterations; held below, the same schedule converges (``safety_hw``: 241
    iterations). No other built-in reference comes within 4 cm of the bound, so their warm starts
    are unchanged."""
    from agents.base import AgentContext
    from agents.preview import PreviewLQRAgent, PreviewLQRConfig
    from agents.preview_hw import PreviewHWAgent, PreviewHWConfig

    kw = dict(env_kwargs)
    kw["observation"] = "state"
    hw = dict(kw.get("hardware") or {})
    kw["hardware"] = {"input_delay_steps": hw.get("input_delay_steps", 0)}  # no noise, same delay
    env = _env(kw)
    obs, _ = env.reset(seed=seed)
    if env.backend.params != prob.plant or not np.array_equal(
        env.reference(np.arange(prob.n_steps + 1) * prob.dt)[0], prob.r
    ):
        raise RuntimeError(
            "the warm-start env drew another plant or reference than the run"
        )  # pragma: no cover
    ctx = dataclasses.replace(AgentContext.from_env_config(env.config), plant=prob.plant)
    p = prob.plant
    wall = math.inf
    if prob.plant_kind == "friction" or p.u_deadzone > 0.0 or p.theta_offset != 0.0:
        agent = PreviewHWAgent(PreviewHWConfig(delay_steps=prob.delay), ctx)
        wall = prob.weights["z_unsafe"] - WARM_WALL_GAP
    else:
        agent = PreviewLQRAgent(PreviewLQRConfig(), ctx)
    agent.reset()
    spec = ctx.obs
    xs = [np.asarray(env.backend.state)]
    us = []
    for _ in range(prob.n_steps):
        a, _ = agent.predict(_below_wall(obs, spec, wall), deterministic=True)
        u = float(np.clip(a[0], -prob.u_max, prob.u_max))
        obs, _, terminated, _, _ = env.step(np.array([u]))
        us.append(u)
        xs.append(np.asarray(env.backend.state))
        if terminated:  # pragma: no cover - the tracker keeps the ball on the beam
            break
    env.close()
    X = np.array(xs)
    U = np.array(us)
    if len(U) < prob.n_steps:  # pragma: no cover
        U = np.concatenate((U, np.zeros(prob.n_steps - len(U))))
        X = np.concatenate((X, np.repeat(X[-1:], prob.n_steps + 1 - len(X), axis=0)))
    return X, U


def _below_wall(obs: NDArray, spec: Any, wall: float) -> NDArray:
    """The observation with the reference now and ahead held within ``|z_ref| <= wall`` (its
    velocity and acceleration zeroed where it is held): the warm start of a reference that
    reaches the unsafe bound (the safety test) tracks a level just inside it instead of
    overshooting the bound. The same array (no copy) when the reference stays inside."""
    ref, prev = obs[spec.ref], obs[spec.preview]
    if abs(ref[0]) <= wall and (prev.size == 0 or float(np.abs(prev).max()) <= wall):
        return obs
    out = obs.copy()
    out[spec.preview] = np.clip(prev, -wall, wall)
    if abs(ref[0]) > wall:
        out[spec.ref] = (math.copysign(wall, ref[0]), 0.0, 0.0)
    return out


def _score(prob: OracleProblem, z: NDArray, u: NDArray) -> tuple[float, float]:
    """Tracking and energy parts of the course score (module docstring)."""
    n = prob.n_steps
    w = prob.weights
    e = z - prob.r
    tracking = w["tracking"] * float(e @ e) / n
    energy = w["energy"] * (float(u @ u) + float(u[-1] ** 2)) / n
    return tracking, energy


def solve(
    prob: OracleProblem,
    settings: OracleSettings = OracleSettings(),
    verbose: bool = False,
    started: float | None = None,
) -> OracleResult:
    """Solve the oracle problem by multiple shooting (module docstring) and replay the inputs.

    When the model is smoothed (friction, a deadzone), by continuation on the smoothing: the
    problem is solved with every smoothing scale ``settings.continuation[0]`` times its final
    value, then each next factor from the previous solution (primal and dual, IPOPT's warm
    start), down to the last factor 1, the problem of the module docstring. The first stages,
    far smoother, move the inputs far from the warm start in few iterations; the later ones
    take a few iterations each. Only the last stage's convergence counts (``status``). All
    stages share the budget ``settings.max_cpu_time`` counted from ``started``
    (``time.perf_counter()``; default now)."""
    start = time.perf_counter() if started is None else started
    nlp = _MultipleShooting(prob, settings, verbose)
    factors = _factors(prob, settings)
    v, lam = nlp.initial_guess(), None
    iterations, ok, message = 0, False, "budget spent before the solve"
    for i, factor in enumerate(factors):
        deadline = start + settings.max_cpu_time
        if time.perf_counter() >= deadline:
            message = f"budget spent before stage {i + 1} of {len(factors)}"
            break
        last = i == len(factors) - 1
        v, lam, ok_stage, it, message = nlp.solve(
            factor, v, lam, deadline, math.inf if last else settings.stage_iter
        )
        iterations += it
        ok = ok_stage and last
        if len(factors) > 1:
            message = f"stage {i + 1}/{len(factors)} (x{factor:g}): {message}"
        if verbose:
            print(f"oracle: {message}, {it} iterations, {time.perf_counter() - start:.1f} s", flush=True)
    n = prob.n_steps
    Xo = v[: 4 * (n + 1)].reshape(n + 1, 4)
    Uo = v[4 * (n + 1) :]
    tracking, energy = _score(prob, Xo[:, 0], Uo)
    replay_total, replay_status = replay(prob, Uo)
    return OracleResult(
        key_hash=prob.key_hash(settings),
        key=prob.key(settings),
        status="solved" if ok else "not converged",
        total=tracking + energy,
        tracking=tracking,
        energy=energy,
        replay_total=replay_total,
        replay_status=replay_status,
        iterations=iterations,
        solve_time=time.perf_counter() - start,
        message=message,
        u=Uo,
        budget=settings.max_cpu_time,
    )


def _factors(prob: OracleProblem, settings: OracleSettings) -> tuple[float, ...]:
    """The continuation's factors on the smoothing scales (just 1 when nothing is smoothed)."""
    smoothed = prob.plant_kind == "friction" or prob.plant.u_deadzone > 0.0
    factors = tuple(float(f) for f in settings.continuation) if smoothed else ()
    return factors if factors and factors[-1] == 1.0 else (*factors, 1.0)


class _Stop:
    """IPOPT's iteration callback that stops it (``User_Requested_Stop``) past ``deadline``
    (``time.perf_counter()``) or after ``max_iter`` iterations: the budget across stages and an
    intermediate stage's iteration limit without building a solver for each."""

    def __new__(cls, nx: int, ng: int):
        ca = _casadi()

        class Stop(ca.Callback):
            def __init__(self):
                ca.Callback.__init__(self)
                self.deadline, self.max_iter, self.calls = math.inf, math.inf, 0
                self.construct("oracle_stop", {})

            def get_n_in(self):
                return ca.nlpsol_n_out()

            def get_n_out(self):
                return 1

            def get_name_in(self, i):
                return ca.nlpsol_out(i)

            def get_name_out(self, i):
                return "stop"

            def get_sparsity_in(self, i):
                sizes = {"f": 1, "x": nx, "lam_x": nx, "g": ng, "lam_g": ng}
                n = sizes.get(ca.nlpsol_out(i), 0)
                return ca.Sparsity.dense(n) if n else ca.Sparsity(0, 0)

            def eval(self, arg):
                self.calls += 1  # (called once before the first iteration)
                return [1 if time.perf_counter() > self.deadline or self.calls > self.max_iter else 0]

        return Stop()


class _MultipleShooting:
    """The multiple-shooting NLP of a problem with the smoothing factor as its parameter, and
    its IPOPT solvers (a cold one for the first stage, a warm-started one for the next)."""

    def __init__(self, prob: OracleProblem, settings: OracleSettings, verbose: bool):
        ca = _casadi()
        self.prob, self.settings, self.verbose = prob, settings, verbose
        n, d = prob.n_steps, prob.delay
        F = casadi_step(prob.plant, prob.dt, prob.plant_kind, prob.substeps, settings, continuation=True)
        X = ca.MX.sym("X", 4, n + 1)
        U = ca.MX.sym("U", n)
        S = ca.MX.sym("s")
        applied = ca.vertcat(ca.MX.zeros(d), U[: n - d]) if d else U
        g = F.map(n, "serial")(X[:, :n], applied.T, ca.repmat(S, 1, n)) - X[:, 1:]
        w = prob.weights
        e = X[0, :].T - prob.r
        obj = w["tracking"] / n * ca.sumsqr(e) + w["energy"] / n * (ca.sumsqr(U) + U[n - 1] ** 2)
        self.nlp = {"x": ca.vertcat(ca.vec(X), U), "f": obj, "g": ca.vec(g), "p": S}
        self.lbx, self.ubx = _bounds(prob, settings)
        self.stop = _Stop(5 * n + 4, 4 * n)
        self._solvers: dict[bool, Any] = {}

    def initial_guess(self) -> NDArray:
        prob, n = self.prob, self.prob.n_steps
        if prob.warm is not None:
            Xw, Uw = prob.warm
            x_init = np.concatenate((Xw.reshape(-1), Uw))  # vec(X) is column-major: x_0, x_1, ...
        else:
            x_init = np.concatenate((np.tile(prob.x0, n + 1), np.zeros(n)))
        return np.clip(x_init, self.lbx, self.ubx)

    def _solver(self, warm: bool):
        if warm not in self._solvers:
            s = self.settings
            opts = {
                "ipopt.tol": s.tol,
                "ipopt.max_iter": s.max_iter,
                "ipopt.max_cpu_time": max(s.max_cpu_time, 0.01),  # (a backstop: the callback stops it)
                "ipopt.max_wall_time": max(s.max_cpu_time, 0.01),
                "ipopt.linear_solver": s.linear_solver,
                "ipopt.print_level": 5 if self.verbose else 0,
                "ipopt.sb": "yes",
                "print_time": False,
                "ipopt.mu_strategy": "adaptive",
                "iteration_callback": self.stop,
            }
            if warm:  # from the previous stage's primal-dual solution: start near the end of its path
                opts.update(
                    {
                        "ipopt.warm_start_init_point": "yes",
                        "ipopt.mu_init": 1e-6,
                        "ipopt.warm_start_bound_push": 1e-9,
                        "ipopt.warm_start_mult_bound_push": 1e-9,
                    }
                )
            self._solvers[warm] = _casadi().nlpsol("oracle", "ipopt", self.nlp, opts)
        return self._solvers[warm]

    def solve(
        self,
        factor: float,
        v: NDArray,
        lam: tuple[NDArray, NDArray] | None,
        deadline: float,
        max_iter: float = math.inf,
    ) -> tuple[NDArray, tuple[NDArray, NDArray], bool, int, str]:
        """One IPOPT solve at the smoothing ``factor`` from ``v`` (and multipliers ``lam``) until
        ``deadline`` or ``max_iter`` iterations (besides IPOPT's own limit): the primal solution
        ``[vec(X), U]``, its multipliers, success, the iteration count and IPOPT's status."""
        solver = self._solver(lam is not None)
        self.stop.deadline, self.stop.max_iter, self.stop.calls = deadline, max_iter + 1, 0
        kw = {"x0": v, "lbx": self.lbx, "ubx": self.ubx, "lbg": 0.0, "ubg": 0.0, "p": factor}
        if lam is not None:
            kw.update(lam_x0=lam[0], lam_g0=lam[1])
        sol = solver(**kw)
        stats = solver.stats()
        out = np.asarray(sol["x"]).reshape(-1)
        mult = (np.asarray(sol["lam_x"]).reshape(-1), np.asarray(sol["lam_g"]).reshape(-1))
        status = str(stats.get("return_status", ""))
        return out, mult, status == "Solve_Succeeded", int(stats.get("iter_count", 0)), status


def _bounds(prob: OracleProblem, settings: OracleSettings) -> tuple[NDArray, NDArray]:
    """Bounds of ``[vec(X), U]``: x_0 fixed, the safe region after ``safety_after``, |u| <= u_max."""
    n = prob.n_steps
    w, lim = prob.weights, prob.limits
    t = np.arange(n + 1) * prob.dt
    late = t > w["safety_after"]  # prob.weights and prob.limits hold every field (problem_for)
    z_max = np.where(late, w["z_unsafe"] - settings.safety_margin, lim["z_stop"])
    th_max = np.where(late, w["theta_unsafe"] - settings.safety_margin, lim["theta_stop"])
    ub = np.full((n + 1, 4), np.inf)
    ub[:, 0] = z_max
    ub[:, 2] = th_max
    lb = -ub
    lb[0] = ub[0] = prob.x0
    ulim = np.full(n, prob.u_max)
    return np.concatenate((lb.reshape(-1), -ulim)), np.concatenate((ub.reshape(-1), ulim))


def replay(prob: OracleProblem, u: NDArray) -> tuple[float, str]:
    """The score of the inputs ``u`` applied open-loop in the true plant (the NumPy model, the
    run's delay), and the run's status."""
    from ballbeam_env.params import ScoreParams
    from ballbeam_env.scoring import episode_cost

    X, status = replay_states(prob, u)
    if status != "completed":
        return math.inf, status
    weights = ScoreParams(**dict(prob.weights))
    t = np.arange(prob.n_steps + 1) * prob.dt
    uu = np.concatenate((u, u[-1:]))
    cost = episode_cost(t, X[:, 0], prob.r, X[:, 2], uu, weights)
    return float(cost["total"]), status


def replay_states(prob: OracleProblem, u: NDArray) -> tuple[NDArray, str]:
    """The true plant's states ``x_0..x_N`` (shape (N + 1, 4); fewer rows if the run stops early)
    under the inputs ``u`` applied open-loop with the run's delay, and the run's status
    (``"completed"`` or ``"failed"``: the ball or the servo past the env's stops)."""
    n, d = prob.n_steps, prob.delay
    applied = np.concatenate((np.zeros(d), u[: n - d])) if d else u
    x = tuple(prob.x0)
    xs = [x]
    status = "completed"
    lim = prob.limits
    for k in range(n):
        x = dynamics.step_components(
            *x, float(applied[k]), prob.dt, prob.plant, prob.plant_kind, prob.substeps
        )
        xs.append(x)
        if abs(x[0]) > lim.get("z_stop", 0.25) or abs(x[2]) > lim.get("theta_stop", 1.56):
            status = "failed"
            break
    return np.array(xs), status


# ---------------------------------------------------------------------------- one task (a worker's job)
@dataclass(frozen=True)
class OracleTask:
    """The oracle of one scenario, seed and horizon (picklable, for the evaluation's workers)."""

    scenario: Any  # ballbeam_eval.scenarios.Scenario
    seed: int
    duration: float | None = None
    settings: OracleSettings = OracleSettings()  # its max_cpu_time is the task's budget


def solve_task(task: OracleTask) -> OracleResult:
    """:func:`solve` for a task; failures are returned as status ``"error"``, never raised."""
    kwargs = task.scenario.env_kwargs(task.duration)
    start = time.perf_counter()
    try:
        prob = problem_for(kwargs, task.seed)
        res = solve(prob, task.settings, started=start)
    except Exception as exc:  # noqa: BLE001 - an oracle failure must not end the evaluation
        res = _error_result(f"{type(exc).__name__}: {exc}", solve_time=time.perf_counter() - start)
    res.budget = task.settings.max_cpu_time
    res.scenario = task.scenario.name
    res.scenario_hash = task.scenario.config_hash
    res.seed = task.seed
    res.duration = float(kwargs.get("duration", 90.0))
    return res


# ---------------------------------------------------------------------------- the cache (in the store)
# The oracle cache is the table ``oracles`` of the leaderboard database (see
# ballbeam_eval.store.ORACLE_COLUMNS; part of the store's schema since its version 2): one row per
# problem (:meth:`OracleProblem.key_hash`) and run it belongs to (scenario settings, seed, horizon;
# the seeds of a fixed reference on a fixed plant share one problem, solved once). Errors are not
# cached (they are tried again); a problem not converged is cached with its budget (the key
# column's JSON has "budget", s) and solved again by a run with a larger budget.


def store_result(
    store: Any, res: OracleResult, runs: list[tuple[str, str, int, float]] | None = None
) -> None:
    """Write a solved (or not converged) oracle into the store's ``oracles`` table, once for
    each run ``(scenario, scenario_hash, seed, duration)`` it is the oracle of (default: its own)."""

    if res.status == "error" or not res.key_hash:
        return
    runs = runs or [(res.scenario, res.scenario_hash, res.seed, res.duration)]
    store.put_oracles([_row(res, run) for run in runs])


def _row(res: OracleResult, run: tuple[str, str, int, float]) -> dict[str, Any]:
    import datetime as _dt

    scenario, scenario_hash, seed, duration = run
    return {
        "key_hash": res.key_hash,
        "key": json.dumps({**res.key, "budget": _finite(res.budget)}, sort_keys=True),
        "scenario": scenario,
        "scenario_hash": scenario_hash,
        "seed": int(seed),
        "duration": float(duration),
        "version": ORACLE_VERSION,
        "status": res.status,
        "total": _finite(res.total),
        "tracking": _finite(res.tracking),
        "energy": _finite(res.energy),
        "replay_total": _finite(res.replay_total),
        "replay_status": res.replay_status,
        "reference_total": _finite(res.reference_total),
        "iterations": res.iterations,
        "solve_time": res.solve_time,
        "message": res.message,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


def _finite(v: float | None) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None


def stored_oracles(store: Any, key_hashes: list[str] | None = None) -> list[dict[str, Any]]:
    """Rows of the ``oracles`` table (all, or those of ``key_hashes``), oldest first."""
    return store.oracle_rows(key_hashes)


def latest_by_run(oracle_rows: list[dict[str, Any]]) -> dict[RunKey, float]:
    """``(scenario_hash, seed, duration) -> reference total`` from stored oracle rows, the latest
    of the current :data:`ORACLE_VERSION` for each (what ``evaluate.py leaderboard`` shows); NaN
    for a problem IPOPT did not solve (no bound: the leaderboard says "oracle not converged")."""
    out: dict[tuple[str, int, float], float] = {}
    for r in oracle_rows:
        if r["version"] != ORACLE_VERSION:
            continue
        out[(r["scenario_hash"], int(r["seed"]), float(r["duration"]))] = _row_reference(r)
    return out


def _row_reference(r: Mapping[str, Any]) -> float:
    """A stored row's reference: its total if solved, NaN if not converged (inf if none)."""
    if r["status"] != "solved":
        return math.nan
    ref = r["reference_total"]
    return math.inf if ref is None else float(ref)


def _row_budget(r: Mapping[str, Any]) -> float:
    """The budget a stored row was solved with (0 if unknown), s."""
    try:
        budget = json.loads(r["key"]).get("budget")
    except (TypeError, ValueError, AttributeError):
        return 0.0
    return math.inf if budget is None else float(budget)


RunKey = tuple[str, int, float]  # (scenario_hash, seed, duration): how a run finds its oracle


def plan(
    store: Any,
    scenarios: list[Any],
    seeds: tuple[int, ...] | None,
    duration: float | None,
    settings: OracleSettings = OracleSettings(),
    use_shipped: bool = True,
) -> tuple[list[tuple[OracleTask, list[tuple[str, str, int, float]]]], dict[RunKey, float]]:
    """The oracles an evaluation needs: the problems to solve (not in the cache; one task per
    distinct problem, with the runs ``(scenario, scenario_hash, seed, duration)`` it is the oracle
    of) and the cached ones as ``(scenario_hash, seed, duration) -> reference total`` (NaN: not
    converged). A problem cached as not converged with a smaller budget than
    ``settings.max_cpu_time`` is solved again; with as large a budget it is not. A problem the
    store has not solved is first looked up in the shipped oracles (``use_shipped``) and the
    store seeded from them."""
    by_key: dict[str, list[tuple[Any, int, tuple[str, str, int, float]]]] = {}
    for s in scenarios:
        kwargs = s.env_kwargs(duration)
        horizon = float(kwargs.get("duration", 90.0))
        for seed in seeds or s.seeds:
            kh = problem_for(kwargs, seed, warm_start=False).key_hash(settings)
            by_key.setdefault(kh, []).append((s, seed, (s.name, s.config_hash, seed, horizon)))
    rows = stored_oracles(store, sorted(by_key))
    if use_shipped and _seed_from_shipped(store, by_key, rows):
        rows = stored_oracles(store, sorted(by_key))
    cached, stored = _usable(rows, settings.max_cpu_time)
    known: dict[RunKey, float] = {}
    tasks = []
    for kh, runs in by_key.items():
        if kh not in cached:
            s, seed, _ = runs[0]
            tasks.append((OracleTask(s, seed, duration, settings), [run for _, _, run in runs]))
            continue
        missing = [run for _, _, run in runs if (kh, run[1], run[2], run[3]) not in stored]
        if missing:  # a known problem reached from another run (a new seed of a fixed reference)
            _copy_rows(store, kh, missing)
        for _, _, run in runs:
            known[(run[1], run[2], run[3])] = cached[kh]
    return tasks, known


# ---------------------------------------------------------------------------- the shipped oracles
# configs/oracles.json (installed as ballbeam_configs/oracles.json): the solved oracles of the
# built-in scenarios and seeds, rows of the ``oracles`` table (data, produced by
# ``python -m ballbeam_eval.oracle solve --scenarios course hardware robust --export PATH``).
# A problem the store has not solved is seeded from the row of the same key hash; a row whose
# key no longer matches (a changed plant, reference, solver or ORACLE_VERSION) is never found
# by its problem and so ignored: the problem is solved again.
SHIPPED_FORMAT = 1


def shipped_path():
    """Where the shipped oracles are (``configs/oracles.json``, ``$BALLBEAM_CONFIGS`` if set)."""
    from ballbeam_configs import config_path

    return config_path("oracles.json")


def shipped_rows(path=None) -> dict[str, list[dict[str, Any]]]:
    """The shipped oracle rows by key hash, only solved rows of this :data:`ORACLE_VERSION` whose
    stored key hashes to their key hash (``{}`` if there is no file)."""
    path = shipped_path() if path is None else path
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except FileNotFoundError:
        return {}
    if not isinstance(data, dict) or data.get("format") != SHIPPED_FORMAT:
        raise ValueError(f"{path}: not a shipped-oracles file of format {SHIPPED_FORMAT}")
    out: dict[str, list[dict[str, Any]]] = {}
    for r in data.get("rows", []):
        if r.get("version") != ORACLE_VERSION or r.get("status") != "solved":
            continue
        if _key_digest(r["key"]) != r["key_hash"]:
            continue  # edited by hand or of another key layout: not trusted
        out.setdefault(r["key_hash"], []).append(r)
    return out


def _key_digest(key_json: str) -> str:
    """The key hash of a stored row's key JSON (the budget it holds is not part of the key)."""
    key = {k: v for k, v in json.loads(key_json).items() if k != "budget"}
    blob = json.dumps(key, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _seed_from_shipped(store: Any, by_key: Mapping[str, list], rows: list[dict[str, Any]]) -> bool:
    """Write the shipped oracles of the problems in ``by_key`` the store has not solved into it,
    for the runs of ``by_key``; True if any."""
    solved = {r["key_hash"] for r in rows if r["status"] == "solved" and r["version"] == ORACLE_VERSION}
    todo = [kh for kh in by_key if kh not in solved]
    if not todo:
        return False
    shipped = shipped_rows()
    new = []
    for kh in todo:
        if kh in shipped:
            src = shipped[kh][0]
            for _, _, (scenario, scenario_hash, seed, duration) in by_key[kh]:
                new.append(
                    {
                        **{c: src[c] for c in _ROW_FIELDS},
                        "scenario": scenario,
                        "scenario_hash": scenario_hash,
                        "seed": int(seed),
                        "duration": float(duration),
                    }
                )
    if new:
        store.put_oracles(new)
    return bool(new)


_ROW_FIELDS = (
    "key_hash",
    "key",
    "version",
    "status",
    "total",
    "tracking",
    "energy",
    "replay_total",
    "replay_status",
    "reference_total",
    "iterations",
    "solve_time",
    "message",
    "created",
)


def export(store: Any, scenarios: list[Any], path, seeds=None, duration=None) -> int:
    """Write the store's solved oracles of ``scenarios`` (their seeds, or ``seeds``) into the
    shipped-oracles file ``path``, replacing the rows of those scenarios and keeping the others;
    returns the number of rows written for them (only problems the store has solved)."""
    wanted: dict[str, list[tuple[str, str, int, float]]] = {}
    for s in scenarios:
        kwargs = s.env_kwargs(duration)
        horizon = float(kwargs.get("duration", 90.0))
        for seed in seeds or s.seeds:
            kh = problem_for(kwargs, seed, warm_start=False).key_hash(OracleSettings())
            wanted.setdefault(kh, []).append((s.name, s.config_hash, seed, horizon))
    solved = {}
    for r in stored_oracles(store, sorted(wanted)):
        if r["status"] == "solved" and r["version"] == ORACLE_VERSION:
            solved[r["key_hash"]] = r
    names = {s.name for s in scenarios}
    try:
        with open(path, encoding="utf-8") as fh:
            old = json.load(fh).get("rows", [])
    except FileNotFoundError:
        old = []
    rows = [r for r in old if r.get("scenario") not in names]
    for kh, runs in wanted.items():
        if kh in solved:
            for scenario, scenario_hash, seed, horizon in runs:
                rows.append(
                    {
                        **{c: solved[kh][c] for c in _ROW_FIELDS},
                        "scenario": scenario,
                        "scenario_hash": scenario_hash,
                        "seed": int(seed),
                        "duration": horizon,
                    }
                )
    rows.sort(key=lambda r: (r["scenario"], r["seed"], r["duration"]))
    doc = {
        "format": SHIPPED_FORMAT,
        "description": (
            "Solved oracles of the built-in scenarios (ballbeam_eval.oracle), rows of the store's "
            "oracles table; produced by 'python -m ballbeam_eval.oracle solve --scenarios course "
            "hardware robust --export configs/oracles.json'. A row whose key no longer matches its "
            "problem is ignored (the problem is solved again)."
        ),
        "rows": rows,
    }
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=1, sort_keys=True)
        fh.write("\n")
    return sum(len(runs) for kh, runs in wanted.items() if kh in solved)


def _usable(rows: list[dict[str, Any]], budget: float) -> tuple[dict[str, float], set[tuple]]:
    """The cached problems an evaluation with ``budget`` takes as they are (``key_hash ->
    reference``, NaN: not converged with at least this budget) and the runs already recorded
    with that outcome ``(key_hash, scenario_hash, seed, duration)``. A solved row of a problem
    wins over a not-converged one; a problem not converged with a smaller budget is left out
    (solved again)."""
    solved = {r["key_hash"] for r in rows if r["status"] == "solved"}
    cached: dict[str, float] = {}
    stored: set[tuple] = set()
    for r in rows:
        kh = r["key_hash"]
        if r["version"] != ORACLE_VERSION or (kh in solved and r["status"] != "solved"):
            continue
        if kh not in solved and _row_budget(r) < budget:
            continue  # not converged with less time than this run gives it: try again
        cached[kh] = _row_reference(r)
        stored.add((kh, r["scenario_hash"], int(r["seed"]), float(r["duration"])))
    return cached, stored


def _copy_rows(store: Any, key_hash: str, runs: list[tuple[str, str, int, float]]) -> None:
    """Record a cached oracle for more runs (the same problem; a solved row if there is one)."""
    src = sorted(store.oracle_rows([key_hash]), key=lambda r: r["status"] != "solved")[0]
    rows = []
    for scenario, scenario_hash, seed, duration in runs:
        rows.append(
            {**src, "scenario": scenario, "scenario_hash": scenario_hash, "seed": seed, "duration": duration}
        )
    store.put_oracles(rows)


# ---------------------------------------------------------------------------- in an evaluation
def _ignore_sigint(parent_pid: int | None = None) -> None:
    import signal

    from ballbeam_env.processes import die_with_parent

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides (it stops the solver on Ctrl-C)
    die_with_parent(parent_pid=parent_pid)  # and never outlives it (issue 14 item 4)


def available() -> bool:
    """True if CasADi (the oracle's solver) can be imported."""
    try:
        _casadi()
    except OracleUnavailable:
        return False
    return True


class OracleJobs:
    """The oracles of an evaluation: planned from the cache, the missing ones solved while the
    runs go on (in one background process when the evaluation runs in parallel, else in this
    process after the runs), stored as they finish.

    Use ``jobs = OracleJobs(store, scenarios, seeds, duration, parallel)``, run the evaluation,
    then ``jobs.collect(store)`` gives ``(scenario_hash, seed, duration) -> reference total`` for
    :func:`ballbeam_eval.leaderboard.aggregate` (NaN: not converged within ``budget`` seconds
    a problem). ``note`` says why there are none, if so. A background solve that overruns its
    budget (by half of it plus 30 s) is stopped with its process; it and the problems still
    queued behind it are not stored (tried again next time).
    """

    def __init__(
        self,
        store: Any,
        scenarios: list[Any],
        seeds: tuple[int, ...] | None,
        duration: float | None,
        parallel: bool,
        settings: OracleSettings = OracleSettings(),
        budget: float = DEFAULT_BUDGET,
    ):
        settings = dataclasses.replace(settings, max_cpu_time=float(budget))
        self.budget = float(budget)
        self.note = ""
        self.tasks: list[tuple[OracleTask, list[tuple[str, str, int, float]]]] = []
        self.known: dict[RunKey, float] = {}
        self.solved: list[OracleResult] = []
        self._executor = None
        self._futures: list = []
        self.tasks, self.known = plan(store, scenarios, seeds, duration, settings)
        if self.tasks and not available():  # the stored and shipped oracles need no solver
            self.note = (
                f"no oracle ratio for {len(self.tasks)} problem(s) that are neither stored nor shipped: "
                "CasADi is not installed (pip install 'ballbeam-env[oracle]')"
            )
            self.tasks = []
            return
        self.tasks.sort(key=lambda t: -(t[0].duration or t[0].scenario.duration))  # the longest first
        if parallel and self.tasks:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            self._executor = ProcessPoolExecutor(
                max_workers=1,
                mp_context=mp.get_context("spawn"),
                initializer=_ignore_sigint,
                initargs=(os.getpid(),),
            )
            from ballbeam_env.processes import sigint_ignored

            with sigint_ignored():  # the solver process starts with Ctrl-C ignored (the parent decides)
                self._futures = [self._executor.submit(solve_task, t) for t, _ in self.tasks]

    def collect(self, store: Any) -> dict[tuple[str, int, float], float]:
        """Wait for (or compute) the missing oracles, store them, return every oracle of the runs."""
        if self._executor is not None:
            try:
                results = self._wait()
            finally:
                self.close()
        else:
            results = [solve_task(t) for t, _ in self.tasks]
        for res, (_, runs) in zip(results, self.tasks, strict=True):
            self.solved.append(res)
            if res.status != "error":
                store_result(store, res, runs)
                ref = res.reference_total if res.status == "solved" else math.nan
                for _, scenario_hash, seed, horizon in runs:
                    self.known[(scenario_hash, seed, horizon)] = ref
        self.note = _note(results, self.budget)
        return dict(self.known)

    def _wait(self) -> list[OracleResult]:
        """The background results, each waited for at most its budget x 1.5 + 30 s (the solves
        run one after the other); after an overrun the rest are errors (not stored)."""
        from concurrent.futures import TimeoutError as FutureTimeout

        results: list[OracleResult] = []
        stopped = False
        for f, (task, _) in zip(self._futures, self.tasks, strict=True):
            if not stopped:
                try:
                    results.append(f.result(timeout=1.5 * self.budget + 30.0))
                    continue
                except FutureTimeout:
                    stopped = True
                    self.close()
            results.append(_stopped(task, self.budget))
        return results

    def close(self) -> None:
        """Stop the background solves (Ctrl-C, an error, an overrun)."""
        ex, self._executor = self._executor, None
        if ex is not None:
            # The solver process and the pool's manager thread, taken before shutdown(), which
            # drops the executor's references to both even with wait=False (so a later
            # shutdown(wait=True) joined nothing, and the solver went on with its problem).
            procs = list((getattr(ex, "_processes", None) or {}).values())
            manager = getattr(ex, "_executor_manager_thread", None)
            ex.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(5.0)
                if p.is_alive():
                    p.kill()
                    p.join(5.0)
            # The solver is gone: the manager thread sees it and ends; join it now, so that the
            # interpreter's exit neither waits for it (it used to wait for the solve in progress,
            # up to its budget, after Ctrl-C) nor races it for its wake-up pipe ("Exception
            # ignored ... Bad file descriptor").
            if manager is not None:
                manager.join(10.0)


def _stopped(task: OracleTask, budget: float) -> OracleResult:
    """The result of a background solve stopped over its budget (an error: not stored)."""
    return _error_result(
        f"stopped: over the budget of {budget:g} s",
        scenario=task.scenario.name,
        seed=task.seed,
        budget=budget,
    )


def _error_result(message: str, solve_time: float = math.nan, **fields) -> OracleResult:
    """An oracle that failed (status ``error``, no values): never stored, never a bound."""
    return OracleResult(
        key_hash="",
        key={},
        status="error",
        total=math.nan,
        tracking=math.nan,
        energy=math.nan,
        replay_total=math.nan,
        replay_status="",
        iterations=0,
        solve_time=solve_time,
        message=message,
        **fields,
    )


def _note(results: list[OracleResult], budget: float) -> str:
    """What the table's reader must know about the oracles just solved ("" if all solved)."""
    notes = []
    slow = [r for r in results if r.status == "not converged"]
    if slow:
        notes.append(
            f"{len(slow)} oracle(s) not converged within the budget of {budget:g} s (no ratio; "
            "precompute with 'python -m ballbeam_eval.oracle solve --scenarios ... --budget 1800'): "
            + ", ".join(f"{r.scenario} s{r.seed}" for r in slow[:6])
        )
    errors = [r for r in results if r.status == "error"]
    if errors:
        notes.append(
            f"{len(errors)} oracle(s) failed: "
            + "; ".join(f"{r.scenario} s{r.seed}: {r.message}" for r in errors[:3])
        )
    return "\n".join(notes)


# ---------------------------------------------------------------------------- the command
def main(argv: list[str] | None = None) -> int:
    """``python -m ballbeam_eval.oracle solve --scenarios hardware --budget 1800 [--db DB]
    [--export PATH] [--fresh]`` (or ``export --scenarios ... [--db DB] PATH``): solve (in this process, one after the other, with progress) the
    oracles of a scenario group that the store does not have yet (nor the shipped file, unless
    ``--fresh``), or has as not converged with a smaller budget, and store them; every later
    evaluation then finds them. ``--export PATH`` then writes the solved ones into a
    shipped-oracles file (``configs/oracles.json``: the rows of these scenarios replaced, the
    others kept; the ``export`` command only that). Returns the exit code (1 if any did not
    converge or failed)."""
    import argparse
    import sys

    from ballbeam_eval.scenarios import resolve_scenarios
    from ballbeam_eval.store import Store

    ap = argparse.ArgumentParser(prog="python -m ballbeam_eval.oracle", description=main.__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--scenarios", nargs="+", default=None, metavar="SCENARIO", help="names, groups or files"
    )
    common.add_argument("--db", default="results/leaderboard.sqlite", metavar="PATH|URL")
    common.add_argument("--seeds", nargs="+", type=int, default=None)
    common.add_argument("--duration", type=float, default=None, help="horizon, s (default: the scenario's)")
    p = sub.add_parser("solve", parents=[common], help="fill the store's oracle cache for scenarios")
    p.add_argument("--budget", type=float, default=1800.0, help="seconds per problem (default 1800)")
    p.add_argument(
        "--export", default=None, metavar="PATH", help="then write the solved oracles into this file"
    )
    p.add_argument("--fresh", action="store_true", help="do not seed the store from the shipped oracles")
    e = sub.add_parser("export", parents=[common], help="write the store's solved oracles of scenarios")
    e.add_argument("path", metavar="PATH", help="the shipped-oracles file (configs/oracles.json)")
    a = ap.parse_args(argv)
    scenarios, seeds = resolve_scenarios(a.scenarios), tuple(a.seeds or ()) or None
    if a.command == "export":
        with Store(a.db, create=False) as store:
            n = export(store, scenarios, a.path, seeds, a.duration)
        print(f"{n} run(s) written to {a.path}", flush=True)
        return 0
    if a.budget <= 0:
        ap.error("--budget must be > 0 seconds")
    settings = OracleSettings(max_cpu_time=a.budget)
    with Store(a.db) as store:
        tasks, known = plan(store, scenarios, seeds, a.duration, settings, use_shipped=not a.fresh)
        print(f"{len(known)} run(s) have their oracle already; {len(tasks)} problem(s) to solve", flush=True)
        bad = 0
        for i, (task, runs) in enumerate(tasks, 1):
            print(f"[{i}/{len(tasks)}] {task.scenario.name} seed {task.seed} ...", end=" ", flush=True)
            res = solve_task(task)
            store_result(store, res, runs)
            bad += res.status != "solved"
            value = f"{res.total:.4f}, replay {res.replay_total:.4f}" if res.status == "solved" else ""
            print(
                f"{res.status} {value} ({res.iterations} it, {res.solve_time:.0f} s; {res.message})",
                flush=True,
            )
        if a.export:
            n = export(store, scenarios, a.export, seeds, a.duration)
            print(f"{n} run(s) written to {a.export}", flush=True)
    print(f"{len(tasks) - bad} solved, {bad} not", file=sys.stderr if bad else sys.stdout)
    return 1 if bad else 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
