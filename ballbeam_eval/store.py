"""The leaderboard store: one SQLite row per run, its trajectory in an ``.npz`` beside the database.

Layout for ``results/leaderboard.sqlite``::

    results/leaderboard.sqlite          table ``runs`` (see :data:`COLUMNS`), schema version in
                                        ``PRAGMA user_version``
    results/leaderboard_runs/UID.npz    the trajectory of run UID (see runner.TRAJECTORY_KEYS)

Each run is written in its own transaction (the trajectory first, then the row), so an
interrupted evaluation keeps every finished run and never leaves a half-written row. A run that
stopped early has ``total = inf`` and ``status = 'failed'``.

Schema versions: the first schema is created by :data:`BASE_SCHEMA` and brought to
:data:`SCHEMA_VERSION` by :data:`MIGRATIONS` (version ``v`` -> ``v + 1``), so a database from an
older release is migrated in place (after a copy ``NAME.sqlite.bak-vN``) when it is opened.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sqlite3
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Store", "StoreError", "SCHEMA_VERSION", "COLUMNS", "MIGRATIONS", "LOCK_TIMEOUT", "LOCK_GIVE_UP"]

SCHEMA_VERSION = 1
LOCK_TIMEOUT = 10.0  # s to wait for another writer before saying the database is locked
LOCK_GIVE_UP = 600.0  # s a finished run waits (retrying) for a lock before its row is given up

# (name, SQL type, meaning)
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("id", "INTEGER PRIMARY KEY AUTOINCREMENT", "row number"),
    ("uid", "TEXT UNIQUE NOT NULL", "run id (also the trajectory's file name)"),
    ("evaluation", "TEXT NOT NULL", "id of the evaluate.py invocation"),
    ("created", "TEXT NOT NULL", "UTC time the run finished, ISO 8601"),
    ("agent", "TEXT NOT NULL", "agent name (preset, ppo:PATH, module:callable)"),
    ("agent_kind", "TEXT NOT NULL", "preset, ppo, sac, td3 or callable"),
    ("agent_config", "TEXT NOT NULL", "JSON: what identifies the agent"),
    ("agent_hash", "TEXT NOT NULL", "sha256 of agent_config, 12 hex digits"),
    ("scenario", "TEXT NOT NULL", "scenario name"),
    ("scenario_config", "TEXT NOT NULL", "JSON: the scenario's env settings"),
    ("scenario_hash", "TEXT NOT NULL", "sha256 of the scenario's env settings, 12 hex digits"),
    ("seed", "INTEGER NOT NULL", "env seed"),
    ("backend", "TEXT NOT NULL", "sim or rig"),
    ("backend_options", "TEXT NOT NULL", "JSON: e.g. the rig spec"),
    ("safety_filter", "INTEGER NOT NULL", "1 if the agent ran behind the CBF safety filter"),
    ("status", "TEXT NOT NULL", "completed, failed (stopped early), error or interrupted (Ctrl-C)"),
    ("stop_reason", "TEXT", "why a run stopped early or failed"),
    ("tracking", "REAL", "1800 J_tracking"),
    ("energy", "REAL", "5 J_energy"),
    ("safety", "REAL", "10 J_safety"),
    ("total", "REAL", "J_total; inf for a run that did not complete"),
    ("duration", "REAL NOT NULL", "horizon asked for, s"),
    ("sim_time", "REAL NOT NULL", "time reached, s"),
    ("steps", "INTEGER NOT NULL", "control steps taken"),
    ("wall_time", "REAL NOT NULL", "wall-clock time of the run, s"),
    ("package_version", "TEXT NOT NULL", "ballbeam-env version"),
    ("git_commit", "TEXT", "git commit of the code (NULL outside a git checkout)"),
    ("trajectory", "TEXT", "trajectory file, relative to the database's folder"),
    ("extra", "TEXT NOT NULL", "JSON: anything else (rig timing, git dirty flag, ...)"),
)
JSON_COLUMNS = ("agent_config", "scenario_config", "backend_options", "extra")

BASE_SCHEMA = (
    "CREATE TABLE runs (\n    " + ",\n    ".join(f"{n} {t}" for n, t, _ in COLUMNS) + "\n)",
    "CREATE INDEX runs_agent_scenario ON runs (agent, scenario)",
    "CREATE INDEX runs_evaluation ON runs (evaluation)",
)
# MIGRATIONS[v]: SQL statements that bring a version-v database to version v + 1.
MIGRATIONS: dict[int, tuple[str, ...]] = {}


class StoreError(RuntimeError):
    """The database cannot be used (locked, corrupt, not a leaderboard, of another schema)."""


def _probe_folder(folder: Path) -> None:
    """Create and remove a file in ``folder`` (``os.access`` says yes to root on a read-only mount)."""
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".write-probe-")
    os.close(fd)
    os.unlink(tmp)


def _is_sqlite(path: Path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(16) == b"SQLite format 3\x00"


class Store:
    """The leaderboard database.

    Parameters
    ----------
    path : str or Path
        The SQLite file; created (with its folder) if it does not exist and ``create`` is True.
    create : bool
        False to refuse a missing database (``evaluate.py leaderboard``).
    readonly : bool
        Open for reading only (the leaderboard and plot commands): works on a read-only file or
        folder; :meth:`add_run` then fails.
    """

    def __init__(self, path: str | os.PathLike[str], create: bool = True, readonly: bool = False):
        self.path = Path(path)
        self.readonly = readonly
        self.runs_dir = self.path.with_name(self.path.stem + "_runs")
        if self.path.exists():
            if self.path.is_dir():
                raise StoreError(f"{self.path} is a folder, not a database file")
            if self.path.stat().st_size and not _is_sqlite(self.path):
                raise StoreError(
                    f"{self.path} is not an SQLite database (corrupt, or another file); "
                    "move it aside or pass --db with another path"
                )
        elif not create or readonly:
            raise StoreError(
                f"no leaderboard database at {self.path}; run `python evaluate.py` first or pass --db PATH"
            )
        else:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise StoreError(f"cannot create the folder of {self.path}: {exc.strerror or exc}") from None
        try:
            if readonly:  # never writes, so a read-only file or folder is fine
                uri = f"{self.path.resolve().as_uri()}?mode=ro"
                self.conn = sqlite3.connect(uri, timeout=LOCK_TIMEOUT, isolation_level=None, uri=True)
            else:
                self.conn = sqlite3.connect(self.path, timeout=LOCK_TIMEOUT, isolation_level=None)
        except sqlite3.Error as exc:
            raise StoreError(f"cannot open {self.path}: {exc}") from None
        self.conn.row_factory = sqlite3.Row
        try:
            self._prepare()
        except sqlite3.OperationalError as exc:
            self.conn.close()
            if "locked" in str(exc) or "busy" in str(exc):
                raise StoreError(
                    f"{self.path} is locked by another process (another evaluate.py still writing?); "
                    "wait for it to finish, or pass --db with another path"
                ) from None
            raise StoreError(f"cannot use {self.path}: {exc}") from None
        except sqlite3.DatabaseError as exc:
            self.conn.close()
            raise StoreError(
                f"{self.path} is not a usable SQLite database ({exc}); move it aside or "
                "pass --db with another path"
            ) from None
        except StoreError:
            self.conn.close()
            raise

    # ------------------------------------------------------------------ schema
    def _prepare(self) -> None:
        conn = self.conn
        # BEGIN IMMEDIATE fails (after LOCK_TIMEOUT) if another writer holds the file
        conn.execute("BEGIN" if self.readonly else "BEGIN IMMEDIATE")
        try:
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            if version == 0 and not tables:
                for stmt in BASE_SCHEMA:
                    conn.execute(stmt)
                for v in range(1, SCHEMA_VERSION):
                    for stmt in MIGRATIONS[v]:
                        conn.execute(stmt)
                conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                conn.execute("COMMIT")
                return
            if version == 0 or "runs" not in tables:
                raise StoreError(
                    f"{self.path} is an SQLite database but not a BallBeam leaderboard "
                    f"(tables {sorted(tables)}, no schema version); pass --db with another path"
                )
            if version > SCHEMA_VERSION:
                raise StoreError(
                    f"{self.path} has schema version {version}, written by a newer ballbeam-env; this one "
                    f"reads version {SCHEMA_VERSION}. Upgrade ballbeam-env, or pass --db with another path"
                )
            conn.execute("ROLLBACK")
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise
        if version < SCHEMA_VERSION:
            if self.readonly:
                raise StoreError(
                    f"{self.path} has schema version {version} and must be migrated to version "
                    f"{SCHEMA_VERSION} first: run evaluate.py on it once with write access"
                )
            self._migrate(version)

    def check_writable(self, trajectories: bool = True) -> None:
        """Raise :class:`StoreError` unless a run can be stored: the database file, its folder
        (SQLite's journal) and, if ``trajectories``, the trajectories' folder are writable.
        Called before the first run, so that no computed run is lost to a read-only store."""
        what = "the database"
        try:
            if self.readonly:
                raise StoreError(f"{self.path} was opened read-only")
            self.conn.execute("BEGIN IMMEDIATE")
            try:
                self.conn.execute(f"PRAGMA user_version = {self.version}")  # a write, rolled back
            finally:
                self.conn.execute("ROLLBACK")
            what = "its folder"
            _probe_folder(self.path.parent)
            if trajectories:
                what = "the trajectories' folder"
                self.runs_dir.mkdir(parents=True, exist_ok=True)
                _probe_folder(self.runs_dir)
        except sqlite3.OperationalError as exc:
            raise StoreError(
                f"cannot write to {self.path} ({exc}); make it writable or pass --db with another path"
            ) from None
        except OSError as exc:
            raise StoreError(
                f"cannot store runs in {self.path}: {what} is not writable ({exc.strerror or exc}); "
                "pass --db with another path"
            ) from None

    def _migrate(self, version: int) -> None:
        missing = [v for v in range(version, SCHEMA_VERSION) if v not in MIGRATIONS]
        if missing:
            raise StoreError(
                f"{self.path} has schema version {version} and no migration from version "
                f"{missing[0]} exists; pass --db with another path"
            )
        backup = self.path.with_name(f"{self.path.name}.bak-v{version}")
        shutil.copy2(self.path, backup)
        conn = self.conn
        conn.execute("BEGIN IMMEDIATE")
        try:
            for v in range(version, SCHEMA_VERSION):
                for stmt in MIGRATIONS[v]:
                    conn.execute(stmt)
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        self.migrated_from = version
        self.backup = backup

    @property
    def version(self) -> int:
        return int(self.conn.execute("PRAGMA user_version").fetchone()[0])

    # ------------------------------------------------------------------ writing
    def add_run(self, record: Mapping[str, Any], trajectory: Mapping[str, np.ndarray] | None = None) -> int:
        """Store one run: its trajectory (if any) then its row, in one transaction. Returns the row id.

        ``record`` maps column names (all but ``id`` and ``trajectory``) to values; the JSON
        columns may be given as Python objects.
        """
        row = dict(record)
        row.pop("id", None)
        if trajectory:
            self.runs_dir.mkdir(parents=True, exist_ok=True)
            target = self.runs_dir / f"{row['uid']}.npz"
            fd, tmp = tempfile.mkstemp(dir=self.runs_dir, suffix=".npz.tmp")
            try:
                with os.fdopen(fd, "wb") as fh:
                    np.savez_compressed(fh, **trajectory)
                os.replace(tmp, target)
            except BaseException:
                if os.path.exists(tmp):
                    os.unlink(tmp)
                raise
            row["trajectory"] = str(target.relative_to(self.path.parent))
        else:
            row.setdefault("trajectory", None)
        for key in JSON_COLUMNS:
            if not isinstance(row.get(key, ""), str):
                row[key] = json.dumps(row[key], sort_keys=True, default=str)
        names = [n for n, _, _ in COLUMNS if n != "id"]
        unknown = sorted(set(row) - set(names))
        if unknown:
            raise ValueError(f"unknown run field(s) {unknown}")
        values = [row.get(n) for n in names]
        sql = f"INSERT INTO runs ({', '.join(names)}) VALUES ({', '.join('?' * len(names))})"
        return self._insert(sql, values, row.get("trajectory"))

    def _insert(self, sql: str, values: list[Any], trajectory: str | None) -> int:
        """Insert one row in its own transaction; while another process holds the lock, wait
        and retry (saying so on stderr) for up to :data:`LOCK_GIVE_UP` seconds."""
        give_up = time.monotonic() + LOCK_GIVE_UP
        told = False
        while True:
            try:
                with self.conn:  # one transaction: committed, or rolled back on any error
                    self.conn.execute("BEGIN IMMEDIATE")
                    cur = self.conn.execute(sql, values)
                return int(cur.lastrowid)
            except sqlite3.OperationalError as exc:
                locked = "locked" in str(exc) or "busy" in str(exc)
                if not locked or time.monotonic() > give_up:
                    raise StoreError(
                        f"cannot write the run to {self.path}: {exc} (its trajectory is kept in {trajectory})"
                    ) from None
                if not told:
                    print(
                        f"store: {self.path} is locked by another process; waiting to store the run "
                        f"(up to {LOCK_GIVE_UP:g} s)",
                        file=sys.stderr,
                    )
                    told = True
                time.sleep(min(1.0, LOCK_TIMEOUT))

    # ------------------------------------------------------------------ reading
    def runs(self, evaluation: str | None = None, ids: Iterable[int] | None = None) -> list[dict[str, Any]]:
        """Rows as dicts (JSON columns parsed), oldest first; optionally one evaluation's or some ids."""
        sql, args = "SELECT * FROM runs", []
        if evaluation is not None:
            sql, args = sql + " WHERE evaluation = ?", [evaluation]
        elif ids is not None:
            ids = list(ids)
            sql, args = sql + f" WHERE id IN ({', '.join('?' * len(ids))})", ids
        try:
            rows = self.conn.execute(sql + " ORDER BY id", args).fetchall()
        except sqlite3.OperationalError as exc:
            raise StoreError(f"cannot read {self.path}: {exc}") from None
        out = []
        for r in rows:
            d = dict(r)
            for key in JSON_COLUMNS:
                d[key] = json.loads(d[key]) if d.get(key) else {}
            out.append(d)
        return out

    def trajectory(self, run: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """The saved trajectory of a run (a row of :meth:`runs`); empty if it has none."""
        rel = run.get("trajectory")
        if not rel:
            return {}
        path = self.path.parent / rel
        try:
            with np.load(path) as data:
                return {k: data[k] for k in data.files}
        except (OSError, ValueError) as exc:
            raise StoreError(f"cannot read the trajectory of run {run.get('id')} ({path}): {exc}") from None

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    return value


def json_record(row: Mapping[str, Any]) -> dict[str, Any]:
    """A row for JSON output: the database's field names, non-finite numbers (at any depth) as null."""
    return {k: _finite_or_none(v) for k, v in row.items()}
