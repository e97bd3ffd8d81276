"""Evaluate BallBeam-v0 agents on scenarios and keep leaderboards.

    python evaluate.py                                   # the default leaderboard
    python evaluate.py --agents pid_lqr ppo:runs/ppo-0 --scenarios sine eval_random --plots out/
    python evaluate.py --backend rig --rig emulator --agents pid_lqr --scenarios sine_hw
    python evaluate.py leaderboard [--db PATH] [--format md|csv|json]
    python evaluate.py plot --agents pid_lqr --scenarios sine [--animate]
    python evaluate.py list
    python evaluate.py oracle --scenario sine_hw --agents preview_vc_hw --duration 24 --window 16 24

The same command is installed as ``ballbeam-evaluate``; ``evaluate.py`` at the top of the repo is a
thin wrapper of :func:`main`. See docs/evaluation.md. The work is done by the ``ballbeam_eval`` package.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

COMMANDS = ("run", "leaderboard", "plot", "list", "oracle")


def _cores() -> int:
    """The cores this process may use (its CPU affinity where the OS tells it)."""
    from ballbeam_eval.workers import usable_cores

    return usable_cores()


def _names(values: list[str] | None) -> list[str] | None:
    """``--agents a,b c`` -> ``["a", "b", "c"]``."""
    if not values:
        return None
    return [p.strip() for v in values for p in v.split(",") if p.strip()]


def _seeds(values: list[str] | None) -> tuple[int, ...] | None:
    if not values:
        return None
    from ballbeam_eval.scenarios import parse_seeds

    return parse_seeds(",".join(values))


def _jobs(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 0 or a positive integer, got {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected 0 or a positive integer, got {n}")
    return n


def _duration(text: str) -> float:
    try:
        d = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not d > 0 or d != d or d == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text}")
    return d


def _budget(text: str) -> float:
    """``--oracle-budget``: a finite number of seconds >= 0 (0: no oracle)."""
    try:
        b = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not (math.isfinite(b) and b >= 0):
        raise argparse.ArgumentTypeError(
            f"expected a finite number of seconds >= 0 (0: no oracle), got {text}"
        )
    return b


class _Groups:
    """The scenario groups, as the help of ``--scenarios`` shows them (``%(groups)s``): the tags
    of the scenario files, read when the help is formatted, not each time the parser is built."""

    def __str__(self) -> str:
        from ballbeam_configs import ConfigFolderError
        from ballbeam_env.params import ConfigError
        from ballbeam_eval.scenarios import scenario_groups

        try:
            return ", ".join(scenario_groups())
        except (ConfigError, ConfigFolderError, OSError):  # a bad file: `evaluate.py list` says which
            return "see `evaluate.py list`"


def _run_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="evaluate.py",
        description="Run agents on scenarios, store the runs, print the leaderboard, write plots. "
        "Subcommands: leaderboard, plot, list, oracle (see `evaluate.py COMMAND --help`).",
        epilog="exit codes: " + "; ".join(f"{k} {v}" for k, v in EXIT_CODES.items()) + ".",
    )
    p.add_argument(
        "--agents",
        nargs="+",
        metavar="AGENT",
        help="presets (see `evaluate.py list`), ppo:PATH / sac:PATH for trained models, "
        "module:callable for your own factory; comma or space separated (default: every preset and "
        "the learned agents in pretrained/ when the RL stack is installed)",
    )
    scenarios = p.add_argument(
        "--scenarios",
        nargs="+",
        metavar="SCENARIO",
        help="scenario names, groups (%(groups)s) or YAML files (default: course)",
    )
    scenarios.groups = _Groups()  # read from the scenarios' tags only when the help is printed
    p.add_argument(
        "--seeds",
        nargs="+",
        metavar="SEEDS",
        help="seeds for every scenario, e.g. 0,1,2 or 0-9 (default: each scenario's own)",
    )
    p.add_argument("--backend", default="sim", help="sim (default) or rig")
    p.add_argument("--rig", metavar="SPEC", help="with --backend rig: emulator, serial:PORT or quanser:CARD")
    p.add_argument(
        "--safety-filter",
        choices=("on", "off"),
        default="on",
        help="run the agents behind the CBF safety filter (default: on)",
    )
    p.add_argument(
        "--trust-model",
        action="store_true",
        help="also load learned agents saved as plain stable-baselines3 zips; SB3 unpickles their data, "
        "which runs any code the file holds: only for files you made or trust",
    )
    p.add_argument("--duration", type=_duration, metavar="SECONDS", help="override the scenarios' horizon")
    p.add_argument(
        "--db",
        default=None,
        metavar="PATH|URL",
        help="leaderboard database: an SQLite file (default: results/leaderboard.sqlite; also "
        "sqlite:///PATH) or a PostgreSQL URL postgresql://USER:PASS@HOST:PORT/NAME shared by many "
        "evaluations",
    )
    p.add_argument(
        "--trajectory-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="folder of the runs' trajectories (default: NAME_runs/ beside an SQLite file; "
        "results/NAME_runs/ for a PostgreSQL URL)",
    )
    p.add_argument("--json", type=Path, metavar="PATH", help="also write this evaluation's runs as JSON")
    p.add_argument(
        "--plots",
        type=Path,
        metavar="DIR",
        help="write a figure of every run and the comparisons of agents into DIR (default: only "
        "the comparisons, into plots/ beside the database)",
    )
    p.add_argument("--no-plots", action="store_true", help="write no figures")
    p.add_argument("--animate", action="store_true", help="also write a GIF of each run")
    p.add_argument(
        "--jobs",
        type=_jobs,
        default=_cores(),
        metavar="N",
        help="worker processes running the runs in parallel (default: the number of cores); every "
        "run is isolated in a worker, so an agent that exits or crashes costs only its run. 0: run "
        "in this process, one after the other (for a debugger; an agent that ends the process ends "
        "the evaluation; Ctrl-C stores the run in progress). At most 4x the cores and one per run "
        "are started. Results are the same for every N",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--no-oracle",
        action="store_true",
        help="no oracle (the lowest reachable score of each run, cached in the database; needs CasADi): "
        "no ratios on the leaderboard",
    )
    p.add_argument(
        "--oracle-budget",
        type=_budget,
        default=20.0,
        metavar="SECONDS",
        help="time for each oracle problem not in the cache (default 20; 0 = no oracle); one not "
        "solved in time shows 'oracle not converged' (fill the cache: python -m ballbeam_eval.oracle solve)",
    )
    p.add_argument(
        "--no-trajectories",
        action="store_true",
        help="do not save the runs' trajectories beside the database (about 0.6 MB per 90 s run)",
    )
    return p


def _leaderboard_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="evaluate.py leaderboard", description="Print the leaderboard from the store and write <db>.md."
    )
    p.add_argument("--db", default=None, metavar="PATH|URL", help="an SQLite file or a PostgreSQL URL")
    p.add_argument("--format", choices=("md", "csv", "json"), default="md")
    p.add_argument("--agents", nargs="+", metavar="AGENT", help="only these agents")
    p.add_argument("--scenarios", nargs="+", metavar="SCENARIO", help="only these scenarios")
    p.add_argument("--backend", help="only runs on this backend")
    p.add_argument("--plot", type=Path, metavar="PNG", help="also draw the table as a figure")
    return p


def _plot_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="evaluate.py plot", description="Plot stored runs again from their saved trajectories."
    )
    p.add_argument("--db", default=None, metavar="PATH|URL", help="an SQLite file or a PostgreSQL URL")
    p.add_argument(
        "--trajectory-dir", type=Path, default=None, metavar="DIR", help="where the trajectories are"
    )
    p.add_argument(
        "--out", type=Path, default=None, metavar="DIR", help="default: plots/ beside the database"
    )
    p.add_argument("--agents", nargs="+", metavar="AGENT")
    p.add_argument("--scenarios", nargs="+", metavar="SCENARIO")
    p.add_argument("--seeds", nargs="+", metavar="SEEDS")
    p.add_argument("--backend")
    p.add_argument("--animate", action="store_true")
    p.add_argument("--window", nargs=2, type=float, metavar=("T0", "T1"), help="only this time span, s")
    p.add_argument("--compare-only", action="store_true", help="only the comparison figures")
    return p


def _oracle_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="evaluate.py oracle",
        description="Where agents lose to the oracle: solve the oracle of one run, run agents on the "
        "same scenario and seed, and write a figure (voltage, servo angle, tracking error) and a "
        "table of each run's score and servo travel in time windows (ballbeam_eval.oracle_compare). "
        "Needs CasADi.",
    )
    p.add_argument("--scenario", required=True, metavar="SCENARIO", help="one scenario name or YAML file")
    p.add_argument("--agents", nargs="+", required=True, metavar="AGENT", help="as for evaluate.py")
    p.add_argument("--seed", type=int, default=None, help="default: the scenario's first seed")
    p.add_argument("--duration", type=_duration, default=None, metavar="SECONDS", help="the horizon")
    p.add_argument("--window", nargs=2, type=float, metavar=("T0", "T1"), help="the figure's time span, s")
    p.add_argument(
        "--edges", nargs="+", type=float, metavar="T", help="the table's window edges, s (default: 6 equal)"
    )
    p.add_argument(
        "--budget",
        type=_duration,
        default=600.0,
        metavar="SECONDS",
        help="the oracle's CPU time (default 600)",
    )
    p.add_argument("--safety-filter", choices=("on", "off"), default="on")
    p.add_argument("--out", type=Path, default=Path("plots"), metavar="DIR", help="default: plots/")
    return p


def _list() -> None:
    import agents
    from agents.presets import load_preset
    from ballbeam_eval.scenarios import DEFAULT_SUITE, resolve_scenarios, scenario_groups

    names = agents.available()  # (a wrong $BALLBEAM_CONFIGS fails here, before any output)
    print("agents (presets in configs/agents/):")
    for name in names:
        desc = " ".join(str(load_preset(name).get("description", "")).split())
        print(f"  {name:<20} {desc[:88] + '...' if len(desc) > 90 else desc}")
    print("  ppo:PATH, sac:PATH    a trained model (train.py --out PATH)")
    print("  module:callable       your factory: callable(AgentContext) -> object with predict")
    print("scenarios (configs/scenarios/):")
    for s in resolve_scenarios(["all"]):
        tags = f" [{', '.join(s.tags)}]" if s.tags else ""
        print(f"  {s.name:<16} {s.duration:>5g} s, seeds {list(s.seeds)}{tags}")
    print("groups (the scenarios' tags; --scenarios GROUP runs them in this order):")
    for group, names in scenario_groups().items():
        what = " (the default leaderboard)" if group == DEFAULT_SUITE else ""
        print(f"  {group:<16} {', '.join(names)}{what}")


EXIT_CODES = {
    0: "every run completed (or stopped early: a scored failure); the command did what was asked",
    1: "some runs ended in an error (stored with status 'error'), or the evaluation stopped early "
    "(a rig that stopped answering, the JSON file not written); for plot: some stored runs were "
    "skipped (their trajectory files unreadable), the other figures written",
    2: "a usage or input error (bad option, agent, scenario, file or database): nothing was run",
    130: "interrupted by Ctrl-C (SIGINT) or SIGTERM: the finished runs are stored, the run in progress "
    "as 'interrupted'",
}


class _ArgparseExit(Exception):
    """argparse's own exit (``--help``: 0, a usage error: 2), already printed."""

    def __init__(self, code: int):
        super().__init__(code)
        self.code = code


def _parse(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """``parser.parse_args`` with its ``SystemExit`` told apart from any other."""
    try:
        return parser.parse_args(argv)
    except SystemExit as exc:
        raise _ArgparseExit(exc.code if isinstance(exc.code, int) else 2) from None


def _leaderboard(argv: list[str]) -> int:
    from ballbeam_eval.evaluation import DEFAULT_DB, show_leaderboard

    a = _parse(_leaderboard_parser(), argv)
    show_leaderboard(
        a.db or DEFAULT_DB, a.format, _names(a.agents), _names(a.scenarios), a.backend, plot=a.plot
    )
    return 0


def _plot(argv: list[str]) -> int:
    from ballbeam_eval.evaluation import DEFAULT_DB, replot, store_home

    a = _parse(_plot_parser(), argv)
    db = a.db or DEFAULT_DB
    figures = replot(
        db,
        a.out or store_home(db) / "plots",
        _names(a.agents),
        _names(a.scenarios),
        _seeds(a.seeds),
        a.backend,
        a.animate,
        tuple(a.window) if a.window else None,
        a.compare_only,
        trajectory_dir=a.trajectory_dir,
    )
    return 1 if figures.skipped else 0


def _oracle(argv: list[str]) -> int:
    from ballbeam_eval.agent_specs import AgentError
    from ballbeam_eval.evaluation import UserError
    from ballbeam_eval.oracle import OracleUnavailable
    from ballbeam_eval.oracle_compare import compare
    from ballbeam_eval.scenarios import resolve_scenarios

    a = _parse(_oracle_parser(), argv)
    if a.seed is not None and not 0 <= a.seed < 2**32:
        raise UserError(f"--seed must be in 0..{2**32 - 1}, got {a.seed}")
    scenarios = resolve_scenarios([a.scenario])
    if len(scenarios) != 1:
        raise UserError(f"--scenario names one scenario; {a.scenario!r} is a group of {len(scenarios)}")
    try:
        compare(
            scenarios[0], _names(a.agents), a.seed, a.duration, tuple(a.window) if a.window else None,
            a.edges, a.budget, a.safety_filter == "on", a.out,
        )  # fmt: skip
    except (AgentError, OracleUnavailable, ValueError) as exc:
        raise UserError(str(exc)) from None
    return 0


def _evaluate(argv: list[str]) -> int:
    from ballbeam_eval.evaluation import DEFAULT_DB, EvalOptions, UserError, evaluate, store_home

    a = _parse(_run_parser(), argv)
    if a.animate and a.no_plots:
        raise UserError("--animate writes into the plots folder; drop --no-plots")
    db = a.db or DEFAULT_DB
    names = _names(a.agents)
    if names is None:  # the default leaderboard: the presets and the shipped learned agents
        from ballbeam_eval.agent_specs import default_agents

        names, note = default_agents()
        if note:
            print(note, file=sys.stderr)
    opts = EvalOptions(
        agents=names,
        scenarios=_names(a.scenarios),
        seeds=_seeds(a.seeds),
        backend=a.backend,
        rig=a.rig,
        safety=a.safety_filter == "on",
        duration=a.duration,
        db=db,
        json_path=a.json,
        plots=None if a.no_plots else (a.plots or store_home(db) / "plots"),
        run_plots=a.plots is not None,
        animate=a.animate,
        jobs=a.jobs,
        progress=not a.no_progress,
        trajectories=not a.no_trajectories,
        trajectory_dir=a.trajectory_dir,
        oracle=not a.no_oracle,
        oracle_budget=a.oracle_budget,
        trust_model=a.trust_model,
    )
    return evaluate(opts).exit_code


def _list_command(argv: list[str]) -> int:
    _list()
    return 0


_COMMANDS = {
    "run": _evaluate,
    "leaderboard": _leaderboard,
    "plot": _plot,
    "list": _list_command,
    "oracle": _oracle,
}


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit code (:data:`EXIT_CODES`: 0 ok, 1 some runs
    errored, 2 bad input, 130 interrupted by SIGINT or SIGTERM).

    SIGTERM is handled as Ctrl-C while the command runs (finished runs stored, temporary files
    removed). A ``SystemExit`` that is not argparse's (an agent's or a user module's
    ``sys.exit``) is reported, never taken for a usage error.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv.pop(0) if argv and argv[0] in COMMANDS else "run"
    from ballbeam_env.processes import sigterm_as_interrupt

    with sigterm_as_interrupt():
        return _main(command, argv)


def _main(command: str, argv: list[str]) -> int:
    try:
        from ballbeam_configs import ConfigFolderError
        from ballbeam_env.params import ConfigError
        from ballbeam_eval.evaluation import UserError
    except KeyboardInterrupt:
        return 130
    try:
        return _COMMANDS[command](argv)
    except _ArgparseExit as exc:  # --help (0) or a usage error (2), already printed
        return exc.code
    except (UserError, ConfigError, ConfigFolderError) as exc:
        print(f"evaluate.py: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except SystemExit as exc:  # not argparse's: some code called sys.exit outside a run
        print(
            f"evaluate.py: error: sys.exit({exc.code!r}) was called outside a run; stopped", file=sys.stderr
        )
        return 1
    except BrokenPipeError:  # the output went to `head` or the like, which stopped reading
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
