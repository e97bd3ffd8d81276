"""Measure a Quanser rig's motor and encoder signs by a small, bounded test move off the lower stop.

With the beam resting on its lower stop, the servo can only move up. A short voltage pulse of
each sign in turn (``volts`` at the DAC for at most ``seconds``, stopped early once the servo
has moved ``max_move``) shows which sign lifts it: that sign is ``motor_sign`` (a positive
motor voltage must raise theta), and the direction the counts went is ``encoder_sign`` (theta
must increase as the servo rises). After the pulse that moved it, the servo is let back down
onto the stop with the opposite pulse. The card's watchdog is armed throughout.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["Signs", "measure_signs", "sign_mismatches"]


@dataclass(frozen=True)
class Signs:
    """The measured signs and how far the test move lifted the servo (rad)."""

    motor_sign: int
    encoder_sign: int
    lift: float

    def options(self) -> str:
        return f"quanser.motor_sign={self.motor_sign},quanser.encoder_sign={self.encoder_sign}"


def _pulse(
    driver: Any, volts: float, seconds: float, max_move: float, dt: float, sleep: Callable[[float], None]
) -> float:
    """Write ``volts`` (raw DAC) for up to ``seconds`` with the watchdog armed; the raw angle moved (rad)."""
    driver.start_run()
    try:
        th0 = driver.read()[1]
        moved = 0.0
        driver.write(volts)
        for _ in range(max(1, int(round(seconds / dt)))):  # bounded: seconds
            sleep(dt)
            moved = driver.read()[1] - th0
            if abs(moved) >= max_move:
                break
        return moved
    finally:
        driver.write(0.0)
        driver.end_run()


def measure_signs(
    driver: Any,
    volts: float = 1.0,
    seconds: float = 0.3,
    min_move: float = math.radians(2.0),
    max_move: float = math.radians(15.0),
    dt: float = 0.01,
    sleep: Callable[[float], None] | None = None,
) -> Signs:
    """Measure ``motor_sign`` and ``encoder_sign`` on an open *raw* Quanser driver.

    The driver must write raw DAC volts and read ``theta`` as raw counts times ``2 pi / counts``
    (``motor_sign=1``, ``encoder_sign=1``, ``amplifier_gain=1``, ``lower_stop=0``), and the beam
    must rest on its lower stop. Raises ``ValueError`` if neither pulse moves the servo by
    ``min_move`` (amplifier off or disabled, wiring).
    """
    import time

    sleep = sleep or time.sleep
    if not 0 < volts <= 3.0 or not 0 < seconds <= 1.0:
        raise ValueError("the test move is limited to 3 V and 1 s")
    for v in (volts, -volts):
        moved = _pulse(driver, v, seconds, max_move, dt, sleep)
        if abs(moved) >= min_move:
            _pulse(driver, -v, seconds, max_move, dt, sleep)  # let it back down onto the stop
            return Signs(motor_sign=1 if v > 0 else -1, encoder_sign=1 if moved > 0 else -1, lift=abs(moved))
    raise ValueError(
        f"the servo moved less than {math.degrees(min_move):.0f} deg with {volts:g} V either way: is the "
        "amplifier on and enabled (quanser.amp_enable), the beam on its lower stop, the encoder connected?"
    )


def sign_mismatches(measured: Signs, configured: dict[str, Any]) -> list[str]:
    """The configured signs (``quanser.motor_sign``/``encoder_sign`` options) that the measurement contradicts."""
    out = []
    for name in ("motor_sign", "encoder_sign"):
        want = configured.get(name)
        got = getattr(measured, name)
        if want is not None and want != got:
            out.append(f"{name}: configured {want}, measured {got}")
    return out
