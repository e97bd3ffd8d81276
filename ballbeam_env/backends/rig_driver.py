"""The interface every rig driver implements: sample the sensors, write the motor voltage."""

from __future__ import annotations

import abc
from typing import Any

from numpy.typing import NDArray

from ballbeam_env.backends.rig_errors import DriverError

__all__ = ["RigDriver"]


class RigDriver(abc.ABC):
    """The I/O of one rig: sample the two sensors, write the motor voltage.

    Drivers hold no timing and no safety logic (that is
    :class:`~ballbeam_env.backends.rig.RigBackend`'s); they convert units, talk to the hardware
    and raise :class:`~ballbeam_env.backends.rig_errors.DriverError` subclasses on failure.
    """

    name: str = "driver"
    can_set_state: bool = False  # True for the emulator: reset may put it in any state
    z_no_contact: float | None = (
        None  # the ball position the sensor reports without a ball (None: it can tell)
    )

    @abc.abstractmethod
    def open(self) -> None:
        """Connect to the rig (idempotent)."""

    @abc.abstractmethod
    def read(self) -> tuple[float, float]:
        """Sample the sensors now: ``(z, theta)`` in m and rad."""

    @abc.abstractmethod
    def write(self, u: float) -> None:
        """Command the motor voltage ``u`` (V, already limited)."""

    def start_run(self) -> None:  # noqa: B027 - optional hook, a no-op by default
        """A run starts: arm the rig's own watchdog (called by ``reset()`` before its first write)."""

    def end_run(self) -> None:  # noqa: B027 - optional hook, a no-op by default
        """A run ended and 0 V was written: disarm the rig's watchdog (idempotent, best effort)."""

    def set_state(self, x: NDArray) -> tuple[float, float]:
        """Put the rig in the state ``x`` and return its measurement (emulator only)."""
        raise DriverError(f"the {self.name} rig cannot be put in a given state")

    def describe(self) -> dict[str, Any]:
        """What to record about the rig in the run's log header."""
        return {"driver": self.name}

    @abc.abstractmethod
    def close(self) -> None:
        """Release the connection (idempotent; the backend has written 0 V before)."""
