"""A run's JSON files are strict JSON: a stopped validation run's infinite total is ``null``."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from helpers import tiny_ppo, write_config  # noqa: E402
from train_cli import train_argv  # noqa: E402

from ballbeam_train import callbacks  # noqa: E402
from ballbeam_train import cli as train  # noqa: E402
from ballbeam_train.jsonio import dumps, summary_from_json  # noqa: E402


def strict_load(path: Path):
    """``path`` read by a standard JSON parser: ``Infinity`` and ``NaN`` are errors."""

    def refuse(name: str):
        raise ValueError(f"{path}: non-standard JSON constant {name}")

    return json.loads(path.read_text(), parse_constant=refuse)


def stopped_course(agent, env_kwargs, seeds, duration):
    """Every validation run stopped early (the ball off the beam): totals inf, no finite run."""
    return [
        {
            "total": math.inf,
            "tracking": 1.0,
            "energy": 2.0,
            "stop_reason": "ball off the beam",
            "stop_time": 0.5,
        }
        for _ in seeds
    ]


def config(tmp_path: Path) -> Path:
    body = tiny_ppo(timesteps=128, n_steps=32, net=8, eval_freq=64, eval_episodes=2)
    return write_config(tmp_path / "ppo.yaml", body)


def test_failed_validations_are_strict_json_and_resume_keeps_them_worst(tmp_path, monkeypatch):
    monkeypatch.setattr(callbacks, "course_scores", stopped_course)
    cfg, out = config(tmp_path), tmp_path / "run"
    assert train.main(train_argv(cfg, out)) == 0
    meta = strict_load(out / "run.json")
    score = strict_load(out / "best" / "score.json")
    state = strict_load(out / "checkpoint" / "state.json")
    for best in (meta["best"], score, state["best"]):
        assert best["failed"] == 2 and best["mean"] is None and best["finite_mean"] is None
        assert best["totals"] == [None, None]
    with (out / "evaluations.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 and all(json.loads(r["totals"]) == [None, None] for r in rows)

    # resumed: the stored best reads back as the worst score (inf), an equal one does not replace it
    assert train.main(train_argv(cfg, out, "--resume", "--timesteps", "256")) == 0
    meta = strict_load(out / "run.json")
    assert meta["status"] == "finished" and meta["timesteps"] >= 256
    assert meta["best"]["timesteps"] == score["timesteps"]  # the first failed validation stays best
    with (out / "evaluations.csv").open() as fh:
        assert [r["best"] for r in csv.DictReader(fh)] == ["1", "0", "0", "0"]

    # and a later validation with fewer stopped runs replaces it
    monkeypatch.setattr(callbacks, "course_scores", lambda a, e, seeds, duration: [
        {"total": 3.0, "tracking": 1.0, "energy": 2.0} for _ in seeds
    ])  # fmt: skip
    assert train.main(train_argv(cfg, out, "--resume", "--timesteps", "320")) == 0
    best = strict_load(out / "best" / "score.json")
    assert best["failed"] == 0 and best["finite_mean"] == 3.0 and best["totals"] == [3.0, 3.0]


def test_summaries_read_back_and_old_files_with_infinity():
    s = {
        "timesteps": 64,
        "mean": math.inf,
        "std": math.inf,
        "failed": 1,
        "finite_mean": 2.5,
        "totals": [2.5, math.inf],
    }
    text = dumps(s)
    assert "Infinity" not in text and json.loads(text)["totals"] == [2.5, None]
    assert summary_from_json(json.loads(text)) == s
    old = json.loads('{"mean": Infinity, "finite_mean": Infinity, "failed": 1, "totals": [Infinity]}')
    assert summary_from_json(old)["finite_mean"] == math.inf  # files written before: still read
    assert summary_from_json(None) is None
