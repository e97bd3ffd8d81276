"""Quanser BB01 ball and beam on an SRV02 servo, through Quanser's Python HIL API.

A thin driver: unit conversions, the card's channels and modes, its hardware watchdog and the
encoder's zero. Timing, limits, logging and every stop of a run are
:class:`~ballbeam_env.backends.rig.RigBackend`'s. ``quanser.hardware`` ships with Quanser's SDK
(not with the public package registry) and is imported only when a card is opened, so this
module imports anywhere.

Measurements::

    z     = ball_gain * V_ball + ball_offset                (ball_gain = K_BS = -L/10 m/V)
    theta = lower_stop + encoder_sign * 2 pi * (counts - offset) / encoder_counts
    V_dac = clip(motor_sign * u / amplifier_gain, +-dac_limit)

The card (as QUARC's documentation describes it):

- *Watchdog.* Armed by :meth:`QuanserDriver.start_run` at the start of each run, reloaded at
  every read (once per tick), stopped by :meth:`QuanserDriver.end_run` when the run ends. Once it
  expires the card stays in watchdog mode (outputs at their expiration states, every write
  failing) until ``watchdog_clear``; clearing is done before each arming and before the first
  write when the card opens, and the error clearing returns when there is nothing to clear is
  tolerated. On Q8-series cards (Q4, Q8, Q8-USB, QPID) the analog expiration state takes effect
  only with the digital outputs set to go tristate, which ``tristate="auto"`` does there.
- *Encoder.* Its counts persist on the card across opens. It is zeroed once per session (per
  process and card): the first open pushes the servo gently (``home_voltage``) towards its lower
  stop, waits until the counts stand still there and zeroes them, so theta reads ``lower_stop``
  (-56 deg by default, Quanser's ``THETA_OFF``). Later opens keep the counts. With
  ``zero_encoder=False`` nothing moves and ``encoder_offset`` (counts at the lower stop) is used.
- *Signs.* ``motor_sign`` and ``encoder_sign`` have no default: measure them with
  ``python -m ballbeam_env.backends.calibrate --rig quanser:CARD --signs``. Until both are set the
  driver writes nothing but 0 V and does not home.
- *Modes.* The encoder's quadrature mode (``encoder_mode``, x4) and the ball input's range
  (``ball_range``, +-10 V) are set when the card opens; the amplifier's enable lines
  (``amp_enable``, digital outputs) are driven high then and low at close.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any

import numpy as np

from ballbeam_env.backends import rig_realtime
from ballbeam_env.backends.rig_driver import RigDriver
from ballbeam_env.backends.rig_errors import DriverError, LinkLost
from ballbeam_env.params import ConfigError, from_mapping
from ballbeam_env.validation import check_int
from ballbeam_env.validation import check_number as _check_range

__all__ = ["QuanserConfig", "QuanserDriver", "Q8_SERIES", "forget_session_zeros"]

Q8_SERIES = ("q4", "q8", "q8_usb", "qpid", "qpid_e")  # analog expiration needs tristate digital outputs
DIGITAL_STATE_TRISTATE = 2  # HIL's t_digital_state: LOW 0, HIGH 1, TRISTATE 2, NO_CHANGE 3
HOME_DT = 0.01  # period of the homing loop, s
HOME_MAX_TRAVEL = math.radians(130.0)  # more than stop to stop: the servo is not stopping, rad
HOME_WRONG_WAY = math.radians(5.0)  # moving up this far while pushed down: the signs are wrong, rad
TRISTATE_MODES = ("auto", "on", "off")

_SESSION_ZEROS: dict[tuple[str, str], str] = {}  # (board, identifier) -> UTC time of the zero


def forget_session_zeros() -> None:
    """Forget which cards were zeroed in this process (the next open homes again)."""
    _SESSION_ZEROS.clear()


def _check_int(name: str, value: Any, lo: int, hi: int) -> None:
    check_int("quanser", name, value, lo, hi)


@dataclass(frozen=True)
class QuanserConfig:
    """Channels, signs, calibration and card modes of a Quanser BB01 + SRV02 set-up."""

    motor_channel: int = 0  # analog output driving the VoltPAQ amplifier
    ball_channel: int = 1  # analog input of the BB01 ball-position sensor
    encoder_channel: int = 0  # encoder input of the SRV02 load-gear encoder
    encoder_counts: int = 4096  # encoder counts per revolution of the load gear (in encoder_mode)
    encoder_mode: int = 4  # quadrature mode set on the card: 1, 2 or 4 (x4: 1024 lines -> 4096 counts)
    motor_sign: int | None = None  # +1 if a positive DAC voltage raises theta, -1 if it lowers it (calibrate)
    encoder_sign: int | None = None  # +1 if the counts increase as theta increases, else -1 (calibrate)
    zero_encoder: bool = True  # zero once per session with the servo pushed onto its lower stop
    encoder_offset: int = 0  # with zero_encoder=False: the card's counts at the lower stop
    home_voltage: float = 1.0  # voltage pushing the servo onto its lower stop while homing, V
    home_timeout: float = 5.0  # the servo must come to rest at the stop within this, s
    home_settle: float = 0.3  # counts standing still this long: at the stop, s
    ball_gain: float | None = None  # ball-sensor gain K_BS, m/V (None: -L/10 from the plant's L)
    ball_offset: float = 0.0  # ball position at 0 V after the gain, m (calibrate: docs/rig_setup.md)
    ball_range: float = 10.0  # the ball input's range set on the card, +-V
    amplifier_gain: float = 1.0  # amplifier gain: the card writes u / amplifier_gain
    dac_limit: float = 10.0  # the DAC's output is clipped to +-this, V (a Quanser DAC spans +-10 V)
    amp_enable: tuple[
        int, ...
    ] = ()  # digital outputs that enable the amplifier (VoltPAQ-X2/X4), high while open
    watchdog: float = 0.1  # the card's watchdog sets 0 V after this long without a reload, s (0: off)
    tristate: str = "auto"  # digital outputs go tristate on expiry: "auto" (Q8-series boards), "on", "off"
    digital_channels: int = 8  # the digital lines 0..n-1 that go tristate on expiry

    def __post_init__(self) -> None:
        for name in ("motor_channel", "ball_channel", "encoder_channel"):
            _check_int(name, getattr(self, name), 0, 63)
        _check_int("encoder_counts", self.encoder_counts, 1, 10**7)
        if self.encoder_mode not in (1, 2, 4) or isinstance(self.encoder_mode, bool):
            raise ConfigError(f"quanser.encoder_mode = {self.encoder_mode!r}; allowed 1, 2 or 4")
        for name in ("motor_sign", "encoder_sign"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or v not in (1, -1)):
                raise ConfigError(f"quanser.{name} = {v!r}; allowed 1 or -1 (measure it: calibrate --signs)")
        if not isinstance(self.zero_encoder, bool):
            raise ConfigError(f"quanser.zero_encoder must be true or false, got {self.zero_encoder!r}")
        _check_int("encoder_offset", self.encoder_offset, -(2**31), 2**31 - 1)
        _check_range("quanser", "home_voltage", self.home_voltage, 0.0, 3.0, lo_open=True)
        _check_range("quanser", "home_timeout", self.home_timeout, 0.0, 30.0, lo_open=True)
        _check_range("quanser", "home_settle", self.home_settle, 0.0, 5.0, lo_open=True)
        if self.ball_gain is not None:
            _check_range("quanser", "ball_gain", self.ball_gain, -1.0, 1.0)
            if self.ball_gain == 0:
                raise ConfigError("quanser.ball_gain must not be 0")
        _check_range("quanser", "ball_offset", self.ball_offset, -1.0, 1.0)
        _check_range("quanser", "ball_range", self.ball_range, 0.0, 10.0, lo_open=True)
        _check_range("quanser", "amplifier_gain", self.amplifier_gain, 0.0, 100.0, lo_open=True)
        _check_range("quanser", "dac_limit", self.dac_limit, 0.0, 10.0, lo_open=True)
        enable = (self.amp_enable,) if isinstance(self.amp_enable, int) else self.amp_enable
        if isinstance(enable, (list, tuple)):
            object.__setattr__(self, "amp_enable", tuple(enable))
            for ch in enable:
                _check_int("amp_enable", ch, 0, 63)
        else:
            raise ConfigError(
                f"quanser.amp_enable = {self.amp_enable!r}; allowed a channel or a list of channels"
            )
        _check_range("quanser", "watchdog", self.watchdog, 0.0, 10.0)
        if self.tristate not in TRISTATE_MODES:
            raise ConfigError(f"quanser.tristate = {self.tristate!r}; allowed: {list(TRISTATE_MODES)}")
        _check_int("digital_channels", self.digital_channels, 0, 64)

    @classmethod
    def from_options(cls, options: Mapping[str, Any] | None) -> QuanserConfig:
        return from_mapping(cls, dict(options or {}), "quanser")

    @property
    def signs_confirmed(self) -> bool:
        return self.motor_sign is not None and self.encoder_sign is not None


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
        Channels, signs, calibration and modes.
    L : float
        Beam length, m (for the default ball-sensor gain -L/10 m/V).
    lower_stop : float
        Servo angle at its lower hard stop, rad (the rig config's ``lower_stop``).
    hil_factory : callable, optional
        Returns an unopened HIL object (tests pass a fake; by default ``quanser.hardware.HIL()``).
    sleep : callable, optional
        The homing loop's sleep (by default the rig loop's clock's, ``time.sleep``).
    """

    name = "quanser"

    def __init__(
        self,
        board: str,
        identifier: str = "0",
        config: QuanserConfig = QuanserConfig(),
        L: float = 0.4255,
        lower_stop: float = math.radians(-56.0),
        hil_factory: Callable[[], Any] | None = None,
        sleep: Callable[[float], None] | None = None,
    ):
        if not isinstance(board, str) or not board:
            raise ValueError(f"Quanser board type must be a name such as 'q2_usb', got {board!r}")
        self.board = board
        self.identifier = str(identifier)
        self.config = config
        self.lower_stop = float(lower_stop)
        self.ball_gain = config.ball_gain if config.ball_gain is not None else -L / 10.0
        self.z_no_contact = config.ball_offset  # a ball without contact reads 0 V
        self._factory = hil_factory or _default_hil
        self._sleep = sleep if sleep is not None else lambda seconds: rig_realtime.SYSTEM_CLOCK.sleep(seconds)
        self._card: Any = None
        self._armed = False
        self._clear_note = ""  # what the last watchdog_clear answered, if it raised
        self.dac_clipped = 0  # writes clipped to +-dac_limit
        self.zero_note = "not zeroed"
        c = config
        self._ai = np.array([c.ball_channel], dtype=np.uint32)
        self._enc = np.array([c.encoder_channel], dtype=np.uint32)
        self._ao = np.array([c.motor_channel], dtype=np.uint32)
        self._do = np.array(c.amp_enable, dtype=np.uint32)
        self._tri = np.arange(c.digital_channels, dtype=np.uint32)
        self._ai_buf = np.zeros(1, dtype=np.float64)
        self._enc_buf = np.zeros(1, dtype=np.int32)
        self._ao_buf = np.zeros(1, dtype=np.float64)
        self._offset = 0 if c.zero_encoder else c.encoder_offset
        self._rad_per_count = 2.0 * math.pi / c.encoder_counts * (c.encoder_sign or 1)

    @property
    def tristate(self) -> bool:
        """Whether the digital outputs are set to go tristate when the watchdog expires."""
        mode = self.config.tristate
        on = self.board.lower() in Q8_SERIES if mode == "auto" else mode == "on"
        return on and self.config.digital_channels > 0

    # ------------------------------------------------------------------ open and close
    def open(self) -> None:
        if self._card is not None:
            return
        c = self.config
        if c.zero_encoder and not c.signs_confirmed:
            raise DriverError(
                self._unconfirmed("zero the encoder at the lower stop (it pushes the servo there)")
            )
        card = self._factory()
        try:
            card.open(self.board, self.identifier)
        except Exception as exc:  # noqa: BLE001 - HILError and friends
            raise LinkLost(
                f"cannot open Quanser card {self.board}:{self.identifier}: {_message(exc)}"
            ) from exc
        self._card = card
        try:
            self._clear_watchdog()  # a card left expired by a crashed process refuses writes until cleared
            self._write_dac(0.0)
            self._configure()
            key = (self.board, self.identifier)
            if not c.zero_encoder:
                self.zero_note = f"encoder_offset {c.encoder_offset} counts at the lower stop (not zeroed)"
            elif key in _SESSION_ZEROS:
                self.zero_note = f"zeroed at the lower stop at {_SESSION_ZEROS[key]} in this session"
            else:
                self._home()
                _SESSION_ZEROS[key] = datetime.now(timezone.utc).isoformat(timespec="seconds")
                self.zero_note = f"zeroed at the lower stop at {_SESSION_ZEROS[key]} (homed now)"
        except Exception as exc:  # noqa: BLE001
            self.close()
            hint = f" (watchdog_clear said: {self._clear_note})" if self._clear_note else ""
            raise DriverError(
                f"cannot set up Quanser card {self.board}:{self.identifier}: {_message(exc)}{hint}"
            ) from exc

    def _configure(self) -> None:
        """Encoder mode, ball-input range and the amplifier's enable lines, set explicitly."""
        c, card = self.config, self._card
        card.set_encoder_quadrature_mode(self._enc, 1, np.array([c.encoder_mode], dtype=np.int32))
        card.set_analog_input_ranges(
            self._ai,
            1,
            np.array([-c.ball_range], dtype=np.float64),
            np.array([c.ball_range], dtype=np.float64),
        )
        if len(self._do):
            card.set_digital_directions(None, 0, self._do, len(self._do))
            card.write_digital(self._do, len(self._do), np.ones(len(self._do), dtype=np.int8))

    def close(self) -> None:
        card = self._card
        if card is None:
            return
        calls = [lambda: self._write_dac(0.0), self.end_run]
        if len(self._do):
            calls.append(
                lambda: card.write_digital(self._do, len(self._do), np.zeros(len(self._do), dtype=np.int8))
            )
        for call in calls:
            try:
                call()
            except Exception:  # noqa: BLE001 - best effort while closing
                pass
        self._card = None
        try:
            card.close()
        except Exception:  # noqa: BLE001
            pass

    # ------------------------------------------------------------------ a run
    def start_run(self) -> None:
        """Clear the watchdog (tolerating "nothing to clear"), set the expiration states, arm it."""
        c = self.config
        card = self._require()
        if c.watchdog <= 0 or self._armed:
            return
        try:
            self._clear_watchdog()
            card.watchdog_set_analog_expiration_state(self._ao, 1, np.zeros(1, dtype=np.float64))
            if self.tristate:
                states = np.full(len(self._tri), DIGITAL_STATE_TRISTATE, dtype=np.int32)
                card.watchdog_set_digital_expiration_state(self._tri, len(self._tri), states)
            card.watchdog_start(c.watchdog)
        except Exception as exc:  # noqa: BLE001
            raise DriverError(f"cannot arm the Quanser card's watchdog: {_message(exc)}") from exc
        self._armed = True

    def end_run(self) -> None:
        """Stop the watchdog (the backend has written 0 V); idempotent."""
        card = self._card
        if card is None or not self._armed:
            return
        self._armed = False
        card.watchdog_stop()

    def read(self) -> tuple[float, float]:
        card = self._require()
        try:
            if self._armed and card.watchdog_reload() in (False, 0):
                raise DriverError(
                    "the Quanser card's watchdog had expired (the host was silent for more than "
                    f"{self.config.watchdog:g} s): its output is held at 0 V until the next run clears it"
                )
            card.read(self._ai, 1, self._enc, 1, None, 0, None, 0, self._ai_buf, self._enc_buf, None, None)
        except DriverError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise LinkLost(f"reading the Quanser card failed: {_message(exc)}") from exc
        z = self.ball_gain * float(self._ai_buf[0]) + self.config.ball_offset
        theta = self.lower_stop + self._rad_per_count * (int(self._enc_buf[0]) - self._offset)
        return z, theta

    def write(self, u: float) -> None:
        self._require()
        if u != 0 and not self.config.signs_confirmed:
            raise DriverError(self._unconfirmed(f"write {u:+.2f} V"))
        self._write_dac(float(u) * (self.config.motor_sign or 1) / self.config.amplifier_gain)

    def describe(self) -> dict[str, Any]:
        return {
            "driver": "quanser",
            "board": self.board,
            "identifier": self.identifier,
            "ball_gain": self.ball_gain,
            "lower_stop": self.lower_stop,
            "tristate_on_expiry": self.tristate,
            "encoder_zero": self.zero_note,
            **{k: v for k, v in vars(self.config).items() if k != "ball_gain"},
        }

    # ------------------------------------------------------------------ helpers
    def _write_dac(self, volts: float) -> None:
        card = self._require()
        lim = self.config.dac_limit
        if abs(volts) > lim:
            self.dac_clipped += 1
            volts = math.copysign(lim, volts)
        self._ao_buf[0] = volts
        try:
            card.write_analog(self._ao, 1, self._ao_buf)
        except Exception as exc:  # noqa: BLE001
            hint = (
                " (the card's watchdog may have expired: the host was silent too long)" if self._armed else ""
            )
            raise LinkLost(f"writing the Quanser card failed: {_message(exc)}{hint}") from exc

    def _clear_watchdog(self) -> None:
        self._clear_note = ""
        try:
            self._card.watchdog_clear()
        except Exception as exc:  # noqa: BLE001 - "nothing to clear" is an error too; QUARC ignores it
            self._clear_note = _message(exc)

    def _counts(self) -> int:
        if self._armed and self._card.watchdog_reload() in (False, 0):
            raise DriverError("the Quanser card's watchdog expired while homing")
        self._card.read_encoder(self._enc, 1, self._enc_buf)
        return int(self._enc_buf[0])

    def _home(self) -> None:
        """Push the servo gently onto its lower stop, wait until it rests there, zero the encoder."""
        c = self.config
        self.start_run()
        try:
            c0 = last = self._counts()
            rad = 2.0 * math.pi / c.encoder_counts * c.encoder_sign
            self._write_dac(-c.motor_sign * c.home_voltage / c.amplifier_gain)
            still = 0.0
            for _ in range(int(math.ceil(c.home_timeout / HOME_DT))):  # bounded: home_timeout
                self._sleep(HOME_DT)
                n = self._counts()
                moved = rad * (n - c0)  # rad, positive = up
                if moved > HOME_WRONG_WAY:
                    raise DriverError(
                        f"the servo moved {math.degrees(moved):.1f} deg up while pushed towards its lower stop: "
                        f"motor_sign={c.motor_sign} / encoder_sign={c.encoder_sign} are wrong; run calibrate --signs"
                    )
                if -moved > HOME_MAX_TRAVEL:
                    raise DriverError(
                        f"the servo turned {math.degrees(-moved):.0f} deg without reaching its lower stop"
                    )
                still = still + HOME_DT if abs(n - last) <= 1 else 0.0
                last = n
                if still >= c.home_settle:
                    break
            else:
                raise DriverError(
                    f"the servo did not come to rest at its lower stop within {c.home_timeout:g} s"
                )
            self._write_dac(0.0)
            self._card.set_encoder_counts(self._enc, 1, np.zeros(1, dtype=np.int32))
            print(
                f"rig: servo homed on its lower stop ({math.degrees(self.lower_stop):.0f} deg), encoder zeroed",
                file=sys.stderr,
            )
        finally:
            self._write_dac(0.0)
            self.end_run()

    def _unconfirmed(self, action: str) -> str:
        c = self.config
        return (
            f"Quanser rig {self.board}:{self.identifier}: will not {action} before its signs are confirmed "
            f"(motor_sign={c.motor_sign}, encoder_sign={c.encoder_sign}); measure them with "
            f"python -m ballbeam_env.backends.calibrate --rig quanser:{self.board}:{self.identifier} --signs "
            "and pass the quanser.motor_sign=...,quanser.encoder_sign=... options it prints"
        )

    def _require(self) -> Any:
        if self._card is None:
            raise LinkLost("the Quanser card is not open")
        return self._card
