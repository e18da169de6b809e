"""The Agiltron-style optical switch over a serial port (4-byte binary frames).

``01 12 00 <ch>`` selects a channel and the switch echoes the frame;
``01 11 00 00`` asks for the channel and the switch answers ``01 11 00 <ch>``.
9600 baud 8N1 by default. The protocol has no checksum and no sequence
numbers, so every frame is checked byte by byte and any bytes waiting before a
request are drained (counted) so a late echo cannot be taken for the answer.
"""

from __future__ import annotations

from collections.abc import Callable

from capsule_actors.drivers import protocols as p
from capsule_actors.drivers.serial_port import LinkStats, ReconnectPolicy, SerialLink

from capsule_actors.errors import DeviceRejected
from capsule_actors.messages import SwitchState

SWITCH_BAUD = 9_600
# Switching takes ~5 ms (datasheet class of MEMS/opto-mechanical 1x2
# switches); a 4-byte frame each way at 9600 baud 8N1 is 2 x 4.2 ms.
SWITCH_TIMEOUT_S = 0.25
assert SWITCH_TIMEOUT_S > 0.005 + 2 * 4 * 10 / SWITCH_BAUD


class SerialSwitch:
    """OpticalSwitchDriver for a 1xN switch (N = ``n_channels``, default 2).

    Parameters
    ----------
    port : serial device path.
    now_ns : the run's clock; stamps :meth:`query_state`'s SwitchState.
    baud, timeout_s : line rate and per-request deadline (s).
    n_channels : channels the switch has (1-based).
    reconnect, name : as for :class:`~capsule_actors.drivers.serial_robot.SerialRobot`.
    """

    def __init__(self, port: str, now_ns: Callable[[], int], *, baud: int = SWITCH_BAUD,
                 timeout_s: float = SWITCH_TIMEOUT_S, n_channels: int = p.SWITCH_CHANNELS,
                 reconnect: ReconnectPolicy | None = None, name: str = "switch") -> None:
        assert 1 <= n_channels <= 255, n_channels
        self.name = name
        self.n_channels = n_channels
        self._now_ns = now_ns
        self._link = SerialLink(port, name=name, framer=p.SwitchFramer(), baud=baud,
                                timeout_s=timeout_s, reconnect=reconnect)

    @property
    def stats(self) -> LinkStats:
        return self._link.stats

    async def open(self) -> None:
        """Open the port and check the switch answers a query."""
        await self._link.open_checked(self.query_channel)

    async def close(self) -> None:
        await self._link.close()

    async def _exchange(self, request: bytes, expect_cmd: int, what: str) -> int:
        def accept(frame: bytes) -> int:
            return p.parse_switch_frame(frame, expect_cmd, self.n_channels)

        return await self._link.transact(request, accept, what=what)

    async def set_channel(self, channel: int) -> int:
        """Select ``channel``; returns the echoed channel (``DeviceRejected`` if it differs)."""
        if not 1 <= channel <= self.n_channels:
            raise ValueError(f"channel={channel} outside 1..{self.n_channels}")
        echoed = await self._exchange(p.encode_switch_set(channel, self.n_channels),
                                      p.SWITCH_CMD_SET, f"set {channel}")
        if echoed != channel:
            raise DeviceRejected(f"{self.name}: asked for channel {channel}, echo says {echoed}")
        return echoed

    async def query_channel(self) -> int:
        """The channel the switch reports now."""
        return await self._exchange(p.encode_switch_query(), p.SWITCH_CMD_QUERY, "query")

    async def query_state(self) -> SwitchState:
        """:meth:`query_channel` as a stamped message."""
        channel = await self.query_channel()
        return SwitchState(stamp_ns=self._now_ns(), channel=channel)
