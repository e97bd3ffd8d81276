"""Calibrate a rig: its ball sensor (``z = gain * raw + offset``) and, on a Quanser rig, its signs.

::

    python -m ballbeam_env.backends.calibrate --rig quanser:q2_usb --signs
    python -m ballbeam_env.backends.calibrate --rig quanser:q2_usb
    python -m ballbeam_env.backends.calibrate --rig serial:/dev/ttyACM0 --points -0.2,-0.1,0,0.1,0.2

``--signs`` (Quanser only): with the beam resting on its lower stop, a small bounded test move
(:mod:`~ballbeam_env.backends.calibrate_signs`: at most ``--volts`` V for 0.3 s, 15 deg) measures
``motor_sign`` and ``encoder_sign`` and prints the options to use. Signs already given on the
spec (``quanser:q2_usb,quanser.motor_sign=1,...``) are checked: a mismatch (a reversed motor, a
reversed encoder) is reported and the tool exits with status 1.

Ball sensor:
The motor is held at 0 V throughout. At each prompt, hold the ball still at the position named
(metres from the beam's centre, positive away from the servo; the ends are the ball against
the end stops, about +-0.200 m on a BB01) and press Enter; the sensor is averaged for
``--seconds``. The raw reading is the ball-sensor voltage on a Quanser card and the reported
position on a serial rig. The fit, its residuals and the options to use are printed
(``docs/rig_setup.md``).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ballbeam_env.backends.rig_driver import RigDriver
from ballbeam_env.backends.rig_errors import DriverError

__all__ = ["Calibration", "fit_ball_sensor", "collect", "main"]

DEFAULT_POINTS = (-0.20, -0.10, 0.0, 0.10, 0.20)


@dataclass(frozen=True)
class Calibration:
    """``z = gain * raw + offset`` with the fit's residuals (m) at the calibration points."""

    gain: float
    offset: float
    rms_error: float
    max_error: float
    noise: tuple[float, ...]  # std of the raw reading at each point, in metres after the gain

    def apply(self, raw: float) -> float:
        return self.gain * raw + self.offset


def fit_ball_sensor(
    raw: Sequence[float], positions: Sequence[float], noise: Sequence[float] = ()
) -> Calibration:
    """Least-squares line through ``(raw_i, positions_i)``; at least two distinct raw values."""
    r = np.asarray(raw, dtype=float)
    z = np.asarray(positions, dtype=float)
    if r.shape != z.shape or r.size < 2:
        raise ValueError("need one raw reading per position, at least two of them")
    if np.ptp(r) <= 1e-9:
        raise ValueError("the raw readings do not change with the ball's position: is the sensor connected?")
    gain, offset = np.polyfit(r, z, 1)
    err = gain * r + offset - z
    sd = tuple(abs(gain) * float(s) for s in noise) if len(noise) else tuple(0.0 for _ in r)
    return Calibration(
        float(gain), float(offset), float(np.sqrt(np.mean(err**2))), float(np.max(np.abs(err))), sd
    )


def collect(
    driver: RigDriver,
    positions: Sequence[float],
    prompt: Callable[[str], object] | None = None,
    seconds: float = 1.0,
    dt: float = 0.01,
) -> tuple[list[float], list[float]]:
    """Mean and standard deviation of the raw ball reading with the ball held at each position."""
    prompt = prompt if prompt is not None else input
    means, stds = [], []
    n = max(1, int(round(seconds / dt)))
    for z in positions:
        driver.write(0.0)  # 0 V, and a fresh frame for a rig whose watchdog expired meanwhile
        prompt(f"hold the ball still at z = {z:+.3f} m and press Enter ")
        driver.write(0.0)
        samples = []
        t = time.perf_counter()
        for _ in range(n):  # bounded: n samples at dt
            samples.append(driver.read()[0])
            t += dt
            time.sleep(max(0.0, t - time.perf_counter()))
        means.append(float(np.mean(samples)))
        stds.append(float(np.std(samples)))
    return means, stds


def _raw_driver(spec: str) -> tuple[RigDriver, str, Callable[[], None]]:
    from ballbeam_env.backends import parse_rig_spec

    try:
        rig, options = parse_rig_spec(spec)
    except ValueError as exc:
        raise SystemExit(f"calibrate: --rig {spec!r}: {exc}") from None
    kind, _, arg = rig.partition(":")
    if kind == "quanser" and arg:
        from ballbeam_env.backends.quanser import QuanserConfig, QuanserDriver

        board, _, ident = arg.partition(":")
        raw = {
            **dict(options.get("quanser") or {}),
            "ball_gain": 1.0,
            "ball_offset": 0.0,
            "watchdog": 0.0,
            "zero_encoder": False,
        }  # the wiring from the spec; raw volts; nothing moves
        drv = QuanserDriver(board, ident or "0", QuanserConfig.from_options(raw))
        return drv, "V", lambda: None
    if kind == "serial" and arg:
        from ballbeam_env.backends.serial_driver import SerialDriver

        return SerialDriver(arg), "m as reported", lambda: None
    if kind == "emulator" and not arg:
        from ballbeam_env.backends.emulator import spawn_emulator
        from ballbeam_env.backends.serial_driver import SerialDriver

        proc = spawn_emulator()
        return SerialDriver(proc.url), "m as reported", proc.stop
    raise SystemExit(f"calibrate: --rig must be quanser:CARD, serial:PORT or emulator, got {spec!r}")


def _signs(spec: str, volts: float) -> int:
    """``--signs``: measure the motor and encoder signs of a Quanser rig; 0 if they agree with the spec's."""
    import math

    from ballbeam_env.backends import parse_rig_spec, rig_realtime
    from ballbeam_env.backends.calibrate_signs import measure_signs, sign_mismatches
    from ballbeam_env.backends.quanser import QuanserConfig, QuanserDriver

    rig, options = parse_rig_spec(spec)
    kind, _, arg = rig.partition(":")
    if kind != "quanser" or not arg:
        print(
            "calibrate: --signs is for quanser:CARD rigs (a serial rig's firmware owns its signs)",
            file=sys.stderr,
        )
        return 2
    wanted = dict(options.get("quanser") or {})
    raw = {
        **wanted,
        "motor_sign": 1,
        "encoder_sign": 1,
        "zero_encoder": False,
        "encoder_offset": 0,
        "amplifier_gain": 1.0,
    }
    board, _, ident = arg.partition(":")
    driver = QuanserDriver(board, ident or "0", QuanserConfig.from_options(raw), lower_stop=0.0)
    try:
        driver.open()
        input("let the beam rest on its lower stop (servo end down), keep clear of it, and press Enter ")
        signs = measure_signs(driver, volts=volts, sleep=rig_realtime.SYSTEM_CLOCK.sleep)
    except (DriverError, ValueError) as exc:
        print(f"calibrate: {exc}", file=sys.stderr)
        return 1
    finally:
        driver.close()
    print(
        f"a {'positive' if signs.motor_sign > 0 else 'negative'} DAC voltage lifted the servo by "
        f"{math.degrees(signs.lift):.1f} deg; the counts went {'up' if signs.encoder_sign > 0 else 'down'}"
    )
    print(f"rig options: {signs.options()}")
    bad = sign_mismatches(signs, wanted)
    if bad:
        print(
            "calibrate: the configured signs are wrong (" + "; ".join(bad) + "): a reversed motor or "
            "encoder; use the measured ones or rewire",
            file=sys.stderr,
        )
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m ballbeam_env.backends.calibrate", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--rig", required=True, help="quanser:CARD, serial:PORT or emulator")
    ap.add_argument(
        "--points",
        default=",".join(f"{p:g}" for p in DEFAULT_POINTS),
        help="ball positions to hold, m, comma-separated",
    )
    ap.add_argument("--seconds", type=float, default=1.0, help="averaging time per point, s")
    ap.add_argument("--signs", action="store_true", help="measure a Quanser rig's motor and encoder signs")
    ap.add_argument(
        "--volts", type=float, default=1.0, help="with --signs: the test move's DAC voltage (<= 3 V)"
    )
    args = ap.parse_args(argv)
    if args.signs:
        return _signs(args.rig, args.volts)
    try:
        points = [float(p) for p in args.points.split(",")]
    except ValueError:
        print(f"calibrate: --points must be numbers, got {args.points!r}", file=sys.stderr)
        return 2
    driver, unit, stop = _raw_driver(args.rig)
    try:
        driver.open()
        means, stds = collect(driver, points, seconds=args.seconds)
        cal = fit_ball_sensor(means, points, stds)
    except (DriverError, ValueError) as exc:
        print(f"calibrate: {exc}", file=sys.stderr)
        return 1
    finally:
        try:
            driver.write(0.0)
        except DriverError:
            pass
        driver.close()
        stop()
    print(f"\n{'z held (m)':>11} {'raw (' + unit + ')':>18} {'fit (m)':>9} {'noise (mm)':>11}")
    for z, m, s in zip(points, means, cal.noise, strict=True):
        print(f"{z:+11.3f} {m:18.5f} {cal.apply(m):+9.4f} {s * 1e3:11.2f}")
    print(
        f"\nz = {cal.gain:.6g} * raw + {cal.offset:.6g}   (rms error {cal.rms_error * 1e3:.2f} mm, "
        f"max {cal.max_error * 1e3:.2f} mm)"
    )
    if args.rig.startswith("quanser"):
        print(f"rig options: quanser.ball_gain={cal.gain:.6g},quanser.ball_offset={cal.offset:.6g}")
    else:
        print("put the gain and offset into the rig's firmware (it reports calibrated micrometres)")
    if cal.max_error > 0.005:
        print(
            "warning: a point is more than 5 mm off the line; check the positions and the sensor",
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
