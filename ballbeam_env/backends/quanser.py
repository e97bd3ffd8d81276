"""Quanser BB01 ball and beam on an SRV02 servo, through Quanser's Python HIL API.

A thin driver: unit conversions, the card's channels and its hardware watchdog. Timing,
limits, logging and every stop are :class:`~ballbeam_env.backends.rig.RigBackend`'s.
``quanser.hardware`` ships with Quanser's SDK (not with the public package registry) and is
imported only when a card is opened, so this module imports anywhere.

Measurements::

    z     = ball_gain * V_ball + ball_offset               (ball_gain = K_BS = -L/10 m/V)
    theta = theta_at_zero + encoder_sign * 2 pi * counts / encoder_counts

The encoder is zeroed when the card opens (``zero_encoder=True``): let the servo rest against
its lower stop first, where ``theta_at_zero`` = -55 deg (``docs/rig_setup.md``). The motor
voltage goes to the VoltPAQ amplifier (gain 1) on analog output ``motor_channel``; the card's
watchdog sets it to 0 V if the host stops reloading it for ``watchdog`` seconds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ballbeam_env.backends.rig_driver import RigDriver
from ballbeam_env.backends.rig_errors import DriverError, LinkLost
from ballbeam_env.params import ConfigError, _check_range, from_mapping

__all__ = ["QuanserConfig", "QuanserDriver"]


@dataclass(frozen=True)
class QuanserConfig:
    """Channels and calibration of a Quanser BB01 + SRV02 set-up (the facts page's values)."""

    motor_channel: int = 0  # analog output driving the VoltPAQ (amplifier gain 1)
    ball_channel: int = 1  # analog input of the BB01 ball-position sensor
    encoder_channel: int = 0  # encoder input of the SRV02 load-gear encoder
    encoder_counts: int = 4096  # encoder counts per revolution of the load gear (quadrature)
    encoder_sign: int = 1  # +1 if a positive voltage increases the counts, else -1
    theta_at_zero: float = math.radians(-55.0)  # servo angle where the encoder is zeroed, rad
    zero_encoder: bool = True  # zero the encoder when the card opens
    ball_gain: float | None = None  # ball-sensor gain K_BS, m/V (None: -L/10 from the plant's L)
    ball_offset: float = 0.0  # ball position at 0 V after the gain, m (calibrate: docs/rig_setup.md)
    amplifier_gain: float = 1.0  # VoltPAQ gain: the card writes u / amplifier_gain
    watchdog: float = 0.1  # the card's watchdog sets 0 V after this long without a reload, s (0: off)

    def __post_init__(self) -> None:
        for name in ("motor_channel", "ball_channel", "encoder_channel"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 63:
                raise ConfigError(f"quanser.{name} = {v!r}; allowed an integer in [0, 63]")
        c = self.encoder_counts
        if isinstance(c, bool) or not isinstance(c, int) or not 1 <= c <= 10**7:
            raise ConfigError(f"quanser.encoder_counts = {c!r}; allowed an integer in [1, 10000000]")
        if self.encoder_sign not in (1, -1) or isinstance(self.encoder_sign, bool):
            raise ConfigError(f"quanser.encoder_sign = {self.encoder_sign!r}; allowed 1 or -1")
        _check_range("quanser", "theta_at_zero", self.theta_at_zero, -math.pi, math.pi)
        if not isinstance(self.zero_encoder, bool):
            raise ConfigError(f"quanser.zero_encoder must be true or false, got {self.zero_encoder!r}")
        if self.ball_gain is not None:
            _check_range("quanser", "ball_gain", self.ball_gain, -1.0, 1.0)
            if self.ball_gain == 0:
                raise ConfigError("quanser.ball_gain must not be 0")
        _check_range("quanser", "ball_offset", self.ball_offset, -1.0, 1.0)
        _check_range("quanser", "amplifier_gain", self.amplifier_gain, 0.0, 100.0, lo_open=True)
        _check_range("quanser", "watchdog", self.watchdog, 0.0, 10.0)

    @classmethod
    def from_options(cls, options: Mapping[str, Any] | None) -> QuanserConfig:
        return from_mapping(cls, dict(options or {}), "quanser")


def _default_hil() -> Any:
    try:
        from quanser.hardware import HIL  # Quanser's SDK, only on the rig's computer
    except ImportError as exc:
        raise DriverError(
            "the Quanser driver needs Quanser's Python API (from quanser.hardware import HIL), which "
            "ships with Quanser's SDK (QUARC or the Quanser SDK), not with the public package registry; "
            "install it on the rig's computer"
        ) from exc
    return HIL()


def _message(exc: BaseException) -> str:
    get = getattr(exc, "get_error_message", None)
    try:
        return str(get()) if callable(get) else str(exc)
    except Exception:  # noqa: BLE001 - a message for a message
        return str(exc)


class QuanserDriver(RigDriver):
    """Quanser BB01 + SRV02 on a HIL card (Q2-USB, Q4, Q8-USB, ...).

    Parameters
    ----------
    board : str
        HIL board type, e.g. ``"q2_usb"``, ``"q4"``, ``"q8_usb"``.
    identifier : str
        Board identifier (``"0"`` for the first card).
    config : QuanserConfig
        Channels and calibration.
    L : float
        Beam length, m (for the default ball-sensor gain -L/10 m/V).
    hil_factory : callable, optional
        Returns an unopened HIL object (tests pass a fake; by default ``quanser.hardware.HIL()``).
    """

    name = "quanser"

    def __init__(
        self,
        board: str,
        identifier: str = "0",
        config: QuanserConfig = QuanserConfig(),
        L: float = 0.4255,
        hil_factory: Callable[[], Any] | None = None,
    ):
        if not isinstance(board, str) or not board:
            raise ValueError(f"Quanser board type must be a name such as 'q2_usb', got {board!r}")
        self.board = board
        self.identifier = str(identifier)
        self.config = config
        self.ball_gain = config.ball_gain if config.ball_gain is not None else -L / 10.0
        self._factory = hil_factory or _default_hil
        self._card: Any = None
        c = config
        self._ai = np.array([c.ball_channel], dtype=np.uint32)
        self._enc = np.array([c.encoder_channel], dtype=np.uint32)
        self._ao = np.array([c.motor_channel], dtype=np.uint32)
        self._ai_buf = np.zeros(1, dtype=np.float64)
        self._enc_buf = np.zeros(1, dtype=np.int32)
        self._ao_buf = np.zeros(1, dtype=np.float64)
        self._rad_per_count = 2.0 * math.pi / c.encoder_counts * c.encoder_sign

    def open(self) -> None:
        if self._card is not None:
            return
        c = self.config
        card = self._factory()
        try:
            card.open(self.board, self.identifier)
        except Exception as exc:  # noqa: BLE001 - HILError and friends
            raise LinkLost(
                f"cannot open Quanser card {self.board}:{self.identifier}: {_message(exc)}"
            ) from exc
        self._card = card
        try:
            self._ao_buf[0] = 0.0
            card.write_analog(self._ao, 1, self._ao_buf)
            if c.zero_encoder:
                card.set_encoder_counts(self._enc, 1, np.zeros(1, dtype=np.int32))
            if c.watchdog > 0:
                card.watchdog_clear()
                card.watchdog_set_analog_expiration_state(self._ao, 1, np.zeros(1, dtype=np.float64))
                card.watchdog_start(c.watchdog)
        except Exception as exc:  # noqa: BLE001
            self.close()
            raise DriverError(
                f"cannot set up Quanser card {self.board}:{self.identifier}: {_message(exc)}"
            ) from exc

    def read(self) -> tuple[float, float]:
        card = self._require()
        try:
            if self.config.watchdog > 0 and card.watchdog_reload() in (False, 0):
                raise DriverError("the Quanser card's watchdog had expired: its output is held at 0 V")
            card.read(self._ai, 1, self._enc, 1, None, 0, None, 0, self._ai_buf, self._enc_buf, None, None)
        except DriverError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise LinkLost(f"reading the Quanser card failed: {_message(exc)}") from exc
        z = self.ball_gain * float(self._ai_buf[0]) + self.config.ball_offset
        theta = self.config.theta_at_zero + self._rad_per_count * int(self._enc_buf[0])
        return z, theta

    def write(self, u: float) -> None:
        card = self._require()
        self._ao_buf[0] = float(u) / self.config.amplifier_gain
        try:
            card.write_analog(self._ao, 1, self._ao_buf)
        except Exception as exc:  # noqa: BLE001
            raise LinkLost(f"writing the Quanser card failed: {_message(exc)}") from exc

    def describe(self) -> dict[str, Any]:
        return {
            "driver": "quanser",
            "board": self.board,
            "identifier": self.identifier,
            "ball_gain": self.ball_gain,
            **{k: v for k, v in vars(self.config).items() if k != "ball_gain"},
        }

    def close(self) -> None:
        card, self._card = self._card, None
        if card is None:
            return
        for call in (
            lambda: card.write_analog(self._ao, 1, np.zeros(1, dtype=np.float64)),
            card.watchdog_stop if self.config.watchdog > 0 else None,
            card.close,
        ):
            if call is None:
                continue
            try:
                call()
            except Exception:  # noqa: BLE001 - best effort while closing
                pass

    def _require(self) -> Any:
        if self._card is None:
            raise LinkLost("the Quanser card is not open")
        return self._card
