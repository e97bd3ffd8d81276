"""The serial driver: a do-it-yourself rig (a microcontroller) speaking :mod:`.protocol`.

Any pyserial URL works (``serial_for_url``): a device such as ``/dev/ttyACM0`` or ``COM3``,
``socket://127.0.0.1:PORT`` for the emulator or a serial-to-TCP bridge, ``loop://`` and so on.
Each control tick costs one ``R`` (read) and one ``V`` (voltage) frame from the host and one
``M`` frame from the rig: about 80 bytes, so 115200 baud leaves about 5 ms of the 10 ms period
for the round trip; use a native-USB board or a faster baud rate where you can.
"""

from __future__ import annotations

import math
import select
import socket
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ballbeam_env.backends import protocol as proto
from ballbeam_env.backends.rig_driver import RigDriver
from ballbeam_env.backends.rig_errors import DriverError, FrameError, LinkLost, RigTimeout

__all__ = ["SerialDriver"]

_POLL = 0.002  # pyserial read timeout per call, s; the driver's own deadlines bound the waits


class SerialDriver(RigDriver):
    """A rig on a serial link (or a pyserial URL) speaking the BallBeam wire protocol.

    Parameters
    ----------
    url : str
        Port name or pyserial URL (``"/dev/ttyACM0"``, ``"socket://127.0.0.1:5555"``).
    baudrate : int
        Serial baud rate (ignored by sockets and native-USB boards).
    timeout : float
        The rig must answer a read within this many seconds.
    connect_timeout : float
        Time allowed for the rig to answer the identify frame after the port opens (boards that
        reboot when the port opens, such as an Arduino Uno, need about 2 s).
    """

    name = "serial"

    def __init__(self, url: str, baudrate: int = 115200, timeout: float = 0.05, connect_timeout: float = 5.0):
        if not isinstance(url, str) or not url:
            raise ValueError(f"serial port must be a port name or pyserial URL, got {url!r}")
        self.url = url
        self.baudrate = int(baudrate)
        self.timeout = float(timeout)
        self.connect_timeout = float(connect_timeout)
        self._port: Any = None
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self._seq = 0
        self._last_vseq: int | None = None
        self.identity: proto.Identity | None = None
        self.can_set_state = False
        self.frames_sent = 0
        self.frames_received = 0
        self.last_voltage_sent: float | None = None

    # ------------------------------------------------------------------ RigDriver
    def open(self) -> None:
        if self._port is not None:
            return
        import serial  # pyserial

        try:
            # No write timeout: pyserial reports one whenever the writer was descheduled for longer,
            # even after a complete write; a rig that stops reading is caught by the read timeout.
            self._port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=_POLL)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkLost(f"cannot open the rig's port {self.url!r}: {exc}") from exc
        sock = getattr(self._port, "_socket", None)
        if isinstance(sock, socket.socket):  # small frames must not wait for Nagle's algorithm
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sock = sock
        self._identify()

    def read(self) -> tuple[float, float]:
        seq = self._send("R")
        m = self._measurement(seq, "read")
        return m.z, m.theta

    def write(self, u: float) -> None:
        mv = proto.to_wire_voltage(u)
        self.last_voltage_sent = mv / 1000.0
        self._last_vseq = self._send("V", mv)

    def heartbeat(self) -> None:
        """Feed the rig's watchdog without a read or a new voltage (the ``H`` frame)."""
        self._send("H")

    def set_state(self, x: NDArray) -> tuple[float, float]:
        if not self.can_set_state:
            raise DriverError(f"the rig at {self.url} cannot be put in a given state (it is not an emulator)")
        x = np.asarray(x, dtype=float)
        seq = self._send("X", *(int(round(v * 1e6)) for v in x))
        m = self._measurement(seq, "set-state")
        return m.z, m.theta

    def describe(self) -> dict[str, Any]:
        ident = self.identity
        return {
            "driver": "serial",
            "url": self.url,
            "baudrate": self.baudrate,
            "rig_name": ident.name if ident else None,
            "protocol_version": ident.version if ident else None,
        }

    def close(self) -> None:
        port, self._port = self._port, None
        self._sock = None
        if port is not None:
            try:
                port.close()
            except Exception:  # noqa: BLE001 - closing a dead link
                pass

    # ------------------------------------------------------------------ frames
    def _identify(self) -> None:
        deadline = time.perf_counter() + self.connect_timeout
        last_error: Exception | None = None
        while time.perf_counter() < deadline:  # bounded by connect_timeout
            seq = self._send("I")
            try:
                kind, fields, raw = self._frame(min(deadline, time.perf_counter() + 0.25))
                ident = proto.parse_identity(kind, fields, raw)
            except (RigTimeout, FrameError, proto.ProtocolError) as exc:  # booting, or noise on the line
                last_error = exc
                continue
            if ident.seq != seq:
                continue
            if ident.version != proto.PROTOCOL_VERSION:
                self.close()
                raise FrameError(
                    f"the rig speaks protocol version {ident.version}; this host speaks "
                    f"{proto.PROTOCOL_VERSION}"
                )
            self.identity = ident
            self.can_set_state = bool(ident.caps & proto.CAP_SET_STATE)
            return
        self.close()
        raise RigTimeout(
            f"the rig at {self.url} did not identify itself within {self.connect_timeout:g} s "
            f"(last: {last_error})"
        )

    def _send(self, kind: str, *fields: int) -> int:
        if self._port is None:
            raise LinkLost("the rig's port is closed")
        self._seq = (self._seq + 1) % proto.SEQ_MOD
        frame = proto.encode(kind, self._seq, *fields)
        import serial

        try:
            if self._sock is not None:
                self._sock.sendall(frame)
            else:
                self._port.write(frame)
        except (BlockingIOError, serial.SerialTimeoutException) as exc:
            raise RigTimeout(f"the rig does not take frames any more (its input is full): {exc}") from exc
        except (serial.SerialException, OSError) as exc:
            raise LinkLost(f"writing to the rig failed: {exc}") from exc
        self.frames_sent += 1
        return self._seq

    def _measurement(self, seq: int, what: str) -> proto.Measurement:
        kind, fields, raw = self._frame(time.perf_counter() + self.timeout, what)
        try:
            m = proto.parse_measurement(kind, fields, raw)
        except proto.ProtocolError as exc:
            raise FrameError(str(exc)) from exc
        if m.seq != seq:
            raise FrameError(f"out-of-sequence answer: expected #{seq}, got #{m.seq}: {bytes(raw)!r}")
        if m.status & proto.STATUS_FATAL:
            raise DriverError(f"the rig reports: {m.status_text()} (status {m.status})")
        if self._last_vseq is not None and m.vseq != self._last_vseq:
            raise FrameError(
                f"the rig did not acknowledge voltage command #{self._last_vseq} "
                f"(its last accepted is #{m.vseq})"
            )
        if not (math.isfinite(m.z) and math.isfinite(m.theta)):
            raise FrameError(f"non-finite measurement {bytes(raw)!r}")
        return m

    def _frame(self, deadline: float, what: str = "frame") -> tuple[str, list[int | str], bytes]:
        """The next complete frame before ``deadline`` (perf_counter time)."""
        import serial

        port = self._port
        if port is None:
            raise LinkLost("the rig's port is closed")
        buf = self._buf
        while True:  # bounded by the deadline; each read waits at most _POLL
            nl = buf.find(b"\n")
            if nl >= 0:
                raw = bytes(buf[: nl + 1])
                del buf[: nl + 1]
                self.frames_received += 1
                try:
                    kind, fields = proto.decode(raw)
                except proto.ProtocolError as exc:
                    raise FrameError(str(exc)) from exc
                return kind, fields, raw
            if len(buf) > proto.MAX_FRAME:
                junk = bytes(buf[:40])
                buf.clear()
                raise FrameError(f"no end of frame within {proto.MAX_FRAME} bytes: {junk!r}...")
            # Past the deadline, still take what has arrived: a host that was descheduled for a while
            # must not call a rig that answered in time silent.
            expired = time.perf_counter() > deadline
            chunk = self._read_some(port, serial, 0.0 if expired else _POLL)
            if expired and not chunk:
                raise RigTimeout(f"no answer to the {what} request within {self.timeout * 1e3:.0f} ms")
            buf += chunk

    def _read_some(self, port: Any, serial: Any, wait: float) -> bytes:
        """Whatever bytes arrive within ``wait`` seconds (at most _POLL; possibly none)."""
        sock = self._sock
        try:
            if sock is not None:  # socket:// URLs: one select and one recv per chunk, not per byte
                ready, _, _ = select.select([sock], [], [], wait)
                if not ready:
                    return b""
                data = sock.recv(4096)
                if not data:
                    raise LinkLost("the rig closed the connection")
                return data
            n = port.in_waiting
            if n > 0:
                return port.read(n)
            return port.read(1) if wait > 0 else b""
        except BlockingIOError:
            return b""
        except (serial.SerialException, OSError) as exc:
            raise LinkLost(f"reading from the rig failed: {exc}") from exc
