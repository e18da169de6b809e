"""Wire protocols of the serial devices: pure frame encode / parse / checksum.

Three devices, specified in full in ``docs/protocols.md``:

- the robot/stage motion controller: ASCII lines ``#<seq> <CMD> <args>*<CK>\\n``
  (requests) and ``!<seq> <WORD> <fields>*<CK>\\n`` (replies), NMEA-style XOR
  checksum, integer µrad / nm on the wire;
- the Agiltron-style optical switch: 4-byte binary frames ``01 12 00 <ch>``
  (set, echoed) and ``01 11 00 00`` (query, answered ``01 11 00 <ch>``);
- the IOP controller: ASCII lines ``$<WORD>[,<field>...]*<CK>\\n``, pressure
  in integer pascals on the wire.

Nothing here does I/O. Framers are small accumulators: feed them the bytes a
port produced and they return complete candidate frames, counting every byte
they had to throw away to resynchronise. Parsers validate length, checksum and
every field and raise :class:`~capsule_actors.errors.FrameError` with a message
naming what is wrong; encoders assert on their arguments (a bad argument is a
programmer error, not bad input).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from capsule_actors.errors import FrameError

# ----------------------------------------------------------------- line framing

LINE_MAX_BYTES = 96  # longest legal line incl. start byte and "\n"; STA reply is ~75
CHECKSUM_SEPARATOR = ord("*")
LINE_END = ord("\n")
# Bytes that may appear between the start byte and "*": printable ASCII minus
# the start bytes and the separator, so a start byte always begins a frame.
_FORBIDDEN_IN_BODY = frozenset(b"#!$*")
_BODY_BYTES = frozenset(range(0x20, 0x7F)) - _FORBIDDEN_IN_BODY
WIRE_INT_MAX = 999_999_999  # nine digits: ±999 rad in µrad, ±0.999 m in nm


def xor_checksum(body: bytes) -> int:
    """NMEA-style checksum: XOR of every byte of ``body`` (0..255)."""
    value = 0
    for byte in body:
        value ^= byte
    return value


def encode_line(start: bytes, body: str) -> bytes:
    """Frame ``body`` as ``<start><body>*<CK>\\n`` with CK two upper-case hex digits."""
    assert len(start) == 1, start
    raw = body.encode("ascii")
    assert all(byte in _BODY_BYTES for byte in raw), body
    line = start + raw + b"*" + f"{xor_checksum(raw):02X}".encode("ascii") + b"\n"
    assert len(line) <= LINE_MAX_BYTES, line
    return line


def _show(frame: bytes) -> str:
    """A frame as printable text for an error message (bounded length)."""
    text = frame.decode("ascii", errors="backslashreplace")
    return repr(text if len(text) <= 60 else text[:57] + "...")


def parse_line(frame: bytes, start: bytes, what: str) -> str:
    """Validate one framed line and return its body (between start and ``*``).

    Checks, in order: start byte, line end, length, ``*`` separator, two hex
    checksum digits, allowed characters, checksum value. ``what`` names the
    device in the error message.
    """
    if not frame.startswith(start):
        raise FrameError(f"{what}: frame {_show(frame)} does not start with {start!r}")
    if not frame.endswith(b"\n"):
        raise FrameError(f"{what}: frame {_show(frame)} is not terminated by \\n")
    if len(frame) > LINE_MAX_BYTES:
        raise FrameError(f"{what}: frame of {len(frame)} bytes exceeds {LINE_MAX_BYTES}")
    line = frame[1:-1].removesuffix(b"\r")
    body, sep, checksum = line.rpartition(b"*")
    if not sep:
        raise FrameError(f"{what}: frame {_show(frame)} has no '*' checksum separator")
    if len(checksum) != 2 or any(c not in b"0123456789ABCDEF" for c in checksum):
        raise FrameError(f"{what}: frame {_show(frame)} checksum field {checksum!r} "
                         "is not two upper-case hex digits")
    bad = [c for c in body if c not in _BODY_BYTES]
    if bad:
        raise FrameError(f"{what}: frame {_show(frame)} contains illegal byte 0x{bad[0]:02X}")
    got, computed = int(checksum, 16), xor_checksum(body)
    if got != computed:
        raise FrameError(f"{what}: checksum mismatch in {_show(frame)}: "
                         f"frame says {got:02X}, computed {computed:02X}")
    return body.decode("ascii")


class LineFramer:
    """Split a byte stream into candidate lines ``<start>...\\n``.

    Resynchronisation rule: a frame begins at the *last* start byte seen
    before a ``\\n`` (start bytes never occur inside a legal body), so every
    byte before it is discarded. A line end with no start byte discards the
    line; a partial frame that grows past :data:`LINE_MAX_BYTES` without a
    line end is discarded. ``discarded_bytes`` counts every byte thrown away.
    Candidates still need :func:`parse_line`.
    """

    def __init__(self, start: bytes) -> None:
        assert len(start) == 1, start
        self._start = start[0]
        self._buffer = bytearray()
        self.discarded_bytes = 0

    def feed(self, data: bytes) -> list[bytes]:
        """Add bytes; return every complete candidate frame, in order."""
        frames: list[bytes] = []
        for byte in data:
            if byte == self._start:
                self.discarded_bytes += len(self._buffer)
                self._buffer = bytearray((byte,))
            elif not self._buffer:
                self.discarded_bytes += 1  # noise between frames
            else:
                self._buffer.append(byte)
                if byte == LINE_END:
                    frames.append(bytes(self._buffer))
                    self._buffer = bytearray()
                elif len(self._buffer) >= LINE_MAX_BYTES:
                    self.discarded_bytes += len(self._buffer)
                    self._buffer = bytearray()
        return frames

    def clear(self) -> int:
        """Drop a partial frame (e.g. before a new request); return bytes dropped."""
        dropped = len(self._buffer)
        self.discarded_bytes += dropped
        self._buffer = bytearray()
        return dropped


def parse_wire_int(text: str, field: str, what: str) -> int:
    """Parse a signed decimal wire integer, bounded by :data:`WIRE_INT_MAX`."""
    digits = text[1:] if text[:1] in ("-", "+") else text
    if not digits.isdigit() or len(digits) > 9:
        raise FrameError(f"{what}: field {field}={text!r} is not an integer of at most 9 digits")
    return int(text)


def to_wire(value: float, per_si: float, name: str) -> int:
    """SI value to a wire integer: ``round(value * per_si)`` (e.g. rad -> µrad: 1e6)."""
    if not math.isfinite(value):
        raise ValueError(f"{name}={value!r} is not finite")
    scaled = value * per_si  # may overflow to inf (e.g. 1e308 deg in rad): checked before round
    if not abs(scaled) <= WIRE_INT_MAX + 0.5:
        raise ValueError(f"{name}={value!r} exceeds the wire range ±{WIRE_INT_MAX / per_si:g}")
    count = round(scaled)
    if abs(count) > WIRE_INT_MAX:
        raise ValueError(f"{name}={value!r} exceeds the wire range ±{WIRE_INT_MAX / per_si:g}")
    return count


# ---------------------------------------------------------------- robot (ASCII)

ROBOT_REQUEST_START = b"#"
ROBOT_REPLY_START = b"!"
ROBOT_SEQ_MODULUS = 10_000  # sequence numbers 0..9999, wrapping
URAD_PER_RAD = 1e6  # angles on the wire: integer microradians
NM_PER_M = 1e9  # lengths on the wire: integer nanometres
ROBOT_STA_FIELDS = 9  # t1 t2 d3 t4 x y z ferr flags

# Fault / status bits of the STA flags field (two hex digits).
ROBOT_FLAG_ESTOP = 0x01  # emergency-stop input active: motion refused
ROBOT_FLAG_FOLLOWING = 0x02  # |following error| above the controller's threshold
ROBOT_FLAG_DRIVE = 0x04  # amplifier / motor fault
ROBOT_FLAG_MOVING = 0x10  # status only: some axis is still moving
ROBOT_FAULT_NAMES = {ROBOT_FLAG_ESTOP: "ESTOP", ROBOT_FLAG_FOLLOWING: "FOLLOWING",
                     ROBOT_FLAG_DRIVE: "DRIVE"}
ROBOT_FLAGS_DEFINED = ROBOT_FLAG_ESTOP | ROBOT_FLAG_FOLLOWING | ROBOT_FLAG_DRIVE | ROBOT_FLAG_MOVING

# Error codes of "ERR <code> <text>" replies.
ROBOT_ERR_CHECKSUM = 1
ROBOT_ERR_SYNTAX = 2
ROBOT_ERR_RANGE = 3
ROBOT_ERR_LIMIT = 4
ROBOT_ERR_ESTOP = 5
ROBOT_ERR_CODES = {ROBOT_ERR_CHECKSUM: "CHECKSUM", ROBOT_ERR_SYNTAX: "SYNTAX",
                   ROBOT_ERR_RANGE: "RANGE", ROBOT_ERR_LIMIT: "LIMIT", ROBOT_ERR_ESTOP: "ESTOP"}
ROBOT_REPLY_WORDS = ("OK", "STA", "ID", "ERR")


@dataclass(frozen=True)
class RobotRequest:
    """A parsed request (the emulator's side): sequence number, command, arguments."""

    seq: int
    command: str
    args: tuple[str, ...]


@dataclass(frozen=True)
class RobotReply:
    """A parsed, checksum-valid reply: sequence number, reply word, fields."""

    seq: int
    word: str
    fields: tuple[str, ...]


@dataclass(frozen=True)
class RobotStatus:
    """Decoded STA reply, still in wire integers (µrad, nm)."""

    t1_urad: int
    t2_urad: int
    d3_nm: int
    t4_urad: int
    x_nm: int
    y_nm: int
    z_nm: int
    following_error_nm: int
    flags: int

    def fault_text(self) -> str:
        """Names of the fault bits set, comma-separated ("" when none)."""
        return ",".join(name for bit, name in ROBOT_FAULT_NAMES.items() if self.flags & bit)


def encode_robot_request(seq: int, command: str, args: tuple[int, ...] = ()) -> bytes:
    """``#<seq> <CMD> <args...>*<CK>\\n``; integer arguments in wire units."""
    assert 0 <= seq < ROBOT_SEQ_MODULUS, seq
    assert command.isupper() or command.endswith("?"), command
    assert all(abs(a) <= WIRE_INT_MAX for a in args), args
    return encode_line(ROBOT_REQUEST_START, " ".join([str(seq), command, *map(str, args)]))


def encode_robot_reply(seq: int, word: str, fields: tuple[object, ...] = ()) -> bytes:
    """``!<seq> <WORD> <fields...>*<CK>\\n`` (the emulator's side)."""
    assert 0 <= seq < ROBOT_SEQ_MODULUS, seq
    assert word in ROBOT_REPLY_WORDS, word
    return encode_line(ROBOT_REPLY_START, " ".join([str(seq), word, *map(str, fields)]))


def _split_seq(body: str, what: str) -> tuple[int, list[str]]:
    tokens = body.split(" ")
    if len(tokens) < 2 or "" in tokens:
        raise FrameError(f"{what}: frame body {body!r} is not '<seq> <WORD> ...' "
                         "separated by single spaces")
    seq_text = tokens[0]
    if not seq_text.isdigit() or int(seq_text) >= ROBOT_SEQ_MODULUS:
        raise FrameError(f"{what}: sequence number {seq_text!r} is not 0..{ROBOT_SEQ_MODULUS - 1}")
    return int(seq_text), tokens[1:]


def parse_robot_request(frame: bytes) -> RobotRequest:
    """Validate a request frame (used by the emulator)."""
    seq, tokens = _split_seq(parse_line(frame, ROBOT_REQUEST_START, "robot request"),
                             "robot request")
    return RobotRequest(seq=seq, command=tokens[0], args=tuple(tokens[1:]))


def parse_robot_reply(frame: bytes) -> RobotReply:
    """Validate a reply frame: framing, checksum, sequence number, reply word."""
    seq, tokens = _split_seq(parse_line(frame, ROBOT_REPLY_START, "robot"), "robot")
    word = tokens[0]
    if word not in ROBOT_REPLY_WORDS:
        raise FrameError(f"robot: unknown reply word {word!r} (expected one of "
                         f"{', '.join(ROBOT_REPLY_WORDS)})")
    fields = tuple(tokens[1:])
    if word == "OK" and fields:
        raise FrameError(f"robot: OK reply carries unexpected fields {fields!r}")
    if word == "ERR" and (len(fields) < 2 or not fields[0].isdigit()):
        raise FrameError(f"robot: ERR reply {fields!r} is not 'ERR <code> <text>'")
    return RobotReply(seq=seq, word=word, fields=fields)


def decode_robot_status(reply: RobotReply) -> RobotStatus:
    """Decode and validate the fields of an STA reply."""
    if reply.word != "STA":
        raise FrameError(f"robot: expected an STA reply, got {reply.word}")
    if len(reply.fields) != ROBOT_STA_FIELDS:
        raise FrameError(f"robot: STA reply has {len(reply.fields)} fields, "
                         f"expected {ROBOT_STA_FIELDS}")
    names = ("t1_urad", "t2_urad", "d3_nm", "t4_urad", "x_nm", "y_nm", "z_nm",
             "following_error_nm")
    values = [parse_wire_int(text, name, "robot STA")
              for text, name in zip(reply.fields[:-1], names, strict=True)]
    flags_text = reply.fields[-1]
    if len(flags_text) != 2 or any(c not in "0123456789ABCDEF" for c in flags_text):
        raise FrameError(f"robot STA: flags field {flags_text!r} is not two upper-case hex digits")
    flags = int(flags_text, 16)
    if flags & ~ROBOT_FLAGS_DEFINED:
        raise FrameError(f"robot STA: reserved flag bits 0x{flags & ~ROBOT_FLAGS_DEFINED:02X} set")
    return RobotStatus(*values, flags=flags)


def robot_error_text(reply: RobotReply) -> str:
    """A readable rendering of an ERR reply: ``ERR 4 LIMIT theta2``."""
    assert reply.word == "ERR", reply
    return "ERR " + " ".join(reply.fields)


# ------------------------------------------------------------- switch (binary)

SWITCH_FRAME_BYTES = 4
SWITCH_HEADER = 0x01
SWITCH_CMD_QUERY = 0x11
SWITCH_CMD_SET = 0x12
SWITCH_CHANNELS = 2  # 1x2 switch: 1 = intraocular probe, 2 = transpupillary OCT


def encode_switch_set(channel: int, n_channels: int = SWITCH_CHANNELS) -> bytes:
    """``01 12 00 <ch>``: select ``channel`` (1-based); the switch echoes it."""
    assert 1 <= channel <= n_channels, channel
    return bytes((SWITCH_HEADER, SWITCH_CMD_SET, 0x00, channel))


def encode_switch_query() -> bytes:
    """``01 11 00 00``: ask for the channel; the answer is ``01 11 00 <ch>``."""
    return bytes((SWITCH_HEADER, SWITCH_CMD_QUERY, 0x00, 0x00))


class SwitchFramer:
    """Split a byte stream into 4-byte switch frames.

    Resynchronisation rule: a frame starts where the stream reads ``01``,
    then ``11`` or ``12``, then ``00``; any byte that cannot start such a
    prefix is discarded (one at a time) and counted in ``discarded_bytes``.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.discarded_bytes = 0

    def _prefix_ok(self) -> bool:
        checks = (lambda b: b == SWITCH_HEADER,
                  lambda b: b in (SWITCH_CMD_QUERY, SWITCH_CMD_SET),
                  lambda b: b == 0x00)
        return all(check(b) for check, b in zip(checks, self._buffer, strict=False))

    def feed(self, data: bytes) -> list[bytes]:
        """Add bytes; return every complete candidate frame, in order."""
        frames: list[bytes] = []
        for byte in data:
            self._buffer.append(byte)
            while self._buffer and not self._prefix_ok():
                del self._buffer[0]
                self.discarded_bytes += 1
            if len(self._buffer) == SWITCH_FRAME_BYTES:
                frames.append(bytes(self._buffer))
                self._buffer = bytearray()
        return frames

    def clear(self) -> int:
        """Drop a partial frame; return bytes dropped."""
        dropped = len(self._buffer)
        self.discarded_bytes += dropped
        self._buffer = bytearray()
        return dropped


def parse_switch_frame(frame: bytes, expect_cmd: int, n_channels: int = SWITCH_CHANNELS) -> int:
    """Validate a switch reply and return its channel (1..n_channels)."""
    if len(frame) != SWITCH_FRAME_BYTES:
        raise FrameError(f"switch: frame {frame.hex(' ')} has {len(frame)} bytes, "
                         f"expected {SWITCH_FRAME_BYTES}")
    header, cmd, pad, channel = frame
    if header != SWITCH_HEADER:
        raise FrameError(f"switch: frame {frame.hex(' ')} header 0x{header:02X}, expected 0x01")
    if pad != 0x00:
        raise FrameError(f"switch: frame {frame.hex(' ')} byte 2 is 0x{pad:02X}, expected 0x00")
    if cmd != expect_cmd:
        raise FrameError(f"switch: reply command byte 0x{cmd:02X}, expected 0x{expect_cmd:02X}")
    if not 1 <= channel <= n_channels:
        raise FrameError(f"switch: reply channel {channel} outside 1..{n_channels}")
    return channel


# ------------------------------------------------------------------- IOP (ASCII)

IOP_START = b"$"
IOP_TARGET_MAX_PA = 10_000  # ~75 mmHg: above any clinical infusion pressure
IOP_READING_MIN_PA = -5_000  # gauge pressure; a reading below this is not plausible
IOP_READING_MAX_PA = 20_000
IOP_ERR_CHECKSUM = 1
IOP_ERR_SYNTAX = 2
IOP_ERR_RANGE = 3


@dataclass(frozen=True)
class IOPReading:
    """Decoded PRS reply: measured and target gauge pressure, integer pascals."""

    pressure_pa: int
    target_pa: int


def encode_iop(word: str, fields: tuple[object, ...] = ()) -> bytes:
    """``$<WORD>[,<field>...]*<CK>\\n`` (requests and replies alike)."""
    assert word.replace("?", "").isalpha(), word
    return encode_line(IOP_START, ",".join([word, *map(str, fields)]))


def parse_iop(frame: bytes, what: str = "iop") -> tuple[str, tuple[str, ...]]:
    """Validate framing and checksum; return (word, fields)."""
    tokens = parse_line(frame, IOP_START, what).split(",")
    if not tokens[0]:
        raise FrameError(f"{what}: frame {_show(frame)} has an empty command word")
    return tokens[0], tuple(tokens[1:])


def decode_iop_reading(word: str, fields: tuple[str, ...]) -> IOPReading:
    """Validate a ``PRS,<pressure_pa>,<target_pa>`` reply."""
    if word != "PRS":
        raise FrameError(f"iop: expected a PRS reply, got {word!r}")
    if len(fields) != 2:
        raise FrameError(f"iop: PRS reply has {len(fields)} fields, expected 2")
    pressure_pa = parse_wire_int(fields[0], "pressure_pa", "iop PRS")
    target_pa = parse_wire_int(fields[1], "target_pa", "iop PRS")
    if not IOP_READING_MIN_PA <= pressure_pa <= IOP_READING_MAX_PA:
        raise FrameError(f"iop PRS: pressure {pressure_pa} Pa outside "
                         f"{IOP_READING_MIN_PA}..{IOP_READING_MAX_PA} Pa")
    if not 0 <= target_pa <= IOP_TARGET_MAX_PA:
        raise FrameError(f"iop PRS: target {target_pa} Pa outside 0..{IOP_TARGET_MAX_PA} Pa")
    return IOPReading(pressure_pa=pressure_pa, target_pa=target_pa)
