"""Clocks: wall time for live runs, a virtual-time asyncio loop for simulation.

No actor or driver reads system time: they get a :class:`Clock`. The
:class:`VirtualEventLoop` is a ``SelectorEventLoop`` whose ``time()`` is a
virtual integer-nanosecond counter; when every task waits and no file
descriptor is ready, it jumps straight to the next timer. Same-instant wake-ups
run in a fixed order (asyncio's FIFO ready queue), so a simulated run is
deterministic. Threads run in real time and break this: do not use
``anyio.to_thread`` under the virtual loop.
"""

from __future__ import annotations

import asyncio
import selectors
import time
from collections.abc import Awaitable, Callable
from functools import partial
from typing import Any, Protocol, TypeVar

import anyio

T = TypeVar("T")

NS_PER_S = 1_000_000_000
# Real seconds a virtual loop with no timer waits for I/O before it declares a
# deadlock (only a thread could wake it, and threads break virtual time anyway).
DEADLOCK_WAIT_S = 5.0


class VirtualDeadlock(RuntimeError):
    """Every task of a virtual-time run waits on something that can never happen."""


class Clock(Protocol):
    """What actors' runtime and drivers use for time."""

    virtual: bool

    def now_ns(self) -> int:
        """Current time in integer nanoseconds on this run's time base."""
        ...

    async def sleep_until(self, t_ns: int) -> None:
        """Sleep until ``now_ns() >= t_ns`` (returns at once, after a checkpoint, if past)."""
        ...

    async def sleep(self, delay_s: float) -> None:
        """Sleep ``delay_s`` seconds of this clock's time."""
        ...


class WallClock:
    """Live time: ``time.monotonic_ns`` (the time base asyncio's loop uses).

    ``unix_offset_ns`` is Unix time minus this clock's, taken once at
    construction: what a viewer adds to show log times as dates.
    """

    virtual = False

    def __init__(self) -> None:
        self.unix_offset_ns = time.time_ns() - time.monotonic_ns()

    def now_ns(self) -> int:
        return time.monotonic_ns()

    async def sleep_until(self, t_ns: int) -> None:
        await anyio.sleep(max(0.0, (t_ns - time.monotonic_ns()) / NS_PER_S))

    async def sleep(self, delay_s: float) -> None:
        await anyio.sleep(delay_s)


class ScaledWallClock:
    """Wall time at ``rate`` clock seconds per real second (a simulation's real-time factor).

    For simulated devices on a loaded machine: at ``rate`` 0.25 every clock
    deadline (the supervisor's 100 ms joint-state deadline, the timers) has
    four times the real slack and the timers cost a quarter of the CPU.
    Real devices need ``rate`` 1 (:class:`WallClock`).
    """

    virtual = False
    MIN_RATE = 0.01

    def __init__(self, rate: float) -> None:
        if not (self.MIN_RATE <= rate <= 1.0):  # NaN fails too
            raise ValueError(f"rate: expected {self.MIN_RATE}..1 clock s per real s, got {rate}")
        self.rate = float(rate)
        self._origin_ns = time.monotonic_ns()

    def now_ns(self) -> int:
        return self._origin_ns + round((time.monotonic_ns() - self._origin_ns) * self.rate)

    async def sleep_until(self, t_ns: int) -> None:
        await anyio.sleep(max(0.0, (t_ns - self.now_ns()) / NS_PER_S / self.rate))

    async def sleep(self, delay_s: float) -> None:
        await anyio.sleep(max(0.0, delay_s) / self.rate)


class VirtualClock:
    """Virtual time read from the running :class:`VirtualEventLoop`."""

    virtual = True

    def __init__(self, loop: VirtualEventLoop | None = None) -> None:
        if loop is None:
            running = asyncio.get_running_loop()
            if not isinstance(running, VirtualEventLoop):
                raise RuntimeError("VirtualClock needs a VirtualEventLoop (use run_virtual)")
            loop = running
        self._loop = loop

    def now_ns(self) -> int:
        return self._loop.now_ns

    async def sleep_until(self, t_ns: int) -> None:
        if t_ns <= self._loop.now_ns:
            await anyio.sleep(0)
            return
        # call_at with the exact target keeps wake-ups on integer nanoseconds.
        future: asyncio.Future[None] = self._loop.create_future()
        handle = self._loop.call_at(t_ns / NS_PER_S, _resolve, future)
        try:
            await future
        finally:
            handle.cancel()

    async def sleep(self, delay_s: float) -> None:
        await self.sleep_until(self._loop.now_ns + round(delay_s * NS_PER_S))


def _resolve(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)


class _VirtualSelector(selectors.BaseSelector):
    """Wraps the real selector; a wait with nothing ready advances virtual time."""

    def __init__(self) -> None:
        self._real = selectors.DefaultSelector()
        self.loop: VirtualEventLoop | None = None

    def register(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._real.register(fileobj, events, data)

    def unregister(self, fileobj: Any) -> selectors.SelectorKey:
        return self._real.unregister(fileobj)

    def modify(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._real.modify(fileobj, events, data)

    def get_map(self) -> Any:
        return self._real.get_map()

    def close(self) -> None:
        self._real.close()

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        assert self.loop is not None
        if timeout is None:
            # No timer at all: only I/O (a thread's wake-up) could end the wait.
            # In a simulation that is a deadlock; fail loudly instead of hanging.
            ready = self._real.select(self.loop.deadlock_wait_s)
            if not ready:
                raise VirtualDeadlock(
                    f"virtual time {self.loop.now_ns} ns: every task waits, no timer is "
                    f"scheduled and no I/O arrived within {self.loop.deadlock_wait_s} s")
            return ready
        if timeout <= 0:
            return self._real.select(0)
        ready = self._real.select(0)
        if ready:
            return ready
        self.loop.advance_to_next_timer(timeout)
        return []


class VirtualEventLoop(asyncio.SelectorEventLoop):
    """An asyncio loop on virtual time starting at ``start_ns``."""

    def __init__(self, start_ns: int = 0, deadlock_wait_s: float = DEADLOCK_WAIT_S) -> None:
        assert start_ns >= 0, start_ns
        assert deadlock_wait_s > 0, deadlock_wait_s
        selector = _VirtualSelector()
        super().__init__(selector)
        selector.loop = self
        self.now_ns = start_ns
        self.deadlock_wait_s = deadlock_wait_s

    def time(self) -> float:
        return self.now_ns / NS_PER_S

    def advance_to_next_timer(self, timeout_s: float) -> None:
        """Jump virtual time to the earliest scheduled timer (asyncio's heap head).

        ``_scheduled`` is asyncio's private timer heap (stable in CPython
        3.11-3.13); rounding its float deadline recovers the integer-ns target
        that :meth:`VirtualClock.sleep_until` scheduled. Without a head we
        advance by the timeout asyncio computed.
        """
        scheduled = getattr(self, "_scheduled", None)
        if scheduled:
            target_ns = round(scheduled[0].when() * NS_PER_S)
        else:
            target_ns = self.now_ns + round(timeout_s * NS_PER_S)
        # Never stand still: a deadline that rounds to now still lies ahead.
        self.now_ns = max(target_ns, self.now_ns + 1)


def run_virtual(fn: Callable[..., Awaitable[T]], *args: Any, start_ns: int = 0) -> T:
    """``anyio.run(fn, *args)`` on a fresh :class:`VirtualEventLoop`."""
    return anyio.run(
        fn,
        *args,
        backend="asyncio",
        backend_options={"loop_factory": partial(VirtualEventLoop, start_ns)},
    )


def run_wall(fn: Callable[..., Awaitable[T]], *args: Any) -> T:
    """``anyio.run(fn, *args)`` on a standard asyncio loop (live runs)."""
    return anyio.run(fn, *args, backend="asyncio")


def clock_for_running_loop() -> Clock:
    """A :class:`VirtualClock` under :class:`VirtualEventLoop`, else a :class:`WallClock`."""
    if isinstance(asyncio.get_running_loop(), VirtualEventLoop):
        return VirtualClock()
    return WallClock()
