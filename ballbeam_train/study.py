"""Hyperparameter studies with Optuna: search spaces from YAML, trials as ordinary run folders.

``python train.py optimize --algo ppo --n-trials 30 --out studies/ppo`` samples hyperparameters
with a seeded TPE sampler, trains one run folder per trial (``DIR/trial_0000``, ... : loadable by
``agents.load``, evaluable by ``evaluate.py``) and reports every validation score of the run (the
course-score evaluation training already does) to the trial, so that the pruner stops poor
trials early. The best finished trial's resolved config is written to ``DIR/best.yaml``, a file
``train.py --config`` takes as it is.

A search space (``configs/search/ALGO.yaml``) is data, checked like every config::

    base: ../ppo.yaml         # the config the sampled values replace (relative to this file)
    sampler: {n_startup_trials: 5}
    pruner: {type: median, n_startup_trials: 2, n_warmup_steps: 0}   # or halving, or none
    params:
      learning_rate: {type: float, low: 1.0e-5, high: 1.0e-3, log: true}
      n_epochs: {type: int, low: 3, high: 20}
      gamma: {type: categorical, choices: [0.99, 0.995, 0.999]}
      policy_kwargs.log_std_init: {type: float, low: -2.0, high: 0.0}   # dotted: a nested key

Each parameter's bounds (or every choice) go through the training config's own checks, so an
unknown key or a value out of its allowed range is rejected before any trial, naming the key.

The study lives in ``--storage``: by default the SQLite file ``DIR/study.db``; a ``sqlite:///``
or ``postgresql://`` URL (workers on many machines share one study), or a journal file (a path
ending in ``.log`` or ``.journal``). On SQL storages every running trial sends a heartbeat; a
worker that died leaves its trial marked failed after the grace period, and the trial is retried
once with the same parameters (Optuna's ``RetryHeartbeatStaleTrialCallback``).

What fails one trial and what ends the study: a trial whose training diverged (``train``
returned exit code 3: non-finite parameters, losses or actions, ``status: diverged`` in its
``run.json``) or whose sampled values the training config rejects (:class:`ConfigError`) is
recorded as failed in Optuna (a diverged one with user attrs ``failed: diverged`` and
``diverged``, the reason), its run folder kept as the run left it and named in the study's log,
and the worker goes on to the next trial (:data:`TRIAL_FAILURES`); failed trials do not count in
``--n-trials``, and the final summary counts the diverged ones. Any other exception (an exit code
``train`` never returns, a run without a validation, an error of the code, the disk, the
database) is recorded as a failed trial too but then ends that worker, with its traceback: it is
a defect to fix, not a property of the sampled values. A worker that is killed is not seen by
its trial at all: on SQL storages its heartbeat stops and the trial is failed and retried
(above). Ctrl-C and SIGTERM end the trial in progress and the worker (:func:`run_worker`).

Seeds come from the trial number, which the storage makes unique in the study: trial ``n`` trains
with seed ``--seed + n``, and the sampler draws trial ``n``'s values from a generator seeded with
``(--seed, n)``. Workers started several times with the same ``--seed`` therefore neither train
two trials with the same seed nor sample the same values twice, and a study is reproducible
trial by trial.
"""

from __future__ import annotations

import copy
import logging
import math
import multiprocessing
import os
import signal
import socket
import sys
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ballbeam_configs import config_path
from ballbeam_env.params import ConfigError
from ballbeam_env.validation import check_bool, check_int, check_keys, check_number
from ballbeam_env.yaml_io import read_yaml
from ballbeam_train.config import ENV_ID, TrainConfig, load_config, parse_config
from ballbeam_train.processes import InterruptGate

__all__ = [
    "SearchSpace",
    "ParamSpec",
    "StudyOptions",
    "load_search_space",
    "parse_search_space",
    "objective_value",
    "optimize",
    "open_storage",
    "trial_seed",
    "TrialFailed",
    "TRIAL_FAILURES",
    "diverged_trials",
]

STOPPED_COST = 1000.0  # one validation run stopped early weighs more than any finished run's total
HEARTBEAT_SECONDS = 10  # a running trial's heartbeat interval (--heartbeat)
GRACE_FACTOR = 3  # a trial whose last heartbeat is older than 3 intervals is marked failed
TOP_KEYS = {"base", "sampler", "pruner", "params"}
PARAM_KEYS = {"float": {"low", "high", "log", "step"}, "int": {"low", "high", "log", "step"}}
PRUNERS = ("median", "halving", "none")


@dataclass(frozen=True)
class ParamSpec:
    """One sampled hyperparameter: ``name`` is a key of the config body (dots for nested keys)."""

    name: str
    kind: str  # "float", "int" or "categorical"
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = None
    choices: tuple[Any, ...] = ()

    def suggest(self, trial: Any) -> Any:
        if self.kind == "categorical":
            return trial.suggest_categorical(self.name, list(self.choices))
        if self.kind == "int":
            step = int(self.step) if self.step is not None else 1
            return trial.suggest_int(self.name, int(self.low), int(self.high), step=step, log=self.log)
        return trial.suggest_float(self.name, self.low, self.high, step=self.step, log=self.log)

    def extremes(self) -> tuple[Any, ...]:
        """The values that, if valid, make every sampled value valid (bounds, or each choice)."""
        return self.choices if self.kind == "categorical" else (self.low, self.high)


@dataclass(frozen=True)
class SearchSpace:
    """A validated search space: the base config file, the sampler, the pruner, the parameters."""

    base: Path
    params: tuple[ParamSpec, ...]
    n_startup_trials: int = 5
    pruner: Mapping[str, Any] = field(default_factory=lambda: {"type": "median"})


def _mapping(where: str, value: Any, allowed: set[str]) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where} must be a mapping, got {type(value).__name__} {value!r}")
    check_keys(where, value, allowed)
    return dict(value)


def nested(name: str, value: Any) -> dict[str, Any]:
    """``"a.b", v`` -> ``{"a": {"b": v}}``."""
    out: Any = value
    for part in reversed(name.split(".")):
        out = {part: out}
    return out


def set_nested(body: dict[str, Any], name: str, value: Any) -> None:
    """Set the dotted key ``name`` of the config body ``body`` (creating mappings on the way)."""
    parts = name.split(".")
    node = body
    for part in parts[:-1]:
        if not isinstance(node.get(part), dict):
            node[part] = {}
        node = node[part]
    node[parts[-1]] = value


def _param(name: str, data: Any, algo: str) -> ParamSpec:
    where = f"params.{name}"
    if not isinstance(data, Mapping) or "type" not in data:
        raise ConfigError(f"{where} must be a mapping with a 'type' (float, int or categorical)")
    kind = data["type"]
    if kind not in ("float", "int", "categorical"):
        raise ConfigError(f"{where}.type = {kind!r}; allowed: ['float', 'int', 'categorical']")
    allowed = PARAM_KEYS.get(kind, {"choices"}) | {"type"}
    m = _mapping(where, data, allowed)
    if kind == "categorical":
        choices = m.get("choices")
        if not isinstance(choices, list) or not choices:
            raise ConfigError(f"{where}.choices must be a non-empty list")
        for c in choices:
            if c is not None and not isinstance(c, (bool, int, float, str)):
                raise ConfigError(f"{where}.choices: {c!r} is not a number, a name or null")
        spec = ParamSpec(name, kind, choices=tuple(choices))
    else:
        if "low" not in m or "high" not in m:
            raise ConfigError(f"{where} needs 'low' and 'high'")
        low = check_number(where, "low", _num(m["low"]))
        high = check_number(where, "high", _num(m["high"]), lo=low, lo_open=True)
        log = check_bool(where, "log", m.get("log", False))
        if log and low <= 0:
            raise ConfigError(f"{where}: log = true needs low > 0, got low = {low}")
        step = (
            None
            if m.get("step") is None
            else check_number(where, "step", _num(m["step"]), lo=0.0, lo_open=True)
        )
        if log and step is not None:
            raise ConfigError(f"{where}: log and step cannot both be given")
        if kind == "int":
            low, high = (
                check_int(where, "low", _int(low), -(2**62), 2**62),
                check_int(where, "high", _int(high), -(2**62), 2**62),
            )
        spec = ParamSpec(name, kind, low=low, high=high, log=log, step=step)
    for value in spec.extremes():
        try:  # the training config's own check of this key (alone, other keys at their defaults)
            parse_config({ENV_ID: nested(name, value)}, algo, "search space")
        except ConfigError as exc:
            raise ConfigError(f"{where} = {value!r} is not a valid config value: {exc}") from None
    return spec


def _num(v: Any) -> Any:
    """YAML 1.1 reads ``1e-5`` as a string; the config files accept it as a number."""
    if isinstance(v, str):
        try:
            return float(v)
        except ValueError:
            return v
    return v


def _int(v: float) -> Any:
    return int(v) if float(v).is_integer() else v


def _pruner(data: Any) -> dict[str, Any]:
    m = _mapping(
        "pruner", data, {"type", "n_startup_trials", "n_warmup_steps", "min_resource", "reduction_factor"}
    )
    kind = m.get("type", "median")
    if kind not in PRUNERS:
        raise ConfigError(f"pruner.type = {kind!r}; allowed: {list(PRUNERS)}")
    out: dict[str, Any] = {"type": kind}
    for key, lo in (
        ("n_startup_trials", 0),
        ("n_warmup_steps", 0),
        ("min_resource", 1),
        ("reduction_factor", 2),
    ):
        if key in m:
            out[key] = check_int("pruner", key, m[key], lo, 10**9)
    return out


def parse_search_space(data: Any, algo: str, source: Path) -> SearchSpace:
    """Validate a loaded search-space document for ``algo`` (``source`` locates a relative ``base``)."""
    m = _mapping(str(source), data, TOP_KEYS)
    params = _mapping(f"{source}: params", m.get("params"), {str(k) for k in m.get("params") or {}})
    if not params:
        raise ConfigError(f"{source}: params is empty; give at least one hyperparameter to search")
    base_name = m.get("base", f"{algo}.yaml")
    if not isinstance(base_name, str) or not base_name:
        raise ConfigError(f"{source}: base must be a config file name, got {base_name!r}")
    base = Path(source).parent / base_name
    if not base.is_file():
        raise ConfigError(f"{source}: base = {base_name!r}: no such config file ({base})")
    load_config(base, algo)
    sampler = _mapping("sampler", m.get("sampler"), {"n_startup_trials"})
    try:
        specs = tuple(_param(str(k), v, algo) for k, v in params.items())
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return SearchSpace(
        base=base,
        params=specs,
        n_startup_trials=check_int(
            "sampler", "n_startup_trials", sampler.get("n_startup_trials", 5), 0, 10**6
        ),
        pruner=_pruner(m.get("pruner")),
    )


def load_search_space(path: str | Path, algo: str) -> SearchSpace:
    """Read and validate a search-space YAML file (strict ``safe_load``; nothing is eval'd)."""
    return parse_search_space(read_yaml(path), algo, Path(path))


def objective_value(summary: Mapping[str, Any]) -> float:
    """One number per validation (lower is better), ordered like the training's best model: fewer
    runs stopped early first (each costs :data:`STOPPED_COST`), then the mean total of the others.

    When every run stopped (early in training, and with short trial budgets, the usual case),
    the runs that lasted longer are better: the mean lost fraction of the course
    (``1 - stop_time / duration``) times ``STOPPED_COST - 1`` takes the place of the total, so
    trials still differ where no run finishes.
    """
    finite = float(summary["finite_mean"])
    if math.isfinite(finite):
        rest = min(finite, STOPPED_COST - 1)
    elif summary.get("stop_times") and summary.get("duration"):
        lost = [
            1.0 - min(max(float(t) / float(summary["duration"]), 0.0), 1.0) for t in summary["stop_times"]
        ]
        rest = (STOPPED_COST - 1) * sum(lost) / len(lost)
    else:
        rest = STOPPED_COST - 1
    return STOPPED_COST * int(summary["failed"]) + rest


# ---------------------------------------------------------------------------- the study
@dataclass
class StudyOptions:
    """What ``train.py optimize`` is asked."""

    algo: str
    out: Path
    n_trials: int = 10
    storage: str | None = None
    study_name: str | None = None
    search: Path | None = None
    config: Path | None = None  # replaces the search space's base config
    timesteps: int | None = None
    n_workers: int = 1
    seed: int = 0
    vec: str = "auto"
    threads: int = 1
    max_retry: int = 1
    heartbeat: int = HEARTBEAT_SECONDS
    n_evaluations: int | None = None  # validations per trial (sets ballbeam.eval.freq)


def open_storage(url: str | None, out: Path, heartbeat: int = HEARTBEAT_SECONDS, max_retry: int = 1) -> Any:
    """The Optuna storage: SQLite ``out/study.db`` by default, an SQL URL (with heartbeats), or a journal file.

    On SQL storages a running trial beats every ``heartbeat`` seconds; a trial silent for
    :data:`GRACE_FACTOR` beats is marked failed by the next worker that starts a trial, and
    retried up to ``max_retry`` times with the same parameters."""
    import optuna
    from optuna.storages import JournalStorage, RDBStorage, RetryHeartbeatStaleTrialCallback
    from optuna.storages.journal import JournalFileBackend
    from sqlalchemy.exc import SQLAlchemyError

    if url is None:
        url = f"sqlite:///{(out / 'study.db').resolve()}"
    if "://" not in url:
        if not url.endswith((".log", ".journal")):
            raise ConfigError(
                f"--storage {url!r}: give a URL (sqlite:///PATH, postgresql://USER:PASS@HOST/NAME) "
                "or a journal file ending in .log or .journal"
            )
        return JournalStorage(JournalFileBackend(url))
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)  # heartbeats
    if url.startswith("postgresql://"):  # psycopg 3 (SQLAlchemy's default driver is psycopg2)
        url = "postgresql+psycopg://" + url[len("postgresql://") :]
    try:
        return RDBStorage(
            url,
            heartbeat_interval=heartbeat,
            grace_period=GRACE_FACTOR * heartbeat,
            heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(max_retry=max_retry),
            engine_kwargs={"pool_pre_ping": True} if url.startswith("postgresql") else None,
        )
    except (ImportError, ValueError, optuna.exceptions.StorageInternalError, SQLAlchemyError) as exc:
        raise ConfigError(f"--storage: cannot open {_hide_password(url)}: {_db_reason(exc)}") from None


def _db_reason(exc: BaseException) -> str:
    """The database's own words for ``exc``: the driver's message of a SQLAlchemy error (without
    the SQL and the link), else the message (Optuna wraps SQLAlchemy's errors in its own)."""
    from sqlalchemy.exc import SQLAlchemyError

    cause = exc
    while not isinstance(cause, SQLAlchemyError) and cause.__cause__ is not None:
        cause = cause.__cause__
    orig = getattr(cause, "orig", None)
    return str(orig) if orig is not None else str(exc).split("\n")[0]


def _hide_password(url: str) -> str:
    head, sep, tail = url.partition("@")
    if not sep or "://" not in head:
        return url
    scheme, _, cred = head.partition("://")
    return f"{scheme}://{cred.split(':')[0]}:***@{tail}" if ":" in cred else url


def trial_seed(seed: int, number: int) -> int:
    """The training seed of trial ``number`` of a study run with ``--seed seed``."""
    from ballbeam_train.run import MAX_SEED

    return (seed + number) % (MAX_SEED + 1)


def _sampler_class() -> type:
    import numpy as np
    from optuna.samplers import TPESampler

    class TrialSeededTPESampler(TPESampler):
        """TPE whose random draws for a trial are seeded by ``(seed, trial number)``.

        A plain ``TPESampler(seed=s)`` replays the same sequence in every process, so two
        invocations on one study with the same ``--seed`` would sample the same values.
        """

        def __init__(self, seed: int, **kwargs: Any):
            super().__init__(seed=seed, **kwargs)
            self._base_seed = seed

        def before_trial(self, study: Any, trial: Any) -> None:
            entropy = np.random.SeedSequence([self._base_seed, trial.number]).generate_state(2)
            # TPE's own generator and that of its random (startup) sampler
            self._rng.rng.seed(int(entropy[0]))
            self._random_sampler._rng.rng.seed(int(entropy[1]))
            super().before_trial(study, trial)

    return TrialSeededTPESampler


def _sampler_pruner(space: SearchSpace, seed: int) -> tuple[Any, Any]:
    import optuna

    sampler = _sampler_class()(seed=seed, n_startup_trials=space.n_startup_trials)
    p = dict(space.pruner)
    kind = p.pop("type")
    if kind == "median":
        pruner = optuna.pruners.MedianPruner(
            n_startup_trials=p.get("n_startup_trials", 2), n_warmup_steps=p.get("n_warmup_steps", 0)
        )
    elif kind == "halving":
        pruner = optuna.pruners.SuccessiveHalvingPruner(
            min_resource=p.get("min_resource", "auto"), reduction_factor=p.get("reduction_factor", 4)
        )
    else:
        pruner = optuna.pruners.NopPruner()
    return sampler, pruner


def trial_config(space: SearchSpace, opts: StudyOptions, values: Mapping[str, Any]) -> dict[str, Any]:
    """The config document of one trial: the base config's file with the sampled values set."""
    base = opts.config if opts.config is not None else space.base
    doc = copy.deepcopy(read_yaml(base))
    body = doc[ENV_ID]
    for name, value in values.items():
        set_nested(body, name, value)
    if opts.timesteps is not None:
        body["n_timesteps"] = opts.timesteps
    if opts.n_evaluations is not None:  # rl-zoo's --n-evaluations: validations evenly over the budget
        total = int(float(body.get("n_timesteps", TrainConfig.n_timesteps)))
        ballbeam = body.setdefault("ballbeam", {})
        ballbeam.setdefault("eval", {})["freq"] = max(1, total // opts.n_evaluations)
    return doc


def check_trial_options(space: SearchSpace, opts: StudyOptions) -> None:
    """Check the study's options on the base config as each trial's run would check them
    (``--timesteps``, ``--threads``, ``--seed``, ``--vec`` and the sizes they imply), so that bad
    options are one :class:`ConfigError` before any trial rather than a failure of every trial."""
    from ballbeam_train.config import refuse_history
    from ballbeam_train.run import RunOptions, apply_options, check_options
    from ballbeam_train.vec import VEC_KINDS

    t = opts.timesteps
    if t is not None and (isinstance(t, bool) or not isinstance(t, int) or t < 1):
        raise ConfigError(f"--timesteps {t}; allowed an integer >= 1")
    if opts.vec not in VEC_KINDS:
        raise ConfigError(f"--vec {opts.vec!r}; allowed: {list(VEC_KINDS)}")
    base = opts.config if opts.config is not None else space.base
    run = RunOptions(
        algo=opts.algo, config=base, out=Path(opts.out), seed=opts.seed, vec=opts.vec, threads=opts.threads
    )
    check_options(run)
    cfg = parse_config(trial_config(space, opts, {}), opts.algo, f"{base} with the study's options")
    refuse_history(apply_options(cfg, run), f"train.py optimize --algo {opts.algo}")


class TrialFailed(Exception):
    """One trial's own failure (its training diverged): Optuna records the trial as failed and
    the study goes on (``catch``); an exception of any other class ends the worker."""


TRIAL_FAILURES = (ConfigError, TrialFailed)  # what fails one trial rather than the study


class Objective:
    """Train one run folder per trial; report its validations to the trial; prune on request."""

    def __init__(self, space: SearchSpace, opts: StudyOptions, gate: InterruptGate | None = None):
        self.space, self.opts = space, opts
        self.gate = gate or InterruptGate()  # Ctrl-C / SIGTERM interrupt the training only

    def __call__(self, trial: Any) -> float:
        import optuna

        from ballbeam_train.run import EXIT_DIVERGED, EXIT_INTERRUPTED, RunOptions, train

        values = {p.name: p.suggest(trial) for p in self.space.params}
        out = Path(self.opts.out)
        run_dir = out / f"trial_{trial.number:04d}"
        cfg_file = out / "configs" / f"trial_{trial.number:04d}.yaml"
        cfg_file.parent.mkdir(parents=True, exist_ok=True)
        doc = trial_config(self.space, self.opts, values)
        cfg_file.write_text(
            f"# trial {trial.number} of the study; sampled: {values}\n" + yaml.safe_dump(doc, sort_keys=False)
        )
        trial.set_user_attr("run", str(run_dir))
        trial.set_user_attr("config", str(cfg_file))
        trial.set_user_attr("seed", trial_seed(self.opts.seed, trial.number))
        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
        best: list[float] = []

        def report(summary: dict[str, Any]) -> str | None:
            value = objective_value(summary)
            best.append(value)
            with self.gate.held():  # a database write: an interrupt waits until it is done
                trial.report(value, int(summary["timesteps"]))
                return "pruned" if trial.should_prune() else None

        with self.gate.open():
            code = train(
                RunOptions(
                    algo=self.opts.algo,
                    config=cfg_file,
                    out=run_dir,
                    seed=trial_seed(self.opts.seed, trial.number),
                    vec=self.opts.vec,
                    threads=self.opts.threads,
                    progress=False,
                    argv=["--algo", self.opts.algo, "--config", str(cfg_file), "--out", str(run_dir)],
                    on_evaluation=report,
                )
            )
        if code == EXIT_INTERRUPTED:  # Ctrl-C or SIGTERM: the trial fails, the worker stops
            raise KeyboardInterrupt(f"trial {trial.number} interrupted ({run_dir})")
        from agents.run_record import RUN_FILE, read_json

        if code == EXIT_DIVERGED:  # this trial's failure, not the study's: the next trial runs
            reason = str(read_json(run_dir / RUN_FILE, "run record").get("diverged", "unknown"))
            trial.set_user_attr("failed", "diverged")
            trial.set_user_attr("diverged", reason)
            raise TrialFailed(f"trial {trial.number} diverged ({run_dir}): {reason}")
        if code != 0:
            raise RuntimeError(f"trial {trial.number}: train.py ended with exit code {code} ({run_dir})")
        if read_json(run_dir / RUN_FILE, "run record").get("status") == "pruned":
            raise optuna.TrialPruned(f"pruned at {best[-1] if best else math.nan:.4g}")
        if not best:
            raise RuntimeError(f"trial {trial.number}: the run made no validation ({run_dir})")
        return min(best)


def _progress(study: Any, trial: Any) -> None:
    """One line per finished trial (the study's progress, shared by every worker)."""
    import optuna

    done = [t for t in study.get_trials(deepcopy=False) if t.state.is_finished()]
    try:
        best = f"best trial {study.best_trial.number}: {study.best_value:.4g}"
    except ValueError:
        best = "no trial finished yet"
    value = f" {trial.value:.4g}" if trial.state == optuna.trial.TrialState.COMPLETE else ""
    if trial.state == optuna.trial.TrialState.FAIL and trial.user_attrs.get("failed") == "diverged":
        value = f": diverged ({trial.user_attrs['run']}): {trial.user_attrs.get('diverged')}"
    print(
        f"[study {study.study_name}] trial {trial.number} {trial.state.name.lower()}{value} ({len(done)} done; {best})",
        flush=True,
    )


def diverged_trials(study: Any) -> list[Any]:
    """The study's trials that failed because their training diverged (their run folders kept)."""
    from optuna.trial import TrialState

    return [
        t
        for t in study.get_trials(deepcopy=False, states=(TrialState.FAIL,))
        if t.user_attrs.get("failed") == "diverged"
    ]


def _diverged_note(study: Any) -> str:
    """``"; K of N trials diverged (trial_0003, ...; ...)"`` for the final summary, or ``""``."""
    bad = diverged_trials(study)
    if not bad:
        return ""
    names = ", ".join(Path(t.user_attrs["run"]).name for t in bad)
    total = len(study.get_trials(deepcopy=False))
    return (
        f"; {len(bad)} of {total} trials diverged ({names}: their run folders kept, the reason in "
        "their run.json's 'diverged'; not counted in --n-trials, so the same command runs others)"
    )


def load_study(opts: StudyOptions, space: SearchSpace) -> Any:
    import optuna
    from sqlalchemy.exc import SQLAlchemyError

    sampler, pruner = _sampler_pruner(space, opts.seed)
    storage = open_storage(opts.storage, Path(opts.out), opts.heartbeat, opts.max_retry)
    try:
        return optuna.create_study(
            study_name=opts.study_name or f"{opts.algo}-study",
            storage=storage,
            sampler=sampler,
            pruner=pruner,
            direction="minimize",
            load_if_exists=True,
        )
    except (optuna.exceptions.StorageInternalError, SQLAlchemyError) as exc:
        url = opts.storage or f"sqlite:///{(Path(opts.out) / 'study.db').resolve()}"
        raise ConfigError(f"--storage: cannot open {_hide_password(url)}: {_db_reason(exc)}") from None


def run_worker(
    opts: StudyOptions, space: SearchSpace, signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)
) -> None:
    """One worker: trials until the study has ``opts.n_trials`` finished (complete or pruned) ones.

    ``signals`` end it: in a trial's training at once (the run is checkpointed, the trial
    fails), in the study's bookkeeping after the write in progress; :class:`KeyboardInterrupt`
    is raised then.
    """
    with InterruptGate().installed(signals) as gate:
        _run_trials(opts, space, gate)
        if gate.requested:
            raise KeyboardInterrupt("interrupted")


def _run_trials(opts: StudyOptions, space: SearchSpace, gate: InterruptGate) -> None:
    import optuna
    import torch
    from optuna.study import MaxTrialsCallback
    from optuna.trial import TrialState

    torch.set_num_threads(opts.threads)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = load_study(opts, space)
    stop = MaxTrialsCallback(opts.n_trials, states=(TrialState.COMPLETE, TrialState.PRUNED))
    finished = [
        t for t in study.get_trials(deepcopy=False) if t.state in (TrialState.COMPLETE, TrialState.PRUNED)
    ]
    if len(finished) >= opts.n_trials:
        return

    def interrupted(study: Any, trial: Any) -> None:
        if gate.requested:
            study.stop()

    logging.getLogger("optuna.study._optimize").addFilter(_no_interrupt_traceback)
    study.optimize(
        Objective(space, opts, gate),
        n_trials=opts.n_trials,
        callbacks=[stop, _progress, interrupted],
        catch=TRIAL_FAILURES,
    )


def _no_interrupt_traceback(record: logging.LogRecord) -> bool:
    """Optuna's warning on a trial failed by Ctrl-C or SIGTERM, or by a diverged training,
    without its traceback (the message names the trial, its run folder and the reason)."""
    if record.exc_info and isinstance(record.exc_info[1], (KeyboardInterrupt, TrialFailed)):
        record.exc_info, record.exc_text = None, None
    return True


def _worker_main(opts: StudyOptions, space: SearchSpace, parent_pid: int) -> None:
    """A worker process of :func:`optimize`: it dies with the parent (even a SIGKILLed one) and
    ignores SIGINT (the parent decides: on Ctrl-C or SIGTERM it sends each worker SIGTERM, which
    here ends the trial in progress as Ctrl-C ends a run: checkpointed, the trial failed)."""
    from ballbeam_env.processes import die_with_parent
    from ballbeam_train.run import EXIT_INTERRUPTED

    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        run_worker(opts, space, signals=(signal.SIGTERM,))
    except KeyboardInterrupt:
        sys.exit(EXIT_INTERRUPTED)


def _run_workers(opts: StudyOptions, space: SearchSpace) -> bool:
    """Run ``opts.n_workers`` worker processes to their end; False if interrupted (Ctrl-C or
    SIGTERM here: SIGTERM is forwarded to every worker, which checkpoints its trial, and they
    are joined; a second interrupt kills them)."""
    from ballbeam_env.processes import sigint_ignored

    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_worker_main, args=(opts, space, os.getpid())) for _ in range(opts.n_workers)]
    interrupted = False
    try:
        with sigint_ignored():  # a Ctrl-C while they import reaches only this process
            for p in procs:
                p.start()
        for p in procs:
            p.join()
    except KeyboardInterrupt:
        interrupted = True
        print(
            "\ninterrupted: stopping the workers (their trials in progress are checkpointed)", file=sys.stderr
        )
        for p in procs:
            if p.pid is not None and p.exitcode is None:
                os.kill(p.pid, signal.SIGTERM)
        try:
            for p in procs:
                if p.pid is not None:
                    p.join()
        except KeyboardInterrupt:
            for p in procs:
                if p.pid is not None and p.exitcode is None:
                    p.kill()
                    p.join()
    bad = [p.exitcode for p in procs if p.exitcode not in (0, None)]
    if bad and not interrupted:
        print(f"train.py optimize: {len(bad)} worker(s) ended with exit codes {bad}", file=sys.stderr)
    return not interrupted


def export_best(study: Any, out: Path) -> Path | None:
    """Write the best finished trial's resolved config to ``out/best.yaml`` (``train.py --config`` takes it)."""
    try:
        trial = study.best_trial
    except ValueError:
        return None
    run_dir = Path(trial.user_attrs["run"])
    text = (run_dir / "config.yaml").read_text().splitlines()
    body = "\n".join(line for line in text if not line.startswith("#"))
    dest = out / "best.yaml"
    dest.write_text(
        f"# best trial {trial.number} of study {study.study_name}: validation {trial.value:.6g}; "
        f"run {run_dir.name}; params {trial.params}\n{body}\n"
    )
    return dest


def optimize(opts: StudyOptions) -> int:
    """Run the study (``opts.n_workers`` processes), then export the best config; returns the exit code."""
    search = opts.search if opts.search is not None else config_path("search", f"{opts.algo}.yaml")
    space = load_search_space(search, opts.algo)
    if opts.config is not None:
        load_config(opts.config, opts.algo)
    for flag, value, hi in (
        ("--n-trials", opts.n_trials, 10**6),
        ("--n-workers", opts.n_workers, 64),
        ("--heartbeat", opts.heartbeat, 3600),
        ("--n-evaluations", 1 if opts.n_evaluations is None else opts.n_evaluations, 1000),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= hi:
            raise ConfigError(f"{flag} {value}; allowed integers in [1, {hi}]")
    check_trial_options(space, opts)
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    load_study(opts, space)  # creates the study (and fails on a bad storage) before any worker
    if opts.n_workers == 1:
        try:
            run_worker(opts, space)
            completed = True
        except KeyboardInterrupt:
            completed = False
    else:
        completed = _run_workers(opts, space)
    study = load_study(opts, space)
    dest = export_best(study, out)
    if not completed:
        from optuna.trial import TrialState

        from ballbeam_train.run import EXIT_INTERRUPTED

        done = [
            t for t in study.get_trials(deepcopy=False) if t.state in (TrialState.COMPLETE, TrialState.PRUNED)
        ]
        print(
            f"study {study.study_name}: interrupted; its {len(done)} finished trial(s) stay in the study"
            + (f" (best config so far in {dest})" if dest is not None else "")
            + _diverged_note(study)
            + "; run the same command to continue it",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    if dest is None:
        print(
            f"study {study.study_name}: no trial finished; nothing exported{_diverged_note(study)}",
            file=sys.stderr,
        )
        return 1
    print(
        f"study {study.study_name}: best trial {study.best_trial.number} ({study.best_value:.4g}); "
        f"config in {dest}{_diverged_note(study)}"
    )
    return 0
