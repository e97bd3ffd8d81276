"""The references of one or many envs on the sample grid, evaluated ahead in windows.

A performance cache over :mod:`ballbeam_env.references`: the observation needs the reference now
and at the preview points at every step; :class:`ReferenceGrid` evaluates each reference once per
sample, a window at a time, so that a step only reads tables. The numbers are those of the
references themselves (the same :func:`~ballbeam_env.references.segment_values` formula).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ballbeam_env import references
from ballbeam_env._jit import njit, refresh_caches
from ballbeam_env.references import (
    KIND_CONSTANT,
    Reference,
    SegmentReference,
    evaluate_references,
    segment_coefficients,
)

__all__ = ["ReferenceGrid", "grid_stride"]

_BIG = np.int64(2**62)


def _grid_tables(refs: Sequence[SegmentReference], dt: float) -> list[tuple[NDArray, NDArray]]:
    """For each reference, where its segments start on the sample grid ``t_j = j dt`` and their
    coefficients, with a zero segment appended for the time after ``ref.end``.

    Segment ``i`` is active at sample ``j`` if ``b[i] <= j < b[i + 1]``, where ``b[i]`` is the first
    sample with ``j dt >= starts[i]``: exactly the test of :meth:`SegmentReference.__call__`. All
    references are handled in one batch (a vector env resets many at once).
    """
    lengths = [len(ref.starts) for ref in refs]

    def column(name: str, extra: Any) -> NDArray:
        # Each reference's segments followed by its extra one, in one concatenation.
        parts: list = []
        for ref in refs:
            parts.append(getattr(ref, name))
            parts.append((ref.end,) if extra is None else (extra,))
        return np.concatenate(parts)

    starts = column("starts", None)
    coefs = segment_coefficients(
        column("kinds", KIND_CONSTANT),
        column("amplitudes", 0.0),
        column("periods", 1.0),
        column("phase_origins", 0.0),
        column("offsets", 0.0),
    )
    sizes = np.asarray(lengths) + 1
    b = np.ceil(starts / dt)
    finite = np.isfinite(b) & (b < 2.0**62)
    b = np.where(finite, b, 2.0**62).astype(np.int64)
    # ceil(start / dt) may be one sample off after rounding; settle it with the exact test.
    b = np.where(finite & ((b - 1) * dt >= starts), b - 1, b)
    b = np.where(finite & (b * dt < starts), b + 1, b)
    ends = np.cumsum(sizes).tolist()
    out = []
    lo = 0
    for hi in ends:
        b[lo] = -_BIG  # before the first start, the first segment applies
        out.append((b[lo:hi], coefs[:, lo:hi]))
        lo = hi
    return out


def _segment_grid(
    tables: Sequence[tuple[NDArray, NDArray]], j0: NDArray, width: int, n_deriv: int, dt: float
):
    """``z`` at samples ``j0[r] .. j0[r] + width - 1`` of each reference, and ``dz``, ``ddz`` at
    the first ``n_deriv`` of them: :func:`segment_values` with each segment's coefficients
    repeated over the samples where it is active (no per-sample search). The NumPy reference of
    the compiled :func:`_fill_segments` the grid uses (``tests/test_kernels.py``)."""
    bounds, coefs = zip(*tables, strict=True)
    sizes = [len(b) for b in bounds]
    b = np.concatenate(bounds)
    lo = np.repeat(j0, sizes)
    hi = lo + width
    b_next = np.empty_like(b)
    b_next[:-1] = b[1:]
    b_next[np.cumsum(sizes) - 1] = _BIG  # after a reference's last segment
    counts = np.clip(b_next, lo, hi) - np.clip(b, lo, hi)
    c = np.repeat(np.concatenate(coefs, axis=1), counts, axis=1).reshape(7, len(tables), width)
    t = (j0[:, None] + np.arange(width)) * dt
    w, a_sine, a_square, aw, aww, origin, offset = c
    phase = w * (t - origin)
    s = np.sin(phase)
    z = a_sine * s + a_square * np.sign(s) + offset
    d = slice(0, n_deriv)
    dz = aw[:, d] * np.cos(phase[:, d])
    ddz = aww[:, d] * s[:, d]
    return z, dz, ddz


@njit
def _fill_segments(zp, dd, rows, bounds, coefs, j0, width, n_deriv, col, dt):
    """:func:`_segment_grid` and :meth:`ReferenceGrid._store_z` compiled: row ``rows[a]`` of the
    tables from column ``col``, samples ``j0[a] ..`` (``width`` of ``z``, ``n_deriv`` of ``dz`` and
    ``ddz`` into ``dd[r, c, 0]`` and ``dd[r, c, 1]``), from its segment table: the first samples
    ``bounds[r, :]`` of its segments (``_BIG`` after the last) and their coefficients
    ``coefs[r, :, :]``. Each sample takes the segment active there, as the repeat of
    :func:`_segment_grid` does, and the same formula
    (:func:`~ballbeam_env.references.segment_values`)."""
    stride, planes = zp.shape[1], zp.shape[2]
    for a in range(rows.shape[0]):
        r = rows[a]
        seg = 0
        plane, m = col % stride, col // stride  # column c = col + j is zp[r, plane, m]
        for j in range(width):
            sample = j0[a] + j
            while bounds[r, seg + 1] <= sample:
                seg += 1
            cf = coefs[r, seg]
            t = sample * dt
            phase = cf[0] * (t - cf[5])
            s = math.sin(phase)
            sign = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
            if m < planes:
                zp[r, plane, m] = cf[1] * s + cf[2] * sign + cf[6]
            if j < n_deriv:
                c = col + j
                dd[r, c, 0] = cf[3] * math.cos(phase)
                dd[r, c, 1] = cf[4] * s
            plane += 1
            if plane == stride:
                plane = 0
                m += 1


@njit
def _grid_bound(start, dt):
    """The first sample ``j`` with ``j dt >= start`` (:func:`_grid_tables`' settled ``ceil``)."""
    b = np.ceil(start / dt)
    if not (math.isfinite(b) and b < 2.0**62):
        return _BIG
    j = np.int64(b)
    if (j - 1) * dt >= start:
        j -= 1
    if j * dt < start:
        j += 1
    return j


@njit
def _random_tables(rows, u, counts, limits, dt, bounds, coefs):
    """The segment tables of the course's random references (the arrays of
    :func:`~ballbeam_env.references.random_segments_batch` and :func:`_grid_tables`, compiled):
    row ``rows[a]`` from the draws ``u[a]`` (per segment: kind, amplitude, period) of its
    ``counts[a]`` segments; ``limits`` = (sine amplitude max, square amplitude max, period min,
    period max)."""
    sine_max, square_max, period_min, period_max = limits[0], limits[1], limits[2], limits[3]
    two_pi = 2.0 * np.pi
    for a in range(rows.shape[0]):
        r = rows[a]
        t = 0.0
        m = counts[a]
        for s in range(m + 1):
            cf = coefs[r, s]
            if s < m:
                period = period_min + (period_max - period_min) * u[a, s, 2]
                sine = u[a, s, 0] < 0.5
                amp = 0.0 + ((sine_max if sine else square_max) - 0.0) * u[a, s, 1]
                start = t
                t = t + period
            else:  # after the end: a zero segment (constant, period 1)
                period, sine, amp, start = 1.0, False, 0.0, t
            w = two_pi / period
            cf[0] = w
            cf[1] = amp if sine else 0.0
            cf[2] = amp if (s < m and not sine) else 0.0
            cf[3] = amp * w if sine else 0.0
            cf[4] = -amp * w * w if sine else 0.0
            cf[5] = start if s < m else 0.0
            cf[6] = 0.0
            bounds[r, s] = _grid_bound(start, dt)
        bounds[r, 0] = -_BIG
        bounds[r, m + 1] = _BIG


# numba's cache notices a change of this file only; the formula is also that of references.py.
refresh_caches((_fill_segments, _grid_bound, _random_tables), (__file__, references.__file__))


class ReferenceGrid:
    """The references of ``n`` envs on the sample grid ``t_j = j dt``, computed ahead in windows.

    The observation needs ``z_ref, dz_ref, ddz_ref`` at the current sample and ``z_ref`` at the
    preview points, ``stride`` samples apart. Evaluating them at every step dominated the env's
    cost; here each reference is evaluated once per sample, ``window`` samples at a time (plus the
    preview span), and a step only reads the tables. The preview point ``i`` at step ``k`` is
    ``z_ref((k + i stride) dt)``: exactly the reference that sample will be scored against.

    Parameters
    ----------
    n : int
        Number of rows (envs; 1 for a reference shared by all of them).
    dt : float
        Sample period, s.
    stride : int
        Samples between preview points.
    points : int
        Number of preview points.
    window : int
        Samples per evaluation window (the episode's ``n_steps + 1`` for one env: one evaluation
        per episode).
    aligned : bool
        All rows share one window of table columns (a vector env's per-env random references):
        a row assigned while the others are at column ``c`` starts its episode at column ``c``,
        so every env reads the same column at every step (no gather) and all rows move to their
        next window together. Without it (the default) each row has its own window, which
        starts with ``first`` samples and doubles.
    """

    def __init__(self, n: int, dt: float, stride: int, points: int, window: int, aligned: bool = False):
        self.n, self.dt, self.stride, self.points, self.window = n, dt, stride, points, window
        self.aligned = aligned
        self.span = stride * points
        # z_ref in "phase planes": sample j of the window is zp[r, j % stride, j // stride], so
        # that the sample now and the preview points, stride samples apart, are contiguous.
        self._planes = -(-(window + self.span) // stride) + 1
        self.zp = np.zeros((n, stride, self._planes))
        # dz_ref and ddz_ref side by side (one cache line per sample and row): dd[r, c] = (dz, ddz).
        self.dd = np.zeros((n, window, 2))
        self.dz, self.ddz = self.dd[:, :, 0], self.dd[:, :, 1]
        self.j0 = np.zeros(n, dtype=np.int64)  # sample at column 0 of each row
        self.limit = np.zeros(n, dtype=np.int64)  # columns of the current window evaluated
        self.column = 0  # aligned: the column of the last lookup of all rows
        self.refs: list[Reference | None] = [None] * n
        # Each row's segment table (a SegmentReference's; none for a callable): the first sample
        # of each segment (then _BIG) and the segment's coefficients, grown as needed.
        self.tabled = np.zeros(n, dtype=bool)
        self.bounds = np.zeros((n, 0), dtype=np.int64)
        self.coefs = np.zeros((n, 0, 7))
        self._rows = np.arange(n)
        # view[r, c] = z[r, c : c + span + 1 : stride]: the sample now and the preview points.
        # view[r, j % stride, j // stride] = z_ref at samples j, j + stride, ..., j + span.
        self._view = np.lib.stride_tricks.sliding_window_view(self.zp, points + 1, axis=2)

    def assign(
        self, rows: Sequence[int], refs: Sequence[Reference], start: int = 0, first: int | None = None
    ) -> None:
        """Give ``rows`` new references and evaluate their windows from sample ``start``; only
        ``first`` samples of the first window (all by default) are evaluated, so that an episode
        that ends early has not paid for a long window. In an aligned grid, rows assigned while
        the others are in a window join it (``first`` is not used)."""
        seg = [(r, ref) for r, ref in zip(rows, refs, strict=True) if isinstance(ref, SegmentReference)]
        tables = _grid_tables([ref for _, ref in seg], self.dt) if seg else []
        for r, ref in zip(rows, refs, strict=True):
            self.refs[r] = ref
            self.tabled[r] = False
        if tables:
            self._reserve(max(len(b) for b, _ in tables) + 1)
        for (r, _), (b, coefs) in zip(seg, tables, strict=True):
            self.bounds[r, : len(b)] = b
            self.bounds[r, len(b)] = _BIG
            self.coefs[r, : len(b)] = coefs.T
            self.tabled[r] = True
        self._place(np.asarray(rows, dtype=np.intp), start, first)

    def assign_random(self, rows: NDArray, u: NDArray, counts: NDArray, limits: NDArray) -> None:
        """:meth:`assign` of the course's random references drawn as ``u`` and ``counts``
        (:func:`~ballbeam_env.references.random_segment_draws`), their tables built by a compiled
        kernel (no :class:`SegmentReference` objects; ``refs`` of these rows becomes None);
        ``limits``: sine and square amplitude maxima, period minimum and maximum."""
        self._reserve(int(counts.max()) + 2 if len(counts) else 0)
        _random_tables(rows, u, counts, limits, self.dt, self.bounds, self.coefs)
        for r in rows.tolist():
            self.refs[r] = None
        self.tabled[rows] = True
        self._place(rows, 0, None)

    def _reserve(self, size: int) -> None:
        """Room for segment tables of ``size`` entries (the sentinel included)."""
        cap = self.bounds.shape[1]
        if size > cap:
            cap = max(size, 2 * cap)
            bounds = np.zeros((self.n, cap), dtype=np.int64)
            coefs = np.zeros((self.n, cap, 7))
            bounds[:, : self.bounds.shape[1]] = self.bounds
            coefs[:, : self.coefs.shape[1]] = self.coefs
            self.bounds, self.coefs = bounds, coefs

    def _place(self, rows: NDArray, start: int, first: int | None) -> None:
        """Evaluate the windows of rows just assigned (see :meth:`assign`)."""
        if not self.aligned:
            self._fill(rows, np.full(len(rows), start, dtype=np.int64), first)
            return
        c = self.column
        if len(rows) == self.n or c >= self.limit[0]:
            # A fresh window for every row (the others keep their samples).
            j0 = self.j0 + c
            j0[rows] = start
            self.column = 0
            self._fill(self._rows, j0, self.window)
        else:
            # Join the current window at column c: sample ``start`` there.
            n = int(self.limit[0]) - c
            self._fill(rows, np.full(len(rows), start, dtype=np.int64), n, col=c)
            self.j0[rows] = start - c

    def _fill(self, rows: NDArray, j0: NDArray, first: int | None = None, col: int = 0) -> None:
        """Evaluate ``rows`` from sample ``j0`` (per row) into table columns ``col`` onwards:
        ``first`` samples (default the window) and the preview span after them."""
        n = self.window - col if first is None else min(first, self.window - col)
        width = n + self.span
        if self.tabled[rows].all():
            _fill_segments(
                self.zp, self.dd, np.asarray(rows, dtype=np.int64), self.bounds, self.coefs,
                np.asarray(j0, dtype=np.int64), width, n, col, self.dt,
            )  # fmt: skip
        else:
            refs = [self.refs[r] for r in rows]
            t = (j0[:, None] + np.arange(width)) * self.dt
            z, dz, ddz = evaluate_references(refs, t)
            self._store_z(rows, z, col)
            self.dz[rows, col : col + n] = dz[:, :n]
            self.ddz[rows, col : col + n] = ddz[:, :n]
        self.j0[rows] = j0 - col
        self.limit[rows] = col + n

    def _store_z(self, rows: NDArray, z: NDArray, col: int = 0) -> None:
        """Write ``z`` (one row per ``rows``) into the phase planes at columns ``col`` onwards.

        The block is written from the start of the plane column that holds ``col``; the columns
        before ``col`` that this overwrites (with zeros) belong to samples already passed."""
        st, m = self.stride, self._planes
        off, m0 = col % st, col // st
        mw = min(-(-(off + z.shape[1]) // st), m - m0)
        padded = np.zeros((len(rows), mw * st))
        w = min(z.shape[1], mw * st - off)
        padded[:, off : off + w] = z[:, :w]
        self.zp[rows, :, m0 : m0 + mw] = padded.reshape(len(rows), mw, st).transpose(0, 2, 1)

    def lookup(self, k: NDArray, rows: NDArray | None = None) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """``(z_now, dz_now, ddz_now, preview)`` at samples ``k`` (one per row of ``rows``, default
        all rows); ``preview`` has shape ``(len(k), points)``. The arrays may be views of the
        tables, valid until the next lookup or assign."""
        every = rows is None or (len(rows) == self.n and rows is self._rows)
        rows = self._rows if rows is None else rows
        c = k - self.j0[rows]
        if self.aligned and every:
            c0 = int(c[0])
            if c0 >= self.limit[0] or not (c == c0).all():
                # The next window for every row, from its current sample (also realigns rows that
                # were moved out of step).
                self._fill(self._rows, np.asarray(k, dtype=np.int64).copy(), self.window)
                c0 = 0
            self.column = c0
            block = self._view[:, c0 % self.stride, c0 // self.stride]
            return block[:, 0], self.dz[:, c0], self.ddz[:, c0], block[:, 1:]
        stale = c >= self.limit[rows]
        if stale.any():
            # Only per-env rows move their window; a row shared by several envs must span the
            # whole episode.
            sr = rows[stale]
            if len(np.unique(sr)) != len(sr):
                raise RuntimeError("a shared reference row needs a window covering the episode")
            ks = k[stale]
            if self.aligned:  # (rows out of the shared window: realign everything)
                kk = self.j0 + self.column
                kk[rows] = k
                self._fill(self._rows, kk, self.window)
                self.column = 0
            else:
                # Each new window is twice the last (up to ``window``): short episodes stay cheap.
                nxt = np.minimum(2 * self.limit[sr], self.window)
                for n in np.unique(nxt).tolist():
                    pick = nxt == n
                    self._fill(sr[pick], ks[pick], int(n))
            c = k - self.j0[rows]
        c0 = c[0]
        if len(rows) == self.n and (c == c0).all() and (rows == self._rows).all():
            # Envs in step with each other (all started together): views, no gather. They are
            # valid until the next lookup or assign; copy them to keep them longer.
            block = self._view[:, c0 % self.stride, c0 // self.stride]
            return block[:, 0], self.dz[:, c0], self.ddz[:, c0], block[:, 1:]
        block = self._view[rows, c % self.stride, c // self.stride]
        return block[:, 0], self.dz[rows, c], self.ddz[rows, c], block[:, 1:]

    def lookup_one(self, k: int) -> tuple[float, float, float, NDArray]:
        """:meth:`lookup` for row 0 at one sample ``k``, without fancy indexing (one env)."""
        c = k - int(self.j0[0])
        if c >= self.limit[0]:
            n = min(2 * int(self.limit[0]), self.window)
            self._fill(np.zeros(1, dtype=np.intp), np.array([k], dtype=np.int64), n)
            c = 0
        plane = self.zp[0, c % self.stride]
        m = c // self.stride
        return (
            float(plane[m]),
            float(self.dz[0, c]),
            float(self.ddz[0, c]),
            plane[m + 1 : m + 1 + self.points],
        )


def grid_stride(dt: float, spacing: float, points: int) -> int | None:
    """Samples between preview points if the spacing is a whole number of ``dt`` (1 without
    preview points), else None (the preview is then evaluated at its exact times every step)."""
    if points == 0:
        return 1
    m = round(spacing / dt)
    if m >= 1 and abs(m * dt - spacing) <= 1e-9 * spacing:
        return int(m)
    return None
