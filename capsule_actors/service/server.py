"""The operator socket, served on its own threads, off the actors' event loop.

A stuck actor handler blocks the event loop; it must not block ``status``.
So the socket is a :class:`socketserver.ThreadingUnixStreamServer` (one
thread per connection): ``status`` answers from the service's latest
:class:`~.protocol.Status` snapshot, ``events`` streams from the
:class:`EventLog`, and every other command is handed to the loop through
``submit`` and waited for with a deadline (a busy loop gets a timeout
reply, not a hung client).

The socket file is created owner-only (mode 0600, umask set around bind)
in the runs directory; an existing socket file is replaced only if nothing
answers on it (a second service on the same directory is refused).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import socket
import socketserver
import threading
import time
from collections.abc import Callable
from pathlib import Path

from capsule_actors.errors import BadInput
from capsule_actors.service.protocol import (
    MAX_LINE_BYTES,
    Reply,
    Request,
    ServiceEvent,
    Status,
    decode_request,
    encode_line,
)

log = logging.getLogger("capsule_actors.service")

SOCKET_NAME = "capsule-actors.sock"
SOCKET_MODE = 0o600
COMMAND_TIMEOUT_S = 10.0  # the loop takes a command within a few ms unless an actor is stuck
EVENT_HISTORY = 1000  # events kept for late followers (a procedure has a few hundred)
FOLLOW_POLL_S = 0.5  # a follower re-checks its connection this often while idle
MAX_CONNECTIONS = 32  # operator consoles; more is a runaway client
IDLE_CONNECTION_S = 3600.0  # a silent client is dropped after an hour

Submit = Callable[[Request], Reply]  # thread-safe: runs the command on the loop, waits


class EventLog:
    """Service events, numbered; thread-safe; the last :data:`EVENT_HISTORY` kept."""

    def __init__(self) -> None:
        self._events: collections.deque[ServiceEvent] = collections.deque(maxlen=EVENT_HISTORY)
        self._cond = threading.Condition()
        self._seq = 0
        self.closed = False

    def add(self, kind: str, text: str) -> ServiceEvent:
        with self._cond:
            self._seq += 1
            ev = ServiceEvent(seq=self._seq, wall_time_s=time.time(), kind=kind, text=text)
            self._events.append(ev)
            self._cond.notify_all()
        log.info("%s: %s", kind, text)
        return ev

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def since(self, seq: int, timeout_s: float) -> list[ServiceEvent]:
        """Events after ``seq``, waiting up to ``timeout_s`` for one."""
        with self._cond:
            if self._seq <= seq and not self.closed:
                self._cond.wait(timeout_s)
            return [e for e in self._events if e.seq > seq]

    def all(self) -> list[ServiceEvent]:
        with self._cond:
            return list(self._events)


class _Handler(socketserver.StreamRequestHandler):
    server: OperatorServer

    def handle(self) -> None:
        self.connection.settimeout(IDLE_CONNECTION_S)
        for _ in range(1_000_000):  # requests per connection
            try:
                line = self.rfile.readline(MAX_LINE_BYTES + 1)
            except (TimeoutError, OSError):
                return
            if not line:
                return
            if len(line) > MAX_LINE_BYTES and not line.endswith(b"\n"):
                self._reply(self._error("", f"request longer than {MAX_LINE_BYTES} bytes"))
                return  # the rest of the line is unread: drop the connection
            if not line.strip():
                continue
            if not self._one(line):
                return

    def _one(self, line: bytes) -> bool:
        try:
            req = decode_request(line)
        except ValueError as exc:
            return self._reply(self._error("", str(exc)))
        if req.command == "status":
            return self._reply(Reply(ok=True, command="status", status=self.server.status()))
        if req.command == "events":
            return self._events(req)
        try:
            reply = self.server.submit(req)
        except TimeoutError:
            reply = self._error(req.command, f"the service did not take the command within "
                                f"{COMMAND_TIMEOUT_S:g} s (busy); status still answers")
        return self._reply(reply)

    def _events(self, req: Request) -> bool:
        log_ = self.server.events
        past = log_.all()
        if not self._reply(Reply(ok=True, command="events", detail=f"{len(past)} past events")):
            return False
        for ev in past:
            if not self._send(encode_line(ev)):
                return False
        if not req.follow:
            return False  # the end of the list: the client reads to end of file
        seq = past[-1].seq if past else 0
        for _ in range(10**9):
            if self.server.stopping.is_set() or log_.closed:
                return False
            for ev in log_.since(seq, FOLLOW_POLL_S):
                seq = ev.seq
                if not self._send(encode_line(ev)):
                    return False
        return False

    def _error(self, command: str, why: str) -> Reply:
        log.warning("operator socket: refused request: %s", why)
        self.server.events.add("error", f"refused request: {why}")
        return Reply(ok=False, command=command, error=why)

    def _reply(self, reply: Reply) -> bool:
        return self._send(encode_line(reply))

    def _send(self, data: bytes) -> bool:
        try:
            self.wfile.write(data)
            self.wfile.flush()
        except OSError:  # the client hung up
            return False
        return True


class OperatorServer(socketserver.ThreadingUnixStreamServer):
    daemon_threads = True  # a follower blocked on a dead client never holds up exit
    request_queue_size = MAX_CONNECTIONS

    def __init__(self, path: Path, status: Callable[[], Status], submit: Submit,
                 events: EventLog) -> None:
        self.path = Path(path)
        self.status = status
        self.submit = submit
        self.events = events
        self.stopping = threading.Event()
        _claim(self.path)
        old = os.umask(0o177)  # the socket is born 0600: no window with wider access
        try:
            super().__init__(str(self.path), _Handler)
        finally:
            os.umask(old)
        os.chmod(self.path, SOCKET_MODE)
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self.serve_forever, name="operator-socket",
                                        kwargs={"poll_interval": 0.2}, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self.stopping.set()
        self.events.close()
        self.shutdown()
        self.server_close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


def _claim(path: Path) -> None:
    """Remove a stale socket file; refuse if a live service answers on it."""
    if not path.exists():
        return
    if not path.is_socket():
        raise BadInput(f"{path}: exists and is not a socket")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.settimeout(1.0)
        probe.connect(str(path))
    except OSError:
        path.unlink()  # nobody home: a previous service died without cleaning up
        return
    finally:
        probe.close()
    raise BadInput(f"{path}: another service is running on this runs directory")
