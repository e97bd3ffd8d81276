"""train.py optimize and ballbeam_train.study: search spaces, a tiny study, its trials and its best config."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

pytest.importorskip("stable_baselines3")
optuna = pytest.importorskip("optuna")

from helpers import tiny_ppo, wait_for  # noqa: E402

import agents  # noqa: E402
from ballbeam_env.params import ConfigError  # noqa: E402
from ballbeam_train import cli as train  # noqa: E402
from ballbeam_train.config import load_config  # noqa: E402
from ballbeam_train.evaluation import course_scores  # noqa: E402
from ballbeam_train.study import (  # noqa: E402
    StudyOptions,
    load_search_space,
    load_study,
    objective_value,
    trial_seed,
)

REPO = Path(__file__).resolve().parent.parent


def tiny_config(eval_freq: int = 64) -> dict:
    body = tiny_ppo(
        timesteps=256, n_steps=64, net=16, eval_freq=eval_freq, checkpoint_freq=10**6, reward_scale=100.0
    )
    return {"BallBeam-v0": body}


def tiny_space(**extra) -> dict:
    space = {
        "base": "base.yaml",
        "sampler": {"n_startup_trials": 2},
        "pruner": {"type": "median", "n_startup_trials": 1, "n_warmup_steps": 0},
        "params": {
            "learning_rate": {"type": "float", "low": 1.0e-5, "high": 1.0e-2, "log": True},
            "n_epochs": {"type": "int", "low": 1, "high": 3},
            "policy_kwargs.log_std_init": {"type": "float", "low": -2.0, "high": 0.0},
        },
    }
    space.update(extra)
    return space


def write_space(tmp_path: Path, space: dict) -> Path:
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(tiny_config()))
    path = tmp_path / "space.yaml"
    path.write_text(yaml.safe_dump(space))
    return path


def test_shipped_search_spaces_validate():
    for algo in ("ppo", "sac", "td3"):
        space = load_search_space(REPO / "configs" / "search" / f"{algo}.yaml", algo)
        assert space.params and space.base.is_file()


@pytest.mark.parametrize(
    ("params", "words"),
    [
        (
            {"learning_rat": {"type": "float", "low": 1e-5, "high": 1e-3}},
            ["params.learning_rat", "learning_rat"],
        ),
        ({"gamma": {"type": "float", "low": 0.9, "high": 1.5}}, ["params.gamma", "1.5", "gamma"]),
        ({"gamma": {"type": "float", "low": 0.99, "high": 0.9}}, ["params.gamma", "high"]),
        ({"ent_coef": {"type": "float", "low": 0.0, "high": 0.1, "log": True}}, ["params.ent_coef", "log"]),
        ({"n_epochs": {"type": "int", "low": 1, "high": 5, "spread": 2}}, ["params.n_epochs", "spread"]),
        ({"n_steps": {"type": "categorical", "choices": [64, -1]}}, ["params.n_steps", "-1"]),
        ({"n_steps": {"type": "uniform", "low": 1, "high": 2}}, ["params.n_steps.type", "uniform"]),
        (
            {"policy_kwargs.activation_fn": {"type": "categorical", "choices": ["tanh", "__import__"]}},
            ["activation_fn"],
        ),
    ],
)
def test_bad_search_space_is_rejected_naming_the_key(tmp_path, params, words):
    path = write_space(tmp_path, tiny_space(params=params))
    with pytest.raises(ConfigError) as info:
        load_search_space(path, "ppo")
    for word in words:
        assert word in str(info.value)


def test_bad_search_space_top_level(tmp_path):
    with pytest.raises(ConfigError, match="samplr"):
        load_search_space(write_space(tmp_path, {**tiny_space(), "samplr": {}}), "ppo")
    with pytest.raises(ConfigError, match="pruner.type"):
        load_search_space(write_space(tmp_path, tiny_space(pruner={"type": "hyperband!"})), "ppo")
    with pytest.raises(ConfigError, match="no such config"):
        load_search_space(write_space(tmp_path, tiny_space(base="missing.yaml")), "ppo")
    path = write_space(tmp_path, tiny_space())
    path.write_text("params: {gamma: {type: float, low: 0.9, high: 0.99}}\nparams: {}\n")
    with pytest.raises(ConfigError, match="params"):
        load_search_space(path, "ppo")


def test_objective_value_orders_stopped_runs_first():
    finished = {"failed": 0, "finite_mean": 5.0}
    assert objective_value(finished) == 5.0
    assert objective_value({"failed": 1, "finite_mean": 0.1}) > objective_value(
        {"failed": 0, "finite_mean": 900.0}
    )
    assert objective_value({"failed": 2, "finite_mean": float("inf")}) > objective_value(
        {"failed": 1, "finite_mean": 1.0}
    )
    # every run stopped: the later they stopped, the better; never better than one run fewer stopped
    early = {"failed": 2, "finite_mean": float("inf"), "stop_times": [1.0, 2.0], "duration": 90.0}
    late = {**early, "stop_times": [80.0, 89.0]}
    assert (
        objective_value(late) < objective_value(early) < objective_value({**early, "stop_times": [0.0, 0.0]})
    )
    assert objective_value(late) > objective_value({"failed": 1, "finite_mean": 998.0})


def _sampled(study, n: int) -> None:
    """``n`` trials of a quick objective (no training) on ``study``."""
    space = {p.name: p for p in load_search_space(REPO / "configs" / "search" / "ppo.yaml", "ppo").params}
    study.optimize(lambda t: sum(float(hash(str(p.suggest(t))) % 97) for p in space.values()), n_trials=n)


def test_separate_invocations_with_one_seed_do_not_repeat_trials(tmp_path):
    """Workers started several times with the same --seed: distinct sampled values and training seeds;
    the same (seed, trial number) samples the same values in another study (reproducible)."""
    space = load_search_space(REPO / "configs" / "search" / "ppo.yaml", "ppo")
    for name in "abc":
        (tmp_path / name).mkdir()
    opts = StudyOptions(algo="ppo", out=tmp_path / "a", seed=3)
    for _ in range(2):  # two invocations, one after the other, on one storage
        _sampled(load_study(opts, space), 3)
    trials = load_study(opts, space).trials
    assert len(trials) == 6
    assert len({tuple(sorted(t.params.items())) for t in trials}) == 6
    assert len({trial_seed(3, t.number) for t in trials}) == 6
    # a fresh study with the same seed, run in one invocation, repeats trial by trial
    again = StudyOptions(algo="ppo", out=tmp_path / "b", seed=3)
    _sampled(load_study(again, space), 6)
    assert [t.params for t in load_study(again, space).trials] == [t.params for t in trials]
    other = StudyOptions(algo="ppo", out=tmp_path / "c", seed=4)
    _sampled(load_study(other, space), 1)
    assert load_study(other, space).trials[0].params != trials[0].params


def test_tiny_study_trials_are_run_folders_and_best_config_trains(tmp_path, capsys):
    space = write_space(tmp_path, tiny_space())
    out = tmp_path / "study"
    argv = ["optimize", "--algo", "ppo", "--n-trials", "3", "--search", str(space), "--out", str(out)]
    code = train.main([*argv, "--study-name", "tiny", "--vec", "dummy"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "[study tiny] trial 2" in printed and "best trial" in printed
    study = optuna.load_study(study_name="tiny", storage=f"sqlite:///{out / 'study.db'}")
    states = [t.state for t in study.trials]
    assert len(states) == 3 and all(s.is_finished() for s in states)
    seeds = [
        agents.run_record.read_json(Path(t.user_attrs["run"]) / "run.json", "run")["seed"]
        for t in study.trials
    ]
    assert seeds == [0, 1, 2]  # trial n trains with --seed + n
    for t in study.trials:
        run = Path(t.user_attrs["run"])
        assert run.parent == out and (run / "run.json").is_file()
        agent = agents.load(run)
        assert len(course_scores(agent, agent.env_kwargs, [1], duration=1.0)) == 1
    best = out / "best.yaml"
    cfg = load_config(best, "ppo")
    assert cfg.hyperparams["n_epochs"] == study.best_trial.params["n_epochs"]
    assert cfg.policy_kwargs["log_std_init"] == pytest.approx(
        study.best_trial.params["policy_kwargs.log_std_init"]
    )
    # the exported config is taken by train.py --config as it is
    assert (
        train.main(
            [
                "--algo",
                "ppo",
                "--config",
                str(best),
                "--out",
                str(tmp_path / "again"),
                "--vec",
                "dummy",
                "--no-progress",
                "--timesteps",
                "128",
            ]
        )
        == 0
    )
    # the study resumes: asking for the same number of trials runs none, asking for one more runs one
    assert train.main([*argv, "--study-name", "tiny", "--vec", "dummy", "--n-trials", "4"]) == 0
    study = optuna.load_study(study_name="tiny", storage=f"sqlite:///{out / 'study.db'}")
    assert len(study.trials) == 4


def test_bad_storage_and_options_are_errors(tmp_path, capsys):
    space = write_space(tmp_path, tiny_space())
    base = ["optimize", "--algo", "ppo", "--search", str(space), "--out", str(tmp_path / "s")]
    assert train.main([*base, "--storage", "nowhere.txt"]) == 2
    assert "journal" in capsys.readouterr().err
    assert train.main([*base, "--n-trials", "0"]) == 2
    assert "--n-trials" in capsys.readouterr().err


@pytest.fixture(scope="module")
def pg_server():
    pytest.importorskip("psycopg", reason="the PostgreSQL driver: pip install 'psycopg[binary]'")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from pg_server import running_server

    try:
        with running_server() as server:
            yield server
    except LookupError as exc:
        pytest.skip(str(exc))


def test_two_workers_share_one_study_on_postgresql(tmp_path, pg_server):
    """Two worker processes on one PostgreSQL study: distinct trials, every one finished, some pruned.

    About 30 s of CPU (two spawned workers import torch and SB3, then 8 tiny trials)."""
    space = write_space(tmp_path, tiny_space(pruner={"type": "median", "n_startup_trials": 1}))
    url = pg_server.database()
    out = tmp_path / "study"
    argv = ["optimize", "--algo", "ppo", "--n-trials", "8", "--search", str(space), "--out", str(out)]
    argv += ["--storage", url, "--study-name", "pair", "--n-workers", "2", "--vec", "dummy"]
    assert train.main(argv) == 0
    trials = optuna.load_study(study_name="pair", storage=_pg(url)).trials
    states = [t.state for t in trials]
    assert all(s.is_finished() for s in states)
    finished = [s for s in states if s in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)]
    assert len(finished) >= 8
    assert optuna.trial.TrialState.PRUNED in states
    assert len({t.user_attrs["worker"] for t in trials}) == 2  # both workers ran trials of the study
    runs = [t.user_attrs["run"] for t in trials]
    assert len(set(runs)) == len(runs) and all((Path(r) / "run.json").is_file() for r in runs)
    assert len({t.user_attrs["seed"] for t in trials}) == len(trials)
    assert load_config(out / "best.yaml", "ppo").algo == "ppo"


def _pg(url: str) -> str:
    return "postgresql+psycopg" + url[len("postgresql") :]


def test_killed_worker_does_not_block_the_study(tmp_path, pg_server):
    """A worker SIGKILLed mid-trial: its trial ends failed (no heartbeat), is retried with the same
    parameters by the next worker, and the study finishes where it stopped."""
    space = write_space(tmp_path, tiny_space())
    url = pg_server.database()
    out = tmp_path / "study"
    argv = ["optimize", "--algo", "ppo", "--search", str(space), "--out", str(out), "--storage", url]
    argv += ["--study-name", "killed", "--vec", "dummy", "--n-trials", "3", "--heartbeat", "1"]
    log = tmp_path / "killed.log"
    with log.open("w") as sink:  # a first trial far too long to finish before the kill
        proc = subprocess.Popen(
            [sys.executable, str(REPO / "train.py"), *argv, "--timesteps", "10000000"],
            stdout=sink,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        study = None

        def reported() -> bool:
            nonlocal study
            try:
                study = optuna.load_study(study_name="killed", storage=_pg(url))
            except KeyError:  # not created yet
                return False
            return any(
                t.intermediate_values for t in study.get_trials(states=[optuna.trial.TrialState.RUNNING])
            )

        what = "a validation reported by the running trial"
        if not wait_for(reported, 240, interval=0.5, proc=proc):
            ended = f"the worker ended (exit code {proc.returncode}) before {what}"
            pytest.fail(ended if proc.poll() is not None else f"{what}: not after 240 s")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    time.sleep(4)  # more than 3 heartbeats of silence
    killed = study.trials[0]
    assert killed.state == optuna.trial.TrialState.RUNNING  # nobody has noticed yet
    assert train.main(argv) == 0  # the next worker: fails the stale trial, retries it, finishes
    trials = optuna.load_study(study_name="killed", storage=_pg(url)).trials
    assert trials[0].state == optuna.trial.TrialState.FAIL
    retries = [t for t in trials if t.system_attrs.get("failed_trial") == 0]
    assert len(retries) == 1 and retries[0].params == killed.params and retries[0].state.is_finished()
    assert retries[0].user_attrs["worker"] != killed.user_attrs["worker"]  # the next worker ran it
    finished = [t for t in trials if t.state != optuna.trial.TrialState.FAIL]
    assert len(finished) == 3 and all(t.state.is_finished() for t in finished)
    assert (out / "best.yaml").is_file()


def _sqlite_study(path: Path) -> None:
    optuna.logging.set_verbosity(optuna.logging.ERROR)
    study = optuna.create_study(storage=f"sqlite:///{path}", study_name="x")
    study.optimize(lambda t: t.suggest_float("a", 0.0, 1.0), n_trials=3)


def test_corrupt_sqlite_storage_is_a_usage_error(tmp_path, capsys, monkeypatch):
    """A damaged SQLite file: exit 2 with SQLite's own words, not SQLAlchemy's traceback; the same
    for a database error when the study is created (a locked or damaged table)."""
    import sqlite3

    import sqlalchemy.exc

    space = write_space(tmp_path, tiny_space())
    db = tmp_path / "t.sqlite"
    _sqlite_study(db)
    with db.open("r+b") as fh:
        fh.truncate(3000)
    argv = ["optimize", "--algo", "ppo", "--search", str(space), "--out", str(tmp_path / "s")]
    assert train.main([*argv, "--storage", f"sqlite:///{db}"]) == 2
    err = capsys.readouterr().err
    assert (
        f"train.py optimize: error: --storage: cannot open sqlite:///{db}: database disk image is malformed"
        in err
    )
    assert "Traceback" not in err and "[SQL:" not in err

    def locked(**kwargs):
        raise sqlalchemy.exc.OperationalError("INSERT", {}, sqlite3.OperationalError("database is locked"))

    monkeypatch.setattr(optuna, "create_study", locked)
    assert train.main(argv) == 2
    assert (
        f"cannot open sqlite:///{(tmp_path / 's' / 'study.db').resolve()}: database is locked"
        in capsys.readouterr().err
    )


@pytest.mark.parametrize(
    "flags, match",
    [
        (["--timesteps", "-1"], "--timesteps -1; allowed an integer >= 1"),
        (["--timesteps", "0"], "--timesteps 0"),
        (["--threads", "0"], "--threads 0; allowed an integer >= 1"),
        (["--seed", "-1"], "--seed -1"),
        (["--config", "small_rollout.yaml"], "batch_size = 64 exceeds n_steps * n_envs = 32"),
    ],
)
def test_bad_trial_options_are_one_error_before_any_trial(tmp_path, capsys, flags, match):
    """Options every trial's run would reject: exit 2 before the study (or its folder) exists."""
    space = write_space(tmp_path, tiny_space())
    small = tiny_config()
    small["BallBeam-v0"]["n_steps"] = 16  # 16 steps * 2 envs < the batch of 64
    (tmp_path / "small_rollout.yaml").write_text(yaml.safe_dump(small))
    flags = [str(tmp_path / f) if f.endswith(".yaml") else f for f in flags]
    out = tmp_path / "s"
    assert train.main(["optimize", "--algo", "ppo", "--search", str(space), "--out", str(out), *flags]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err
    assert not out.exists()


def test_shipped_search_spaces_pass_the_trial_checks(tmp_path):
    from ballbeam_train.study import check_trial_options

    for algo in ("ppo", "sac", "td3"):
        space = load_search_space(REPO / "configs" / "search" / f"{algo}.yaml", algo)
        check_trial_options(space, StudyOptions(algo=algo, out=tmp_path / algo, timesteps=1000))


@pytest.mark.parametrize("algo", ["ars", "dagger"])
def test_a_study_of_the_projects_own_trainers_is_refused(tmp_path, capsys, algo):
    """A study trains through ballbeam_train.run.train (PPO, SAC, TD3 only): ARS and DAgger, whose
    runs can end as diverged too, are refused by the command line before any trial."""
    with pytest.raises(SystemExit) as exc:
        train.main(["optimize", "--algo", algo, "--out", str(tmp_path / "s")])
    assert exc.value.code == 2 and f"invalid choice: '{algo}'" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_a_diverged_trial_fails_alone_and_the_study_goes_on(tmp_path, monkeypatch, capsys):
    """Trial 0's first PPO update makes its parameters NaN: that trial ends failed with the
    reason, its run folder kept (status diverged) and named in the study's log; trials 1 and 2
    run, the best config is exported and the summary counts the diverged trial."""
    import torch
    from stable_baselines3 import PPO

    orig = PPO.train
    poisoned_runs: list[str] = []

    def poisoned(self):
        orig(self)
        if not poisoned_runs:  # the first update of the study (trial 0's) only
            poisoned_runs.append(self.tensorboard_log)
            with torch.no_grad():
                for p in self.policy.parameters():
                    p.fill_(float("nan"))

    monkeypatch.setattr(PPO, "train", poisoned)
    space = write_space(tmp_path, tiny_space(pruner={"type": "none"}))
    out = tmp_path / "study"
    argv = ["optimize", "--algo", "ppo", "--n-trials", "3", "--search", str(space), "--out", str(out)]
    assert train.main([*argv, "--study-name", "nan", "--vec", "dummy"]) == 0
    printed = capsys.readouterr()
    study = optuna.load_study(study_name="nan", storage=f"sqlite:///{out / 'study.db'}")
    states = [t.state for t in study.trials]
    assert states == [optuna.trial.TrialState.FAIL] + [optuna.trial.TrialState.COMPLETE] * 2
    failed = study.trials[0]
    run = Path(failed.user_attrs["run"])
    assert failed.user_attrs["failed"] == "diverged"
    assert failed.user_attrs["diverged"].startswith("non-finite policy parameters after the update")
    meta = agents.run_record.read_json(run / "run.json", "run")
    assert meta["status"] == "diverged" and meta["diverged"] == failed.user_attrs["diverged"]
    assert (run / "checkpoint").is_dir()  # the run folder is kept as the diverged run left it
    assert f"trial 0 fail: diverged ({run}): non-finite policy parameters" in printed.out
    assert "1 of 3 trials diverged" in printed.out and "Traceback" not in printed.err
    assert study.best_trial.number in (1, 2) and (out / "best.yaml").is_file()


POISON_SITECUSTOMIZE = """
import os
if os.environ.get("BALLBEAM_TEST_POISON_FIRST_UPDATE"):
    import torch
    from stable_baselines3 import PPO

    _train, _done = PPO.train, []

    def _poisoned(self):
        _train(self)
        if not _done:  # the first update in this process: its worker's first trial
            _done.append(True)
            with torch.no_grad():
                for p in self.policy.parameters():
                    p.fill_(float("nan"))

    PPO.train = _poisoned
"""


def test_diverged_trials_fail_alone_under_two_workers(tmp_path, monkeypatch, capsys):
    """Two worker processes on one SQLite study, each of whose first trial diverges (its first PPO
    update made NaN, injected into the spawned workers by a sitecustomize on their path): those two
    trials end failed as diverged, the study still finishes its 4 trials (the failed ones do not
    count, and two workers may finish a few more), exports its best config and the summary counts
    both diverged ones. About 30 s of CPU (two spawned workers import torch and SB3)."""
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(POISON_SITECUSTOMIZE)
    monkeypatch.setenv(
        "PYTHONPATH", os.pathsep.join([str(hook), *filter(None, [os.environ.get("PYTHONPATH")])])
    )
    monkeypatch.setenv("BALLBEAM_TEST_POISON_FIRST_UPDATE", "1")
    space = write_space(tmp_path, tiny_space(pruner={"type": "none"}))
    out = tmp_path / "study"
    argv = ["optimize", "--algo", "ppo", "--n-trials", "4", "--search", str(space), "--out", str(out)]
    assert train.main([*argv, "--study-name", "nan2", "--n-workers", "2", "--vec", "dummy"]) == 0
    printed = capsys.readouterr()
    study = optuna.load_study(study_name="nan2", storage=f"sqlite:///{out / 'study.db'}")
    failed = [t for t in study.trials if t.state == optuna.trial.TrialState.FAIL]
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(failed) == 2 and len(complete) >= 4, [t.state for t in study.trials]
    assert {t.user_attrs["worker"] for t in failed} == {t.user_attrs["worker"] for t in study.trials}
    for t in failed:
        assert t.user_attrs["failed"] == "diverged"
        meta = agents.run_record.read_json(Path(t.user_attrs["run"]) / "run.json", "run")
        assert meta["status"] == "diverged"
    assert re.search(rf"2 of {len(study.trials)} trials diverged", printed.out)
    assert "Traceback" not in printed.err and (out / "best.yaml").is_file()


@pytest.mark.parametrize(
    ("outcome", "error"),
    [(ZeroDivisionError("a defect of the code"), ZeroDivisionError), (1, RuntimeError)],
)
def test_a_defect_in_a_trial_still_ends_the_study(tmp_path, monkeypatch, outcome, error):
    """Only a diverged training (or a config the sampled values make invalid) fails one trial:
    an exception of another class, or an exit code train() never returns, ends the worker,
    the trial recorded failed."""
    import ballbeam_train.run

    def broken(opts):
        if isinstance(outcome, Exception):
            raise outcome
        return outcome

    monkeypatch.setattr(ballbeam_train.run, "train", broken)
    space = write_space(tmp_path, tiny_space())
    out = tmp_path / "study"
    argv = ["optimize", "--algo", "ppo", "--n-trials", "3", "--search", str(space), "--out", str(out)]
    with pytest.raises(error):
        train.main([*argv, "--study-name", "defect", "--vec", "dummy"])
    trials = optuna.load_study(study_name="defect", storage=f"sqlite:///{out / 'study.db'}").trials
    assert [t.state for t in trials] == [optuna.trial.TrialState.FAIL]
    assert "failed" not in trials[0].user_attrs
