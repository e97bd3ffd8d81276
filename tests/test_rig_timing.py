"""The timing tool: statistics of 0 V ticks and its warnings (a slow link, an FTDI latency timer)."""

import pytest
from fake_hil import SimClock

from ballbeam_env.backends.rig import RigBackend, RigDriver
from ballbeam_env.backends.timing import ftdi_latency, measure, timing_warnings


class SlowLink(RigDriver):
    """A rig whose every read takes ``rtt`` seconds of the (simulated) clock."""

    name = "slow"

    def __init__(self, clock, rtt):
        self.clock, self.rtt = clock, rtt
        self.written = []

    def open(self):
        pass

    def read(self):
        self.clock.sleep(self.rtt)
        return 0.0, 0.0

    def write(self, u):
        self.written.append(u)

    def close(self):
        pass


@pytest.mark.parametrize("rtt, warned", [(0.002, False), (0.016, True)])
def test_a_round_trip_longer_than_the_tick_is_warned_about(tmp_path, rtt, warned):
    clock = SimClock()
    drv = SlowLink(clock, rtt)
    backend = RigBackend(
        drv, 0.01, {"log_dir": str(tmp_path), "reset_mode": "none", "realtime_priority": 0}, clock=clock
    )
    try:
        stats = measure(backend, 0.05)
    finally:
        backend.close()
    assert stats["ticks"] == 5 and stats["round_trip_max"] == pytest.approx(rtt, abs=1e-3)
    assert set(drv.written) == {0.0}
    w = timing_warnings(stats, 0.01)
    assert bool(w) is warned
    if warned:
        assert "more than the 10 ms tick" in w[0] and "latency timer" in w[0]
        assert stats["deadline_misses"] == 4  # every tick after the first slow read


def test_the_ftdi_latency_timer_is_read_and_warned_about(tmp_path):
    dev = tmp_path / "ttyUSB0"
    dev.mkdir()
    (dev / "latency_timer").write_text("16\n")
    assert ftdi_latency("/dev/ttyUSB0", tmp_path) == 16
    assert ftdi_latency("/dev/ttyACM0", tmp_path) is None  # not an FTDI adapter
    quiet = {"round_trip_max": 0.001, "round_trip_mean": 0.001}
    (w,) = timing_warnings(quiet, 0.01, "/dev/ttyUSB0", tmp_path)
    assert "FTDI latency timer is 16 ms" in w and "echo 1 | sudo tee" in w
    (dev / "latency_timer").write_text("1\n")
    assert timing_warnings(quiet, 0.01, "/dev/ttyUSB0", tmp_path) == []
