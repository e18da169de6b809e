"""The intraocular-pressure (IOP) controller over a serial port (ASCII lines).

``$PRS?`` reads the pressure (reply ``$PRS,<pressure_pa>,<target_pa>``),
``$TGT,<pa>`` sets the target (echoed), ``$ID?`` identifies; errors come back
as ``$ERR,<code>,<text>``. Pressures are integer pascals (gauge) on the wire;
mmHg appear only at the CLI. See ``docs/protocols.md`` section "IOP".
"""

from __future__ import annotations

import math
from collections.abc import Callable

from capsule_actors.drivers import protocols as p
from capsule_actors.drivers.serial_port import LinkStats, ReconnectPolicy, SerialLink

from capsule_actors.errors import DeviceRejected, FrameError
from capsule_actors.messages import Pressure

IOP_BAUD = 19_200
IOP_TIMEOUT_S = 0.25  # controller answers within 20 ms; 10x margin
assert IOP_TIMEOUT_S > 0.020 + 2 * 96 * 10 / IOP_BAUD


class SerialIOP:
    """IOPDriver for the infusion pressure controller.

    Parameters
    ----------
    port : serial device path.
    now_ns : the run's clock; stamps every Pressure.
    baud, timeout_s, reconnect, name : as for the other serial drivers.
    """

    def __init__(self, port: str, now_ns: Callable[[], int], *, baud: int = IOP_BAUD,
                 timeout_s: float = IOP_TIMEOUT_S, reconnect: ReconnectPolicy | None = None,
                 name: str = "iop") -> None:
        self.name = name
        self.identity = ""
        self._now_ns = now_ns
        self._link = SerialLink(port, name=name, framer=p.LineFramer(p.IOP_START), baud=baud,
                                timeout_s=timeout_s, reconnect=reconnect)

    @property
    def stats(self) -> LinkStats:
        return self._link.stats

    async def open(self) -> None:
        """Open the port and check the controller identifies itself."""
        _, fields = await self._link.open_checked(lambda: self._request("ID?", (), "ID"))
        self.identity = " ".join(fields)

    async def close(self) -> None:
        await self._link.close()

    async def _request(self, word: str, fields: tuple[object, ...],
                       expected: str) -> tuple[str, tuple[str, ...]]:
        def accept(frame: bytes) -> tuple[str, tuple[str, ...]]:
            reply = p.parse_iop(frame, self.name)
            if reply[0] not in (expected, "ERR"):
                raise FrameError(f"{self.name}: reply to {word} is {reply[0]!r}, "
                                 f"expected {expected} or ERR")
            return reply

        reply_word, reply_fields = await self._link.transact(p.encode_iop(word, fields), accept,
                                                             what=word)
        if reply_word == "ERR":
            raise DeviceRejected(f"{self.name}: {word} refused: ERR {' '.join(reply_fields)}")
        return reply_word, reply_fields

    async def read_pressure(self) -> Pressure:
        """Measured gauge pressure (Pa), stamped on receipt."""
        reading = p.decode_iop_reading(*await self._request("PRS?", (), "PRS"))
        return Pressure(stamp_ns=self._now_ns(), iop_pa=float(reading.pressure_pa))

    async def set_target(self, iop_pa: float) -> None:
        """Set the target (rounded to 1 Pa); ``ValueError`` outside 0..IOP_TARGET_MAX_PA."""
        if not (math.isfinite(iop_pa) and 0.0 <= iop_pa <= p.IOP_TARGET_MAX_PA):
            raise ValueError(f"iop_pa={iop_pa!r} outside 0..{p.IOP_TARGET_MAX_PA} Pa")
        target_pa = round(iop_pa)
        _, fields = await self._request("TGT", (target_pa,), "TGT")
        if fields != (str(target_pa),):
            raise DeviceRejected(f"{self.name}: TGT {target_pa} echoed as {','.join(fields)!r}")
