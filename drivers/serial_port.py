"""One serial port, used request/reply: the seam every serial driver goes through.

:class:`SerialLink` owns a :class:`serial.Serial` opened with ``timeout=0``
(never blocks on read) and ``exclusive=True`` (``flock``, so a second process
cannot talk to the same device), and waits for data with
``anyio.wait_readable(fd)`` so reads are cancellable and need no thread. Only
opening and closing run in a worker thread: they are single system calls that
can take milliseconds on a USB adapter (``close`` may wait for output to
drain).

Every transaction runs under ``anyio.fail_after(timeout_s)``; library errors
are translated at this boundary: no reply in time -> ``DeviceTimeout``, a port
that fails to open, read or write -> ``DeviceDisconnected``. After a
disconnect the link is *lost*; the next transaction reconnects with bounded
exponential backoff (:class:`ReconnectPolicy`) and raises
``DeviceDisconnected`` naming the attempt count when the cap is reached.
Nothing is silently re-sent: the transaction that saw the disconnect fails.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import anyio
import serial

from capsule_actors.errors import DeviceDisconnected, DeviceTimeout, FrameError

T = TypeVar("T")

READ_CHUNK_BYTES = 512  # far more than one reply; the rest stays in the framer
MAX_READS_PER_TRANSACTION = 1_000  # a device that streams noise fails loudly, not forever
MAX_WRITES_PER_FRAME = 100  # partial writes of a <=96-byte frame


class Framer(Protocol):
    """What the link needs from a framer (see :mod:`capsule_actors.drivers.protocols`)."""

    discarded_bytes: int

    def feed(self, data: bytes) -> list[bytes]: ...

    def clear(self) -> int: ...


@dataclass(frozen=True)
class ReconnectPolicy:
    """Bounded exponential backoff: attempt k waits ``min(initial * 2**k, max)``."""

    max_attempts: int = 6
    initial_backoff_s: float = 0.05
    max_backoff_s: float = 1.0

    def __post_init__(self) -> None:
        assert self.max_attempts >= 1, self.max_attempts
        assert 0.0 <= self.initial_backoff_s <= self.max_backoff_s, self

    def delays_s(self) -> list[float]:
        """The wait before each attempt (the first attempt waits too: the port just went)."""
        return [min(self.initial_backoff_s * 2**k, self.max_backoff_s)
                for k in range(self.max_attempts)]


@dataclass
class LinkStats:
    """Counters a link keeps for the bench and the logs."""

    opens: int = 0
    disconnects: int = 0
    reconnect_attempts: int = 0
    drained_bytes: int = 0  # unsolicited bytes found waiting before a request
    framer_discarded_bytes: int = 0  # bytes the framer threw away to resynchronise
    stale_frames: int = 0  # valid frames that answered an earlier request
    bytes_written: int = 0
    bytes_read: int = 0
    last_error: str = field(default="")

    @property
    def discarded_bytes(self) -> int:
        """Every byte received that was not part of an accepted frame."""
        return self.drained_bytes + self.framer_discarded_bytes


class SerialLink:
    """A request/reply serial port with deadlines, exclusive open and reconnect.

    Parameters
    ----------
    port : device path (``/dev/ttyUSB0``, a ``/dev/serial/by-id`` link, a pty).
    name : device name used in error messages ("robot", "switch", "iop").
    framer : splits received bytes into candidate frames.
    baud : line rate; 8 data bits, no parity, 1 stop bit.
    timeout_s : deadline of one transaction (write the request, get the reply).
    reconnect : backoff policy after the port is lost.
    serial_factory : builds the ``serial.Serial`` (injectable for tests).
    """

    def __init__(self, port: str, *, name: str, framer: Framer, baud: int, timeout_s: float,
                 reconnect: ReconnectPolicy | None = None,
                 serial_factory: Callable[..., serial.Serial] = serial.Serial) -> None:
        assert timeout_s > 0, timeout_s
        assert baud > 0, baud
        self.port = port
        self.name = name
        self.baud = baud
        self.timeout_s = timeout_s
        self.reconnect = reconnect or ReconnectPolicy()
        self.stats = LinkStats()
        self._framer = framer
        self._serial_factory = serial_factory
        self._serial: serial.Serial | None = None
        self._lost = False  # opened once, then the port went away
        self._lock = anyio.Lock()

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    # ------------------------------------------------------------ open / close

    def _open_blocking(self) -> serial.Serial:
        return self._serial_factory(
            port=self.port, baudrate=self.baud, bytesize=serial.EIGHTBITS,
            parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE,
            timeout=0, write_timeout=0, exclusive=True)

    async def _open_once(self) -> None:
        try:
            self._serial = await anyio.to_thread.run_sync(self._open_blocking)
        except (serial.SerialException, OSError, ValueError, OverflowError) as exc:
            # pyserial's message already names the port: "could not open port P: ...";
            # ValueError / OverflowError: a line rate the port or termios refuses.
            detail = str(exc.args[-1]) if exc.args else repr(exc)
            self.stats.last_error = detail
            raise DeviceDisconnected(f"{self.name}: {detail}") from exc
        self._lost = False
        self._framer.clear()
        self.stats.opens += 1

    async def open(self) -> None:
        """Open the port (exclusively); ``DeviceDisconnected`` if that fails."""
        assert self._serial is None, "already open"
        await self._open_once()

    async def open_checked(self, handshake: Callable[[], Awaitable[T]]) -> T:
        """:meth:`open`, then ``handshake()`` (the device identifies itself); the port is
        closed again if the handshake fails or is cancelled, and its error propagates."""
        await self.open()
        try:
            return await handshake()
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """Close the port; safe to call twice and when the port is lost."""
        ser, self._serial = self._serial, None
        self._lost = False
        if ser is not None:
            with anyio.CancelScope(shield=True):
                await anyio.to_thread.run_sync(self._close_quietly, ser)

    @staticmethod
    def _close_quietly(ser: serial.Serial) -> None:
        # Closing a port that vanished: there is nothing left to release.
        with contextlib.suppress(serial.SerialException, OSError):
            ser.close()

    async def _mark_lost(self, exc: BaseException) -> DeviceDisconnected:
        await self.close()
        self._lost = True
        self.stats.disconnects += 1
        self.stats.last_error = str(exc)
        return DeviceDisconnected(f"{self.name}: lost {self.port}: {exc}")

    async def _reconnect(self) -> None:
        delays = self.reconnect.delays_s()
        last = "never tried"
        for delay_s in delays:
            await anyio.sleep(delay_s)
            self.stats.reconnect_attempts += 1
            try:
                await self._open_once()
            except DeviceDisconnected as exc:
                last = str(exc.__cause__ or exc)
                continue
            return
        self._lost = True
        raise DeviceDisconnected(
            f"{self.name}: {self.port} still gone after {len(delays)} reconnect attempts "
            f"over {sum(delays):.2f} s (last: {last})")

    async def _ensure_open(self) -> serial.Serial:
        if self._serial is None:
            if not self._lost:
                raise DeviceDisconnected(f"{self.name}: {self.port} is not open (call open())")
            await self._reconnect()
        assert self._serial is not None
        return self._serial

    # ------------------------------------------------------------------ I/O

    async def _write_all(self, ser: serial.Serial, data: bytes) -> None:
        # os.write, not ser.write: with write_timeout=0 pyserial returns after
        # one partial write, and on EAGAIN it spins; here we wait for the fd.
        view = memoryview(data)
        for _ in range(MAX_WRITES_PER_FRAME):
            try:
                written = os.write(ser.fileno(), view)
            except BlockingIOError:
                written = 0
            except OSError as exc:
                raise await self._mark_lost(exc) from exc
            self.stats.bytes_written += written
            view = view[written:]
            if not view:
                return
            await anyio.wait_writable(ser.fileno())
        raise DeviceTimeout(f"{self.name}: {self.port} accepted only part of a "
                            f"{len(data)}-byte frame after {MAX_WRITES_PER_FRAME} writes")

    async def _read_chunk(self, ser: serial.Serial) -> bytes:
        await anyio.wait_readable(ser.fileno())
        try:
            chunk = ser.read(READ_CHUNK_BYTES)
        except (serial.SerialException, OSError) as exc:
            raise await self._mark_lost(exc) from exc
        self.stats.bytes_read += len(chunk)
        return chunk

    def _drain_nowait(self, ser: serial.Serial) -> None:
        try:
            waiting = ser.read(READ_CHUNK_BYTES) if ser.in_waiting else b""
        except (serial.SerialException, OSError):
            return  # the transaction that follows reports the loss
        self.stats.drained_bytes += len(waiting)
        self._framer.clear()  # a partial frame left by an abandoned request (framer counts it)

    async def transact(self, request: bytes, accept: Callable[[bytes], T | None],
                       what: str) -> T:
        """Send ``request`` and return ``accept(frame)`` for the first frame it accepts.

        ``accept`` returns None for a valid frame that is not the answer (a
        late reply to an earlier request: counted as stale) and raises
        ``FrameError`` for a malformed one. Unsolicited bytes waiting before
        the request are drained and counted.
        """
        async with self._lock:
            ser = await self._ensure_open()
            self._drain_nowait(ser)
            try:
                with anyio.fail_after(self.timeout_s):
                    await self._write_all(ser, request)
                    return await self._await_reply(ser, accept, what)
            except TimeoutError as exc:
                raise DeviceTimeout(f"{self.name}: no reply to {what} on {self.port} "
                                    f"within {self.timeout_s:g} s") from exc
            finally:
                self.stats.framer_discarded_bytes = self._framer.discarded_bytes

    async def _await_reply(self, ser: serial.Serial, accept: Callable[[bytes], T | None],
                           what: str) -> T:
        for _ in range(MAX_READS_PER_TRANSACTION):
            for frame in self._framer.feed(await self._read_chunk(ser)):
                result = accept(frame)
                if result is not None:
                    return result
                self.stats.stale_frames += 1
        raise FrameError(f"{self.name}: no valid reply to {what} in "
                         f"{MAX_READS_PER_TRANSACTION} reads "
                         f"({self._framer.discarded_bytes} bytes discarded)")
