"""One evaluation run: an agent on a scenario with a seed on a backend, and its trajectory.

:func:`run_episode` is a pure function of its :class:`RunTask` (a fresh env and a fresh agent
every time, the env seeded with the task's seed), so runs give the same numbers in any order
and in any process; :func:`run_tasks` runs many, in parallel when ``jobs > 1``.
"""

from __future__ import annotations

import math
import os
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ballbeam_eval.agent_specs import LEARNED, AgentError, AgentSpec, _jsonable, build_agent, env_kwargs_for
from ballbeam_eval.scenarios import Scenario
from ballbeam_eval.workers import WorkerDied, Workers

__all__ = [
    "WorkerDied",
    "RunTask",
    "RunResult",
    "RunInterrupted",
    "Workers",
    "error_result",
    "is_filtered",
    "make_env",
    "outcome",
    "run_episode",
    "run_tasks",
    "TRAJECTORY_KEYS",
]

TRAJECTORY_KEYS = {
    "t": "sample times t_k = k dt, s, shape (n + 1,)",
    "z_ref": "reference z_ref(t_k), m",
    "u": "voltage applied from t_k (after the safety filter and saturation), V; u[n] = u[n-1]",
    "estimate": "EKF estimate [z, dz, theta, dtheta] at t_k",
    "measurement": "measured [z, theta] at t_k (m, rad)",
    "state": "true state [z, dz, theta, dtheta] at t_k (simulator only)",
    "safe": "sample inside the safe region: |z| < weights.z_unsafe and |theta| < weights.theta_unsafe",
}


@dataclass(frozen=True)
class RunTask:
    """Everything that decides one run."""

    index: int
    agent: AgentSpec
    scenario: Scenario
    seed: int
    backend: str = "sim"
    backend_options: Mapping[str, Any] = field(default_factory=dict)
    safety: bool = True
    duration: float | None = None  # overrides the scenario's horizon, s
    plot_dir: str | None = None  # write the run's figure here (in the worker)
    animate: bool = False  # and its GIF


@dataclass
class RunResult:
    """The outcome of one run: its scores, status, and the trajectory arrays."""

    task: RunTask
    status: str  # "completed", "failed" (stopped early: total = inf) or "error"
    stop_reason: str | None
    tracking: float
    energy: float
    safety: float
    total: float
    duration: float  # horizon asked for, s
    sim_time: float  # time reached, s
    steps: int
    wall_time: float  # s
    trajectory: dict[str, np.ndarray] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    plots: list[str] = field(default_factory=list)
    fatal: bool = False  # the backend cannot go on (a rig stopped answering): stop the evaluation
    safety_filter: bool = True  # the agent ran behind the CBF safety filter (a preset may refuse it)


def make_env(kwargs: dict[str, Any], backend_name: str, options: Mapping[str, Any]):
    """``BallBeam-v0`` with the settings ``kwargs`` on the backend ``backend_name`` (``"sim"`` or
    ``"rig"`` with its ``options``), as every run of the evaluation gets it."""
    import gymnasium as gym

    import ballbeam_env  # noqa: F401 - registers BallBeam-v0
    from ballbeam_env.backends import make_backend
    from ballbeam_env.config import EnvConfig

    cfg = EnvConfig.from_kwargs(**kwargs)
    backend = make_backend(backend_name, cfg, **dict(options))
    env = gym.make(
        "BallBeam-v0", backend=backend, max_episode_steps=cfg.n_steps, disable_env_checker=True, **kwargs
    )
    return env


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) during a run; ``result`` holds the run up to there (status ``"interrupted"``)."""

    def __init__(self, result: RunResult):
        super().__init__()
        self.result = result


class _Recording:
    """What one run has seen so far: the samples, the backend's series, the outcome."""

    def __init__(self, task: RunTask):
        self.task = task
        self.start = time.perf_counter()
        self.cpu_start = time.process_time()
        scenario_kwargs = task.scenario.env_kwargs(task.duration)
        self.scenario_kwargs = scenario_kwargs
        self.horizon = float(scenario_kwargs.get("duration", 90.0))
        self.kwargs: dict[str, Any] = dict(scenario_kwargs)
        self.rec: dict[str, list] = {
            k: [] for k in ("t", "z_ref", "u", "estimate", "measurement", "state", "safe")
        }
        self.backend_series: dict[str, list] = {}
        self.extra: dict[str, Any] = {}
        self.env: Any = None
        self.status, self.reason = "error", None
        self.cost: dict[str, float] | None = None
        self.fatal = False
        self.filtered = task.safety  # until the agent is built: what was asked

    @property
    def steps(self) -> int:
        return max(len(self.rec["t"]) - 1, 0)

    def record(self, info: dict[str, Any]) -> None:
        rec = self.rec
        rec["t"].append(info["time"])
        rec["z_ref"].append(info["reference"])
        rec["u"].append(info["voltage"])
        rec["estimate"].append(np.asarray(info["estimate"], dtype=float))
        rec["measurement"].append(np.asarray(info["measurement"], dtype=float))
        if "state" in info:
            rec["state"].append(np.asarray(info["state"], dtype=float))
        rec["safe"].append(bool(info["safe"]))
        for key, value in info.items():
            if key in _INFO_KEYS or isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            self.backend_series.setdefault(key, []).append(float(value))


def run_episode(task: RunTask) -> RunResult:
    """Run one episode and record it.

    Whatever the agent or the backend does (raises, returns a bad action, calls ``sys.exit``),
    the run ends with a result: status ``"error"`` and the reason (with the step) in
    ``stop_reason``. Ctrl-C, or a rig stopped by SIGINT/SIGTERM, raises :class:`RunInterrupted`
    with the run so far (status ``"interrupted"``).
    """
    run = _Recording(task)
    interrupted = False
    try:
        _play(run)
    except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM (the CLI's handler), a rig's RigInterrupted
        interrupted = True
        run.status, run.reason = "interrupted", f"interrupted after {run.steps} steps ({exc or 'Ctrl-C'})"
    except BaseException as exc:  # noqa: BLE001 - the run's failure is recorded, the evaluation goes on
        interrupted = _failed(run, exc)
    finally:
        _close_env(run)
    result = _result(run)
    if interrupted:
        raise RunInterrupted(result)
    if task.plot_dir and run.steps:
        _plot(result, run.kwargs)
    return result


def _play(run: _Recording) -> None:
    """Build the env and the agent, run the episode, keep its score and statistics."""
    from agents.rollout import run_episode as play_episode

    task = run.task
    if task.agent.kind in LEARNED:
        _one_torch_thread()
    kwargs, loaded = env_kwargs_for(task.agent, run.scenario_kwargs)
    if task.backend == "rig":
        kwargs = _rig_limits(kwargs, task.backend_options)
        run.extra["u_max"] = kwargs["limits"]["u_max"]
    run.kwargs = kwargs
    run.env = make_env(kwargs, task.backend, task.backend_options)
    agent = build_agent(task.agent, run.env.unwrapped.config, task.safety, loaded)
    run.filtered = is_filtered(agent)
    episode = play_episode(agent, run.env, seed=task.seed, on_sample=run.record)
    run.cost = dict(episode.cost)
    if episode.terminated:
        run.status, run.reason = "failed", episode.stop_reason
    else:
        run.status = "completed"
    if run.filtered:  # the filter's settings: a preset's or a factory's own, not only the default
        run.extra["safety_filter_config"] = _jsonable(agent.config)
    stats = getattr(agent, "stats", None)  # the safety filter's interventions
    if isinstance(stats, Mapping):
        run.extra["safety_filter_stats"] = {
            k: float(v) for k, v in stats.items() if isinstance(v, (int, float))
        }
    for key, value in episode.info.items():  # the backend's run statistics (a rig's deadline misses, ...)
        if key not in _INFO_KEYS and isinstance(value, (int, float, str)):
            run.extra[key] = value


def _failed(run: _Recording, exc: BaseException) -> bool:
    """Record why the run failed; True if it was a rig stopped by a signal (an interrupt)."""
    from agents.rollout import BadAction
    from ballbeam_env.backends import BackendError

    if isinstance(exc, BackendError) and getattr(exc, "reason", None) == "signal":
        run.status, run.reason = "interrupted", str(exc)  # SIGINT/SIGTERM on a rig: 0 V written
        return True
    if isinstance(exc, BadAction):
        run.reason = f"the agent returned a bad action: {exc}"
        value = repr(exc.value)
        run.extra["bad_action"] = {
            "step": exc.step,
            "value": value if len(value) <= 200 else value[:197] + "...",
        }
    elif isinstance(exc, BackendError):
        run.reason, run.fatal = f"backend error: {exc}", True
    elif isinstance(exc, AgentError):
        run.reason = str(exc)
    elif isinstance(exc, SystemExit):
        run.reason = f"the agent called sys.exit({exc.code!r}) at step {run.steps}"
    else:
        run.reason = f"{type(exc).__name__}: {exc}{_where(exc)} at step {run.steps}"
    if isinstance(exc, Exception) and not isinstance(exc, (BadAction, BackendError, AgentError)):
        run.extra["exception"] = type(exc).__name__
    return False


def _where(exc: BaseException) -> str:
    tb = traceback.extract_tb(exc.__traceback__)
    return f" ({tb[-1].filename.rsplit(os.sep, 1)[-1]}:{tb[-1].lineno})" if tb else ""


def _close_env(run: _Recording) -> None:
    if run.env is None:
        return
    try:
        run.env.close()
    except Exception as exc:  # noqa: BLE001 - closing must not hide the run's result
        run.extra["close_error"] = f"{type(exc).__name__}: {exc}"


def _result(run: _Recording) -> RunResult:
    cost = run.cost
    if cost is None:
        partial = {"tracking": math.nan, "energy": math.nan, "safety": math.nan}
        if run.env is not None and run.steps:
            try:
                partial = run.env.unwrapped.episode_cost(completed=False)
            except Exception:  # noqa: BLE001
                pass
        cost = {**partial, "total": math.inf}
    run.extra["cpu_time"] = time.process_time() - run.cpu_start  # this process's CPU seconds for the run
    dt = float(run.env.unwrapped.config.dt) if run.env is not None else 0.01
    return RunResult(
        task=run.task,
        status=run.status,
        stop_reason=run.reason,
        tracking=float(cost["tracking"]),
        energy=float(cost["energy"]),
        safety=float(cost["safety"]),
        total=float(cost["total"]),
        duration=run.horizon,
        sim_time=run.steps * dt,
        steps=run.steps,
        wall_time=time.perf_counter() - run.start,
        trajectory=_trajectory(run.rec, run.backend_series),
        extra=run.extra,
        fatal=run.fatal,
        safety_filter=run.filtered,
    )


def _plot(result: RunResult, env_kwargs: Mapping[str, Any]) -> None:
    from ballbeam_eval import plots

    try:
        result.plots.append(str(plots.plot_run(result_view(result), result.task.plot_dir)))
        if result.task.animate:
            result.plots.append(str(plots.animate_run(result_view(result), result.task.plot_dir, env_kwargs)))
    except Exception as exc:  # noqa: BLE001 - a failed figure must not lose the run
        result.extra["plot_error"] = f"{type(exc).__name__}: {exc}"


def error_result(task: RunTask, message: str) -> RunResult:
    """The result of a run that produced none (its worker died): status ``"error"``."""
    nan = math.nan
    return RunResult(
        task=task,
        status="error",
        stop_reason=message,
        tracking=nan,
        energy=nan,
        safety=nan,
        total=math.inf,
        duration=float(task.scenario.env_kwargs(task.duration).get("duration", 90.0)),
        sim_time=0.0,
        steps=0,
        wall_time=0.0,
        safety_filter=task.safety,
    )


def is_filtered(agent: Any) -> bool:
    """Whether ``agent`` runs behind the CBF safety filter (a preset may refuse it)."""
    try:
        from agents.safety import SafetyFilter
    except ImportError:
        return False
    return isinstance(agent, SafetyFilter)


def _rig_limits(kwargs: dict[str, Any], options: Mapping[str, Any]) -> dict[str, Any]:
    """On a rig, the env's voltage limit is the rig's (lower) one, so that the agent's context and
    the score agree with what the rig applies."""
    from ballbeam_env.backends import parse_rig_spec
    from ballbeam_env.backends.rig import RigConfig
    from ballbeam_env.params import LimitParams

    limits = dict(kwargs.get("limits") or {})
    spec_options = parse_rig_spec(options["rig"])[1] if isinstance(options.get("rig"), str) else {}
    rig_max = float(options.get("u_max", spec_options.get("u_max", RigConfig.u_max)))
    limits["u_max"] = min(float(limits.get("u_max", LimitParams.u_max)), rig_max)
    return {**kwargs, "limits": limits}


_INFO_KEYS = {
    "time",
    "reference",
    "voltage",
    "estimate",
    "measurement",
    "state",
    "safe",
    "episode_cost",
    "stop_reason",
}


def _trajectory(rec: dict[str, list], backend_series: dict[str, list]) -> dict[str, np.ndarray]:
    n = len(rec["t"])
    if n == 0:
        return {}
    from agents.rollout import inputs_at_samples

    out = {
        "t": np.asarray(rec["t"], dtype=float),
        "z_ref": np.asarray(rec["z_ref"], dtype=float),
        "u": inputs_at_samples(rec["u"]),
        "estimate": np.asarray(rec["estimate"], dtype=float).reshape(n, -1),
        "measurement": np.asarray(rec["measurement"], dtype=float).reshape(n, -1),
        "safe": np.asarray(rec["safe"], dtype=bool),
    }
    if len(rec["state"]) == n:
        out["state"] = np.asarray(rec["state"], dtype=float).reshape(n, 4)
    for key, values in backend_series.items():
        if len(values) == n:
            out[f"backend_{key}"] = np.asarray(values, dtype=float)
    return out


def result_view(result: RunResult) -> dict[str, Any]:
    """The fields a figure needs, in the form the store gives back (see :mod:`ballbeam_eval.plots`)."""
    t = result.task
    return {
        "agent": t.agent.name,
        "scenario": t.scenario.name,
        "seed": t.seed,
        "backend": t.backend,
        "safety_filter": result.safety_filter,
        **outcome(result),
        "trajectory": result.trajectory,
    }


OUTCOME_FIELDS = ("status", "stop_reason", "tracking", "energy", "safety", "total", "duration")


def outcome(result: RunResult) -> dict[str, Any]:
    """How a run ended and what it scored (:data:`OUTCOME_FIELDS`), as the store and the figures name them."""
    return {name: getattr(result, name) for name in OUTCOME_FIELDS}


# ---------------------------------------------------------------------------- many runs
def _one_torch_thread() -> None:
    """Run torch policies on one thread, in workers and in this process alike: the workers
    already use every core, and a different thread count may sum a layer in another order,
    which would make ``--jobs 1`` and ``--jobs N`` differ in the last bits and then more."""
    try:
        import torch

        if torch.get_num_threads() != 1:
            torch.set_num_threads(1)
    except Exception:  # noqa: BLE001 - torch is optional
        pass


def run_tasks(tasks: Sequence[RunTask], jobs: int = 1) -> Iterator[RunResult]:
    """Run ``tasks``, yielding results as they finish (in any order when ``jobs > 1``).

    With ``jobs >= 1`` the runs execute in that many worker processes, where a run that kills
    its worker is an error result and a new worker takes over; with ``jobs == 0``, in this
    process, one after the other (an agent that ends the process ends the caller). On ``KeyboardInterrupt`` the workers are stopped and the exception propagates;
    every result yielded before it is complete.
    """
    with Workers(jobs) as workers:
        yield from workers.imap_unordered(run_episode, tasks, on_death=error_result)
