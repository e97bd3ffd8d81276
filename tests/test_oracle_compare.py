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
        capsys, "oracle", "--scenario", "sine", "--agents", "pid_lqr", "zero", "--duration", 2,
        "--edges", 0, 1, 2, "--window", 0.5, 2, "--budget", 120, "--out", tmp_path,
    )  # fmt: skip
    assert code == 0, err
    data = json.loads((tmp_path / "oracle_sine_s0.json").read_text())
    assert (tmp_path / "oracle_sine_s0.png").stat().st_size > 10_000
    runs = {r["name"]: r for r in data["runs"]}
    assert set(runs) == {"oracle", "pid_lqr", "zero"}
    assert data["oracle"]["status"] == "solved"
    # the oracle is the optimum: no agent beats it; the 0 V agent loses the ball
    assert runs["oracle"]["total"] <= runs["pid_lqr"]["total"]
    assert runs["zero"]["status"] == "ball off the beam" and runs["zero"]["total"] == float("inf")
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
        status="completed", tracking=0.0, energy=0.0, total=0.0,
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
    ],
)
def test_bad_input_is_a_usage_error(capsys, tmp_path, args, message):
    code, out, err = run(capsys, "oracle", *args, "--out", tmp_path)
    assert code == 2
    assert message in err
    assert not list(tmp_path.iterdir())  # nothing written
