"""Leaderboard tables from stored runs: per agent and scenario, mean and spread over seeds.

Aggregation, from the rows of :class:`~ballbeam_eval.store.Store`:

1. Runs stopped by Ctrl-C (status ``interrupted``) are left out. A *group* is one agent configuration (name and config hash, safety filter on or off, backend)
   on one scenario configuration (name, settings hash, horizon). Within a group the latest run of
   each seed counts (re-running a seed replaces it).
2. Over its seeds a group has the mean and standard deviation (population, ``ddof=0``) of each
   score, its best and worst total, and how many runs failed. One failed seed makes the mean
   total infinite: a controller that loses the ball once is not a 90 s controller.
3. The table keeps, per row label and scenario column, the group run on the most seeds and,
   among those, the one with the lowest mean total (the best configuration of the agent seen on
   that scenario; a lucky subset of seeds does not beat a full set).

A row label is the agent's name, with `` [no filter]`` when it ran without the safety filter and
`` @rig`` for the backend; a column is the scenario, with ``[N s]`` when it ran with a horizon
other than its own.

Ratios to the oracle (:mod:`ballbeam_eval.oracle`, the best score found for the same run with
full knowledge: the same plant draw, reference, horizon and initial state): given the oracles
``(scenario_hash, seed, duration) -> total``, each group gets ``ratio`` = the mean over its seeds
of ``total_seed / oracle_seed`` (so a random-reference group weighs every seed's difficulty
alike), infinite if a seed failed, absent unless every seed has an oracle. Each column gets a
reference row :data:`ORACLE_LABEL` (the mean of the oracles over the column's seeds), never
ranked and never in bold. Runs on a rig have no oracle (the plant is not known) and say so.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["Entry", "aggregate", "format_table", "FORMATS", "ORACLE_LABEL"]

FORMATS = ("md", "csv", "json")
ORACLE_LABEL = "oracle (limit)"
NO_ORACLE_RIG = "no oracle on a rig"
NOT_CONVERGED = "oracle not converged"  # an oracle of NaN: IPOPT did not solve it within its budget


@dataclass
class Entry:
    """One cell of the leaderboard: an agent configuration on a scenario, over its seeds."""

    agent: str
    label: str
    agent_hash: str
    scenario: str
    column: str
    scenario_hash: str
    backend: str
    safety_filter: bool
    duration: float
    seeds: list[int]
    n: int
    failed: int
    errors: int
    total_mean: float
    total_std: float
    total_best: float
    total_worst: float
    tracking_mean: float
    energy_mean: float
    safety_mean: float
    run_ids: list[int]
    last: str
    order: int = 100  # the scenario's position in its group (columns are sorted by it)
    ratio: float | None = None  # mean over seeds of total / oracle total of the same run
    oracle_mean: float | None = None  # mean over the seeds of the oracle's total
    oracle_note: str = ""  # why there is no ratio ("no oracle on a rig", ...)
    reference: bool = False  # the oracle's reference row (not an agent)


def _label(row: Mapping[str, Any]) -> str:
    label = row["agent"]
    if not row["safety_filter"]:
        label += " [no filter]"
    if row["backend"] != "sim":
        label += f" @{row['backend']}"
    return label


def _column(row: Mapping[str, Any], with_hash: bool = False) -> str:
    name = f"{row['scenario']} #{row['scenario_hash'][:6]}" if with_hash else row["scenario"]
    own = (row.get("scenario_config") or {}).get("env", {}).get("duration")
    if own is None or abs(float(own) - float(row["duration"])) > 1e-9:
        return f"{name} [{float(row['duration']):g} s]"
    return name


def _mean(values: Sequence[float]) -> float:
    arr = np.asarray(values, dtype=float)
    if np.any(np.isnan(arr)):
        return math.nan
    return float(np.mean(arr))


def aggregate(
    rows: Iterable[Mapping[str, Any]], oracles: Mapping[tuple[str, int, float], float] | None = None
) -> list[Entry]:
    """Leaderboard entries (see the module docstring), in the order agents and scenarios first
    appear, then the oracle's reference rows when ``oracles`` is given."""
    groups: dict[tuple, dict[int, Mapping[str, Any]]] = {}
    for row in rows:  # oldest first: later runs of a seed replace earlier ones
        if row["status"] == "interrupted":  # stopped by the user: says nothing about the agent
            continue
        key = (
            row["agent"],
            row["agent_hash"],
            bool(row["safety_filter"]),
            row["backend"],
            row["scenario"],
            row["scenario_hash"],
            float(row["duration"]),
        )
        groups.setdefault(key, {})[int(row["seed"])] = row
    # A scenario name with several settings (an edited file, a file of the same name elsewhere)
    # gets one column per setting, named by its hash: runs of different scenarios never mix.
    variants: dict[tuple[str, float], set[str]] = {}
    for key in groups:
        variants.setdefault((key[4], key[6]), set()).add(key[5])
    best: dict[tuple[str, str], Entry] = {}
    for key, seeds in groups.items():
        runs = [seeds[s] for s in sorted(seeds)]
        first = runs[0]
        totals = [float(r["total"]) if r["total"] is not None else math.inf for r in runs]
        finite = [t for t in totals if math.isfinite(t)]
        failed = sum(r["status"] != "completed" for r in runs)
        errors = sum(r["status"] == "error" for r in runs)
        if failed:
            mean, std = math.inf, math.nan
        else:
            mean, std = float(np.mean(totals)), float(np.std(totals))
        e = Entry(
            agent=first["agent"],
            label=_label(first),
            agent_hash=first["agent_hash"],
            scenario=first["scenario"],
            column=_column(first, len(variants[(key[4], key[6])]) > 1),
            scenario_hash=first["scenario_hash"],
            backend=first["backend"],
            safety_filter=bool(first["safety_filter"]),
            duration=float(first["duration"]),
            seeds=sorted(seeds),
            n=len(runs),
            failed=failed,
            errors=errors,
            total_mean=mean,
            total_std=std,
            total_best=min(finite) if finite else math.inf,
            total_worst=math.inf if failed else max(totals),
            tracking_mean=_mean([r["tracking"] for r in runs if r["status"] == "completed"] or [math.nan]),
            energy_mean=_mean([r["energy"] for r in runs if r["status"] == "completed"] or [math.nan]),
            safety_mean=_mean([r["safety"] for r in runs if r["status"] == "completed"] or [math.nan]),
            run_ids=[int(r["id"]) for r in runs if r.get("id") is not None],
            last=max(str(r["created"]) for r in runs),
            order=int((first.get("scenario_config") or {}).get("order", 100)),
        )
        if oracles is not None:
            _add_ratio(e, runs, oracles)
        cell = (e.label, e.column)
        if cell not in best or (-e.n, e.total_mean) < (-best[cell].n, best[cell].total_mean):
            best[cell] = e
    out = list(best.values())
    if oracles is not None:
        out.extend(_reference_rows(out, oracles))
    return out


def _add_ratio(
    e: Entry, runs: Sequence[Mapping[str, Any]], oracles: Mapping[tuple[str, int, float], float]
) -> None:
    """Set ``e.ratio`` and ``e.oracle_mean`` from the oracles of its runs (module docstring)."""
    if e.backend != "sim":
        e.oracle_note = NO_ORACLE_RIG
        return
    refs = [oracles.get((e.scenario_hash, int(r["seed"]), e.duration)) for r in runs]
    if any(v is not None and math.isnan(v) for v in refs):
        e.oracle_note = NOT_CONVERGED  # no bound: no ratio
        return
    if any(v is None or not math.isfinite(v) or v <= 0.0 for v in refs):
        e.oracle_note = "no oracle"
        return
    e.oracle_mean = float(np.mean(refs))
    ratios = [
        (float(r["total"]) if r["status"] == "completed" and r["total"] is not None else math.inf) / v
        for r, v in zip(runs, refs, strict=True)
    ]
    e.ratio = float(np.mean(ratios))


def _reference_rows(entries: Sequence[Entry], oracles: Mapping[tuple[str, int, float], float]) -> list[Entry]:
    """One :data:`ORACLE_LABEL` row per simulated column: the oracles of the column's seeds."""
    seeds: dict[str, tuple[Entry, set[int]]] = {}
    for e in entries:
        if e.backend == "sim" and not e.reference:
            first, have = seeds.setdefault(e.column, (e, set()))
            have.update(e.seeds)
    out = []
    for column, (e, have) in seeds.items():
        vals = {s: oracles.get((e.scenario_hash, s, e.duration)) for s in sorted(have)}
        vals = {s: v for s, v in vals.items() if v is not None and math.isfinite(v)}
        if not vals:
            continue
        totals = list(vals.values())
        out.append(
            Entry(
                agent="oracle",
                label=ORACLE_LABEL,
                agent_hash="",
                scenario=e.scenario,
                column=column,
                scenario_hash=e.scenario_hash,
                backend="sim",
                safety_filter=False,
                duration=e.duration,
                seeds=sorted(vals),
                n=len(totals),
                failed=0,
                errors=0,
                total_mean=float(np.mean(totals)),
                total_std=float(np.std(totals)),
                total_best=min(totals),
                total_worst=max(totals),
                tracking_mean=math.nan,
                energy_mean=math.nan,
                safety_mean=math.nan,
                run_ids=[],
                last="",
                order=e.order,
                ratio=1.0,
                oracle_mean=float(np.mean(totals)),
                reference=True,
            )
        )
    return out


def _fmt(x: float, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if math.isinf(x):
        return "inf"
    return f"{x:.{digits}g}" if abs(x) >= 1000 else f"{x:.{digits}f}"


def ratio_text(e: Entry) -> str:
    """``2.51x``, ``inf x``, ``no oracle on a rig`` or ``""`` (no oracle given)."""
    if e.ratio is None:
        return e.oracle_note
    return "inf x" if math.isinf(e.ratio) else f"{e.ratio:.2f}x"


def cell_text(e: Entry, ratio: bool = True) -> str:
    """A table cell: ``0.250``, ``2.310 ± 0.402``, ``failed``, ``inf (1/3 failed)``, ``error``;
    with its ratio to the oracle when known: ``2.310 ± 0.402 (2.51x)``."""
    text = _cell_total(e)
    r = ratio_text(e) if ratio and not e.reference else ""
    return f"{text} ({r})" if r else text


def _cell_total(e: Entry) -> str:
    if e.errors == e.n:
        return "error"
    if e.failed == e.n:
        return "failed"
    if e.failed:
        return f"inf ({e.failed}/{e.n} failed)"
    if e.n > 1:
        return f"{_fmt(e.total_mean)} ± {_fmt(e.total_std)}"
    return _fmt(e.total_mean)


def _order(entries: Sequence[Entry]) -> tuple[list[str], list[str]]:
    col_key: dict[str, tuple] = {}
    for e in entries:
        col_key.setdefault(e.column, (e.order, e.scenario, e.column != e.scenario, e.duration, e.column))
    columns = sorted(col_key, key=col_key.__getitem__)
    by_label: dict[str, list[Entry]] = {}
    for e in entries:
        by_label.setdefault(e.label, []).append(e)

    def key(label: str) -> tuple:
        es = by_label[label]
        failed = sum(1 for e in es if not math.isfinite(e.total_mean))
        reference = any(e.reference for e in es)  # the oracle's row comes first, unranked
        return (not reference, failed, sum(e.total_mean for e in es if math.isfinite(e.total_mean)), label)

    return sorted(by_label, key=key), columns


def pivot_markdown(entries: Sequence[Entry], bold_best: bool = True) -> str:
    """Rows = agents (fewest failed scenarios, then lowest sum of totals), columns = scenarios;
    the best mean of each column in bold (with two or more agents)."""
    if not entries:
        return "(no runs)\n"
    labels, columns = _order(entries)
    cells = {(e.label, e.column): e for e in entries}
    agents = {e.label for e in entries if not e.reference}  # (the oracle row is no agent)
    best: dict[str, float] = {}
    for c in columns:
        means = [
            e.total_mean for e in entries if e.column == c and math.isfinite(e.total_mean) and not e.reference
        ]
        if bold_best and len(agents) > 1 and means:
            best[c] = min(means)
    header = "| agent | " + " | ".join(columns) + " |"
    sep = "|---|" + "---:|" * len(columns)
    lines = [header, sep]
    for label in labels:
        row = []
        for c in columns:
            e = cells.get((label, c))
            text = cell_text(e) if e is not None else ""
            if e is not None and c in best and e.total_mean == best[c] and not e.reference:
                text = f"**{text}**"
            row.append(text)
        lines.append(f"| {label} | " + " | ".join(row) + " |")
    if any(e.reference or e.ratio is not None or e.oracle_note for e in entries):
        lines.append("")
        lines.append(
            f"In brackets: the ratio to the oracle of the same runs (row '{ORACLE_LABEL}': the best "
            "score found with the whole reference, the exact plant drawn and the true state known), "
            "the mean over seeds of each seed's ratio. Runs on a rig have no oracle."
            + (
                f" '{NOT_CONVERGED}': the solver did not converge within its time budget, so there is "
                "no bound and no ratio (python -m ballbeam_eval.oracle solve --budget 1800 fills the cache)."
                if any(e.oracle_note == NOT_CONVERGED for e in entries)
                else ""
            )
        )
    return "\n".join(lines) + "\n"


def details_markdown(entries: Sequence[Entry]) -> str:
    """One line per agent and scenario with the score's parts."""
    labels, columns = _order(entries)
    rank = {lab: i for i, lab in enumerate(labels)}
    col = {c: i for i, c in enumerate(columns)}
    lines = [
        "| agent | scenario | seeds | tracking | energy | safety | total (mean) | total (std) | "
        "best | worst | failed | oracle | ratio | agent hash |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for e in sorted(entries, key=lambda e: (rank[e.label], col[e.column])):
        lines.append(
            f"| {e.label} | {e.column} | {e.n} | {_fmt(e.tracking_mean)} | {_fmt(e.energy_mean)} | "
            f"{_fmt(e.safety_mean)} | {_fmt(e.total_mean)} | {_fmt(e.total_std) if e.n > 1 else '-'} | "
            f"{_fmt(e.total_best)} | {_fmt(e.total_worst)} | {e.failed} | "
            f"{_fmt(e.oracle_mean) if e.oracle_mean is not None else '-'} | {ratio_text(e) or '-'} | "
            f"{e.agent_hash} |"
        )
    return "\n".join(lines) + "\n"


def _plain(e: Entry) -> dict[str, Any]:
    d = asdict(e)
    for k, v in d.items():
        if isinstance(v, float) and not math.isfinite(v):
            d[k] = None
    return d


def format_table(entries: Sequence[Entry], fmt: str = "md", details: bool = True) -> str:
    """The leaderboard as Markdown (totals per agent and scenario, then the details), CSV or JSON.

    In CSV, non-finite numbers are written ``inf`` / ``nan``; in JSON, as null (the ``failed``
    count tells why).
    """
    if fmt == "md":
        out = pivot_markdown(entries)
        if details and entries:
            out += "\n" + details_markdown(entries)
        return out
    labels, columns = _order(entries)
    rank = {lab: i for i, lab in enumerate(labels)}
    col = {c: i for i, c in enumerate(columns)}
    ordered = sorted(entries, key=lambda e: (rank[e.label], col[e.column]))
    if fmt == "json":
        return json.dumps([_plain(e) for e in ordered], indent=2) + "\n"
    if fmt == "csv":
        buf = io.StringIO()
        fields = list(Entry.__dataclass_fields__)
        w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
        w.writeheader()
        for e in ordered:
            d = asdict(e)
            d["seeds"] = " ".join(map(str, d["seeds"]))
            d["run_ids"] = " ".join(map(str, d["run_ids"]))
            w.writerow(d)
        return buf.getvalue()
    raise ValueError(f"format = {fmt!r}; allowed: {list(FORMATS)}")
