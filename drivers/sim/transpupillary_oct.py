"""Simulated transpupillary OCT (TranspupillaryOCTDriver): V-scans of the true scene.

One volume takes ``1 / volume_rate_hz`` (paper: ~10 Hz). It is rendered by the
optics forward model (:func:`capsule_actors.drivers.sim.vscan_model.render_vscan`) at the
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

import contextlib
import math
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import anyio
import anyio.to_process
import anyio.to_thread
import numpy as np
from capsule_actors.drivers.sim.truth import VolumeTruth

from capsule_actors.errors import DeviceError, DeviceRejected
from capsule_actors.messages import Volume
from capsule_actors.runtime.offload import on_virtual_loop

if TYPE_CHECKING:
    from capsule_actors.drivers.sim.world import SimWorld

DEVICE = "transpupillary_oct"
CHANNEL = 2
WORKER_NICE = 10  # the render worker process's priority (wall clock only)
_WORKER_NICED = False  # set in the worker process after its first render


Vec3 = tuple[float, float, float]


def _render(eye: Any, tool: Any, config: Any, z_actuator_m: float, rng: np.random.Generator
            ) -> tuple[tuple[int, int, int], Vec3, Vec3, bytes, np.random.Generator]:
    """One V-scan as (shape, voxel size, origin, voxel bytes, the advanced generator).

    Module-level and picklable both ways, so it can run in a worker process.
    """
    from capsule_actors.drivers.sim.vscan_model import render_vscan

    data = render_vscan(eye, tool, config, z_actuator_m, rng)
    voxels = np.ascontiguousarray(data.voxels, dtype=np.uint8)
    assert voxels.ndim == 3, voxels.shape
    nx, ny, nz = (int(n) for n in voxels.shape)
    vx, vy, vz = (float(v) for v in data.voxel_size_m)
    ox, oy, oz = (float(v) for v in data.origin_m)
    return (nx, ny, nz), (vx, vy, vz), (ox, oy, oz), voxels.tobytes(), rng


def _render_to_file(eye: Any, tool: Any, config: Any, z_actuator_m: float,
                    rng: np.random.Generator, path: str
                    ) -> tuple[tuple[int, int, int], Vec3, Vec3, bytes, np.random.Generator]:
    """:func:`_render` in a worker process; the voxels go to ``path``, not the pipe.

    The worker lowers its own CPU priority once (nice 10): on 2 cores the
    control loop must win over the ~1 s render.
    """
    global _WORKER_NICED
    if not _WORKER_NICED:
        os.nice(WORKER_NICE)
        _WORKER_NICED = True
    shape, voxel_size, origin, voxels, rng = _render(eye, tool, config, z_actuator_m, rng)
    with open(path, "wb") as out:
        out.write(voxels)
    return shape, voxel_size, origin, b"", rng


async def _render_off_loop(eye: Any, tool: Any, config: Any, z_actuator_m: float,
                           rng: np.random.Generator
                           ) -> tuple[tuple[int, int, int], Vec3, Vec3, bytes, np.random.Generator]:
    """:func:`_render` inline on the virtual clock, in a worker process on the wall clock.

    Virtual: a blocking render costs no simulated time, and a worker would let
    virtual time jump meanwhile (runtime.offload). Wall: ~1 s of CPU that holds
    the GIL in 30-60 ms stretches (measured), so a thread would still stall the
    loop; the voxels come back through a scratch file, read in a thread (the
    read releases the GIL), because a 41 MB result through anyio's pipe is
    copied three times on the loop (~100 ms, measured). The render reads only
    its arguments and this device's generator, which comes back advanced: the
    volume does not depend on where it ran.
    """
    if on_virtual_loop():
        return _render(eye, tool, config, z_actuator_m, rng)
    try:
        fd, path = tempfile.mkstemp(prefix="capsule-vscan-", suffix=".u8", dir=_scratch_dir())
        os.close(fd)
    except OSError as exc:  # a full or read-only scratch dir: this V-scan fails, not the run
        raise DeviceError(f"sim transpupillary OCT: no scratch file: {exc}") from exc
    try:
        shape, voxel_size, origin, _, rng = await anyio.to_process.run_sync(
            _render_to_file, eye, tool, config, z_actuator_m, rng, path, cancellable=False)
        voxels = await anyio.to_thread.run_sync(Path(path).read_bytes)
    except OSError as exc:
        raise DeviceError(f"sim transpupillary OCT: scratch file {path}: {exc}") from exc
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)
    assert len(voxels) == shape[0] * shape[1] * shape[2], (len(voxels), shape)
    return shape, voxel_size, origin, voxels, rng


def _scratch_dir() -> str | None:
    """RAM-backed /dev/shm when there is one (no disk I/O for 41 MB), else the default."""
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None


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
        from capsule_actors.drivers.sim.vscan_model import VScanConfig

        self._world.check_link(DEVICE)
        self._config = VScanConfig.from_scenario(self._world.scenario)
        self._open = True

    async def close(self) -> None:
        self._open = False

    async def acquire_volume(self) -> Volume:
        """Take one V-scan over the configured field of view."""
        from capsule_actors.drivers.sim.vscan_model import ToolGeometry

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
            scene = (w.eye_at(t_mid), tool)
        else:
            scene = (None, None)
        shape, voxel_size, origin, voxels, self._rng = await _render_off_loop(
            *scene, self._config, self.z_actuator_m, self._rng)
        seq = self._seq
        self._seq += 1
        faults = tuple(f.kind for f in w.schedule.overlapping(DEVICE, w.t_s(t0), w.t_s(t1)))
        w.volume_truth.append(VolumeTruth(seq=seq, stamp_ns=t1, t_mid_s=t_mid,
                                          oct_from_tool=oct_from_tool, imaged=imaged,
                                          faults=faults))
        display = self._config.display_scale()  # the device's dB display range and PSF
        return Volume(stamp_ns=t1, seq=seq, shape=shape, voxel_size_m=voxel_size,
                      origin_m=origin, z_actuator_m=self.z_actuator_m,
                      display_min_db=display.display_min_db,
                      display_max_db=display.display_max_db,
                      axial_resolution_m=display.axial_resolution_m, voxels=voxels)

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
