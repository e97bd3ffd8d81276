"""One evaluation run: an agent on a scenario with a seed on a backend, and its trajectory.

:func:`run_episode` is a pure function of its :class:`RunTask` (a fresh env and a fresh agent
every time, the env seeded with the task's seed), so runs give the same numbers in any order
and in any process; :func:`run_tasks` runs many, in parallel when ``jobs > 1``.
"""

from __future__ import annotations

import math
import os
import signal
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ballbeam_eval.agent_specs import LEARNED, AgentError, AgentSpec, build_agent, env_kwargs_for
from ballbeam_eval.scenarios import Scenario

__all__ = [
    "WorkerDied",
    "RunTask",
    "RunResult",
    "RunInterrupted",
    "Workers",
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
    "safe": "sample inside |z| < 0.19 m and |theta| < 60 deg",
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


def _make_env(kwargs: dict[str, Any], backend_name: str, options: Mapping[str, Any]):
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
    """Ctrl-C during a run; ``result`` holds the run up to there (status ``"interrupted"``)."""

    def __init__(self, result: RunResult):
        super().__init__()
        self.result = result


def run_episode(task: RunTask) -> RunResult:
    """Run one episode and record it. Agent and backend failures are recorded, not raised
    (status ``"error"``); Ctrl-C raises :class:`RunInterrupted` with the run so far."""
    from ballbeam_env.backends import BackendError

    start = time.perf_counter()
    cpu_start = time.process_time()
    scenario_kwargs = task.scenario.env_kwargs(task.duration)
    horizon = float(scenario_kwargs.get("duration", 90.0))
    rec: dict[str, list] = {k: [] for k in ("t", "z_ref", "u", "estimate", "measurement", "state", "safe")}
    backend_series: dict[str, list] = {}
    extra: dict[str, Any] = {}
    env = None
    status, reason, cost = "error", None, None
    fatal = False
    interrupted = False
    filtered = task.safety  # until the agent is built: what was asked
    steps = 0

    def record(info: dict[str, Any]) -> None:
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
            backend_series.setdefault(key, []).append(float(value))

    try:
        if task.agent.kind in LEARNED:
            _one_torch_thread()
        kwargs, loaded = env_kwargs_for(task.agent, scenario_kwargs)
        if task.backend == "rig":
            kwargs = _rig_limits(kwargs, task.backend_options)
            extra["u_max"] = kwargs["limits"]["u_max"]
        env = _make_env(kwargs, task.backend, task.backend_options)
        agent = build_agent(task.agent, env.unwrapped.config, task.safety, loaded)
        filtered = _is_filtered(agent)
        obs, info = env.reset(seed=task.seed)
        if hasattr(agent, "reset"):
            agent.reset()
        record(info)
        state = None
        episode_start = np.ones((1,), dtype=bool)
        while True:
            action, state = agent.predict(obs, state=state, episode_start=episode_start, deterministic=True)
            episode_start = np.zeros((1,), dtype=bool)
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            record(info)
            if terminated or truncated:
                break
        cost = dict(info["episode_cost"])
        if terminated:
            status, reason = "failed", info.get("stop_reason", "stopped early")
        else:
            status = "completed"
        stats = getattr(agent, "stats", None)  # the safety filter's interventions
        if isinstance(stats, Mapping):
            extra["safety_filter_stats"] = {
                k: float(v) for k, v in stats.items() if isinstance(v, (int, float))
            }
        for key, value in info.items():  # the backend's run statistics (a rig's deadline misses, ...)
            if key not in _INFO_KEYS and isinstance(value, (int, float, str)):
                extra[key] = value
    except KeyboardInterrupt:
        interrupted = True
        status, reason = "interrupted", f"interrupted (Ctrl-C) after {steps} steps"
    except BackendError as exc:
        reason, fatal = f"backend error: {exc}", True
    except AgentError as exc:
        reason = str(exc)
    except Exception as exc:  # noqa: BLE001 - an agent or env failure must not end the evaluation
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" at {tb[-1].filename.rsplit(os.sep, 1)[-1]}:{tb[-1].lineno}" if tb else ""
        reason = f"{type(exc).__name__}: {exc}{where}"
    finally:
        if env is not None:
            try:
                env.close()
            except Exception as exc:  # noqa: BLE001 - closing must not hide the run's result
                extra["close_error"] = f"{type(exc).__name__}: {exc}"
    if cost is None:
        partial = {"tracking": math.nan, "energy": math.nan, "safety": math.nan}
        if env is not None and steps:
            try:
                partial = env.unwrapped.episode_cost(completed=False)
            except Exception:  # noqa: BLE001
                pass
        cost = {**partial, "total": math.inf}
    extra["cpu_time"] = time.process_time() - cpu_start  # this process's CPU seconds for the run
    traj = _trajectory(rec, backend_series)
    dt = float(env.unwrapped.config.dt) if env is not None else 0.01
    result = RunResult(
        task=task,
        status=status,
        stop_reason=reason,
        tracking=float(cost["tracking"]),
        energy=float(cost["energy"]),
        safety=float(cost["safety"]),
        total=float(cost["total"]),
        duration=horizon,
        sim_time=steps * dt,
        steps=steps,
        wall_time=time.perf_counter() - start,
        trajectory=traj,
        extra=extra,
        fatal=fatal,
        safety_filter=filtered,
    )
    if interrupted:
        raise RunInterrupted(result)
    if task.plot_dir and steps:
        from ballbeam_eval import plots

        try:
            result.plots.append(str(plots.plot_run(result_view(result), task.plot_dir)))
            if task.animate:
                result.plots.append(str(plots.animate_run(result_view(result), task.plot_dir, kwargs)))
        except Exception as exc:  # noqa: BLE001 - a failed figure must not lose the run
            result.extra["plot_error"] = f"{type(exc).__name__}: {exc}"
    return result


def _is_filtered(agent: Any) -> bool:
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
    u = np.asarray(rec["u"], dtype=float)
    # info["voltage"] at sample k is the input applied over [t_{k-1}, t_k]: shift it to the
    # sample where it was computed, and hold the last one (the score's convention).
    u = np.concatenate((u[1:], u[-1:])) if n > 1 else u
    out = {
        "t": np.asarray(rec["t"], dtype=float),
        "z_ref": np.asarray(rec["z_ref"], dtype=float),
        "u": u,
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
        "status": result.status,
        "stop_reason": result.stop_reason,
        "tracking": result.tracking,
        "energy": result.energy,
        "safety": result.safety,
        "total": result.total,
        "duration": result.duration,
        "trajectory": result.trajectory,
    }


# ---------------------------------------------------------------------------- many runs
def _worker_init() -> None:
    # The parent handles Ctrl-C: it keeps finished runs and stops the workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one thread per worker for torch policies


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


# Imported once by the fork server (a missing one is skipped); torch is left out on purpose.
_PRELOAD = [
    "__main__",
    "gymnasium",
    "ballbeam_env",
    "agents",
    "agents.classical",
    "agents.safety",
    "ballbeam_eval.runner",
    "ballbeam_eval.plots",
    "matplotlib.pyplot",
]


def _pool_context():
    import multiprocessing as mp

    methods = mp.get_all_start_methods()
    if "forkserver" not in methods:
        return mp.get_context("spawn")
    # forkserver: workers start from a clean process (no torch threads or open files inherited),
    # forked from a server that has imported the env, the agents and matplotlib once (not torch).
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(_PRELOAD)
    return ctx


class WorkerDied(RuntimeError):
    """A worker process ended without a result (killed, out of memory, a crash in native code)."""


class Workers:
    """Runs functions over items, in this process (``jobs == 1``) or in a pool of processes.

    Use as a context manager; leaving it stops the workers, also on an exception
    (``KeyboardInterrupt`` included). Functions and items must be picklable. A worker that dies
    raises :class:`WorkerDied` from :meth:`imap_unordered` (a plain ``multiprocessing.Pool`` would
    wait for its result forever).
    """

    def __init__(self, jobs: int = 1):
        self.jobs = max(1, int(jobs))
        self._executor: ProcessPoolExecutor | None = None

    def __enter__(self) -> Workers:
        return self

    def imap_unordered(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> Iterator[Any]:
        """Yield ``fn(item)`` for every item as each finishes (in any order when ``jobs > 1``)."""
        if self.jobs <= 1 or len(items) <= 1:
            for item in items:
                yield fn(item)
            return
        if self._executor is None:
            self._executor = ProcessPoolExecutor(
                max_workers=self.jobs, mp_context=_pool_context(), initializer=_worker_init
            )
        futures = [self._executor.submit(fn, item) for item in items]
        try:
            for future in as_completed(futures):
                yield future.result()
        except BrokenProcessPool:
            raise WorkerDied(
                "a worker process died without finishing its run (killed, out of memory, or a crash in "
                "native code)"
            ) from None
        finally:
            for future in futures:
                future.cancel()

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        ex, self._executor = self._executor, None
        if ex is None:
            return
        # Every result wanted has been consumed, or the caller gave up: stop the workers now,
        # runs in progress included (they ignore SIGINT; the parent decides).
        procs = list((getattr(ex, "_processes", None) or {}).values())
        ex.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5)


def run_tasks(tasks: Sequence[RunTask], jobs: int = 1) -> Iterator[RunResult]:
    """Run ``tasks``, yielding results as they finish (in any order when ``jobs > 1``).

    With ``jobs == 1`` the runs execute in this process, one after the other. On
    ``KeyboardInterrupt`` the workers are terminated and the exception propagates; every
    result yielded before it is complete.
    """
    with Workers(jobs) as workers:
        yield from workers.imap_unordered(run_episode, tasks)
