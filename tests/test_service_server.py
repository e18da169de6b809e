"""The operator socket on its own: mode 0600, garbage refused, a busy loop does not stop status."""

from __future__ import annotations

import json
import os
import socket
import stat
import threading
from pathlib import Path

import pytest

from capsule_actors.errors import BadInput
from capsule_actors.service.protocol import (
    MAX_LINE_BYTES,
    DeviceHealth,
    Reply,
    Request,
    Status,
    decode_reply,
)
from capsule_actors.service.server import EventLog, OperatorServer

STATUS = Status(state="ready", step="", reason="test", fault_reason="", procedure_phase="",
                recording="", recordings=(), procedures=0, safety="",
                devices={"robot": DeviceHealth(connected=True, last_message_age_s=0.0,
                                               reconnects=0, errors=0)}, pid=os.getpid())
DEADLINE_S = 30.0  # generous: a loaded 2-core machine


def _client(path: Path) -> tuple[socket.socket, object]:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(DEADLINE_S)
    s.connect(str(path))
    return s, s.makefile("rb")


def _ask(sock: socket.socket, stream: object, line: bytes) -> Reply:
    sock.sendall(line)
    return decode_reply(stream.readline())  # type: ignore[attr-defined]


@pytest.fixture
def server(tmp_path: Path):
    release = threading.Event()
    submitted: list[Request] = []

    def submit(req: Request) -> Reply:
        submitted.append(req)
        if req.command == "hold":  # a stuck event loop: nothing takes the command
            release.wait(DEADLINE_S)
            raise TimeoutError
        return Reply(ok=True, command=req.command, detail="done")

    events = EventLog()
    srv = OperatorServer(tmp_path / "s.sock", lambda: STATUS, submit, events)
    srv.start()
    yield srv, submitted, release
    release.set()
    srv.stop()


def test_socket_is_owner_only(server) -> None:
    srv, _, _ = server
    assert stat.S_IMODE(os.stat(srv.path).st_mode) == 0o600
    assert stat.S_ISSOCK(os.stat(srv.path).st_mode)


@pytest.mark.parametrize("line", [
    b"not json\n",
    b'{"command": "explode"}\n',
    b'{"command": "status", "bogus": 1}\n',
    b'{"command": "start", "skip": "cleaning"}\n',
    b"[1, 2, 3]\n",
    b"\xff\xfe\n",
])
def test_garbage_gets_an_error_reply_and_the_connection_stays_usable(server, line) -> None:
    srv, submitted, _ = server
    sock, stream = _client(srv.path)
    with sock:
        bad = _ask(sock, stream, line)
        assert not bad.ok
        assert bad.error
        good = _ask(sock, stream, b'{"command": "status"}\n')
        assert good.ok
        assert good.status == STATUS
    assert submitted == []
    assert any(e.kind == "error" for e in srv.events.all())


def test_an_overlong_request_is_refused_and_the_connection_closed(server) -> None:
    srv, _, _ = server
    sock, stream = _client(srv.path)
    with sock:
        reply = _ask(sock, stream, b"x" * (MAX_LINE_BYTES + 100) + b"\n")
        assert not reply.ok
        assert "longer" in reply.error
        assert stream.readline() == b""  # type: ignore[attr-defined]
    sock, stream = _client(srv.path)
    with sock:
        assert _ask(sock, stream, b'{"command": "status"}\n').ok


def test_a_stuck_command_does_not_stop_status(server) -> None:
    srv, submitted, release = server
    replies: list[Reply] = []

    def hold() -> None:
        sock, stream = _client(srv.path)
        with sock:
            replies.append(_ask(sock, stream, b'{"command": "hold"}\n'))

    t = threading.Thread(target=hold)
    t.start()
    for _ in range(10_000):  # until the hold is inside submit
        if submitted:
            break
        t.join(0.01)
    assert [r.command for r in submitted] == ["hold"]
    sock, stream = _client(srv.path)
    with sock:
        assert _ask(sock, stream, b'{"command": "status"}\n').status == STATUS
    assert t.is_alive()  # the hold still waits
    release.set()
    t.join(DEADLINE_S)
    assert not replies[0].ok
    assert "status still answers" in replies[0].error


def test_events_lists_past_events_then_closes(server) -> None:
    srv, _, _ = server
    srv.events.add("lifecycle", "idle -> connecting")
    srv.events.add("lifecycle", "connecting -> ready")
    sock, stream = _client(srv.path)
    with sock:
        sock.sendall(b'{"command": "events"}\n')
        lines = stream.readlines()  # type: ignore[attr-defined]
    assert decode_reply(lines[0]).ok
    assert [json.loads(x)["text"] for x in lines[1:]] == ["idle -> connecting",
                                                          "connecting -> ready"]


def test_a_live_service_on_the_same_socket_is_refused(server, tmp_path: Path) -> None:
    srv, _, _ = server
    with pytest.raises(BadInput, match="another service"):
        OperatorServer(srv.path, lambda: STATUS, lambda r: Reply(ok=True, command=""),
                       EventLog())


def test_a_stale_socket_file_is_replaced(tmp_path: Path) -> None:
    path = tmp_path / "s.sock"
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(path))
    dead.close()  # the file stays, nobody listens
    srv = OperatorServer(path, lambda: STATUS, lambda r: Reply(ok=True, command=""), EventLog())
    srv.start()
    try:
        sock, stream = _client(path)
        with sock:
            assert _ask(sock, stream, b'{"command": "status"}\n').ok
    finally:
        srv.stop()
    assert not path.exists()
