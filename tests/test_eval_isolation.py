"""Every run isolated (issue 14 items 2-5): a bad action, an exiting agent, a dead worker, a
killed parent or a signal costs what it must and nothing more."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from eval_cli import run, stored_runs
from helpers import wait_for

from agents.rollout import BadAction, run_episode
from ballbeam_eval import cli as evaluate

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
AGENTS = HERE / "eval_agents.py"


def agent(name: str) -> str:
    return f"{AGENTS}:{name}"


def common(tmp_path: Path, *extra) -> list:
    return ["--db", tmp_path / "lb.sqlite", "--no-progress", "--no-plots", "--scenarios", "sine", "--duration", "1",
            *extra]  # fmt: skip


# ---------------------------------------------------------------------------- item 2: bad actions
BAD = ("nan_action", "inf_action", "none_action", "string_action", "wide_action")


@pytest.mark.parametrize("safety", ["on", "off"])
def test_a_bad_action_ends_its_run_as_an_error_with_the_step_and_value(tmp_path, capsys, safety):
    names = [agent(n) for n in BAD]
    code, out, err = run(capsys, *common(tmp_path, "--safety-filter", safety, "--jobs", "0"),
                         "--agents", *names, agent("lqr"))  # fmt: skip
    assert code == 1 and "Traceback" not in err
    got = {r["agent"]: r for r in stored_runs(tmp_path / "lb.sqlite")}
    assert got[agent("lqr")]["status"] == "completed"  # the evaluation went on
    shown = ("nan", "inf", "None", "'1'", "0., 0., 0.")
    for name, value in zip(names, shown, strict=True):
        r = got[name]
        assert r["status"] == "error" and r["total"] == math.inf, r
        assert r["steps"] == 20 and "step 20" in r["stop_reason"] and value in r["stop_reason"]
        assert r["extra"]["bad_action"]["step"] == 20 and value in r["extra"]["bad_action"]["value"]
        assert f"{name} on sine (seed 0): the agent returned a bad action" in err
    assert "error" in out


@pytest.fixture
def env():
    import gymnasium as gym

    import ballbeam_env  # noqa: F401

    e = gym.make("BallBeam-v0", duration=1.0, disable_env_checker=True)
    yield e
    e.close()


class _Scripted:
    def __init__(self, actions):
        self.actions = list(actions)
        self.k = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        a = self.actions[min(self.k, len(self.actions) - 1)]
        self.k += 1
        return a, state


@pytest.mark.parametrize("bad", [np.array([np.nan]), None, "2", True, np.zeros((3,)), [[1.0, 2.0]], object()])
def test_run_episode_stops_at_the_bad_action(env, bad):
    seen = []
    with pytest.raises(BadAction, match="step 3") as info:
        run_episode(_Scripted([np.zeros(1)] * 3 + [bad]), env, seed=0, on_sample=seen.append)
    assert info.value.step == 3 and isinstance(info.value, ValueError)
    assert len(seen) == 4  # samples 0..3: the bad action was never applied


def test_run_episode_holds_the_last_input(env):
    ep = run_episode(_Scripted([np.array([0.5], dtype=np.float32)]), env, seed=0)
    assert ep.steps == 100 and ep.u.shape == (101,) and np.all(ep.u == np.float32(0.5))


# ---------------------------------------------------------------------------- item 3: isolation
@pytest.mark.parametrize("jobs", ["0", "1", "2"])
def test_sys_exit_in_predict_is_an_error_of_that_run(tmp_path, capsys, jobs):
    code, _, err = run(capsys, *common(tmp_path, "--safety-filter", "off", "--jobs", jobs),
                       "--agents", agent("exits"), agent("lqr"), "--seeds", "0,1")  # fmt: skip
    assert code == 1, err  # not 0: some runs errored
    got = stored_runs(tmp_path / "lb.sqlite")
    assert len(got) == 4
    for r in got:
        if r["agent"] == agent("exits"):
            assert (
                r["status"] == "error" and "sys.exit(0)" in r["stop_reason"] and "step 10" in r["stop_reason"]
            )
        else:
            assert r["status"] == "completed"


def test_a_killed_worker_costs_its_run_and_is_replaced(tmp_path, capsys):
    code, _, err = run(capsys, *common(tmp_path, "--safety-filter", "off", "--jobs", "2"),
                       "--agents", agent("sigkill"), agent("sigterm"), agent("lqr"), "--seeds", "0,1")  # fmt: skip
    assert code == 1 and "Traceback" not in err
    got = stored_runs(tmp_path / "lb.sqlite")
    assert len(got) == 6
    for r in got:
        if r["agent"] == agent("lqr"):
            assert r["status"] == "completed"
        else:
            sig = "SIGKILL" if r["agent"] == agent("sigkill") else "SIGTERM"
            assert r["status"] == "error" and f"killed by {sig}" in r["stop_reason"]


def test_with_one_job_an_agent_that_ends_its_process_costs_only_its_run(tmp_path, capsys):
    """The default of a one-core machine, ``--jobs 1``: the runs go in one worker process, so
    ``os._exit(3)`` in ``predict``, a SIGSEGV (a crash in native code) or a SIGKILL cost the run
    in progress, and a new worker runs the next one."""
    bad = {"die": "exit code 3", "sigsegv": "killed by SIGSEGV", "sigkill": "killed by SIGKILL"}
    code, out, err = run(capsys, *common(tmp_path, "--safety-filter", "off", "--jobs", "1", "--no-oracle"),
                         "--agents", *map(agent, bad), agent("lqr"), "--seeds", "0,1")  # fmt: skip
    assert code == 1 and "Traceback" not in err
    got = stored_runs(tmp_path / "lb.sqlite")
    assert len(got) == 8
    for r in got:
        name = r["agent"].rpartition(":")[2]
        if name == "lqr":
            assert r["status"] == "completed", r
        else:
            assert r["status"] == "error" and r["total"] == math.inf, r
            assert "the worker process died" in r["stop_reason"] and bad[name] in r["stop_reason"], r
    assert "8 runs (0 stopped early, 6 errors)" in out and "with 1 job " in out


def test_in_process_runs_share_the_process_and_match_the_worker(tmp_path, capsys):
    """``--jobs 0`` runs in this process (an agent's ``os.getpid()`` is ours) and stores what a
    worker stores, digit for digit."""
    pids = {}
    for jobs in ("0", "1"):
        db = tmp_path / f"j{jobs}.sqlite"
        code, out, err = run(capsys, *common(tmp_path, "--safety-filter", "off", "--no-oracle", "--jobs", jobs, "--db", db),
                             "--agents", agent("pid"), agent("lqr"))  # fmt: skip
        assert code == 0, err
        pids[jobs] = {r["agent"]: r for r in stored_runs(db)}
        assert ("in this process" if jobs == "0" else "with 1 job ") in out
    ran_in = {j: pids[j][agent("pid")]["extra"]["safety_filter_stats"]["pid"] for j in pids}
    assert ran_in["0"] == os.getpid() and ran_in["1"] != os.getpid()
    for name in (agent("pid"), agent("lqr")):
        r0, r1 = pids["0"][name], pids["1"][name]
        for field in ("status", "tracking", "energy", "safety", "total", "steps"):
            assert r0[field] == r1[field], (name, field)


def test_exit_codes_are_documented_in_help(capsys):
    code, out, _ = run(capsys, "--help")
    assert code == 0
    for c in evaluate.EXIT_CODES:
        assert f"{c} " in " ".join(out.split())
    assert evaluate.main(["--jobs", "x"]) == 2


# ---------------------------------------------------------------------------- item 4: orphans
def _session(sid: int) -> dict[int, tuple[int, str]]:
    """Live (non-zombie) processes of session ``sid`` (Linux /proc): pid -> (parent pid, command)."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            fields = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            out[int(d)] = (int(fields[1]), cmd)
    return out


def _session_members(sid: int) -> list[int]:
    return list(_session(sid))


def _workers(sid: int) -> int:
    """How many processes the fork server of session ``sid`` has forked (the pool's workers)."""
    procs = _session(sid)
    servers = {pid for pid, (_, cmd) in procs.items() if "multiprocessing.forkserver" in cmd}
    return sum(ppid in servers for ppid, _ in procs.values())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_die_with_a_killed_parent_and_release_its_stdout(tmp_path):
    """SIGKILL to ``evaluate.py --jobs 2`` in the middle of its runs (30 s each): the fork server,
    the resource tracker and both workers end within seconds, and a reader of its stdout sees EOF."""
    db = tmp_path / "lb.sqlite"
    cmd = [sys.executable, str(ROOT / "evaluate.py"), "--db", str(db), "--no-progress", "--no-plots",
           "--safety-filter", "off", "--agents", agent("slow"), "--scenarios", "sine", "--seeds", "0-3",
           "--duration", "60", "--jobs", "2"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)  # fmt: skip
    try:
        wait_for(lambda: _workers(proc.pid) >= 2, 90)
        assert _workers(proc.pid) == 2, "the workers did not start"
        time.sleep(1.0)  # the workers are in their first run
        eof = threading.Event()

        def drain() -> None:
            proc.stdout.read()  # returns at EOF: when no process holds the pipe any more
            eof.set()

        threading.Thread(target=drain, daemon=True).start()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        assert eof.wait(timeout=10), "a child still holds the parent's stdout"
        wait_for(lambda: not _session_members(proc.pid), 10)
        assert _session_members(proc.pid) == []
    finally:
        for pid in _session_members(proc.pid):
            os.kill(pid, signal.SIGKILL)
        if proc.poll() is None:
            proc.kill()
        proc.wait()


# ---------------------------------------------------------------------------- item 5 (and SIGTERM on the simulator)
@pytest.fixture
def ctrl_c_handled():
    """Python's Ctrl-C handler, as in an interactive session: a process started in the background
    of a non-interactive shell (``pytest &``, nohup) inherits SIGINT ignored, and then Python
    installs no handler and the agent's SIGINT does nothing."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, old)


@pytest.mark.parametrize("name", ["sigint", "sigterm"])
def test_a_signal_during_a_sim_run_stores_it_as_interrupted(tmp_path, capsys, name, ctrl_c_handled):
    before = signal.getsignal(signal.SIGTERM)
    code, out, err = run(capsys, *common(tmp_path, "--safety-filter", "off", "--jobs", "0"),
                         "--agents", agent("lqr"), agent(name))  # fmt: skip
    assert code == 130, err
    got = stored_runs(tmp_path / "lb.sqlite")
    assert [(r["agent"], r["status"]) for r in got] == [
        (agent("lqr"), "completed"),
        (agent(name), "interrupted"),
    ]
    assert got[1]["steps"] == 20
    assert not list((tmp_path / "lb_runs").glob("*.tmp"))
    assert signal.getsignal(signal.SIGTERM) is before  # restored


@pytest.mark.realtime  # the emulator in real time; the default suite's rig case: test_rig_evaluate.py's fake card
@pytest.mark.parametrize("name", ["sigint", "sigterm"])
@pytest.mark.filterwarnings("ignore:the env's limits.u_max")
def test_a_signal_during_a_rig_run_writes_0V_keeps_the_log_and_stores_interrupted(
    tmp_path, capsys, monkeypatch, name
):
    from ballbeam_env.backends.rig import read_log

    monkeypatch.chdir(tmp_path)  # the rig's run logs go to ./runs/rig
    code, out, err = run(capsys, "--db", tmp_path / "lb.sqlite", "--no-progress", "--no-plots",
                         "--backend", "rig", "--rig", "emulator", "--scenarios", "sine_hw", "--seeds", "0",
                         "--duration", "2", "--safety-filter", "off", "--agents", agent(name))  # fmt: skip
    assert code == 130, out + err
    (r,) = stored_runs(tmp_path / "lb.sqlite")
    assert r["status"] == "interrupted" and r["backend"] == "rig", r
    assert name.upper() in r["stop_reason"] and "0 V" in r["stop_reason"]
    (log,) = sorted((tmp_path / "runs" / "rig").glob("rig_*.csv"))
    _, samples, comments = read_log(log)
    assert samples and any("stop reason=signal" in c for c in comments)
    assert "interrupted" in out
