"""SimTranspupillaryOCT: volumes gated by the switch, timing, Z actuator, determinism."""

from __future__ import annotations

import anyio
import numpy as np
import pytest
from capsule_actors.drivers.sim.faults import parse_inject
from capsule_actors.drivers.sim.scenario import Scenario, scenario_from_dict
from capsule_actors.drivers.sim.world import SimWorld

from capsule_actors.errors import DeviceDisconnected, DeviceRejected
from capsule_actors.messages import JointCommand, Volume
from capsule_actors.runtime.clock import VirtualClock, run_virtual

# A coarse grid keeps the render cheap: 31 x 31 A-scans over the pupil.
SMALL = {"transpupillary_oct": {"field_of_view_mm": [6.0, 6.0], "lateral_step_um": 200.0}}
POSE = (np.deg2rad(-50.0), np.deg2rad(10.0), 6e-3, 0.0)


def _volumes(scenario: Scenario, channel: int, n: int = 1) -> tuple[list[Volume], list[int],
                                                                      SimWorld]:
    async def main() -> tuple[list[Volume], list[int], SimWorld]:
        clock = VirtualClock()
        world = SimWorld.from_scenario(scenario, clock.now_ns)
        for dev in (world.robot, world.switch, world.transpupillary_oct):
            await dev.open()
        await world.robot.command(JointCommand(stamp_ns=0, theta1_rad=POSE[0],
                                               theta2_rad=POSE[1], d3_m=POSE[2],
                                               theta4_rad=POSE[3]))
        await anyio.sleep(1.0)
        await world.switch.set_channel(channel)
        vols, waits = [], []
        for _ in range(n):
            t0 = clock.now_ns()
            vols.append(await world.transpupillary_oct.acquire_volume())
            waits.append(clock.now_ns() - t0)
        return vols, waits, world

    return run_virtual(main)


def _voxels(v: Volume) -> np.ndarray:
    return np.frombuffer(v.voxels, dtype=np.uint8).reshape(v.shape)


def test_volume_on_channel_2_images_the_scene_at_10_hz() -> None:
    s = scenario_from_dict(SMALL)
    (vol,), (wait,), world = _volumes(s, channel=2)
    assert wait == 100_000_000  # paper: ~10 Hz volumes
    assert vol.shape == (31, 31, 1024)
    assert vol.z_actuator_m == s.transpupillary_oct.z_actuator_m
    assert vol.origin_m[2] == pytest.approx(s.transpupillary_oct.z_actuator_m)
    truth = world.volume_truth[-1]
    assert truth.imaged
    np.testing.assert_allclose(truth.oct_from_tool, world.true_oct_from_tool(truth.t_mid_s),
                               atol=1e-12)
    # The cornea apex shows up at its true depth on the central A-scans, well above
    # the noise in front of it (air, between the window top and the apex).
    v = _voxels(vol).astype(float)
    k_apex = round((s.eye.eye_position_m[2] - vol.origin_m[2]) / vol.voxel_size_m[2])
    patch = v[13:18, 13:18]
    at_apex = patch[:, :, k_apex - 3:k_apex + 4].max(axis=2).mean()
    in_air = patch[:, :, 1:k_apex - 6].max(axis=2).mean()
    assert at_apex > in_air + 20  # display units: ~0.16 dB each


def test_volume_off_channel_is_noise_only() -> None:
    s = scenario_from_dict(SMALL)
    (on,), _, _ = _volumes(s, channel=2)
    (off,), _, world = _volumes(s, channel=1)
    assert not world.volume_truth[-1].imaged
    von, voff = _voxels(on), _voxels(off)
    bright = np.percentile(voff, 99.9)
    assert np.sum(von > bright) > 20 * max(1, np.sum(voff > bright))


def test_same_seed_same_volume() -> None:
    s = scenario_from_dict(SMALL)
    (a,), _, _ = _volumes(s, channel=2)
    (b,), _, _ = _volumes(s, channel=2)
    (c,), _, _ = _volumes(s.with_seed(s.seed + 5), channel=2)
    assert a.voxels == b.voxels
    assert a.voxels != c.voxels


def test_z_actuator_range_speed_and_faults() -> None:
    s = scenario_from_dict(SMALL).with_faults(
        parse_inject("serial_disconnect@2:0.5,device=transpupillary_oct"))

    async def main() -> None:
        clock = VirtualClock()
        world = SimWorld.from_scenario(s, clock.now_ns)
        tp = world.transpupillary_oct
        await tp.open()
        t0 = clock.now_ns()
        await tp.move_z_actuator(s.transpupillary_oct.z_actuator_m + 2e-3)
        assert clock.now_ns() - t0 == round(2e-3 / s.transpupillary_oct.z_actuator_speed_m_s
                                            * 1e9)
        assert tp.z_actuator_m == pytest.approx(s.transpupillary_oct.z_actuator_m + 2e-3)
        with pytest.raises(DeviceRejected):
            await tp.move_z_actuator(0.05)
        await anyio.sleep(2.1 - world.t_s())
        with pytest.raises(DeviceDisconnected):
            await tp.acquire_volume()

    run_virtual(main)


def test_the_tool_shaft_appears_where_the_true_pose_puts_it() -> None:
    # Wide in x: the shaft leaves the cornea ~4 mm off axis.
    s = scenario_from_dict({"transpupillary_oct": {"field_of_view_mm": [10.0, 4.0],
                                                   "lateral_step_um": 200.0}})
    (vol,), _, world = _volumes(s, channel=2)
    h = world.volume_truth[-1].oct_from_tool
    tip, axis = h[:3, 3], h[:3, 2] / np.linalg.norm(h[:3, 2])
    # A point on the shaft outside the eye (in air above the cornea), 0.55 mm below
    # the window top: no refraction on the way there, so it is imaged in place.
    z = vol.origin_m[2] + 0.55e-3
    p = tip - (tip[2] - z) / axis[2] * axis
    eye_from_oct = np.linalg.inv(world.eye.oct_from_eye)
    p_eye = eye_from_oct[:3, :3] @ p + eye_from_oct[:3, 3]
    r = float(np.hypot(p_eye[0], p_eye[1]))
    e = s.eye
    assert p_eye[2] < e.cornea_outer_radius_m - np.sqrt(e.cornea_outer_radius_m**2 - r**2)
    i = round((p[0] - vol.origin_m[0]) / vol.voxel_size_m[0])
    j = round((p[1] - vol.origin_m[1]) / vol.voxel_size_m[1])
    k = round((p[2] - vol.origin_m[2]) / vol.voxel_size_m[2])
    assert 1 <= i < vol.shape[0] - 1 and 11 <= j < vol.shape[1] - 1
    v = _voxels(vol).astype(float)
    near = v[i - 1:i + 2, j - 1:j + 2, max(0, k - 45):k + 45].max()
    # Compare with the same depths on A-scans 2 mm to the side (no tool there).
    side = v[i - 1:i + 2, j - 11:j - 8, max(0, k - 45):k + 45].max()
    assert near > side + 40
