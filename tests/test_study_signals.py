"""train.py optimize --n-workers under real signals: the workers never outlive the parent."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytest.importorskip("stable_baselines3")
optuna = pytest.importorskip("optuna")

from helpers import alive, tiny_ppo, wait_for, write_config  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads process states in /proc")


def tiny_study(tmp_path: Path) -> Path:
    """A search space on a tiny PPO config (trials of 128 timesteps, one validation each)."""
    write_config(tmp_path / "base.yaml", tiny_ppo(timesteps=128, n_steps=64, net=8, eval_freq=128))
    space = {
        "base": "base.yaml",
        "pruner": {"type": "none"},
        "params": {"learning_rate": {"type": "float", "low": 1.0e-5, "high": 1.0e-2, "log": True}},
    }
    path = tmp_path / "space.yaml"
    path.write_text(yaml.safe_dump(space))
    return path


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_workers_die_with_the_parent_and_finished_trials_stay(tmp_path, sig):
    """Two workers, each past a finished trial: SIGTERM to the parent forwards to the workers,
    joins them and exits 130; SIGKILL of the parent (nothing forwarded) ends them too (their
    lifeline). Either way the finished trials stay in the study."""
    out = tmp_path / "study"
    argv = ["optimize", "--algo", "ppo", "--search", str(tiny_study(tmp_path)), "--out", str(out)]
    argv += ["--n-trials", "200", "--n-workers", "2", "--vec", "dummy", "--study-name", "s"]
    log, errlog = tmp_path / "out.log", tmp_path / "err.log"
    with log.open("w") as sink, errlog.open("w") as errsink:  # files: a full pipe would block the workers
        proc = subprocess.Popen(
            [sys.executable, str(REPO / "train.py"), *argv],
            cwd=tmp_path,
            stdout=sink,
            stderr=errsink,
            start_new_session=True,
        )
    storage = f"sqlite:///{out / 'study.db'}"
    done_states = (optuna.trial.TrialState.COMPLETE,)
    workers: set[int] = set()

    def both_workers_finished_a_trial() -> bool:
        # Read-only SQL, not optuna.load_study: opening the storage creates its tables, and doing
        # that while train.py creates them races it ("table ... already exists").
        db = out / "study.db"
        if not db.is_file():
            return False
        try:
            with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1.0)) as con:
                rows = con.execute(
                    "SELECT a.value_json FROM trial_user_attributes a JOIN trials t USING (trial_id)"
                    " WHERE t.state = 'COMPLETE' AND a.key = 'worker'"
                ).fetchall()
        except sqlite3.Error:  # not created yet, or busy
            return False
        workers.update(int(json.loads(v).rpartition(":")[2]) for (v,) in rows)
        return len(workers) == 2

    try:
        assert wait_for(both_workers_finished_a_trial, 90), "the two workers finished no trial in time"
        assert all(alive(pid) for pid in workers)
        os.kill(proc.pid, sig)
        proc.wait(timeout=30)
        assert wait_for(lambda: not any(alive(pid) for pid in workers), 10), "a worker outlived the parent"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
    err = errlog.read_text()
    trials = optuna.load_study(study_name="s", storage=storage).trials
    complete = [t for t in trials if t.state in done_states]
    assert len({int(t.user_attrs["worker"].rpartition(":")[2]) for t in complete}) == 2
    assert all((Path(t.user_attrs["run"]) / "model.json").is_file() for t in complete)
    if sig == signal.SIGTERM:
        assert proc.returncode == 130, err
        assert "Traceback" not in err, err
        assert "interrupted" in err and f"its {len(complete)} finished trial(s) stay in the study" in err
        # the trials in progress were ended by the workers themselves: failed, none left running
        assert not [t for t in trials if t.state == optuna.trial.TrialState.RUNNING]
        assert (out / "best.yaml").is_file()
    else:
        assert proc.returncode == -signal.SIGKILL
