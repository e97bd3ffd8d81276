"""A stricter fake of Quanser's HIL card, following the semantics QUARC documents.

- *Watchdog.* ``watchdog_start`` arms it; it expires when ``watchdog_reload`` has not been
  called for the timeout. Expired, the card is in watchdog mode: the outputs go to their
  expiration states and every write fails until ``watchdog_clear``; ``watchdog_start`` fails too.
  ``watchdog_clear`` with nothing to clear raises. ``watchdog_reload`` on an expired watchdog
  returns False; on a stopped one it raises.
- *Q8 rule.* On Q8-series boards the analog expiration state takes effect only if the digital
  outputs were set to go tristate; otherwise the motor keeps its last voltage after expiry.
- *Encoder.* Counts persist across opens of the card (they are the hardware's) until
  ``set_encoder_counts``. At power-on they are 0 wherever the servo is.
- *Sign of a stock SRV02.* A positive DAC voltage raises the servo (theta up) and the counts
  decrease as theta rises (``count_dir = -1``); ``motor_dir = -1`` models swapped motor leads.
- *Plant.* The servo and ball follow ``ballbeam_env.dynamics.step`` with hard stops at +-56 deg
  and the beam's end stops; the BB01 sensor reads ``z / (-L/10)`` volts with the ball in contact,
  0 V without (``contact = False``) . A ``hand`` callable may hold the ball: ``hand(t)`` returns a
  position to hold it at, or None.

The card's clock is a callable (``SimClock.now`` in tests that run on simulated time).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ballbeam_env import dynamics
from ballbeam_env.backends.quanser import DIGITAL_STATE_TRISTATE, Q8_SERIES
from ballbeam_env.params import PlantParams

STOP = math.radians(56.0)


class FakeHILError(Exception):
    def __init__(self, message: str, code: int = -1):
        super().__init__(message)
        self.error_code = code

    def get_error_message(self):
        return str(self)


class SimClock:
    """Simulated time: ``sleep`` advances it, and every ``now()`` costs 10 us of it."""

    def __init__(self, t: float = 100.0):
        self.t = t

    def now(self) -> float:
        self.t += 1e-5
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += max(0.0, seconds)


class FakeCard:
    """The hardware behind the HIL objects: plant, encoder register, outputs, watchdog."""

    def __init__(
        self,
        clock: Callable[[], float],
        board: str = "q2_usb",
        motor_dir: int = 1,
        count_dir: int = -1,
        theta: float = math.radians(-20.0),
        z: float = 0.05,
        params: PlantParams = PlantParams(),
    ):
        self.clock = clock
        self.board = board
        self.motor_dir, self.count_dir = motor_dir, count_dir
        self.p = params
        self.x = np.array([z, 0.0, theta, 0.0])
        self.t = clock()
        self.count_ref = theta  # counts are 0 at power-on, wherever the servo is
        self.count_set = 0
        self.contact = True
        self.hand: Callable[[float], float | None] | None = None
        self.out = 0.0  # voltage the DAC holds, V
        self.analog_expiry: float | None = None
        self.tristate = False
        self.started = False
        self.timeout = 0.0
        self.last_reload = 0.0
        self.expired = False
        self.opens = 0
        self.is_open = False
        self.log: list[tuple] = []  # (t, call, args)
        self.writes: list[tuple[float, float]] = []  # (t, volts) accepted by write_analog
        self.digital: dict[int, int] = {}

    # the plant
    def motor_volts(self) -> float:
        if self.expired and self.analog_expiry is not None and (self.board not in Q8_SERIES or self.tristate):
            return self.analog_expiry
        return self.out

    def advance(self) -> None:
        now = self.clock()
        if self.started and not self.expired and now - self.last_reload > self.timeout:
            self._integrate(self.last_reload + self.timeout)
            self.expired = True
        self._integrate(now)

    def _integrate(self, t_end: float) -> None:
        u = self.motor_dir * self.motor_volts()
        for _ in range(100_000):  # bounded: 5 ms steps up to t_end
            h = t_end - self.t
            if h <= 1e-9:
                return
            s = min(h, 0.005)
            held = self.hand(self.t) if self.hand is not None else None
            self.x = dynamics.step(self.x, u, s, self.p, "ideal", substeps=1)
            if abs(self.x[2]) > STOP:
                self.x[2] = math.copysign(STOP, self.x[2])
                self.x[3] = 0.0
            end = self.p.L / 2 - 0.0127 / 2
            if abs(self.x[0]) > end:
                self.x[0] = math.copysign(end, self.x[0])
                self.x[1] = 0.0
            if held is not None:
                self.x[0], self.x[1] = held, 0.0
            self.t += s

    def counts(self) -> int:
        return self.count_set + int(
            round(self.count_dir * (self.x[2] - self.count_ref) * 4096 / (2 * math.pi))
        )

    def volts_in(self) -> float:
        return self.x[0] / (-self.p.L / 10) if self.contact else 0.0

    @property
    def theta(self) -> float:
        return float(self.x[2])


class FakeHIL:
    """One ``HIL()`` object on a :class:`FakeCard` (a new one for every open, like the real API)."""

    def __init__(self, card: FakeCard):
        self.card = card
        self._open = False

    def _call(self, name, *args):
        c = self.card
        if name != "open" and not self._open:
            raise FakeHILError(f"{name}: the card is not open")
        c.advance()
        c.log.append((c.t, name, args))

    def open(self, board, ident):
        self._call("open", board, ident)
        if board != self.card.board:
            raise FakeHILError(f"no {board} card")
        self._open = True
        self.card.opens += 1
        self.card.is_open = True

    def close(self):
        self._call("close")
        self._open = False
        self.card.is_open = False

    # outputs
    def write_analog(self, channels, n, buf):
        self._call("write_analog", list(channels), float(buf[0]))
        assert buf.dtype == np.float64 and channels.dtype == np.uint32
        if self.card.expired:
            raise FakeHILError("write_analog: the card is in watchdog mode", -1077)
        if abs(buf[0]) > 10.0:
            raise AssertionError(f"the DAC was asked for {buf[0]} V")
        self.card.out = float(buf[0])
        self.card.writes.append((self.card.t, self.card.out))

    def write_digital(self, channels, n, buf):
        self._call("write_digital", list(channels), list(buf))
        if self.card.expired:
            raise FakeHILError("write_digital: the card is in watchdog mode", -1077)
        for ch, v in zip(channels, buf, strict=True):
            self.card.digital[int(ch)] = int(v)

    def set_digital_directions(self, inputs, n_in, outputs, n_out):
        self._call("set_digital_directions", list(outputs))

    # inputs and modes
    def read(self, ai, n_ai, enc, n_enc, pwm, n_pwm, di, n_di, ai_buf, enc_buf, pwm_buf, di_buf):
        self._call("read", list(ai), list(enc))
        assert ai_buf.dtype == np.float64 and enc_buf.dtype == np.int32
        ai_buf[0] = self.card.volts_in()
        enc_buf[0] = self.card.counts()

    def read_encoder(self, channels, n, buf):
        self._call("read_encoder", list(channels))
        assert buf.dtype == np.int32
        buf[0] = self.card.counts()

    def set_encoder_counts(self, channels, n, buf):
        self._call("set_encoder_counts", list(channels), int(buf[0]))
        c = self.card
        c.count_set, c.count_ref = int(buf[0]), float(c.x[2])

    def set_encoder_quadrature_mode(self, channels, n, modes):
        self._call("set_encoder_quadrature_mode", list(channels), list(modes))

    def set_analog_input_ranges(self, channels, n, lo, hi):
        self._call("set_analog_input_ranges", list(channels), float(lo[0]), float(hi[0]))

    # watchdog
    def watchdog_clear(self):
        self._call("watchdog_clear")
        if not self.card.expired:
            raise FakeHILError("watchdog_clear: the watchdog has not expired", -1078)
        self.card.expired = False

    def watchdog_set_analog_expiration_state(self, channels, n, buf):
        self._call("watchdog_set_analog_expiration_state", list(channels), float(buf[0]))
        self.card.analog_expiry = float(buf[0])

    def watchdog_set_digital_expiration_state(self, channels, n, states):
        self._call("watchdog_set_digital_expiration_state", list(channels), list(states))
        self.card.tristate = all(int(s) == DIGITAL_STATE_TRISTATE for s in states) and len(channels) >= 8

    def watchdog_start(self, timeout):
        self._call("watchdog_start", timeout)
        if self.card.expired:
            raise FakeHILError("watchdog_start: the card is in watchdog mode", -1077)
        c = self.card
        c.started, c.timeout, c.last_reload = True, float(timeout), c.t

    def watchdog_reload(self):
        self._call("watchdog_reload")
        c = self.card
        if not c.started:
            raise FakeHILError("watchdog_reload: the watchdog is not running")
        if c.expired:
            return False
        c.last_reload = c.t
        return True

    def watchdog_stop(self):
        self._call("watchdog_stop")
        self.card.started = False


def calls(card: FakeCard, *names: str) -> list[str]:
    """The card's calls, by name (only ``names`` if given)."""
    return [c[1] for c in card.log if not names or c[1] in names]
