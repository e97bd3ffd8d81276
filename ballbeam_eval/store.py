"""The leaderboard store: one row per run in SQLite or PostgreSQL, each trajectory in an ``.npz`` file.

Where it is (``evaluate.py --db``)::

    results/leaderboard.sqlite            an SQLite file (also ``sqlite:///results/leaderboard.sqlite``)
    postgresql://USER:PASS@HOST:5432/NAME  a PostgreSQL database (driver: psycopg 3)

and what it holds::

    table runs      one row per run (see :data:`COLUMNS`)
    table oracles   the oracle cache of :mod:`ballbeam_eval.oracle` (see :data:`ORACLE_COLUMNS`)
    schema version  ``PRAGMA user_version`` in SQLite, table ``ballbeam_schema`` in PostgreSQL
    UID.npz         the trajectory of run UID (see runner.TRAJECTORY_KEYS): beside an SQLite file in
                    ``results/leaderboard_runs/``; for a URL in ``results/NAME_runs/`` of the machine
                    that ran it, or in the folder given as ``--trajectory-dir``

Both back ends go through SQLAlchemy Core (one schema, one set of statements). Many evaluations may
write one store at once, on one machine or many: a run's id is a UUID (``uid`` is unique), each run
is written in its own transaction (the trajectory first, then the row), so an interrupted
evaluation keeps every finished run and never leaves a half-written row, and an insert retried
after a lost connection whose first attempt had committed is not stored twice. SQLite serialises
the writers (``BEGIN IMMEDIATE``; a writer waits for the lock), PostgreSQL takes an advisory lock
while it creates or migrates the schema. A run that stopped early has ``total = inf`` and
``status = 'failed'``.

Schema versions: the first schema (:data:`BASE_COLUMNS`) is brought to :data:`SCHEMA_VERSION` by
:data:`MIGRATIONS` (version ``v`` -> ``v + 1``; each step an SQL statement or a function of the
connection), so a database from an older release is migrated in place when it is opened for
writing (an SQLite file after a copy ``NAME.sqlite.bak-vN``; on PostgreSQL in one transaction).
Opened read-only, an older database is read as it is.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import socket
import sqlite3
import sys
import tempfile
import threading
import time
import zipfile
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import (
    Column,
    Float,
    Index,
    Integer,
    MetaData,
    PrimaryKeyConstraint,
    Table,
    Text,
    bindparam,
    create_engine,
    delete,
    event,
    insert,
    inspect,
    text,
)
from sqlalchemy import exc as sa_exc
from sqlalchemy.engine import URL, Connection, Engine, make_url
from sqlalchemy.pool import NullPool

__all__ = [
    "Store",
    "StoreError",
    "Location",
    "SCHEMA_VERSION",
    "COLUMNS",
    "ORACLE_COLUMNS",
    "MIGRATIONS",
    "LOCK_TIMEOUT",
    "LOCK_GIVE_UP",
]

SCHEMA_VERSION = 2
LOCK_TIMEOUT = 10.0  # s to wait for another writer (or a server) before saying the database is locked
LOCK_GIVE_UP = 600.0  # s a finished run waits (retrying) for a lock or the server before its row is given up
STALE_TMP_AGE = 3600.0  # s after which a trajectory's temporary file is garbage from a killed writer
PG_LOCK_KEY = 0x0BA11BEA  # PostgreSQL advisory lock held while the schema is created or migrated

# (name, SQL type, meaning): the columns of table runs
BASE_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("id", "INTEGER PRIMARY KEY AUTOINCREMENT", "row number"),
    ("uid", "TEXT UNIQUE NOT NULL", "run id, a UUID (also the trajectory's file name)"),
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
    ("trajectory", "TEXT", "trajectory file, relative to the database's folder (SQLite) or --trajectory-dir"),
    ("extra", "TEXT NOT NULL", "JSON: anything else (rig timing, git dirty flag, ...)"),
)
COLUMNS = (*BASE_COLUMNS, ("host", "TEXT", "name of the machine that ran it (schema version 2)"))
JSON_COLUMNS = ("agent_config", "scenario_config", "backend_options", "extra")

# the oracle cache (ballbeam_eval.oracle): one row per problem and run it belongs to
ORACLE_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("key_hash", "TEXT NOT NULL", "the problem (OracleProblem.key_hash)"),
    ("key", "TEXT NOT NULL", "JSON: what the problem is"),
    ("scenario", "TEXT NOT NULL", "scenario name"),
    ("scenario_hash", "TEXT NOT NULL", "the run's scenario settings"),
    ("seed", "INTEGER NOT NULL", "the run's seed"),
    ("duration", "REAL NOT NULL", "the run's horizon, s"),
    ("version", "INTEGER NOT NULL", "oracle version"),
    ("status", "TEXT NOT NULL", "solved or not converged"),
    ("total", "REAL", "J_total of the solution"),
    ("tracking", "REAL", "its J_tracking"),
    ("energy", "REAL", "its J_energy"),
    ("replay_total", "REAL", "J_total of the solution replayed in the env"),
    ("replay_status", "TEXT", "how the replay ended"),
    ("reference_total", "REAL", "the total the ratios divide by"),
    ("iterations", "INTEGER", "solver iterations"),
    ("solve_time", "REAL", "s"),
    ("message", "TEXT", "the solver's message"),
    ("created", "TEXT NOT NULL", "UTC time, ISO 8601"),
)
ORACLE_KEY = ("key_hash", "scenario_hash", "seed", "duration")

_TYPES = {"INTEGER": Integer, "TEXT": Text, "REAL": Float}


def _column(name: str, sql: str) -> Column:
    words = sql.split()
    primary = "PRIMARY" in words
    return Column(
        name,
        _TYPES[words[0]](),
        primary_key=primary,
        autoincrement=True if "AUTOINCREMENT" in words else "auto",
        unique=True if "UNIQUE" in words else None,
        nullable=not (primary or "NOT" in words),
    )


def _runs_table(metadata: MetaData, columns: tuple[tuple[str, str, str], ...]) -> Table:
    return Table(
        "runs",
        metadata,
        *(_column(n, t) for n, t, _ in columns),
        Index("runs_agent_scenario", "agent", "scenario"),
        Index("runs_evaluation", "evaluation"),
        sqlite_autoincrement=True,
    )


BASE_METADATA = MetaData()  # schema version 1
_runs_table(BASE_METADATA, BASE_COLUMNS)
METADATA = MetaData()  # schema version SCHEMA_VERSION
RUNS = _runs_table(METADATA, COLUMNS)
ORACLES = Table(
    "oracles", METADATA, *(_column(n, t) for n, t, _ in ORACLE_COLUMNS), PrimaryKeyConstraint(*ORACLE_KEY)
)
SCHEMA_TABLE = Table("ballbeam_schema", METADATA, Column("version", Integer, nullable=False))


def _create_oracles(conn: Connection) -> None:
    ORACLES.create(conn, checkfirst=True)  # older stores may have it (ballbeam_eval.oracle made it)


Step = str | Callable[[Connection], None]
# MIGRATIONS[v]: the steps that bring a version-v database to version v + 1
MIGRATIONS: dict[int, tuple[Step, ...]] = {
    1: ("ALTER TABLE runs ADD COLUMN host TEXT", _create_oracles),
}


class StoreError(RuntimeError):
    """The database cannot be used (locked, unreachable, corrupt, not a leaderboard, of another schema)."""


@dataclass(frozen=True)
class Location:
    """Where a store is, from what ``--db`` says (a path, ``sqlite:///PATH`` or ``postgresql://...``).

    ``path`` is the SQLite file (None for a server), ``url`` the server's URL (None for a file),
    ``label`` what messages show (no password), ``home`` the folder of its default trajectories,
    plots and ``<db>.md`` (the file's folder; ``results/`` for a server), ``name`` its base name.
    """

    path: Path | None
    url: URL | None
    label: str
    home: Path
    name: str

    @classmethod
    def parse(cls, db: str | os.PathLike[str] | Location) -> Location:
        if isinstance(db, Location):
            return db
        spec = os.fspath(db)
        if "://" not in spec:
            path = Path(spec)
            return cls(path, None, str(path), path.parent, path.stem)
        try:
            url = make_url(spec)
        except sa_exc.ArgumentError:
            raise StoreError("--db: not a database URL (give sqlite:///PATH or postgresql://...)") from None
        backend = url.get_backend_name()
        shown = url.render_as_string(hide_password=True)
        if backend == "sqlite":
            if not url.database or url.database == ":memory:":
                raise StoreError(
                    f"--db {shown}: give the SQLite file, e.g. sqlite:///results/leaderboard.sqlite"
                )
            path = Path(url.database)
            return cls(path, None, str(path), path.parent, path.stem)
        if backend in ("postgresql", "postgres"):
            if url.drivername in ("postgresql", "postgres"):
                url = url.set(drivername="postgresql+psycopg")  # psycopg 3 (SQLAlchemy's default is psycopg2)
            if not url.database:
                raise StoreError(f"--db {shown}: name the database, e.g. postgresql://HOST/ballbeam")
            return cls(None, url, shown, Path("results"), url.database)
        raise StoreError(
            f"--db {shown}: unsupported database {backend!r}; "
            "give an SQLite path, sqlite:///PATH or postgresql://USER@HOST/NAME"
        )

    @property
    def table(self) -> Path:
        """``<db>.md``: the Markdown leaderboard written beside the store."""
        return self.home / f"{self.name}.md"

    def runs_dir(self) -> Path:
        """The default trajectories' folder."""
        return self.home / f"{self.name}_runs"


def _probe_folder(folder: Path) -> None:
    """Create and remove a file in ``folder`` (``os.access`` says yes to root on a read-only mount)."""
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".write-probe-")
    os.close(fd)
    os.unlink(tmp)


def _is_sqlite(path: Path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(16) == b"SQLite format 3\x00"


class _SignalHold:
    """Hold SIGINT and SIGTERM back while a run is written, then deliver them.

    In the main thread (the only one Python delivers signals to) each signal's handler is replaced
    by one that notes the signal; on leaving, the handlers are restored and every noted signal is
    handed to its handler, so a Ctrl-C arrives as a ``KeyboardInterrupt`` after the write instead of
    in the middle of a zip file. :meth:`released` lets signals through for a while (waiting for a
    lock must stay interruptible). Signals whose handler Python did not install are not touched.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self._old: dict[int, Any] = {}
        self._noted: list[int] = []

    def __enter__(self) -> _SignalHold:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                old = signal.getsignal(sig)
                if old is not None:
                    self._old[sig] = signal.signal(sig, self._note)
        return self

    def _note(self, signum: int, frame: Any) -> None:
        self._noted.append(signum)

    def __exit__(self, *exc: object) -> None:
        old, self._old = self._old, {}
        for sig, handler in old.items():
            signal.signal(sig, handler)
        noted, self._noted = dict.fromkeys(self._noted), []
        for sig in noted:  # once each, in the order they came
            handler = old.get(sig)
            if callable(handler):
                handler(sig, None)
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), sig)

    @contextlib.contextmanager
    def released(self) -> Iterator[None]:
        """Signals through (the held ones delivered first) inside a hold; a no-op outside one."""
        held = bool(self._old)
        if held:
            self.__exit__()
        try:
            yield
        finally:
            if held:
                self.__enter__()


def _reason(exc: BaseException) -> str:
    """The database's own message (without SQLAlchemy's statement dump)."""
    orig = getattr(exc, "orig", None)
    return " ".join(str(orig if orig is not None else exc).split())


def _locked(exc: BaseException) -> bool:
    return isinstance(exc, sa_exc.OperationalError) and any(w in _reason(exc) for w in ("locked", "busy"))


class Store:
    """The leaderboard database.

    Parameters
    ----------
    db : str or Path or Location
        An SQLite file (a path or ``sqlite:///PATH``; created with its folder if it does not exist
        and ``create`` is True) or a PostgreSQL URL ``postgresql://USER:PASS@HOST:PORT/NAME`` (the
        database must exist; its tables are created on first use).
    create : bool
        False to refuse a missing SQLite file (``evaluate.py leaderboard``).
    readonly : bool
        Open for reading only (the leaderboard and plot commands): works on a read-only file or
        folder, or a read-only database user; :meth:`add_run` then fails.
    trajectories : str or Path, optional
        The trajectories' folder (default: see :class:`Location`).
    """

    def __init__(
        self,
        db: str | os.PathLike[str] | Location,
        create: bool = True,
        readonly: bool = False,
        trajectories: str | os.PathLike[str] | None = None,
    ):
        self.where = Location.parse(db)
        self.path = self.where.path
        self.label = self.where.label
        self.readonly = readonly
        self.runs_dir = Path(trajectories) if trajectories is not None else self.where.runs_dir()
        # the folder a row's trajectory path is relative to
        self.trajectory_base = self.path.parent if self.path is not None else self.runs_dir
        self.tables: set[str] = set()
        if self.path is not None:
            self._check_file(create)
        try:
            self.engine = self._engine()
            self.reader = self.engine.execution_options(ballbeam_read=True)
        except ImportError as exc:
            raise StoreError(
                f"cannot use {self.label}: {exc}; install the PostgreSQL driver: pip install 'psycopg[binary]'"
            ) from None
        try:
            self._prepare()
        except BaseException:
            self.engine.dispose()
            raise

    @property
    def is_sqlite(self) -> bool:
        return self.path is not None

    def _check_file(self, create: bool) -> None:
        path = self.path
        assert path is not None
        if path.exists():
            if path.is_dir():
                raise StoreError(f"{path} is a folder, not a database file")
            if path.stat().st_size and not _is_sqlite(path):
                raise StoreError(
                    f"{path} is not an SQLite database (corrupt, or another file); "
                    "move it aside or pass --db with another path"
                )
        elif not create or self.readonly:
            raise StoreError(
                f"no leaderboard database at {path}; run `python evaluate.py` first or pass --db PATH"
            )
        else:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise StoreError(f"cannot create the folder of {path}: {exc.strerror or exc}") from None

    def _engine(self) -> Engine:
        """One connection per operation (NullPool): nothing stays open while the runs go, and a
        forked process inherits no connection."""
        if self.path is None:
            engine = create_engine(
                self.where.url,
                poolclass=NullPool,
                connect_args={"connect_timeout": max(1, int(LOCK_TIMEOUT))},
            )
            return engine.execution_options(postgresql_readonly=True) if self.readonly else engine
        path, readonly = self.path, self.readonly

        def connect() -> sqlite3.Connection:
            if readonly:  # never writes, so a read-only file or folder is fine
                uri = f"{path.resolve().as_uri()}?mode=ro"
                return sqlite3.connect(
                    uri, timeout=LOCK_TIMEOUT, isolation_level=None, uri=True, check_same_thread=False
                )
            return sqlite3.connect(path, timeout=LOCK_TIMEOUT, isolation_level=None, check_same_thread=False)

        engine = create_engine("sqlite://", creator=connect, poolclass=NullPool)

        # SQLAlchemy's documented recipe: the driver does not begin, we do; IMMEDIATE takes the
        # write lock at the start (after LOCK_TIMEOUT: "database is locked")
        # (reads, through self.reader, begin DEFERRED: they wait for no other writer)
        def begin(conn: Connection) -> None:
            reading = readonly or conn.get_execution_options().get("ballbeam_read", False)
            conn.exec_driver_sql("BEGIN" if reading else "BEGIN IMMEDIATE")

        event.listen(engine, "begin", begin)
        return engine

    # ------------------------------------------------------------------ schema
    def _version(self, conn: Connection) -> tuple[int, set[str]]:
        tables = set(inspect(conn).get_table_names())
        if self.is_sqlite:
            return int(conn.exec_driver_sql("PRAGMA user_version").scalar_one()), tables
        if "ballbeam_schema" in tables:
            return int(conn.execute(SCHEMA_TABLE.select()).scalar_one()), tables
        return 0, tables

    def _set_version(self, conn: Connection, version: int) -> None:
        if self.is_sqlite:
            conn.exec_driver_sql(f"PRAGMA user_version = {int(version)}")
            return
        SCHEMA_TABLE.create(conn, checkfirst=True)
        conn.execute(delete(SCHEMA_TABLE))
        conn.execute(insert(SCHEMA_TABLE).values(version=int(version)))

    def _lock_schema(self, conn: Connection) -> None:
        if not self.is_sqlite:  # SQLite: BEGIN IMMEDIATE already serialises
            conn.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": PG_LOCK_KEY})

    def _fail(self, exc: BaseException, doing: str) -> StoreError:
        """A database error as a :class:`StoreError` saying what to do."""
        if _locked(exc):
            return StoreError(
                f"{self.label} is locked by another process (another evaluate.py still writing?); "
                "wait for it to finish, or pass --db with another path"
            )
        if isinstance(exc, sa_exc.OperationalError) and not self.is_sqlite:
            return StoreError(
                f"cannot {doing} {self.label}: {_reason(exc)}; is the server running and reachable?"
            )
        if isinstance(exc, sa_exc.DatabaseError) and self.is_sqlite and "not a database" in _reason(exc):
            return StoreError(
                f"{self.label} is not a usable SQLite database ({_reason(exc)}); move it aside or "
                "pass --db with another path"
            )
        return StoreError(f"cannot {doing} {self.label}: {_reason(exc)}")

    def _prepare(self) -> None:
        try:
            with self.engine.begin() as conn:
                if not self.readonly:
                    self._lock_schema(conn)
                version, tables = self._version(conn)
                empty = not tables if self.is_sqlite else not {"runs", "ballbeam_schema"} & tables
                if version == 0 and empty:
                    if self.readonly:
                        raise StoreError(
                            f"{self.label} holds no leaderboard yet; run `python evaluate.py` first"
                        )
                    self._create(conn)
                    self.tables = {"runs", "oracles"}
                    return
                self._check_version(version, tables)
                self.tables = tables
        except sa_exc.SQLAlchemyError as exc:
            raise self._fail(exc, "use") from None
        if version < SCHEMA_VERSION and not self.readonly:
            self._migrate(version)

    def _check_version(self, version: int, tables: set[str]) -> None:
        if version == 0 or "runs" not in tables:
            raise StoreError(
                f"{self.label} is a database but not a BallBeam leaderboard "
                f"(tables {sorted(tables)}, no schema version); pass --db with another path"
            )
        if version > SCHEMA_VERSION:
            raise StoreError(
                f"{self.label} has schema version {version}, written by a newer ballbeam-env; this one "
                f"reads version {SCHEMA_VERSION}. Upgrade ballbeam-env, or pass --db with another path"
            )

    def _create(self, conn: Connection) -> None:
        BASE_METADATA.create_all(conn)
        self._steps(conn, 1)
        self._set_version(conn, SCHEMA_VERSION)

    def _steps(self, conn: Connection, version: int) -> None:
        self._steps_exist(version)
        for v in range(version, SCHEMA_VERSION):
            for step in MIGRATIONS[v]:
                if callable(step):
                    step(conn)
                else:
                    conn.exec_driver_sql(step)

    def _migrate(self, version: int) -> None:
        """Bring a version-``version`` database to :data:`SCHEMA_VERSION` (in one transaction; an
        SQLite file is first copied to ``NAME.sqlite.bak-vN``). Another process that migrated it
        meanwhile is noticed (the version is read again under the lock)."""
        self._steps_exist(version)
        backup = None
        if self.is_sqlite:
            assert self.path is not None
            backup = self.path.with_name(f"{self.path.name}.bak-v{version}")
            shutil.copy2(self.path, backup)
        try:
            with self.engine.begin() as conn:
                self._lock_schema(conn)
                now, _ = self._version(conn)
                if now < SCHEMA_VERSION:
                    self._steps(conn, now)
                    self._set_version(conn, SCHEMA_VERSION)
                self.tables = set(inspect(conn).get_table_names())
        except sa_exc.SQLAlchemyError as exc:
            raise self._fail(exc, "migrate") from None
        self.migrated_from = version
        self.backup = backup

    def _steps_exist(self, version: int) -> None:
        missing = [v for v in range(version, SCHEMA_VERSION) if v not in MIGRATIONS]
        if missing:
            raise StoreError(
                f"{self.label} has schema version {version} and no migration from version "
                f"{missing[0]} exists; pass --db with another path"
            )

    @property
    def version(self) -> int:
        with self.reader.connect() as conn:
            return self._version(conn)[0]

    def check_writable(self, trajectories: bool = True) -> None:
        """Raise :class:`StoreError` unless a run can be stored: the database (for SQLite also the
        file's folder, for its journal) and, if ``trajectories``, the trajectories' folder are
        writable. Called before the first run, so that no computed run is lost to a read-only store."""
        if self.readonly:
            raise StoreError(f"{self.label} was opened read-only")
        try:
            with self.engine.connect() as conn:
                trans = conn.begin()  # SQLite: BEGIN IMMEDIATE, a write lock
                try:
                    self._probe_write(conn)
                finally:
                    trans.rollback()
        except sa_exc.SQLAlchemyError as exc:
            raise StoreError(
                f"cannot write to {self.label} ({_reason(exc)}); make it writable or pass --db with another path"
            ) from None
        what = "its folder"
        try:
            if self.path is not None:
                _probe_folder(self.path.parent)
            if trajectories:
                what = "the trajectories' folder"
                self.runs_dir.mkdir(parents=True, exist_ok=True)
                _probe_folder(self.runs_dir)
                self.remove_stale_tmp()
        except OSError as exc:
            raise StoreError(
                f"cannot store runs in {self.label}: {what} is not writable ({exc.strerror or exc}); "
                "pass --db with another path" + ("" if self.is_sqlite else " or --trajectory-dir DIR")
            ) from None

    def _probe_write(self, conn: Connection) -> None:
        if self.is_sqlite:
            conn.exec_driver_sql(f"PRAGMA user_version = {self._version(conn)[0]}")  # a write, rolled back
            return
        query = text(
            "SELECT has_table_privilege('runs', 'INSERT') AND has_table_privilege('oracles', 'INSERT') "
            "AND has_table_privilege('oracles', 'UPDATE') AND NOT pg_is_in_recovery()"
        )
        if not conn.execute(query).scalar_one():
            raise StoreError(
                f"cannot write to {self.label}: its user may not insert into the tables runs and oracles "
                "(or the server is a read-only standby); GRANT INSERT, UPDATE or pass --db with another database"
            )

    # ------------------------------------------------------------------ writing
    def add_run(self, record: Mapping[str, Any], trajectory: Mapping[str, np.ndarray] | None = None) -> int:
        """Store one run: its trajectory (if any) then its row, in one transaction. Returns the row id.

        SIGINT and SIGTERM are held back while it writes and delivered when it is done, so a signal
        never leaves half a trajectory file or a stored file without its row (waiting for a lock,
        the store still lets them through).

        ``record`` maps column names (all but ``id`` and ``trajectory``) to values; the JSON
        columns may be given as Python objects; ``host`` defaults to this machine's name.
        """
        with _SignalHold() as hold:  # a Ctrl-C or SIGTERM now is delivered once the run is stored
            return self._add_run(record, trajectory, hold)

    def _add_run(
        self, record: Mapping[str, Any], trajectory: Mapping[str, np.ndarray] | None, hold: _SignalHold
    ) -> int:
        row = dict(record)
        row.pop("id", None)
        row.setdefault("host", socket.gethostname())
        if trajectory:
            row["trajectory"] = self._save_trajectory(str(row["uid"]), trajectory)
        else:
            row.setdefault("trajectory", None)
        for key in JSON_COLUMNS:
            if not isinstance(row.get(key, ""), str):
                row[key] = json.dumps(row[key], sort_keys=True, default=str)
        names = [n for n, _, _ in COLUMNS if n != "id"]
        unknown = sorted(set(row) - set(names))
        if unknown:
            raise ValueError(f"unknown run field(s) {unknown}")
        values = {n: row.get(n) for n in names}
        attempts = []

        def write(conn: Connection) -> int:
            attempts.append(1)
            try:
                with conn.begin_nested():  # a savepoint: the look-up below still works after it
                    return int(conn.execute(insert(RUNS).values(**values)).inserted_primary_key[0])
            except sa_exc.IntegrityError:
                if len(attempts) == 1:
                    raise
                # an earlier attempt committed but its answer was lost: the row is there already
                found = conn.execute(text("SELECT id FROM runs WHERE uid = :uid"), {"uid": values["uid"]})
                return int(found.scalar_one())

        return self._write(write, f"the run (its trajectory is kept in {row.get('trajectory')})", hold)

    def _save_trajectory(self, uid: str, trajectory: Mapping[str, np.ndarray]) -> str:
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        target = self.runs_dir / f"{uid}.npz"
        fd, tmp = tempfile.mkstemp(dir=self.runs_dir, suffix=".npz.tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez_compressed(fh, **trajectory)
            os.replace(tmp, target)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return os.path.relpath(target, self.trajectory_base)

    def remove_stale_tmp(self, age: float = STALE_TMP_AGE) -> list[Path]:
        """Remove ``*.npz.tmp`` files older than ``age`` seconds from the trajectories' folder:
        left by a process killed while writing one (SIGKILL, out of memory), which could not
        clean up. A writer holds its file for the time of one ``savez``, far less than ``age``."""
        removed = []
        now = time.time()
        for tmp in self.runs_dir.glob("*.npz.tmp") if self.runs_dir.is_dir() else ():
            try:
                if now - tmp.stat().st_mtime > age:
                    tmp.unlink()
                    removed.append(tmp)
            except OSError:  # gone meanwhile, or not ours to remove
                pass
        return removed

    def _write(self, fn: Callable[[Connection], Any], what: str, hold: _SignalHold | None = None) -> Any:
        """Run ``fn`` in its own transaction; while another process holds the lock (SQLite) or the
        server cannot be reached (PostgreSQL), wait and retry (saying so on stderr) for up to
        :data:`LOCK_GIVE_UP` seconds."""
        give_up = time.monotonic() + LOCK_GIVE_UP
        told = False
        while True:
            try:
                with self.engine.begin() as conn:  # committed, or rolled back on any error
                    return fn(conn)
            except sa_exc.OperationalError as exc:
                passing = _locked(exc) or not self.is_sqlite
                if not passing or time.monotonic() > give_up:
                    raise StoreError(f"cannot write {what} to {self.label}: {_reason(exc)}") from None
                if not told:
                    why = (
                        "is locked by another process"
                        if self.is_sqlite
                        else f"cannot be reached ({_reason(exc)})"
                    )
                    print(
                        f"store: {self.label} {why}; waiting to store {what.split(' (')[0]} "
                        f"(up to {LOCK_GIVE_UP:g} s)",
                        file=sys.stderr,
                    )
                    told = True
                with hold.released() if hold else contextlib.nullcontext():  # Ctrl-C stops a lock wait
                    time.sleep(min(1.0, LOCK_TIMEOUT))
            except sa_exc.SQLAlchemyError as exc:
                raise StoreError(f"cannot write {what} to {self.label}: {_reason(exc)}") from None

    def put_oracles(self, rows: list[dict[str, Any]]) -> None:
        """Insert or replace rows of the ``oracles`` table (keyed by :data:`ORACLE_KEY`), in one transaction."""
        if not rows:
            return
        if self.is_sqlite:
            from sqlalchemy.dialects.sqlite import insert as upsert
        else:
            from sqlalchemy.dialects.postgresql import insert as upsert
        stmt = upsert(ORACLES)
        names = [n for n, _, _ in ORACLE_COLUMNS]
        stmt = stmt.on_conflict_do_update(
            index_elements=list(ORACLE_KEY), set_={n: stmt.excluded[n] for n in names if n not in ORACLE_KEY}
        )
        clean = [{n: r.get(n) for n in names} for r in rows]
        self._write(lambda conn: conn.execute(stmt, clean), "the oracles")
        self.tables.add("oracles")

    # ------------------------------------------------------------------ reading
    def _read(self, sql: str, params: Mapping[str, Any] | None = None, expanding: str = "") -> list[dict]:
        query = text(sql)
        if expanding:
            query = query.bindparams(bindparam(expanding, expanding=True))
        try:
            with self.reader.connect() as conn:
                return [dict(r) for r in conn.execute(query, dict(params or {})).mappings()]
        except sa_exc.SQLAlchemyError as exc:
            raise self._fail(exc, "read") from None

    def runs(self, evaluation: str | None = None, ids: Iterable[int] | None = None) -> list[dict[str, Any]]:
        """Rows as dicts (JSON columns parsed), oldest first; optionally one evaluation's or some ids."""
        if evaluation is not None:
            rows = self._read("SELECT * FROM runs WHERE evaluation = :e ORDER BY id", {"e": evaluation})
        elif ids is not None:
            rows = self._read("SELECT * FROM runs WHERE id IN :ids ORDER BY id", {"ids": list(ids)}, "ids")
        else:
            rows = self._read("SELECT * FROM runs ORDER BY id")
        for d in rows:
            for key in JSON_COLUMNS:
                d[key] = json.loads(d[key]) if d.get(key) else {}
        return rows

    def oracle_rows(self, key_hashes: Iterable[str] | None = None) -> list[dict[str, Any]]:
        """Rows of the ``oracles`` table (all, or those of ``key_hashes``), oldest first."""
        if "oracles" not in self.tables:
            return []
        order = " ORDER BY created, " + ", ".join(ORACLE_KEY)
        if key_hashes is None:
            return self._read("SELECT * FROM oracles" + order)
        keys = list(key_hashes)
        if not keys:
            return []
        return self._read("SELECT * FROM oracles WHERE key_hash IN :keys" + order, {"keys": keys}, "keys")

    def trajectory(self, run: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """The saved trajectory of a run (a row of :meth:`runs`); empty if it has none.

        Raises :class:`StoreError` naming the run and the file if it is missing, truncated or corrupt."""
        rel = run.get("trajectory")
        if not rel:
            return {}
        path = self.trajectory_base / rel
        try:
            with np.load(path) as data:
                return {k: data[k] for k in data.files}
        except (
            OSError,
            ValueError,
            EOFError,
            zipfile.BadZipFile,
            zlib.error,
        ) as exc:  # missing, truncated, corrupt
            where = "" if self.is_sqlite else f"; it was written on {run.get('host')} (see --trajectory-dir)"
            raise StoreError(
                f"cannot read the trajectory of run {run.get('id')} ({path}): {exc}{where}"
            ) from None

    def close(self) -> None:
        self.engine.dispose()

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
