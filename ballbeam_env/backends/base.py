"""The backend interface the env drives (the simulated plant or a real rig)."""

from __future__ import annotations

import abc
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["Backend", "BackendError"]


class BackendError(RuntimeError):
    """A backend cannot go on (a rig stopped answering, sent a malformed frame, left its limits)."""


class Backend(abc.ABC):
    """A plant the env can reset, measure and drive, one control interval at a time.

    Attributes
    ----------
    name : str
        ``"sim"`` or ``"rig"``; stored in leaderboards.
    provides_state : bool
        True if :attr:`state` is the true state (the simulator); False on a rig, where the env
        scores the measured ball position and ``info["state"]`` is absent.
    """

    name: str = "backend"
    provides_state: bool = False

    @abc.abstractmethod
    def reset(self, x0: NDArray, rng: np.random.Generator) -> NDArray:
        """Bring the plant to the start pose ``x0``; return the first measurement ``[z, theta]``."""

    @abc.abstractmethod
    def apply(self, u: float) -> NDArray:
        """Apply the (saturated) voltage ``u`` over one control interval; return the measurement
        ``[z, theta]`` at the end of it."""

    @property
    def state(self) -> NDArray | None:
        """The true state ``[z, dz, theta, dtheta]`` if known, else None."""
        return None

    def info(self) -> dict[str, Any]:
        """Extra per-step diagnostics merged into the env's ``info`` (e.g. deadline misses)."""
        return {}

    def close(self) -> None:  # noqa: B027 - optional hook, a no-op by default
        """Release the plant (a rig: command 0 V). Safe to call more than once."""
