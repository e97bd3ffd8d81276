"""A rig emulator: a separate process that speaks the rig protocol over a loopback socket.

It is backed by the simulator (``dynamics.step`` with friction, eqs. 17-18), with the ball
sensor's noise and the encoder's quantisation of :func:`ballbeam_env.backends.sim.measure`, an
actuation latency, the servo's hard stops and the beam's end stops, and the rig-side watchdog
of the protocol. It runs in wall-clock time: the plant advances between frames by the time that
really passed, so the host's real-time loop, the protocol and every fault are exercised for real::

    python -m ballbeam_env.backends.emulator --port 5555
    python evaluate.py --backend rig --rig serial:socket://127.0.0.1:5555 ...

(``--rig emulator`` starts one on a free port by itself.) ``--port 0`` picks a free port; the
first line on stdout is ``BALLBEAM-EMULATOR LISTENING 127.0.0.1:PORT``. Only loopback addresses
are accepted. ``--fault KIND@N`` injects a fault at the N-th read: ``malformed`` (one frame with
a bad checksum), ``range`` (the ball sensor reads 0.35 m from then on), ``stall`` (stops
answering), ``exit`` (the process ends), ``noack`` (ignores voltage frames from then on).
"""

from __future__ import annotations

import argparse
import gc
import ipaddress
import math
import os
import select
import socket
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass
from typing import IO, Any

import numpy as np

from ballbeam_env import dynamics
from ballbeam_env.backends import protocol as proto
from ballbeam_env.params import HardwareParams, PlantParams
from ballbeam_env.sensors import measure

__all__ = ["EmulatedRig", "Fault", "FAULTS", "EmulatorProcess", "spawn_emulator", "main"]

FAULTS = ("malformed", "range", "stall", "exit", "noack")
READY_PREFIX = "BALLBEAM-EMULATOR LISTENING "
BALL_RADIUS = 0.0127  # m, the BB01's 1/2-inch steel ball


@dataclass(frozen=True)
class Fault:
    """A fault to inject at the ``at``-th read request (1-based)."""

    kind: str
    at: int

    @classmethod
    def parse(cls, spec: str) -> Fault:
        kind, sep, at = spec.partition("@")
        if kind not in FAULTS or not sep or not at.isdigit() or int(at) < 1:
            raise ValueError(f"fault must be KIND@N with KIND in {list(FAULTS)} and N >= 1, got {spec!r}")
        return cls(kind, int(at))


class EmulatedRig:
    """The rig's firmware and plant, without I/O: :meth:`handle` one frame at time ``now``.

    Parameters
    ----------
    params : PlantParams
        Plant parameters.
    plant : {"friction", "ideal"}
        The model integrated.
    hardware : HardwareParams
        Ball-sensor noise and encoder quantisation (its ``input_delay_steps`` is not used:
        ``latency`` is the actuation delay in seconds).
    latency : float
        A voltage takes effect this long after its frame arrives, s.
    seed : int
        Seed of the sensor noise.
    theta_stop : float
        Servo hard stops at +-theta_stop, rad.
    u_limit : float
        The rig's own voltage limit, V.
    watchdog : float
        Without a valid host frame for this long, the output is set to 0 V, s.
    faults : list of Fault
        Faults to inject.
    max_step : float
        Longest integration step, s.
    """

    def __init__(
        self,
        params: PlantParams = PlantParams(),
        plant: str = "friction",
        hardware: HardwareParams = HardwareParams(),
        latency: float = 0.005,
        seed: int = 0,
        theta_stop: float = math.radians(56.0),
        u_limit: float = 10.0,
        watchdog: float = proto.RIG_WATCHDOG_S,
        faults: tuple[Fault, ...] = (),
        max_step: float = 0.005,
        now: float = 0.0,
    ):
        if plant not in dynamics.PLANTS:
            raise ValueError(f"unknown plant {plant!r}; known: {dynamics.PLANTS}")
        self.p = params
        self.plant = plant
        self.hw = hardware
        self.latency = latency
        self.rng = np.random.default_rng(seed)
        self.theta_stop = theta_stop
        self.z_end = params.L / 2 - BALL_RADIUS
        self.u_limit = u_limit
        self.watchdog = watchdog
        self.faults = {f.kind: f.at for f in faults}
        self.max_step = max_step
        # The servo rests on its lower stop and the ball on the beam's end stop below it.
        self.x = np.array([-self.z_end, 0.0, -theta_stop, 0.0])
        self.u = 0.0
        self.t = now
        self.last_frame = now
        self.pending: deque[tuple[float, float]] = deque()
        self.vseq = 0
        self.status = 0
        self.wd_tripped = False
        self.reads = 0
        self.stalled = False
        self.ignore_v = False
        self.sensor_stuck = False
        self.exit_requested = False

    # ------------------------------------------------------------------ frames
    def handle(self, line: bytes, now: float, silent_until: float | None = None) -> bytes | None:
        """Process one frame from the host, read at ``now``; the reply frame, if any.

        ``silent_until`` is the latest time the line was seen silent (the frame arrived after it);
        the watchdog judges the host's silence up to then only, so that an emulator process that
        was itself descheduled does not blame the host. Default: ``now``.
        """
        self.advance(now, now if silent_until is None else max(silent_until, self.last_frame))
        try:
            kind, fields = proto.decode(line)
        except proto.ProtocolError:
            self.status |= proto.STATUS_FRAME_ERROR
            return None
        if not fields or not isinstance(fields[0], int):
            self.status |= proto.STATUS_FRAME_ERROR
            return None
        self.last_frame = now
        seq = int(fields[0])
        if self.stalled:
            return None
        if kind == "R" and len(fields) == 1:
            self.reads += 1
            return self._on_read(seq)
        if kind == "V" and len(fields) == 2:
            if not self.ignore_v:
                u = float(fields[1]) / 1000.0
                if abs(u) > self.u_limit:
                    u = math.copysign(self.u_limit, u)
                    self.status |= proto.STATUS_CLIPPED
                self.pending.append((now + self.latency, u))
                self.vseq = seq
                self.wd_tripped = False
                self.status &= ~proto.STATUS_WATCHDOG
            return None
        if kind == "H" and len(fields) == 1:
            return None
        if kind == "I" and len(fields) == 1:
            return proto.encode("I", seq, proto.PROTOCOL_VERSION, proto.CAP_SET_STATE, "ballbeam-emulator")
        if kind == "X" and len(fields) == 5:
            self.x = np.array(fields[1:], dtype=float) * 1e-6
            self._stops()
            self.u = 0.0
            self.pending.clear()
            return self._reply(seq)
        code = 2 if kind in "RVHIX" else 1
        return proto.encode("E", seq, code)

    def _on_read(self, seq: int) -> bytes | None:
        n = self.reads
        f = self.faults
        if f.get("exit") == n:
            self.exit_requested = True
            return None
        if f.get("stall") == n:
            self.stalled = True
            return None
        if f.get("noack") == n:
            self.ignore_v = True
        if f.get("range") == n:
            self.sensor_stuck = True
        reply = self._reply(seq)
        if f.get("malformed") == n:  # corrupt the checksum of this one frame
            bad = bytearray(reply)
            bad[-2] = ord("0") if bad[-2] != ord("0") else ord("1")
            reply = bytes(bad)
        return reply

    def _reply(self, seq: int) -> bytes:
        y = measure(self.x, self.hw, self.rng) if self.hw.active else self.x[[0, 2]]
        z, th = float(y[0]), float(y[1])
        if self.sensor_stuck:
            z = 0.35  # a disconnected ball sensor sits at a rail
        status = self.status
        self.status &= ~(proto.STATUS_FRAME_ERROR | proto.STATUS_CLIPPED)
        return proto.measurement_frame(seq, z, th, self.u, self.vseq, status)

    # ------------------------------------------------------------------ plant
    def advance(self, now: float, silent_until: float | None = None) -> None:
        """Integrate the plant up to ``now``, switching the voltage at the pending times and
        tripping the watchdog if the host was silent for ``watchdog`` s by ``silent_until``."""
        heard = now if silent_until is None else silent_until
        for _ in range(100_000):  # bounded: one pass per voltage event
            if self.t >= now:
                return
            t_wd = self.last_frame + self.watchdog
            if self.wd_tripped or t_wd > heard:
                t_wd = math.inf
            t_next = min(self.pending[0][0] if self.pending else math.inf, t_wd, now)
            self._integrate(t_next)
            if t_next == t_wd and t_wd <= now:
                self.u = 0.0
                self.pending.clear()
                self.wd_tripped = True
                self.status |= proto.STATUS_WATCHDOG
            elif self.pending and self.pending[0][0] <= t_next:
                self.u = self.pending.popleft()[1]

    def _integrate(self, t_end: float) -> None:
        for _ in range(1_000_000):  # bounded: max_step-long steps up to t_end
            h = t_end - self.t
            if h <= 1e-9:
                self.t = max(self.t, t_end)
                return
            s = min(h, self.max_step)
            self.x = dynamics.step(self.x, self.u, s, self.p, self.plant, substeps=1)
            self._stops()
            self.t += s

    def _stops(self) -> None:
        x = self.x
        if abs(x[2]) > self.theta_stop:
            x[2] = math.copysign(self.theta_stop, x[2])
            if x[3] * x[2] > 0:
                x[3] = 0.0
        if abs(x[0]) > self.z_end:
            x[0] = math.copysign(self.z_end, x[0])
            if x[1] * x[0] > 0:
                x[1] = 0.0


# ---------------------------------------------------------------------- the process
def _serve(
    rig: EmulatedRig, conn: socket.socket, record: IO[str] | None, idle_timeout: float, max_time: float
) -> str:
    """Serve one connection until it closes; the reason it ended."""
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    conn.setblocking(False)
    buf = bytearray()
    start = last = silent = time.perf_counter()
    while True:  # bounded by max_time and idle_timeout
        now = time.perf_counter()
        if now - start > max_time:
            return "max time"
        if now - last > idle_timeout:
            return "idle"
        ready, _, _ = select.select([conn], [], [], 0.005)
        if not ready:
            silent = time.perf_counter()  # nothing had arrived by then
            rig.advance(silent)
            continue
        try:
            data = conn.recv(4096)
        except (ConnectionResetError, BlockingIOError, OSError):
            return "connection reset"
        if not data:
            return "connection closed"
        now = time.perf_counter()
        last = now
        buf += data
        while True:
            nl = buf.find(b"\n")
            if nl < 0:
                if len(buf) > proto.MAX_FRAME:  # garbage without newline
                    buf.clear()
                    rig.status |= proto.STATUS_FRAME_ERROR
                break
            line = bytes(buf[: nl + 1])
            del buf[: nl + 1]
            reply = rig.handle(line, now, silent)
            if record is not None:
                _record(record, now, line)
            if rig.exit_requested:
                if record is not None:
                    record.flush()
                os._exit(3)
            if reply is not None:
                try:
                    conn.sendall(reply)
                except OSError:
                    return "connection reset"


def _record(record: IO[str], now: float, line: bytes) -> None:
    try:
        kind, fields = proto.decode(line)
    except proto.ProtocolError:
        record.write(f"{now:.6f},bad,,\n")
        return
    value = fields[1] if kind == "V" and len(fields) > 1 else ""
    record.write(f"{now:.6f},{kind},{fields[0] if fields else ''},{value}\n")
    if kind == "V":
        record.flush()


def _loopback(host: str) -> str:
    try:
        ok = ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = host == "localhost"
    if not ok:
        raise SystemExit(f"emulator: --host must be a loopback address, got {host!r}")
    return host


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m ballbeam_env.backends.emulator",
        description="BallBeam rig emulator on a loopback TCP socket.",
    )
    ap.add_argument("--host", default="127.0.0.1", help="loopback address to listen on")
    ap.add_argument("--port", type=int, default=0, help="TCP port (0: pick a free one)")
    ap.add_argument("--once", action="store_true", help="exit when the first connection closes")
    ap.add_argument("--plant", choices=dynamics.PLANTS, default="friction")
    ap.add_argument("--mu-s", type=float, default=PlantParams.mu_s, help="static friction coefficient")
    ap.add_argument("--mu-r", type=float, default=PlantParams.mu_r, help="rolling friction coefficient")
    ap.add_argument("--K", type=float, default=PlantParams.K, help="servo gain, rad/(s V)")
    ap.add_argument("--tau", type=float, default=PlantParams.tau, help="servo time constant, s")
    ap.add_argument("--z-std", type=float, default=0.001, help="ball-sensor noise std, m")
    ap.add_argument(
        "--z-std-servo-end", type=float, default=0.004, help="extra noise std at the servo end, m"
    )
    ap.add_argument(
        "--encoder-counts", type=int, default=4096, help="encoder counts per revolution (0: none)"
    )
    ap.add_argument("--latency", type=float, default=0.005, help="actuation delay, s")
    ap.add_argument("--theta-stop", type=float, default=56.0, help="servo hard stops, deg")
    ap.add_argument("--u-limit", type=float, default=10.0, help="the rig's own voltage limit, V")
    ap.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    ap.add_argument("--fault", action="append", default=[], help=f"KIND@N, KIND in {list(FAULTS)}")
    ap.add_argument("--record", default=None, help="CSV of every frame received (t, type, seq, mV)")
    ap.add_argument("--accept-timeout", type=float, default=60.0, help="exit if nobody connects within, s")
    ap.add_argument("--idle-timeout", type=float, default=30.0, help="drop a silent connection after, s")
    ap.add_argument("--max-time", type=float, default=4 * 3600.0, help="longest connection, s")
    ap.add_argument(
        "--realtime-priority",
        type=int,
        default=40,
        help="SCHED_FIFO priority, as the rig's microcontroller answers in bounded time (0: none)",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run the emulator (see the module docstring)."""
    args = _parser().parse_args(argv)
    host = _loopback(args.host)
    try:
        faults = tuple(Fault.parse(f) for f in args.fault)
        params = PlantParams(K=args.K, tau=args.tau, mu_s=args.mu_s, mu_r=args.mu_r)
        hw = HardwareParams(
            z_std=args.z_std, z_std_servo_end=args.z_std_servo_end, encoder_counts=args.encoder_counts
        )
    except ValueError as exc:
        print(f"emulator: {exc}", file=sys.stderr)
        return 2
    if args.realtime_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.realtime_priority))
        except (AttributeError, OSError) as exc:
            print(
                f"emulator: SCHED_FIFO refused ({exc}); on a busy computer it may answer late",
                file=sys.stderr,
            )
    gc.collect()
    gc.freeze()  # the imports' objects stay out of later collections: short pauses while serving
    srv = socket.create_server((host, args.port))
    srv.settimeout(args.accept_timeout)
    print(f"{READY_PREFIX}{host}:{srv.getsockname()[1]}", flush=True)
    record = open(args.record, "w", buffering=1 << 14) if args.record else None  # noqa: SIM115
    try:
        for _ in range(1_000_000):  # one pass per connection
            try:
                conn, _addr = srv.accept()
            except TimeoutError:
                print("emulator: nobody connected; exiting", file=sys.stderr)
                return 0
            rig = EmulatedRig(
                params,
                args.plant,
                hw,
                args.latency,
                args.seed,
                math.radians(args.theta_stop),
                args.u_limit,
                faults=faults,
                now=time.perf_counter(),
            )
            with conn:
                reason = _serve(rig, conn, record, args.idle_timeout, args.max_time)
            print(f"emulator: connection ended ({reason})", file=sys.stderr)
            if args.once:
                return 0
        return 0
    finally:
        if record is not None:
            record.close()
        srv.close()


# ---------------------------------------------------------------------- spawning
class EmulatorProcess:
    """An emulator subprocess on a free loopback port; :meth:`stop` ends it (idempotent)."""

    def __init__(self, proc: subprocess.Popen, host: str, port: int):
        self.proc = proc
        self.host = host
        self.port = port

    @property
    def url(self) -> str:
        """The pyserial URL to connect to."""
        return f"socket://{self.host}:{self.port}"

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stop(self, timeout: float = 2.0) -> None:
        """Terminate the process (kill it if it does not exit within ``timeout``)."""
        p = self.proc
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout)
        for stream in (p.stdout, p.stderr):
            if stream is not None:
                stream.close()


def spawn_emulator(
    args: list[str] | tuple[str, ...] = (), start_timeout: float = 30.0, stderr: Any = None
) -> EmulatorProcess:
    """Start ``python -m ballbeam_env.backends.emulator --port 0 --once ARGS`` and wait until it listens.

    Raises
    ------
    RuntimeError
        If the process exits or does not report its port within ``start_timeout`` seconds.
    """
    cmd = [
        sys.executable,
        "-m",
        "ballbeam_env.backends.emulator",
        "--host",
        "127.0.0.1",
        "--port",
        "0",
        "--once",
        *args,
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=stderr, text=True)
    deadline = time.monotonic() + start_timeout
    line = ""
    try:
        while time.monotonic() < deadline:  # bounded by start_timeout
            ready, _, _ = select.select([proc.stdout], [], [], 0.1)
            if ready:
                line = proc.stdout.readline()
                break
            if proc.poll() is not None:
                break
        if not line.startswith(READY_PREFIX):
            raise RuntimeError(f"the rig emulator did not start (exit code {proc.poll()}, said {line!r})")
        host, _, port = line[len(READY_PREFIX) :].strip().rpartition(":")
        return EmulatorProcess(proc, host, int(port))
    except BaseException:
        EmulatorProcess(proc, "127.0.0.1", 0).stop()
        raise


if __name__ == "__main__":
    raise SystemExit(main())
