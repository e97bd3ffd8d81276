"""evaluate.py on the rig path: --backend rig --rig emulator stores the run with backend 'rig'."""

from __future__ import annotations

import pytest

from ballbeam_env.backends.rig import read_log
from ballbeam_eval import cli as evaluate
from ballbeam_eval.store import Store


@pytest.mark.realtime
@pytest.mark.filterwarnings("ignore:the env's limits.u_max")
def test_evaluate_runs_an_agent_on_the_emulator_and_stores_it_as_rig(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the rig's run logs go to ./runs/rig
    db = tmp_path / "lb.sqlite"
    code = evaluate.main(
        [
            "--backend",
            "rig",
            "--rig",
            "emulator",
            "--agents",
            "pid_lqr_hw",
            "--scenarios",
            "sine_hw",
            "--seeds",
            "0",
            "--duration",
            "2",
            "--db",
            str(db),
            "--no-progress",
            "--no-plots",
        ]
    )
    out, err = capsys.readouterr()
    assert code == 0, out + err
    with Store(db, create=False) as store:
        runs = store.runs()
    assert len(runs) == 1
    run = runs[0]
    assert run["backend"] == "rig" and run["status"] == "completed", run
    assert run["agent"] == "pid_lqr_hw" and run["scenario"] == "sine_hw"
    logs = sorted((tmp_path / "runs" / "rig").glob("rig_*.csv"))
    assert len(logs) == 1
    header, rows, comments = read_log(logs[0])
    assert header["backend"] == "rig" and [r["k"] for r in rows] == list(range(201))
    assert "@rig" in out  # the leaderboard labels rig runs
