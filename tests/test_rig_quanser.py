"""The Quanser BB01 + SRV02 driver against a fake of the HIL object's calls."""

import math

import numpy as np
import pytest

from ballbeam_env.backends.quanser import QuanserConfig, QuanserDriver
from ballbeam_env.backends.rig import DriverError, LinkLost, RigBackend, RigStopped
from ballbeam_env.params import ConfigError


class FakeHILError(Exception):
    def get_error_message(self):
        return "card unplugged"


class FakeHIL:
    """Records the calls the driver makes; fills the read buffers like the real API."""

    def __init__(self):
        self.calls = []
        self.volts_in = 0.0  # ball-sensor voltage, V
        self.counts = 0
        self.analog_out = None
        self.fail_read = False
        self.expired = False

    def open(self, board, ident):
        self.calls.append(("open", board, ident))

    def write_analog(self, channels, n, buf):
        self.calls.append(("write_analog", list(channels), n, float(buf[0])))
        self.analog_out = float(buf[0])

    def set_encoder_counts(self, channels, n, buf):
        self.calls.append(("set_encoder_counts", list(channels), n, int(buf[0])))
        self.counts = int(buf[0])

    def read(self, ai, n_ai, enc, n_enc, pwm, n_pwm, di, n_di, ai_buf, enc_buf, pwm_buf, di_buf):
        self.calls.append(("read", list(ai), n_ai, list(enc), n_enc))
        if self.fail_read:
            raise FakeHILError()
        assert ai_buf.dtype == np.float64 and enc_buf.dtype == np.int32
        ai_buf[0] = self.volts_in
        enc_buf[0] = self.counts

    def watchdog_clear(self):
        self.calls.append(("watchdog_clear",))

    def watchdog_set_analog_expiration_state(self, channels, n, buf):
        self.calls.append(("watchdog_set_analog_expiration_state", list(channels), n, float(buf[0])))

    def watchdog_start(self, timeout):
        self.calls.append(("watchdog_start", timeout))

    def watchdog_reload(self):
        self.calls.append(("watchdog_reload",))
        return not self.expired

    def watchdog_stop(self):
        self.calls.append(("watchdog_stop",))

    def close(self):
        self.calls.append(("close",))


def _driver(**cfg):
    hil = FakeHIL()
    drv = QuanserDriver("q2_usb", "0", QuanserConfig(**cfg), L=0.4255, hil_factory=lambda: hil)
    return drv, hil


def test_open_zeroes_output_and_encoder_and_arms_the_watchdog():
    drv, hil = _driver()
    drv.open()
    names = [c[0] for c in hil.calls]
    assert names[0] == "open" and hil.calls[0][1:] == ("q2_usb", "0")
    assert ("write_analog", [0], 1, 0.0) in hil.calls
    assert ("set_encoder_counts", [0], 1, 0) in hil.calls
    assert ("watchdog_set_analog_expiration_state", [0], 1, 0.0) in hil.calls
    assert ("watchdog_start", 0.1) in hil.calls
    drv.open()  # idempotent
    assert names.count("open") == 1


def test_units_ball_gain_and_encoder():
    drv, hil = _driver()
    drv.open()
    hil.volts_in = 2.0
    hil.counts = 1024  # a quarter turn
    z, theta = drv.read()
    assert z == pytest.approx(-0.4255 / 10 * 2.0)
    assert theta == pytest.approx(math.radians(-55.0) + math.pi / 2)
    assert ("read", [1], 1, [0], 1) in hil.calls  # ball on AI 1, encoder 0
    assert ("watchdog_reload",) in hil.calls


def test_configurable_channels_and_calibration():
    drv, hil = _driver(
        ball_channel=3,
        encoder_channel=1,
        motor_channel=1,
        encoder_counts=2048,
        encoder_sign=-1,
        theta_at_zero=0.0,
        ball_gain=-0.05,
        ball_offset=0.01,
        amplifier_gain=2.0,
        watchdog=0.0,
    )
    drv.open()
    hil.volts_in, hil.counts = 1.0, 512
    z, theta = drv.read()
    assert z == pytest.approx(-0.05 + 0.01)
    assert theta == pytest.approx(-math.pi / 2)
    drv.write(3.0)
    assert hil.calls[-1] == ("write_analog", [1], 1, 1.5)  # through an amplifier of gain 2
    assert not any(c[0].startswith("watchdog") for c in hil.calls)


def test_close_writes_zero_stops_the_watchdog_and_closes_once():
    drv, hil = _driver()
    drv.open()
    drv.write(2.0)
    drv.close()
    drv.close()
    tail = [c[0] for c in hil.calls[-3:]]
    assert tail == ["write_analog", "watchdog_stop", "close"] and hil.analog_out == 0.0
    assert [c[0] for c in hil.calls].count("close") == 1
    with pytest.raises(LinkLost, match="not open"):
        drv.read()


def test_card_errors_are_driver_errors():
    drv, hil = _driver()
    drv.open()
    hil.fail_read = True
    with pytest.raises(LinkLost, match="card unplugged"):
        drv.read()


def test_an_expired_card_watchdog_stops_the_run():
    drv, hil = _driver()
    drv.open()
    hil.expired = True
    with pytest.raises(DriverError, match="watchdog had expired"):
        drv.read()


def test_missing_sdk_is_a_clear_error():
    drv = QuanserDriver("q2_usb")
    with pytest.raises(DriverError, match="Quanser's Python API"):
        drv.open()


def test_config_validation():
    with pytest.raises(ConfigError, match="quanser.encoder_sign"):
        QuanserConfig(encoder_sign=2)
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['channel'\] in quanser"):
        QuanserConfig.from_options({"channel": 1})
    with pytest.raises(ConfigError, match="ball_gain must not be 0"):
        QuanserConfig(ball_gain=0.0)


def test_rig_backend_over_the_fake_card_stops_on_a_bad_reading(tmp_path):
    drv, hil = _driver()
    backend = RigBackend(drv, 0.01, {"log_dir": str(tmp_path), "reset_mode": "none"})
    try:
        hil.counts = 4096 * 55 // 360  # the servo level
        y = backend.reset(np.zeros(4), np.random.default_rng(0))
        assert y[1] == pytest.approx(0.0, abs=2e-3)
        backend.apply(1.0)
        assert hil.analog_out == 1.0
        hil.volts_in = 10.0  # the sensor at a rail: z = -0.43 m
        with pytest.raises(RigStopped, match="ball position"):
            backend.apply(1.0)
        assert hil.analog_out == 0.0
    finally:
        backend.close()
    assert hil.calls[-1] == ("close",)
