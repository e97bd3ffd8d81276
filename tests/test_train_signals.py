"""train.py under real signals: SIGTERM checkpoints as Ctrl-C does, subprocess envs stop quietly."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from train_cli import REPO, train_argv  # noqa: E402

from ballbeam_train import cli as train  # noqa: E402


def long_config(tmp_path: Path) -> Path:
    """A tiny PPO config whose budget outlasts any test: it ends only by a signal."""
    body = {
        "n_timesteps": 10**7,
        "n_envs": 2,
        "n_steps": 32,
        "batch_size": 64,
        "n_epochs": 1,
        "policy_kwargs": {"net_arch": [8]},
        "env_kwargs": {"duration": 1.0, "termination_penalty": 1.0, "preview_points": 10},
        "ballbeam": {
            "eval": {"freq": 10**9, "episodes": 1, "seed": 9000, "duration": 1.0},
            "checkpoint_freq": 64,
        },
    }
    path = tmp_path / "long.yaml"
    path.write_text(yaml.safe_dump({"BallBeam-v0": body}))
    return path


def checkpoint_timesteps(out: Path) -> int:
    try:
        return json.loads((out / "checkpoint" / "state.json").read_text())["timesteps"]
    except (OSError, ValueError, KeyError):
        return 0


def session_ends(sid: int, timeout: float = 10.0) -> bool:
    """Whether every process of the session (process group) ``sid`` is gone within ``timeout``."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            os.killpg(sid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.1)
    return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_checkpoints_the_run_and_stops_subprocess_envs_quietly(tmp_path, sig):
    """SIGTERM to train.py alone (a scheduler's stop, ``kill PID``), or a real Ctrl-C to the
    process group: the run is checkpointed where it stopped, exit code 130, no worker's
    traceback, and ``--resume`` continues from the checkpoint."""
    out = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "train.py"), *train_argv(long_config(tmp_path), out, vec="subproc")]
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        deadline = time.time() + 60
        while time.time() < deadline and checkpoint_timesteps(out) < 128:  # training, not starting
            time.sleep(0.2)
        assert checkpoint_timesteps(out) >= 128, "no periodic checkpoint in time"
        if sig == signal.SIGINT:
            os.killpg(proc.pid, sig)
        else:
            os.kill(proc.pid, sig)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "Error" not in err, err
    meta = json.loads((out / "run.json").read_text())
    done = checkpoint_timesteps(out)
    assert meta["status"] == "interrupted" and meta["checkpoint_timesteps"] == done >= 128
    assert f"interrupted at timestep {done}: checkpoint saved in" in err and "--resume" in err
    assert session_ends(proc.pid), "processes of the run outlived it"

    assert train.main(train_argv(long_config(tmp_path), out, "--resume", "--timesteps", str(done + 64))) == 0
    meta = json.loads((out / "run.json").read_text())
    assert (
        meta["status"] == "finished" and meta["timesteps"] >= done + 64 and meta["resumed"][0]["at"] == done
    )


def test_sigterm_is_ctrl_c_only_while_train_py_runs(tmp_path):
    """main() hands SIGTERM's handler back as it found it."""
    before = signal.getsignal(signal.SIGTERM)
    assert train.main(["--algo", "ppo", "--out", str(tmp_path / "r"), "--timesteps", "-1"]) == 2
    assert signal.getsignal(signal.SIGTERM) is before
