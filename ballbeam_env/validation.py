"""The one validator of configuration values: numbers, integers and flags, with the key and range.

Every dataclass of parameters and every config reader checks its values with these functions, so a
bad value reads the same everywhere::

    plant.L = -1 is out of range; allowed (0.0, 10.0]
    ppo.n_steps must be an integer, got str 'many'

``owner`` names the section (``"plant"``, ``"ppo"``; empty for a top-level key), ``name`` the key.
NaN is never a number here; infinities pass only where the range includes them.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

__all__ = ["ConfigError", "check_bool", "check_int", "check_keys", "check_number", "check_vector", "key_name"]


class ConfigError(ValueError):
    """A configuration key is unknown, of the wrong type or out of its allowed range."""


def key_name(owner: str, name: str) -> str:
    """``owner.name``, or ``name`` alone when there is no owner."""
    return f"{owner}.{name}" if owner else name


def _interval(lo: float, hi: float, lo_open: bool, hi_open: bool) -> str:
    return f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"


def check_keys(
    where: str, data: Iterable[Any], allowed: Iterable[Any], error: type[Exception] = ConfigError
) -> None:
    """Raise ``error`` naming ``where``, the unknown keys of ``data`` and the allowed ones, if any.

    Every reader of a mapping rejects unknown keys with this one message::

        unknown key(s) ['Kk'] in plant; allowed: ['K', 'L', ...]
    """
    allowed = set(allowed)
    unknown = sorted((k for k in data if k not in allowed), key=str)
    if unknown:
        raise error(f"unknown key(s) {unknown} in {where}; allowed: {sorted(allowed, key=str)}")


def check_number(
    owner: str,
    name: str,
    value: Any,
    lo: float = -math.inf,
    hi: float = math.inf,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> float:
    """``value`` as a float, or :class:`ConfigError` naming the key and the allowed interval.

    Parameters
    ----------
    owner, name : str
        The section and the key, for the message.
    value : Any
        An ``int`` or ``float`` (not ``bool``, not NaN).
    lo, hi : float
        The allowed interval, closed unless ``lo_open`` / ``hi_open``.
    """
    key = key_name(owner, name)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):  # (NumPy scalars too)
        raise ConfigError(f"{key} must be a number, got {type(value).__name__} {value!r}")
    v = float(value)
    if math.isnan(v):
        raise ConfigError(f"{key} must be a number, got NaN")
    if (v <= lo if lo_open else v < lo) or (v >= hi if hi_open else v > hi):
        raise ConfigError(f"{key} = {value!r} is out of range; allowed {_interval(lo, hi, lo_open, hi_open)}")
    return v


def check_int(owner: str, name: str, value: Any, lo: int, hi: int) -> int:
    """``value`` as an int in ``[lo, hi]``, or :class:`ConfigError` naming the key and the range."""
    key = key_name(owner, name)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):  # (NumPy's too)
        raise ConfigError(f"{key} must be an integer, got {type(value).__name__} {value!r}")
    if not lo <= value <= hi:
        raise ConfigError(f"{key} = {value!r} is out of range; allowed integers in [{lo}, {hi}]")
    return int(value)


def check_bool(owner: str, name: str, value: Any) -> bool:
    """``value`` if it is ``True`` or ``False``, else :class:`ConfigError` naming the key."""
    if not isinstance(value, bool):
        raise ConfigError(
            f"{key_name(owner, name)} must be true or false, got {type(value).__name__} {value!r}"
        )
    return value


def check_vector(
    owner: str, name: str, value: Any, n: int, lo: float = -math.inf, hi: float = math.inf, **kw: bool
) -> tuple[float, ...]:
    """A tuple of ``n`` numbers, each checked by :func:`check_number` as ``name[i]``."""
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise ConfigError(f"{key_name(owner, name)} must be a list of {n} numbers, got {value!r}")
    if len(value) != n:
        raise ConfigError(f"{key_name(owner, name)} must have {n} entries, got {len(value)}")
    return tuple(check_number(owner, f"{name}[{i}]", v, lo, hi, **kw) for i, v in enumerate(value))
