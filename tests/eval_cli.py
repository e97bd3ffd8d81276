"""Helpers of the evaluation tests: ``evaluate.py`` in-process and the runs it stored."""

from __future__ import annotations

from pathlib import Path

from ballbeam_eval import cli as evaluate
from ballbeam_eval.store import Store


def run(capsys, *args) -> tuple[int, str, str]:
    """``evaluate.py ARGS`` (each turned into a string): the exit code, stdout and stderr."""
    code = evaluate.main([*map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


def stored_runs(db: Path) -> list[dict]:
    """The runs stored in the leaderboard database ``db`` (which must exist)."""
    with Store(db, create=False) as s:
        return s.runs()
