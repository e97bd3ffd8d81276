"""Measure a rig's real-time loop without moving anything: 0 V at every tick, timing statistics.

::

    python -m ballbeam_env.backends.timing --rig emulator --seconds 10
    python -m ballbeam_env.backends.timing --rig "quanser:q2_usb" --seconds 30 --priority 0

Runs :class:`~ballbeam_env.backends.rig.RigBackend` at ``--dt`` with the motor at 0 V (the start
pose is not touched and the ball limit is off, since the ball may rest on an end stop) and prints
the ticks, deadline misses, lateness (jitter) and read round trips. Use it to check a computer and
a link before a first run (``docs/rig_setup.md``). It warns when a read's round trip exceeds the
tick, and on a USB-serial port whose FTDI latency timer (16 ms by default) is longer than half a
tick. On a Quanser card the encoder is not homed (``quanser.zero_encoder=false``): nothing moves.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from ballbeam_env.backends import make_backend
from ballbeam_env.backends.rig import RigBackend
from ballbeam_env.config import EnvConfig

__all__ = ["measure", "timing_warnings", "ftdi_latency", "main"]

SYSFS_USB_SERIAL = "/sys/bus/usb-serial/devices"


def measure(backend: RigBackend, seconds: float) -> dict[str, float]:
    """Run ``seconds`` of 0 V ticks on an open backend; its :meth:`~RigBackend.stats` plus wall time."""
    backend.reset(np.zeros(4), np.random.default_rng(0))
    n = int(round(seconds / backend.dt))
    t0 = time.perf_counter()
    for _ in range(n):  # bounded: n ticks
        backend.apply(0.0)
    out = dict(backend.stats())
    out["wall"] = time.perf_counter() - t0
    out["scheduler"] = backend.priority_note
    return out


def ftdi_latency(port: str, root: str | os.PathLike = SYSFS_USB_SERIAL) -> int | None:
    """The FTDI latency timer of a USB-serial ``port`` (``/dev/ttyUSB0``), ms; None if it has none."""
    path = (
        Path(root) / Path(os.path.realpath(port) if port.startswith("/dev/") else port).name / "latency_timer"
    )
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def timing_warnings(
    stats: dict, dt: float, port: str | None = None, root: str | os.PathLike = SYSFS_USB_SERIAL
) -> list[str]:
    """What in ``stats`` (from :func:`measure`) or the port's settings will make ticks miss their deadline."""
    out = []
    if stats["round_trip_max"] > dt:
        out.append(
            f"a read's round trip reached {stats['round_trip_max'] * 1e3:.1f} ms (mean "
            f"{stats['round_trip_mean'] * 1e3:.1f} ms), more than the {dt * 1e3:g} ms tick: every such tick misses "
            "its deadline. On a USB-serial adapter lower its latency timer (docs/rig_setup.md, 'Real time')"
        )
    latency = ftdi_latency(port, root) if port else None
    if latency is not None and latency * 1e-3 > dt / 2:
        name = Path(os.path.realpath(port)).name
        out.append(
            f"{port}: the FTDI latency timer is {latency} ms (the chip holds received bytes that long); set it to "
            f"1 ms: echo 1 | sudo tee {SYSFS_USB_SERIAL}/{name}/latency_timer"
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m ballbeam_env.backends.timing", description=__doc__.split("\n")[0]
    )
    ap.add_argument(
        "--rig", required=True, help="emulator, serial:PORT or quanser:CARD (with ,key=value options)"
    )
    ap.add_argument("--seconds", type=float, default=10.0, help="length of the run, s")
    ap.add_argument("--dt", type=float, default=0.01, help="control period, s")
    ap.add_argument(
        "--priority", type=int, default=None, help="SCHED_FIFO priority (0: none; default: the rig's)"
    )
    ap.add_argument("--log-dir", default="runs/rig", help="where the run's log goes")
    ap.add_argument("--json", action="store_true", help="print JSON only")
    args = ap.parse_args(argv)
    options = {
        "reset_mode": "none",
        "z_max": 1.0,
        "theta_max": 3.0,
        "log_dir": args.log_dir,
        "pinned_time": 0.0,
        "ball_jump": 1.0,
    }
    if args.rig.startswith("quanser:"):
        options["quanser"] = {"zero_encoder": False}  # nothing moves: the encoder is not homed
    if args.priority is not None:
        options["realtime_priority"] = args.priority
    cfg = EnvConfig.from_kwargs(dt=args.dt, duration=args.dt * 1000, limits={"u_max": 5.0})
    backend = make_backend("rig", cfg, rig=args.rig, **options)
    try:
        stats = measure(backend, args.seconds)
    finally:
        backend.close()
    stats["log"] = str(backend.log_path)
    port = args.rig.split(",")[0].partition(":")[2] if args.rig.startswith("serial:") else None
    stats["warnings"] = timing_warnings(stats, args.dt, port)
    for w in stats["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(stats, sort_keys=True))
        return 0
    ms = 1e3
    print(
        f"{stats['ticks']} ticks of {args.dt * ms:g} ms in {stats['wall']:.3f} s ({stats['scheduler']})\n"
        f"deadline misses: {stats['deadline_misses']} ({100 * stats['miss_fraction']:.2f} %)\n"
        f"lateness: mean {stats['lateness_mean'] * ms:.3f} ms, std {stats['lateness_std'] * ms:.3f} ms, "
        f"p99 {stats['lateness_p99'] * ms:.3f} ms, max {stats['lateness_max'] * ms:.3f} ms\n"
        f"read round trip: mean {stats['round_trip_mean'] * ms:.3f} ms, max {stats['round_trip_max'] * ms:.3f} ms\n"
        f"log: {stats['log']}",
        file=sys.stdout,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
