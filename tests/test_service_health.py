"""Device links: health counters, fail-fast while down, bounded reconnect backoff."""

from __future__ import annotations

import anyio
import pytest

from capsule_actors.errors import DeviceDisconnected, DeviceTimeout
from capsule_actors.service.health import (
    RECONNECT_BACKOFF_MAX_S,
    RECONNECT_MAX_ATTEMPTS,
    DeviceLink,
    backoff_s,
)


class _Device:
    name = "fake"

    def __init__(self) -> None:
        self.opens = 0
        self.closes = 0
        self.refuse_opens = 0
        self.fail: Exception | None = None
        self.calls = 0
        self.setting = None

    async def open(self) -> None:
        self.opens += 1
        if self.refuse_opens:
            self.refuse_opens -= 1
            raise DeviceDisconnected("no port")

    async def close(self) -> None:
        self.closes += 1

    async def read(self) -> int:
        self.calls += 1
        if self.fail is not None:
            raise self.fail
        return 7


def _link(dev: _Device) -> tuple[DeviceLink, list[int]]:
    now = [0]
    return DeviceLink("robot", dev, lambda: now[0]), now


def test_backoff_doubles_to_its_cap() -> None:
    waits = [backoff_s(k) for k in range(1, RECONNECT_MAX_ATTEMPTS + 1)]
    assert waits[:4] == [0.1, 0.2, 0.4, 0.8]
    assert max(waits) == RECONNECT_BACKOFF_MAX_S
    assert sum(waits) < 60.0


def test_graph_open_close_are_no_ops_and_calls_are_counted() -> None:
    async def main() -> None:
        dev = _Device()
        link, now = _link(dev)
        await link.connect()
        await link.open()
        await link.close()  # a graph ending does not close the device
        assert (dev.opens, dev.closes, link.connected) == (1, 0, True)
        now[0] = 5_000_000_000
        assert await link.read() == 7
        now[0] = 6_500_000_000
        assert link.health_age_s() == pytest.approx(1.5)
        dev.fail = DeviceTimeout("slow")
        with pytest.raises(DeviceTimeout):
            await link.read()
        assert (link.errors, link.connected) == (1, True)
        link.setting = 3  # driver settings pass through
        assert dev.setting == 3
    anyio.run(main)


def test_a_disconnect_fails_fast_then_reconnects_with_backoff() -> None:
    async def main() -> None:
        dev = _Device()
        link, _ = _link(dev)
        changes: list[bool] = []
        link.on_change = lambda lk: changes.append(lk.connected)
        await link.connect()
        dev.fail = DeviceDisconnected("cable")
        with pytest.raises(DeviceDisconnected):
            await link.read()
        assert not link.connected
        calls = dev.calls
        with pytest.raises(DeviceDisconnected, match="link down"):
            await link.read()
        assert dev.calls == calls  # not even tried while down
        dev.fail = None
        dev.refuse_opens = 3
        waits: list[float] = []

        async def sleep(s: float) -> None:
            waits.append(s)

        assert await link.reconnect(sleep)
        assert waits == [0.1, 0.2, 0.4, 0.8]
        assert (link.connected, link.reconnects) == (True, 1)
        assert "reconnected after 4" in link.detail
        assert changes == [True, False, True]
        assert await link.read() == 7
    anyio.run(main)


def test_reconnect_gives_up_after_its_bound() -> None:
    async def main() -> None:
        dev = _Device()
        link, _ = _link(dev)
        dev.refuse_opens = 10**6

        async def sleep(s: float) -> None:
            pass

        assert not await link.reconnect(sleep)
        assert dev.opens == RECONNECT_MAX_ATTEMPTS
        assert not link.connected
    anyio.run(main)
