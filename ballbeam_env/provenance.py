"""Where a result came from: the package version and the git commit of the code that made it.

The one place that asks git; runs, leaderboard rows and benchmarks record what it answers. A wheel
installed outside a checkout has no commit (``None``), and neither does a package that merely sits
inside some other repository (a virtual environment in a project folder).
"""

from __future__ import annotations

import subprocess
from pathlib import Path

__all__ = ["__version__", "code_version", "git_state"]

__version__ = "0.1.0"  # the package version (pyproject.toml reads it from here)

_ROOT = Path(__file__).resolve().parent.parent  # the folder holding the package: a checkout's top


def _git(root: Path, *args: str) -> str:
    return subprocess.run(
        ["git", *args], cwd=root, capture_output=True, text=True, timeout=10, check=True
    ).stdout.strip()


def git_state(root: Path | None = None) -> tuple[str | None, bool | None]:
    """``(commit, dirty)`` of the checkout whose top folder is ``root`` (default: this package's).

    ``dirty`` is whether tracked files differ from the commit. ``(None, None)`` when ``root`` is not
    the top of a git checkout or git is not available.
    """
    root = _ROOT if root is None else Path(root).resolve()
    try:
        if Path(_git(root, "rev-parse", "--show-toplevel")).resolve() != root:
            return None, None
        commit = _git(root, "rev-parse", "HEAD") or None
        dirty = bool(_git(root, "status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None, None
    return commit, dirty


def code_version() -> tuple[str, str | None, bool | None]:
    """``(package version, git commit or None, working tree dirty or None)``."""
    return (__version__, *git_state())
