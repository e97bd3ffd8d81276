"""evaluate.py end to end: main() on tiny scenarios in a temporary folder."""

from __future__ import annotations

import io
import json
import math
import os
import signal
import sqlite3
import sys
from pathlib import Path

import numpy as np
import pytest
from eval_cli import run, stored_runs
from helpers import signal_when

from ballbeam_env.scoring import episode_cost
from ballbeam_eval import store as store_mod
from ballbeam_eval.evaluation import replot
from ballbeam_eval.store import Store

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
AGENTS = HERE / "eval_agents.py"
LQR, PUSH, CRASH, INTERRUPT = (f"{AGENTS}:{n}" for n in ("lqr", "push", "crash", "interrupt"))


def trajectory(db: Path, run: dict) -> dict[str, np.ndarray]:
    with Store(db, create=False) as s:
        return s.trajectory(run)


def base(tmp_path: Path, *extra: str) -> list[str]:
    # (no oracle: its ratios are tested in test_oracle.py)
    return ["--db", tmp_path / "lb.sqlite", "--no-progress", "--safety-filter", "off", "--no-oracle", *extra]


def quick(capsys, tmp_path: Path, *agents: str, scenarios=("sine",), extra=()) -> tuple[int, str, str]:
    """One-second runs of ``agents`` on ``scenarios``, no plots, in-process (``--jobs 0``)."""
    args = ["--agents", *agents, "--scenarios", *scenarios, "--duration", "1", "--no-plots", "--jobs", "0"]
    return run(capsys, *base(tmp_path), *args, *extra)


# ---------------------------------------------------------------------------- runs and store
def test_runs_land_in_db_json_matches_and_plots_are_written(tmp_path, capsys):
    db = tmp_path / "lb.sqlite"
    code, out, err = run(
        capsys,
        *base(tmp_path),
        "--agents",
        LQR,
        PUSH,
        "--scenarios",
        "sine",
        "eval_random",
        "--seeds",
        "3",
        "--duration",
        "2",
        "--json",
        tmp_path / "runs.json",
        "--plots",
        tmp_path / "plots",
        "--jobs",
        "0",
    )
    assert code == 0, err
    stored = stored_runs(db)
    assert len(stored) == 2 * 2
    assert {(r["agent"], r["scenario"], r["seed"]) for r in stored} == {
        (a, s, 3) for a in (LQR, PUSH) for s in ("sine", "eval_random")
    }
    # The JSON is the database's rows, field for field (inf written as null).
    records = json.loads((tmp_path / "runs.json").read_text())
    by_id = {r["id"]: r for r in stored}
    assert len(records) == len(stored)
    for rec in records:
        row = by_id[rec["id"]]
        assert set(rec) == set(row)
        for key, value in row.items():
            if isinstance(value, float) and not math.isfinite(value):
                assert rec[key] is None, key
            else:
                assert rec[key] == value, key
    for r in stored:
        assert r["package_version"] and r["agent_hash"] and r["scenario_hash"] and r["evaluation"]
        assert r["backend"] == "sim" and r["safety_filter"] == 0 and r["duration"] == 2.0
        if r["agent"] == LQR:
            assert r["status"] == "completed" and r["steps"] == 200 and math.isfinite(r["total"])
        else:  # the pushing agent loses the ball: stored as failed with an infinite total
            assert r["status"] == "failed" and r["total"] == math.inf and r["stop_reason"]
    # Trajectories beside the database reproduce the stored score.
    with Store(db, create=False) as s:
        for r in stored:
            traj = s.trajectory(r)
            n = r["steps"] + 1
            assert (
                traj["t"].shape == (n,) and traj["state"].shape == (n, 4) and traj["estimate"].shape == (n, 4)
            )
            if r["status"] == "completed":
                cost = episode_cost(
                    traj["t"], traj["state"][:, 0], traj["z_ref"], traj["state"][:, 2], traj["u"]
                )
                for key in ("tracking", "energy", "safety", "total"):
                    assert cost[key] == pytest.approx(r[key], rel=1e-9, abs=1e-12), key
    assert (tmp_path / "lb_runs").is_dir()
    # The table, the leaderboard file and the figures.
    assert "| agent |" in out and "failed" in out and "sine [2 s]" in out
    assert (tmp_path / "lb.md").read_text().startswith("# BallBeam-v0 leaderboard")
    pngs = sorted(p.name for p in (tmp_path / "plots").glob("*.png"))
    assert len([p for p in pngs if not p.startswith(("compare__", "leaderboard"))]) == 4
    assert {"compare__sine__s3.png", "compare__eval_random__s3.png", "leaderboard.png"} <= set(pngs)
    assert all((tmp_path / "plots" / p).stat().st_size > 10_000 for p in pngs)


def test_in_process_one_worker_and_two_workers_give_the_same_numbers(tmp_path, capsys):
    """--jobs 0 (in this process), 1 and 2 store the same runs, digit for digit, trajectories too."""
    common = [
        "--agents",
        LQR,
        PUSH,
        "--scenarios",
        "square",
        "eval_random",
        "--seeds",
        "0,1",
        "--duration",
        "1",
        "--no-plots",
        "--no-progress",
        "--safety-filter",
        "off",
    ]
    out = {}
    for jobs in (0, 1, 2):
        db = tmp_path / f"j{jobs}.sqlite"
        code, _, err = run(capsys, *common, "--db", db, "--jobs", jobs, "--json", tmp_path / f"j{jobs}.json")
        assert code == 0, err
        out[jobs] = {(r["agent"], r["scenario"], r["seed"]): r for r in stored_runs(db)}
    assert out[0].keys() == out[1].keys() == out[2].keys() and len(out[1]) == 8
    for key, r1 in out[1].items():
        for jobs in (0, 2):
            r2 = out[jobs][key]
            for field in ("status", "tracking", "energy", "safety", "total", "steps", "stop_reason"):
                assert r1[field] == r2[field], (key, field, jobs)
            t1, t2 = trajectory(tmp_path / "j1.sqlite", r1), trajectory(tmp_path / f"j{jobs}.sqlite", r2)
            assert t1.keys() == t2.keys() and all(np.array_equal(t1[k], t2[k]) for k in t1), (key, jobs)
    # The JSON lists the runs in the same order either way.
    order = [
        [(r["agent"], r["scenario"], r["seed"]) for r in json.loads((tmp_path / f"j{j}.json").read_text())]
        for j in (0, 1, 2)
    ]
    assert order[0] == order[1] == order[2]


def test_presets_run_behind_the_safety_filter(tmp_path, capsys):
    code, out, err = run(
        capsys,
        "--db",
        tmp_path / "lb.sqlite",
        "--no-progress",
        "--agents",
        "lqr",
        "zero",
        "--scenarios",
        "safety",
        "--duration",
        "2",
        "--no-plots",
        "--jobs",
        "0",
    )
    assert code == 0, err
    r, z = stored_runs(tmp_path / "lb.sqlite")
    assert r["agent"] == "lqr" and r["agent_kind"] == "preset" and r["safety_filter"] == 1
    assert r["agent_config"]["preset"]["agent"] == "lqr"
    assert "safety_filter_stats" in r["extra"] and r["status"] == "completed"
    # The zero preset declines the filter (safety: false): stored as unfiltered, whatever was asked.
    assert z["agent"] == "zero" and z["safety_filter"] == 0 and "zero [no filter]" in out


def test_agent_exception_is_recorded_and_the_evaluation_goes_on(tmp_path, capsys):
    code, out, err = quick(capsys, tmp_path, CRASH, LQR)
    assert code == 1
    assert "this agent is broken" in err and "Traceback" not in err
    by_agent = {r["agent"]: r for r in stored_runs(tmp_path / "lb.sqlite")}
    assert by_agent[CRASH]["status"] == "error" and by_agent[CRASH]["total"] == math.inf
    assert "RuntimeError: this agent is broken" in by_agent[CRASH]["stop_reason"]
    assert by_agent[LQR]["status"] == "completed"
    assert "error" in out


def test_ctrl_c_keeps_finished_runs_and_exits_130(tmp_path, capsys):
    code, out, err = quick(
        capsys,
        tmp_path,
        LQR,
        INTERRUPT,
        scenarios=(
            "sine",
            "square",
        ),
        extra=(
            "--json",
            tmp_path / "runs.json",
        ),
    )
    assert code == 130
    stored = stored_runs(tmp_path / "lb.sqlite")
    assert [(r["agent"], r["scenario"], r["status"]) for r in stored] == [
        (LQR, "sine", "completed"),
        (LQR, "square", "completed"),
        (INTERRUPT, "sine", "interrupted"),  # the run in progress, up to Ctrl-C
    ]
    assert stored[2]["steps"] == 49 and stored[2]["total"] == math.inf
    with Store(tmp_path / "lb.sqlite", create=False) as s:
        assert s.trajectory(stored[2])["t"].shape == (50,)
    assert "interrupted: 2 of 4 runs" in out and "stored as 'interrupted'" in out
    assert len(json.loads((tmp_path / "runs.json").read_text())) == 3
    code, out, _ = run(capsys, "leaderboard", "--db", tmp_path / "lb.sqlite")
    assert code == 0 and INTERRUPT not in out  # an interrupted run is not a result


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_to_a_parallel_evaluation(tmp_path, sig):
    """A real Ctrl-C to the process group, or SIGTERM to the parent: the pool stops, finished runs
    stay, no temporary file is left, exit code 130."""
    db = tmp_path / "lb.sqlite"
    cmd = [
        sys.executable,
        str(ROOT / "evaluate.py"),
        "--db",
        str(db),
        "--no-progress",
        "--safety-filter",
        "off",
        "--agents",
        f"{AGENTS}:slow",  # 2.5 s of sleep per run: the signal comes long before the end, even under load
        "--scenarios",
        "sine",
        "--seeds",
        "0-39",
        "--duration",
        "5",
        "--no-plots",
        "--jobs",
        "2",
    ]

    def two_runs_stored() -> bool:
        if not db.exists():
            return False
        try:
            with sqlite3.connect(db, timeout=1) as conn:
                return conn.execute("SELECT count(*) FROM runs").fetchone()[0] >= 2
        except sqlite3.Error:
            return False

    proc, out, err = signal_when(cmd, tmp_path, two_runs_stored, sig, "no run finished in time")
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    stored = stored_runs(db)
    assert 2 <= len(stored) < 40
    assert all(r["status"] == "completed" and r["steps"] == 500 for r in stored)
    assert "interrupted" in out
    assert not list(tmp_path.rglob("*.tmp"))


def test_animate_writes_a_gif(tmp_path, capsys):
    from PIL import Image

    code, _, err = run(
        capsys,
        *base(tmp_path),
        "--agents",
        LQR,
        "--scenarios",
        "tester",
        "--duration",
        "1",
        "--plots",
        tmp_path / "plots",
        "--animate",
        "--jobs",
        "0",
    )
    assert code == 0, err
    (gif,) = (tmp_path / "plots").glob("*.gif")
    with Image.open(gif) as img:
        assert img.n_frames == 11  # 1 s at 10 frames per second, both ends included
        assert img.size == (450, 300)


# ---------------------------------------------------------------------------- leaderboard command
def test_leaderboard_command_formats(tmp_path, capsys):
    db = tmp_path / "lb.sqlite"
    code, _, err = quick(
        capsys,
        tmp_path,
        LQR,
        PUSH,
        scenarios=(
            "sine",
            "eval_random",
        ),
        extra=(
            "--seeds",
            "0,1",
        ),
    )
    assert code == 0, err
    (tmp_path / "lb.md").unlink()
    code, out, err = run(capsys, "leaderboard", "--db", db)
    assert code == 0, err
    assert (tmp_path / "lb.md").exists()
    header = out.splitlines()[0]
    assert header == "| agent | sine [1 s] | eval_random [1 s] |"
    lqr_line = next(line for line in out.splitlines() if line.startswith(f"| {LQR} [no filter] |"))
    assert "±" in lqr_line  # two seeds: mean ± std
    code, out, err = run(capsys, "leaderboard", "--db", db, "--format", "json")
    entries = json.loads(out)
    assert {(e["agent"], e["scenario"]) for e in entries} == {
        (a, s) for a in (LQR, PUSH) for s in ("sine", "eval_random")
    }
    stored = stored_runs(db)
    for e in entries:
        totals = [r["total"] for r in stored if r["agent"] == e["agent"] and r["scenario"] == e["scenario"]]
        assert e["n"] == 2
        if e["agent"] == PUSH:
            assert e["failed"] == 2 and e["total_mean"] is None
        else:
            assert e["total_mean"] == pytest.approx(np.mean(totals))
            assert e["total_std"] == pytest.approx(np.std(totals))
    code, _, err = run(capsys, "leaderboard", "--db", db, "--plot", tmp_path / "lb.png")
    assert code == 0 and (tmp_path / "lb.png").stat().st_size > 10_000, err
    code, out, err = run(capsys, "leaderboard", "--db", db, "--format", "csv")
    lines = out.strip().splitlines()
    assert lines[0].startswith("agent,label,agent_hash,scenario") and len(lines) == 5


def test_rerunning_a_seed_replaces_it_on_the_leaderboard(tmp_path, capsys):
    db = tmp_path / "lb.sqlite"
    for _ in range(2):
        code, _, err = quick(capsys, tmp_path, LQR)
        assert code == 0, err
    assert len(stored_runs(db)) == 2
    code, out, _ = run(capsys, "leaderboard", "--db", db, "--format", "json")
    (entry,) = json.loads(out)
    assert entry["n"] == 1 and len(entry["run_ids"]) == 1


def test_plot_command_replots_stored_runs(tmp_path, capsys):
    db = tmp_path / "lb.sqlite"
    code, _, err = quick(capsys, tmp_path, LQR, PUSH)
    assert code == 0, err
    code, out, err = run(capsys, "plot", "--db", db, "--out", tmp_path / "again")
    assert code == 0, err
    names = sorted(p.name for p in (tmp_path / "again").glob("*.png"))
    assert len(names) == 3 and "compare__sine__s0.png" in names


@pytest.mark.parametrize("damage", ["truncate", "garble", "delete"])
def test_plot_skips_a_run_whose_trajectory_is_unreadable(tmp_path, capsys, damage):
    """One truncated, garbled or missing .npz costs its run's figure only: a one-line warning
    naming the run, the other figures written, exit code 1 (EXIT_CODES)."""
    db = tmp_path / "lb.sqlite"
    code, _, err = quick(capsys, tmp_path, LQR, PUSH)
    assert code == 0, err
    bad = next(r for r in stored_runs(db) if r["agent"] == PUSH)
    path = tmp_path / bad["trajectory"]
    if damage == "truncate":
        os.truncate(path, 60)
    elif damage == "garble":
        path.write_bytes(path.read_bytes()[:200] + b"x" * 5000)
    else:
        path.unlink()
    code, out, err = run(capsys, "plot", "--db", db, "--out", tmp_path / "again")
    assert code == 1, err
    assert "Traceback" not in err
    (warning,) = [ln for ln in err.splitlines() if "skipped" in ln]
    assert warning.startswith(f"warning: skipped {PUSH} on sine (seed 0): ") and path.name in warning
    names = sorted(p.name for p in (tmp_path / "again").glob("*.png"))
    assert len(names) == 1 and "1 figures written" in out and "1 run skipped" in out
    figures = replot(db, tmp_path / "lib", out=io.StringIO())  # the library: the figures, the runs left out
    assert len(figures) == 1 and len(figures.skipped) == 1 and PUSH in figures.skipped[0]
    for other in stored_runs(db):
        (tmp_path / other["trajectory"]).unlink(missing_ok=True)
    code, _, err = run(capsys, "plot", "--db", db, "--out", tmp_path / "none")
    assert code == 2 and "no stored run with a trajectory matches" in err and "unreadable" in err


def test_learned_agent_brings_its_observation_layout(tmp_path, capsys, monkeypatch):
    """``ppo:PATH`` goes through agents.load; the env takes the agent's layout, the scenario's rest."""
    import agents

    model = tmp_path / "run"
    model.mkdir()
    (model / "model.zip").write_bytes(b"weights")
    seen = {}

    class Fake:
        env_kwargs = {
            "observation": "state",
            "preview_points": 5,
            "preview_horizon": 0.5,
            "plant": "friction",
            "duration": 10.0,
        }

        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            seen["size"] = np.asarray(obs).shape
            return np.zeros(1, dtype=np.float32), state

    def fake_load(path, algo=None, safety=False, device="cpu"):
        seen["load"] = (str(path), algo)
        return Fake()

    monkeypatch.setattr(agents, "load", fake_load)
    code, _, err = quick(capsys, tmp_path, f"ppo:{model}")
    assert code == 0, err
    assert seen["load"] == (str(model), "ppo")
    assert seen["size"] == (4 + 5 + 5,)  # the state layout with 5 preview points
    (r,) = stored_runs(tmp_path / "lb.sqlite")
    assert r["agent"] == f"ppo:{model}" and r["agent_kind"] == "ppo" and len(r["agent_hash"]) == 12
    assert r["duration"] == 1.0 and r["agent_config"]["sha256"]
    assert r["scenario_config"]["env"]["plant"] == "ideal"  # the scenario's plant, not the training one


# ---------------------------------------------------------------------------- bad input
def bad(capsys, tmp_path, *args) -> str:
    code, out, err = run(capsys, "--db", tmp_path / "lb.sqlite", "--no-progress", "--no-plots", *args)
    assert code == 2, (out, err)
    assert "Traceback" not in err
    return err


def test_unknown_agent_lists_the_known_ones(tmp_path, capsys):
    err = bad(capsys, tmp_path, "--agents", "nope")
    assert "unknown agent 'nope'" in err and "pid_lqr" in err and "ppo:PATH" in err
    assert not (tmp_path / "lb.sqlite").exists()


def test_unknown_scenario_lists_the_known_ones(tmp_path, capsys):
    err = bad(capsys, tmp_path, "--agents", LQR, "--scenarios", "nope")
    assert "unknown scenario 'nope'" in err and "eval_random" in err and "course" in err


@pytest.mark.parametrize(
    "spec, message",
    [
        ("ppo:{tmp}/missing", "no such model file"),
        ("sac:{tmp}/corrupt.zip", "cannot load sac:"),
        ("no_such_module_xyz:make", "cannot import module 'no_such_module_xyz'"),
        ("{agents}:no_such_factory", "has no attribute 'no_such_factory'"),
    ],
)
def test_bad_agent_files(tmp_path, capsys, spec, message):
    (tmp_path / "corrupt.zip").write_bytes(b"not a zip file at all")
    err = bad(capsys, tmp_path, "--agents", spec.format(tmp=tmp_path, agents=AGENTS))
    assert message in err


def test_a_factory_that_returns_no_agent(tmp_path, capsys):
    code, _, err = quick(capsys, tmp_path, f"{AGENTS}:not_an_agent")
    assert code == 1 and "has no predict" in err


@pytest.mark.parametrize(
    "text, expected",
    [
        ("reference: sine\nx0: [0, 0, 0, 0\nduration: 5\n", ["bad.yaml:3", "malformed YAML"]),
        ("reference: sine\nduration: 5\ncolour: red\n", ["bad.yaml:3", "unknown key 'colour'"]),
        (
            "reference: sine\nhardware:\n  z_std: 0.001\n  z_std_servo_end: -1\n",
            ["bad.yaml:4", "key 'hardware.z_std_servo_end'", "allowed [0.0, 1.0]"],
        ),
        (
            "reference:\n  segments:\n    - {kind: sine, amplitude: 0.1}\n    - {kind: sine, amplitude: 0.9}\n",
            ["bad.yaml:4", "key 'reference.segments[1]", "amplitude"],
        ),
        ("reference: sine\nduration: 1.005\n", ["bad.yaml:2", "key 'duration'", "whole number of dt"]),
        ("reference: sine\nx0: [0, 0, -55 degrees, 0]\n", ["bad.yaml:2", "x0[2]"]),
        ("reference: sine\nseeds: [1, -2]\n", ["bad.yaml:2", "key 'seeds'"]),
        ("duration: 5\n", ["bad.yaml:1", "'reference' is required"]),
    ],
)
def test_malformed_scenario_yaml_names_file_line_and_key(tmp_path, capsys, text, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    err = bad(capsys, tmp_path, "--agents", LQR, "--scenarios", path)
    for part in expected:
        assert part in err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--backend", "moon"], "unknown backend 'moon'; available: ['sim', 'rig']"),
        (["--rig", "emulator"], "--rig is for --backend rig"),
        (["--backend", "rig"], "--backend rig needs --rig SPEC, one of ['emulator', 'serial:PORT'"),
        (["--backend", "rig", "--rig", "usb:0"], "got 'usb:0'"),
        (["--backend", "rig", "--rig", "emulator,latency"], "must be key=value"),
        (["--duration", "0.015"], "whole number of dt"),
        (["--duration", "-1"], "positive number of seconds"),
        (["--seeds", "x"], "seeds"),
        (["--jobs", "-1"], "expected 0 or a positive integer, got -1"),
    ],
)
def test_bad_options(tmp_path, capsys, args, message):
    err = bad(capsys, tmp_path, "--agents", LQR, "--scenarios", "sine", *args)
    assert message in err


def test_locked_database(tmp_path, capsys, monkeypatch):
    db = tmp_path / "lb.sqlite"
    Store(db).close()
    monkeypatch.setattr(store_mod, "LOCK_TIMEOUT", 0.1)
    holder = sqlite3.connect(db, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")
    try:
        err = bad(capsys, tmp_path, "--agents", LQR, "--scenarios", "sine", "--duration", "1")
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    assert "is locked by another process" in err and "--db" in err


def test_database_from_a_newer_schema_or_not_a_leaderboard(tmp_path, capsys):
    db = tmp_path / "lb.sqlite"
    Store(db).close()
    with sqlite3.connect(db) as conn:
        conn.execute("PRAGMA user_version = 99")
    err = bad(capsys, tmp_path, "--agents", LQR, "--scenarios", "sine")
    assert "schema version 99" in err and "Upgrade ballbeam-env" in err
    db.unlink()
    with sqlite3.connect(db) as conn:
        conn.execute("CREATE TABLE notes (x TEXT)")
    assert "not a BallBeam leaderboard" in bad(capsys, tmp_path, "--agents", LQR, "--scenarios", "sine")
    db.write_bytes(b"garbage " * 100)
    assert "not an SQLite database" in bad(capsys, tmp_path, "--agents", LQR, "--scenarios", "sine")
    code, _, err = run(capsys, "leaderboard", "--db", tmp_path / "missing.sqlite")
    assert code == 2 and "no leaderboard database" in err


def test_database_from_an_older_schema_is_migrated(tmp_path, capsys, monkeypatch):
    db = tmp_path / "lb.sqlite"
    code, _, err = quick(capsys, tmp_path, LQR)
    assert code == 0, err
    old = store_mod.SCHEMA_VERSION
    monkeypatch.setattr(store_mod, "SCHEMA_VERSION", old + 1)
    monkeypatch.setattr(
        store_mod, "MIGRATIONS", {**store_mod.MIGRATIONS, old: ("ALTER TABLE runs ADD COLUMN note TEXT",)}
    )
    code, _, err = quick(capsys, tmp_path, LQR, scenarios=("square",))
    assert code == 0, err
    assert (tmp_path / f"lb.sqlite.bak-v{old}").exists()
    with Store(db, create=False) as s:
        assert s.version == old + 1
        got = s.runs()
    assert [r["scenario"] for r in got] == ["sine", "square"] and got[0]["note"] is None


@pytest.mark.slow
def test_rig_emulator_backend(tmp_path, capsys):
    """The same agent and scenario file on the rig emulator, in real time (needs a quiet machine)."""
    code, out, err = run(
        capsys,
        *base(tmp_path),
        "--backend", "rig", "--rig", "emulator,u_max=4", "--agents", LQR, "--scenarios", "sine_hw",
        "--seeds", "0", "--duration", "2", "--no-plots", "--jobs", "2",
    )  # fmt: skip
    assert code == 0, err
    (r,) = stored_runs(tmp_path / "lb.sqlite")
    assert r["backend"] == "rig" and r["backend_options"] == {"rig": "emulator,u_max=4"}
    assert r["status"] == "completed" and r["steps"] == 200 and r["extra"]["u_max"] == 4.0
    with Store(tmp_path / "lb.sqlite", create=False) as s:
        traj = s.trajectory(r)
    assert "state" not in traj and traj["measurement"].shape == (201, 2)
    assert "note: --backend rig runs one run at a time" in out


def test_unwritable_paths(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    for args, message in (
        (["--db", tmp_path / "file" / "lb.sqlite"], "cannot create the folder of"),
        (["--json", tmp_path / "file" / "runs.json"], "--json: cannot create"),
        (["--plots", tmp_path / "file" / "plots"], "--plots: cannot create"),
    ):
        code, _, err = run(capsys, "--no-progress", "--db", tmp_path / "lb.sqlite", "--agents", LQR, *args)
        assert code == 2 and message in err and "Traceback" not in err


def test_module_callable_from_the_current_folder(tmp_path, capsys, monkeypatch):
    (tmp_path / "my_controller.py").write_text((AGENTS).read_text())
    monkeypatch.chdir(tmp_path)
    code, out, err = run(capsys, *base(tmp_path), "--agents", "my_controller:lqr", "--scenarios", "sine",
                         "--duration", "1", "--no-plots", "--jobs", "0")  # fmt: skip
    assert code == 0, err
    (r,) = stored_runs(tmp_path / "lb.sqlite")
    assert r["agent"] == "my_controller:lqr" and r["agent_kind"] == "callable" and r["status"] == "completed"
    assert len(r["agent_config"]["source_sha256"]) == 64


def test_a_factory_behind_its_own_filter_is_not_filtered_again(tmp_path, capsys):
    # The factory's filter lets the push take the ball to 0.24 m; a second, default filter around
    # it (the old behaviour) held the ball at its own 0.18 m wall, overriding the user's settings.
    args = ["--db", tmp_path / "lb.sqlite", "--no-progress", "--no-oracle", "--safety-filter", "on"]
    code, _, err = run(capsys, *args, "--agents", f"{AGENTS}:push_behind_own_filter",
                       "--scenarios", "sine", "--duration", "4", "--no-plots", "--jobs", "0")  # fmt: skip
    assert code == 0, err
    (r,) = stored_runs(tmp_path / "lb.sqlite")
    assert r["status"] == "completed" and r["safety_filter"] == 1
    assert r["safety"] > 0.0  # the ball passed 0.19 m, as the factory's own wall allows
    assert r["extra"]["safety_filter_config"]["z_max"] == 0.24  # and the run records that wall


def test_no_trajectories(tmp_path, capsys):
    code, _, err = run(capsys, *base(tmp_path), "--agents", LQR, "--scenarios", "sine", "--duration", "1",
                       "--no-plots", "--jobs", "0", "--no-trajectories")  # fmt: skip
    assert code == 0, err
    (r,) = stored_runs(tmp_path / "lb.sqlite")
    assert r["trajectory"] is None and not (tmp_path / "lb_runs").exists()
    code, _, err = run(capsys, "plot", "--db", tmp_path / "lb.sqlite")
    assert code == 2 and "no stored run with a trajectory" in err


def test_a_worker_that_dies_costs_its_run_only(tmp_path, capsys):
    """os._exit in one run kills its worker: that run is an error, a new worker runs the rest."""
    die = f"{AGENTS}:die"
    code, out, err = run(capsys, *base(tmp_path), "--agents", die, LQR, "--scenarios", "sine", "square",
                         "--duration", "1", "--no-plots", "--jobs", "2")  # fmt: skip
    assert code == 1, err
    assert "Traceback" not in err and "worker process died" in err and "exit code 3" in err
    got = {(r["agent"], r["scenario"]): r for r in stored_runs(tmp_path / "lb.sqlite")}
    assert len(got) == 4
    for scenario in ("sine", "square"):
        assert got[(die, scenario)]["status"] == "error" and got[(die, scenario)]["total"] == math.inf
        assert "exit code 3" in got[(die, scenario)]["stop_reason"]
        assert got[(LQR, scenario)]["status"] == "completed"


def test_list_and_leaderboard_filters(tmp_path, capsys):
    code, out, _ = run(capsys, "list")
    assert code == 0 and "pid_lqr" in out and "eval_random_hw" in out and "module:callable" in out
    db = tmp_path / "lb.sqlite"
    code, _, err = run(capsys, *base(tmp_path), "--agents", LQR, PUSH, "--scenarios", "sine", "square",
                       "--duration", "1", "--no-plots", "--jobs", "0")  # fmt: skip
    assert code == 0, err
    code, out, _ = run(
        capsys, "leaderboard", "--db", db, "--agents", LQR, "--scenarios", "square", "--format", "json"
    )
    assert [(e["agent"], e["scenario"]) for e in json.loads(out)] == [(LQR, "square")]
