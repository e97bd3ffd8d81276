"""The Quanser BB01 + SRV02 driver against a stricter fake HIL card (``tests/fake_hil.py``).

The fake follows QUARC's documented semantics: a watchdog that blocks writes until cleared,
an error from clearing with nothing to clear, encoder counts that persist across opens, the
Q8-series tristate rule and the sign of a stock SRV02. Everything runs on simulated time.
"""

import math

import numpy as np
import pytest
from fake_hil import FakeCard, FakeHIL, SimClock, calls

from ballbeam_env.backends import quanser
from ballbeam_env.backends.quanser import QuanserConfig, QuanserDriver
from ballbeam_env.backends.rig import DriverError, LinkLost, RigBackend, RigStopped
from ballbeam_env.params import ConfigError

STOCK = {"motor_sign": 1, "encoder_sign": -1}  # a stock SRV02: +V raises theta, counts fall
LOW = math.radians(-56.0)


@pytest.fixture(autouse=True)
def _new_session():
    quanser.forget_session_zeros()
    yield
    quanser.forget_session_zeros()


@pytest.fixture
def clock():
    return SimClock()


def _driver(card, clock, board=None, **cfg):
    cfg = {**STOCK, **cfg}
    return QuanserDriver(
        board or card.board,
        "0",
        QuanserConfig(**cfg),
        L=0.4255,
        lower_stop=LOW,
        hil_factory=lambda: FakeHIL(card),
        sleep=clock.sleep,
    )


def _backend(card, clock, tmp_path, driver=None, **options):
    options = {
        "log_dir": str(tmp_path),
        "realtime_priority": 0,
        "handle_signals": False,
        "reset_mode": "none",
        **options,
    }
    return RigBackend(driver or _driver(card, clock), 0.01, options, clock=clock)


# ---------------------------------------------------------------------------------------- open


def test_open_clears_the_watchdog_before_the_first_write_and_sets_the_modes(clock):
    card = FakeCard(clock.now)
    card.expired = True  # left in watchdog mode by a crashed process: writes fail until cleared
    drv = _driver(card, clock, zero_encoder=False)
    drv.open()
    names = calls(card)
    assert names[:3] == ["open", "watchdog_clear", "write_analog"]
    assert not card.expired and card.out == 0.0
    log = {c[1]: c[2] for c in card.log}
    assert log["set_encoder_quadrature_mode"] == ([0], [4])
    assert log["set_analog_input_ranges"] == ([1], -10.0, 10.0)
    drv.close()
    card2 = FakeCard(clock.now)  # a healthy card: clearing raises "nothing to clear", which is fine
    drv2 = _driver(card2, clock, zero_encoder=False)
    drv2.open()
    assert calls(card2)[:3] == ["open", "watchdog_clear", "write_analog"]
    drv2.close()


def test_encoder_is_zeroed_once_per_session_with_the_servo_on_its_lower_stop(clock):
    card = FakeCard(clock.now, theta=math.radians(-20.0))  # counts 0 at power-on, mid-travel
    drv = _driver(card, clock)
    drv.open()
    assert card.theta == pytest.approx(LOW)  # pushed gently onto the stop ...
    assert calls(card, "set_encoder_counts") == ["set_encoder_counts"]  # ... and zeroed there
    assert max(abs(v) for _, v in card.writes) <= 1.0  # home_voltage
    assert card.out == 0.0 and not card.started  # the homing's watchdog is off again
    assert drv.read()[1] == pytest.approx(LOW, abs=2e-3)
    drv.close()
    card.x[2] = math.radians(-30.0)  # the servo moved while the card was closed
    for _ in range(2):  # the next episodes' backends: the counts are the card's, nothing moves
        drv = _driver(card, clock)
        drv.open()
        assert drv.read()[1] == pytest.approx(math.radians(-30.0), abs=2e-3)
        assert "in this session" in drv.describe()["encoder_zero"]
        drv.close()
    assert calls(card, "set_encoder_counts") == ["set_encoder_counts"]
    assert card.theta == pytest.approx(math.radians(-30.0))


def test_a_calibrated_offset_instead_of_a_zero(clock):
    card = FakeCard(clock.now, theta=math.radians(-20.0))  # powered on mid-travel: 0 counts at -20 deg
    at_stop = int(round(36 / 360 * 4096))  # the counts at the lower stop (count_dir -1), as calibrated
    card.x[2] = math.radians(-10.0)
    drv = _driver(card, clock, zero_encoder=False, encoder_offset=at_stop)
    drv.open()
    assert drv.read()[1] == pytest.approx(math.radians(-10.0), abs=2e-3)
    assert not calls(card, "set_encoder_counts") and card.theta == pytest.approx(math.radians(-10.0))
    drv.close()


def test_unconfirmed_signs_move_nothing(clock):
    card = FakeCard(clock.now)
    drv = QuanserDriver("q2_usb", "0", QuanserConfig(), hil_factory=lambda: FakeHIL(card), sleep=clock.sleep)
    with pytest.raises(DriverError, match="signs are confirmed.*calibrate --rig quanser:q2_usb:0 --signs"):
        drv.open()
    assert card.opens == 0
    drv = QuanserDriver("q2_usb", "0", QuanserConfig(zero_encoder=False), hil_factory=lambda: FakeHIL(card))
    drv.open()  # the timing tool: 0 V only
    drv.write(0.0)
    with pytest.raises(DriverError, match="will not write"):
        drv.write(0.5)
    assert card.out == 0.0
    drv.close()


def test_a_reversed_motor_is_caught_while_homing(clock):
    card = FakeCard(clock.now, motor_dir=-1)  # motor leads swapped
    drv = _driver(card, clock)
    with pytest.raises(DriverError, match="moved .* deg up while pushed towards its lower stop"):
        drv.open()
    assert card.out == 0.0 and not card.is_open and not calls(card, "set_encoder_counts")


def test_config_validation():
    with pytest.raises(ConfigError, match="quanser.encoder_sign"):
        QuanserConfig(encoder_sign=2)
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['channel'\] in quanser"):
        QuanserConfig.from_options({"channel": 1})
    with pytest.raises(ConfigError, match="ball_gain must not be 0"):
        QuanserConfig(ball_gain=0.0)
    with pytest.raises(ConfigError, match="dac_limit"):
        QuanserConfig(dac_limit=12.0)
    with pytest.raises(ConfigError, match="tristate"):
        QuanserConfig(tristate="maybe")
    assert QuanserConfig(amp_enable=2).amp_enable == (2,)


def test_missing_sdk_is_a_clear_error():
    drv = QuanserDriver("q2_usb", config=QuanserConfig(zero_encoder=False))
    with pytest.raises(DriverError, match="Quanser's Python API"):
        drv.open()


# ---------------------------------------------------------------------------------------- units and outputs


def test_units_signs_and_the_dac_limit(clock):
    card = FakeCard(clock.now, theta=LOW)
    drv = _driver(card, clock, zero_encoder=False, amplifier_gain=1.0)
    drv.open()
    card.x[0] = 0.1  # the ball 10 cm from the centre: -2.35 V
    card.x[2] = LOW + math.pi / 2  # a quarter turn up: 1024 counts fewer
    z, theta = drv.read()
    assert z == pytest.approx(0.1, abs=1e-9)
    assert theta == pytest.approx(LOW + math.pi / 2, abs=2e-3)
    drv.write(24.0)  # u_max may be 24 V with an amplifier of gain 1: the DAC gets 10 V
    assert card.out == 10.0 and drv.dac_clipped == 1
    drv.write(-3.0)
    assert card.out == -3.0
    drv.close()
    rev = _driver(card, clock, zero_encoder=False, motor_sign=-1, amplifier_gain=2.0)
    rev.open()
    rev.write(3.0)
    assert card.out == -1.5  # through motor_sign and the amplifier's gain
    rev.close()


def test_amplifier_enable_lines(clock):
    card = FakeCard(clock.now)
    drv = _driver(card, clock, zero_encoder=False, amp_enable=(0, 1))
    drv.open()
    assert card.digital == {0: 1, 1: 1}
    assert ("set_digital_directions", ([0, 1],)) in [(c[1], c[2]) for c in card.log]
    drv.close()
    assert card.digital == {0: 0, 1: 0}


def test_ball_sensor_without_contact_reads_the_offset(clock):
    card = FakeCard(clock.now)
    drv = _driver(card, clock, zero_encoder=False, ball_offset=0.004)
    drv.open()
    card.contact = False
    assert drv.read()[0] == pytest.approx(0.004) == drv.z_no_contact
    drv.close()


def test_card_errors_are_driver_errors(clock):
    card = FakeCard(clock.now)
    drv = _driver(card, clock, zero_encoder=False)
    drv.open()
    card.log.clear()
    drv._card._open = False  # the card went away
    with pytest.raises(LinkLost, match="not open"):
        drv.read()
    drv.close()


# ---------------------------------------------------------------------------------------- the watchdog


@pytest.mark.parametrize(
    "board, tristate, zeroed",
    [("q2_usb", "auto", True), ("q8_usb", "auto", True), ("q8_usb", "off", False), ("q4", "on", True)],
)
def test_watchdog_expiry_zeroes_the_motor_where_the_card_allows(clock, board, tristate, zeroed):
    card = FakeCard(clock.now, board=board)
    drv = _driver(card, clock, zero_encoder=False, tristate=tristate)
    drv.open()
    drv.start_run()
    drv.write(2.0)
    drv.read()
    clock.sleep(0.2)  # the host went silent
    with pytest.raises(DriverError, match="watchdog had expired"):
        drv.read()
    assert card.expired
    # the Q8 rule: on a Q8-series card the analog state applies only with tristate digital outputs
    assert (card.motor_volts() == 0.0) is zeroed
    assert bool(calls(card, "watchdog_set_digital_expiration_state")) is (
        board in quanser.Q8_SERIES and zeroed
    )
    with pytest.raises(LinkLost, match="watchdog may have expired"):
        drv.write(0.0)
    drv.end_run()
    drv.start_run()  # the next run clears it first
    drv.write(0.0)
    assert not card.expired and card.motor_volts() == 0.0
    drv.close()


def test_rig_backend_arms_the_watchdog_per_run_only(clock, tmp_path):
    card = FakeCard(clock.now, theta=math.radians(-40.0), z=0.0)
    backend = _backend(card, clock, tmp_path)
    start = [
        "watchdog_clear",
        "watchdog_set_analog_expiration_state",
        "watchdog_start",
        "write_analog",
        "watchdog_reload",
        "read",
    ]
    try:
        assert not card.started  # open: nothing armed, so building the agent may take its time
        clock.sleep(0.3)  # evaluate builds the env and the agent between open and reset
        for episode in range(3):
            n0 = len(card.log)
            backend.reset(np.zeros(4), np.random.default_rng(0))
            names = [c[1] for c in card.log[n0:]]
            if episode:  # the previous run ends first: 0 V, then the watchdog stops
                assert names[:2] == ["write_analog", "watchdog_stop"] and card.log[n0][2][1] == 0.0
            assert names[names.index("watchdog_clear") :][:6] == start
            for _ in range(20):
                backend.apply(0.2)
            assert calls(card)[n0:].count("watchdog_reload") >= 21  # fed every tick
            assert card.out == 0.2 and not card.expired
    finally:
        backend.close()
    tail = calls(card)[-4:]
    assert tail[:2] == ["write_analog", "watchdog_stop"] and tail[-1] == "close"
    assert card.out == 0.0 and not card.started and not card.is_open


def test_a_run_after_a_stop_clears_the_expired_card(clock, tmp_path):
    card = FakeCard(clock.now, theta=math.radians(-40.0), z=0.0)
    backend = _backend(card, clock, tmp_path, stall_timeout=1.0)
    try:
        backend.reset(np.zeros(4), np.random.default_rng(0))
        backend.apply(1.0)
        clock.sleep(0.3)  # the agent hung: the card's watchdog expires and holds 0 V
        with pytest.raises(RigStopped, match="card's watchdog may have expired"):
            backend.apply(1.0)
        assert card.expired and card.motor_volts() == 0.0
        y = backend.reset(np.zeros(4), np.random.default_rng(0))  # restart: clear, arm, run
        assert not card.expired and np.isfinite(y).all()
        for _ in range(5):
            backend.apply(0.0)
    finally:
        backend.close()
    assert card.out == 0.0


def test_reset_moves_the_servo_with_the_confirmed_signs(clock, tmp_path):
    card = FakeCard(clock.now, theta=math.radians(-20.0), z=0.0)
    drv = _driver(card, clock)
    backend = _backend(card, clock, tmp_path, driver=drv, reset_mode="move", ball_wait=0.0)
    try:
        y = backend.reset(np.array([0.0, 0.0, math.radians(-55.0), 0.0]), np.random.default_rng(0))
        assert y[1] == pytest.approx(math.radians(-55.0), abs=math.radians(1.5))
        assert card.theta == pytest.approx(math.radians(-55.0), abs=math.radians(1.5))
    finally:
        backend.close()


def test_a_servo_pinned_at_a_stop_is_stopped(clock, tmp_path):
    card = FakeCard(clock.now, theta=math.radians(-40.0), z=0.0)
    backend = _backend(card, clock, tmp_path)
    try:
        backend.reset(np.zeros(4), np.random.default_rng(0))
        with pytest.raises(RigStopped, match="pushed against its lower stop") as err:
            for _ in range(300):
                backend.apply(-3.0)  # an agent driving the servo into its stop
        assert err.value.reason == "servo pinned"
        assert card.theta == pytest.approx(LOW) and card.out == 0.0
        assert backend.stats()["ticks"] < 150  # within about 0.5 s of reaching the stop
    finally:
        backend.close()


def _holding(z_from, z_to, t_start, slide, hold):
    """A hand that holds the ball at ``z_from``, slides it to ``z_to`` and lets go after ``hold`` s."""

    def hand(t):
        s = t - t_start
        if s < 0.2:
            return z_from
        if s < 0.2 + slide:
            return z_from + (z_to - z_from) * (s - 0.2) / slide
        return z_to if s < 0.2 + slide + hold else None

    return hand


def test_ball_placement_does_not_trust_zero_volts(clock, tmp_path):
    card = FakeCard(clock.now, theta=math.radians(-55.0), z=0.0)
    options = {"reset_mode": "move", "ball_wait": 1.0, "ball_settle": 0.3}
    backend = _backend(card, clock, tmp_path, **options)
    x0 = np.array([0.0, 0.0, math.radians(-55.0), 0.0])  # the course's start: ball at the centre
    try:
        card.contact = False  # no ball on the sensor: 0 V, which is the centre
        with pytest.raises(RigStopped, match="no ball seen"):
            backend.reset(x0, np.random.default_rng(0))
        card.contact = True
        card.hand = _holding(0.06, 0.0, clock.t, slide=0.3, hold=2.0)  # rolled in from 6 cm
        y = backend.reset(x0, np.random.default_rng(0))
        assert abs(y[0]) < 0.01
    finally:
        backend.close()


def test_a_ball_that_loses_contact_stops_the_run(clock, tmp_path):
    card = FakeCard(clock.now, theta=math.radians(-40.0), z=0.08)
    card.hand = lambda t: 0.08
    backend = _backend(card, clock, tmp_path)
    try:
        backend.reset(np.zeros(4), np.random.default_rng(0))
        for _ in range(5):
            backend.apply(0.0)
        card.contact = False  # the ball is lifted: 0 V, the centre
        with pytest.raises(RigStopped, match="lost contact") as err:
            backend.apply(0.0)
        assert err.value.reason == "ball lost" and card.out == 0.0
    finally:
        backend.close()


@pytest.mark.parametrize("spec_stop, expected", [("", -56.0), (",lower_stop=-0.96", math.degrees(-0.96))])
def test_make_backend_takes_the_lower_stop_from_the_rig_config(
    monkeypatch, clock, tmp_path, spec_stop, expected
):
    from ballbeam_env.backends import make_backend, rig_realtime
    from ballbeam_env.config import EnvConfig

    card = FakeCard(clock.now, theta=math.radians(-10.0))
    monkeypatch.setattr(quanser, "_default_hil", lambda: FakeHIL(card))
    monkeypatch.setattr(rig_realtime, "SYSTEM_CLOCK", clock)
    spec = f"quanser:q2_usb,quanser.motor_sign=1,quanser.encoder_sign=-1,realtime_priority=0{spec_stop}"
    backend = make_backend(
        "rig",
        EnvConfig.from_kwargs(limits={"u_max": 5.0}),
        rig=spec,
        log_dir=str(tmp_path),
        reset_mode="none",
    )
    try:
        y = backend.reset(np.zeros(4), np.random.default_rng(0))
        assert math.degrees(y[1]) == pytest.approx(
            expected, abs=0.2
        )  # homed onto the stop, called lower_stop
        assert backend.clock is clock
    finally:
        backend.close()
