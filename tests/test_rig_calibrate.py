"""Ball-sensor calibration: collect raw readings at held positions and fit gain and offset."""

import numpy as np
import pytest

from ballbeam_env.backends.calibrate import collect, fit_ball_sensor, main
from ballbeam_env.backends.rig import RigDriver


class HeldBall(RigDriver):
    """A sensor reading ``(z - offset) / gain`` volts plus noise for the ball the operator holds."""

    name = "held"

    def __init__(self, gain=-0.04255, offset=0.003, noise=0.01):
        self.gain, self.offset, self.noise = gain, offset, noise
        self.z = 0.0
        self.rng = np.random.default_rng(1)
        self.written = []

    def open(self):
        pass

    def read(self):
        return (self.z - self.offset) / self.gain + self.noise * self.rng.standard_normal(), 0.0

    def write(self, u):
        self.written.append(u)

    def close(self):
        pass


def test_collect_and_fit_recover_gain_and_offset():
    drv = HeldBall()
    points = [-0.2, -0.1, 0.0, 0.1, 0.2]
    queue = iter(points)

    def operator(message):
        drv.z = next(queue)
        assert f"{drv.z:+.3f}" in message

    means, stds = collect(drv, points, prompt=operator, seconds=0.2)
    cal = fit_ball_sensor(means, points, stds)
    assert cal.gain == pytest.approx(-0.04255, rel=0.01)
    assert cal.offset == pytest.approx(0.003, abs=0.001)
    assert cal.rms_error < 0.001
    assert all(n == pytest.approx(0.04255 * 0.01, rel=0.5) for n in cal.noise)
    assert set(drv.written) == {0.0}  # the motor stays at 0 V


def test_fit_rejects_a_dead_sensor():
    with pytest.raises(ValueError, match="do not change"):
        fit_ball_sensor([1.0, 1.0, 1.0], [-0.1, 0.0, 0.1])
    with pytest.raises(ValueError, match="one raw reading per position"):
        fit_ball_sensor([1.0], [0.0])


def test_cli_rejects_bad_arguments(capsys):
    with pytest.raises(SystemExit, match="--rig must be"):
        main(["--rig", "usb"])
    assert main(["--rig", "emulator", "--points", "a,b"]) == 2


# ---------------------------------------------------------------------------------------- signs (Quanser)


def _quanser_card(monkeypatch, motor_dir=1, count_dir=-1, moves=True):
    import math

    from fake_hil import FakeCard, FakeHIL, SimClock

    from ballbeam_env.backends import quanser, rig_realtime

    clock = SimClock()
    card = FakeCard(clock.now, motor_dir=motor_dir, count_dir=count_dir, theta=math.radians(-56.0))
    if not moves:
        card.motor_dir = 0  # the amplifier is off
    monkeypatch.setattr(quanser, "_default_hil", lambda: FakeHIL(card))
    monkeypatch.setattr(rig_realtime, "SYSTEM_CLOCK", clock)
    monkeypatch.setattr("builtins.input", lambda message: "")
    return card


@pytest.mark.parametrize("motor_dir, count_dir", [(1, -1), (-1, -1), (1, 1), (-1, 1)])
def test_signs_are_measured_by_a_small_bounded_move(monkeypatch, capsys, motor_dir, count_dir):
    import math

    card = _quanser_card(monkeypatch, motor_dir, count_dir)
    assert main(["--rig", "quanser:q2_usb", "--signs"]) == 0
    out = capsys.readouterr().out
    assert f"rig options: quanser.motor_sign={motor_dir},quanser.encoder_sign={count_dir}" in out
    assert max(abs(v) for _, v in card.writes) <= 1.0  # --volts
    assert card.theta <= math.radians(-56.0 + 5.0)  # let back down near its stop
    assert card.out == 0.0 and not card.started and not card.is_open


def test_a_reversed_motor_is_caught_by_calibration(monkeypatch, capsys):
    _quanser_card(monkeypatch, motor_dir=-1)  # a stock SRV02 with its motor leads swapped
    code = main(["--rig", "quanser:q2_usb,quanser.motor_sign=1,quanser.encoder_sign=-1", "--signs"])
    out, err = capsys.readouterr()
    assert code == 1
    assert "motor_sign: configured 1, measured -1" in err and "encoder_sign" not in err.split("wrong")[1]
    assert "quanser.motor_sign=-1,quanser.encoder_sign=-1" in out


def test_a_servo_that_does_not_move_gives_no_signs(monkeypatch, capsys):
    card = _quanser_card(monkeypatch, moves=False)
    assert main(["--rig", "quanser:q2_usb", "--signs"]) == 1
    assert "moved less than 2 deg" in capsys.readouterr().err
    assert card.out == 0.0
    assert main(["--rig", "emulator", "--signs"]) == 2


def test_ball_calibration_on_a_quanser_card_uses_the_spec_wiring_and_never_moves(monkeypatch, capsys):
    card = _quanser_card(monkeypatch)
    card.hand = lambda t: held["z"]
    held = {"z": 0.0}
    points = iter([-0.1, 0.0, 0.1])

    def operator(message):
        held["z"] = next(points)

    monkeypatch.setattr("builtins.input", operator)
    assert (
        main(["--rig", "quanser:q2_usb,quanser.ball_channel=1", "--points=-0.1,0,0.1", "--seconds", "0.05"])
        == 0
    )
    out = capsys.readouterr().out
    assert "rig options: quanser.ball_gain=-0.04255,quanser.ball_offset=" in out  # -L/10, volts in
    assert {v for _, v in card.writes} == {0.0}
