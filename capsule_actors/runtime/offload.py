"""CPU-heavy work off the event loop, where that cannot change what a run records.

On the wall clock a V-scan render or a segmentation that runs on the loop
stalls every other task (joint-state polls, the supervisor's deadlines) for
seconds; :func:`run_heavy` runs it in a worker thread instead. On the virtual
clock it runs inline: there a blocking call costs no simulated time, while a
thread would run in real time and let virtual time jump ahead meanwhile (the
result would arrive at a load-dependent simulated instant). So virtual-time
runs stay deterministic and byte-identical for a seed, and live runs keep the
loop responsive. The work must only touch its arguments (no shared state
that loop tasks change meanwhile). Work that holds the GIL for long needs a
worker process instead (the simulated V-scan: drivers/sim/transpupillary_oct.py).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import TypeVar

import anyio
import anyio.to_thread

T = TypeVar("T")


def on_virtual_loop() -> bool:
    """True when the running loop is a :class:`~capsule_actors.runtime.clock.VirtualEventLoop`."""
    from capsule_actors.runtime.clock import VirtualEventLoop

    try:
        return isinstance(asyncio.get_running_loop(), VirtualEventLoop)
    except RuntimeError:
        return False


async def run_heavy(fn: Callable[..., T], *args: object, virtual: bool | None = None) -> T:
    """``fn(*args)`` inline on the virtual clock, in a worker thread otherwise.

    ``virtual`` overrides the detection (the kernel passes its clock's flag).
    The thread is not abandoned on cancellation: the caller gets the result
    (so what a handler returned is still recorded) and the cancellation at its
    next checkpoint.
    """
    if on_virtual_loop() if virtual is None else virtual:
        return fn(*args)
    return await anyio.to_thread.run_sync(fn, *args)

