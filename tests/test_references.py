"""Every reference's values and derivatives, and bad reference specs."""

import math

import numpy as np
import pytest

from ballbeam_env import references
from ballbeam_env.params import ConfigError
from ballbeam_env.references import (
    CallableReference,
    SegmentReference,
    make_reference,
    random_segments,
)

RNG = np.random.default_rng(0)
T = np.linspace(0.0, 30.0, 3001)


def _numeric_derivative(ref, t, h=1e-6):
    return (ref(t + h)[0] - ref(t - h)[0]) / (2 * h)


def test_sine_values_and_derivatives():
    ref = make_reference("sine", RNG, 90.0)
    z, dz, ddz = ref(T)
    w = 2 * math.pi / 8
    np.testing.assert_allclose(z, 0.075 * np.sin(w * T), atol=1e-15)
    np.testing.assert_allclose(dz, 0.075 * w * np.cos(w * T), atol=1e-15)
    np.testing.assert_allclose(ddz, -0.075 * w * w * np.sin(w * T), atol=1e-15)
    np.testing.assert_allclose(_numeric_derivative(ref, T), dz, atol=1e-8)


def test_sine_parameters():
    ref = make_reference("sine", RNG, 90.0, {"amplitude": 0.1, "period": 5.0})
    assert ref(1.25)[0] == pytest.approx(0.1)


def test_square_values_and_zero_derivatives():
    z, dz, ddz = make_reference("square", RNG, 90.0)(T)
    np.testing.assert_allclose(z, 0.05 * np.sign(np.sin(2 * math.pi * T / 8)), atol=1e-15)
    assert not dz.any() and not ddz.any()
    assert make_reference("square", RNG, 90.0)(0.0)[0] == 0.0  # sign(sin 0) = 0, as the course


def test_constant():
    z, dz, ddz = make_reference("constant", RNG, 90.0, {"level": 0.19})(T)
    assert np.all(z == 0.19) and not dz.any() and not ddz.any()


def test_tester_segments_follow_the_course_rule():
    ref = references.tester()
    for k in range(10):
        ratio = 1 - k / 10
        period = 6 + 4 * k / 10
        t = 9 * k + np.linspace(0.05, 8.95, 50)
        z, dz, _ = ref(t)
        if round(10 * ratio) % 2 == 1:
            np.testing.assert_allclose(z, 0.15 * ratio * np.sin(2 * math.pi * t / period), atol=1e-14)
            np.testing.assert_allclose(dz, _numeric_derivative(ref, t), atol=1e-7)
        else:
            np.testing.assert_allclose(
                z, 0.10 * ratio * np.sign(np.sin(2 * math.pi * t / period)), atol=1e-14
            )
    assert ref(95.0)[0] == 0.0  # after the ten segments


def test_random_is_the_course_generator():
    rng = np.random.default_rng(123)
    refs = [random_segments(rng, 90.0) for _ in range(200)]
    kinds = np.concatenate([r.kinds for r in refs])
    amps = np.concatenate([r.amplitudes for r in refs])
    periods = np.concatenate([r.periods for r in refs])
    assert 0.45 < np.mean(kinds == 1) < 0.55  # sine w.p. 1/2
    assert np.all((periods >= 6) & (periods <= 10))
    assert amps[kinds == 1].max() <= 0.15 and amps[kinds == 2].max() <= 0.10
    assert amps[kinds == 1].max() > 0.14 and amps[kinds == 2].max() > 0.09
    for r in refs[:20]:
        assert r.end >= 90.0
        # Time restarts at 0 in each segment: every segment starts at 0 and lasts one period.
        np.testing.assert_allclose(r(r.starts)[0], 0.0, atol=1e-15)
        np.testing.assert_allclose(np.diff(np.append(r.starts, r.end)), r.periods)


def test_random_is_seeded():
    a = make_reference("random", np.random.default_rng(5), 90.0)
    b = make_reference("random", np.random.default_rng(5), 90.0)
    c = make_reference("random", np.random.default_rng(6), 90.0)
    np.testing.assert_array_equal(a(T)[0], b(T)[0])
    assert not np.array_equal(a(T)[0], c(T)[0])


def test_segments_mapping_from_yaml():
    spec = {
        "segments": [
            {"kind": "sine", "amplitude": 0.1, "period": 6},
            {"kind": "constant", "level": 0.05, "duration": 2},
            {"kind": "square", "amplitude": 0.04, "period": 8, "duration": 4},
        ]
    }
    ref = make_reference(spec, RNG, 20.0)
    assert isinstance(ref, SegmentReference)
    assert ref(1.5)[0] == pytest.approx(0.1)
    assert ref(7.0)[0] == pytest.approx(0.05)
    assert ref(9.0)[0] == pytest.approx(0.04)  # local time 1 s of the square
    assert ref(13.0)[0] == 0.0  # after the end
    assert make_reference({"kind": "sine", "amplitude": 0.02}, RNG, 9.0)(2.0)[0] == pytest.approx(0.02)


def test_callable_reference():
    ref = make_reference(lambda t: (0.01 * t, 0.01, 0.0), RNG, 10.0)
    assert isinstance(ref, CallableReference)
    z, dz, ddz = ref(np.array([1.0, 2.0]))
    np.testing.assert_allclose(z, [0.01, 0.02])
    with pytest.raises(ValueError, match=r"\(z, dz, ddz\)"):
        make_reference(lambda t: 0.1, RNG, 10.0)(1.0)
    with pytest.raises(ValueError, match="non-finite"):
        make_reference(lambda t: (float("nan"), 0, 0), RNG, 10.0)(1.0)


@pytest.mark.parametrize(
    "spec, params, match",
    [
        ("sinus", {}, "unknown reference 'sinus'"),
        ("sine", {"amplitude": 0.5}, r"amplitude = 0.5 is out of range; allowed \[0.0, 0.25\]"),
        ("sine", {"period": -1}, "period = -1 is out of range"),
        ("sine", {"level": 0.1}, r"unknown key\(s\) \['level'\] in the parameters of reference 'sine'"),
        ("constant", {"level": 0.3}, "level = 0.3 is out of range"),
        ({"segments": [{"kind": "triangle"}]}, {}, "kind = 'triangle'"),
        ({"segments": [{"kind": "sine", "amp": 1}]}, {}, r"unknown key\(s\) \['amp'\]"),
        ({"segments": []}, {}, "non-empty list"),
        ({"amplitude": 0.1}, {}, "needs 'kind'"),
        (42, {}, "reference must be"),
        ("random", {"period_min": 0}, "period_min = 0 is out of range"),
    ],
)
def test_bad_reference_specs(spec, params, match):
    with pytest.raises(ConfigError, match=match):
        make_reference(spec, RNG, 90.0, params)
