"""The check of an agent's action: a finite voltage of the expected shape, or :class:`ActionError`.

The safety filter checks the nominal action of the agent it wraps with :func:`check_action`; an
evaluation that runs an agent without the filter calls the same function, so that a NaN, an
infinity, ``None``, a string or a wrongly shaped action ends the run with the same error whether
the filter is on or off. The filter never turns such an action into a voltage.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["ActionError", "check_action", "expected_action_shape"]


class ActionError(ValueError):
    """An agent's action is not a finite voltage of the expected shape.

    The message names the agent, the value and the expected shape, and does not depend on the
    step (the caller records the step). ``value`` holds the offending action as returned and
    ``expected`` the expected shape.
    """

    def __init__(self, message: str, value: Any = None, expected: tuple[int, ...] = ()):
        super().__init__(message)
        self.value = value
        self.expected = expected


def expected_action_shape(obs_shape: tuple[int, ...]) -> tuple[int, ...]:
    """The action shape for an observation of shape ``(d,)`` (``(1,)``) or ``(n, d)`` (``(n, 1)``)."""
    return (1,) if len(obs_shape) == 1 else (obs_shape[0], 1)


def _describe(action: Any) -> str:
    text = repr(action)
    if len(text) > 120:
        text = text[:117] + "..."
    shape = getattr(action, "shape", None)
    return text if shape is None else f"{text} (shape {tuple(shape)})"


def check_action(
    action: Any, n_envs: int | None, who: str = "agent", skip: Any = None
) -> NDArray[np.float64]:
    """The voltages of ``action`` as a float array of shape ``(n,)``, or :class:`ActionError`.

    Parameters
    ----------
    action : array_like
        What the agent's ``predict`` returned as its action.
    n_envs : int or None
        ``None`` for one observation of shape ``(d,)``: the action must hold one number (shape
        ``(1,)``, ``()`` or ``(1, 1)``). ``n`` for a batch of ``n`` observations: shape ``(n, 1)``
        or ``(n,)``.
    who : str
        The agent's name, for the message.
    skip : bool or bool array of shape (n,), optional
        Entries whose value is not used (the filter ignores the nominal action when the state
        estimate is not finite): a non-finite value there is returned as 0.0 instead of raising.

    Raises
    ------
    ActionError
        ``None``, a non-numeric value (strings, booleans, objects), a NaN or infinite entry, or a
        shape other than the above. The message names ``who``, the value and the expected shape.
    """
    expected = (1,) if n_envs is None else (n_envs, 1)
    n = 1 if n_envs is None else n_envs

    def fail(why: str) -> ActionError:
        return ActionError(
            f"{who}: the action must be a finite voltage of shape {expected}; got {why}: {_describe(action)}",
            action,
            expected,
        )

    if action is None:
        raise fail("None")
    if type(action) is np.ndarray and action.dtype.kind == "f":
        a = action
    else:
        try:
            a = np.asarray(action)
        except (TypeError, ValueError):
            raise fail("a value that is not an array of numbers") from None
        if a.dtype.kind not in "fiu":
            raise fail(f"a non-numeric value (dtype {a.dtype})")
    if (
        a.size != n
        or a.ndim > 2
        or (a.ndim == 2 and a.shape != (n, 1))
        or (n_envs is not None and a.ndim == 0)
    ):
        raise fail(f"shape {a.shape}")
    u = a.astype(float).reshape(n)
    bad = ~np.isfinite(u)
    if bad.any():
        if skip is not None:
            bad &= ~np.broadcast_to(np.asarray(skip, dtype=bool), (n,))
            u = np.where(np.isfinite(u), u, 0.0)
        if bad.any():
            raise fail("a non-finite value")
    return u
