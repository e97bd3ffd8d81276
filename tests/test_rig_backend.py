"""RigBackend against an in-process fake driver: timing, watchdog, signals, log, reset strategies.

The backend runs on simulated time (``SimClock``) except in the tests marked ``realtime``.
"""

import math
import os
import signal
import time

import numpy as np
import pytest
from fake_hil import SimClock

from ballbeam_env import BallBeamEnv
from ballbeam_env.backends import rig as rigmod
from ballbeam_env.backends.rig import (
    DriverError,
    FrameError,
    LinkLost,
    RigBackend,
    RigConfig,
    RigDriver,
    RigInterrupted,
    RigStopped,
    RigTimeout,
    read_log,
)
from ballbeam_env.backends.rig_signals import close_all_at_exit
from ballbeam_env.params import ConfigError

RNG = np.random.default_rng(0)
X0 = np.array([0.05, 0.0, 0.0, 0.0])


class FakeDriver(RigDriver):
    """A rig whose servo integrates the voltage (theta' = K u) and whose ball stays put."""

    name = "fake"

    def __init__(self, can_set_state=True, K=1.5, dt=0.01):
        self.can_set_state = can_set_state
        self.K, self.dt = K, dt
        self.z, self.theta = 0.0, 0.0
        self.u = 0.0
        self.written = []
        self.reads = 0
        self.faults = {}  # read number -> exception or (z, theta)
        self.write_error = None
        self.opened = self.closed = 0

    def open(self):
        self.opened += 1

    def read(self):
        self.reads += 1
        self.theta += self.K * self.u * self.dt
        f = self.faults.get(self.reads)
        if isinstance(f, BaseException):
            raise f
        if callable(f):
            f()
            f = None
        if f is not None:
            self.z, self.theta = f
        return self.z, self.theta

    def write(self, u):
        self.written.append(u)
        if self.write_error is not None:
            raise self.write_error
        self.u = u

    def set_state(self, x):
        self.z, self.theta = float(x[0]), float(x[2])
        return self.z, self.theta

    def close(self):
        self.closed += 1


@pytest.fixture
def make(tmp_path):
    made = []

    def _make(driver=None, clock="sim", **options):
        options.setdefault("log_dir", str(tmp_path))
        options.setdefault("realtime_priority", 0)
        b = RigBackend(driver or FakeDriver(), 0.01, options, clock=SimClock() if clock == "sim" else clock)
        made.append(b)
        return b

    yield _make
    for b in made:
        b.close()


def test_run_is_logged_and_close_writes_zero_once(make):
    drv = FakeDriver()
    b = make(drv)
    y = b.reset(X0, RNG)
    assert y == pytest.approx([0.05, 0.0])
    for _ in range(20):
        b.apply(0.5)
    info = b.info()
    assert set(info) >= {
        "rig_deadline_misses",
        "rig_lateness",
        "rig_max_lateness",
        "rig_round_trip",
        "rig_voltage",
        "rig_log",
    }
    path = b.log_path
    b.close()
    b.close()
    assert drv.closed == 1
    assert drv.written[-1] == 0.0 and b.last_command == 0.0
    header, rows, comments = read_log(path)
    assert header["backend"] == "rig" and header["dt"] == 0.01
    run = [r for r in rows if r["phase"] == "run"]
    assert [r["k"] for r in run] == list(range(21))
    assert all(r["u_sent"] == 0.5 for r in run[:-1])
    assert run[-1]["u_sent"] == 0.0  # the last sample's voltage is the 0 V of close()
    assert any(c.startswith("stop reason=closed") for c in comments)
    assert any(c.startswith("summary ") for c in comments)
    with pytest.raises(rigmod.BackendError, match="closed"):
        b.reset(X0, RNG)


@pytest.mark.realtime
def test_wall_clock_follows_the_ticks(make):
    b = make(clock=None)
    b.reset(X0, RNG)
    t0 = time.perf_counter()
    for _ in range(30):
        b.apply(0.0)
    elapsed = time.perf_counter() - t0
    assert 0.29 <= elapsed < 0.45  # 30 ticks of 10 ms; the upper bound allows a loaded machine
    assert b.stats()["ticks"] == 30


@pytest.mark.parametrize(
    "reading, match, reason",
    [
        ((0.30, 0.0), r"ball position z = \+0.3000 m is outside \|z\| <= 0.21 m", "z limit"),
        ((0.0, -1.2), r"servo angle theta = -68.8 deg is outside", "theta limit"),
        ((math.nan, 0.0), "non-finite reading", "bad reading"),
    ],
)
def test_watchdog_limits_stop_with_zero_volts(make, reading, match, reason):
    drv = FakeDriver()
    b = make(drv)
    b.reset(X0, RNG)
    drv.faults[drv.reads + 5] = reading
    with pytest.raises(RigStopped, match=match) as err:
        for _ in range(10):
            b.apply(1.0)
    assert err.value.reason == reason
    assert drv.written[-1] == 0.0
    with pytest.raises(RigStopped, match="call reset"):
        b.apply(1.0)
    _, rows, comments = read_log(b.log_path)
    assert rows[-1]["u_sent"] == 0.0 and len(rows) == 6
    assert any(f"stop reason={reason}" in c for c in comments)
    drv.z, drv.theta = 0.0, 0.0
    b.reset(X0, RNG)  # a tripped run can be followed by a new one
    b.apply(0.0)


@pytest.mark.parametrize(
    "exc, match, reason",
    [
        (RigTimeout("no answer"), "stopped answering", "timeout"),
        (LinkLost("socket disconnected"), "link to the rig was lost", "link lost"),
        (FrameError("bad checksum"), "malformed frame", "malformed frame"),
        (DriverError("the rig reports: sensor fault"), "sensor fault", "error"),
        (ZeroDivisionError("boom"), "exception .* ZeroDivisionError: boom", "exception"),
    ],
)
def test_driver_faults_stop_with_zero_volts(make, exc, match, reason):
    drv = FakeDriver()
    b = make(drv)
    b.reset(X0, RNG)
    drv.faults[drv.reads + 3] = exc
    with pytest.raises(RigStopped, match=match) as err:
        for _ in range(10):
            b.apply(1.0)
    assert err.value.reason == reason
    assert err.value.__cause__ is exc
    assert drv.written[-1] == 0.0


def test_zero_is_attempted_even_when_the_link_is_dead(make):
    drv = FakeDriver()
    b = make(drv)
    b.reset(X0, RNG)
    b.apply(2.0)
    drv.write_error = LinkLost("broken pipe")
    with pytest.raises(RigStopped, match="link to the rig was lost"):
        b.apply(1.0)
    assert b.last_command == 0.0 and not b.last_command_ok
    _, _, comments = read_log(b.log_path)
    assert any("last command 0.0 V (attempted; the link was down)" in c for c in comments)


def test_non_finite_voltage_stops(make):
    drv = FakeDriver()
    b = make(drv)
    b.reset(X0, RNG)
    with pytest.raises(RigStopped, match="non-finite voltage"):
        b.apply(math.inf)
    assert drv.written[-1] == 0.0


def test_voltage_is_clipped_to_the_rig_limit(make):
    drv = FakeDriver()
    b = make(drv, u_max=3.0)
    b.reset(X0, RNG)
    b.apply(9.0)
    b.apply(-9.0)
    assert drv.written[-2:] == [3.0, -3.0]
    assert b.info()["rig_voltage"] == -3.0
    assert b.stats()["voltage_clipped"] == 2


def test_late_ticks_are_counted_as_misses(make):
    b = make()
    b.reset(X0, RNG)
    b.apply(0.0)
    b.clock.sleep(0.025)  # a slow agent: ticks 2 and 3 are sampled late
    b.apply(0.0)
    b.apply(0.0)
    s = b.stats()
    assert s["deadline_misses"] >= 2
    assert s["lateness_max"] >= 0.014
    assert b.info()["rig_max_lateness"] == s["lateness_max"]


def test_a_stalled_loop_stops_the_run(make):
    drv = FakeDriver()
    b = make(drv)
    b.reset(X0, RNG)
    b.apply(1.0)
    b.clock.sleep(0.15)
    with pytest.raises(RigStopped, match="stalled"):
        b.apply(1.0)
    assert drv.written[-1] == 0.0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signals_write_zero_and_stop(make, sig):
    before = signal.getsignal(sig)
    drv = FakeDriver()
    b = make(drv)
    b.reset(X0, RNG)
    drv.faults[drv.reads + 5] = lambda: os.kill(os.getpid(), sig)  # the signal arrives during a read
    with pytest.raises(RigStopped, match=f"stopped by {sig.name}") as err:
        for _ in range(100):
            b.apply(1.0)
    assert err.value.reason == "signal"
    # distinguishable from a rig fault: a KeyboardInterrupt, so an evaluation records "interrupted"
    assert isinstance(err.value, RigInterrupted) and isinstance(err.value, KeyboardInterrupt)
    assert err.value.signal == sig.name
    assert drv.written[-1] == 0.0
    assert len(drv.written) <= 7  # stopped at the next step after the signal
    with pytest.raises(RigInterrupted, match=sig.name):
        b.apply(1.0)
    with pytest.raises(RigInterrupted, match=sig.name):
        b.reset(X0, RNG)  # a signal ends the session
    b.close()
    assert signal.getsignal(sig) is before


def test_move_reset_brings_the_servo_to_the_start_angle(make):
    drv = FakeDriver(can_set_state=False)
    drv.theta = math.radians(-56.0)
    b = make(drv, ball_wait=0.0)
    y = b.reset(np.array([0.0, 0.0, math.radians(-20.0), 0.0]), RNG)
    assert abs(y[1] - math.radians(-20.0)) <= math.radians(1.5)
    assert max(abs(u) for u in drv.written) <= 1.5  # reset_u_max
    b.apply(0.0)
    b.close()
    _, rows, _ = read_log(b.log_path)
    assert rows[0]["phase"] == "reset" and rows[-1]["phase"] == "run"


def test_move_reset_times_out_when_the_servo_does_not_move(make):
    drv = FakeDriver(can_set_state=False, K=0.0)
    b = make(drv, reset_timeout=0.2, ball_wait=0.0)
    with pytest.raises(RigStopped, match="did not reach"):
        b.reset(np.array([0.0, 0.0, 0.5, 0.0]), RNG)
    assert drv.written[-1] == 0.0


def test_move_reset_waits_for_the_ball(make):
    drv = FakeDriver(can_set_state=False)
    b = make(drv, ball_wait=0.2, ball_settle=0.05)
    drv.z = 0.1
    with pytest.raises(RigStopped, match="ball was not held"):
        b.reset(np.array([0.0, 0.0, 0.0, 0.0]), RNG)
    drv.z = 0.004
    y = b.reset(np.array([0.0, 0.0, 0.0, 0.0]), RNG)
    assert y[0] == pytest.approx(0.004)


def test_log_is_on_disk_before_close(make):
    b = make(flush_interval=0.05)
    b.reset(X0, RNG)
    for _ in range(15):
        b.apply(0.0)
    _, rows, _ = read_log(b.log_path)  # the run is still open
    assert len(rows) >= 5


def test_config_rejects_bad_values():
    with pytest.raises(ConfigError, match=r"rig.u_max = 50 is out of range; allowed \(0.0, 24.0\]"):
        RigConfig.from_options({"u_max": 50})
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['umax'\] in rig"):
        RigConfig.from_options({"umax": 1})
    with pytest.raises(ConfigError, match="reset_mode"):
        RigConfig(reset_mode="teleport")
    with pytest.raises(ConfigError, match="reset_u_max"):
        RigConfig(u_max=1.0, reset_u_max=2.0)
    assert RigConfig().lower_stop == pytest.approx(math.radians(-56.0))  # Quanser's THETA_OFF
    with pytest.raises(ConfigError, match=r"rig.lower_stop = 0.5 is out of range"):
        RigConfig(lower_stop=0.5)
    with pytest.raises(ConfigError, match="rig.pinned_time"):
        RigConfig(pinned_time=-1.0)


def test_env_scores_the_measurement_and_omits_the_state(tmp_path):
    drv = FakeDriver()
    backend = RigBackend(drv, 0.01, {"log_dir": str(tmp_path), "realtime_priority": 0}, clock=SimClock())
    env = BallBeamEnv(backend=backend, reference="constant", level=0.0, duration=0.05, x0=[0.01, 0, 0, 0])
    try:
        _, info = env.reset(seed=0)
        assert "state" not in info and info["rig_log"] == str(backend.log_path)
        for _ in range(5):
            _, _, term, trunc, info = env.step([0.0])
        assert trunc and not term
        # six samples (k = 0..5) of error 0.01 m over T = 0.05 s
        assert info["episode_cost"]["tracking"] == pytest.approx(1800 * 6 * 0.01**2 * 0.01 / 0.05, rel=1e-9)
    finally:
        env.close()
    assert drv.written[-1] == 0.0 and backend.closed


def test_interpreter_exit_closes_open_backends(tmp_path):
    drv = FakeDriver()
    b = RigBackend(drv, 0.01, {"log_dir": str(tmp_path), "realtime_priority": 0}, clock=SimClock())
    b.reset(X0, RNG)
    b.apply(1.0)
    close_all_at_exit()
    assert b.closed and drv.written[-1] == 0.0


def test_realtime_priority_only_while_a_run_is_in_its_loop(make, monkeypatch):
    policy = {"now": "other"}
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: policy["now"], raising=False)
    monkeypatch.setattr(os, "sched_getparam", lambda pid: 0, raising=False)
    monkeypatch.setattr(os, "SCHED_FIFO", "fifo", raising=False)
    monkeypatch.setattr(os, "sched_param", lambda prio: prio, raising=False)

    def setscheduler(pid, pol, param):
        policy["now"] = pol

    monkeypatch.setattr(os, "sched_setscheduler", setscheduler, raising=False)
    seen = []
    drv = FakeDriver()
    drv.faults = {n: (lambda: seen.append(policy["now"])) for n in range(1, 200)}
    b = make(drv, realtime_priority=50)
    assert policy["now"] == "other"  # building the backend (and then the agent's threads): normal
    b.reset(X0, RNG)
    for _ in range(5):
        b.apply(0.0)
    assert set(seen) == {"fifo"} and b.priority_note == "SCHED_FIFO priority 50"
    drv.faults[drv.reads + 1] = (0.5, 0.0)  # a stop: the priority goes back with the 0 V
    with pytest.raises(RigStopped):
        b.apply(0.0)
    assert policy["now"] == "other"
    b.reset(X0, RNG)
    assert policy["now"] == "fifo"
    b.close()
    assert policy["now"] == "other"
