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
