"""The one interface every device driver implements, simulated or real.

Actors never see a driver; the wiring module connects drivers to topics as
sources (devices -> messages) and sinks (messages -> devices). A simulated
driver runs on the virtual clock and draws noise from a seeded
``numpy.random.Generator``; a real one owns a serial port and keeps blocking
I/O off the event loop. Both raise only :mod:`capsule_actors.errors` types
(``DeviceTimeout``, ``DeviceDisconnected``, ``FrameError``), translated at the
boundary.

Every method that waits on the outside world takes or applies a deadline.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from capsule_actors.messages import AScanBlock, JointCommand, JointState, Pressure, Volume


@runtime_checkable
class Device(Protocol):
    """Lifecycle shared by all drivers: ``open`` before use, ``close`` always."""

    name: str

    async def open(self) -> None: ...

    async def close(self) -> None: ...


@runtime_checkable
class RobotDriver(Device, Protocol):
    """4-DOF RCM arm (theta1, theta2, d3, theta4) on an XYZ stage."""

    async def read_state(self) -> JointState:
        """Encoder readings now (and the controller's following error)."""
        ...

    async def command(self, setpoint: JointCommand) -> None:
        """Send a position set-point to the inner (motor PID) loop."""
        ...

    async def move_stage(self, x_m: float, y_m: float, z_m: float) -> None:
        """Move the XYZ stage that carries the RCM."""
        ...

    async def halt(self) -> None:
        """Stop all motion at once (hold position)."""
        ...


@runtime_checkable
class IntraocularOCTDriver(Device, Protocol):
    async def read_ascan(self) -> AScanBlock:
        """Wait for the next averaged A-scan (about 20 Hz with 100 lines averaged)."""
        ...


@runtime_checkable
class TranspupillaryOCTDriver(Device, Protocol):
    async def acquire_volume(self) -> Volume:
        """Take one V-scan over the configured field of view (about 10 Hz)."""
        ...

    async def move_z_actuator(self, z_m: float) -> None:
        """Move the scan window along the OCT axis."""
        ...


@runtime_checkable
class OpticalSwitchDriver(Device, Protocol):
    async def set_channel(self, channel: int) -> int:
        """Select channel (1 = intraocular probe, 2 = transpupillary); returns the echo."""
        ...

    async def query_channel(self) -> int: ...


@runtime_checkable
class IOPDriver(Device, Protocol):
    async def read_pressure(self) -> Pressure: ...

    async def set_target(self, iop_pa: float) -> None:
        """Set the pressure controller's target."""
        ...
