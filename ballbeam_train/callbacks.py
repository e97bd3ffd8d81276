"""Training callbacks: course evaluation with best-model keeping, checkpoints, divergence, progress."""

from __future__ import annotations

import csv
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from agents.features import Normalizer
from ballbeam_train import jsonio
from ballbeam_train.config import EvalSettings
from ballbeam_train.evaluation import course_scores, summarize

__all__ = [
    "TrainingDiverged",
    "CourseEvalCallback",
    "CheckpointCallback",
    "DivergenceGuard",
    "ProgressCallback",
    "params_finite",
    "is_better",
    "note_refused",
    "NON_FINITE",
]

NON_FINITE = "non-finite policy parameters"  # why a better validation's policy was not kept


class TrainingDiverged(RuntimeError):
    """The policy's parameters, a loss or an action became NaN or infinite."""


def params_finite(model: Any) -> bool:
    """All parameters of the model's policy are finite."""
    import torch

    with torch.no_grad():
        return all(bool(torch.isfinite(p).all()) for p in model.policy.parameters())


def _score_key(summary: dict[str, float]) -> tuple[float, float]:
    """Lower is better: first fewer runs that stopped early, then the mean total of the others."""
    return (summary["failed"], summary["finite_mean"])


def is_better(summary: dict[str, Any], best: dict[str, Any] | None) -> bool:
    """Whether the validation ``summary`` beats ``best`` (the best so far, None before the first)."""
    return best is None or _score_key(summary) < _score_key(best)


def note_refused(meta: dict[str, Any], summary: dict[str, Any], reason: str) -> None:
    """Record a validation that beat the best so far but whose policy was not kept in ``best/``:
    appended to the run record's ``best_refused`` (its iteration where it has one, timesteps,
    scores and ``reason``), and said on stderr."""
    keys = ("iteration", "timesteps", "mean", "failed", "finite_mean")
    record = {k: summary[k] for k in keys if k in summary}
    meta.setdefault("best_refused", []).append({**record, "reason": reason})
    print(
        f"validation at {summary['timesteps']} timesteps: better than the best so far "
        f"({summary['finite_mean']:.4g}, {summary['failed']} runs stopped) but not kept in best/: {reason}",
        file=sys.stderr,
        flush=True,
    )


class CourseEvalCallback(BaseCallback):
    """Every ``settings.freq`` timesteps, score the deterministic policy on the validation runs.

    The runs are the course's (``random`` reference, 90 s, ``[0, 0, -55 deg, 0]``) on seeds
    ``settings.seed + i``. The best model so far (fewest runs stopped, then lowest mean total) is
    saved by ``save_best(folder, best)``; a better one whose parameters are not finite is not
    saved but passed to ``refuse_best(summary, reason)``. Each evaluation is a row of
    ``evaluations.csv`` (``best`` 1 when it was saved) and goes to TensorBoard as
    ``eval/course_total`` etc.
    """

    def __init__(
        self,
        make_agent: Callable[[Any, Normalizer | None], Any],
        get_normalizer: Callable[[], Normalizer | None],
        env_kwargs: dict[str, Any],
        settings: EvalSettings,
        out: Path,
        save_best: Callable[[Path, dict[str, Any]], None],
        refuse_best: Callable[[dict[str, Any], str], None],
        best: dict[str, Any] | None = None,
        last_eval: int = 0,
        on_evaluation: Callable[[dict[str, Any]], str | None] | None = None,
    ):
        super().__init__()
        # called with each evaluation's summary; a returned reason (e.g. "pruned") stops training
        self.on_evaluation = on_evaluation
        self.stopped: str | None = None
        self.make_agent = make_agent
        self.get_normalizer = get_normalizer
        self.env_kwargs = env_kwargs
        self.settings = settings
        self.out = Path(out)
        self.save_best = save_best
        self.refuse_best = refuse_best
        self.best = best  # {"timesteps", "mean", "std", "failed", "finite_mean", "totals"}
        self.last_eval = last_eval
        self.last_summary: dict[str, Any] | None = None
        self.csv_path = self.out / "evaluations.csv"

    @property
    def seeds(self) -> list[int]:
        return [self.settings.seed + i for i in range(self.settings.episodes)]

    def _on_step(self) -> bool:
        if self.num_timesteps - self.last_eval >= self.settings.freq:
            self.evaluate()
        return self.stopped is None

    def _on_training_end(self) -> None:
        if self.num_timesteps > self.last_eval and params_finite(self.model):
            self.evaluate()

    def evaluate(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        self.last_eval = self.num_timesteps
        agent = self.make_agent(self.model, self.get_normalizer())
        results = course_scores(agent, self.env_kwargs, self.seeds, duration=self.settings.duration)
        summary: dict[str, Any] = summarize(results)
        summary["timesteps"] = int(self.num_timesteps)
        summary["totals"] = [r["total"] for r in results]
        summary["tracking"] = float(np.mean([r["tracking"] for r in results]))
        summary["energy"] = float(np.mean([r["energy"] for r in results]))
        summary["stops"] = [r.get("stop_reason") for r in results if "stop_reason" in r]
        summary["stop_times"] = [r["stop_time"] for r in results if "stop_time" in r]  # s
        summary["duration"] = self.settings.duration
        summary["seconds"] = time.perf_counter() - t0
        self.last_summary = summary
        self.logger.record("eval/course_total", summary["mean"] if math.isfinite(summary["mean"]) else np.nan)
        self.logger.record("eval/course_total_finite_runs", summary["finite_mean"])
        self.logger.record("eval/runs_stopped", summary["failed"])
        self.logger.record("eval/tracking", summary["tracking"])
        self.logger.record("eval/energy", summary["energy"])
        kept = is_better(summary, self.best)
        if kept and not params_finite(self.model):
            kept = False
            self.refuse_best(summary, NON_FINITE)
        if kept:
            self.best = {
                k: summary[k] for k in ("timesteps", "mean", "std", "failed", "finite_mean", "totals")
            }
            self.save_best(self.out / "best", self.best)
        self._write_row(summary, kept)
        if self.on_evaluation is not None and self.stopped is None:
            self.stopped = self.on_evaluation(summary)
        return summary

    def _write_row(self, s: dict[str, Any], kept: bool) -> None:
        first = not self.csv_path.exists()
        with self.csv_path.open("a", newline="") as f:
            w = csv.writer(f)
            if first:
                w.writerow(
                    [
                        "timesteps",
                        "mean_total",
                        "std_total",
                        "runs_stopped",
                        "mean_total_finite",
                        "tracking",
                        "energy",
                        "best",
                        "totals",
                    ]
                )
            w.writerow(
                [
                    s["timesteps"],
                    s["mean"],
                    s["std"],
                    s["failed"],
                    s["finite_mean"],
                    s["tracking"],
                    s["energy"],
                    int(kept),
                    jsonio.dumps(s["totals"]),
                ]
            )


class CheckpointCallback(BaseCallback):
    """Every ``freq`` timesteps, ``save()`` a checkpoint, if the parameters are still finite."""

    def __init__(self, freq: int, save: Callable[[], None], last: int = 0):
        super().__init__()
        self.freq = freq
        self.save = save
        self.last = last

    def _on_step(self) -> bool:
        if self.num_timesteps - self.last >= self.freq:
            self.last = self.num_timesteps
            if params_finite(self.model):
                self.save()
        return True


class DivergenceGuard(BaseCallback):
    """Raise :class:`TrainingDiverged` on NaN/inf parameters, losses or actions.

    Parameters are checked at the start of each rollout, which follows every update (PPO's after
    each collection; SAC's and TD3's after every ``train_freq`` steps, whose collections are as
    short), and every ``check_every`` steps besides; the training envs flag a non-finite action in
    ``info["nonfinite_action"]`` (and apply 0 V instead).
    """

    def __init__(self, check_every: int = 256):
        super().__init__()
        self.check_every = check_every
        self._calls = 0

    def _check(self, where: str) -> None:
        for key, value in self.logger.name_to_value.items():
            if key.startswith("train/") and isinstance(value, float) and not math.isfinite(value):
                raise TrainingDiverged(f"{key} = {value} {where}")
        if not params_finite(self.model):
            raise TrainingDiverged(f"non-finite policy parameters {where}")

    def _on_rollout_start(self) -> None:
        self._check(f"after the update at timestep {self.num_timesteps}")

    def _on_training_end(self) -> None:
        self._check(f"after the last update (timestep {self.num_timesteps})")

    def _on_step(self) -> bool:
        self._calls += 1
        for info in self.locals.get("infos", ()):
            if info.get("nonfinite_action"):
                raise TrainingDiverged(
                    f"the policy returned a non-finite action at timestep {self.num_timesteps}"
                )
        if self._calls % self.check_every == 0:
            self._check(f"at timestep {self.num_timesteps}")
        return True


class ProgressCallback(BaseCallback):
    """A tqdm bar over the timesteps of this run, showing the last course evaluation."""

    def __init__(self, total: int, initial: int = 0, evaluator: CourseEvalCallback | None = None):
        super().__init__()
        self.total = total
        self.initial = initial
        self.evaluator = evaluator
        self.bar = None
        self._shown = None

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(
            total=self.total,
            initial=self.initial,
            unit="step",
            desc="train",
            dynamic_ncols=True,
            smoothing=0.05,
        )

    def _on_step(self) -> bool:
        self.bar.update(self.num_timesteps - self.bar.n)
        ev = self.evaluator
        if ev is not None and ev.last_summary is not None and ev.last_summary is not self._shown:
            s = ev.last_summary
            best = ev.best or {}
            self.bar.set_postfix_str(
                f"eval {s['finite_mean']:.3g} ({s['failed']} stopped) best {best.get('finite_mean', math.inf):.3g}"
            )
            self._shown = s
        return True

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.update(self.num_timesteps - self.bar.n)
            self.bar.close()
