"""Layers that hold: the import contracts of pyproject.toml, and the core without the RL stack.

The contracts (``[tool.importlinter]``): use (ballbeam_eval | ballbeam_train) -> agents ->
ballbeam_env -> ballbeam_configs; inside ballbeam_env, env -> model -> params with every module
placed; the command-line modules imported by no library module; no import cycle inside a package.
Imports inside functions count the same as imports at the top of a module.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONTRACTS = ["packages", "env-layers", "scripts", "acyclic"]


def _lint(config: Path, contract: str) -> bool:
    """Check one contract of ``config`` with import-linter (configured as its command line does)."""
    pytest.importorskip("importlinter")
    from importlinter import configuration
    from importlinter.application.use_cases import lint_imports

    configuration.configure()
    return lint_imports(
        config_filename=str(config), limit_to_contracts=(contract,), cache_dir=None, no_logo=True
    )


@pytest.mark.parametrize("contract", CONTRACTS)
def test_import_contract_is_kept(contract, capsys):
    kept = _lint(ROOT / "pyproject.toml", contract)
    out = capsys.readouterr().out
    assert kept, out


def test_the_contracts_catch_an_upward_import(tmp_path):
    """The checker itself: a model module importing the env, and a cycle, are both reported."""
    pkg = tmp_path / "fakepkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "params.py").write_text("def f():\n    from fakepkg import env  # lazy, still counted\n")
    (pkg / "env.py").write_text("from fakepkg import params\n")
    cfg = tmp_path / "contracts.toml"
    cfg.write_text(
        textwrap.dedent(
            """
            [tool.importlinter]
            root_packages = ["fakepkg"]
            [[tool.importlinter.contracts]]
            id = "layers"
            name = "layers"
            type = "layers"
            containers = ["fakepkg"]
            layers = ["env", "params"]
            [[tool.importlinter.contracts]]
            id = "acyclic"
            name = "acyclic"
            type = "acyclic_siblings"
            ancestors = ["fakepkg"]
            """
        )
    )
    sys.path.insert(0, str(tmp_path))
    try:
        for contract in ("layers", "acyclic"):
            assert not _lint(cfg, contract)
        (pkg / "params.py").write_text("def f():\n    return 1\n")
        for contract in ("layers", "acyclic"):
            assert _lint(cfg, contract)
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("fakepkg", None)


BLOCKER = """
import importlib.abc, sys

BLOCKED = {"torch", "stable_baselines3", "tensorboard", "sb3_contrib"}

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked by the test)", name=name)
        return None

sys.meta_path.insert(0, Block())
"""

WITHOUT_RL = """
import gymnasium as gym
import numpy as np

import agents
import ballbeam_env  # noqa: F401

assert agents.available(), "no agent presets"
env = gym.make("BallBeam-v0", reference="sine", duration=0.5)
agent = agents.make("pid_lqr", agents.AgentContext.from_env_config(env.unwrapped.config))
obs, _ = env.reset(seed=0)
action, _ = agent.predict(obs, deterministic=True)
assert action.shape == (1,) and np.isfinite(action).all()
leaked = sorted(m for m in sys.modules if m.partition(".")[0] in BLOCKED)
assert not leaked, leaked
print("ok")
"""


def test_env_and_agents_work_without_torch_and_sb3(tmp_path):
    """``import ballbeam_env`` and ``import agents`` (and a classical agent on the env) with the RL stack blocked."""
    script = BLOCKER + WITHOUT_RL
    proc = subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stdout + proc.stderr


def test_the_blocker_blocks(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-c", BLOCKER + "import stable_baselines3\n"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode != 0 and "blocked by the test" in proc.stderr
