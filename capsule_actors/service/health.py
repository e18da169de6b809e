"""Device links the service holds open across procedures, with their health.

:class:`DeviceLink` wraps one driver (simulated or serial, drivers/base.py).
The service opens it once (:meth:`DeviceLink.connect`); the graphs it runs
call ``open``/``close`` as they always do, which the link turns into no-ops,
so a device stays connected from one procedure to the next. Every awaited
driver call is counted: a success refreshes ``last_message_ns``, a
``DeviceError`` counts an error, a ``DeviceDisconnected`` marks the link
down. While down, calls fail at once (the wiring's drivers count them and
carry on; the supervisor's deadlines act) and :meth:`DeviceLink.reconnect`
reopens the device with bounded exponential backoff.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from typing import Any

import anyio

from capsule_actors.errors import DeviceDisconnected, DeviceError

DEVICE_NAMES: tuple[str, ...] = ("robot", "intraocular_oct", "transpupillary_oct", "switch",
                                 "iop")
RECONNECT_BACKOFF_INITIAL_S = 0.1
RECONNECT_BACKOFF_MAX_S = 2.0  # a replugged USB-serial adapter enumerates within ~1 s
RECONNECT_MAX_ATTEMPTS = 30  # ~50 s of trying (2 s apart at the cap), then a latched fault
OPEN_TIMEOUT_S = 5.0  # one open(): a serial identify round-trip is ~100 ms
assert RECONNECT_BACKOFF_INITIAL_S < RECONNECT_BACKOFF_MAX_S


def backoff_s(attempt: int) -> float:
    """Wait before reconnect attempt ``attempt`` (1-based): 0.1, 0.2, 0.4, ... <= 2 s."""
    assert attempt >= 1
    return min(RECONNECT_BACKOFF_INITIAL_S * 2.0 ** (attempt - 1), RECONNECT_BACKOFF_MAX_S)


class DeviceLink:
    """One device held open by the service; a driver to the graphs (same methods).

    Parameters
    ----------
    name : str
        One of :data:`DEVICE_NAMES`.
    device : driver
        The simulated or serial driver.
    now_ns : callable
        The service's clock.
    """

    def __init__(self, name: str, device: Any, now_ns: Callable[[], int]) -> None:
        assert name in DEVICE_NAMES, name
        self.link_name = name
        self._device = device
        self._now_ns = now_ns
        self.connected = False
        self.last_message_ns: int | None = None
        self.reconnects = 0
        self.errors = 0
        self.detail = ""
        self.on_change: Callable[[DeviceLink], None] | None = None

    # -------------------------------------------------- the service's side

    async def connect(self) -> None:
        """Open the device (``DeviceError`` if it refuses)."""
        with anyio.fail_after(OPEN_TIMEOUT_S):
            await self._device.open()
        self._set(True, "connected")

    async def disconnect(self) -> None:
        with anyio.CancelScope(shield=True), anyio.move_on_after(OPEN_TIMEOUT_S):
            await self._device.close()
        self._set(False, "closed")

    async def reconnect(self, sleep: Callable[[float], Any]) -> bool:
        """Reopen with bounded backoff; False after :data:`RECONNECT_MAX_ATTEMPTS`."""
        for attempt in range(1, RECONNECT_MAX_ATTEMPTS + 1):
            await sleep(backoff_s(attempt))
            try:
                with anyio.CancelScope(shield=True), anyio.move_on_after(OPEN_TIMEOUT_S):
                    await self._device.close()
                with anyio.fail_after(OPEN_TIMEOUT_S):
                    await self._device.open()
            except (DeviceError, TimeoutError) as exc:
                self.errors += 1
                self.detail = f"reconnect attempt {attempt}: {exc}"
                continue
            self.reconnects += 1
            self._set(True, f"reconnected after {attempt} attempt(s)")
            return True
        return False

    def health_age_s(self) -> float | None:
        if self.last_message_ns is None:
            return None
        return max(0.0, (self._now_ns() - self.last_message_ns) * 1e-9)

    def _set(self, connected: bool, detail: str) -> None:
        changed = connected != self.connected
        self.connected = connected
        self.detail = detail
        if changed and self.on_change is not None:
            self.on_change(self)

    # -------------------------------------------------- the graphs' side

    async def open(self) -> None:
        """The graph's open: the service holds the connection."""

    async def close(self) -> None:
        """The graph's close: the connection stays open for the next graph."""

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("_"):  # before __init__ has set _device (copy, pickle)
            raise AttributeError(attr)
        value = getattr(self._device, attr)
        if not inspect.iscoroutinefunction(value):
            return value
        return functools.partial(self._call, value)

    def __setattr__(self, attr: str, value: Any) -> None:
        if attr.startswith("_") or attr in _OWN:
            object.__setattr__(self, attr, value)
        else:  # driver settings (e.g. offload_synthesis) go to the driver
            setattr(self._device, attr, value)

    async def _call(self, method: Any, *args: Any, **kwargs: Any) -> Any:
        if not self.connected:
            raise DeviceDisconnected(f"{self.link_name}: link down ({self.detail})")
        try:
            result = await method(*args, **kwargs)
        except DeviceDisconnected as exc:
            self.errors += 1
            self._set(False, f"disconnected: {exc}")
            raise
        except DeviceError:
            self.errors += 1
            raise
        self.last_message_ns = self._now_ns()
        return result


_OWN = frozenset({"link_name", "connected", "last_message_ns", "reconnects", "errors", "detail",
                  "on_change"})


class Links:
    """The five device links in the shape :func:`capsule_actors.wiring.build_graph` takes."""

    def __init__(self, links: dict[str, DeviceLink]) -> None:
        assert set(links) == set(DEVICE_NAMES), sorted(links)
        self.by_name = links
        for name, link in links.items():
            setattr(self, name, link)

    def healthy(self) -> bool:
        return all(link.connected for link in self.by_name.values())

    def down(self) -> list[str]:
        return [n for n, link in self.by_name.items() if not link.connected]
