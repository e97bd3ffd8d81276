"""The rig wire protocol: framing, checksum, units, errors."""

import math

import pytest

from ballbeam_env.backends import protocol as proto


def test_crc_is_ccitt_false():
    assert proto.crc16(b"123456789") == 0x29B1
    assert proto.crc16(b"") == 0xFFFF


def test_encode_decode_round_trip():
    frame = proto.encode("V", 12, -4500)
    assert frame.startswith(b"$V,12,-4500*") and frame.endswith(b"\n")
    assert proto.decode(frame) == ("V", [12, -4500])
    assert proto.decode(frame.replace(b"\n", b"\r\n")) == ("V", [12, -4500])


def test_measurement_units():
    frame = proto.measurement_frame(7, z=-0.123456, theta=math.radians(-55), voltage=2.5, vseq=6, status=4)
    kind, fields = proto.decode(frame)
    m = proto.parse_measurement(kind, fields, frame)
    assert m.seq == 7 and m.vseq == 6 and m.status == 4
    assert m.z == pytest.approx(-0.123456, abs=1e-6)
    assert m.theta == pytest.approx(math.radians(-55), abs=1e-6)
    assert m.voltage == pytest.approx(2.5)
    assert "clipped" in m.status_text()


@pytest.mark.parametrize(
    "line, match",
    [
        (b"V,1,500*0000\n", "start with"),
        (b"$V,1,500\n", "checksum"),
        (b"$V,1,500*ZZZZ\n", "not hex"),
        (b"$" + b"R,1" + b"*" + b"%04X\n" % ((proto.crc16(b"R,1") + 1) & 0xFFFF), "bad checksum"),
        (b"$" + b"V,1,5x0" + b"*" + b"%04X\n" % proto.crc16(b"V,1,5x0"), "bad field"),
        (b"$" + b"1,2" + b"*" + b"%04X\n" % proto.crc16(b"1,2"), "frame type"),
        (b"$R," + b"1" * 200 + b"*0000\n", "exceeds"),
    ],
)
def test_malformed_frames_are_rejected(line, match):
    with pytest.raises(proto.ProtocolError, match=match):
        proto.decode(line)


def test_tokens_only_in_identify_frames():
    frame = proto.encode("I", 3, 1, 1, "ballbeam-emulator")
    ident = proto.parse_identity(*proto.decode(frame), frame)
    assert (ident.seq, ident.version, ident.caps, ident.name) == (3, 1, 1, "ballbeam-emulator")
    body = b"M,1,abc,0,0,0,0"
    with pytest.raises(proto.ProtocolError, match="bad field"):
        proto.decode(b"$" + body + b"*" + b"%04X\n" % proto.crc16(body))


def test_wrong_frame_for_measurement():
    frame = proto.encode("I", 3, 1, 1, "x")
    with pytest.raises(proto.ProtocolError, match="expected a measurement"):
        proto.parse_measurement(*proto.decode(frame), frame)
    err = proto.encode("E", 3, 1)
    with pytest.raises(proto.ProtocolError, match="unknown frame type"):
        proto.parse_measurement(*proto.decode(err), err)


def test_voltage_to_wire():
    assert proto.to_wire_voltage(1.2346) == 1235
    assert proto.to_wire_voltage(-10.0) == -10000
    with pytest.raises(proto.ProtocolError, match="finite"):
        proto.to_wire_voltage(math.nan)
    with pytest.raises(proto.ProtocolError, match="beyond"):
        proto.to_wire_voltage(1e3)


def test_encode_rejects_bad_input():
    with pytest.raises(proto.ProtocolError):
        proto.encode("v", 1)
    with pytest.raises(proto.ProtocolError):
        proto.encode("I", 1, "bad token!")


def test_cli_prints_framed_lines(capsys):
    assert proto.main(["V,1,500", "R,2"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [proto.decode(line.encode()) for line in out] == [("V", [1, 500]), ("R", [2])]
    assert proto.main([]) == 2
