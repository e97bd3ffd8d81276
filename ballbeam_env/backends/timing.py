"""Measure a rig's real-time loop without moving anything: 0 V at every tick, timing statistics.

::

    python -m ballbeam_env.backends.timing --rig emulator --seconds 10
    python -m ballbeam_env.backends.timing --rig "quanser:q2_usb" --seconds 30 --priority 0

Runs :class:`~ballbeam_env.backends.rig.RigBackend` at ``--dt`` with the motor at 0 V (the start
pose is not touched and the ball limit is off, since the ball may rest on an end stop) and prints
the ticks, deadline misses, lateness (jitter) and read round trips. Use it to check a computer and
a link before a first run (``docs/rig_setup.md``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from ballbeam_env.backends import make_backend
from ballbeam_env.backends.rig import RigBackend
from ballbeam_env.config import EnvConfig

__all__ = ["measure", "main"]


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
    options = {"reset_mode": "none", "z_max": 1.0, "theta_max": 3.0, "log_dir": args.log_dir}
    if args.priority is not None:
        options["realtime_priority"] = args.priority
    cfg = EnvConfig.from_kwargs(dt=args.dt, duration=args.dt * 1000, limits={"u_max": 5.0})
    backend = make_backend("rig", cfg, rig=args.rig, **options)
    try:
        stats = measure(backend, args.seconds)
    finally:
        backend.close()
    stats["log"] = str(backend.log_path)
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
