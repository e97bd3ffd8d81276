"""Where agents lose to the oracle: the oracle's optimal run beside agents' runs, in time.

``python evaluate.py oracle --scenario sine_hw --agents preview_vc_hw --duration 24 --window 16 24``
solves the oracle of one run (:mod:`ballbeam_eval.oracle`: the whole reference, the exact plant
drawn for the run, the true state), replays its inputs open-loop in the true plant, runs each
agent on the same scenario and seed exactly as ``evaluate.py`` does (behind the safety filter
unless told otherwise), and writes

- a figure (``oracle_<scenario>_<hash>_s<seed>.png``, the hash of the scenario's settings): the voltage, the servo angle and the tracking
  error of every run over a time span, the oracle in black;
- a table (printed as Markdown and written as JSON beside the figure): each run's share of its
  score in consecutive time windows, ``1800 sum (z - z_ref)^2 dt / T`` and ``5 sum u^2 dt / T``
  (the shares add up to the run's tracking and energy costs), and the servo's travel
  ``sum |theta_k+1 - theta_k|`` in each window. Through a servo deadzone the energy of a move is
  about proportional to the angle it travels, so travel is where an agent's extra energy shows.

The oracle is solved afresh (its store cache keeps values, not inputs): seconds for a few seconds
of horizon, minutes for 90 s (``--budget`` caps it). It needs CasADi (``pip install
'ballbeam-env[oracle]'``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["Trace", "agent_trace", "compare", "oracle_trace", "window_table"]


@dataclass
class Trace:
    """One run's samples ``k = 0..N`` (true state) and its score."""

    name: str
    t: NDArray
    z: NDArray  # true ball position, m
    z_ref: NDArray  # m
    theta: NDArray  # true servo angle, rad
    u: NDArray  # input at each sample (u_N = u_N-1), V
    status: str  # "completed", or why the run stopped early
    tracking: float
    energy: float
    safety: float  # the safety cost (10 if the run entered the unsafe zone after 1 s, else 0)
    total: float


def _costs(t, z, z_ref, theta, u, weights, completed: bool) -> dict[str, float]:
    from ballbeam_env.scoring import episode_cost

    return episode_cost(t, z, z_ref, theta, u, weights, completed=completed)


def oracle_trace(scenario_kwargs: dict[str, Any], seed: int, budget: float) -> tuple[Trace, Any]:
    """The oracle's run: its inputs solved for the run of ``scenario_kwargs`` with ``seed`` and
    replayed open-loop in the true plant. Returns the trace (its score is the replay's) and the
    :class:`~ballbeam_eval.oracle.OracleResult`.

    Raises
    ------
    OracleUnavailable
        Without CasADi.
    RuntimeError
        If the solve failed (no inputs).
    """
    from ballbeam_env.params import ScoreParams
    from ballbeam_eval.oracle import OracleSettings, problem_for, replay_states, solve

    prob = problem_for(scenario_kwargs, seed)
    res = solve(prob, OracleSettings(max_cpu_time=float(budget)))
    if res.u is None:
        raise RuntimeError(f"the oracle of this run was not solved: {res.status} ({res.message})")
    X, status = replay_states(prob, res.u)
    n = X.shape[0]
    t = np.arange(n) * prob.dt
    u = np.concatenate((res.u, res.u[-1:]))[:n]
    weights = ScoreParams(**dict(prob.weights))
    cost = _costs(t, X[:, 0], prob.r[:n], X[:, 2], u, weights, status == "completed")
    name = "oracle" if res.status == "solved" else f"oracle ({res.status})"
    trace = Trace(
        name, t, X[:, 0], prob.r[:n], X[:, 2], u, status,
        cost["tracking"], cost["energy"], cost["safety"], cost["total"],
    )  # fmt: skip
    return trace, res


def agent_trace(spec: Any, scenario_kwargs: dict[str, Any], seed: int, safety: bool = True) -> Trace:
    """The run of the agent ``spec`` (an ``--agents`` entry, or its parsed
    :class:`~ballbeam_eval.agent_specs.AgentSpec`) on the scenario with ``seed``, built as
    ``evaluate.py`` builds it; raises :class:`~ballbeam_eval.agent_specs.AgentError` for an
    unknown or unloadable agent."""
    from agents.rollout import run_episode
    from ballbeam_eval.agent_specs import build_agent, env_kwargs_for, parse_agent
    from ballbeam_eval.runner import is_filtered, make_env

    if isinstance(spec, str):
        spec = parse_agent(spec)
    kwargs, loaded = env_kwargs_for(spec, scenario_kwargs)
    env = make_env(kwargs, "sim", {})
    try:
        agent = build_agent(spec, env.unwrapped.config, safety, loaded)
        states: list[NDArray] = []
        ep = run_episode(agent, env, seed=seed, on_sample=lambda info: states.append(info["state"]))
    finally:
        env.close()
    X = np.asarray(states, dtype=float)
    status = "completed" if not ep.terminated else str(ep.info.get("stop_reason") or "stopped early")
    name = spec.name if is_filtered(agent) else f"{spec.name} [no filter]"  # (a preset may refuse it)
    c = ep.cost
    return Trace(
        name, np.asarray(ep.t), X[:, 0], np.asarray(ep.z_ref), X[:, 2], np.asarray(ep.u, dtype=float),
        status, float(c["tracking"]), float(c["energy"]), float(c["safety"]), float(c["total"]),
    )  # fmt: skip


def window_table(
    traces: Sequence[Trace], edges: Sequence[float], horizon: float, weights: Any = None
) -> list[dict[str, Any]]:
    """Each run's share of its score, and its servo travel, in the windows ``[edges[i], edges[i+1])``
    (the last window includes its end): rows ``{"run", "t0", "t1", "tracking", "energy",
    "travel"}``, shares of the run's score over ``horizon`` seconds with the score's ``weights``
    (a :class:`~ballbeam_env.params.ScoreParams`; the course's by default), travel in rad."""
    from ballbeam_env.params import ScoreParams

    w = ScoreParams() if weights is None else weights
    rows = []
    for tr in traces:
        dt = float(tr.t[1] - tr.t[0]) if tr.t.size > 1 else 0.0
        for i, (a, b) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
            last = i == len(edges) - 2
            m = (tr.t >= a) & ((tr.t <= b) if last else (tr.t < b))
            err = tr.z[m] - tr.z_ref[m]
            th = tr.theta[m]
            rows.append(
                {
                    "run": tr.name,
                    "t0": float(a),
                    "t1": float(b),
                    "tracking": float(w.tracking * np.sum(err * err) * dt / horizon),
                    "energy": float(w.energy * np.sum(tr.u[m] ** 2) * dt / horizon),
                    "travel": float(np.sum(np.abs(np.diff(th)))) if th.size > 1 else 0.0,
                }
            )
    return rows


def _markdown(traces: Sequence[Trace], rows: Sequence[dict[str, Any]]) -> str:
    names = [tr.name for tr in traces]
    spans = sorted({(r["t0"], r["t1"]) for r in rows})
    by = {(r["run"], r["t0"]): r for r in rows}
    head = "| window, s | " + " | ".join(f"{n}: tracking / energy / travel (rad)" for n in names) + " |"
    lines = [head, "|---|" + "---:|" * len(names)]
    for a, b in spans:
        cells = [
            f"{by[(n, a)]['tracking']:.4f} / {by[(n, a)]['energy']:.4f} / {by[(n, a)]['travel']:.3f}"
            for n in names
        ]
        lines.append(f"| {a:g}-{b:g} | " + " | ".join(cells) + " |")
    totals = [
        f"**{tr.total:.4f}** = {tr.tracking:.4f} + {tr.energy:.4f}"
        + (f" + {tr.safety:g} (safety)" if tr.safety else "")
        for tr in traces
    ]
    lines.append("| run: total = tracking + energy (+ safety) | " + " | ".join(totals) + " |")
    return "\n".join(lines)


def compare(
    scenario: Any,
    agents: Sequence[str],
    seed: int | None = None,
    duration: float | None = None,
    window: tuple[float, float] | None = None,
    edges: Sequence[float] | None = None,
    budget: float = 600.0,
    safety: bool = True,
    out_dir: str | Path = "plots",
    out: Any = None,
) -> dict[str, Any]:
    """Solve the oracle of one run of ``scenario``, run ``agents`` on it, write the figure and the
    table (module docstring). Returns the JSON written (``"runs"``, ``"windows"``, ``"figure"``).

    Parameters
    ----------
    scenario : Scenario
        From :func:`ballbeam_eval.scenarios.resolve_scenarios`.
    agents : sequence of str
        ``--agents`` entries (presets, ``ppo:PATH``, ``module:callable``).
    seed : int, optional
        Default: the scenario's first seed.
    duration : float, optional
        The horizon, s (default: the scenario's).
    window : (float, float), optional
        The figure's time span, s (default: the whole run).
    edges : sequence of float, optional
        The table's window edges, s, increasing (default: six equal windows).
    budget : float
        CPU seconds for the oracle's solve.
    """
    import sys

    from ballbeam_eval.agent_specs import parse_agent
    from ballbeam_eval.plots import plot_oracle_comparison

    out = sys.stdout if out is None else out
    specs = []  # every agent checked before the solve; each once
    for a in agents:
        spec = parse_agent(a)
        if spec.name not in [o.name for o in specs]:
            specs.append(spec)
    seed = int(scenario.seeds[0] if seed is None else seed)
    kwargs = scenario.env_kwargs(duration)
    horizon = float(kwargs.get("duration", 90.0))
    edges = [float(e) for e in (edges if edges else np.linspace(0.0, horizon, 7))]
    if not all(math.isfinite(e) for e in edges):
        raise ValueError(f"window edges must be finite numbers of seconds: {edges}")
    if len(edges) < 2 or any(b <= a for a, b in zip(edges[:-1], edges[1:], strict=True)):
        raise ValueError(f"window edges must increase: {edges}")
    if edges[0] < 0.0 or edges[-1] > horizon + 1e-9:
        raise ValueError(f"window edges must lie within 0-{horizon:g} s: {edges}")
    if window is not None:
        t0, t1 = (float(v) for v in window)
        if not (math.isfinite(t0) and math.isfinite(t1) and 0.0 <= t0 < t1):
            raise ValueError(f"--window T0 T1 needs finite 0 <= T0 < T1, got {t0:g} {t1:g}")
        if t0 >= horizon:
            raise ValueError(f"--window starts at {t0:g} s, after the run's end ({horizon:g} s)")
        window = (t0, min(t1, horizon))
    print(
        f"oracle of {scenario.name} seed {seed}, {horizon:g} s (budget {budget:g} s) ...",
        file=out,
        flush=True,
    )
    traces = []
    oracle, res = oracle_trace(kwargs, seed, budget)
    print(
        f"  {res.status} in {res.solve_time:.0f} s: {res.total:.4f} (smoothed model), replay {oracle.total:.4f}",
        file=out,
        flush=True,
    )
    traces.append(oracle)
    for spec in specs:
        print(f"{spec.name} ...", file=out, flush=True)
        traces.append(agent_trace(spec, kwargs, seed, safety))
        print(f"  {traces[-1].status}: {traces[-1].total:.4f}", file=out, flush=True)
    from ballbeam_env.config import EnvConfig

    rows = window_table(traces, edges, horizon, EnvConfig.from_kwargs(**kwargs).weights)
    print(_markdown(traces, rows), file=out, flush=True)
    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    stem = f"oracle_{scenario.name}_{scenario.config_hash[:8]}_s{seed}"  # (a user's sine.yaml is not the built-in's)
    fig = plot_oracle_comparison(
        traces,
        folder / f"{stem}.png",
        title=f"{scenario.name} (seed {seed}, {horizon:g} s): the oracle and {len(traces) - 1} agent(s)",
        window=window,
    )
    data = {
        "scenario": scenario.name,
        "seed": seed,
        "duration": horizon,
        "safety_filter": safety,
        "oracle": {
            "status": res.status,
            "model_total": res.total if math.isfinite(res.total) else None,
            "solve_time": res.solve_time if math.isfinite(res.solve_time) else None,
        },
        "runs": [
            {
                k: (v if not isinstance(v, float) or math.isfinite(v) else None)  # strict JSON
                for k, v in asdict(tr).items()
                if k in ("name", "status", "tracking", "energy", "safety", "total")
            }
            for tr in traces
        ],
        "windows": rows,
        "figure": str(fig),
    }
    (folder / f"{stem}.json").write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")
    print(f"figure {fig}, table {folder / (stem + '.json')}", file=out, flush=True)
    if not all(math.isfinite(tr.total) for tr in traces):
        print("(a run that stopped early scores infinity)", file=out)
    return data
