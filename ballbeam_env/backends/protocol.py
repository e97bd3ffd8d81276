"""The serial wire protocol between the host and a do-it-yourself ball-and-beam rig.

One frame is one line of printable ASCII::

    $<TYPE>,<field>,<field>,...*<CRC>\\n

``TYPE`` is one upper-case letter, the fields are decimal integers (or, in an identify reply,
tokens of letters, digits, ``.``, ``_`` and ``-``), and ``CRC`` is the CRC-16/CCITT-FALSE
(polynomial 0x1021, initial value 0xFFFF, no reflection, no final XOR) of the bytes between
``$`` and ``*``, written as four upper-case hex digits. A frame is at most :data:`MAX_FRAME`
bytes including the newline; a ``\\r`` before the newline is accepted.

Host to rig (``seq`` is the host's frame counter, 0..65535, wrapping):

=====================================  =======================================================
``$R,seq``                             read: sample the sensors now and answer with ``M``
``$V,seq,mV``                          set the motor voltage (millivolts); no answer, the next
                                       ``M`` acknowledges it (``vseq``)
``$H,seq``                             heartbeat: feeds the rig's watchdog; no answer
``$I,seq``                             identify: answer with ``I``
``$X,seq,z_um,dz_umps,th_urad,dth_urads``  emulator only: set the state; answer with ``M``
=====================================  =======================================================

Rig to host:

=============================================  ===============================================
``$M,seq,z_um,theta_urad,mV,vseq,status``      measurement: ball position (micrometres),
                                               servo angle (microradians), voltage applied
                                               now (mV), sequence number of the last accepted
                                               ``V`` and status bits (:data:`STATUS_BITS`)
``$I,seq,version,caps,name``                   protocol version, capability bits, rig name
``$E,seq,code``                                error (:data:`ERROR_CODES`)
=============================================  ===============================================

Every valid frame from the host feeds the rig's watchdog: a rig that receives none for
:data:`RIG_WATCHDOG_S` seconds sets 0 V and raises status bit 1 until the next ``V``.
``docs/rig_protocol.md`` is the full specification (timing, examples, firmware notes).

``python -m ballbeam_env.backends.protocol "V,1,500"`` prints the framed line, to type into a
serial monitor when bringing up firmware.
"""

from __future__ import annotations

import math
import re
import sys
from dataclasses import dataclass

__all__ = [
    "PROTOCOL_VERSION",
    "MAX_FRAME",
    "RIG_WATCHDOG_S",
    "STATUS_WATCHDOG",
    "STATUS_FRAME_ERROR",
    "STATUS_CLIPPED",
    "STATUS_SENSOR_FAULT",
    "STATUS_BITS",
    "CAP_SET_STATE",
    "ERROR_CODES",
    "ProtocolError",
    "Measurement",
    "Identity",
    "crc16",
    "encode",
    "decode",
    "to_wire_voltage",
    "measurement_frame",
    "parse_measurement",
    "parse_identity",
]

PROTOCOL_VERSION = 1
MAX_FRAME = 96  # bytes, newline included
RIG_WATCHDOG_S = 0.1  # the rig sets 0 V after this long without a valid host frame, s
SEQ_MOD = 65536

STATUS_WATCHDOG = 1  # the rig's watchdog expired since the last V: output forced to 0 V
STATUS_FRAME_ERROR = 2  # the rig received a malformed frame since the last M
STATUS_CLIPPED = 4  # the rig clipped the last V to its own voltage limit
STATUS_SENSOR_FAULT = 8  # the rig's firmware flags a sensor fault
STATUS_BITS = {
    STATUS_WATCHDOG: "rig watchdog expired (no host frame for 100 ms): output forced to 0 V",
    STATUS_FRAME_ERROR: "the rig received a malformed frame from the host",
    STATUS_CLIPPED: "the rig clipped the voltage to its own limit",
    STATUS_SENSOR_FAULT: "the rig reports a sensor fault",
}
# Status bits that stop a run on the host (clipping is only counted).
STATUS_FATAL = STATUS_WATCHDOG | STATUS_FRAME_ERROR | STATUS_SENSOR_FAULT

CAP_SET_STATE = 1  # the rig can be put in a given state (the emulator)

ERROR_CODES = {1: "unknown frame type", 2: "bad field count or value", 3: "not supported"}

_FIELD = re.compile(rb"^[A-Za-z0-9._-]+$")
_INT = re.compile(rb"^-?[0-9]{1,10}$")
_TYPES_WITH_TOKENS = {"I"}
_MAX_VOLTAGE_MV = 60_000


class ProtocolError(ValueError):
    """A frame that does not follow the protocol (framing, checksum, fields)."""


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF): ``crc16(b"123456789") == 0x29B1``."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def encode(kind: str, *fields: int | str) -> bytes:
    """The frame ``$kind,fields...*CRC\\n`` as bytes."""
    if len(kind) != 1 or not ("A" <= kind <= "Z"):
        raise ProtocolError(f"frame type must be one upper-case letter, got {kind!r}")
    parts = [kind]
    for f in fields:
        if isinstance(f, bool):
            raise ProtocolError(f"frame field must be an integer or a token, got {f!r}")
        if isinstance(f, int):
            parts.append(str(f))
        else:
            s = str(f)
            if not _FIELD.match(s.encode("ascii", "replace")):
                raise ProtocolError(f"frame token {s!r} has characters outside [A-Za-z0-9._-]")
            parts.append(s)
    body = ",".join(parts).encode("ascii")
    frame = b"$" + body + b"*" + f"{crc16(body):04X}".encode("ascii") + b"\n"
    if len(frame) > MAX_FRAME:
        raise ProtocolError(f"frame of {len(frame)} bytes exceeds the {MAX_FRAME}-byte limit")
    return frame


def decode(line: bytes) -> tuple[str, list[int | str]]:
    """Check and split one frame (with or without its newline) into its type and fields.

    Integer fields are returned as ``int``; tokens (identify replies only) as ``str``.

    Raises
    ------
    ProtocolError
        On bad framing, a checksum mismatch, a bad field or an over-long frame.
    """
    raw = bytes(line)
    if len(raw) > MAX_FRAME:
        raise ProtocolError(f"frame of {len(raw)} bytes exceeds the {MAX_FRAME}-byte limit: {raw[:40]!r}...")
    s = raw.rstrip(b"\n").rstrip(b"\r")
    if not s.startswith(b"$"):
        raise ProtocolError(f"frame does not start with '$': {raw!r}")
    star = s.rfind(b"*")
    if star < 2 or len(s) - star - 1 != 4:
        raise ProtocolError(f"frame has no '*XXXX' checksum: {raw!r}")
    body, crc_txt = s[1:star], s[star + 1 :]
    try:
        crc = int(crc_txt, 16)
    except ValueError:
        raise ProtocolError(f"frame checksum {crc_txt!r} is not hex: {raw!r}") from None
    if crc != crc16(body):
        raise ProtocolError(f"bad checksum in frame {raw!r} (expected {crc16(body):04X})")
    parts = body.split(b",")
    kind = parts[0].decode("ascii", "replace")
    if len(kind) != 1 or not ("A" <= kind <= "Z"):
        raise ProtocolError(f"bad frame type {parts[0]!r} in {raw!r}")
    fields: list[int | str] = []
    for p in parts[1:]:
        if _INT.match(p):
            fields.append(int(p))
        elif kind in _TYPES_WITH_TOKENS and _FIELD.match(p):
            fields.append(p.decode("ascii"))
        else:
            raise ProtocolError(f"bad field {p!r} in frame {raw!r}")
    return kind, fields


def to_wire_voltage(u: float) -> int:
    """A voltage in V as the integer millivolts of a ``V`` frame."""
    if not math.isfinite(u):
        raise ProtocolError(f"voltage must be finite, got {u!r}")
    mv = int(round(u * 1000.0))
    if abs(mv) > _MAX_VOLTAGE_MV:
        raise ProtocolError(f"voltage {u!r} V is beyond the protocol's +-{_MAX_VOLTAGE_MV / 1000:g} V")
    return mv


@dataclass(frozen=True)
class Measurement:
    """One ``M`` frame, in SI units."""

    seq: int
    z: float  # ball position, m
    theta: float  # servo angle, rad
    voltage: float  # voltage the rig applies now, V
    vseq: int  # sequence number of the last V the rig accepted
    status: int  # status bits

    def status_text(self) -> str:
        """The set status bits, in words."""
        return "; ".join(text for bit, text in STATUS_BITS.items() if self.status & bit) or "ok"


@dataclass(frozen=True)
class Identity:
    """One ``I`` frame."""

    seq: int
    version: int
    caps: int
    name: str


def measurement_frame(seq: int, z: float, theta: float, voltage: float, vseq: int, status: int = 0) -> bytes:
    """The ``M`` frame for a measurement in SI units (what a rig's firmware sends)."""
    return encode(
        "M",
        seq % SEQ_MOD,
        int(round(z * 1e6)),
        int(round(theta * 1e6)),
        int(round(voltage * 1000.0)),
        vseq % SEQ_MOD,
        int(status),
    )


def parse_measurement(kind: str, fields: list[int | str], raw: bytes = b"") -> Measurement:
    """A decoded frame as a :class:`Measurement`; :class:`ProtocolError` unless it is a valid ``M``."""
    if kind == "E":
        code = fields[1] if len(fields) > 1 else None
        raise ProtocolError(f"the rig answered with an error frame: {ERROR_CODES.get(code, code)!r} {raw!r}")
    if kind != "M" or len(fields) != 6 or not all(isinstance(f, int) for f in fields):
        raise ProtocolError(
            f"expected a measurement frame $M,seq,z_um,theta_urad,mV,vseq,status; got {raw!r}"
        )
    seq, z_um, th_urad, mv, vseq, status = fields  # type: ignore[misc]
    if not (0 <= seq < SEQ_MOD and 0 <= vseq < SEQ_MOD and 0 <= status < 256):
        raise ProtocolError(f"measurement frame field out of range: {raw!r}")
    return Measurement(seq, z_um * 1e-6, th_urad * 1e-6, mv * 1e-3, vseq, status)  # type: ignore[operator]


def parse_identity(kind: str, fields: list[int | str], raw: bytes = b"") -> Identity:
    """A decoded frame as an :class:`Identity`; :class:`ProtocolError` unless it is a valid ``I``."""
    if kind != "I" or len(fields) != 4 or not all(isinstance(f, int) for f in fields[:3]):
        raise ProtocolError(f"expected an identify frame $I,seq,version,caps,name; got {raw!r}")
    seq, version, caps, name = fields
    return Identity(int(seq), int(version), int(caps), str(name))


def main(argv: list[str] | None = None) -> int:
    """Print the framed line for each ``TYPE,field,...`` argument (to type into a serial monitor)."""
    args = sys.argv[1:] if argv is None else argv
    if not args:
        print('usage: python -m ballbeam_env.backends.protocol "V,1,500" ["R,2" ...]', file=sys.stderr)
        return 2
    for a in args:
        kind, *rest = a.split(",")
        fields: list[int | str] = [int(f) if re.fullmatch(r"-?\d+", f) else f for f in rest]
        sys.stdout.write(encode(kind, *fields).decode("ascii"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
