"""What a wheel ships: every package folder is listed in pyproject.toml and every config file is package data."""

from __future__ import annotations

import fnmatch
import importlib
from pathlib import Path

import pytest

import agents
from ballbeam_configs import config_path

tomllib = pytest.importorskip("tomllib")  # Python 3.11+

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]
SKIP = {"tests", "benchmarks", "docs", "build", "dist"}


def _folder(package: str) -> Path:
    top, *rest = package.split(".")
    return ROOT / SETUPTOOLS.get("package-dir", {}).get(top, top) / Path(*rest)


def test_every_package_folder_is_listed():
    on_disk = set()
    for init in ROOT.rglob("__init__.py"):
        rel = init.parent.relative_to(ROOT)
        if rel.parts and rel.parts[0] not in SKIP and not any(p.startswith(".") for p in rel.parts):
            on_disk.add(rel)
    listed = {_folder(p).relative_to(ROOT) for p in SETUPTOOLS["packages"]}
    assert on_disk == listed, f"not listed: {sorted(map(str, on_disk - listed))}, missing: {listed - on_disk}"


def test_every_config_file_is_package_data():
    patterns = SETUPTOOLS["package-data"]["ballbeam_configs"]
    configs = ROOT / "configs"
    files = [p.relative_to(configs).as_posix() for p in configs.rglob("*.yaml")]
    assert files
    missing = [
        f
        for f in files
        if not any(fnmatch.fnmatch(f, pat) and f.count("/") == pat.count("/") for pat in patterns)
    ]
    assert not missing


def test_the_configs_package_is_the_repo_folder_and_env_overrides_it(tmp_path, monkeypatch):
    assert config_path("agents").resolve() == (ROOT / "configs" / "agents").resolve()
    assert "pid_lqr" in agents.available()
    (tmp_path / "agents").mkdir()
    (tmp_path / "agents" / "mine.yaml").write_text("agent: zero\n")
    monkeypatch.setenv("BALLBEAM_CONFIGS", str(tmp_path))
    assert config_path("agents") == tmp_path / "agents"
    assert agents.available() == ["mine"]


def test_console_scripts_resolve_to_main_functions():
    scripts = PYPROJECT["project"]["scripts"]
    assert set(scripts) == {"ballbeam-evaluate", "ballbeam-train"}
    for target in scripts.values():
        module, _, name = target.partition(":")
        assert getattr(importlib.import_module(module), name).__name__ == "main"


def test_ci_runs_the_readme_test_command():
    """`.ci/run` runs the README's test command verbatim (after making and activating its venv)."""
    readme = (ROOT / "README.md").read_text()
    block = readme.split("Install and run the tests", 1)[1]
    command = next(line.strip() for line in block.splitlines() if line.startswith("    python3 -m venv"))
    prefix = "python3 -m venv .venv && . .venv/bin/activate && "
    assert command.startswith(prefix)
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert command[len(prefix) :] in ci_lines
