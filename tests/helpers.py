"""Helpers shared by the tests: tiny training configs, and commands run in a session of their own
under real signals (waiting for them, signalling them, checking what of them is left)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml

TINY_ENV_KWARGS = {"duration": 1.0, "termination_penalty": 1.0, "preview_points": 10}


def tiny_ppo(
    *,
    timesteps: int,
    n_steps: int,
    net: int,
    eval_freq: int,
    eval_episodes: int = 1,
    checkpoint_freq: int = 64,
    reward_scale: float | None = None,
) -> dict[str, Any]:
    """The body of a tiny PPO config (two envs of one-second episodes, one epoch of batches of
    64, one hidden layer of ``net`` units, validation on seeds 9000+ of one second)."""
    ballbeam: dict[str, Any] = {} if reward_scale is None else {"reward_scale": reward_scale}
    ballbeam["eval"] = {"freq": eval_freq, "episodes": eval_episodes, "seed": 9000, "duration": 1.0}
    ballbeam["checkpoint_freq"] = checkpoint_freq
    return {
        "n_timesteps": timesteps,
        "n_envs": 2,
        "n_steps": n_steps,
        "batch_size": 64,
        "n_epochs": 1,
        "policy_kwargs": {"net_arch": [net]},
        "env_kwargs": dict(TINY_ENV_KWARGS),
        "ballbeam": ballbeam,
    }


def write_config(path: Path, body: dict[str, Any]) -> Path:
    """``path`` written as the YAML config ``{"BallBeam-v0": body}``; returns ``path``."""
    path.write_text(yaml.safe_dump({"BallBeam-v0": body}))
    return path


def wait_for(
    predicate: Callable[[], bool],
    timeout: float,
    interval: float = 0.2,
    proc: subprocess.Popen | None = None,
) -> bool:
    """Whether ``predicate()`` holds within ``timeout`` seconds (asked every ``interval`` s, and a
    last time at the end); False at once if the process ``proc`` (when given) has ended."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(interval)
    return predicate()


def alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (Linux /proc; a zombie nobody reaped yet counts as gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rpartition(")")[2].split()[0] not in ("Z", "X")


def session_exists(sid: int) -> bool:
    """Whether any process of the session (process group) ``sid`` is left."""
    try:
        os.killpg(sid, 0)
    except ProcessLookupError:
        return False
    return True


def session_ends(sid: int, timeout: float = 10.0) -> bool:
    """Whether every process of the session (process group) ``sid`` is gone within ``timeout``."""
    return wait_for(lambda: not session_exists(sid), timeout, interval=0.1)


def signal_when(
    cmd: Sequence[str], cwd: Path, ready: Callable[[], bool], sig: int, what: str, timeout: float = 60
) -> tuple[subprocess.Popen, str, str]:
    """Run ``cmd`` in a session of its own, wait until ``ready()`` (failing the test with ``what``
    after ``timeout`` s), then send ``sig``: SIGINT to the whole process group (a real Ctrl-C),
    any other signal to the process alone (``kill PID``). Returns the process and its stdout and
    stderr once it ended (within 90 s: it takes 1-3 s, but a full suite beside other loads once
    took over 30 s twice; a process still running then is SIGKILLed with its group)."""
    proc = subprocess.Popen(
        cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        assert wait_for(ready, timeout), what
        if sig == signal.SIGINT:
            os.killpg(proc.pid, sig)
        else:
            os.kill(proc.pid, sig)
        out, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc, out, err
