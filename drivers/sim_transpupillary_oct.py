"""Simulated transpupillary OCT (TranspupillaryOCTDriver): V-scans of the true scene.

One volume takes ``1 / volume_rate_hz`` (paper: ~10 Hz). It is rendered by the
optics forward model (:func:`capsule_actors.vscan_model.render_vscan`) at the
acquisition's mid-time, with the eye displaced by tissue motion and the tool
at its *true* pose. The engine only reads the transpupillary path while the
optical switch sits on channel 2 for the whole acquisition; otherwise the
volume holds detection noise only (``render_vscan(None, None, ...)``), which
is what the real engine records with the light going elsewhere.

``move_z_actuator`` moves the scan window along the OCT axis within
``z_actuator_range_mm`` at ``z_actuator_speed_mm_s`` (paper: ~40 mm range).

Faults: ``serial_disconnect``, ``latency_spike``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from capsule_actors.drivers.sim_truth import VolumeTruth

from capsule_actors.errors import DeviceRejected
from capsule_actors.messages import Volume

if TYPE_CHECKING:
    from capsule_actors.drivers.sim_world import SimWorld

DEVICE = "transpupillary_oct"
CHANNEL = 2


class SimTranspupillaryOCT:
    """TranspupillaryOCTDriver over :class:`SimWorld`; create it through the world."""

    name = "sim_transpupillary_oct"

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        cfg = world.scenario.transpupillary_oct
        self.z_actuator_m = cfg.z_actuator_m
        self._rng = world.scenario.rng(DEVICE)
        self._config: Any = None
        self._seq = 0
        self._open = False

    async def open(self) -> None:
        """Check the link and build the renderer's configuration."""
        from capsule_actors.vscan_model import VScanConfig

        self._world.check_link(DEVICE)
        self._config = VScanConfig.from_scenario(self._world.scenario)
        self._open = True

    async def close(self) -> None:
        self._open = False

    async def acquire_volume(self) -> Volume:
        """Take one V-scan over the configured field of view."""
        from capsule_actors.vscan_model import ToolGeometry, render_vscan

        assert self._open, "SimTranspupillaryOCT: open() first"
        w = self._world
        await w.fault_gate(DEVICE)
        t0 = int(w.now_ns())
        t1 = t0 + round(1e9 / w.scenario.transpupillary_oct.volume_rate_hz)
        await w.sleep_until_ns(t1)
        w.check_link(DEVICE)
        t_mid = 0.5 * (w.t_s(t0) + w.t_s(t1))
        imaged = w.channel_over(t0, t1) == CHANNEL
        oct_from_tool = w.true_oct_from_tool(t_mid)
        if imaged:
            axis = oct_from_tool[:3, 2] / np.linalg.norm(oct_from_tool[:3, 2])
            tool = ToolGeometry(tip_m=oct_from_tool[:3, 3].copy(), axis=axis,
                                radius_m=0.5 * w.scenario.robot.tool_diameter_m)
            data = render_vscan(w.eye_at(t_mid), tool, self._config, self.z_actuator_m,
                                self._rng)
        else:
            data = render_vscan(None, None, self._config, self.z_actuator_m, self._rng)
        voxels = np.ascontiguousarray(data.voxels, dtype=np.uint8)
        seq = self._seq
        self._seq += 1
        faults = tuple(f.kind for f in w.schedule.overlapping(DEVICE, w.t_s(t0), w.t_s(t1)))
        w.volume_truth.append(VolumeTruth(seq=seq, stamp_ns=t1, t_mid_s=t_mid,
                                          oct_from_tool=oct_from_tool, imaged=imaged,
                                          faults=faults))
        shape = tuple(int(n) for n in voxels.shape)
        assert len(shape) == 3, shape
        return Volume(stamp_ns=t1, seq=seq, shape=(shape[0], shape[1], shape[2]),
                      voxel_size_m=tuple(float(v) for v in data.voxel_size_m),
                      origin_m=tuple(float(v) for v in data.origin_m),
                      z_actuator_m=self.z_actuator_m, voxels=voxels.tobytes())

    async def move_z_actuator(self, z_m: float) -> None:
        """Move the scan window; ``DeviceRejected`` outside the actuator range."""
        assert self._open, "SimTranspupillaryOCT: open() first"
        cfg = self._world.scenario.transpupillary_oct
        if not (math.isfinite(z_m) and 0.0 <= z_m <= cfg.z_actuator_range_m):
            raise DeviceRejected(f"sim transpupillary OCT: z {z_m!r} m outside "
                                 f"0..{cfg.z_actuator_range_m:g} m")
        w = self._world
        await w.fault_gate(DEVICE)
        travel_s = abs(z_m - self.z_actuator_m) / cfg.z_actuator_speed_m_s
        await w.sleep_until_ns(int(w.now_ns()) + round(travel_s * 1e9))
        w.check_link(DEVICE)
        # Resolution ~1 um (paper Sec. II-B): the actuator lands on its step grid.
        self.z_actuator_m = round(z_m * 1e6) / 1e6
