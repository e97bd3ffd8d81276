"""evaluate.py on the rig path: --backend rig --rig emulator stores the run with backend 'rig'."""

from __future__ import annotations

import pytest
from eval_cli import stored_runs

from ballbeam_env.backends.rig import read_log
from ballbeam_eval import cli as evaluate


def rig_argv(spec: str, seeds: str, duration: str, db) -> list[str]:
    """``evaluate.py``'s arguments for pid_lqr_hw on sine_hw on the rig ``spec``, into ``db``."""
    return ["--backend", "rig", "--rig", spec, "--agents", "pid_lqr_hw", "--scenarios", "sine_hw",
            "--seeds", seeds, "--duration", duration, "--db", str(db), "--no-progress", "--no-plots"]  # fmt: skip


def use_fake_card(monkeypatch, card, clock) -> None:
    """Make the quanser driver open ``card`` (a :class:`fake_hil.FakeCard`) on ``clock``'s time,
    with no encoder zeros left from another session."""
    from fake_hil import FakeHIL

    from ballbeam_env.backends import quanser, rig_realtime

    monkeypatch.setattr(quanser, "_default_hil", lambda: FakeHIL(card))
    monkeypatch.setattr(rig_realtime, "SYSTEM_CLOCK", clock)
    quanser.forget_session_zeros()


@pytest.mark.realtime
@pytest.mark.filterwarnings("ignore:the env's limits.u_max")
def test_evaluate_runs_an_agent_on_the_emulator_and_stores_it_as_rig(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the rig's run logs go to ./runs/rig
    db = tmp_path / "lb.sqlite"
    code = evaluate.main(rig_argv("emulator", "0", "2", db))
    out, err = capsys.readouterr()
    assert code == 0, out + err
    runs = stored_runs(db)
    assert len(runs) == 1
    run = runs[0]
    assert run["backend"] == "rig" and run["status"] == "completed", run
    assert run["agent"] == "pid_lqr_hw" and run["scenario"] == "sine_hw"
    logs = sorted((tmp_path / "runs" / "rig").glob("rig_*.csv"))
    assert len(logs) == 1
    header, rows, comments = read_log(logs[0])
    assert header["backend"] == "rig" and [r["k"] for r in rows] == list(range(201))
    assert "@rig" in out  # the leaderboard labels rig runs


def test_evaluate_on_a_quanser_card_finishes_every_episode_with_zero_volts_at_every_stop(
    tmp_path, monkeypatch, capsys
):
    """The issue's Done-when: a multi-episode ``--backend rig --rig quanser:...`` evaluation on the
    stricter fake card (simulated time), each episode a new backend on the same card."""
    import math

    from fake_hil import FakeCard, SimClock

    from ballbeam_env.backends import quanser

    clock = SimClock()
    card = FakeCard(clock.now, theta=math.radians(-20.0), z=0.0)  # powered on mid-travel, counts 0 there

    from ballbeam_eval.scenarios import resolve_scenarios

    z_start = resolve_scenarios(["sine_hw"])[0].env_kwargs()["x0"][0]  # where the scenario releases the ball

    def hand(t):  # the operator: at each arming, roll the ball in from 6 cm to the start, hold it, let go
        t_arm = max((c[0] for c in card.log if c[1] == "watchdog_start"), default=t)
        s = t - t_arm
        if s < 0.5:
            return 0.06
        if s < 0.8:
            return 0.06 + (z_start - 0.06) * (s - 0.5) / 0.3
        return z_start if s < 1.6 else None

    card.hand = hand
    use_fake_card(monkeypatch, card, clock)
    monkeypatch.chdir(tmp_path)
    db = tmp_path / "lb.sqlite"
    spec = (
        "quanser:q2_usb,quanser.motor_sign=1,quanser.encoder_sign=-1,u_max=3,ball_wait=5,realtime_priority=0"
    )
    try:
        code = evaluate.main(rig_argv(spec, "0,1,2", "2", db))
    finally:
        quanser.forget_session_zeros()
    out, err = capsys.readouterr()
    assert code == 0, out + err
    runs = stored_runs(db)
    assert len(runs) == 3 and {r["status"] for r in runs} == {"completed"}, [
        (r["status"], r["stop_reason"]) for r in runs
    ]
    assert {r["backend"] for r in runs} == {"rig"}
    # one card, opened once per episode; the encoder zeroed once, at the lower stop, before the first
    assert card.opens == 3 and [c[1] for c in card.log].count("set_encoder_counts") == 1
    # every stop (each run's end, the homing's end) writes 0 V before the watchdog stops; every close too
    names = [c[1] for c in card.log]
    stops = [i for i, n in enumerate(names) if n == "watchdog_stop"]
    assert len(stops) == 4
    for i in stops:
        last_write = max(j for j in range(i) if names[j] == "write_analog")
        assert card.log[last_write][2][1] == 0.0
    closes = [i for i, n in enumerate(names) if n == "close"]
    assert len(closes) == 3 and all(
        card.log[max(j for j in range(i) if names[j] == "write_analog")][2][1] == 0.0 for i in closes
    )
    assert not card.expired and card.out == 0.0
    logs = sorted((tmp_path / "runs" / "rig").glob("rig_*.csv"))
    assert len(logs) == 3
    for path in logs:
        _, rows, comments = read_log(path)
        run = [r for r in rows if r["phase"] == "run"]
        assert [r["k"] for r in run] == list(range(201)) and run[-1]["u_sent"] == 0.0
        assert any(c.startswith("stop reason=closed") for c in comments)


def test_ctrl_c_during_a_rig_run_is_stored_as_interrupted_after_zero_volts(tmp_path, monkeypatch, capsys):
    import math
    import os
    import signal

    from fake_hil import FakeCard, SimClock

    from ballbeam_env.backends import quanser

    clock = SimClock()
    card = FakeCard(clock.now, theta=math.radians(-55.0), z=0.0)
    sent = []

    def hand(t):  # holds the ball at 3 cm; one second into the session, the operator presses Ctrl-C
        if not sent and t - t_start > 1.0:
            sent.append(t)
            os.kill(os.getpid(), signal.SIGINT)
        return 0.03

    t_start = clock.t
    card.hand = hand
    use_fake_card(monkeypatch, card, clock)
    monkeypatch.chdir(tmp_path)
    db = tmp_path / "lb.sqlite"
    spec = (
        "quanser:q2_usb,quanser.motor_sign=1,quanser.encoder_sign=-1,quanser.zero_encoder=false,"
        "reset_mode=none,realtime_priority=0"
    )
    try:
        code = evaluate.main(rig_argv(spec, "0,1", "5", db))
    finally:
        quanser.forget_session_zeros()
    capsys.readouterr()
    assert sent and code == 130
    assert card.out == 0.0 and not card.started and not card.is_open
    assert [r["status"] for r in stored_runs(db)] == ["interrupted"]
