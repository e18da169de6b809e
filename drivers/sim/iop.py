"""Simulated IOP sensor + controller (IOPDriver): first-order response, sensor noise.

Faults: ``iop_excursion`` (the pressure is pushed by ``delta_mmhg`` and
follows with the controller's time constant), ``serial_disconnect``,
``latency_spike``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from capsule_actors.drivers.sim.iop_model import MAX_TARGET_PA

from capsule_actors.errors import DeviceRejected
from capsule_actors.messages import Pressure

if TYPE_CHECKING:
    from capsule_actors.drivers.sim.world import SimWorld

DEVICE = "iop"


class SimIOP:
    """IOPDriver over :class:`SimWorld`; create it through the world."""

    name = "sim_iop"

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        self._open = False

    async def open(self) -> None:
        self._world.check_link(DEVICE)
        self._open = True

    async def close(self) -> None:
        self._open = False

    async def read_pressure(self) -> Pressure:
        """One noisy reading of the true IOP now."""
        assert self._open, "SimIOP: open() first"
        w = self._world
        await w.fault_gate(DEVICE)
        w.advance_iop()
        return Pressure(stamp_ns=int(w.now_ns()), iop_pa=w.iop_model.read_pa())

    async def set_target(self, iop_pa: float) -> None:
        """New controller set-point (Pa); ``DeviceRejected`` outside 0..10 kPa."""
        assert self._open, "SimIOP: open() first"
        if not (math.isfinite(iop_pa) and 0.0 <= iop_pa <= MAX_TARGET_PA):
            raise DeviceRejected(f"sim iop: target {iop_pa!r} Pa outside 0..{MAX_TARGET_PA:g}")
        w = self._world
        await w.fault_gate(DEVICE)
        w.advance_iop()
        w.iop_model.set_target(iop_pa)
