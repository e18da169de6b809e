"""The operator socket's wire format: typed messages, JSON, one per line.

A client sends one :class:`Request` per line; the service answers each with
one :class:`Reply` line. ``events`` with ``follow`` answers with a Reply,
then streams :class:`ServiceEvent` lines until the client hangs up. A line
that is not a valid Request (bad JSON, unknown command, unknown field, too
long) gets ``Reply(ok=False, error=...)`` and is logged; the connection
stays usable.
"""

from __future__ import annotations

from typing import Literal

import msgspec

COMMANDS: tuple[str, ...] = ("status", "start", "hold", "resume", "retract", "abort", "reset",
                             "shutdown", "events", "inject")
CommandName = Literal["status", "start", "hold", "resume", "retract", "abort", "reset",
                      "shutdown", "events", "inject"]
MAX_LINE_BYTES = 4096  # a request is a few dozen bytes; anything longer is garbage
MAX_STEP_NAMES = 16  # start's skip list (the procedure has seven steps)


class Request(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    command: CommandName
    skip: tuple[str, ...] = ()  # start: steps to skip
    quick: bool = False  # start: the --quick procedure (fewer poses and waypoints)
    follow: bool = False  # events: keep streaming
    reason: str = ""  # free text recorded with the operator command
    fault: str = ""  # inject (simulated devices only): NAME[:DURATION][,KEY=VALUE...] from now


class DeviceHealth(msgspec.Struct, frozen=True):
    connected: bool
    last_message_age_s: float | None  # None: nothing heard yet
    reconnects: int
    errors: int
    detail: str = ""


class Status(msgspec.Struct, frozen=True):
    state: str
    step: str
    reason: str
    fault_reason: str
    procedure_phase: str
    recording: str  # the file being written now ("" if none)
    recordings: tuple[str, ...]  # the last 100 files this service closed, oldest first
    procedures: int
    safety: str  # the supervisor's latest event, "level reason: detail"
    devices: dict[str, DeviceHealth]
    pid: int
    snapshot_age_s: float = 0.0  # since the service's loop last refreshed this (stuck: grows)


class Reply(msgspec.Struct, frozen=True):
    ok: bool
    command: str
    detail: str = ""
    error: str = ""
    status: Status | None = None


class ServiceEvent(msgspec.Struct, frozen=True):
    seq: int
    wall_time_s: float  # time.time() of the service when it happened
    kind: str  # lifecycle, operator, safety, procedure, step, device, recording, error
    text: str


_encoder = msgspec.json.Encoder()
_request_decoder = msgspec.json.Decoder(Request)
_reply_decoder = msgspec.json.Decoder(Reply)
_event_decoder = msgspec.json.Decoder(ServiceEvent)


def encode_line(msg: msgspec.Struct) -> bytes:
    return _encoder.encode(msg) + b"\n"


def decode_request(line: bytes) -> Request:
    """One request line; ``ValueError`` naming what is wrong."""
    if len(line) > MAX_LINE_BYTES:
        raise ValueError(f"request longer than {MAX_LINE_BYTES} bytes")
    try:
        req = _request_decoder.decode(line)
    except msgspec.DecodeError as exc:
        raise ValueError(f"malformed request: {exc}") from exc
    if len(req.skip) > MAX_STEP_NAMES:
        raise ValueError(f"skip: at most {MAX_STEP_NAMES} steps")
    return req


def decode_reply(line: bytes) -> Reply:
    return _reply_decoder.decode(line)


def decode_event(line: bytes) -> ServiceEvent:
    return _event_decoder.decode(line)
