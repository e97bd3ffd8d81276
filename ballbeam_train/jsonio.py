"""Strict JSON for a run's files: a non-finite number is written as ``null``, never ``Infinity``.

``run.json``, ``best/score.json``, ``checkpoint/state.json`` and the ``totals`` column of
``evaluations.csv`` hold validation summaries whose totals are infinite for a run that stopped
early. Python's ``json`` would write them as ``Infinity``, which standard JSON readers reject;
:func:`dumps` writes ``null`` instead, and :func:`summary_from_json` reads a summary back with
``null`` as ``inf`` (a stopped run's total: the worst). Files written before hold ``Infinity``,
which ``json.loads`` still reads.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["dumps", "finite_or_null", "summary_from_json", "SUMMARY_NUMBERS"]

# the numbers of a validation summary; lower is better, so a missing one reads as the worst
SUMMARY_NUMBERS = ("mean", "std", "finite_mean")


def finite_or_null(value: Any) -> Any:
    """``value`` with every non-finite float (numpy's too) in it replaced by ``None``."""
    if isinstance(value, Mapping):
        return {k: finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_null(v) for v in value]
    if isinstance(value, np.ndarray):
        return finite_or_null(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def dumps(data: Any, **kwargs: Any) -> str:
    """``json.dumps`` of ``data`` as strict JSON (non-finite numbers as ``null``)."""
    return json.dumps(finite_or_null(data), allow_nan=False, default=float, **kwargs)


def summary_from_json(summary: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """A validation summary as read from a run's JSON: ``null`` means/totals back to ``inf``."""
    if summary is None:
        return None
    out = dict(summary)
    for key in SUMMARY_NUMBERS:
        if key in out and out[key] is None:
            out[key] = math.inf
    if isinstance(out.get("totals"), list):
        out["totals"] = [math.inf if v is None else v for v in out["totals"]]
    return out
