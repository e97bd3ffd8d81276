"""The CSV log of one rig run, written as it goes, and its reader."""

from __future__ import annotations

import csv
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["RunLog", "read_log", "LOG_COLUMNS"]

LOG_COLUMNS = (
    "phase",
    "k",
    "t",
    "lateness",
    "round_trip",
    "z",
    "theta",
    "u_cmd",
    "u_sent",
    "miss",
)
_HEADER = "# ballbeam rig run "


class RunLog:
    """One run's CSV log, written as it goes and flushed at least every ``interval`` seconds.
    A log never replaces an existing file.

    The file holds a JSON header line, one row of :data:`LOG_COLUMNS` per sample and ``#``
    comment lines (the stop reason, the summary).
    """

    def __init__(
        self, path: Path, header: dict[str, Any], interval: float, now: Callable[[], float] = time.monotonic
    ):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._f = open(path, "x", newline="", buffering=1 << 16)  # noqa: SIM115 - closed in close()
        self._w = csv.writer(self._f)
        self._interval = interval
        self._now = now
        self._f.write(f"{_HEADER}{json.dumps(header, sort_keys=True)}\n")
        self._w.writerow(LOG_COLUMNS)
        self._f.flush()
        self._last_flush = now()

    def row(self, values: tuple) -> None:
        self._w.writerow(values)
        now = self._now()
        if now - self._last_flush >= self._interval:
            self.flush(now)

    def comment(self, text: str) -> None:
        self._f.write(f"# {text}\n")

    def flush(self, now: float | None = None) -> None:
        self._f.flush()
        self._last_flush = self._now() if now is None else now

    @property
    def closed(self) -> bool:
        return self._f.closed

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()


def read_log(path: str | os.PathLike) -> tuple[dict[str, Any], list[dict[str, Any]], list[str]]:
    """Read a rig run log: ``(header, rows, comments)``; rows as dicts with numbers parsed."""
    header: dict[str, Any] = {}
    comments: list[str] = []
    lines: list[str] = []
    with open(path, newline="") as f:
        for line in f:
            if line.startswith(_HEADER):
                header = json.loads(line[len(_HEADER) :])
            elif line.startswith("#"):
                comments.append(line[1:].strip())
            else:
                lines.append(line)
    rows = []
    for rec in csv.DictReader(lines):
        rows.append(
            {k: (v if k == "phase" else (int(v) if k in ("k", "miss") else float(v))) for k, v in rec.items()}
        )
    return header, rows, comments
