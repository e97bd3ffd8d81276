"""One leaderboard shared by many evaluations, on SQLite and on a real PostgreSQL server (issue 11).

The PostgreSQL tests start a throwaway server of their own (see tests/pg_server.py) and skip, saying
what to install, where there are no server binaries.
"""

from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from sqlalchemy import create_engine, insert, inspect
from sqlalchemy.exc import OperationalError
from sqlalchemy.pool import NullPool
from test_eval_store import record  # one test record for both store test files

from ballbeam_eval import cli as evaluate
from ballbeam_eval import store as store_mod
from ballbeam_eval.store import Location, Store, StoreError

HERE = Path(__file__).resolve().parent
LQR = f"{HERE / 'eval_agents.py'}:lqr"
SEEDS = 3  # runs per evaluate process (1 s each)


@pytest.fixture(scope="session")
def pg_server():
    pytest.importorskip("psycopg", reason="the PostgreSQL driver: pip install 'psycopg[binary]'")
    sys.path.insert(0, str(HERE))
    from pg_server import running_server

    try:
        with running_server() as server:
            yield server
    except LookupError as exc:
        pytest.skip(str(exc))


@pytest.fixture(params=["sqlite", "postgresql"])
def db(request, tmp_path):
    """A fresh, empty leaderboard location on each back end."""
    if request.param == "sqlite":
        return str(tmp_path / "lb.sqlite")
    return request.getfixturevalue("pg_server").database()


def _evaluate(db: str, cwd: Path, first_seed: int) -> subprocess.Popen:
    argv = ["--db", db, "--no-progress", "--no-plots", "--no-oracle", "--agents", LQR, "--scenarios", "sine",
            "--duration", "1", "--jobs", "0", "--seeds", f"{first_seed}-{first_seed + SEEDS - 1}"]  # fmt: skip
    code = "import sys; from ballbeam_eval import cli; sys.exit(cli.main(sys.argv[1:]))"
    return subprocess.Popen([sys.executable, "-c", code, *argv], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def test_two_concurrent_evaluations_keep_every_row(db, tmp_path, capsys, monkeypatch):
    """Two evaluate.py processes, started together on one new leaderboard (both create the schema),
    store every run once: 2 x SEEDS rows, distinct run ids, two evaluations."""
    procs = [_evaluate(db, tmp_path, 10 * k) for k in range(2)]
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    with Store(db, create=False, readonly=True) as s:
        rows = s.runs()
        assert s.version == store_mod.SCHEMA_VERSION
    assert len(rows) == 2 * SEEDS
    assert len({r["uid"] for r in rows}) == len(rows) == len({r["id"] for r in rows})
    assert sorted(r["seed"] for r in rows) == [0, 1, 2, 10, 11, 12]
    assert len({r["evaluation"] for r in rows}) == 2 and all(r["status"] == "completed" for r in rows)
    where = Location.parse(db)
    with Store(db, readonly=True, trajectories=tmp_path / where.runs_dir() if where.url else None) as s:
        assert all(s.trajectory(r)["t"].size > 1 for r in rows)  # for a URL: results/NAME_runs/ of the cwd
    monkeypatch.chdir(tmp_path)
    assert evaluate.main(["leaderboard", "--db", db]) == 0  # read back by the leaderboard command
    out = capsys.readouterr().out
    assert "lqr" in out and "sine" in out and (tmp_path / where.home / f"{where.name}.md").exists()


def _old_schema(db: str) -> None:
    """A version-1 leaderboard (before runs.host and the store's oracles table) with one run."""
    where = Location.parse(db)
    engine = create_engine(where.url or f"sqlite:///{where.path}", poolclass=NullPool)
    runs = store_mod.BASE_METADATA.tables["runs"]
    row = {
        n: 1 if t.startswith(("INTEGER", "REAL")) else "x" for n, t, _ in store_mod.BASE_COLUMNS if n != "id"
    }
    row.update(uid="old-run", agent_config="{}", scenario_config="{}", backend_options="{}", extra="{}")
    with engine.begin() as conn:
        store_mod.BASE_METADATA.create_all(conn)
        conn.execute(insert(runs).values(**row))
        if where.url is None:
            conn.exec_driver_sql("PRAGMA user_version = 1")
        else:
            store_mod.SCHEMA_TABLE.create(conn)
            conn.execute(insert(store_mod.SCHEMA_TABLE).values(version=1))
    engine.dispose()


def _columns(db: str) -> dict[str, list[str]]:
    where = Location.parse(db)
    engine = create_engine(where.url or f"sqlite:///{where.path}", poolclass=NullPool)
    try:
        insp = inspect(engine)
        return {t: sorted(c["name"] for c in insp.get_columns(t)) for t in ("runs", "oracles")}
    finally:
        engine.dispose()


def test_the_same_migration_on_both_back_ends(db, tmp_path, pg_server_or_none):
    """Version 1 -> 2 keeps the old run, adds runs.host and the oracles table: the migrated schema
    is the one a new store gets; read-only, the old schema is read as it is."""
    _old_schema(db)
    with Store(db, create=False, readonly=True) as s:  # the leaderboard command: no migration
        assert s.version == 1 and [r["uid"] for r in s.runs()] == ["old-run"] and s.oracle_rows() == []
    with Store(db, create=False) as s:
        assert s.migrated_from == 1 and s.version == store_mod.SCHEMA_VERSION
        (old,) = s.runs()
        assert old["uid"] == "old-run" and old["host"] is None
        s.add_run({**{k: v for k, v in old.items() if k not in ("id", "host")}, "uid": "new-run"})
        assert [r["host"] for r in s.runs()][1]  # this machine's name
    fresh = str(tmp_path / "fresh.sqlite") if db.endswith(".sqlite") else pg_server_or_none.database()
    Store(fresh).close()
    assert _columns(db) == _columns(fresh)
    if db.endswith(".sqlite"):
        assert Path(db + ".bak-v1").exists()


@pytest.fixture
def pg_server_or_none(request, db):
    return None if db.endswith(".sqlite") else request.getfixturevalue("pg_server")


# main's version-1 SQLite file, as its store and oracle modules wrote it (the literal DDL)
MAIN_ORACLES = """CREATE TABLE IF NOT EXISTS oracles (
    key_hash TEXT NOT NULL, key TEXT NOT NULL, scenario TEXT NOT NULL, scenario_hash TEXT NOT NULL,
    seed INTEGER NOT NULL, duration REAL NOT NULL, version INTEGER NOT NULL, status TEXT NOT NULL,
    total REAL, tracking REAL, energy REAL, replay_total REAL, replay_status TEXT, reference_total REAL,
    iterations INTEGER, solve_time REAL, message TEXT, created TEXT NOT NULL,
    PRIMARY KEY (key_hash, scenario_hash, seed, duration))"""


def test_a_version_1_file_from_main_with_its_oracle_cache_opens_and_migrates(tmp_path):
    db = tmp_path / "lb.sqlite"
    with sqlite3.connect(db) as conn:
        conn.execute(
            "CREATE TABLE runs (" + ", ".join(f"{n} {t}" for n, t, _ in store_mod.BASE_COLUMNS) + ")"
        )
        conn.execute(MAIN_ORACLES)
        conn.execute(
            "INSERT INTO oracles VALUES ('k', '{}', 'sine', 'h', 0, 1.0, 1, 'solved', 2.0, 1.5, 0.5, 2.1, "
            "'completed', 2.0, 30, 0.1, 'ok', '2026-01-01T00:00:00+00:00')"
        )
        conn.execute("PRAGMA user_version = 1")
    with Store(db) as s:
        assert s.version == 2 and s.migrated_from == 1
        (row,) = s.oracle_rows(["k"])
        assert row["reference_total"] == 2.0
        s.put_oracles([{**row, "reference_total": 1.8}])  # replaced, not duplicated
        assert [r["reference_total"] for r in s.oracle_rows()] == [1.8]


@pytest.mark.parametrize(
    "spec, message",
    [
        ("mysql://h/x", "unsupported database 'mysql'"),
        ("postgresql://u:secret@h", "name the database"),
        ("sqlite://", "give the SQLite file"),
    ],
)
def test_bad_database_urls_are_clear_usage_errors(spec, message, capsys, tmp_path):
    code = evaluate.main(
        ["--db", spec, "--no-progress", "--no-plots", "--agents", LQR, "--scenarios", "sine"]
    )
    err = capsys.readouterr().err
    assert code == 2 and message in err and "secret" not in err and "Traceback" not in err


def test_an_unreachable_server_is_a_clear_error_and_hides_the_password(capsys, monkeypatch):
    monkeypatch.setattr(store_mod, "LOCK_TIMEOUT", 1.0)
    with pytest.raises(StoreError, match="is the server running") as info:
        Store("postgresql://u:secret@127.0.0.1:9/x")  # port 9: nothing listens
    assert "secret" not in str(info.value) and "***" in str(info.value)


def test_sqlite_urls_are_the_same_file(tmp_path):
    path = tmp_path / "lb.sqlite"
    Store(f"sqlite:///{path}").close()
    assert path.exists() and Store(path, create=False).version == store_mod.SCHEMA_VERSION


def test_a_read_only_database_user_reads_the_leaderboard_and_cannot_evaluate(
    pg_server, tmp_path, capsys, monkeypatch
):
    import psycopg

    url = pg_server.database()
    with Store(url) as s:
        s.add_run(record("r1"))
    role = "viewer_" + url.rsplit("/", 1)[1]  # roles belong to the server: one per test database
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute(f"CREATE ROLE {role} LOGIN PASSWORD 'look'")
        conn.execute(f"GRANT SELECT ON ALL TABLES IN SCHEMA public TO {role}")
    viewer = url.replace(f"{pg_server.user}:{pg_server.password}@", f"{role}:look@")
    monkeypatch.chdir(tmp_path)
    assert evaluate.main(["leaderboard", "--db", viewer]) == 0
    assert "| a |" in capsys.readouterr().out
    code = evaluate.main(["--db", viewer, "--no-progress", "--no-plots", "--no-oracle", "--agents", LQR,
                          "--scenarios", "sine", "--duration", "1", "--jobs", "0"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "may not insert" in err and "look" not in err


def test_a_retried_insert_whose_first_attempt_committed_is_stored_once(tmp_path, monkeypatch):
    """The connection drops after the commit (the answer is lost): the retry finds the row."""
    store = Store(tmp_path / "lb.sqlite")
    real_begin, calls = store.engine.begin, []

    class LostAnswer:
        def __init__(self):
            self.ctx = real_begin()

        def __enter__(self):
            return self.ctx.__enter__()

        def __exit__(self, *exc):
            self.ctx.__exit__(*exc)  # commits
            calls.append(1)
            if len(calls) == 1:
                raise OperationalError("COMMIT", {}, sqlite3.OperationalError("database is locked"))

    monkeypatch.setattr(store_mod, "LOCK_TIMEOUT", 0.01)
    monkeypatch.setattr(store.engine, "begin", LostAnswer)
    row = store.add_run(record("u1"))
    monkeypatch.undo()
    assert len(calls) == 2 and [r["id"] for r in store.runs()] == [row]
    store.close()


def test_the_oracle_cache_works_on_both_back_ends(db, tmp_path, capsys, monkeypatch):
    """Solved once, stored in the store's oracles table, found again by the next evaluation."""
    from ballbeam_eval import oracle

    if not oracle.available():
        pytest.skip("the oracle needs CasADi: pip install 'ballbeam-env[oracle]'")
    monkeypatch.chdir(tmp_path)
    argv = ["--db", db, "--no-progress", "--no-plots", "--agents", LQR, "--scenarios", "sine", "--duration", "1",
            "--jobs", "0"]  # fmt: skip
    assert evaluate.main(argv) == 0 and evaluate.main(argv) == 0
    out = capsys.readouterr().out
    assert out.count("| oracle (limit) |") == 2
    with Store(db, readonly=True) as s:
        (row,) = s.oracle_rows()
        assert row["status"] == "solved" and len(s.runs()) == 2


def test_reading_waits_for_no_writer_on_sqlite(tmp_path, monkeypatch):
    """While another process holds the write lock, reads (the leaderboard, an evaluation's read-back) go on."""
    monkeypatch.setattr(store_mod, "LOCK_TIMEOUT", 0.2)
    db = tmp_path / "lb.sqlite"
    with Store(db) as s:
        s.add_run(record("a"))
        holder = sqlite3.connect(db, isolation_level=None)
        holder.execute("BEGIN IMMEDIATE")
        try:
            assert [r["uid"] for r in s.runs()] == ["a"] and s.version == store_mod.SCHEMA_VERSION
        finally:
            holder.execute("ROLLBACK")
            holder.close()
