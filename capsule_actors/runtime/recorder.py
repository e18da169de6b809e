"""The MCAP recorder: encode on the loop, write in a separate process.

On the event loop, :meth:`Recorder.write` appends one ready-made MCAP Message
record (header packed with :mod:`struct`, payload already MessagePack) to a
batch; nothing else happens per message. A batch is handed to the writer
process (:mod:`capsule_actors.runtime._writer`) through a pipe when it reaches
``batch_bytes`` and at every flush tick (``flush_interval_s``, default 100 ms
of the run's clock), which also makes the writer close and flush the chunk.
So a crash of the run loses at most one flush interval of messages.

Pipe writes are non-blocking. Bytes the pipe cannot take wait in a pending
buffer bounded by ``buffer_limit_bytes``. When a batch would overflow it, the
``full_policy`` decides: ``"block"`` waits for the writer (lossless; the
default under the virtual clock, where waiting costs no simulated time) or
``"drop"`` discards the batch and counts its messages in
:attr:`RecorderStats.dropped_messages` (the default live, so a slow disk cannot
stall control). Drops are also reported in the ``capsule_actors.run_end``
metadata record.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import struct
import subprocess
import sys
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import msgspec

from capsule_actors.errors import RecordingError
from capsule_actors.messages import Message
from capsule_actors.runtime import _writer
from capsule_actors.runtime.codec import (
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    bulk_field,
    json_schema,
    schema_name,
)
from capsule_actors.runtime.records import CHAIN_TOPIC, ChainCheckpoint

if TYPE_CHECKING:
    from capsule_actors.runtime.clock import Clock

# opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED_BYTES = 2 + 4 + 8 + 8
_OPCODE_MESSAGE = 0x05
# Each flush tick closes a chunk and (lossless "block" policy) waits until the
# writer has the previous tick's chunk in the file: a crash loses at most the
# last two intervals of clock time, CRASH_LOSS_BOUND_S.
FLUSH_INTERVAL_S = 0.04
CRASH_LOSS_BOUND_S = 0.1
assert 2 * FLUSH_INTERVAL_S < CRASH_LOSS_BOUND_S
BATCH_BYTES = 256 * 1024  # hand-off size between ticks: ~2k A-scans, ~4 ms of pipe time
# A full V-scan (201 x 201 x 1024 uint8) is one 41.4 MB message: room for three, so
# a live run never drops one (or the small messages behind it) while the previous
# drains; ~6 s of the 5-stage bench at full rate.
BUFFER_LIMIT_BYTES = 128 * 1024 * 1024
LARGE_MESSAGE_BYTES = 1024 * 1024  # sent by reference, in a batch of its own
COALESCE_BYTES = 1024 * 1024  # small parts are joined up to this before a pipe write
WRITER_NICE_LIVE = 10
DRAIN_POLL_S = 0.002  # live: pump the pending buffer this often while it is not empty
PIPE_BYTES = 1024 * 1024  # Linux default max for F_SETPIPE_SZ without privileges
WRITER_EXIT_TIMEOUT_S = 60.0
STALL_POLL_S = 0.1
STALL_POLLS_MAX = 300  # 30 s without the writer taking a byte: give it up as dead
MAX_CHANNELS = 65_535  # MCAP channel ids are u16
assert CHAIN_TOPIC == _writer.CHAIN_TOPIC
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
assert BATCH_BYTES < BUFFER_LIMIT_BYTES
assert BATCH_BYTES < _writer.MAX_FRAME_BYTES


@dataclass
class RecorderStats:
    """What the recorder did; ``dropped_messages`` > 0 means the file is incomplete.

    ``messages`` counts messages handed to the writer's pipe; if the writer is
    killed, what it had not written yet (at most one flush interval plus the
    pipe's contents) is lost with it.
    """

    messages: int = 0
    bytes_sent: int = 0
    batches: int = 0
    dropped_messages: int = 0
    dropped_batches: int = 0
    blocked_waits: int = 0
    max_pending_bytes: int = 0
    writer_failed: bool = False
    writer_exit_code: int | None = None
    ack_waits: int = 0  # flush ticks that waited for the writer's previous chunk


class _Pending:
    """Bytes waiting for the pipe: small parts coalesced, large ones kept by reference.

    Appending never copies a part of :data:`LARGE_MESSAGE_BYTES` or more (a
    41 MB V-scan copied three times on the loop stalled it ~100 ms, measured).
    """

    __slots__ = ("_chunks", "_head_at", "_len")

    def __init__(self) -> None:
        self._chunks: deque[bytes | bytearray] = deque()
        self._head_at = 0  # bytes of the first chunk already written
        self._len = 0

    def __len__(self) -> int:
        return self._len

    def append(self, part: bytes | bytearray) -> None:
        if not part:
            return
        self._len += len(part)
        tail = self._chunks[-1] if self._chunks else None
        if (len(part) < LARGE_MESSAGE_BYTES and isinstance(tail, bytearray)
                and len(tail) < COALESCE_BYTES):
            tail += part
        elif len(part) < LARGE_MESSAGE_BYTES:
            self._chunks.append(bytearray(part))
        else:
            self._chunks.append(part)

    def write_to(self, fd: int) -> int:
        """One non-blocking ``os.write`` of the first chunk; returns bytes written."""
        head = self._chunks[0]
        with memoryview(head) as view:
            written = os.write(fd, view[self._head_at:])
        self._head_at += written
        self._len -= written
        if self._head_at == len(head):
            self._chunks.popleft()
            self._head_at = 0
        return written

    def clear(self) -> None:
        self._chunks.clear()
        self._head_at = 0
        self._len = 0


class Recorder:
    """Records to ``path`` (which must not exist) through a writer process.

    ``writer_nice`` lowers the writer's CPU priority (live runs: compressing a
    V-scan takes ~0.7 s of CPU that the control loop should win on 2 cores).
    """

    def __init__(self, path: str | Path, *, full_policy: str = "block",
                 flush_interval_s: float = FLUSH_INTERVAL_S, batch_bytes: int = BATCH_BYTES,
                 buffer_limit_bytes: int = BUFFER_LIMIT_BYTES, writer_nice: int = 0) -> None:
        if full_policy not in ("block", "drop"):
            raise ValueError(f"full_policy {full_policy!r} is not 'block' or 'drop'")
        assert 0 < flush_interval_s <= 10.0, flush_interval_s
        assert 0 < batch_bytes < buffer_limit_bytes, (batch_bytes, buffer_limit_bytes)
        self.path = Path(path)
        if self.path.exists():
            raise RecordingError(f"{self.path}: already exists; the recorder never overwrites")
        if not self.path.parent.is_dir():
            raise RecordingError(f"{self.path.parent}: no such directory")
        self.full_policy = full_policy
        self.flush_interval_s = flush_interval_s
        self.stats = RecorderStats()
        self._batch_bytes = batch_bytes
        self._limit = buffer_limit_bytes
        self._encoder = msgspec.msgpack.Encoder()
        self._schemas: dict[type[Message], int] = {}
        self._channels: dict[str, int] = {}
        self._buf = bytearray()
        self._n = 0
        self._start_ns = 0
        self._end_ns = 0
        self._counts: list[int] = [0]
        self._pending = _Pending()
        self._queued_bytes = 0  # total bytes ever appended to _pending
        # (end of frame in queued bytes, messages in it) for frames not fully sent yet
        self._unsent: deque[tuple[int, int]] = deque()
        self._closed = False
        self._flush_token = 0  # FLUSH frames sent
        self._acked = 0  # highest FLUSH token the writer has in the file
        # Run the writer as a script (-P: no script dir on sys.path): it then
        # imports only mcap/zstandard/msgspec, not this package, and starts fast.
        assert 0 <= writer_nice <= 19, writer_nice
        nice = ["--nice", str(writer_nice)] if writer_nice else []
        ack_read, ack_write = os.pipe()
        # SIGINT/SIGTERM are for the main process, which stops the graph and
        # finishes the file: the writer starts with them blocked (and ignores them),
        # so Ctrl-C to the terminal's process group cannot tear the file.
        old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-P", _writer.__file__, str(self.path), *nice,
                 "--ack-fd", str(ack_write)],
                stdin=subprocess.PIPE, bufsize=0, pass_fds=(ack_write,))
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
            os.close(ack_write)
        self._ack_fd = ack_read
        os.set_blocking(ack_read, False)
        assert self._proc.stdin is not None
        self._fd = self._proc.stdin.fileno()
        with contextlib.suppress(OSError, AttributeError):
            import fcntl

            fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)  # type: ignore[attr-defined]
        os.set_blocking(self._fd, False)
        self._frame(_writer.K_START, {"library": "capsule-actors recorder"})
        self.add_channel(CHAIN_TOPIC, ChainCheckpoint)  # the writer fills it

    # ------------------------------------------------------------- set-up

    def add_channel(self, topic: str, msg_type: type[Message],
                    metadata: dict[str, str] | None = None) -> int:
        """Register ``topic`` (once) with ``msg_type``'s JSON Schema; return its channel id."""
        assert topic not in self._channels, topic
        assert len(self._channels) < MAX_CHANNELS
        schema_id = self._schemas.get(msg_type)
        if schema_id is None:
            schema_id = len(self._schemas) + 1
            self._schemas[msg_type] = schema_id
            self._frame(_writer.K_SCHEMA, {"id": schema_id, "name": schema_name(msg_type),
                                           "encoding": SCHEMA_ENCODING}, json_schema(msg_type))
        channel_id = len(self._channels) + 1
        self._channels[topic] = channel_id
        self._counts.append(0)
        metadata = dict(metadata or {})
        field = bulk_field(msg_type)
        encoding = MESSAGE_ENCODING
        if field is not None:  # the writer packs this field (read_recording restores it)
            metadata[_writer.PACKING_KEY] = f"{_writer.PACKING_NONZERO}:{field}"
            encoding = _writer.PACKED_MESSAGE_ENCODING  # not MessagePack on the wire
        self._frame(_writer.K_CHANNEL, {"id": channel_id, "topic": topic,
                                        "message_encoding": encoding,
                                        "schema_id": schema_id, "metadata": metadata})
        return channel_id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write an MCAP Metadata record (between chunks)."""
        self.flush(close_chunk=False)
        self._frame(_writer.K_METADATA, {"name": name, "data": data})

    # ------------------------------------------------------------- hot path

    def write(self, channel_id: int, log_time_ns: int, sequence: int, data: bytes) -> None:
        """Queue one message (already encoded). Never blocks except to hand off a full batch."""
        header = _MESSAGE_HEADER.pack(_OPCODE_MESSAGE, _MESSAGE_FIXED_BYTES + len(data),
                                      channel_id, sequence & 0xFFFFFFFF, log_time_ns, log_time_ns)
        if len(data) >= LARGE_MESSAGE_BYTES:
            self._write_large(channel_id, log_time_ns, header, data)
            return
        buf = self._buf
        buf += header
        buf += data
        if self._n == 0:
            self._start_ns = log_time_ns
        self._n += 1
        self._end_ns = log_time_ns
        self._counts[channel_id] += 1
        if len(buf) >= self._batch_bytes:
            self._send_batch()

    def _write_large(self, channel_id: int, log_time_ns: int, header: bytes,
                     data: bytes) -> None:
        """A large message (a V-scan) goes out as its own batch, never copied on the loop."""
        if self._n:
            self._send_batch()
        meta = {"n": 1, "start": log_time_ns, "end": log_time_ns, "counts": {channel_id: 1}}
        self.stats.batches += 1
        if self._room_for(len(header) + len(data)):
            self.stats.messages += 1
            self._frame(_writer.K_MESSAGES, meta, header, data)
            self._unsent.append((self._queued_bytes, 1))
        else:
            self.stats.dropped_messages += 1
            self.stats.dropped_batches += 1

    def flush(self, close_chunk: bool = True) -> None:
        """Hand the batch to the writer; with ``close_chunk`` the writer also ends its chunk."""
        if self._n:
            self._send_batch()
        if close_chunk:
            self._flush_token += 1
            self._frame(_writer.K_FLUSH, {"token": self._flush_token})
        self._pump()
        self._read_acks()

    async def run_flusher(self, clock: Clock) -> None:
        """Task body: flush every ``flush_interval_s`` of ``clock`` time until cancelled.

        On the virtual clock with the lossless policy each tick then waits (the
        loop stalls, clock time does not pass) until the previous tick's chunk is
        in the file, which bounds a crash's loss by clock time, not bytes. On the
        wall clock that wait would stall control (and the bench), so it is not made.
        """
        interval_ns = round(self.flush_interval_s * 1e9)
        next_ns = clock.now_ns() + interval_ns
        while True:
            await clock.sleep_until(next_ns)
            self.flush()
            if self.full_policy == "block" and clock.virtual:
                self.wait_written(self._flush_token - 1)
            next_ns += interval_ns

    def wait_written(self, token: int) -> None:
        """Block until the writer acknowledged FLUSH ``token`` (its chunk is in the file)."""
        stalled_polls = 0
        while self._acked < token and not self.stats.writer_failed:
            before = (self._acked, len(self._pending))
            wants_write = [self._fd] if self._pending else []
            readable, writable, _ = select.select([self._ack_fd], wants_write, [], STALL_POLL_S)
            if writable:
                self._pump()
            if readable:
                self._read_acks()
            if (self._acked, len(self._pending)) != before:
                stalled_polls = 0
                continue
            stalled_polls += 1
            if stalled_polls >= STALL_POLLS_MAX:
                self._writer_died()
        self.stats.ack_waits += 1

    def _read_acks(self) -> None:
        """Take the writer's acks that have arrived (never blocks)."""
        while True:
            try:
                raw = os.read(self._ack_fd, 64 * _writer.ACK.size)
            except BlockingIOError:
                return
            except OSError:
                return
            if not raw:
                return  # the writer closed its end (exited)
            assert len(raw) % _writer.ACK.size == 0, len(raw)  # 8-byte writes are atomic
            self._acked = max(self._acked, _writer.ACK.unpack_from(raw, len(raw) - 8)[0])

    async def run_drainer(self) -> None:
        """Task body (wall clock): keep the pipe fed between flush ticks until cancelled.

        Without it the pending buffer drains only when the next batch or flush
        comes (~1 MiB, the pipe's size, each time): a V-scan of 41 MB would sit
        there for seconds and push the small messages behind it over the limit.
        """
        import anyio

        while True:
            if self._pending and not self.stats.writer_failed:
                await anyio.wait_writable(self._fd)
                self._pump()
            else:
                await anyio.sleep(DRAIN_POLL_S)

    def close(self) -> RecorderStats:
        """Send everything, tell the writer to finish, wait for it; idempotent."""
        if self._closed:
            return self.stats
        self._closed = True
        if self._n:
            self._send_batch()
        self._frame(_writer.K_FINISH, None)
        self._drain_blocking()
        with contextlib.suppress(OSError):
            os.close(self._fd)
        self._proc.stdin = None  # fd closed above; keep Popen from closing it again
        try:
            self.stats.writer_exit_code = self._proc.wait(timeout=WRITER_EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self.stats.writer_exit_code = self._proc.wait()
        if self.stats.writer_exit_code != 0:
            self.stats.writer_failed = True
        with contextlib.suppress(OSError):
            os.close(self._ack_fd)
        return self.stats

    @property
    def writer_pid(self) -> int:
        """Process id of the writer process."""
        return self._proc.pid

    def kill_writer(self) -> None:
        """Kill the writer process (tests of the crash bound); later writes are counted lost."""
        self._proc.kill()
        self._proc.wait()

    # ------------------------------------------------------------- internals

    def _send_batch(self) -> None:
        counts = {i: c for i, c in enumerate(self._counts) if c}
        meta = {"n": self._n, "start": self._start_ns, "end": self._end_ns, "counts": counts}
        n = self._n
        data = self._buf
        self._buf = bytearray()
        self._n = 0
        self._counts = [0] * len(self._counts)
        self.stats.batches += 1
        if self._room_for(len(data)):
            self.stats.messages += n
            self._frame(_writer.K_MESSAGES, meta, data)
            self._unsent.append((self._queued_bytes, n))
        else:
            self.stats.dropped_messages += n
            self.stats.dropped_batches += 1

    def _room_for(self, nbytes: int) -> bool:
        if self.stats.writer_failed:
            return False
        if len(self._pending) + nbytes <= self._limit:
            return True
        self._pump()
        if len(self._pending) + nbytes <= self._limit:
            return True
        if self.full_policy == "drop":
            return False
        self.stats.blocked_waits += 1
        self._drain_blocking()
        return not self.stats.writer_failed

    def _frame(self, kind: int, meta: dict | None, *parts: bytes | bytearray) -> None:
        raw_meta = self._encoder.encode(meta) if meta is not None else b""
        if self.stats.writer_failed:
            return
        size = sum(len(p) for p in parts)
        self._pending.append(_writer.FRAME.pack(kind, len(raw_meta), size))
        self._pending.append(raw_meta)
        for part in parts:
            self._pending.append(part)
        self._queued_bytes += _writer.FRAME.size + len(raw_meta) + size
        self.stats.max_pending_bytes = max(self.stats.max_pending_bytes, len(self._pending))
        if len(self._pending) >= self._batch_bytes:
            self._pump()

    def _pump(self) -> None:
        """Write what the pipe takes now, without blocking."""
        while self._pending and not self.stats.writer_failed:
            try:
                written = self._pending.write_to(self._fd)
            except BlockingIOError:
                return
            except OSError:  # BrokenPipeError and kin: the writer died
                self._writer_died()
                return
            self.stats.bytes_sent += written
            while self._unsent and self._unsent[0][0] <= self.stats.bytes_sent:
                self._unsent.popleft()

    def _drain_blocking(self) -> None:
        """Wait until the pipe took everything; a writer stalled for the cap counts as dead."""
        stalled_polls = 0
        while self._pending and not self.stats.writer_failed:
            before = len(self._pending)
            _, writable, _ = select.select([], [self._fd], [], STALL_POLL_S)
            if writable:
                self._pump()
            if len(self._pending) < before:
                stalled_polls = 0
                continue
            stalled_polls += 1
            if stalled_polls >= STALL_POLLS_MAX:
                self._writer_died()  # no byte taken for STALL_POLLS_MAX x STALL_POLL_S

    def _writer_died(self) -> None:
        """Messages not yet in the pipe are lost: move them from ``messages`` to dropped."""
        self.stats.writer_failed = True
        self._pending.clear()
        lost = sum(n for _end, n in self._unsent)
        self._unsent.clear()
        self.stats.messages -= lost
        self.stats.dropped_messages += lost
