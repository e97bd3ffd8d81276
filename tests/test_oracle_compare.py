"""``evaluate.py oracle``: the oracle of one run beside agents' runs (ballbeam_eval.oracle_compare)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("casadi")

from eval_cli import run  # noqa: E402

from ballbeam_eval.oracle_compare import Trace, window_table  # noqa: E402


def test_the_oracle_beside_two_agents_on_two_seconds_of_sine(capsys, tmp_path):
    code, out, err = run(
        capsys, "oracle", "--scenario", "sine", "--agents", "pid_lqr", "zero", "pid_lqr", "--duration", 2,
        "--edges", 0, 1, 2, "--window", 0.5, 2, "--budget", 120, "--out", tmp_path,
    )  # fmt: skip
    assert code == 0, err
    (js,) = tmp_path.glob("oracle_sine_*_s0.json")  # named after the scenario and its settings' hash
    data = json.loads(js.read_text())
    assert js.with_suffix(".png").stat().st_size > 10_000
    runs = {r["name"]: r for r in data["runs"]}
    assert set(runs) == {"oracle", "pid_lqr", "zero [no filter]"}  # (the zero preset refuses the filter)
    assert data["oracle"]["status"] == "solved"
    # the oracle is the optimum: no agent beats it; the 0 V agent loses the ball
    assert runs["oracle"]["total"] <= runs["pid_lqr"]["total"]
    zero = runs["zero [no filter]"]
    assert zero["status"] == "ball off the beam" and zero["total"] is None  # infinity, as JSON null
    # the windows' shares add up to each completed run's costs
    for name in ("oracle", "pid_lqr"):
        rows = [w for w in data["windows"] if w["run"] == name]
        assert [(w["t0"], w["t1"]) for w in rows] == [(0.0, 1.0), (1.0, 2.0)]
        assert sum(w["tracking"] for w in rows) == pytest.approx(runs[name]["tracking"], rel=1e-9)
        assert sum(w["energy"] for w in rows) == pytest.approx(runs[name]["energy"], rel=1e-9)
        assert all(w["travel"] > 0.0 for w in rows)
    assert "| 0-1 |" in out and "**" in out


def test_window_table_shares_and_servo_travel():
    t = np.arange(5) * 0.5
    tr = Trace(
        "x", t, z=np.array([0.0, 0.1, 0.1, 0.0, 0.0]), z_ref=np.zeros(5),
        theta=np.array([0.0, 0.2, -0.1, -0.1, 0.0]), u=np.array([1.0, 0.0, 2.0, 0.0, 0.0]),
        status="completed", tracking=0.0, energy=0.0, safety=0.0, total=0.0,
    )  # fmt: skip
    rows = window_table([tr], [0.0, 1.0, 2.0], horizon=2.0)
    assert [(r["t0"], r["t1"]) for r in rows] == [(0.0, 1.0), (1.0, 2.0)]
    # samples 0, 1 in the first window; 2, 3, 4 in the last (its end included)
    assert rows[0]["tracking"] == pytest.approx(1800 * 0.01 * 0.5 / 2.0)
    assert rows[1]["tracking"] == pytest.approx(1800 * 0.01 * 0.5 / 2.0)
    assert rows[0]["energy"] == pytest.approx(5 * 1.0 * 0.5 / 2.0)
    assert rows[1]["energy"] == pytest.approx(5 * 4.0 * 0.5 / 2.0)
    assert rows[0]["travel"] == pytest.approx(0.2)
    assert rows[1]["travel"] == pytest.approx(0.1)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--scenario", "hardware", "--agents", "pid_lqr"], "names one scenario"),
        (["--scenario", "nope", "--agents", "pid_lqr"], "nope"),
        (["--scenario", "sine", "--agents", "nope", "--duration", 1], "unknown agent 'nope'"),
        (["--scenario", "sine", "--agents", "pid_lqr", "--duration", 1, "--edges", 0, 3], "within 0-1 s"),
        (["--scenario", "sine", "--agents", "pid_lqr", "--duration", 1, "--edges", 1, 0], "must increase"),
        (["--scenario", "sine", "--agents", "pid_lqr", "--budget", 0], "--budget"),
        (["--scenario", "sine", "--agents", "pid_lqr", "--budget", "nan"], "--budget"),
        (["--scenario", "sine", "--agents", "pid_lqr", "--seed", -1], "--seed"),
        (["--scenario", "sine", "--agents", "pid_lqr", "--duration", 1, "--edges", 0, "nan"], "finite"),
        (["--scenario", "sine", "--agents", "pid_lqr", "--duration", 1, "--window", 0, "inf"], "finite"),
        (
            ["--scenario", "sine", "--agents", "pid_lqr", "--duration", 1, "--window", 5, 10],
            "after the run's end",
        ),
    ],
)
def test_bad_input_is_a_usage_error(capsys, tmp_path, args, message):
    code, out, err = run(capsys, "oracle", *args, "--out", tmp_path)
    assert code == 2
    assert message in err
    assert not list(tmp_path.iterdir())  # nothing written


def test_the_scenario_s_weights_and_the_safety_cost(capsys, tmp_path):
    """A scenario with its own score weights: the windows' shares add up to the runs' costs under
    those weights; an unsafe run's total shows its safety cost; the JSON is strict."""
    from ballbeam_eval.scenarios import scenario_dir

    text = (scenario_dir() / "safety.yaml").read_text().replace("level: 0.19", "level: 0.21")
    path = tmp_path / "unsafe.yaml"
    path.write_text(text + "weights: {tracking: 900.0, energy: 10.0}\n")
    code, out, err = run(
        capsys, "oracle", "--scenario", path, "--agents", "pid_lqr", "zero", "--duration", 3,
        "--safety-filter", "off", "--budget", 120, "--out", tmp_path / "out",
    )  # fmt: skip
    assert code == 0, err
    (js,) = (tmp_path / "out").glob("*.json")
    data = json.loads(js.read_text(), parse_constant=lambda c: pytest.fail(f"non-standard JSON: {c}"))
    runs = {r["name"]: r for r in data["runs"]}
    pid = runs["pid_lqr [no filter]"]
    assert pid["safety"] == 10.0 and "(safety)" in out
    assert runs["zero [no filter]"]["total"] is None  # stopped early: infinity, written as null
    rows = [w for w in data["windows"] if w["run"] == "pid_lqr [no filter]"]
    assert sum(w["tracking"] for w in rows) == pytest.approx(pid["tracking"], rel=1e-9)
    assert sum(w["energy"] for w in rows) == pytest.approx(pid["energy"], rel=1e-9)
