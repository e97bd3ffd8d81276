"""The store fails early and loses nothing (issue 14 item 7)."""

from __future__ import annotations

import os
import signal
import sqlite3
import threading
import time
from pathlib import Path

import pytest

from ballbeam_eval import cli as evaluate
from ballbeam_eval import evaluation
from ballbeam_eval import store as store_mod
from ballbeam_eval.store import Store, StoreError

AGENTS = Path(__file__).resolve().parent / "eval_agents.py"
LQR = f"{AGENTS}:lqr"


def record(uid: str = "u1") -> dict:
    return {
        "uid": uid, "evaluation": "e", "created": "now", "agent": "a", "agent_kind": "preset", "agent_config": {},
        "agent_hash": "h", "scenario": "s", "scenario_config": {}, "scenario_hash": "h", "seed": 0, "backend": "sim",
        "backend_options": {}, "safety_filter": 1, "status": "completed", "stop_reason": None, "tracking": 1.0,
        "energy": 1.0, "safety": 0.0, "total": 2.0, "duration": 1.0, "sim_time": 1.0, "steps": 100,
        "wall_time": 0.1, "package_version": "0", "git_commit": None, "extra": {},
    }  # fmt: skip


def make_read_only(db: Path, monkeypatch) -> None:
    """A read-only database: by permissions, or (root ignores them) as SQLite then sees it."""
    if os.geteuid() != 0:
        db.chmod(0o444)
        return
    real = sqlite3.connect

    def connect(path, *args, **kwargs):
        if not kwargs.get("uri"):
            path, kwargs["uri"] = f"{Path(path).resolve().as_uri()}?mode=ro", True
        return real(path, *args, **kwargs)

    monkeypatch.setattr(store_mod.sqlite3, "connect", connect)


def test_a_read_only_database_fails_before_any_run(tmp_path, capsys, monkeypatch):
    db = tmp_path / "lb.sqlite"
    Store(db).close()
    make_read_only(db, monkeypatch)
    ran = []
    monkeypatch.setattr(evaluation, "run_episode", lambda task: ran.append(task))
    code = evaluate.main(["--db", str(db), "--no-progress", "--no-plots", "--agents", LQR, "--scenarios", "sine",
                          "--duration", "1", "--jobs", "0"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and ran == [] and "Traceback" not in err
    assert "cannot write to" in err and "readonly" in err and "--db" in err


def test_leaderboard_of_a_read_only_database_prints_and_says_why_no_md(tmp_path, capsys, monkeypatch):
    db = tmp_path / "lb.sqlite"
    with Store(db) as s:
        s.add_run(record())
    make_read_only(db, monkeypatch)
    (tmp_path / "lb.md").mkdir()  # <db>.md cannot be written (as with a read-only folder)
    code = evaluate.main(["leaderboard", "--db", str(db)])
    out, err = capsys.readouterr()
    assert code == 0 and "| a |" in out and "Traceback" not in err
    assert "lb.md not written" in err
    assert not list(tmp_path.glob("*.tmp"))


def locked_store(tmp_path, monkeypatch) -> tuple[Store, sqlite3.Connection]:
    """A store whose database another connection holds locked (short lock timeout, 30 s give-up)."""
    db = tmp_path / "lb.sqlite"
    Store(db).close()
    monkeypatch.setattr(store_mod, "LOCK_TIMEOUT", 0.1)
    monkeypatch.setattr(store_mod, "LOCK_GIVE_UP", 30.0)
    store = Store(db)
    holder = sqlite3.connect(db, isolation_level=None, check_same_thread=False)
    holder.execute("BEGIN EXCLUSIVE")
    return store, holder


def test_a_finished_run_waits_for_a_lock_instead_of_being_dropped(tmp_path, capsys, monkeypatch):
    store, holder = locked_store(tmp_path, monkeypatch)
    threading.Timer(1.0, lambda: (holder.execute("ROLLBACK"), holder.close())).start()
    t0 = time.monotonic()
    row = store.add_run(record())
    assert time.monotonic() - t0 >= 0.9
    assert [r["id"] for r in store.runs()] == [row]
    store.close()
    assert "is locked by another process; waiting" in capsys.readouterr().err


def test_a_lock_held_past_the_give_up_time_is_a_clear_error(tmp_path, monkeypatch):
    db = tmp_path / "lb.sqlite"
    monkeypatch.setattr(store_mod, "LOCK_TIMEOUT", 0.05)
    monkeypatch.setattr(store_mod, "LOCK_GIVE_UP", 0.3)
    store = Store(db)  # opened before the lock: a run that finishes while another process holds it
    holder = sqlite3.connect(db, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")
    try:
        with pytest.raises(StoreError, match="database is locked"):
            store.add_run(record())
    finally:
        holder.execute("ROLLBACK")
        holder.close()
        store.close()


def test_json_into_a_folder_is_refused_at_start_and_leaves_no_tmp(tmp_path, capsys):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code = evaluate.main(["--db", str(tmp_path / "lb.sqlite"), "--no-progress", "--no-plots", "--agents", LQR,
                          "--scenarios", "sine", "--duration", "1", "--jobs", "0", "--json", str(out_dir)])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "is a folder" in err
    assert not list(tmp_path.glob("*.tmp"))


def test_write_json_removes_its_tmp_on_failure(tmp_path):
    target = tmp_path / "runs.json"
    target.mkdir()  # os.replace onto a folder fails
    (target / "x").write_text("")
    with pytest.raises(OSError):
        evaluation._write_json(target, [{"total": 1.0}])
    assert not (tmp_path / "runs.json.tmp").exists()


def test_add_run_removes_its_npz_tmp_on_interrupt(tmp_path, monkeypatch):
    import numpy as np

    store = Store(tmp_path / "lb.sqlite")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt  # SIGTERM is turned into this by the CLI

    monkeypatch.setattr(store_mod.np, "savez_compressed", interrupted)
    with pytest.raises(KeyboardInterrupt):
        store.add_run(record(), {"t": np.zeros(3)})
    assert not list((tmp_path / "lb_runs").glob("*.tmp")) and store.runs() == []
    store.close()


def test_a_signal_while_a_run_is_written_is_delivered_once_it_is_stored(tmp_path, monkeypatch):
    """A real SIGINT in the middle of the trajectory's write (it once surfaced as zipfile's "Can't
    close the ZIP file while there is an open writing handle" instead of the Ctrl-C): the file and
    the row are written whole, then the KeyboardInterrupt arrives."""
    import numpy as np

    store = Store(tmp_path / "lb.sqlite")
    real = np.savez_compressed

    def signalled(fh, **arrays):
        os.kill(os.getpid(), signal.SIGINT)  # arrives while the zip file is open
        time.sleep(0.05)
        real(fh, **arrays)

    monkeypatch.setattr(store_mod.np, "savez_compressed", signalled)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            store.add_run(record(), {"t": np.arange(3.0)})
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
    finally:
        signal.signal(signal.SIGINT, old)
    (row,) = store.runs()
    assert row["uid"] == "u1" and not list(store.runs_dir.glob("*.tmp"))
    with np.load(store.runs_dir / "u1.npz") as npz:
        assert npz["t"].tolist() == [0.0, 1.0, 2.0]
    store.close()


def test_a_ctrl_c_while_a_run_waits_for_a_lock_stops_the_wait(tmp_path, monkeypatch):
    store, holder = locked_store(tmp_path, monkeypatch)
    threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT)).start()
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    t0 = time.monotonic()
    try:
        with pytest.raises(KeyboardInterrupt):
            store.add_run(record())
        assert time.monotonic() - t0 < 10.0  # not held until the 30 s give-up
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
    finally:
        signal.signal(signal.SIGINT, old)
        holder.execute("ROLLBACK")
        holder.close()
    assert store.runs() == []
    store.close()


def test_stale_npz_tmp_from_a_killed_writer_is_removed_before_the_runs(tmp_path):
    store = Store(tmp_path / "lb.sqlite")
    store.runs_dir.mkdir()
    old, fresh = store.runs_dir / "a.npz.tmp", store.runs_dir / "b.npz.tmp"
    old.write_bytes(b"x")
    fresh.write_bytes(b"x")
    os.utime(old, (time.time() - 2 * store_mod.STALE_TMP_AGE,) * 2)
    store.check_writable(trajectories=True)
    assert not old.exists() and fresh.exists()  # a fresh one may be another writer's
    store.close()
