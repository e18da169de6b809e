"""``capsule-actors ctl COMMAND``: operate a running ``capsule-actors serve``.

Commands: ``status``, ``start [--quick] [--skip STEP ...]``, ``hold``,
``resume``, ``retract``, ``abort``, ``reset``, ``shutdown``,
``events [--follow]``; ``inject --fault SPEC`` (simulated devices: a
fault from now, for drills and tests). Each sends one request on the service's socket
(``--socket``, default ``RUNS_DIR/capsule-actors.sock``) and prints the
reply; ``--json`` prints it as one JSON line (schema ``capsule-actors.ctl/1``), then
for ``events`` one line per event (``capsule-actors.ctl.event/1``): JSON Lines, keys
in docs/cli.md.

Exit codes: 0 accepted; 1 refused by the service (the reason on stderr);
2 bad input or no service on the socket.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
from pathlib import Path
from typing import Any

CONNECT_TIMEOUT_S = 5.0
REPLY_TIMEOUT_S = 15.0  # above the service's own 10 s command deadline
JSON_SCHEMA = "capsule-actors.ctl/1"
EVENT_JSON_SCHEMA = "capsule-actors.ctl.event/1"
MAX_EVENT_LINES = 10**9


def add_parser(subparsers: Any) -> None:
    from capsule_actors.commands.serve import DEFAULT_RUNS_DIR
    from capsule_actors.service.protocol import COMMANDS

    p = subparsers.add_parser("ctl", help="operate a running service (status, start, hold, ...)",
                              description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("ctl_command", choices=COMMANDS, metavar="COMMAND",
                   help=f"one of: {', '.join(COMMANDS)}")
    p.add_argument("--socket", metavar="P", help="the service's socket (default "
                   "RUNS_DIR/capsule-actors.sock)")
    p.add_argument("--runs-dir", default=DEFAULT_RUNS_DIR, metavar="DIR",
                   help=f"where the socket is, without --socket (default {DEFAULT_RUNS_DIR}/)")
    p.add_argument("--json", action="store_true",
                   help="print the reply (and events) as JSON, one document per line "
                        "(keys: docs/cli.md)")
    p.add_argument("--quick", action="store_true", help="start: the quick procedure")
    p.add_argument("--skip", action="append", default=[], metavar="STEP",
                   help="start: skip a procedure step, repeatable")
    p.add_argument("--follow", action="store_true", help="events: keep streaming")
    p.add_argument("--reason", default="", help="free text recorded with the command")
    p.add_argument("--fault", default="", metavar="SPEC",
                   help="inject (simulated devices): NAME[:DURATION][,KEY=VALUE...] from now, "
                        "e.g. serial_disconnect:2,device=robot (capsule-actors faults)")
    p.set_defaults(func=run)


def socket_path(args: argparse.Namespace) -> Path:
    from capsule_actors.service.server import SOCKET_NAME

    return Path(args.socket) if args.socket else Path(args.runs_dir) / SOCKET_NAME


def connect(path: Path) -> socket.socket:
    """A connection to the service; ``BadInput`` (exit 2) when nobody answers."""
    from capsule_actors.errors import BadInput

    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(CONNECT_TIMEOUT_S)
    try:
        sock.connect(str(path))
    except FileNotFoundError as exc:
        sock.close()
        raise BadInput(f"--socket {path}: no such socket (is capsule-actors serve running?)"
                       ) from exc
    except OSError as exc:
        sock.close()
        raise BadInput(f"--socket {path}: cannot connect ({exc.strerror or exc})") from exc
    sock.settimeout(REPLY_TIMEOUT_S)
    return sock


def request(path: Path, req: Any) -> Any:
    """One request, its reply (for scripts and benchmarks; ``BadInput`` if nobody answers)."""
    from capsule_actors.service.protocol import decode_reply, encode_line

    with connect(path) as sock:
        sock.sendall(encode_line(req))
        return decode_reply(_read_line(sock.makefile("rb")))


def run(args: argparse.Namespace) -> int:
    from capsule_actors.errors import BadInput
    from capsule_actors.service.protocol import Request, decode_reply, encode_line

    try:
        req = Request(command=args.ctl_command, skip=tuple(args.skip), quick=args.quick,
                      follow=args.follow, reason=args.reason, fault=args.fault)
    except (TypeError, ValueError) as exc:
        raise BadInput(f"ctl {args.ctl_command}: {exc}") from exc
    with connect(socket_path(args)) as sock:
        sock.sendall(encode_line(req))
        stream = sock.makefile("rb")
        line = _read_line(stream)
        reply = decode_reply(line)
        _print_reply(reply, args.json)
        if reply.ok and args.ctl_command == "events":
            if args.follow:
                sock.settimeout(None)  # the stream is open-ended; Ctrl-C ends it
            _print_events(stream, args.json)
    if not reply.ok:
        print(f"capsule-actors ctl {args.ctl_command}: refused: {reply.error}", file=sys.stderr)
        return 1
    return 0


def _read_line(stream: Any) -> bytes:
    from capsule_actors.errors import BadInput

    try:
        line = stream.readline()
    except TimeoutError as exc:
        raise BadInput(f"no reply within {REPLY_TIMEOUT_S:g} s") from exc
    if not line:
        raise BadInput("the service closed the connection without a reply")
    return line


def _as_json(struct: Any, schema: str = JSON_SCHEMA) -> str:
    import msgspec

    return json.dumps({"schema": schema, **msgspec.to_builtins(struct)})


def _print_reply(reply: Any, as_json: bool) -> None:
    if as_json:
        print(_as_json(reply), flush=True)
        return
    if reply.command == "events":
        return
    if reply.ok and reply.detail:
        print(f"{reply.command}: {reply.detail}")
    if reply.status is not None and (reply.command == "status" or reply.ok):
        print_status(reply.status)


def print_status(s: Any) -> None:
    step = f" ({s.step})" if s.step else ""
    print(f"state       {s.state}{step}: {s.reason}")
    if s.fault_reason:
        print(f"fault       {s.fault_reason} (latched: reset once the cause has cleared)")
    if s.procedure_phase:
        print(f"procedure   {s.procedure_phase}")
    print(f"procedures  {s.procedures}")
    print(f"recording   {s.recording or '(none)'}")
    print(f"safety      {s.safety or '(no event yet)'}")
    for name, d in s.devices.items():
        age = "never" if d.last_message_age_s is None else f"{d.last_message_age_s:.2f} s ago"
        print(f"device      {name:<19} {'connected' if d.connected else 'DOWN':<9} last {age}, "
              f"{d.reconnects} reconnects, {d.errors} errors" + (f"; {d.detail}"
                                                                 if d.detail else ""))
    if s.snapshot_age_s > 2.0:
        print(f"warning     status is {s.snapshot_age_s:.1f} s old: the service's loop is busy")


def _print_events(stream: Any, as_json: bool) -> None:
    import time

    from capsule_actors.service.protocol import decode_event

    for _ in range(MAX_EVENT_LINES):
        line = stream.readline()
        if not line:
            return
        ev = decode_event(line)
        if as_json:
            print(_as_json(ev, EVENT_JSON_SCHEMA), flush=True)
        else:
            stamp = time.strftime("%H:%M:%S", time.localtime(ev.wall_time_s))
            print(f"{stamp} #{ev.seq} {ev.kind:<10} {ev.text}", flush=True)
