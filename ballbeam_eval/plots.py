"""Figures of evaluation runs (matplotlib, Agg) and GIFs of the beam.

- :func:`plot_run`: one run, like the report's Figures 2 and 3: ball position with its reference
  (and the EKF estimate), servo angle, absolute tracking error and control voltage, with the
  unsafe bounds.
- :func:`plot_comparison`: several agents on one scenario and seed.
- :func:`animate_run`: a GIF drawn by the env's ``rgb_array`` renderer from a stored trajectory.

A *run* here is a mapping with ``agent``, ``scenario``, ``seed``, ``backend``, ``status``,
``stop_reason``, ``tracking``, ``energy``, ``safety``, ``total`` and ``trajectory`` (the arrays of
:data:`ballbeam_eval.runner.TRAJECTORY_KEYS`), as the store gives it back.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ballbeam_env.params import ScoreParams

__all__ = ["plot_run", "plot_comparison", "plot_oracle_comparison", "animate_run", "run_stem"]

_WEIGHTS = ScoreParams()  # the course's safe region, drawn on every figure
Z_UNSAFE_CM = 100.0 * _WEIGHTS.z_unsafe
THETA_UNSAFE_DEG = math.degrees(_WEIGHTS.theta_unsafe)


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(plt: Any, fig: Any, path: str | Path) -> Path:
    """Write ``fig`` to ``path`` (its folder made if missing) and close it; returns the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "run"


def run_stem(run: Mapping[str, Any]) -> str:
    """A file name for a run: ``AGENT__SCENARIO__sSEED`` (plus the backend and filter when not default)."""
    stem = f"{_safe(str(run['agent']))}__{_safe(str(run['scenario']))}__s{run['seed']}"
    if run.get("backend", "sim") != "sim":
        stem += f"__{_safe(str(run['backend']))}"
    if not run.get("safety_filter", True):
        stem += "__nofilter"
    return stem


def _score_text(run: Mapping[str, Any]) -> str:
    def f(x: Any) -> str:
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"

    if run.get("status") == "completed":
        return (
            f"total {f(run['total'])} = tracking {f(run['tracking'])} + energy {f(run['energy'])}"
            f" + safety {f(run['safety'])}"
        )
    traj = run.get("trajectory") or {}
    t_end = float(traj["t"][-1]) if "t" in traj and len(traj["t"]) else 0.0
    return f"{run.get('status', 'failed')} at t = {t_end:.2f} s: {run.get('stop_reason') or 'stopped early'}"


def _scored_z(traj: Mapping[str, np.ndarray]) -> np.ndarray:
    """The ball position the score uses: the true one in simulation, the measured one on a rig."""
    return traj["state"][:, 0] if "state" in traj else traj["measurement"][:, 0]


def _scored_theta(traj: Mapping[str, np.ndarray]) -> np.ndarray:
    return traj["state"][:, 2] if "state" in traj else traj["measurement"][:, 1]


def _bounds(ax, value: float, label: str | None = None) -> None:
    ax.axhline(value, color="0.45", lw=0.8, ls=":", label=label)
    ax.axhline(-value, color="0.45", lw=0.8, ls=":")


def plot_run(
    run: Mapping[str, Any], out_dir: str | Path, fmt: str = "png", window: tuple[float, float] | None = None
) -> Path:
    """Write the four-panel figure of one run (``window = (t0, t1)``: only that span, s); return its path."""
    plt = _plt()
    traj = run["trajectory"]
    t = traj["t"]
    has_state = "state" in traj
    z = _scored_z(traj) * 100
    theta = np.degrees(_scored_theta(traj))
    zr = traj["z_ref"] * 100
    est = traj["estimate"]
    fig, axes = plt.subplots(
        4, 1, figsize=(10, 9.5), sharex=True, gridspec_kw={"height_ratios": [1.5, 1.1, 1.0, 1.1]}
    )
    ax = axes[0]
    ax.plot(t, zr, color="k", ls="--", lw=1.2, label="reference $z_{ref}$")
    ax.plot(t, z, color="C0", lw=1.4, label="ball position $z$" + ("" if has_state else " (measured)"))
    ax.plot(t, est[:, 0] * 100, color="C1", lw=1.0, ls="--", zorder=3, label=r"EKF estimate $\hat z$")
    _bounds(ax, Z_UNSAFE_CM, f"unsafe beyond ±{Z_UNSAFE_CM:.3g} cm")
    ax.set_ylabel("ball position (cm)")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    ax = axes[1]
    ax.plot(
        t, theta, color="C2", lw=1.2, label=r"servo angle $\theta$" + ("" if has_state else " (measured)")
    )
    ax.plot(
        t, np.degrees(est[:, 2]), color="C1", lw=1.0, ls="--", zorder=3, label=r"EKF estimate $\hat\theta$"
    )
    _bounds(ax, THETA_UNSAFE_DEG, f"unsafe beyond ±{THETA_UNSAFE_DEG:.3g}°")
    ax.set_ylabel("servo angle (deg)")
    ax.legend(loc="upper right", fontsize=8, ncol=3)
    ax = axes[2]
    ax.plot(t, np.abs(z - zr), color="C3", lw=1.0, label=r"$|z - z_{ref}|$")
    ax.set_ylabel("abs. tracking error (cm)")
    ax.set_ylim(bottom=0)
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[3]
    ax.step(t, traj["u"], where="post", color="C4", lw=1.0, label="voltage $u$ (applied)")
    ax.set_ylabel("control voltage (V)")
    ax.set_xlabel("time (s)")
    ax.legend(loc="upper right", fontsize=8)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    ax.set_xlim(*_window(run, window))
    filt = "" if run.get("safety_filter", True) else ", no safety filter"
    fig.suptitle(
        f"{run['agent']} on {run['scenario']} (seed {run['seed']}, {run.get('backend', 'sim')}{filt})\n"
        f"{_score_text(run)}",
        fontsize=11,
    )
    # A fixed layout: tight_layout would draw the figure once more just to measure it.
    fig.subplots_adjust(left=0.08, right=0.985, top=0.92, bottom=0.06, hspace=0.12)
    return _save(plt, fig, Path(out_dir) / f"{run_stem(run)}.{fmt}")


def _window(run: Mapping[str, Any], window: tuple[float, float] | None) -> tuple[float, float]:
    t = run["trajectory"]["t"]
    if window is None:
        return float(t[0]), max(float(run.get("duration") or 0.0), float(t[-1]))
    return float(window[0]), float(window[1])


def plot_comparison(
    runs: Sequence[Mapping[str, Any]],
    out_path: str | Path,
    title: str | None = None,
    window: tuple[float, float] | None = None,
) -> Path:
    """Several agents on the same scenario and seed: position with reference, error, voltage.

    The legend lists the agents best first. Runs that stopped early are drawn up to their end
    (a dotted line marks it); the error and voltage axes are scaled to the completed runs.
    ``window = (t0, t1)`` shows only that time span, s.
    """
    plt = _plt()
    runs = [r for r in runs if r.get("trajectory") and len(r["trajectory"].get("t", ())) > 1]
    if not runs:
        raise ValueError("no run with a trajectory to compare")
    runs = sorted(runs, key=lambda r: (r.get("status") != "completed", r.get("total", math.inf)))
    fig, axes = plt.subplots(3, 1, figsize=(13, 8.5), sharex=True, gridspec_kw={"height_ratios": [1.6, 1, 1]})
    longest = max(runs, key=lambda r: len(r["trajectory"]["t"]))
    tr = longest["trajectory"]
    t0, t1 = _window(longest, window)
    axes[0].plot(tr["t"], tr["z_ref"] * 100, color="k", ls="--", lw=1.4, label="reference", zorder=5)
    err_max, u_max = 0.0, 0.0
    for i, run in enumerate(runs):
        traj = run["trajectory"]
        t = traj["t"]
        z = _scored_z(traj) * 100
        err = np.abs(z - traj["z_ref"] * 100)
        color = f"C{i % 10}"
        done = run.get("status") == "completed"
        score = f"{run['total']:.3f}" if done else f"{run.get('status', 'failed')} at {t[-1]:.1f} s"
        label = f"{run['agent']}{'' if run.get('safety_filter', True) else ' [no filter]'}: {score}"
        axes[0].plot(t, z, color=color, lw=1.1, label=label)
        axes[1].plot(t, err, color=color, lw=0.9)
        axes[2].step(t, traj["u"], where="post", color=color, lw=0.8)
        inside = (t >= t0) & (t <= t1)
        if done and inside.any():
            err_max = max(err_max, float(np.max(err[inside])))
            u_max = max(u_max, float(np.max(np.abs(traj["u"][inside]))))
        if not done:
            for ax in axes:
                ax.axvline(t[-1], color=color, ls=":", lw=1.0)
    _bounds(axes[0], Z_UNSAFE_CM, f"unsafe beyond ±{Z_UNSAFE_CM:.3g} cm")
    axes[0].set_ylim(-26, 26)
    axes[0].set_ylabel("ball position (cm)")
    axes[0].legend(
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        fontsize=8.5,
        title="agent: total",
        title_fontsize=9,
        frameon=False,
    )
    axes[1].set_ylabel("abs. tracking error (cm)")
    axes[1].set_ylim(0, 1.08 * err_max if err_max > 0 else None)
    axes[2].set_ylabel("control voltage (V)")
    if u_max > 0:
        axes[2].set_ylim(-1.1 * u_max, 1.1 * u_max)
    axes[2].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[2].set_xlim(t0, t1)
    first = runs[0]
    fig.suptitle(
        title
        or f"{first['scenario']} (seed {first['seed']}, {first.get('backend', 'sim')}): {len(runs)} agents"
        + ("" if window is None else f", {t0:g}-{t1:g} s"),
        fontsize=11,
    )
    fig.subplots_adjust(left=0.065, right=0.8, top=0.94, bottom=0.07, hspace=0.1)
    return _save(plt, fig, out_path)


def plot_oracle_comparison(
    traces: Sequence[Any],
    out_path: str | Path,
    title: str | None = None,
    window: tuple[float, float] | None = None,
) -> Path:
    """The oracle's run beside agents' runs (:mod:`ballbeam_eval.oracle_compare`): the voltage,
    the servo angle and the tracking error ``z - z_ref`` (mm, signed), the first trace (the
    oracle) in black. ``traces`` have ``name, t, z, z_ref, theta, u, total``; ``window = (t0, t1)``
    shows only that span, s."""
    plt = _plt()
    if not traces:
        raise ValueError("no run to draw")
    fig, axes = plt.subplots(3, 1, figsize=(13, 8.5), sharex=True, gridspec_kw={"height_ratios": [1, 1, 1]})
    t_end = max(float(tr.t[-1]) for tr in traces)
    t0, t1 = (0.0, t_end) if window is None else (float(window[0]), float(window[1]))
    for i, tr in enumerate(traces):
        color = "k" if i == 0 else f"C{(i - 1) % 10}"
        lw = 1.3 if i == 0 else 1.0
        label = f"{tr.name}: {tr.total:.3f}" if math.isfinite(tr.total) else f"{tr.name}: {tr.status}"
        axes[0].step(tr.t, tr.u, where="post", color=color, lw=lw * 0.8, label=label)
        axes[1].plot(tr.t, np.degrees(tr.theta), color=color, lw=lw)
        axes[2].plot(tr.t, 1000.0 * (tr.z - tr.z_ref), color=color, lw=lw)
    axes[0].set_ylabel("voltage u (V)")
    axes[1].set_ylabel("servo angle (deg)")
    axes[2].set_ylabel("z - z_ref (mm)")
    axes[2].axhline(0.0, color="0.5", lw=0.8)
    axes[2].set_xlabel("time (s)")
    axes[0].legend(
        loc="lower left", bbox_to_anchor=(0.0, 1.01), ncol=min(len(traces), 3), fontsize=8.5, frameon=False
    )
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[2].set_xlim(t0, t1)
    for ax, key in zip(axes, ("u", "theta", "error"), strict=True):  # the y axes fit the span shown
        lo, hi = math.inf, -math.inf
        for tr in traces:
            m = (tr.t >= t0) & (tr.t <= t1)
            v = {"u": tr.u, "theta": np.degrees(tr.theta), "error": 1000.0 * (tr.z - tr.z_ref)}[key][m]
            v = v[np.isfinite(v)]
            if v.size:
                lo, hi = min(lo, float(v.min())), max(hi, float(v.max()))
        if key != "theta":  # symmetric about 0
            lo, hi = -max(abs(lo), abs(hi)), max(abs(lo), abs(hi))
        if math.isfinite(lo) and hi > lo:
            pad = 0.08 * (hi - lo)
            ax.set_ylim(lo - pad, hi + pad)
    rows = math.ceil(len(traces) / 3)
    fig.suptitle(title or "the oracle and agents", fontsize=11)
    fig.subplots_adjust(left=0.065, right=0.985, top=0.93 - 0.025 * rows, bottom=0.07, hspace=0.1)
    return _save(plt, fig, out_path)


def animate_run(
    run: Mapping[str, Any],
    out_dir: str | Path,
    env_kwargs: Mapping[str, Any] | None = None,
    fps: int = 10,
    scale: float = 0.75,
) -> Path:
    """A GIF of the run, real time at ``fps`` frames per second, drawn by the env's renderer.

    The ball and servo are drawn at their true state in simulation, at the EKF estimate on a rig;
    the agent, scenario and time are written in the top left corner.
    """
    from PIL import Image, ImageDraw

    from ballbeam_env.config import EnvConfig
    from ballbeam_env.render import Renderer

    cfg = EnvConfig.from_kwargs(**dict(env_kwargs or {}))
    traj = run["trajectory"]
    t = traj["t"]
    states = traj["state"] if "state" in traj else traj["estimate"]
    dt = float(t[1] - t[0]) if len(t) > 1 else cfg.dt
    stride = max(1, int(round(1.0 / (fps * dt))))
    renderer = Renderer(cfg.plant_params, "rgb_array", fps)
    frames = []
    try:
        for k in range(0, len(t), stride):
            rgb = renderer.draw(states[k], float(traj["z_ref"][k]), float(traj["u"][k]))
            img = Image.fromarray(np.asarray(rgb, dtype=np.uint8))
            if scale != 1.0:
                img = img.resize(
                    (max(1, int(img.width * scale)), max(1, int(img.height * scale))),
                    Image.Resampling.BILINEAR,
                )
            ImageDraw.Draw(img).text(
                (6, 4),
                f"{run['agent']} on {run['scenario']} (seed {run['seed']})   t = {t[k]:5.1f} s",
                fill=(0, 0, 0),
            )
            frames.append(img.convert("P", palette=Image.Palette.ADAPTIVE, colors=64))
    finally:
        renderer.close()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{run_stem(run)}.gif"
    frames[0].save(
        path, save_all=True, append_images=frames[1:], duration=int(round(1000 / fps)), loop=0, optimize=False
    )
    return path


def plot_leaderboard(entries: Sequence[Any], out_path: str | Path, title: str | None = None) -> Path:
    """The leaderboard as a picture: one panel per scenario, one row per agent with its mean
    total over seeds (dot, log scale, lower is better), the range from its best to its worst
    seed, and its ratio to the oracle of the same runs when known; the oracle's reference row is
    a black diamond with a dotted line across the panel; failed runs are written in red.
    ``entries`` are :class:`ballbeam_eval.leaderboard.Entry`."""
    from ballbeam_eval.leaderboard import _order, ratio_text

    plt = _plt()
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    if not entries:
        raise ValueError("no leaderboard entries to plot")
    labels, columns = _order(entries)
    cells = {(e.label, e.column): e for e in entries}
    ncol = len(columns)
    label_width = max(1.8, 0.085 * max(len(lab) for lab in labels))  # inches for the agent names
    fig, axes = plt.subplots(
        1, ncol, figsize=(3.1 * ncol + label_width, 0.36 * len(labels) + 1.5), sharey=True, squeeze=False
    )
    for ax, column in zip(axes[0], columns, strict=True):
        col = [cells[(lab, column)] for lab in labels if (lab, column) in cells]
        vals = [v for e in col for v in (e.total_best, e.total_worst) if math.isfinite(v) and v > 0]
        lo, hi = (min(vals) / 1.6, max(vals) * 6.0) if vals else (0.1, 10.0)
        for i, label in enumerate(labels):
            e = cells.get((label, column))
            if e is None:
                continue
            color = "k" if e.reference else f"C{i % 10}"
            if math.isfinite(e.total_mean):
                if e.n > 1:
                    ax.plot([e.total_best, e.total_worst], [i, i], color=color, lw=2.0, alpha=0.5)
                ax.plot(e.total_mean, i, "D" if e.reference else "o", color=color, ms=6)
                if e.reference:
                    ax.axvline(e.total_mean, color="k", ls=":", lw=1.0, alpha=0.6)
                r = "" if e.reference else ratio_text(e)
                text = f"{e.total_mean:.3g}" + (f" ({r})" if r and e.ratio is not None else "")
                ax.text(max(e.total_worst, e.total_mean) * 1.12, i, text, va="center", fontsize=8)
            else:
                text = "failed" if e.failed == e.n else f"{e.failed}/{e.n} failed"
                ax.text(lo * 1.1, i, text, va="center", ha="left", fontsize=8, color="C3")
        ax.set_xscale("log")
        ax.set_xlim(lo, hi)
        ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_title(column, fontsize=10)
        ax.set_xlabel("J_total (log scale)")
        ax.grid(True, axis="x", which="both", alpha=0.25)
        ax.grid(True, axis="y", alpha=0.15)
    axes[0][0].set_yticks(np.arange(len(labels)), labels)
    axes[0][0].set_ylim(len(labels) - 0.5, -0.5)
    has_ratio = any(e.reference for e in entries)
    slow = any(e.oracle_note == "oracle not converged" for e in entries)
    fig.suptitle(
        title
        or (
            "Leaderboard: mean J_total over seeds (lower is better; bars: best to worst seed"
            + ("; in brackets: ratio to the oracle, the dotted line" if has_ratio else "")
            + ("; no ratio where the oracle did not converge)" if slow else ")")
        ),
        fontsize=11,
    )
    fig.tight_layout()
    return _save(plt, fig, out_path)
