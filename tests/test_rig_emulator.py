"""The rig path end to end: RigBackend + SerialDriver + the emulator in a subprocess, in real time.

These tests run on the wall clock with the default rig settings: the host loop asks for SCHED_FIFO
priority when the system allows it (and says so when it does not), and so does the emulator, which
stands in for the rig's microcontroller. They fail if real time is really broken, or on a heavily loaded machine: those that depend on the
wall clock are marked ``realtime`` and left out of the default run (``pytest -m realtime`` runs them).
"""

import csv
import math
import os
import signal
import threading
import time

import numpy as np
import pytest

import agents
from ballbeam_env import BallBeamEnv, dynamics
from ballbeam_env.backends import make_backend, parse_rig_spec
from ballbeam_env.backends import protocol as proto
from ballbeam_env.backends.emulator import EmulatedRig, Fault
from ballbeam_env.backends.rig import RigStopped, read_log
from ballbeam_env.config import EnvConfig
from ballbeam_env.params import HardwareParams, PlantParams

SCENARIO = dict(reference="sine", amplitude=0.075, period=8.0, plant="friction", limits={"u_max": 5.0})


@pytest.fixture
def rig_env(tmp_path):
    """``make(duration, **backend_options) -> (env, backend)``; everything is closed and killed after."""
    made = []

    def make(duration=5.0, x0=None, spec="emulator", **options):
        kw = dict(SCENARIO, duration=duration)
        if x0 is not None:
            kw["x0"] = x0
        cfg = EnvConfig.from_kwargs(**kw)
        options.setdefault("log_dir", str(tmp_path / "logs"))
        backend = make_backend("rig", cfg, rig=spec, **options)
        env = BallBeamEnv(backend=backend, **kw)
        made.append((env, backend))
        return env, backend

    yield make
    for env, backend in made:
        env.close()
        proc = backend.emulator.proc
        if proc.poll() is None:
            proc.kill()
        proc.wait(5)


def _agent(env):
    """pid_lqr from the agents package, or a plain LQR on the linearised plant if it is not there."""
    if "pid_lqr" in agents.available():
        return agents.make("pid_lqr", context=agents.AgentContext.from_env_config(env.config))
    import scipy.linalg

    p = env.config.plant_params
    A, B = dynamics.linearize(p)
    R = np.array([[5.0]])
    P = scipy.linalg.solve_continuous_are(A, B, np.diag([1800.0, 1.0, 10.0, 0.1]), R)
    gain = np.linalg.solve(R, B.T @ P).ravel()

    class LQR:
        def reset(self):
            pass

        def predict(self, obs, deterministic=True, **_):
            err = obs[:4] - np.array([obs[4], obs[5], 0.0, 0.0])
            return np.array([-gain @ err], dtype=np.float32), None

    return LQR()


def _last_voltage_received(record_path):
    with open(record_path, newline="") as f:
        volts = [int(row[3]) / 1000.0 for row in csv.reader(f) if row[1] == "V"]
    return volts[-1], len(volts)


@pytest.mark.realtime
def test_five_seconds_of_pid_lqr_in_real_time(rig_env):
    env, backend = rig_env(duration=5.0)
    agent = _agent(env)
    obs, info = env.reset(seed=0)
    agent.reset()
    t0 = time.perf_counter()
    steps = 0
    for _ in range(600):  # bounded; the episode is 500 steps
        action, _ = agent.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        if terminated or truncated:
            break
    wall = time.perf_counter() - t0
    stats = backend.stats()
    log = backend.log_path
    env.close()
    print(
        f"\nrig emulator, 5 s pid_lqr: wall {wall:.3f} s, misses {stats['deadline_misses']}/{stats['ticks']}, "
        f"lateness mean {stats['lateness_mean'] * 1e3:.3f} ms p99 {stats['lateness_p99'] * 1e3:.3f} ms "
        f"max {stats['lateness_max'] * 1e3:.3f} ms, round trip mean {stats['round_trip_mean'] * 1e3:.3f} ms "
        f"max {stats['round_trip_max'] * 1e3:.3f} ms, score {info['episode_cost']['total']:.3f}, "
        f"scheduler: {backend.priority_note}"
    )
    assert truncated and not terminated and steps == 500
    assert 4.5 <= wall <= 5.5
    assert stats["ticks"] == 500
    assert stats["deadline_misses"] < 5  # fewer than 1 % of the 500 ticks
    assert info["rig_deadline_misses"] == stats["deadline_misses"]
    assert math.isfinite(info["episode_cost"]["total"])
    header, rows, comments = read_log(log)
    assert header["backend"] == "rig"
    assert [r["k"] for r in rows] == list(range(501))  # samples k = 0..500: the 500 ticks after reset
    assert sum(r["miss"] for r in rows) == stats["deadline_misses"]
    assert rows[-1]["u_sent"] == 0.0  # close() sent 0 V after the last sample
    assert any(c.startswith("summary ") for c in comments)


@pytest.mark.realtime
def test_killing_the_emulator_stops_the_run_quickly_with_zero_volts(rig_env):
    env, backend = rig_env(duration=10.0, x0=[0.0, 0.0, 0.0, 0.0])
    agent = _agent(env)
    obs, _ = env.reset(seed=0)
    agent.reset()
    killed = {}

    def kill():
        killed["t"] = time.perf_counter()
        os.kill(backend.emulator.pid, signal.SIGKILL)

    timer = threading.Timer(1.0, kill)
    timer.start()
    steps = 0
    try:
        with pytest.raises(RigStopped) as err:
            for _ in range(1000):  # bounded; the kill comes after about 100 steps
                action, _ = agent.predict(obs, deterministic=True)
                obs, *_ = env.step(action)
                steps += 1
    finally:
        timer.cancel()
    stopped = time.perf_counter()
    log = backend.log_path
    env.close()
    delay = stopped - killed["t"]
    print(f"\nemulator killed: run stopped {delay * 1e3:.1f} ms later after {steps} steps: {err.value}")
    assert delay < 0.2
    assert err.value.reason in ("link lost", "timeout")
    assert "0 V written" in str(err.value)
    assert backend.last_command == 0.0
    _, rows, comments = read_log(log)
    assert len(rows) >= 90 and rows[-1]["u_sent"] == 0.0
    assert any(c.startswith("stop reason=") for c in comments)


@pytest.mark.realtime
@pytest.mark.parametrize(
    "fault, match, reason",
    [
        ("malformed@120", "malformed frame from the rig", "malformed frame"),
        ("range@120", r"ball position z = \+0.3500 m is outside", "z limit"),
        ("stall@120", "the rig stopped answering", "timeout"),
    ],
)
def test_faults_stop_the_run_safely(rig_env, tmp_path, fault, match, reason):
    record = tmp_path / "frames.csv"
    env, backend = rig_env(
        duration=10.0, x0=[0.0, 0.0, 0.0, 0.0], emulator={"faults": [fault], "record": str(record)}
    )
    agent = _agent(env)
    obs, _ = env.reset(seed=0)
    agent.reset()
    steps = 0
    with pytest.raises(RigStopped, match=match) as err:
        for _ in range(1000):  # bounded; the fault comes at the 120th read
            action, _ = agent.predict(obs, deterministic=True)
            obs, *_ = env.step(action)
            steps += 1
    assert err.value.reason == reason
    assert 115 <= steps <= 121
    log = backend.log_path
    env.close()  # stops the emulator, which flushes its record
    backend.emulator.proc.wait(5)
    last_v, n_v = _last_voltage_received(record)
    assert last_v == 0.0 and n_v >= 100  # the rig received 0 V last
    _, rows, comments = read_log(log)
    assert rows[-1]["u_sent"] == 0.0
    assert any(f"stop reason={reason}" in c for c in comments)


@pytest.mark.realtime
def test_move_reset_on_the_emulator_with_options_in_the_spec(rig_env):
    spec = "emulator,reset_mode=move,ball_wait=0,z_max=0.25,u_max=4,emulator.latency=0.01"
    with pytest.warns(UserWarning, match=r"exceeds the rig's u_max \(4 V\)"):
        env, backend = rig_env(duration=1.0, spec=spec)
    assert backend.u_max == 4 and backend.config.reset_mode == "move"
    obs, info = env.reset(seed=0)
    assert abs(info["measurement"][1] - math.radians(-55.0)) <= math.radians(1.5)
    env.step([0.0])


def test_rig_spec_options():
    assert parse_rig_spec("quanser:q2_usb:0, u_max=1.5 ,quanser.ball_offset=-0.004,handle_signals=false") == (
        "quanser:q2_usb:0",
        {"u_max": 1.5, "quanser": {"ball_offset": -0.004}, "handle_signals": False},
    )
    with pytest.raises(ValueError, match="must be key=value"):
        parse_rig_spec("emulator,u_max")
    with pytest.raises(ValueError, match="only emulator. and quanser."):
        parse_rig_spec("emulator,rig.u_max=1")
    with pytest.raises(ValueError, match="given both"):
        make_backend("rig", EnvConfig(limits={"u_max": 5}), rig="emulator,u_max=1", u_max=2)


def test_factory_rejects_bad_specs():
    cfg = EnvConfig.from_kwargs(limits={"u_max": 5})  # the rig's default limit: no voltage warning
    with pytest.raises(ValueError, match="needs rig=SPEC"):
        make_backend("rig", cfg)
    with pytest.raises(ValueError, match="unknown rig 'bogus'"):
        make_backend("rig", cfg, rig="bogus")
    with pytest.raises(ValueError, match="only for rig='emulator'"):
        make_backend("rig", cfg, rig="serial:/dev/null", emulator={})
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['lag'\] in emulator options"):
        make_backend("rig", cfg, rig="emulator", emulator={"lag": 1})
    with pytest.raises(ValueError, match="unknown backend"):
        make_backend("hardware", cfg)


def test_serial_port_that_does_not_exist_is_a_clear_error():
    from ballbeam_env.backends.rig import LinkLost

    with pytest.raises(LinkLost, match="cannot open the rig's port"):
        make_backend("rig", EnvConfig.from_kwargs(limits={"u_max": 5}), rig="serial:socket://127.0.0.1:1")


# ---------------------------------------------------------------------- the emulated firmware, in-process
def _rig(**kw):
    return EmulatedRig(PlantParams(), "friction", HardwareParams(), now=0.0, **kw)


def _read(rig, seq, now):
    reply = rig.handle(proto.encode("R", seq), now)
    return proto.parse_measurement(*proto.decode(reply), reply)


def test_emulated_voltage_acts_after_the_latency():
    rig = _rig(latency=0.005)
    rig.handle(proto.encode("X", 1, 0, 0, 0, 0), 0.0)
    rig.handle(proto.encode("V", 2, 2000), 0.0)
    assert _read(rig, 3, 0.004).voltage == 0.0
    m = _read(rig, 4, 0.006)
    assert m.voltage == 2.0 and m.vseq == 2
    assert rig.x[3] > 0  # the servo has started to turn


def test_emulated_watchdog_sets_zero_volts():
    rig = _rig(latency=0.0)
    rig.handle(proto.encode("X", 1, 0, 0, 0, 0), 0.0)
    rig.handle(proto.encode("V", 2, 3000), 0.0)
    m = _read(rig, 3, 0.25)  # 250 ms without a frame
    assert m.voltage == 0.0 and m.status & proto.STATUS_WATCHDOG
    rig.handle(proto.encode("V", 4, 1000), 0.26)
    assert not (_read(rig, 5, 0.27).status & proto.STATUS_WATCHDOG)


def test_emulated_stops_and_errors():
    rig = _rig()
    rig.handle(proto.encode("X", 1, 0, 0, int(math.radians(50) * 1e6), 0), 0.0)
    rig.handle(proto.encode("V", 2, 10000), 0.0)
    for k in range(30):
        rig.handle(proto.encode("H", 3 + k), 0.01 * k)
    m = _read(rig, 50, 0.3)
    assert m.theta == pytest.approx(math.radians(56.0), abs=1e-6)  # hard stop
    assert abs(m.z) <= PlantParams().L / 2
    assert proto.decode(rig.handle(proto.encode("Q", 51), 0.31))[0] == "E"
    assert rig.handle(b"$R,52*0000\n", 0.32) is None
    assert _read(rig, 53, 0.33).status & proto.STATUS_FRAME_ERROR


def test_fault_specs():
    assert Fault.parse("malformed@3") == Fault("malformed", 3)
    for bad in ("malformed", "melt@3", "range@0", "stall@x"):
        with pytest.raises(ValueError, match="KIND@N"):
            Fault.parse(bad)


def test_emulated_watchdog_judges_only_the_silence_it_saw():
    rig = _rig(latency=0.0)
    rig.handle(proto.encode("X", 1, 0, 0, 0, 0), 0.0)
    rig.handle(proto.encode("V", 2, 3000), 0.0)
    # The emulator process itself was descheduled: it last saw the line silent at 0.05 s and reads
    # the next request at 0.25 s. The host is not to blame.
    reply = rig.handle(proto.encode("R", 3), 0.25, silent_until=0.05)
    m = proto.parse_measurement(*proto.decode(reply), reply)
    assert m.voltage == 3.0 and not m.status & proto.STATUS_WATCHDOG


@pytest.mark.realtime
def test_timing_check_cli(tmp_path, capsys):
    import json

    from ballbeam_env.backends import timing

    assert timing.main(["--rig", "emulator", "--seconds", "0.5", "--log-dir", str(tmp_path), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert stats["ticks"] == 50 and 0.45 <= stats["wall"] <= 0.6
    _, rows, _ = read_log(stats["log"])
    assert len(rows) == 51 and all(r["u_sent"] == 0.0 for r in rows)
