"""The one version helper: the package version and the commit of the checkout it runs from."""

from __future__ import annotations

import re
import shutil
import subprocess
from importlib.metadata import version
from pathlib import Path

import pytest

import ballbeam_env
from ballbeam_env.provenance import __version__, code_version, git_state

ROOT = Path(__file__).resolve().parent.parent


def test_one_version_for_the_package_and_its_metadata():
    assert ballbeam_env.__version__ == __version__ == version("ballbeam-env")


def test_the_checkout_commit_and_nothing_outside_a_checkout(tmp_path):
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    commit, dirty = git_state(ROOT)
    assert commit == head and re.fullmatch(r"[0-9a-f]{40}", commit) and isinstance(dirty, bool)
    assert code_version()[0] == __version__
    assert git_state(tmp_path) == (None, None)  # not a repository
    assert git_state(ROOT / "configs") == (None, None)  # inside one, but not its top: not ours
