"""The evaluation job: agents x scenarios x seeds, stored, tabulated and plotted.

``evaluate.py`` parses its arguments into :class:`EvalOptions` and calls :func:`evaluate`
(or :func:`show_leaderboard`, :func:`replot`); everything else lives here and in the modules it
calls.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import sys
import time
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from ballbeam_env.params import ConfigError
from ballbeam_env.provenance import code_version
from ballbeam_env.validation import check_keys
from ballbeam_eval import leaderboard as lb
from ballbeam_eval.agent_specs import parse_agents
from ballbeam_eval.runner import RunResult, RunTask, error_result, outcome, result_view, run_episode
from ballbeam_eval.scenarios import Scenario, resolve_scenarios
from ballbeam_eval.store import Location, Store, StoreError, json_record
from ballbeam_eval.workers import WorkerDied, Workers, usable_cores

__all__ = [
    "EvalOptions",
    "EvalSummary",
    "evaluate",
    "show_leaderboard",
    "replot",
    "Figures",
    "UserError",
    "code_version",
]

DEFAULT_DB = Path("results") / "leaderboard.sqlite"
JOBS_PER_CORE = 4  # --jobs is capped at this many worker processes per usable core


class UserError(Exception):
    """A mistake in the command line or in a file: printed without a traceback, exit code 2."""


@dataclass
class EvalOptions:
    """What ``python evaluate.py [options]`` asks for."""

    agents: list[str] | None = None  # None: every preset
    scenarios: list[str] | None = None  # None: the "course" group
    seeds: tuple[int, ...] | None = None  # None: each scenario's own
    backend: str = "sim"
    rig: str | None = None
    safety: bool = True
    duration: float | None = None
    db: str | Path = DEFAULT_DB  # an SQLite path, sqlite:///PATH or postgresql://USER@HOST/NAME
    trajectory_dir: Path | None = None  # None: beside an SQLite file; results/NAME_runs for a server
    json_path: Path | None = None
    plots: Path | None = None  # figures folder (comparisons of agents); None: no figures
    run_plots: bool = False  # also one figure per run (in ``plots``)
    animate: bool = False  # also one GIF per run (in ``plots``)
    jobs: int = (
        1  # worker processes (each run isolated; at most JOBS_PER_CORE x the cores); 0: in this process
    )
    progress: bool = True
    trajectories: bool = True  # save each run's trajectory beside the database
    oracle: bool = True  # the oracle of every simulated run, cached in the store (ratios)
    oracle_budget: float = 20.0  # s per oracle problem not in the cache (0: no oracle); oracle.DEFAULT_BUDGET
    trust_model: bool = False  # load plain SB3 zips of learned agents (SB3 unpickles them)


@dataclass
class EvalSummary:
    """The outcome of :func:`evaluate`."""

    evaluation: str
    rows: list[dict[str, Any]] = field(default_factory=list)
    errors: int = 0
    failed: int = 0
    planned: int = 0
    interrupted: bool = False
    kept_partial: bool = False  # the run Ctrl-C stopped is stored with status "interrupted"
    stopped: str | None = None  # why the evaluation stopped before its last run
    wall_time: float = 0.0
    workers: int = 0  # the worker processes that ran the runs at once (0: in this process)
    table: str = ""
    plots: list[str] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        if self.interrupted:
            return 130
        return 1 if self.errors or self.stopped else 0


def _check_backend(opts: EvalOptions) -> dict[str, Any]:
    from ballbeam_env.backends import BACKENDS

    if opts.backend not in BACKENDS:
        raise UserError(f"unknown backend {opts.backend!r}; available: {list(BACKENDS)}")
    if opts.rig is not None and opts.backend != "rig":
        raise UserError("--rig is for --backend rig")
    if opts.backend == "rig":
        from ballbeam_env.backends import RIG_SPECS, parse_rig_spec

        kinds = [s.split(":")[0] for s in RIG_SPECS]
        try:
            rig = parse_rig_spec(opts.rig)[0] if opts.rig is not None else None
        except ValueError as exc:
            raise UserError(f"--rig {opts.rig!r}: {exc}") from None
        if rig is None or rig.split(":")[0] not in kinds:
            raise UserError(
                f"--backend rig needs --rig SPEC, one of {list(RIG_SPECS)} (options may follow: "
                f"emulator,u_max=3); got {opts.rig!r}"
            )
        kind, _, arg = rig.partition(":")
        if kind == "emulator" and arg:
            raise UserError(f"--rig {opts.rig!r}: the emulator takes no argument; use --rig emulator")
        if kind != "emulator" and not arg.strip():
            what, example = (
                ("port", "serial:/dev/ttyACM0") if kind == "serial" else ("card", "quanser:q2_usb")
            )
            raise UserError(f"--rig {opts.rig!r}: give the {what} after '{kind}:', e.g. --rig {example}")
        _check_rig_options(opts.rig)
    return {"rig": opts.rig} if opts.rig is not None else {}


def _check_rig_options(spec: str) -> None:
    """The options riding on ``--rig`` (``emulator,u_max=3``) are known and valid: a usage error
    now, not an error row for every run."""
    from ballbeam_env.backends import _EMULATOR_KEYS, parse_rig_spec
    from ballbeam_env.backends.rig import RigConfig

    kind, options = parse_rig_spec(spec)
    kind = kind.split(":")[0]
    try:
        emulator = options.pop("emulator", None)
        quanser = options.pop("quanser", None)
        baudrate = options.pop("baudrate", 115200)
        if emulator is not None and kind != "emulator":
            raise ValueError("emulator. options are only for --rig emulator")
        if quanser is not None and kind != "quanser":
            raise ValueError("quanser. options are only for --rig quanser:CARD")
        check_keys("emulator options", emulator or {}, _EMULATOR_KEYS, ValueError)
        if isinstance(baudrate, bool) or not isinstance(baudrate, int) or baudrate <= 0:
            raise ValueError(f"baudrate must be a positive integer, got {baudrate!r}")
        RigConfig.from_options(options)
        if quanser is not None:
            from ballbeam_env.backends.quanser import QuanserConfig

            QuanserConfig.from_options(quanser)
    except (ValueError, TypeError) as exc:  # ConfigError is a ValueError
        raise UserError(f"--rig {spec!r}: {exc}") from None


def _check_durations(scenarios: Sequence[Scenario], duration: float | None) -> None:
    from ballbeam_env.config import EnvConfig

    for s in scenarios:
        try:
            EnvConfig.from_kwargs(**s.env_kwargs(duration))
        except ConfigError as exc:
            raise UserError(f"--duration {duration:g} for scenario {s.name!r}: {exc}") from None


def _record(
    result: RunResult, evaluation: str, version: tuple[str, str | None, bool | None]
) -> dict[str, Any]:
    t = result.task
    pkg, commit, dirty = version
    extra = dict(result.extra)
    if dirty is not None:
        extra["git_dirty"] = dirty
    return {
        "uid": uuid.uuid4().hex,
        "evaluation": evaluation,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "agent": t.agent.name,
        "agent_kind": t.agent.kind,
        "agent_config": dict(t.agent.config),
        "agent_hash": t.agent.config_hash,
        "scenario": t.scenario.name,
        "scenario_config": t.scenario.to_dict(),
        "scenario_hash": t.scenario.config_hash,
        "seed": t.seed,
        "backend": t.backend,
        "backend_options": dict(t.backend_options),
        "safety_filter": int(result.safety_filter),
        **outcome(result),
        "sim_time": result.sim_time,
        "steps": result.steps,
        "wall_time": result.wall_time,
        "package_version": pkg,
        "git_commit": commit,
        "extra": extra,
    }


def _write_json(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    """Write ``rows`` to ``path`` through ``path.tmp``, which is removed on every failure."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps([json_record(r) for r in rows], indent=2, allow_nan=False) + "\n")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _comparison_groups(runs: Sequence[Mapping[str, Any]], out_dir: Path) -> list[tuple[list, Path]]:
    """One comparison figure per scenario, seed, backend and horizon with at least two agents."""
    from ballbeam_eval.plots import _safe

    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in runs:
        if r.get("trajectory") and len(r["trajectory"].get("t", ())) > 1:
            groups.setdefault((r["scenario"], r["seed"], r["backend"], r["duration"]), []).append(r)
    out = []
    for (scenario, seed, backend, _), group in groups.items():
        if len({(r["agent"], r["safety_filter"]) for r in group}) < 2:
            continue
        name = f"compare__{_safe(scenario)}__s{seed}" + ("" if backend == "sim" else f"__{_safe(backend)}")
        out.append((group, out_dir / f"{name}.png"))
    return out


def _comparison_task(job: tuple[list, Path]) -> str:
    from ballbeam_eval import plots

    return str(plots.plot_comparison(*job))


def evaluate(opts: EvalOptions, out: TextIO | None = None) -> EvalSummary:
    """Run the evaluation ``opts`` asks for, storing each run as it finishes.

    Every option, file and the database are checked before the first run. A run that fails
    (the agent raises, returns a bad action, exits, or its worker dies) is stored with status
    ``"error"`` and the evaluation goes on. Ctrl-C (``KeyboardInterrupt``) ends the evaluation
    with ``summary.interrupted`` set and every finished run stored; it is not raised.

    Raises
    ------
    UserError
        For bad options, unknown agents or scenarios, bad files, an unusable database.
    """
    out = out if out is not None else sys.stdout
    start = time.perf_counter()
    tasks, jobs = _plan(opts, out)
    store = _open_store(opts)
    try:
        _check_outputs(opts)
    except UserError:
        store.close()
        raise
    session = _Session(opts, store, len(tasks))
    oracles = _start_oracles(opts, store, tasks, jobs)
    oracle_map = {} if opts.oracle and opts.oracle_budget > 0 else None  # (a rig: none, and says so)
    try:
        session.run(tasks, jobs)
        if oracles is not None and not session.summary.interrupted:
            oracle_map = oracles.collect(store)
    finally:
        if oracles is not None:
            oracles.close()
        session.close()
    session.summary.wall_time = time.perf_counter() - start
    if session.summary.interrupted:
        _report_interrupt(session, out)
    else:
        _report(session, out, oracle_map, oracles.note if oracles is not None else "")
    return session.summary


def _jobs_label(jobs: int) -> str:
    return "in this process" if jobs == 0 else f"with {jobs} job{'s' if jobs > 1 else ''}"


def _start_oracles(opts: EvalOptions, store: Store, tasks: Sequence[RunTask], jobs: int):
    """The oracles of the evaluation's simulated runs (:class:`ballbeam_eval.oracle.OracleJobs`),
    solved in a background process while the runs go on when they run in parallel (else after
    them); None without oracles (``--no-oracle``, a rig)."""
    if not opts.oracle or opts.oracle_budget <= 0 or opts.backend != "sim" or not tasks:
        return None
    from ballbeam_eval.oracle import OracleJobs

    scenarios = list({(t.scenario.name, t.scenario.config_hash): t.scenario for t in tasks}.values())
    return OracleJobs(
        store, scenarios, opts.seeds, opts.duration, parallel=jobs > 1, budget=opts.oracle_budget
    )


def _oracle_map(store: Store) -> dict:
    """Every stored oracle by run (``(scenario_hash, seed, duration) -> total``)."""
    from ballbeam_eval.oracle import latest_by_run, stored_oracles

    return latest_by_run(stored_oracles(store))


def _plan(opts: EvalOptions, out: TextIO) -> tuple[list[RunTask], int]:
    """The runs ``opts`` asks for, every option checked, and the number of parallel jobs."""
    try:
        agents = parse_agents(opts.agents, trusted=opts.trust_model)
        scenarios = resolve_scenarios(opts.scenarios)
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    backend_options = _check_backend(opts)
    _check_durations(scenarios, opts.duration)
    if not (math.isfinite(opts.oracle_budget) and opts.oracle_budget >= 0):
        raise UserError(
            f"oracle_budget = {opts.oracle_budget!r}: a finite number of seconds >= 0 (0: no oracle)"
        )
    jobs = max(0, int(opts.jobs))
    cores = usable_cores()
    if jobs > JOBS_PER_CORE * cores:
        cap = JOBS_PER_CORE * cores
        print(
            f"note: --jobs {jobs} capped at {cap} ({JOBS_PER_CORE}x the {cores} cores this process may use)",
            file=out,
        )
        jobs = cap
    if opts.backend != "sim":  # one at a time, in this process: the backend handles Ctrl-C itself
        if jobs > 1:
            print(f"note: --backend {opts.backend} runs one run at a time (--jobs {jobs} ignored)", file=out)
        jobs = 0
    run_plot_dir = str(opts.plots) if opts.plots is not None and (opts.run_plots or opts.animate) else None
    tasks: list[RunTask] = []
    for a in agents:
        for s in scenarios:
            for seed in opts.seeds or s.seeds:
                tasks.append(
                    RunTask(
                        index=len(tasks),
                        agent=a,
                        scenario=s,
                        seed=seed,
                        backend=opts.backend,
                        backend_options=backend_options,
                        safety=opts.safety,
                        duration=opts.duration,
                        plot_dir=run_plot_dir,
                        animate=opts.animate,
                    )
                )
    return tasks, jobs


def _check_outputs(opts: EvalOptions) -> None:
    """The figures folder and the JSON file can be written (before any run)."""
    if opts.json_path is not None and Path(opts.json_path).is_dir():
        raise UserError(
            f"--json {opts.json_path}: is a folder; give a file name (e.g. {opts.json_path}/runs.json)"
        )
    for folder, what in ((opts.plots, "--plots"), (opts.json_path and Path(opts.json_path).parent, "--json")):
        if folder is None:
            continue
        try:
            Path(folder).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"{what}: cannot create {folder}: {exc.strerror or exc}") from None
        if not os.access(folder, os.W_OK):
            raise UserError(f"{what}: cannot write into {folder}: permission denied")


def _open_store(opts: EvalOptions) -> Store:
    """The database, checked writable (and its trajectories' folder) before any run."""
    try:
        store = Store(opts.db, trajectories=opts.trajectory_dir)
    except StoreError as exc:
        raise UserError(str(exc)) from None
    try:
        store.check_writable(trajectories=opts.trajectories)
    except StoreError as exc:
        store.close()
        raise UserError(str(exc)) from None
    return store


class _Session:
    """One evaluation in progress: the store, the progress bar, and what has been stored."""

    def __init__(self, opts: EvalOptions, store: Store, planned: int):
        from tqdm.auto import tqdm

        self.opts = opts
        self.store = store
        self.version = code_version()
        evaluation = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ-") + uuid.uuid4().hex[:6]
        self.summary = EvalSummary(evaluation=evaluation, planned=planned)
        self.views: dict[int, dict[str, Any]] = {}  # task index -> run (for the comparison figures)
        self.index_of: dict[int, int] = {}  # row id -> task index
        self.bar = tqdm(
            total=planned,
            desc="evaluate",
            unit="run",
            disable=not opts.progress,
            file=sys.stderr,
            dynamic_ncols=True,
        )

    def run(self, tasks: Sequence[RunTask], jobs: int) -> None:
        """Run ``tasks`` and store each result; Ctrl-C stores the run in progress (in this process)."""
        summary = self.summary
        with Workers(jobs) as workers:
            try:
                for result in workers.imap_unordered(run_episode, tasks, on_death=error_result):
                    summary.workers = workers.peak
                    self.keep(result)
                    if result.fatal:
                        t = result.task
                        summary.stopped = f"the {t.backend} backend cannot go on: {result.stop_reason}"
                        break
                self.bar.close()
                if self.opts.plots is not None and self.views:
                    ordered = [self.views[i] for i in sorted(self.views)]
                    groups = _comparison_groups(ordered, Path(self.opts.plots))
                    summary.plots.extend(workers.imap_unordered(_comparison_task, groups))
            except WorkerDied as exc:
                summary.stopped = str(exc)
            except KeyboardInterrupt as exc:
                summary.interrupted = True
                partial = getattr(exc, "result", None)  # the run in progress (in this process)
                if partial is not None and partial.steps:
                    try:
                        self.store_result(partial)
                        summary.kept_partial = True
                    except (UserError, KeyboardInterrupt):
                        pass

    def store_result(self, result: RunResult) -> None:
        try:
            row_id = self.store.add_run(
                _record(result, self.summary.evaluation, self.version),
                result.trajectory if self.opts.trajectories else None,
            )
        except StoreError as exc:
            raise UserError(str(exc)) from None
        self.index_of[row_id] = result.task.index

    def keep(self, result: RunResult) -> None:
        """Store one finished run, count it, show it."""
        t = result.task
        self.store_result(result)
        summary = self.summary
        summary.errors += result.status == "error"
        summary.failed += result.status == "failed"
        summary.plots.extend(result.plots)
        if self.opts.plots is not None:  # keep the trajectories only for the comparison figures
            self.views[t.index] = result_view(result)
        score = f"{result.total:.3f}" if math.isfinite(result.total) else result.status
        self.bar.set_postfix_str(f"{t.agent.name} {t.scenario.name} s{t.seed}: {score}", refresh=False)
        self.bar.update(1)
        if result.status == "error":
            self.bar.write(
                f"error: {t.agent.name} on {t.scenario.name} (seed {t.seed}): {result.stop_reason}",
                file=sys.stderr,
            )

    def close(self) -> None:
        """Read back this evaluation's rows, close the store, write the JSON file."""
        self.bar.close()
        summary, index_of = self.summary, self.index_of
        try:
            rows = [r for r in self.store.runs(evaluation=summary.evaluation) if r["id"] in index_of]
        finally:
            self.store.close()
        summary.rows = sorted(rows, key=lambda r: index_of[r["id"]])
        if self.opts.json_path is not None:
            try:
                _write_json(Path(self.opts.json_path), summary.rows)
            except OSError as exc:
                summary.stopped = summary.stopped or (
                    f"--json {self.opts.json_path}: cannot write it ({exc.strerror or exc}); "
                    f"the runs are in {store_label(self.opts.db)}"
                )


def _report_interrupt(session: _Session, out: TextIO) -> None:
    summary, opts = session.summary, session.opts
    finished = len(session.index_of) - summary.kept_partial
    print(
        f"interrupted: {finished} of {summary.planned} runs finished and are stored in {store_label(opts.db)}"
        + (
            "; the run in progress is stored as 'interrupted' (not on the leaderboard)"
            if summary.kept_partial
            else ""
        ),
        file=out,
    )


def _report(session: _Session, out: TextIO, oracle_map: dict | None = None, oracle_note: str = "") -> None:
    """Print the table (with the ratios to ``oracle_map``), draw the leaderboard figure, rewrite
    ``<db>.md``, print the totals (with the worker processes that really ran the runs)."""
    summary, opts = session.summary, session.opts
    entries = lb.aggregate(summary.rows, oracle_map)
    summary.table = lb.pivot_markdown(entries)
    print(summary.table, file=out, end="")
    if oracle_note:
        print(oracle_note, file=out)
    if opts.plots is not None and entries:
        from ballbeam_eval.plots import plot_leaderboard

        summary.plots.append(str(plot_leaderboard(entries, Path(opts.plots) / "leaderboard.png")))
    note = _try_write_store_table(opts.db)
    n_plots = len(summary.plots)
    cpu = sum(float(r["extra"].get("cpu_time", 0.0)) for r in summary.rows)
    print(
        f"\n{len(session.index_of)} runs ({summary.failed} stopped early, {summary.errors} errors) in "
        f"{summary.wall_time:.1f} s {_jobs_label(summary.workers)} (the runs took {cpu:.1f} CPU s); "
        f"stored in {store_label(opts.db)}" + (f"; {n_plots} figures in {opts.plots}" if n_plots else ""),
        file=out,
    )
    if note:
        print(note, file=out)
    if summary.stopped:
        print(f"stopped early: {summary.stopped}", file=out)


def store_label(db: str | Path) -> str:
    """The store as messages name it (a URL without its password)."""
    try:
        return Location.parse(db).label
    except StoreError:
        return str(db)


def store_home(db: str | Path) -> Path:
    """The folder of the store's default plots and ``<db>.md`` (a server's: ``results/``)."""
    try:
        return Location.parse(db).home
    except StoreError as exc:
        raise UserError(str(exc)) from None


def _write_store_table(db: str | Path) -> Path:
    """Rewrite ``<db>.md`` (``results/leaderboard.md``; for a server ``results/NAME.md``) from
    every run in the store.

    Raises ``OSError`` if the file cannot be written (nothing half-written is left).
    """
    with Store(db, create=False, readonly=True) as store:
        entries = lb.aggregate(store.runs(), _oracle_map(store))
    where = Location.parse(db)
    path = where.table
    text = (
        "# BallBeam-v0 leaderboard\n\nProduced by `python evaluate.py leaderboard` from "
        f"`{where.path.name if where.path is not None else where.label}`: the total score J_total (lower is better), mean ± std over seeds.\n\n"
        + lb.format_table(entries, "md")
    )
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise
    return path


def _try_write_store_table(db: str | Path) -> str | None:
    """:func:`_write_store_table`, or a note saying why ``<db>.md`` was not written."""
    try:
        _write_store_table(db)
    except OSError as exc:
        return f"note: {Location.parse(db).table} not written ({exc.strerror or exc}); the table above is complete"
    except StoreError as exc:
        return f"note: {Location.parse(db).table} not written ({exc})"
    return None


def _select(
    rows: list[dict[str, Any]],
    agents: Sequence[str] | None,
    scenarios: Sequence[str] | None,
    backend: str | None,
) -> list[dict[str, Any]]:
    if agents:
        rows = [r for r in rows if r["agent"] in agents]
    if scenarios:
        rows = [r for r in rows if r["scenario"] in scenarios]
    if backend:
        rows = [r for r in rows if r["backend"] == backend]
    return rows


def show_leaderboard(
    db: str | Path,
    fmt: str = "md",
    agents: Sequence[str] | None = None,
    scenarios: Sequence[str] | None = None,
    backend: str | None = None,
    out: TextIO | None = None,
    plot: Path | None = None,
) -> Path:
    """Print the store's leaderboard in ``fmt`` and write ``<db>.md`` (and the figure ``plot``);
    return the Markdown file's path. A database that is read-only (or in a read-only folder)
    is only read: the table is printed and a note on stderr says ``<db>.md`` was not written."""
    out = out if out is not None else sys.stdout
    if fmt not in lb.FORMATS:
        raise UserError(f"--format {fmt!r}; allowed: {list(lb.FORMATS)}")
    try:
        with Store(db, create=False, readonly=True) as store:
            rows = _select(store.runs(), agents, scenarios, backend)
            oracle_map = _oracle_map(store)
    except StoreError as exc:
        raise UserError(str(exc)) from None
    entries = lb.aggregate(rows, oracle_map)
    print(lb.format_table(entries, fmt), file=out, end="")
    path = Location.parse(db).table
    note = _try_write_store_table(db)
    if note:  # a read-only database or folder: the table is printed, not saved
        print(note, file=sys.stderr)
    if plot is not None:
        if not entries:
            raise UserError("no runs to plot")
        from ballbeam_eval.plots import plot_leaderboard

        try:
            plot_leaderboard(entries, plot)
        except OSError as exc:
            raise UserError(f"--plot {plot}: {exc.strerror or exc}") from None
    return path


class Figures(list):
    """The paths of the figures :func:`replot` wrote (a list), and ``skipped``: one line for each
    stored run left out because its trajectory file could not be read."""

    def __init__(self, paths: Sequence[str] = (), skipped: Sequence[str] = ()):
        super().__init__(paths)
        self.skipped = list(skipped)


def replot(
    db: str | Path,
    out_dir: Path,
    agents: Sequence[str] | None = None,
    scenarios: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    backend: str | None = None,
    animate: bool = False,
    window: tuple[float, float] | None = None,
    compare_only: bool = False,
    out: TextIO | None = None,
    trajectory_dir: Path | None = None,
) -> Figures:
    """Plot stored runs again from their trajectories (the latest run of each agent, scenario, seed).

    Writes each run's figure (unless ``compare_only``), its GIF if ``animate``, and a comparison
    per scenario and seed where several agents ran; ``window = (t0, t1)`` zooms in. A run whose
    trajectory file cannot be read (missing, truncated, corrupt) is left out with a one-line
    warning on stderr naming it (``Figures.skipped``); the other figures are written.

    Raises
    ------
    UserError
        For a bad ``window``, an unusable database, or no stored run with a readable trajectory.
    """
    from ballbeam_eval import plots

    out = out if out is not None else sys.stdout
    if window is not None and not window[1] > window[0]:
        raise UserError(f"--window {window[0]:g} {window[1]:g}: the end must come after the start")
    try:
        with Store(db, create=False, readonly=True, trajectories=trajectory_dir) as store:
            rows = _select(store.runs(), agents, scenarios, backend)
            if seeds:
                rows = [r for r in rows if r["seed"] in seeds]
            latest: dict[tuple, dict[str, Any]] = {}
            for r in rows:
                latest[
                    (r["agent"], r["safety_filter"], r["backend"], r["scenario"], r["seed"], r["duration"])
                ] = r
            runs, skipped = [], []
            for r in latest.values():
                r = dict(r)
                try:
                    r["trajectory"] = store.trajectory(r)
                except StoreError as exc:  # one unreadable file costs only its run's figures
                    skipped.append(f"skipped {r['agent']} on {r['scenario']} (seed {r['seed']}): {exc}")
                    print(f"warning: {skipped[-1]}", file=sys.stderr)
                    continue
                if r["trajectory"]:
                    runs.append(r)
    except StoreError as exc:
        raise UserError(str(exc)) from None
    if not runs:
        unreadable = f" ({len(skipped)} unreadable, see above)" if skipped else ""
        raise UserError(f"no stored run with a trajectory matches in {store_label(db)}{unreadable}")
    if agents:  # in the order asked
        runs.sort(key=lambda r: list(agents).index(r["agent"]))
    written = []
    for r in runs:
        if not compare_only:
            written.append(str(plots.plot_run(r, out_dir, window=window)))
        if animate:
            env = dict(r["scenario_config"].get("env", {}))
            env["duration"] = r["duration"]
            written.append(str(plots.animate_run(r, out_dir, env)))
    for group, path in _comparison_groups(runs, out_dir):
        written.append(str(plots.plot_comparison(group, path, window=window)))
    print(
        f"{len(written)} figures written to {out_dir}"
        + (
            f"; {len(skipped)} run{'s' if len(skipped) > 1 else ''} skipped (unreadable trajectory)"
            if skipped
            else ""
        ),
        file=out,
    )
    return Figures(written, skipped)
