"""The robot/stage motion controller over a serial port (ASCII line protocol).

Protocol: ``docs/protocols.md`` section "Robot"; frames are built and checked
by :mod:`capsule_actors.drivers.protocols`. Requests carry a sequence number that the
reply repeats; a valid reply with another number is a late answer to an
earlier request and is skipped (counted in ``stats.stale_frames``).

On the wire angles are integer microradians and lengths integer nanometres;
this driver converts to and from SI (rad, m) and nothing else does.
"""

from __future__ import annotations

from collections.abc import Callable

import anyio
from capsule_actors.drivers import protocols as p
from capsule_actors.drivers.serial_port import LinkStats, ReconnectPolicy, SerialLink

from capsule_actors.errors import DeviceRejected, FrameError
from capsule_actors.messages import JointCommand, JointState

ROBOT_BAUD = 115_200
# The controller answers within 20 ms (docs/protocols.md); 10x margin for a
# loaded host. At 115200 baud the longest frame (96 bytes) takes 8.3 ms.
ROBOT_TIMEOUT_S = 0.25
assert ROBOT_TIMEOUT_S > 0.020 + 96 * 10 / ROBOT_BAUD

# Which reply word answers which command (ERR may answer any of them).
_EXPECTED_REPLY = {"ID?": "ID", "STA?": "STA", "MOV": "OK", "STG": "OK", "HLT": "OK"}


class SerialRobot:
    """RobotDriver for the RCM arm + XYZ stage controller.

    Parameters
    ----------
    port : serial device path.
    now_ns : the run's clock (int nanoseconds); stamps every JointState.
    baud, timeout_s : line rate and per-request deadline (s).
    reconnect : backoff after the port is lost (default :class:`ReconnectPolicy`).
    name : device name in messages and errors.

    Concurrent callers are serialised by the link: one request on the wire at
    a time. A refused command (``ERR`` reply) raises ``DeviceRejected``.
    """

    def __init__(self, port: str, now_ns: Callable[[], int], *, baud: int = ROBOT_BAUD,
                 timeout_s: float = ROBOT_TIMEOUT_S, reconnect: ReconnectPolicy | None = None,
                 name: str = "robot") -> None:
        self.name = name
        self.identity = ""
        self._now_ns = now_ns
        self._seq = 0
        self._link = SerialLink(port, name=name, framer=p.LineFramer(p.ROBOT_REPLY_START),
                                baud=baud, timeout_s=timeout_s, reconnect=reconnect)

    @property
    def stats(self) -> LinkStats:
        return self._link.stats

    async def open(self) -> None:
        """Open the port and check the controller identifies itself."""
        reply = await self._link.open_checked(lambda: self._request("ID?"))
        self.identity = " ".join(reply.fields)

    async def close(self) -> None:
        await self._link.close()

    async def _request(self, command: str, args: tuple[int, ...] = ()) -> p.RobotReply:
        seq = self._seq
        self._seq = (self._seq + 1) % p.ROBOT_SEQ_MODULUS
        expected = _EXPECTED_REPLY[command]

        def accept(frame: bytes) -> p.RobotReply | None:
            reply = p.parse_robot_reply(frame)
            if reply.seq != seq:
                return None
            if reply.word not in (expected, "ERR"):
                raise FrameError(f"{self.name}: reply to {command} is {reply.word}, "
                                 f"expected {expected} or ERR")
            return reply

        reply = await self._link.transact(p.encode_robot_request(seq, command, args), accept,
                                          what=command)
        if reply.word == "ERR":
            raise DeviceRejected(f"{self.name}: {command} refused: {p.robot_error_text(reply)}")
        return reply

    async def read_state(self) -> JointState:
        """Encoder readings, d3 following error and fault flags, stamped on receipt."""
        status = p.decode_robot_status(await self._request("STA?"))
        return JointState(
            stamp_ns=self._now_ns(),
            theta1_rad=status.t1_urad / p.URAD_PER_RAD,
            theta2_rad=status.t2_urad / p.URAD_PER_RAD,
            d3_m=status.d3_nm / p.NM_PER_M,
            theta4_rad=status.t4_urad / p.URAD_PER_RAD,
            stage_x_m=status.x_nm / p.NM_PER_M,
            stage_y_m=status.y_nm / p.NM_PER_M,
            stage_z_m=status.z_nm / p.NM_PER_M,
            following_error_m=status.following_error_nm / p.NM_PER_M,
            fault=status.fault_text(),
        )

    async def command(self, setpoint: JointCommand) -> None:
        """Send a joint set-point (``MOV``); ``DeviceRejected`` outside the joint limits."""
        args = (p.to_wire(setpoint.theta1_rad, p.URAD_PER_RAD, "theta1_rad"),
                p.to_wire(setpoint.theta2_rad, p.URAD_PER_RAD, "theta2_rad"),
                p.to_wire(setpoint.d3_m, p.NM_PER_M, "d3_m"),
                p.to_wire(setpoint.theta4_rad, p.URAD_PER_RAD, "theta4_rad"))
        await self._request("MOV", args)

    async def move_stage(self, x_m: float, y_m: float, z_m: float) -> None:
        """Move the XYZ stage (``STG``)."""
        await self._request("STG", (p.to_wire(x_m, p.NM_PER_M, "x_m"),
                                    p.to_wire(y_m, p.NM_PER_M, "y_m"),
                                    p.to_wire(z_m, p.NM_PER_M, "z_m")))

    async def halt(self) -> None:
        """Stop all axes (``HLT``); shielded so a cancelled caller still stops the arm."""
        with anyio.CancelScope(shield=True):
            await self._request("HLT")
