"""The shared compile helper: numba's njit with the project's options (cache on, fastmath off)."""

from __future__ import annotations

import numpy as np

from ballbeam_env._jit import JIT_OPTIONS, njit


def _poly(x):
    return np.sin(x) * 0.1 + x * x * 1e-3 - np.cos(3.0 * x)


def test_options_keep_float_math_exact_and_cache_on():
    assert JIT_OPTIONS["cache"] is True
    assert JIT_OPTIONS["fastmath"] is False


def test_compiled_function_gives_numpy_bits():
    x = np.linspace(-7.0, 7.0, 1001)
    compiled = njit(_poly)
    np.testing.assert_array_equal(compiled(x), _poly(x))
    with_args = njit(cache=False)(_poly)
    np.testing.assert_array_equal(with_args(x), _poly(x))
