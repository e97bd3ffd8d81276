"""train.py under real signals: SIGTERM checkpoints as Ctrl-C does, subprocess envs stop quietly."""

from __future__ import annotations

import json
import signal
import sys
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from helpers import session_ends, signal_when, tiny_ppo, write_config  # noqa: E402
from train_cli import REPO, train_argv  # noqa: E402

from ballbeam_train import cli as train  # noqa: E402


def long_config(tmp_path: Path) -> Path:
    """A tiny PPO config whose budget outlasts any test: it ends only by a signal."""
    body = tiny_ppo(timesteps=10**7, n_steps=32, net=8, eval_freq=10**9)
    return write_config(tmp_path / "long.yaml", body)


def checkpoint_timesteps(out: Path) -> int:
    try:
        return json.loads((out / "checkpoint" / "state.json").read_text())["timesteps"]
    except (OSError, ValueError, KeyError):
        return 0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_checkpoints_the_run_and_stops_subprocess_envs_quietly(tmp_path, sig):
    """SIGTERM to train.py alone (a scheduler's stop, ``kill PID``), or a real Ctrl-C to the
    process group: the run is checkpointed where it stopped, exit code 130, no worker's
    traceback, and ``--resume`` continues from the checkpoint."""
    out = tmp_path / "run"
    cmd = [sys.executable, str(REPO / "train.py"), *train_argv(long_config(tmp_path), out, vec="subproc")]
    training = lambda: checkpoint_timesteps(out) >= 128  # training, not starting
    proc, _, err = signal_when(cmd, tmp_path, training, sig, "no periodic checkpoint in time")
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
