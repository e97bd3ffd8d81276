"""The one way this project compiles NumPy code: ``njit`` with an on-disk cache and exact float math.

Every compiled kernel (the simulation core, the safety filter's inner loops) is decorated with
:func:`njit` from here, so all of them share the same options:

- ``cache=True``: the machine code is written next to the module (``__pycache__``, or numba's
  per-user cache folder when that is read-only) on the first call and loaded by later processes,
  so only the first process after an install or an edit pays the compile.
- ``fastmath=False`` (numba's default, stated here): no reassociation and no fused multiply-add
  contraction, so a compiled kernel gives the same bits as the NumPy code it is checked against
  (the tests compare them to 1e-12; on the machine of ``docs/benchmark.md`` they are equal).
- ``nogil=True``: a kernel releases the GIL (harmless for one thread; lets threaded callers overlap).

A model function written once for NumPy (floats or arrays) is made callable from the kernels with
:func:`jitable` (numba's ``register_jitable``): Python calls still run the plain function, and a
compiled kernel that calls it compiles the same source. That is how the kernels share the model
instead of copying it. A helper that must branch (a sign, a maximum, a choice) is written for
floats and arrays in Python and given its float body for kernels with :func:`scalar_overload`.
numba's cache notices a change of the kernel's own file only, so a module
with kernels calls :func:`refresh_caches` with the files they compile from.

Setting the environment variable ``NUMBA_DISABLE_JIT=1`` (numba's own switch) runs every kernel as
plain Python, which is how a kernel is stepped through in a debugger.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import numba
from numba.extending import overload, register_jitable

__all__ = ["JIT_OPTIONS", "jitable", "njit", "refresh_caches", "scalar_overload"]

F = TypeVar("F", bound=Callable[..., Any])

JIT_OPTIONS: dict[str, bool] = {"cache": True, "fastmath": False, "nogil": True}


def njit(func: F | None = None, **options: Any) -> Any:
    """Compile ``func`` with numba's ``njit`` and this project's options (``options`` override them).

    Usable bare (``@njit``) or with arguments (``@njit(inline="always")``).
    """
    merged = {**JIT_OPTIONS, **options}
    if func is None:
        return numba.njit(**merged)
    return numba.njit(**merged)(func)


def jitable(func: F | None = None, **options: Any) -> Any:
    """Let compiled kernels call ``func`` (compiled from its source); Python calls are unchanged.

    Usable bare (``@jitable``) or with numba's options (``@jitable(inline="always")``: the
    function's code is inlined into every kernel calling it, for the small functions of the
    per-env inner loops)."""
    if func is None:
        return lambda f: jitable(f, **options)
    if options:
        register_jitable(**options)(func)
    else:
        register_jitable(func)
    return func


def refresh_caches(kernels: Iterable[Any], sources: Iterable[str | Path]) -> None:
    """Drop the cached machine code of ``kernels`` (numba dispatchers) if any file of ``sources``
    changed since it was cached: numba checks the kernel's own file only, not the files of the
    model functions compiled into it. The files' digest is kept beside each kernel's cache index."""
    digest = hashlib.sha256()
    for source in sources:
        digest.update(Path(source).read_bytes())
    stamp = digest.hexdigest()
    for kernel in kernels:
        cache = getattr(kernel, "_cache", None)
        path = getattr(cache, "_cache_path", None)
        if path is None:  # no cache (NUMBA_DISABLE_JIT, or caching off)
            continue
        func = kernel.py_func
        marker = Path(path) / f"{func.__module__}.{func.__qualname__}.sources"
        try:
            current = marker.read_text()
        except OSError:
            current = None
        if current != stamp:
            cache.flush()
            try:
                marker.parent.mkdir(parents=True, exist_ok=True)
                marker.write_text(stamp)
            except OSError:
                pass  # a read-only cache folder: numba then compiles in memory


def scalar_overload(func: Callable[..., Any], scalar: Callable[..., Any]) -> None:
    """Compile ``scalar`` wherever a kernel calls ``func``: ``func`` is an elementwise helper that
    Python calls with floats or arrays (it dispatches itself), ``scalar`` its float-only body
    (the same formula) for compiled code."""
    overload(func, jit_options={"fastmath": False}, strict=False)(lambda *args: scalar)
