"""Pure frame encode / parse / checksum / resync (capsule_actors.drivers.protocols)."""

from __future__ import annotations

import math

import pytest
from capsule_actors.drivers import protocols as p

from capsule_actors.errors import FrameError


def test_serial_xor_checksum_matches_published_nmea_sentences() -> None:
    # Two textbook NMEA 0183 sentences and their published checksums.
    assert p.xor_checksum(b"GPGLL,4916.45,N,12311.12,W,225444,A,") == 0x1D
    assert p.xor_checksum(b"GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,") == 0x47


def test_serial_robot_request_round_trip() -> None:
    frame = p.encode_robot_request(42, "MOV", (1000, -2000, 5_000_000, 0))
    assert frame.startswith(b"#42 MOV 1000 -2000 5000000 0*")
    assert frame.endswith(b"\n")
    request = p.parse_robot_request(frame)
    assert request == p.RobotRequest(42, "MOV", ("1000", "-2000", "5000000", "0"))


def test_serial_robot_status_decodes_fields_and_faults() -> None:
    frame = p.encode_robot_reply(7, "STA", (1, -2, 3000, 4, 5, 6, 7, -95000, "13"))
    status = p.decode_robot_status(p.parse_robot_reply(frame))
    assert (status.t1_urad, status.d3_nm, status.following_error_nm) == (1, 3000, -95000)
    assert status.flags == 0x13
    assert status.fault_text() == "ESTOP,FOLLOWING"  # MOVING (0x10) is status, not a fault


def test_serial_robot_reply_accepts_crlf() -> None:
    frame = p.encode_robot_reply(3, "OK")
    assert p.parse_robot_reply(frame[:-1] + b"\r\n").word == "OK"


@pytest.mark.parametrize(
    ("frame", "needle"),
    [
        (b"!1 OK*00\n", "checksum mismatch"),
        (b"!1 OK\n", "no '*'"),
        (b"!1 OK*4g\n", "two upper-case hex"),
        (b"!1 OK*4F", "not terminated"),
        (p.encode_line(b"!", "12345 OK"), "sequence number '12345'"),
        (p.encode_line(b"!", "1 NOPE"), "unknown reply word 'NOPE'"),
        (p.encode_line(b"!", "1 OK 5"), "unexpected fields"),
        (p.encode_line(b"!", "1 ERR X"), "ERR <code> <text>"),
        (p.encode_line(b"!", "1  OK"), "single spaces"),
        (b"!1 O\x07K*%02X\n" % p.xor_checksum(b"1 O\x07K"), "illegal byte 0x07"),
    ],
)
def test_serial_robot_malformed_reply_names_the_problem(frame: bytes, needle: str) -> None:
    with pytest.raises(FrameError, match="robot") as info:
        p.parse_robot_reply(frame)
    assert needle in str(info.value)


def test_serial_checksum_error_states_both_values() -> None:
    good = p.encode_robot_reply(1, "OK")
    bad = good[:-3] + b"00\n"
    with pytest.raises(FrameError) as info:
        p.parse_robot_reply(bad)
    assert f"computed {p.xor_checksum(b'1 OK'):02X}" in str(info.value)
    assert "frame says 00" in str(info.value)


@pytest.mark.parametrize(
    ("fields", "needle"),
    [
        ((1, 2, 3, 4, 5, 6, 7, 8), "8 fields, expected 9"),
        ((1, 2, "x3", 4, 5, 6, 7, 8, "00"), "d3_nm='x3'"),
        ((1, 2, 3, 4, 5, 6, 7, 8, "0"), "flags field '0'"),
        ((1, 2, 3, 4, 5, 6, 7, 8, "80"), "reserved flag bits 0x80"),
        ((1, 2, 3, 4, 5, 6, 7, 1_000_000_000, "00"), "at most 9 digits"),
    ],
)
def test_serial_robot_bad_status_fields(fields: tuple[object, ...], needle: str) -> None:
    reply = p.parse_robot_reply(p.encode_robot_reply(1, "STA", fields))
    with pytest.raises(FrameError) as info:
        p.decode_robot_status(reply)
    assert needle in str(info.value)


def test_serial_line_framer_resyncs_and_counts_discarded_bytes() -> None:
    framer = p.LineFramer(b"!")
    good = p.encode_robot_reply(5, "OK")
    noise = b"\x00\xffjunk\n\r more"  # 15 bytes, no start byte
    partial = b"!4 STA 1 2"  # 10 bytes: a frame cut off by the next start byte
    frames = framer.feed(noise + partial + good[:4])
    assert frames == []
    frames = framer.feed(good[4:] + good)
    assert frames == [good, good]
    assert framer.discarded_bytes == len(noise) + len(partial)


def test_serial_line_framer_drops_overlong_line() -> None:
    framer = p.LineFramer(b"!")
    too_long = b"!" + b"A" * (p.LINE_MAX_BYTES + 10)
    good = p.encode_robot_reply(1, "OK")
    assert framer.feed(too_long + b"\n" + good) == [good]
    assert framer.discarded_bytes == len(too_long) + 1


def test_serial_to_wire_rounds_and_refuses_nonfinite() -> None:
    assert p.to_wire(1.2345674e-3, p.NM_PER_M, "d3_m") == 1_234_567
    assert p.to_wire(-0.5e-6, p.URAD_PER_RAD, "theta1_rad") == 0  # round half to even
    assert p.to_wire(math.radians(10.0), p.URAD_PER_RAD, "theta1_rad") == 174_533
    with pytest.raises(ValueError, match="theta1_rad"):
        p.to_wire(math.nan, p.URAD_PER_RAD, "theta1_rad")
    with pytest.raises(ValueError, match="wire range"):
        p.to_wire(2.0, p.NM_PER_M, "d3_m")


def test_serial_switch_frames() -> None:
    assert p.encode_switch_set(2) == bytes.fromhex("01 12 00 02")
    assert p.encode_switch_query() == bytes.fromhex("01 11 00 00")
    assert p.parse_switch_frame(bytes.fromhex("01 11 00 01"), p.SWITCH_CMD_QUERY) == 1


@pytest.mark.parametrize(
    ("hex_frame", "expect", "needle"),
    [
        ("01 12 00 07", p.SWITCH_CMD_SET, "channel 7 outside 1..2"),
        ("01 12 00 00", p.SWITCH_CMD_SET, "channel 0 outside"),
        ("01 11 00 01", p.SWITCH_CMD_SET, "command byte 0x11, expected 0x12"),
        ("02 12 00 01", p.SWITCH_CMD_SET, "header 0x02"),
        ("01 12 05 01", p.SWITCH_CMD_SET, "byte 2 is 0x05"),
        ("01 12 00", p.SWITCH_CMD_SET, "3 bytes, expected 4"),
    ],
)
def test_serial_switch_bad_frames(hex_frame: str, expect: int, needle: str) -> None:
    with pytest.raises(FrameError) as info:
        p.parse_switch_frame(bytes.fromhex(hex_frame), expect)
    assert needle in str(info.value)


def test_serial_switch_framer_resyncs_over_noise() -> None:
    framer = p.SwitchFramer()
    noise = bytes.fromhex("ff 00 01 13 12 01 00")  # "01 13" and "01 00" are false starts
    echo = p.encode_switch_set(2)
    frames = framer.feed(noise + echo[:2])
    assert frames == []
    assert framer.feed(echo[2:] + echo) == [echo, echo]
    assert framer.discarded_bytes == len(noise)


def test_serial_iop_frames() -> None:
    frame = p.encode_iop("PRS", (2000, 2133))
    assert frame.startswith(b"$PRS,2000,2133*")
    word, fields = p.parse_iop(frame)
    assert p.decode_iop_reading(word, fields) == p.IOPReading(2000, 2133)
    with pytest.raises(FrameError, match="pressure 25000 Pa outside"):
        p.decode_iop_reading("PRS", ("25000", "2000"))
    with pytest.raises(FrameError, match="1 fields, expected 2"):
        p.decode_iop_reading("PRS", ("2000",))
    with pytest.raises(FrameError, match="expected a PRS reply"):
        p.decode_iop_reading("TGT", ("2000", "1"))
    with pytest.raises(FrameError, match="checksum mismatch"):
        p.parse_iop(frame.replace(b"2000", b"2001"))
