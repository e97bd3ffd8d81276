"""The default ``python evaluate.py``: the presets and the shipped learned agents; without the RL
stack, the presets and one line saying why the learned ones are missing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from ballbeam_eval.agent_specs import default_agents, pretrained_dir

ROOT = Path(__file__).resolve().parent.parent
ARGS = ["--scenarios", "sine", "--duration", "0.5", "--jobs", "0", "--no-oracle", "--no-plots"]
ARGS += ["--no-trajectories", "--no-progress"]

# an import of torch / stable-baselines3 fails, as in an installation without the RL extra
BLOCKER = """
import importlib.abc, sys

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in {"torch", "stable_baselines3", "tensorboard", "sb3_contrib"}:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked by the test)", name=name)
        return None

sys.meta_path.insert(0, Block())
from ballbeam_eval import cli
sys.exit(cli.main(sys.argv[1:]))
"""


def test_the_repo_ships_learned_agents():
    shipped = sorted(p.name for p in pretrained_dir().iterdir() if (p / "model.json").is_file())
    assert {"ppo", "ppo_residual", "dagger"} <= set(shipped)


def test_without_the_rl_stack_the_classical_agents_run_and_one_line_says_why(tmp_path):
    argv = [*ARGS, "--db", str(tmp_path / "lb.sqlite")]
    proc = subprocess.run(
        [sys.executable, "-c", BLOCKER, *argv], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    why = [ln for ln in proc.stderr.splitlines() if "learned agents" in ln]
    assert len(why) == 1 and "RL stack" in why[0] and "pip install" in why[0], proc.stderr
    assert "pid_lqr" in proc.stdout and "preview_lqr" in proc.stdout
    assert "pretrained/" not in proc.stdout


def test_with_the_rl_stack_the_learned_agents_are_on_the_default_leaderboard(tmp_path, capsys, monkeypatch):
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("torch")
    from ballbeam_eval import cli

    monkeypatch.chdir(ROOT)
    names, note = default_agents()
    assert note is None
    assert {"ppo:pretrained/ppo", "ppo:pretrained/ppo_residual", "ppo:pretrained/dagger"} <= set(names)
    assert cli.main([*ARGS, "--db", str(tmp_path / "lb.sqlite")]) == 0
    out = capsys.readouterr()
    assert "learned agents" not in out.err
    for name in ("pid_lqr", "preview_lqr", "ppo:pretrained/ppo", "ppo:pretrained/dagger"):
        assert name in out.out
