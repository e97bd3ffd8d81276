"""The errors of the rig backend and its drivers, all :class:`~ballbeam_env.backends.base.BackendError`."""

from __future__ import annotations

from ballbeam_env.backends.base import BackendError

__all__ = [
    "DriverError",
    "RigTimeout",
    "LinkLost",
    "FrameError",
    "RigStopped",
    "RigInterrupted",
    "SignalStop",
    "stop_error",
]


class DriverError(BackendError):
    """A rig driver cannot talk to its rig."""


class RigTimeout(DriverError):
    """The rig did not answer in time."""


class LinkLost(DriverError):
    """The link to the rig is gone (socket closed, cable pulled, device vanished)."""


class FrameError(DriverError):
    """The rig sent a malformed frame or an unexpected answer."""


class RigStopped(BackendError):
    """The rig backend stopped a run: 0 V was commanded. ``reason`` is a short tag."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


class RigInterrupted(RigStopped, KeyboardInterrupt):
    """A run stopped by Ctrl-C or SIGTERM after 0 V was written.

    Both a :class:`RigStopped` (so code that handles rig stops sees it) and a
    ``KeyboardInterrupt`` (so an evaluation records the run as interrupted rather than as a
    rig fault); ``signal`` is ``"SIGINT"`` or ``"SIGTERM"``.
    """

    def __init__(self, message: str, signal: str):
        super().__init__(message, "signal")
        self.signal = signal


class SignalStop(BaseException):
    """Raised inside the backend's own code after SIGINT/SIGTERM (never from the signal handler)."""


def stop_error(exc: BaseException, t: float, signal_name: str | None) -> RigStopped:
    """The :class:`RigStopped` that reports ``exc``, raised at run time ``t`` (s).

    ``signal_name`` is the signal the backend received (``"SIGINT"``, ``"SIGTERM"``) if any.
    """
    if isinstance(exc, RigStopped):
        return exc
    if isinstance(exc, RigTimeout):
        return RigStopped(
            f"rig watchdog: the rig stopped answering at t = {t:.2f} s ({exc}); "
            "0 V written and the run stopped",
            "timeout",
        )
    if isinstance(exc, LinkLost):
        return RigStopped(
            f"rig watchdog: the link to the rig was lost at t = {t:.2f} s ({exc}); "
            "0 V written (if the rig can still hear it) and the run stopped",
            "link lost",
        )
    if isinstance(exc, FrameError):
        return RigStopped(
            f"rig watchdog: malformed frame from the rig at t = {t:.2f} s ({exc}); "
            "0 V written and the run stopped",
            "malformed frame",
        )
    if isinstance(exc, KeyboardInterrupt):
        name = signal_name or "SIGINT"
        return RigInterrupted(f"rig stopped by {name} (Ctrl-C) at t = {t:.2f} s; 0 V written", name)
    if isinstance(exc, SignalStop):
        name = signal_name or str(exc)
        return RigInterrupted(f"rig stopped by {name} at t = {t:.2f} s; 0 V written", name)
    if isinstance(exc, BackendError):
        return RigStopped(f"rig stopped at t = {t:.2f} s: {exc}; 0 V written", "error")
    return RigStopped(
        f"rig stopped by an exception at t = {t:.2f} s: {type(exc).__name__}: {exc}; 0 V written", "exception"
    )
