"""Simulated 1x2 optical switch (OpticalSwitchDriver), paper Sec. II-B: 5 ms latency.

``set_channel`` starts the mirror moving; the echo arrives ``latency_ms``
later, when the new path is live. While switching, neither OCT path delivers
data (the world's :meth:`~SimWorld.channel_over` says so to both OCT drivers).
``query_channel`` during a switch answers once it has settled.

Faults: ``switch_no_echo`` (the switch neither moves nor answers;
``set_channel`` raises :class:`DeviceTimeout` after ``echo_timeout_ms``),
``serial_disconnect``, ``latency_spike``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from capsule_actors.errors import DeviceRejected, DeviceTimeout

if TYPE_CHECKING:
    from capsule_actors.drivers.sim.world import SimWorld

DEVICE = "switch"
N_CHANNELS = 2


class SimSwitch:
    """OpticalSwitchDriver over :class:`SimWorld`; create it through the world."""

    name = "sim_switch"

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        self._open = False
        self._settled_ns = 0

    async def open(self) -> None:
        self._world.check_link(DEVICE)
        self._open = True

    async def close(self) -> None:
        self._open = False

    async def set_channel(self, channel: int) -> int:
        """Select ``channel`` (1 intraocular, 2 transpupillary); return the echo."""
        assert self._open, "SimSwitch: open() first"
        if isinstance(channel, bool) or not isinstance(channel, int) \
                or not 1 <= channel <= N_CHANNELS:
            raise DeviceRejected(f"sim switch: channel {channel!r} outside 1..{N_CHANNELS}")
        w = self._world
        active = await w.fault_gate(DEVICE)
        cfg = w.scenario.switch
        if any(f.kind == "switch_no_echo" for f in active):
            await w.sleep_until_ns(int(w.now_ns()) + round(cfg.echo_timeout_s * 1e9))
            raise DeviceTimeout(f"sim switch: no echo within {cfg.echo_timeout_s * 1e3:g} ms")
        t0 = max(int(w.now_ns()), self._settled_ns)
        t1 = t0 + round(cfg.latency_s * 1e9)
        with w.lock:  # read by the A-scan synthesis from a thread (wall clock)
            if channel != w.switch_channel:
                w.record_switch(t0, t1, channel)
                w.switch_channel = channel
        self._settled_ns = t1
        await w.sleep_until_ns(t1)
        w.check_link(DEVICE)
        return channel

    async def query_channel(self) -> int:
        """The selected channel (after any switch in progress has settled)."""
        assert self._open, "SimSwitch: open() first"
        w = self._world
        await w.fault_gate(DEVICE)
        await w.sleep_until_ns(self._settled_ns)
        return w.switch_channel
