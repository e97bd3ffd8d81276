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
import numbers
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ballbeam_env._jit import njit
from ballbeam_env.params import ConfigError
from ballbeam_env.validation import check_keys

__all__ = [
    "REFERENCE_NAMES",
    "Reference",
    "SegmentReference",
    "segment_values",
    "evaluate_references",
    "segment_coefficients",
    "reference_is_random",
    "random_segment_bound",
    "CallableReference",
    "sine",
    "square",
    "constant",
    "tester",
    "random_segments",
    "make_reference",
    "make_references",
    "random_segments_batch",
    "random_segment_draws",
    "random_limits",
    "random_spec_limits",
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
        return segment_coefficients(
            self.kinds, self.amplitudes, self.periods, self.phase_origins, self.offsets
        )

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
            check_keys(w, seg, allowed)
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


def segment_coefficients(kinds, amps, periods, origins, offsets) -> NDArray:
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
                raise ConfigError(f"the reference callable failed at t = {ti}: {exc!r}") from exc
            if v.shape != (3,):
                raise ConfigError(
                    f"the reference callable must return (z, dz, ddz); at t = {ti} it returned {v.tolist()}"
                )
            if not np.all(np.isfinite(v)):
                raise ConfigError(
                    f"the reference callable returned a non-finite value at t = {ti}: {v.tolist()}"
                )
            if abs(v[0]) > Z_LIMIT:
                raise ConfigError(
                    f"the reference callable asked for z = {v[0]!r} m at t = {ti}: outside the beam; "
                    f"allowed |z| <= {Z_LIMIT} m"
                )
            out[:, i] = v
        return tuple(o.reshape(t.shape) for o in out)  # type: ignore[return-value]


def _num(value: Any, where: str, lo: float, hi: float) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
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
    sine_amplitude_max, square_amplitude_max, period_min, period_max = random_limits(
        sine_amplitude_max, square_amplitude_max, period_min, period_max
    )
    u, counts = random_segment_draws(rngs, duration, period_min, period_max)
    periods = period_min + (period_max - period_min) * u[:, :, 2]
    ends = np.cumsum(periods, axis=1)  # sequential sums, as t += period
    is_sine = u[:, :, 0] < 0.5
    amps = 0.0 + (np.where(is_sine, sine_amplitude_max, square_amplitude_max) - 0.0) * u[:, :, 1]
    kinds = np.where(is_sine, KIND_SINE, KIND_SQUARE)
    starts = np.concatenate((np.zeros((len(rngs), 1)), ends[:, :-1]), axis=1)
    end = ends[np.arange(len(rngs)), np.asarray(counts) - 1].tolist()
    zeros = np.zeros(ends.shape[1])
    for block in (starts, kinds, amps, periods, zeros):
        block.setflags(write=False)
    out = []
    for r, m in enumerate(counts):
        st = starts[r, :m]
        # Local phase: each segment's time origin is its start. (The arrays are row views of
        # this batch's blocks, read-only.)
        out.append(SegmentReference(st, kinds[r, :m], amps[r, :m], periods[r, :m], st, zeros[:m], end[r]))
    return out


def random_limits(
    sine_amplitude_max: Any = 0.15,
    square_amplitude_max: Any = 0.10,
    period_min: Any = 6.0,
    period_max: Any = 10.0,
) -> tuple[float, float, float, float]:
    """The parameters of the course's random generator, checked (:class:`ConfigError` naming the
    one out of range) and as floats."""
    sine_amplitude_max = _num(sine_amplitude_max, "reference.sine_amplitude_max", 0.0, Z_LIMIT)
    square_amplitude_max = _num(square_amplitude_max, "reference.square_amplitude_max", 0.0, Z_LIMIT)
    period_min = _num(period_min, "reference.period_min", 1e-2, 1e6)
    period_max = _num(period_max, "reference.period_max", period_min, 1e6)
    return sine_amplitude_max, square_amplitude_max, period_min, period_max


def random_segment_draws(
    rngs: Sequence[np.random.Generator], duration: float, period_min: float, period_max: float
) -> tuple[NDArray, NDArray]:
    """The uniform draws of the course's random references, one per generator, without building
    them: ``u`` of shape ``(len(rngs), S, 3)`` (per segment: the kind, the amplitude and the
    period draw; rows padded past their segments) and ``counts`` (segments per reference).

    Per segment the generator gives U[0, 1) for the kind, then the amplitude and the period, each
    ``low + (high - low) U[0, 1)`` (what Generator.uniform computes); segments are drawn until the
    periods cover ``duration``. The draws are taken as one block from a copy of each generator's
    state; the generator then advances by exactly the draws used, so its stream is that of the
    segment-by-segment loop.
    """
    if not duration > 0.0:
        raise ConfigError("random.segments must be a non-empty list of segments")
    n = 3 * (int(duration / period_min) + 2)
    while True:
        saved, blocks = [], []
        for rng in rngs:
            saved.append(rng.bit_generator.state)
            blocks.append(rng.random(n))
        u = np.stack(blocks).reshape(len(rngs), -1, 3)
        counts = _segment_counts(u, duration, period_min, period_max)
        if counts.all():
            break
        for rng, state in zip(rngs, saved, strict=True):
            rng.bit_generator.state = state
        n *= 2
    for rng, state, m in zip(rngs, saved, counts.tolist(), strict=True):
        rng.bit_generator.state = state
        rng.random(3 * m)  # consume exactly the draws used
    return u, counts


@njit
def _segment_counts(u, duration, period_min, period_max):
    """How many segments of the draws ``u`` (per reference, per segment: kind, amplitude,
    period) the first cover ``duration``: the periods ``low + (high - low) U`` summed in order,
    as ``t += period`` (and NumPy's ``cumsum``); 0 where all of them do not."""
    counts = np.zeros(u.shape[0], dtype=np.int64)
    for r in range(u.shape[0]):
        t = 0.0
        for s in range(u.shape[1]):
            t = t + (period_min + (period_max - period_min) * u[r, s, 2])
            if t >= duration:
                counts[r] = s + 1
                break
    return counts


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


def random_spec_limits(spec: Any, params: Mapping[str, Any] | None = None) -> tuple[float, ...] | None:
    """The checked parameters (:func:`random_limits`) of a ``"random"`` reference ``spec`` as
    :func:`make_references` reads them; None for any other reference."""
    named = dict(params or {})
    if isinstance(spec, Mapping) and "segments" not in spec and spec.get("kind") == "random":
        named = {**{k: v for k, v in spec.items() if k != "kind"}, **named}
        spec = "random"
    if not (isinstance(spec, str) and spec == "random"):
        return None
    _check_named_params(spec, named)
    return random_limits(**named)


def _check_named_params(spec: str, params: Mapping[str, Any]) -> None:
    check_keys(f"the parameters of reference {spec!r}", params, _PARAMS[spec])


_PARAMS = {
    "sine": {"amplitude", "period"},
    "square": {"amplitude", "period"},
    "constant": {"level"},
    "tester": set(),
    "random": {"sine_amplitude_max", "square_amplitude_max", "period_min", "period_max"},
}


def reference_is_random(spec: Any) -> bool:
    """True if the reference ``spec`` is drawn from the env's ``np_random`` at each reset (the
    ``"random"`` generator); every other reference is the same function in every episode."""
    if isinstance(spec, str):
        return spec == "random"
    if isinstance(spec, Mapping) or hasattr(spec, "keys"):
        return spec.get("kind") == "random"
    return False


def random_segment_bound(spec: Any, params: Mapping[str, Any] | None, duration: float) -> int | None:
    """At most how many segments a ``"random"`` reference ``spec`` draws to cover ``duration``
    s (``duration / period_min + 2``); None for any other reference (nothing drawn)."""
    if not reference_is_random(spec):
        return None
    named = {**(dict(spec) if isinstance(spec, Mapping) else {}), **dict(params or {})}
    period_min = named.get("period_min", 6.0)
    if isinstance(period_min, bool) or not isinstance(period_min, (int, float, np.integer, np.floating)):
        return None  # (rejected with its own message when the reference is built)
    return int(duration / max(float(period_min), 1e-2)) + 2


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
