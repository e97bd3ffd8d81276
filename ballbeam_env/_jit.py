"""The one way this project compiles NumPy code: ``njit`` with an on-disk cache and exact float math.

Every compiled kernel (the simulation core, the safety filter's inner loops) is decorated with
:func:`njit` from here, so all of them share the same options:

- ``cache=True``: the machine code is written next to the module (``__pycache__``) on the first
  call and loaded by later processes, so only the first process after an install pays the compile.
- ``fastmath=False`` (numba's default, stated here): no reassociation, no fused multiply-add
  contraction beyond what NumPy does, so a compiled kernel gives the same bits as the NumPy code it
  is checked against (the tests compare them to 1e-12).
- ``nogil=True``: a kernel releases the GIL (harmless for one thread; lets threaded callers overlap).

Setting the environment variable ``NUMBA_DISABLE_JIT=1`` (numba's own switch) runs every kernel as
plain Python, which is how a kernel is stepped through in a debugger.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numba

__all__ = ["JIT_OPTIONS", "njit"]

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
