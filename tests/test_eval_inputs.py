"""evaluate.py refuses bad input before any run: exit code 2, a message naming what is wrong,
nothing stored (the database is not even created)."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from eval_cli import run

ROOT = Path(__file__).resolve().parent.parent


def refused(capsys, tmp_path: Path, *args: str) -> str:
    """``evaluate.py ARGS`` must exit 2 with a message, no traceback, and no database written."""
    db = tmp_path / "lb.sqlite"
    code, out, err = run(capsys, "--db", db, "--no-progress", "--no-oracle", "--jobs", "0", *args)
    assert code == 2, (out, err)
    assert "Traceback" not in err and err.startswith("evaluate.py: error: ")
    assert not db.exists()
    return err


@pytest.fixture
def configs(tmp_path, monkeypatch) -> Path:
    """A ``$BALLBEAM_CONFIGS`` copy of the shipped configs."""
    copy = tmp_path / "configs"
    shutil.copytree(ROOT / "configs", copy, ignore=shutil.ignore_patterns("__pycache__", "*.py"))
    monkeypatch.setenv("BALLBEAM_CONFIGS", str(copy))
    return copy


@pytest.mark.parametrize(
    "params, message",
    [
        ("{kp1: -5, bogus: 1}", "unknown key(s) ['bogus'] in the parameters of agent 'mine2'"),
        ("{kp1: -5}", "pid_lqr.kp1 = -5 is out of range"),
        ("{Q: [1, 2, 3]}", "pid_lqr.Q must have 2 entries, got 3"),
    ],
)
def test_a_preset_with_bad_parameters_is_refused_before_any_run(tmp_path, capsys, configs, params, message):
    (configs / "agents" / "mine2.yaml").write_text(f"agent: pid_lqr\nparams: {params}\n")
    err = refused(
        capsys, tmp_path, "--agents", "mine2", "--scenarios", "sine", "--seeds", "0-2", "--duration", "0.2"
    )
    assert message in err and "mine2.yaml" in err


def test_a_preset_with_bad_safety_settings_is_refused_before_any_run(tmp_path, capsys, configs):
    (configs / "agents" / "mine2.yaml").write_text("agent: pid_lqr\nsafety: {colour: red}\n")
    err = refused(capsys, tmp_path, "--agents", "mine2", "--scenarios", "sine", "--duration", "0.2")
    assert "unknown key(s) ['colour'] in safety" in err and "mine2.yaml" in err


def test_a_learned_agent_without_the_rl_stack_says_so(tmp_path):
    """torch and stable-baselines3 blocked (as without the RL extra): a missing package is named
    as such, not taken for a corrupt model file."""
    from test_default_leaderboard import BLOCKER  # the import hook of the no-RL tests

    argv = ["--agents", "ppo:pretrained/ppo", "--scenarios", "sine", "--duration", "0.2", "--jobs", "0"]
    argv += ["--no-oracle", "--no-progress", "--db", str(tmp_path / "lb.sqlite")]
    proc = subprocess.run(
        [sys.executable, "-c", BLOCKER, *argv], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and "corrupt" not in proc.stderr
    assert "cannot load ppo:pretrained/ppo: learned agents need the RL extra: " in proc.stderr
    assert "No module named 'torch'" in proc.stderr or "stable_baselines3" in proc.stderr
    assert "pip install" in proc.stderr
    assert not (tmp_path / "lb.sqlite").exists()


@pytest.mark.parametrize(
    "rig, message",
    [
        ("serial:", "--rig 'serial:': give the port after 'serial:'"),
        ("serial: ,u_max=3", "give the port after 'serial:'"),
        ("quanser:", "--rig 'quanser:': give the card after 'quanser:'"),
        ("quanser:,quanser.x=1", "give the card after 'quanser:'"),
        ("emulator:3", "the emulator takes no argument"),
    ],
)
def test_a_rig_spec_without_its_port_or_card_is_a_usage_error(tmp_path, capsys, rig, message):
    err = refused(
        capsys, tmp_path, "--agents", "zero", "--scenarios", "sine", "--backend", "rig", "--rig", rig
    )
    assert message in err


@pytest.mark.parametrize("command", [[], ["list"]])
def test_a_wrong_configs_folder_is_a_usage_error(tmp_path, capsys, monkeypatch, command):
    """Not an empty list of presets and scenarios: the variable and the path named, exit 2."""
    missing = tmp_path / "nonexistent"
    monkeypatch.setenv("BALLBEAM_CONFIGS", str(missing))
    if command:
        code, out, err = run(capsys, *command)
        assert code == 2 and "Traceback" not in err and out == "", (out, err)
    else:
        err = refused(capsys, tmp_path, "--scenarios", "sine")  # the default agents: every preset
    assert f"$BALLBEAM_CONFIGS={missing} is not a folder" in err
    err = refused(capsys, tmp_path, "--agents", "zero", "--scenarios", "sine")
    assert f"$BALLBEAM_CONFIGS={missing} is not a folder" in err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--oracle-budget", "nan"], "argument --oracle-budget: expected a finite number of seconds >= 0"),
        (["--oracle-budget", "-5"], "argument --oracle-budget: expected a finite number of seconds >= 0"),
        (["--oracle-budget", "inf"], "argument --oracle-budget: expected a finite number of seconds >= 0"),
        (["--oracle-budget", "x"], "argument --oracle-budget: expected seconds, got 'x'"),
    ],
)
def test_a_bad_oracle_budget_is_a_usage_error(tmp_path, capsys, args, message):
    code, _, err = run(
        capsys, "--db", tmp_path / "lb.sqlite", "--agents", "zero", "--scenarios", "sine", *args
    )
    assert code == 2 and message in err and "Traceback" not in err
    assert not (tmp_path / "lb.sqlite").exists()


@pytest.mark.parametrize("budget", [math.nan, -5.0, math.inf])
def test_the_library_refuses_a_bad_oracle_budget_too(tmp_path, budget):
    from ballbeam_eval.evaluation import EvalOptions, UserError, evaluate

    opts = EvalOptions(
        agents=["zero"], scenarios=["sine"], db=tmp_path / "lb.sqlite", oracle_budget=budget, jobs=0
    )
    with pytest.raises(UserError, match="oracle_budget"):
        evaluate(opts)
    assert not (tmp_path / "lb.sqlite").exists()


@pytest.mark.parametrize("budget", ["nan", "-1", "0"])
def test_the_oracle_command_wants_a_positive_budget(tmp_path, capsys, budget):
    code, _, err = run(
        capsys, "oracle", "--scenario", "sine", "--agents", "zero", "--budget", budget, "--out", tmp_path
    )
    assert code == 2 and "argument --budget: expected a positive number of seconds" in err
    assert not list(tmp_path.iterdir())


def test_help_and_list_name_the_groups_from_the_scenarios_tags(tmp_path, capsys, configs):
    """Every tag of the scenario files is a group (robust included), none hard-coded."""
    code, out, _ = run(capsys, "--help")
    assert code == 0 and "groups (course, hardware, robust, all)" in " ".join(out.split())
    (configs / "scenarios" / "mine.yaml").write_text("reference: sine\ntags: [course, night]\norder: 5\n")
    code, out, _ = run(capsys, "--help")
    assert code == 0 and "groups (course, night, hardware, robust, all)" in " ".join(out.split())
    code, out, _ = run(capsys, "list")
    assert code == 0
    groups = out.split("groups (")[1].splitlines()[1:]
    assert [g.split()[0] for g in groups] == ["course", "night", "hardware", "robust", "all"]
    assert (
        groups[0].split(None, 1)[1]
        == "mine, sine, square, tester, eval_random, safety (the default leaderboard)"
    )
    assert groups[3].split() == ["robust", "robust_hw"]
    (configs / "scenarios" / "mine.yaml").write_text(
        "reference: sine\ntags: 3\n"
    )  # a bad file: help still works
    code, out, _ = run(capsys, "--help")
    assert code == 0 and "groups (see `evaluate.py list`)" in " ".join(out.split())


def test_jobs_are_capped_and_the_summary_counts_the_workers_that_ran(tmp_path, capsys):
    """--jobs 1000 for two runs: a note on the cap (4x the cores), and the totals say 2 jobs, the
    worker processes that really ran (one per run at most), not the 1000 asked for."""
    from ballbeam_eval.workers import usable_cores

    code, out, err = run(capsys, "--db", tmp_path / "lb.sqlite", "--no-progress", "--no-oracle", "--no-plots",
                         "--agents", "zero", "lqr", "--scenarios", "sine", "--duration", "0.2", "--jobs", "1000")  # fmt: skip
    assert code == 0, err
    cap = 4 * usable_cores()
    assert f"note: --jobs 1000 capped at {cap} (4x the {usable_cores()} cores this process may use)" in out
    (totals,) = [ln for ln in out.splitlines() if ln.startswith("2 runs")]
    assert " with 2 jobs " in totals, totals


def test_one_model_spelled_three_ways_is_one_agent(tmp_path, monkeypatch):
    """``ppo:DIR``, ``ppo:DIR/`` and ``ppo:./x/../DIR`` name one agent (one leaderboard row)."""
    pytest.importorskip("stable_baselines3")
    from ballbeam_eval.agent_specs import parse_agent

    shipped = Path(__file__).resolve().parents[1] / "pretrained" / "ppo"
    monkeypatch.chdir(shipped.parents[1])
    specs = [
        parse_agent(s) for s in ("ppo:pretrained/ppo", "ppo:pretrained/ppo/", "ppo:./x/../pretrained/ppo")
    ]
    specs.append(parse_agent(f"ppo:{shipped}"))
    assert {s.name for s in specs} == {"ppo:pretrained/ppo"}
    assert len({json.dumps(s.config, sort_keys=True) for s in specs}) == 1
