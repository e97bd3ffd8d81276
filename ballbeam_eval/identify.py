"""Identification of hardware-like plants: fit the plant's physical parameters to rig results.

The ``_hw`` scenarios are the plant that agents meant for the rig are tuned and judged on. Their
parameters are fitted here, by simulation, to the only hardware data the project has: the report's
Table V (its PID-LQR and FL controllers, Table IV gains, on the course's BB01/SRV02 rig), or to a
lab's own rig runs (their CSV logs, :func:`targets_from_logs`).

The fitted parameters (:data:`SPACE`, each with the physically plausible range it is searched in):

============== ======= =================================================================
name           unit    effect (where it acts)
============== ======= =================================================================
mu_s, mu_r     --      static / rolling friction of the ball, eqs. (17)-(18) (plant)
u_deadzone     V       servo motor deadzone (:func:`ballbeam_env.dynamics.deadzone`)
K_scale        --      true servo gain / model's K (``randomize.K_scale``; EKF and agents keep K)
tau_scale      --      true servo time constant / model's tau (``randomize.tau_scale``)
theta_offset   rad     the beam is level at servo angle -theta_offset (plant option)
z_std          m       ball-sensor noise std, rising to sqrt(5) times it at the servo end
                       (the ratio of the report's eq. 16 variances)
delay          steps   input delay, 10 ms steps (``hardware.input_delay_steps``)
============== ======= =================================================================

The fit is a maximum a posteriori least-squares fit: the residuals are the log ratios of the
simulated to the measured tracking and energy costs (each over ``sigma`` = 10 %, the spread of
repeated rig runs assumed) and weak Gaussian priors around the nominal values (:class:`Bound`);
Optuna's seeded TPE sampler searches the box. Every trial is simulated with the same seeds
(common random numbers) and written to a JSON-lines file as it runs.

Commands (``python -m ballbeam_eval.identify``)::

    fit-report   fit to Table V (one number held out) and write the fitted model
    ship         write a fitted model into the shipped ``_hw`` scenarios
    check        the report's controllers on scenarios against Table V
    calibrate    fit to a rig's runs (its CSV logs) and write a scenario of the station
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ballbeam_env.params import ConfigError
from ballbeam_env.scoring import episode_cost
from ballbeam_eval.scenarios import Scenario, load_scenario, scenario_dir

__all__ = [
    "TABLE_V",
    "EVALUATION_TRAJECTORY",
    "SPACE",
    "Bound",
    "HardwareModel",
    "Run",
    "apply_model",
    "simulate",
    "residuals",
    "fit",
    "targets_from_logs",
    "scenario_yaml",
    "main",
]

# The report's Table V: (tracking cost, energy cost) of its controllers on the rig.
TABLE_V: dict[tuple[str, str], tuple[float, float]] = {
    ("pid_lqr_hw", "sine_hw"): (0.81, 1.15),
    ("pid_lqr_hw", "square_hw"): (4.05, 1.95),
    ("fl_hw", "sine_hw"): (1.44, 1.22),
    ("fl_hw", "square_hw"): (5.25, 1.84),
}
# Table V's evaluation-trajectory totals (the trajectory itself is unknown): an extra check only.
EVALUATION_TRAJECTORY = {"pid_lqr_hw": 1.36, "fl_hw": 2.16}
# The number held out of the Table V fit (agent, scenario, "tracking" | "energy").
HELD_OUT = ("fl_hw", "square_hw", "energy")

SIGMA = 0.10  # relative spread of a rig's cost between runs assumed by the fit
NOISE_RATIO = math.sqrt(5.0) - 1.0  # extra servo-end noise std / base std (eq. 16: 5x the variance)


@dataclass(frozen=True)
class Bound:
    """A fitted parameter: search range, prior mean and prior std (the MAP fit's weak prior)."""

    lo: float
    hi: float
    prior: float
    prior_sd: float
    unit: str
    why: str
    integer: bool = False


SPACE: dict[str, Bound] = {
    "mu_s": Bound(0.0, 0.4, 0.15, 0.15, "", "report tuned 0.15 on the rig; steel ball on a steel rail"),
    "mu_r": Bound(0.0, 0.25, 0.10, 0.10, "", "report tuned 0.10; at most about the static value"),
    "u_deadzone": Bound(0.0, 0.8, 0.2, 0.3, "V", "SRV02 motor and gear friction: 0.1-0.5 V to start"),
    "K_scale": Bound(0.7, 1.3, 1.0, 0.15, "", "datasheet K = 1.5 rad/(s V) +-30 % with the beam's load"),
    "tau_scale": Bound(0.5, 2.0, 1.0, 0.5, "", "tau = 25 ms from the datasheet; inertia of the beam"),
    "theta_offset": Bound(-0.052, 0.052, 0.0, 0.035, "rad", "encoder zero vs level beam: +-3 deg"),
    "z_std": Bound(0.0005, 0.006, 0.002, 0.002, "m", "BB01 resistive strip: about 1-5 mm"),
    "delay": Bound(0, 3, 1, 1.0, "steps", "QUARC/Simulink I/O and amplifier: 0-30 ms", integer=True),
}


@dataclass(frozen=True)
class HardwareModel:
    """One point of :data:`SPACE`: the hardware-like plant's physical parameters."""

    mu_s: float = 0.15  # static friction coefficient (eq. 17)
    mu_r: float = 0.10  # rolling friction coefficient (eq. 18)
    u_deadzone: float = 0.0  # servo motor deadzone, V
    K_scale: float = 1.0  # true servo gain / model's K
    tau_scale: float = 1.0  # true servo time constant / model's tau
    theta_offset: float = 0.0  # the beam is level at servo angle -theta_offset, rad
    z_std: float = 0.001  # ball-sensor noise std away from the servo end, m
    delay: int = 1  # input delay, 10 ms steps

    def __post_init__(self) -> None:
        for name, b in SPACE.items():
            v = getattr(self, name)
            if b.integer and (isinstance(v, bool) or not isinstance(v, (int, np.integer))):
                raise ConfigError(f"model.{name} must be an integer, got {v!r}")
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ConfigError(f"model.{name} must be a number, got {v!r}")
            if not (b.lo <= v <= b.hi):
                raise ConfigError(f"model.{name} = {v!r} is out of range; allowed [{b.lo}, {b.hi}]")

    def env_overrides(self) -> dict[str, dict[str, Any]]:
        """The scenario sections this model sets (merged into a scenario by :func:`apply_model`)."""
        return {
            "plant_params": {
                "mu_s": self.mu_s,
                "mu_r": self.mu_r,
                "u_deadzone": self.u_deadzone,
                "theta_offset": self.theta_offset,
            },
            "randomize": {"K_scale": self.K_scale, "tau_scale": self.tau_scale},
            "hardware": {
                "z_std": self.z_std,
                "z_std_servo_end": self.z_std * NOISE_RATIO,
                "encoder_counts": 4096,
                "input_delay_steps": int(self.delay),
            },
        }

    def rounded(self) -> HardwareModel:
        """The model with its values rounded to what a scenario file carries (3 significant digits)."""
        vals = {n: float(f"{getattr(self, n):.3g}") for n in SPACE if not SPACE[n].integer}
        return dataclasses.replace(self, **vals)


@dataclass(frozen=True)
class Run:
    """One rig run to reproduce: an agent preset on a scenario, and its measured costs."""

    agent: str
    scenario: Scenario
    tracking: float
    energy: float


def apply_model(env: Mapping[str, Any], model: HardwareModel) -> dict[str, Any]:
    """A scenario's env keywords with the model's plant (other keys of the sections kept)."""
    kw = json.loads(json.dumps(dict(env)))
    kw["plant"] = "friction"
    for section, values in model.env_overrides().items():
        kw[section] = {**kw.get(section, {}), **values}
    if "x0" in kw:
        kw["x0"] = tuple(kw["x0"])
    return kw


def simulate(
    model: HardwareModel, runs: Sequence[Run], seeds: Sequence[int] = (0,), duration: float | None = None
) -> list[tuple[float, float]]:
    """Mean (tracking, energy) over ``seeds`` of each run's agent on its scenario with ``model``.

    A run that stops early counts as infinite.
    """
    import gymnasium as gym

    import agents
    import ballbeam_env  # noqa: F401  (registers BallBeam-v0)
    from agents.rollout import run_episode

    out = []
    for run in runs:
        kw = apply_model(run.scenario.env_kwargs(duration), model)
        costs = []
        for seed in seeds:
            env = gym.make("BallBeam-v0", **kw)
            agent = agents.make(run.agent, context=agents.AgentContext.from_env_config(env.unwrapped.config))
            ep = run_episode(agent, env, seed=int(seed))
            env.close()
            c = ep.cost
            costs.append((math.inf, math.inf) if ep.terminated else (c["tracking"], c["energy"]))
        out.append(tuple(float(v) for v in np.mean(costs, axis=0)))
    return out


def residuals(
    model: HardwareModel,
    sim: Sequence[tuple[float, float]],
    runs: Sequence[Run],
    held_out: Iterable[tuple[str, str, str]] = (),
    free: Iterable[str] = tuple(SPACE),
) -> np.ndarray:
    """Data residuals log(sim / measured) / SIGMA (held-out numbers left out) and prior residuals."""
    skip = set(held_out)
    r = []
    for run, (tr, en) in zip(runs, sim, strict=True):
        for key, s, m in (("tracking", tr, run.tracking), ("energy", en, run.energy)):
            if (run.agent, run.scenario.name, key) in skip:
                continue
            r.append(math.log(max(s, 1e-9) / m) / SIGMA if math.isfinite(s) else 1e3)
    for name in free:
        b = SPACE[name]
        r.append((getattr(model, name) - b.prior) / b.prior_sd)
    return np.asarray(r)


def fit(
    runs: Sequence[Run],
    held_out: Iterable[tuple[str, str, str]] = (),
    free: Sequence[str] = tuple(SPACE),
    fixed: Mapping[str, Any] | None = None,
    trials: int = 200,
    timeout: float | None = None,
    seeds: Sequence[int] = (0,),
    seed: int = 0,
    log: str | os.PathLike[str] | None = None,
    duration: float | None = None,
) -> tuple[HardwareModel, float]:
    """MAP fit of the ``free`` parameters of :data:`SPACE` to ``runs``; returns (model, cost).

    ``cost`` is the sum of squared :func:`residuals`. Optuna's TPE sampler, seeded with ``seed``,
    runs at most ``trials`` trials (and at most ``timeout`` seconds); each trial is appended to the
    JSON-lines file ``log`` as it ends.
    """
    import optuna

    held_out = tuple(held_out)
    unknown = sorted(set(free) - set(SPACE))
    if unknown:
        raise ConfigError(f"unknown fitted parameter(s) {unknown}; allowed: {sorted(SPACE)}")
    base = HardwareModel(**dict(fixed or {}))
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = optuna.samplers.TPESampler(seed=seed, multivariate=True, n_startup_trials=min(20, trials))
    study = optuna.create_study(sampler=sampler)
    study.enqueue_trial({n: SPACE[n].prior for n in free})  # the nominal plant first
    sink = open(log, "a") if log is not None else None  # noqa: SIM115 - closed below

    def objective(trial: Any) -> float:
        vals = {}
        for n in free:
            b = SPACE[n]
            vals[n] = (
                trial.suggest_int(n, int(b.lo), int(b.hi))
                if b.integer
                else trial.suggest_float(n, b.lo, b.hi)
            )
        model = dataclasses.replace(base, **vals)
        sim = simulate(model, runs, seeds, duration)
        cost = float(np.sum(residuals(model, sim, runs, held_out, free) ** 2))
        if sink is not None:
            sink.write(json.dumps({"trial": trial.number, "params": vals, "sim": sim, "cost": cost}) + "\n")
            sink.flush()
        return cost

    try:
        study.optimize(objective, n_trials=trials, timeout=timeout)
    finally:
        if sink is not None:
            sink.close()
    return dataclasses.replace(base, **study.best_params), float(study.best_value)


# ---------------------------------------------------------------------- rig logs
def targets_from_logs(
    entries: Sequence[tuple[str, str, str | os.PathLike[str]]],
    scenarios: Callable[[str], Scenario] | None = None,
) -> list[Run]:
    """Runs to fit from rig logs: ``(agent, scenario, log path)`` triples.

    Each log is a rig backend's run log (columns ``phase,k,t,lateness,round_trip,z,theta,u_cmd,
    u_sent,miss``; rows of phase ``reset`` are the start-pose move and are skipped). Its costs are
    the course score of the measured ``z`` against the scenario's reference at the logged times and
    of the voltages sent (the last sample counting the one before it, as the env does). The
    returned runs' scenarios take the log's start state and length, so the simulation repeats them.
    """
    from ballbeam_env.references import make_reference

    get = scenarios or _scenario
    out = []
    for agent, name, path in entries:
        header, rows = _read_log(path)
        rows = [r for r in rows if r["phase"] != "reset"]
        if len(rows) < 3:
            raise ConfigError(f"{path}: fewer than 3 samples in the run")
        sc = get(name)
        t = np.array([r["t"] for r in rows]) - rows[0]["t"]
        dt = float(header.get("dt", sc.env.get("dt", 0.01)))
        t = np.round(t / dt) * dt  # the tick times (the log has the sampling times)
        kw = sc.env_kwargs()
        ref = make_reference(
            kw["reference"], np.random.default_rng(0), float(t[-1]) + 1.0, kw.get("reference_params", {})
        )
        z_ref = np.array([ref(float(tk))[0] for tk in t])
        z = np.array([r["z"] for r in rows])
        u = np.array([r["u_sent"] for r in rows])
        u[-1] = u[-2]
        cost = episode_cost(t, z, z_ref, np.array([r["theta"] for r in rows]), u)
        env = dict(sc.env)
        env["duration"] = float(t[-1])
        if "x0" in header:
            env["x0"] = [float(v) for v in header["x0"]]
        out.append(Run(agent, dataclasses.replace(sc, env=env), cost["tracking"], cost["energy"]))
    return out


def _read_log(path: str | os.PathLike[str]) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Header and rows of a rig run log, by its documented columns (``docs/rig_setup.md``)."""
    import csv

    header: dict[str, Any] = {}
    lines = []
    with open(path, newline="") as f:
        for line in f:
            if line.startswith("# ballbeam rig run "):
                header = json.loads(line[len("# ballbeam rig run ") :])
            elif not line.startswith("#") and line.strip():
                lines.append(line)
    rows = []
    for rec in csv.DictReader(lines):
        try:
            rows.append({"phase": rec["phase"], **{k: float(rec[k]) for k in ("t", "z", "theta", "u_sent")}})
        except (KeyError, ValueError, TypeError) as exc:
            raise ConfigError(f"{path}: not a rig run log row ({exc}): {rec}") from None
    return header, rows


def _scenario(name: str) -> Scenario:
    path = Path(name)
    if path.suffix in (".yaml", ".yml") or path.exists():
        return load_scenario(path)
    return load_scenario(scenario_dir() / f"{name}.yaml", name)


# ---------------------------------------------------------------------- output
def scenario_yaml(base: Scenario, model: HardwareModel, description: str) -> str:
    """The text of a scenario file: ``base`` with the model's plant (``yaml.safe_load``-able)."""
    raw = {k: v for k, v in dict(base.raw).items() if k not in ("description",)}
    env = apply_model(base.env, model.rounded())
    for key in ("plant", "plant_params", "randomize", "hardware"):
        raw[key] = env[key] if key == "plant" else {k: _sig3(v) for k, v in env[key].items()}
    text = yaml.safe_dump({"description": description}, width=100, sort_keys=False)
    return text + yaml.safe_dump(raw, default_flow_style=None, width=110, sort_keys=False)


def _sig3(v: Any) -> Any:
    return float(f"{v:.3g}") if isinstance(v, float) else v


HW_SCENARIOS = ("sine_hw", "square_hw", "tester_hw", "eval_random_hw", "safety_hw")


def describe_model(model: HardwareModel) -> str:
    """One sentence naming the model's plant, for scenario descriptions."""
    m = model.rounded()
    return (
        f"friction mu_s = {m.mu_s:g}, mu_r = {m.mu_r:g} (eqs. 17-18), a {m.u_deadzone:g} V servo deadzone, "
        f"the true servo K x {m.K_scale:g} and tau x {m.tau_scale:g} (the EKF and agents keep the model's), "
        f"the beam level at {-math.degrees(m.theta_offset):.2g} deg, {m.z_std * 1e3:.2g} mm ball-sensor "
        f"noise rising to {m.z_std * 1e3 * (1 + NOISE_RATIO):.2g} mm at the servo end, the 4096-count "
        f"encoder and {m.delay} step(s) of input delay: the plant fitted to the report's Table V "
        "(ballbeam_eval.identify, docs/benchmark.md)"
    )


def write_hw_scenarios(model: HardwareModel, directory: str | os.PathLike[str] | None = None) -> list[Path]:
    """Rewrite the plant sections of the shipped ``_hw`` scenarios with ``model`` (other keys kept)."""
    d = Path(directory) if directory is not None else scenario_dir()
    what = {
        "sine_hw": "Hardware-like sine, 90 s from the servo's lower stop with the ball released 5 cm uphill as on the rig",
        "square_hw": "Hardware-like square wave, 90 s from the servo's lower stop, ball released 5 cm uphill",
        "tester_hw": "Hardware-like tester sweep, 90 s from x0 = [-0.19, 0, 0, 0]",
        "eval_random_hw": "Hardware-like evaluation trajectories, 90 s course random references (held-out "
        "seeds) on plants drawn around the fitted one (K +-10 %, tau +-20 %, friction +-30 %)",
        "safety_hw": "Hardware-like safety test, z_ref = 0.19 m for 90 s",
    }
    paths = []
    for name in HW_SCENARIOS:
        path = d / f"{name}.yaml"
        text = scenario_yaml(load_scenario(path, name), model, f"{what[name]}; {describe_model(model)}.")
        path.write_text(text)
        paths.append(path)
    return paths


def report_runs(scenarios: Callable[[str], Scenario] | None = None) -> list[Run]:
    """Table V's four runs on the shipped ``sine_hw`` / ``square_hw`` scenarios."""
    get = scenarios or _scenario
    return [Run(a, get(s), *TABLE_V[(a, s)]) for a, s in TABLE_V]


def comparison_table(runs: Sequence[Run], sim: Sequence[tuple[float, float]], held_out=()) -> str:
    """Markdown table: measured vs simulated tracking / energy / total per run, and the ratio."""
    lines = [
        "| run | measured (tracking / energy / total) | simulated | total ratio |",
        "|---|---|---|---|",
    ]
    for run, (tr, en) in zip(runs, sim, strict=True):
        mark = [k for a, s, k in held_out if (a, s) == (run.agent, run.scenario.name)]
        note = f" (held out: {', '.join(mark)})" if mark else ""
        m_tot, s_tot = run.tracking + run.energy, tr + en
        lines.append(
            f"| {run.agent}, {run.scenario.name}{note} | {run.tracking:.2f} / {run.energy:.2f} / {m_tot:.2f} "
            f"| {tr:.2f} / {en:.2f} / {s_tot:.2f} | {s_tot / m_tot:.2f} |"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------- command line
def _parse_held_out(values: Sequence[str]) -> tuple[tuple[str, str, str], ...]:
    out = []
    for v in values:
        parts = v.split(":")
        if len(parts) != 3 or parts[2] not in ("tracking", "energy"):
            raise ConfigError(f"--hold-out {v!r}: expected AGENT:SCENARIO:tracking|energy")
        out.append((parts[0], parts[1], parts[2]))
    return tuple(out)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m ballbeam_eval.identify", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    for name in ("fit-report", "calibrate"):
        p = sub.add_parser(name)
        p.add_argument("--trials", type=int, default=150, help="fit trials (simulations of every run)")
        p.add_argument("--timeout", type=float, default=None, help="stop the fit after this long, s")
        p.add_argument("--seeds", type=int, nargs="+", default=[0], help="noise seeds averaged per trial")
        p.add_argument("--seed", type=int, default=0, help="the sampler's seed")
        p.add_argument("--free", nargs="+", default=list(SPACE), help=f"parameters fitted, of {list(SPACE)}")
        p.add_argument("--out", default="results/identify", help="directory of the fit's outputs")
    sub.choices["fit-report"].add_argument(
        "--hold-out", nargs="*", default=[":".join(HELD_OUT)], help="AGENT:SCENARIO:tracking|energy"
    )
    cal = sub.choices["calibrate"]
    cal.add_argument("--run", nargs=3, action="append", default=[], metavar=("AGENT", "SCENARIO", "LOG"),
                     help="a rig run to fit: agent preset, scenario and the run's CSV log (repeatable)")  # fmt: skip
    cal.add_argument(
        "--rig", default=None, help="run pid_lqr_hw and fl_hw on sine_hw and square_hw on this rig first"
    )
    cal.add_argument("--log-dir", default="runs/rig", help="where the rig backend writes its logs")
    cal.add_argument(
        "--duration", type=float, default=None, help="--rig runs' horizon, s (default: the scenarios')"
    )
    cal.add_argument("--name", default="station", help="prefix of the scenario files written")
    ship = sub.add_parser("ship", help="write a fitted model.json into the shipped _hw scenarios")
    ship.add_argument("model", help="model.json of fit-report")
    ship.add_argument("--dir", default=None, help="scenario directory (default: the package's)")
    chk = sub.add_parser("check")
    chk.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    chk.add_argument("--duration", type=float, default=None)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "check":
            runs = report_runs()
            print(comparison_table(runs, _check(runs, args), (HELD_OUT,)))
            return 0
        if args.command == "ship":
            model = HardwareModel(**json.loads(Path(args.model).read_text())["model"])
            for path in write_hw_scenarios(model, args.dir):
                print(f"wrote {path}")
            return 0
        if args.command == "fit-report":
            return _fit_and_write(report_runs(), args, _parse_held_out(args.hold_out))
        entries = [tuple(r) for r in args.run]
        if args.rig is not None:
            entries += _rig_runs(args.rig, args.log_dir, args.duration)
        if not entries:
            raise ConfigError("calibrate needs --run AGENT SCENARIO LOG (repeatable) or --rig SPEC")
        return _fit_and_write(targets_from_logs(entries), args, ())
    except (ConfigError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _check(runs: Sequence[Run], args: argparse.Namespace) -> list[tuple[float, float]]:
    """The shipped scenarios as they are (their own plants), not a model applied to them."""
    import gymnasium as gym

    import agents
    import ballbeam_env  # noqa: F401
    from agents.rollout import run_episode

    out = []
    for run in runs:
        costs = []
        for seed in args.seeds:
            env = gym.make("BallBeam-v0", **run.scenario.env_kwargs(args.duration))
            agent = agents.make(run.agent, context=agents.AgentContext.from_env_config(env.unwrapped.config))
            c = run_episode(agent, env, seed=seed).cost
            costs.append((c["tracking"], c["energy"]))
        out.append(tuple(float(v) for v in np.mean(costs, axis=0)))
    return out


def _fit_and_write(runs: Sequence[Run], args: argparse.Namespace, held_out) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    model, cost = fit(
        runs, held_out, args.free, trials=args.trials, timeout=args.timeout, seeds=args.seeds,
        seed=args.seed, log=out / "trials.jsonl",
    )  # fmt: skip
    model = model.rounded()
    sim = simulate(model, runs, args.seeds)
    table = comparison_table(runs, sim, held_out)
    result = {"model": dataclasses.asdict(model), "cost": cost, "seconds": time.time() - t0,
              "free": list(args.free), "held_out": [list(h) for h in held_out], "seeds": list(args.seeds)}  # fmt: skip
    (out / "model.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result["model"]))
    print(table)
    if args.command == "calibrate":
        for run in {r.scenario.name: r for r in runs}.values():
            path = out / f"{args.name}_{Path(run.scenario.name).stem}.yaml"
            desc = (
                f"{run.scenario.name} on station {args.name}: plant fitted to its rig runs ({len(runs)} runs)"
            )
            path.write_text(scenario_yaml(_scenario(run.scenario.name), model, desc))
            print(f"wrote {path}")
    return 0


def _rig_runs(rig: str, log_dir: str, duration: float | None = None) -> list[tuple[str, str, str]]:
    """Run the report's controllers on the rig, one evaluation per run, and pair each with its new log."""
    entries = []
    for agent, name in TABLE_V:
        before = set(Path(log_dir).glob("*.csv")) if Path(log_dir).is_dir() else set()
        cmd = [sys.executable, "-c", "import sys; from ballbeam_eval.cli import main; sys.exit(main(sys.argv[1:]))",
               "--backend", "rig", "--rig", rig, "--agents", agent, "--scenarios", name, "--seeds", "0",
               "--no-plots", "--no-progress", "--no-oracle"]  # fmt: skip
        if duration is not None:
            cmd += ["--duration", repr(duration)]
        print("running:", " ".join(cmd), flush=True)
        done = subprocess.run(cmd, check=False)
        if done.returncode != 0:
            raise ConfigError(
                f"the rig run of {agent} on {name} failed (exit code {done.returncode}); see above"
            )
        new = sorted(set(Path(log_dir).glob("*.csv")) - before)
        if len(new) != 1:
            raise ConfigError(
                f"expected one new rig log in {log_dir} after {agent} on {name}, found {len(new)}"
            )
        entries.append((agent, name, str(new[0])))
    return entries


if __name__ == "__main__":
    raise SystemExit(main())
