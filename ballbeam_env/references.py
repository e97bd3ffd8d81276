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
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ballbeam_env.params import ConfigError

__all__ = [
    "REFERENCE_NAMES",
    "Reference",
    "SegmentReference",
    "CallableReference",
    "sine",
    "square",
    "constant",
    "tester",
    "random_segments",
    "make_reference",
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
        kind = self.kinds[i]
        amp = self.amplitudes[i]
        w = 2.0 * np.pi / self.periods[i]
        phase = w * (t - self.phase_origins[i])
        s = np.sin(phase)
        is_sine = kind == KIND_SINE
        z = np.where(is_sine, amp * s, np.where(kind == KIND_SQUARE, amp * np.sign(s), 0.0))
        z = z + self.offsets[i]
        dz = np.where(is_sine, amp * w * np.cos(phase), 0.0)
        ddz = np.where(is_sine, -amp * w * w * s, 0.0)
        if math.isfinite(self.end):
            after = t >= self.end
            z, dz, ddz = (np.where(after, 0.0, v) for v in (z, dz, ddz))
        return z, dz, ddz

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
    sine_amplitude_max = _num(sine_amplitude_max, "reference.sine_amplitude_max", 0.0, Z_LIMIT)
    square_amplitude_max = _num(square_amplitude_max, "reference.square_amplitude_max", 0.0, Z_LIMIT)
    period_min = _num(period_min, "reference.period_min", 1e-2, 1e6)
    period_max = _num(period_max, "reference.period_max", period_min, 1e6)
    segs: list[dict[str, Any]] = []
    t = 0.0
    while t < duration:
        is_sine = rng.random() < 0.5
        amp = rng.uniform(0.0, sine_amplitude_max if is_sine else square_amplitude_max)
        period = rng.uniform(period_min, period_max)
        segs.append(
            {"kind": "sine" if is_sine else "square", "amplitude": amp, "period": period, "duration": period}
        )
        t += period
    return SegmentReference.from_segments(segs, "random")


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
        unknown = sorted(set(params) - _PARAMS[spec])
        if unknown:
            raise ConfigError(
                f"unknown parameter(s) {unknown} for reference {spec!r}; allowed: {sorted(_PARAMS[spec])}"
            )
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
