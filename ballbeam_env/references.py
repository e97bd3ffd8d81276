"""Reference trajectories z_ref(t) with their first two derivatives, in metres.

Every reference is callable on a scalar or an array of times and returns ``(z, dz, ddz)``.
All the course's references are piecewise sine / square / constant segments, so they share one
array representation, :class:`SegmentReference`, that evaluates any number of times in one NumPy
call (and stacks across a batch of environments). A user's callable is wrapped by
:class:`CallableReference`.

=========== ===================================================================================
name        definition (course facts page)
=========== ===================================================================================
sine        ``amplitude * sin(2 pi t / period)``, defaults 0.075 m, 8 s; analytic derivatives
square      ``amplitude * sign(sin(2 pi t / period))``, defaults 0.05 m, 8 s; derivatives 0
constant    ``level`` (default 0 m); the safety test uses 0.19 m
tester      ten 9 s segments; segment k has ratio 1 - k/10 and period 6 + 0.4 k s; a sine of
            0.15 ratio where round(10 ratio) is odd, else a square of 0.10 ratio; global phase
random      the course's evaluation generator: one-period segments, sine or square with
            probability 1/2, amplitude U[0, 0.15] m (sine) or U[0, 0.10] m (square), period
            U[6, 10] s, time restarting at 0 in each segment; drawn from the env's ``np_random``
=========== ===================================================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ballbeam_env.params import ConfigError

__all__ = [
    "REFERENCE_NAMES",
    "Reference",
    "SegmentReference",
    "ReferenceGrid",
    "segment_values",
    "evaluate_references",
    "grid_stride",
    "CallableReference",
    "sine",
    "square",
    "constant",
    "tester",
    "random_segments",
    "make_reference",
    "make_references",
    "random_segments_batch",
    "validate_reference_spec",
]

REFERENCE_NAMES = ("sine", "square", "constant", "tester", "random")

KIND_CONSTANT, KIND_SINE, KIND_SQUARE = 0, 1, 2
_KINDS = {"constant": KIND_CONSTANT, "sine": KIND_SINE, "square": KIND_SQUARE}

Z_LIMIT = 0.25  # no reference may ask for the ball beyond the beam's stop, m

RefTriple = tuple[NDArray, NDArray, NDArray]


class Reference:
    """A reference trajectory: ``ref(t) -> (z, dz, ddz)`` in m, m/s, m/s^2."""

    def __call__(self, t: ArrayLike) -> RefTriple:  # pragma: no cover - interface
        raise NotImplementedError


@dataclass(frozen=True)
class SegmentReference(Reference):
    """Piecewise reference made of constant, sine and square segments.

    Segment ``i`` is active on ``[starts[i], starts[i+1])`` (the last one forever) and has value
    ``offset + amplitude * w(2 pi (t - phase_origin) / period)`` with ``w`` = 0, sin or
    sign(sin). Before ``starts[0]`` the first segment applies; after ``end`` (if finite) the value
    is 0.
    """

    starts: NDArray  # segment start times, s, increasing, shape (m,)
    kinds: NDArray  # 0 constant, 1 sine, 2 square, shape (m,)
    amplitudes: NDArray  # m, shape (m,)
    periods: NDArray  # s, shape (m,)
    phase_origins: NDArray  # s, shape (m,)
    offsets: NDArray  # m, shape (m,)
    end: float = math.inf  # after this time the reference is 0, s

    def __call__(self, t: ArrayLike) -> RefTriple:
        t = np.asarray(t, dtype=float)
        i = np.clip(np.searchsorted(self.starts, t, side="right") - 1, 0, len(self.starts) - 1)
        after = t >= self.end if math.isfinite(self.end) else None
        return segment_values(self.coefficients[:, i], t, after)

    @cached_property
    def coefficients(self) -> NDArray:
        """Per-segment coefficients of :func:`segment_values`, shape (7, m): angular frequency
        ``w``, the sine and square amplitudes, ``amp w`` and ``-amp w^2`` (0 where they do not
        apply), the phase origin and the offset."""
        return _coefficients(self.kinds, self.amplitudes, self.periods, self.phase_origins, self.offsets)

    @classmethod
    def from_segments(
        cls, segments: Sequence[Mapping[str, Any]], where: str = "reference"
    ) -> SegmentReference:
        """Build from a list of mappings with keys ``kind``, ``amplitude``, ``period``, ``level``,
        ``duration`` (default: one period, or forever for the last segment) and ``phase``
        (``"local"``: time restarts at 0 in the segment, the default; ``"global"``)."""
        if not isinstance(segments, Sequence) or isinstance(segments, (str, bytes)) or not segments:
            raise ConfigError(f"{where}.segments must be a non-empty list of segments")
        allowed = {"kind", "amplitude", "period", "level", "duration", "phase"}
        starts, kinds, amps, periods, origins, offsets = [], [], [], [], [], []
        t = 0.0
        end = math.inf
        for n, seg in enumerate(segments):
            w = f"{where}.segments[{n}]"
            if not isinstance(seg, Mapping):
                raise ConfigError(f"{w} must be a mapping, got {seg!r}")
            unknown = sorted(set(seg) - allowed)
            if unknown:
                raise ConfigError(f"unknown key(s) {unknown} in {w}; allowed: {sorted(allowed)}")
            kind = seg.get("kind", "sine")
            if kind not in _KINDS:
                raise ConfigError(f"{w}.kind = {kind!r}; allowed: {sorted(_KINDS)}")
            amp = _num(seg.get("amplitude", 0.0), f"{w}.amplitude", 0.0, Z_LIMIT)
            period = _num(seg.get("period", 8.0), f"{w}.period", 1e-3, 1e6)
            level = _num(seg.get("level", 0.0), f"{w}.level", -Z_LIMIT, Z_LIMIT)
            if abs(level) + (amp if kind != "constant" else 0.0) > Z_LIMIT:
                raise ConfigError(f"{w}: |level| + amplitude exceeds the beam's {Z_LIMIT} m")
            phase = seg.get("phase", "local")
            if phase not in ("local", "global"):
                raise ConfigError(f"{w}.phase = {phase!r}; allowed 'local' or 'global'")
            last = n == len(segments) - 1
            default_dur = math.inf if last else (period if kind != "constant" else None)
            dur = seg.get("duration", default_dur)
            if dur is None:
                raise ConfigError(f"{w}.duration is required for a constant segment that is not the last")
            dur = _num(dur, f"{w}.duration", 1e-6, math.inf)
            starts.append(t)
            kinds.append(_KINDS[kind])
            amps.append(amp if kind != "constant" else 0.0)
            periods.append(period)
            origins.append(t if phase == "local" else 0.0)
            offsets.append(level)
            t += dur
            if last and math.isfinite(dur):
                end = t
        a = np.asarray
        return cls(a(starts), a(kinds), a(amps), a(periods), a(origins), a(offsets), end)


def segment_values(coefficients: NDArray, t: NDArray, after: NDArray | None = None) -> RefTriple:
    """The value and two derivatives at times ``t`` of the segments whose
    :attr:`SegmentReference.coefficients` are ``coefficients`` (shape ``(7,) + t.shape``, one
    column per time); zero where ``after`` is True::

        z = A_sine sin(w (t - t0)) + A_square sign(sin(w (t - t0))) + offset
        dz = A_sine w cos(w (t - t0)),   ddz = -A_sine w^2 sin(w (t - t0))
    """
    w, a_sine, a_square, aw, aww, origin, offset = coefficients
    phase = w * (t - origin)
    s = np.sin(phase)
    z = a_sine * s + a_square * np.sign(s) + offset
    dz = aw * np.cos(phase)
    ddz = aww * s
    if after is not None:
        z, dz, ddz = (np.where(after, 0.0, v) for v in (z, dz, ddz))
    return z, dz, ddz


def evaluate_references(refs: Sequence[Reference], t: NDArray) -> RefTriple:
    """Evaluate reference ``refs[r]`` at the times ``t[r]`` (shape ``(len(refs), m)``).

    The segment tables of the :class:`SegmentReference` rows are concatenated and evaluated in
    one batch (the same :func:`segment_values` as a single reference, so the numbers are
    identical); any other reference is called row by row.
    """
    t = np.asarray(t, dtype=float)
    out = tuple(np.empty(t.shape) for _ in range(3))
    seg = [r for r, ref in enumerate(refs) if isinstance(ref, SegmentReference)]
    if seg:
        tt = t[seg] if len(seg) < len(refs) else t
        idx = np.empty(tt.shape, dtype=np.intp)
        base = 0
        ends = np.empty((len(seg), 1))
        for a, r in enumerate(seg):
            ref = refs[r]
            # Index of the segment active at each time (the first one before it starts).
            i = np.searchsorted(ref.starts, tt[a], side="right")
            i -= 1
            np.maximum(i, 0, out=i)
            i += base
            idx[a] = i
            base += len(ref.starts)
            ends[a, 0] = ref.end
        coefs = np.concatenate([refs[r].coefficients for r in seg], axis=1)
        after = None
        if np.isfinite(ends).any() and tt.max() >= ends.min():
            after = tt >= ends
        values = segment_values(np.take(coefs, idx, axis=1), tt, after)
        for o, v in zip(out, values, strict=True):
            if len(seg) < len(refs):
                o[seg] = v
            else:
                o[...] = v
    for r, ref in enumerate(refs):
        if not isinstance(ref, SegmentReference):
            for o, v in zip(out, ref(t[r]), strict=True):
                o[r] = v
    return out


_FILL_CHUNK = 64  # rows per evaluation chunk of ReferenceGrid
_BIG = np.int64(2**62)


def _coefficients(kinds, amps, periods, origins, offsets) -> NDArray:
    """:attr:`SegmentReference.coefficients` of segments given by their arrays (any number)."""
    w = 2.0 * np.pi / periods
    sine = kinds == KIND_SINE
    return np.stack(
        [
            w,
            np.where(sine, amps, 0.0),
            np.where(kinds == KIND_SQUARE, amps, 0.0),
            np.where(sine, amps * w, 0.0),
            np.where(sine, -amps * w * w, 0.0),
            np.asarray(origins, dtype=float),
            np.asarray(offsets, dtype=float),
        ]
    )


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
    coefs = _coefficients(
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
    repeated over the samples where it is active (no per-sample search)."""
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
        self.dz = np.zeros((n, window))
        self.ddz = np.zeros((n, window))
        self.j0 = np.zeros(n, dtype=np.int64)  # sample at column 0 of each row
        self.limit = np.zeros(n, dtype=np.int64)  # columns of the current window evaluated
        self.column = 0  # aligned: the column of the last lookup of all rows
        self.refs: list[Reference | None] = [None] * n
        self._tables: list[tuple[NDArray, NDArray] | None] = [None] * n  # per SegmentReference row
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
            self._tables[r] = None
        for (r, _), table in zip(seg, tables, strict=True):
            self._tables[r] = table
        rows = np.asarray(rows, dtype=np.intp)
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
        refs = [self.refs[r] for r in rows]
        n = self.window - col if first is None else min(first, self.window - col)
        width = n + self.span
        tables = [self._tables[r] for r in rows]
        if all(table is not None for table in tables):
            # In chunks of rows, so that the temporaries stay in the cache.
            for a in range(0, len(rows), _FILL_CHUNK):
                b = a + _FILL_CHUNK
                z, dz, ddz = _segment_grid(tables[a:b], j0[a:b], width, n, self.dt)
                self._store_z(rows[a:b], z, col)
                self.dz[rows[a:b], col : col + n] = dz
                self.ddz[rows[a:b], col : col + n] = ddz
        else:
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


class CallableReference(Reference):
    """Wrap a user's callable ``t -> (z, dz, ddz)`` (scalar time, metres) as a :class:`Reference`."""

    def __init__(self, fn: Callable[[float], Sequence[float]]):
        self.fn = fn

    def __call__(self, t: ArrayLike) -> RefTriple:
        t = np.asarray(t, dtype=float)
        flat = t.reshape(-1)
        out = np.empty((3, flat.size))
        for i, ti in enumerate(flat):
            try:
                v = self.fn(float(ti))
                v = np.asarray(v, dtype=float).reshape(-1)
            except Exception as exc:  # noqa: BLE001 - report any user failure clearly
                raise ValueError(f"the reference callable failed at t = {ti}: {exc!r}") from exc
            if v.shape != (3,):
                raise ValueError(
                    f"the reference callable must return (z, dz, ddz); at t = {ti} it returned {v.tolist()}"
                )
            if not np.all(np.isfinite(v)):
                raise ValueError(
                    f"the reference callable returned a non-finite value at t = {ti}: {v.tolist()}"
                )
            out[:, i] = v
        return tuple(o.reshape(t.shape) for o in out)  # type: ignore[return-value]


def _num(value: Any, where: str, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where} must be a number, got {value!r}")
    v = float(value)
    if not (lo <= v <= hi) or math.isnan(v):
        raise ConfigError(f"{where} = {value!r} is out of range; allowed [{lo}, {hi}]")
    return v


def _single(kind: int, amplitude: float, period: float, level: float = 0.0) -> SegmentReference:
    a = np.asarray
    return SegmentReference(a([0.0]), a([kind]), a([amplitude]), a([period]), a([0.0]), a([level]))


def sine(amplitude: float = 0.075, period: float = 8.0) -> SegmentReference:
    """``amplitude * sin(2 pi t / period)`` (the course's sine: 0.075 m, 8 s)."""
    amplitude = _num(amplitude, "reference.amplitude", 0.0, Z_LIMIT)
    period = _num(period, "reference.period", 1e-3, 1e6)
    return _single(KIND_SINE, amplitude, period)


def square(amplitude: float = 0.05, period: float = 8.0) -> SegmentReference:
    """``amplitude * sign(sin(2 pi t / period))``, derivatives 0 (the course's: 0.05 m, 8 s)."""
    amplitude = _num(amplitude, "reference.amplitude", 0.0, Z_LIMIT)
    period = _num(period, "reference.period", 1e-3, 1e6)
    return _single(KIND_SQUARE, amplitude, period)


def constant(level: float = 0.0) -> SegmentReference:
    """A constant ``level`` in metres (the safety test: 0.19 m)."""
    level = _num(level, "reference.level", -Z_LIMIT, Z_LIMIT)
    return _single(KIND_CONSTANT, 0.0, 1.0, level)


def tester() -> SegmentReference:
    """The course's tester sweep: ten 9 s segments of decreasing amplitude, global phase."""
    segs = []
    for k in range(10):
        ratio = 1.0 - k / 10.0
        period = 6.0 + 4.0 * k / 10.0
        if round(10 * ratio) % 2 == 1:
            segs.append({"kind": "sine", "amplitude": 0.15 * ratio, "period": period})
        else:
            segs.append({"kind": "square", "amplitude": 0.10 * ratio, "period": period})
    for s in segs:
        s.update(duration=9.0, phase="global")
    return SegmentReference.from_segments(segs, "tester")


def random_segments(
    rng: np.random.Generator,
    duration: float = 90.0,
    sine_amplitude_max: float = 0.15,
    square_amplitude_max: float = 0.10,
    period_min: float = 6.0,
    period_max: float = 10.0,
) -> SegmentReference:
    """The course's evaluation generator: one-period segments covering at least ``duration`` s.

    Each segment is a sine (probability 1/2) of amplitude U[0, sine_amplitude_max] or a square of
    amplitude U[0, square_amplitude_max]; its period is U[period_min, period_max]; time restarts
    at 0 in each segment. Draws come from ``rng`` only.
    """
    return random_segments_batch(
        [rng], duration, sine_amplitude_max, square_amplitude_max, period_min, period_max
    )[0]


def random_segments_batch(
    rngs: Sequence[np.random.Generator],
    duration: float = 90.0,
    sine_amplitude_max: float = 0.15,
    square_amplitude_max: float = 0.10,
    period_min: float = 6.0,
    period_max: float = 10.0,
) -> list[SegmentReference]:
    """:func:`random_segments` for several generators at once (a vector env's resets): reference
    ``i`` is drawn from ``rngs[i]`` exactly as ``random_segments(rngs[i], ...)`` would draw it."""
    sine_amplitude_max = _num(sine_amplitude_max, "reference.sine_amplitude_max", 0.0, Z_LIMIT)
    square_amplitude_max = _num(square_amplitude_max, "reference.square_amplitude_max", 0.0, Z_LIMIT)
    period_min = _num(period_min, "reference.period_min", 1e-2, 1e6)
    period_max = _num(period_max, "reference.period_max", period_min, 1e6)
    if not duration > 0.0:
        raise ConfigError("random.segments must be a non-empty list of segments")
    # The draws are, per segment: U[0, 1) for the kind, then the amplitude and the period, each
    # ``low + (high - low) U[0, 1)`` (what Generator.uniform computes). They are taken as one
    # block from a copy of each generator's state; the generator then advances by exactly the
    # draws used, so the stream is that of the segment-by-segment loop and the arrays are those
    # from_segments would build from its segments.
    saved = [rng.bit_generator.state for rng in rngs]
    n = 3 * (int(duration / period_min) + 2)
    while True:
        u = np.stack([rng.random(n) for rng in rngs]).reshape(len(rngs), -1, 3)
        periods = period_min + (period_max - period_min) * u[:, :, 2]
        ends = np.cumsum(periods, axis=1)  # sequential sums, as t += period
        covered = ends >= duration
        if covered[:, -1].all():
            break
        for rng, state in zip(rngs, saved, strict=True):
            rng.bit_generator.state = state
        n *= 2
    counts = (np.argmax(covered, axis=1) + 1).tolist()
    is_sine = u[:, :, 0] < 0.5
    amps = 0.0 + (np.where(is_sine, sine_amplitude_max, square_amplitude_max) - 0.0) * u[:, :, 1]
    kinds = np.where(is_sine, KIND_SINE, KIND_SQUARE)
    starts = np.concatenate((np.zeros((len(rngs), 1)), ends[:, :-1]), axis=1)
    end = ends[np.arange(len(rngs)), np.asarray(counts) - 1].tolist()
    zeros = np.zeros(ends.shape[1])
    for block in (starts, kinds, amps, periods, zeros):
        block.setflags(write=False)
    out = []
    for r, (rng, state, m) in enumerate(zip(rngs, saved, counts, strict=True)):
        rng.bit_generator.state = state
        rng.random(3 * m)  # consume exactly the draws used
        st = starts[r, :m]
        # Local phase: each segment's time origin is its start. (The arrays are row views of
        # this batch's blocks, read-only.)
        out.append(SegmentReference(st, kinds[r, :m], amps[r, :m], periods[r, :m], st, zeros[:m], end[r]))
    return out


def make_references(
    spec: Any, rngs: Sequence[np.random.Generator], duration: float, params: Mapping[str, Any] | None = None
) -> list[Reference]:
    """:func:`make_reference` for several generators (a vector env's resets): the same references,
    a ``"random"`` one drawn for all of them in one batch."""
    name, named = spec, dict(params or {})
    if isinstance(spec, Mapping) and "segments" not in spec and spec.get("kind") == "random":
        named = {**{k: v for k, v in spec.items() if k != "kind"}, **named}
        name = "random"
    if isinstance(name, str) and name == "random":
        _check_named_params(name, named)
        return list(random_segments_batch(rngs, duration, **named))
    return [make_reference(spec, rng, duration, params) for rng in rngs]


def _check_named_params(spec: str, params: Mapping[str, Any]) -> None:
    unknown = sorted(set(params) - _PARAMS[spec])
    if unknown:
        raise ConfigError(
            f"unknown parameter(s) {unknown} for reference {spec!r}; allowed: {sorted(_PARAMS[spec])}"
        )


_PARAMS = {
    "sine": {"amplitude", "period"},
    "square": {"amplitude", "period"},
    "constant": {"level"},
    "tester": set(),
    "random": {"sine_amplitude_max", "square_amplitude_max", "period_min", "period_max"},
}


def validate_reference_spec(spec: Any, params: Mapping[str, Any] | None = None) -> None:
    """Check a reference spec without drawing anything (raise :class:`ConfigError` if bad)."""
    make_reference(spec, np.random.default_rng(0), 1.0, params)


def make_reference(
    spec: Any,
    rng: np.random.Generator,
    duration: float,
    params: Mapping[str, Any] | None = None,
) -> Reference:
    """Build a :class:`Reference` from a name, a mapping, a :class:`Reference` or a callable.

    Parameters
    ----------
    spec : str, Mapping, Reference or callable
        A name of :data:`REFERENCE_NAMES`; a mapping ``{"kind": NAME, **params}`` or
        ``{"segments": [...]}`` (a YAML scenario's form); a Reference; or ``t -> (z, dz, ddz)``.
    rng : numpy.random.Generator
        Source of randomness (the env's ``np_random``), used by ``"random"`` only.
    duration : float
        Time the reference must cover, s (``"random"`` draws segments until it is covered).
    params : Mapping, optional
        Keyword parameters for a named reference (``amplitude``, ``period``, ``level``, ...).
    """
    params = dict(params or {})
    if isinstance(spec, Reference):
        if params:
            raise ConfigError(f"reference parameters {sorted(params)} given with a Reference object")
        return spec
    if isinstance(spec, Mapping):
        spec = dict(spec)
        if "segments" in spec:
            extra = sorted(set(spec) - {"segments"})
            if extra or params:
                raise ConfigError(f"unknown key(s) {extra or sorted(params)} beside reference.segments")
            return SegmentReference.from_segments(spec["segments"])
        if "kind" not in spec:
            raise ConfigError(
                f"a reference mapping needs 'kind' (one of {list(REFERENCE_NAMES)}) or 'segments'"
            )
        name = spec.pop("kind")
        return make_reference(name, rng, duration, {**spec, **params})
    if isinstance(spec, str):
        if spec not in _PARAMS:
            raise ConfigError(
                f"unknown reference {spec!r}; known: {list(REFERENCE_NAMES)}, "
                "a mapping with 'segments', or a callable t -> (z, dz, ddz)"
            )
        _check_named_params(spec, params)
        if spec == "sine":
            return sine(**params)
        if spec == "square":
            return square(**params)
        if spec == "constant":
            return constant(**params)
        if spec == "tester":
            return tester()
        return random_segments(rng, duration, **params)
    if callable(spec):
        if params:
            raise ConfigError(f"reference parameters {sorted(params)} given with a callable")
        return CallableReference(spec)
    raise ConfigError(
        f"reference must be a name {list(REFERENCE_NAMES)}, a mapping or a callable, got {spec!r}"
    )
