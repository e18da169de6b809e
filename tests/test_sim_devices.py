"""SimSwitch latency, SimIOP convergence, tissue motion, OCT timing and determinism."""

from __future__ import annotations

import math
from collections.abc import Awaitable, Callable
from typing import Any

import anyio
import numpy as np
import pytest
from capsule_actors.drivers.base import (
    IntraocularOCTDriver,
    IOPDriver,
    OpticalSwitchDriver,
    TranspupillaryOCTDriver,
)
from capsule_actors.drivers.sim.faults import parse_inject
from capsule_actors.drivers.sim.scenario import (
    PA_PER_MMHG,
    Scenario,
    load_scenario,
    scenario_from_dict,
)
from capsule_actors.drivers.sim.tissue_motion import TissueMotion
from capsule_actors.drivers.sim.world import SimWorld

from capsule_actors.errors import DeviceRejected, DeviceTimeout
from capsule_actors.messages import JointCommand, f32_array
from capsule_actors.runtime.clock import VirtualClock, run_virtual


def _in_world(scenario: Scenario, body: Callable[[SimWorld, VirtualClock], Awaitable[Any]]) -> Any:
    async def main() -> Any:
        clock = VirtualClock()
        world = SimWorld.from_scenario(scenario, clock.now_ns)
        for dev in (world.robot, world.intraocular_oct, world.switch, world.iop):
            await dev.open()
        return await body(world, clock)

    return run_virtual(main)


def test_world_devices_implement_the_driver_interface() -> None:
    w = SimWorld.from_scenario(load_scenario(None), lambda: 0)
    assert isinstance(w.intraocular_oct, IntraocularOCTDriver)
    assert isinstance(w.transpupillary_oct, TranspupillaryOCTDriver)
    assert isinstance(w.switch, OpticalSwitchDriver)
    assert isinstance(w.iop, IOPDriver)


# ------------------------------------------------------------------ switch


def test_switch_echoes_after_5_ms_and_blanks_the_probe_meanwhile() -> None:
    s = load_scenario(None)

    async def body(world: SimWorld, clock: VirtualClock) -> None:
        assert await world.switch.query_channel() == 1
        a = await world.intraocular_oct.read_ascan()  # block 0: [0, 50) ms
        t0 = clock.now_ns()
        assert t0 == 50_000_000
        await anyio.sleep(0.010)  # inside block 1
        t_cmd = clock.now_ns()
        assert await world.switch.set_channel(2) == 2
        assert clock.now_ns() - t_cmd == 5_000_000  # paper: 5 ms latency
        assert await world.switch.set_channel(1) == 1
        # Blocks 1 (switch on 2 / switching) is lost; block 2 [100, 150) ms is fine.
        b = await world.intraocular_oct.read_ascan()
        assert b.seq == a.seq + 1
        assert b.stamp_ns == 150_000_000
        assert world.intraocular_oct.missing_blocks == 1
        # A query during a switch answers once settled.
        async with anyio.create_task_group() as tg:
            tg.start_soon(world.switch.set_channel, 2)
            await anyio.sleep(0.001)
            assert await world.switch.query_channel() == 2
        with pytest.raises(DeviceRejected):
            await world.switch.set_channel(3)

    _in_world(s, body)


def test_switch_no_echo_times_out_and_does_not_move() -> None:
    s = load_scenario(None).with_faults(parse_inject("switch_no_echo@0:1"))

    async def body(world: SimWorld, clock: VirtualClock) -> None:
        t0 = clock.now_ns()
        with pytest.raises(DeviceTimeout):
            await world.switch.set_channel(2)
        assert clock.now_ns() - t0 == round(s.switch.echo_timeout_s * 1e9)
        assert await world.switch.query_channel() == 1
        await anyio.sleep(1.0)
        assert await world.switch.set_channel(2) == 2

    _in_world(s, body)


# ------------------------------------------------------------------ IOP


def _iop_trace(scenario: Scenario, times_s: list[float]) -> list[float]:
    async def body(world: SimWorld, clock: VirtualClock) -> list[float]:
        out = []
        for t in times_s:
            await anyio.sleep(t - world.t_s())
            out.append((await world.iop.read_pressure()).iop_pa)
        return out

    return _in_world(scenario, body)


def test_iop_converges_first_order_to_target() -> None:
    s = scenario_from_dict({"iop": {"initial_mmhg": 5.0, "target_mmhg": 20.0,
                                    "time_constant_s": 2.0, "noise_mmhg": 0.3}})
    quiet = scenario_from_dict({"iop": {"initial_mmhg": 5.0, "target_mmhg": 20.0,
                                        "time_constant_s": 2.0, "noise_mmhg": 0.0}})
    p_tau = _iop_trace(quiet, [2.0])[0] / PA_PER_MMHG
    assert p_tau == pytest.approx(20.0 - 15.0 * math.exp(-1.0), abs=1e-9)
    late = np.array(_iop_trace(s, [12.0 + 0.1 * i for i in range(200)])) / PA_PER_MMHG
    assert late.mean() == pytest.approx(20.0, abs=0.1)  # 6 tau later, within noise/sqrt(n)
    assert late.std() == pytest.approx(0.3, rel=0.2)


def test_iop_target_change_and_excursion_fault() -> None:
    s = load_scenario(None).with_faults(parse_inject("iop_excursion@1:2,delta_mmhg=20"))
    s = scenario_from_dict({**s.to_dict(), "iop": {**s.to_dict()["iop"], "noise_mmhg": 0.0}})

    async def body(world: SimWorld, clock: VirtualClock) -> tuple[float, float, float]:
        await anyio.sleep(2.9)
        high = (await world.iop.read_pressure()).iop_pa / PA_PER_MMHG
        await anyio.sleep(10.0)
        back = (await world.iop.read_pressure()).iop_pa / PA_PER_MMHG
        await world.iop.set_target(25 * PA_PER_MMHG)
        with pytest.raises(DeviceRejected):
            await world.iop.set_target(-1.0)
        await anyio.sleep(20.0)
        new = (await world.iop.read_pressure()).iop_pa / PA_PER_MMHG
        return high, back, new

    high, back, new = _in_world(s, body)
    tau = s.iop.time_constant_s
    assert high == pytest.approx(15.0 + 20.0 * (1 - math.exp(-1.9 / tau)), abs=1e-6)
    excess_at_end = 20.0 * (1 - math.exp(-2.0 / tau))
    assert back == pytest.approx(15.0 + excess_at_end * math.exp(-9.9 / tau), abs=1e-6)
    assert new == pytest.approx(25.0, abs=0.01)


# ------------------------------------------------------------------ tissue motion


def test_tissue_motion_path_does_not_depend_on_query_pattern() -> None:
    def make() -> TissueMotion:
        return TissueMotion(30e-6, 0.5, [0, 0, 1], 20e-6, 5.0, np.random.default_rng(3))

    dense, sparse = make(), make()
    ts = np.arange(0.0, 20.0, 0.013)
    a = np.array([dense.offset_m(t) for t in ts])
    b = np.array([sparse.offset_m(t) for t in ts[::50]])
    np.testing.assert_allclose(a[::50], b, rtol=0, atol=1e-15)
    # Sinusoid along z plus drift of the requested size.
    still = TissueMotion(30e-6, 0.5, [0, 0, 2], 0.0, 5.0, np.random.default_rng(3))
    z = np.array([still.offset_m(t)[2] for t in ts])
    assert np.max(np.abs(z)) == pytest.approx(30e-6, rel=0.01)
    assert np.all(np.array([still.offset_m(t)[:2] for t in ts]) == 0.0)
    assert 5e-6 < np.std(a[:, 0]) < 40e-6


# ------------------------------------------------------------------ intraocular OCT


def _ascans(scenario: Scenario, n: int, q: np.ndarray | None = None) -> tuple[list, SimWorld]:
    async def body(world: SimWorld, clock: VirtualClock) -> tuple[list, SimWorld]:
        if q is not None:
            await world.robot.command(JointCommand(stamp_ns=0, theta1_rad=q[0], theta2_rad=q[1],
                                                   d3_m=q[2], theta4_rad=q[3]))
            await anyio.sleep(1.0)
        return [await world.intraocular_oct.read_ascan() for _ in range(n)], world

    return _in_world(scenario, body)


POSE = np.array([np.deg2rad(-50.0), np.deg2rad(10.0), 6e-3, 0.0])


def test_ascans_arrive_at_20_hz_and_see_the_capsule_where_the_truth_is() -> None:
    s = load_scenario(None)
    blocks, world = _ascans(s, 20, POSE)
    stamps = np.array([b.stamp_ns for b in blocks])
    assert np.all(np.diff(stamps) == 50_000_000)  # 100 lines at 2 kHz
    assert [b.seq for b in blocks] == list(range(20))
    truth = list(world.ascan_truth)[-20:]
    assert {t.surface_kind for t in truth} == {"capsule"}
    # The fibre ray is the true tooltip + fiber_offset along the tool axis.
    h = world.true_oct_from_tool()
    origin, axis = world.true_fiber_ray()
    np.testing.assert_allclose(origin, h[:3, 3] + s.noise.fiber_offset_m * h[:3, 2], atol=1e-12)
    hit = origin + truth[-1].true_distance_m * axis
    capsule = world.eye.capsule_surface  # the true bag (an ellipsoid here)
    assert abs(float(capsule.implicit(hit))) < 1e-6
    # The strongest edge of the averaged A-scan sits at the true optical distance.
    x = np.mean([f32_array(b.samples) for b in blocks], axis=0)
    edge_m = float(np.argmax(np.diff(x))) * blocks[0].sample_spacing_m
    assert edge_m == pytest.approx(truth[-1].true_optical_distance_m, abs=3 * 9.4e-6)


def test_same_seed_same_bytes_other_seed_other_bytes() -> None:
    s = load_scenario(None)
    a, _ = _ascans(s, 5, POSE)
    b, _ = _ascans(s, 5, POSE)
    c, _ = _ascans(s.with_seed(s.seed + 1), 5, POSE)
    assert [x.samples for x in a] == [x.samples for x in b]
    assert [x.samples for x in a] != [x.samples for x in c]
    # A fault on another device does not change the probe's stream.
    d, _ = _ascans(s.with_faults(parse_inject("iop_excursion@0:1")), 5, POSE)
    assert [x.samples for x in a] == [x.samples for x in d]


def test_slow_reader_finds_a_bounded_buffer() -> None:
    s = load_scenario(None)

    async def body(world: SimWorld, clock: VirtualClock) -> tuple[int, int]:
        await anyio.sleep(2.0)  # 40 blocks were produced meanwhile
        first = await world.intraocular_oct.read_ascan()
        return first.stamp_ns, world.intraocular_oct.dropped_blocks

    stamp, dropped = _in_world(s, body)
    assert dropped == 32 and stamp == 1_650_000_000  # oldest of the 8 kept blocks


def test_pig_scenario_moves_the_eye_and_sees_tissue() -> None:
    from pathlib import Path

    pig = load_scenario(Path(__file__).resolve().parents[1] / "capsule_actors/data/pig.toml")
    _blocks, world = _ascans(pig, 40, POSE)
    d = np.array([t.true_distance_m for t in list(world.ascan_truth)[-40:]])
    assert np.all(np.isfinite(d))
    assert np.ptp(d) > 5e-6  # tissue motion changes the true distance over 2 s
    assert world.motion.still is False


def test_true_surface_matches_the_ascan_truth() -> None:
    s = load_scenario(None)
    _blocks, world = _ascans(s, 2, POSE)
    last = world.ascan_truth[-1]
    d, opt, kind = world.true_surface(last.t_mid_s)
    assert kind == "capsule" and last.surface_kind == "capsule"
    assert d == pytest.approx(last.true_distance_m, abs=1e-12)
    assert opt == pytest.approx(last.true_optical_distance_m, abs=1e-12)


def _script(scenario: Scenario) -> list[bytes]:
    """Every device's output over a short scripted run, encoded."""
    import msgspec

    async def body(world: SimWorld, clock: VirtualClock) -> list[bytes]:
        await world.transpupillary_oct.open()
        out: list[Any] = []
        await world.robot.command(JointCommand(stamp_ns=0, theta1_rad=POSE[0],
                                               theta2_rad=POSE[1], d3_m=POSE[2],
                                               theta4_rad=POSE[3]))
        for _ in range(6):
            out.append(await world.intraocular_oct.read_ascan())
            out.append(await world.robot.read_state())
            out.append(await world.iop.read_pressure())
        out.append(await world.switch.set_channel(2))
        out.append(await world.transpupillary_oct.acquire_volume())
        return [msgspec.msgpack.encode(m) for m in out]

    return _in_world(scenario, body)


def test_same_seed_gives_identical_outputs_on_every_device() -> None:
    small = {"transpupillary_oct": {"field_of_view_mm": [4.0, 4.0], "lateral_step_um": 400.0},
             "seed": 11}
    pig = {**small, "eye": {"kind": "pig"}}
    for table in (small, pig):
        s = scenario_from_dict(table)
        a, b = _script(s), _script(s)
        assert a == b
        c = _script(s.with_seed(12))
        assert a != c


def _edge_width_samples(mean: np.ndarray) -> int:
    """10-90 % rise width (samples) of the strongest edge of a noise-free profile."""
    k = int(np.argmax(np.diff(mean)))
    lo, hi = mean[max(0, k - 60)], mean[k + 1:k + 60].max()
    seg = (mean[max(0, k - 60):k + 60] - lo) / (hi - lo)
    return int(np.argmax(seg >= 0.9)) - int(np.argmax(seg >= 0.1))


def test_insertion_during_a_block_blurs_the_edge() -> None:
    s = load_scenario(None)

    async def body(world: SimWorld, clock: VirtualClock) -> tuple[int, int]:
        await world.robot.command(JointCommand(stamp_ns=0, theta1_rad=POSE[0],
                                               theta2_rad=POSE[1], d3_m=4e-3,
                                               theta4_rad=POSE[3]))
        await anyio.sleep(1.0)
        await world.intraocular_oct.read_ascan()
        while (await world.intraocular_oct.read_ascan()).stamp_ns < clock.now_ns():
            pass
        static = world.intraocular_oct.last_mean_intensity
        assert static is not None
        await world.robot.command(JointCommand(stamp_ns=0, theta1_rad=POSE[0],
                                               theta2_rad=POSE[1], d3_m=6e-3,
                                               theta4_rad=POSE[3]))
        await anyio.sleep(0.15)  # d3 now moves at 5 mm/s: 250 um per 50 ms block
        await world.intraocular_oct.read_ascan()
        moving = world.intraocular_oct.last_mean_intensity
        assert moving is not None
        return _edge_width_samples(static), _edge_width_samples(moving)

    static_w, moving_w = _in_world(s, body)
    assert static_w <= 3
    # 250 um of travel in air is ~27 samples of 9.4 um: the edge spreads over most of it.
    assert moving_w >= 15


def test_many_switches_keep_the_channel_history_right() -> None:
    s = load_scenario(None)

    async def body(world: SimWorld, clock: VirtualClock) -> tuple[int | None, ...]:
        for i in range(301):  # more than the kept history; ends on channel 2
            await world.switch.set_channel(2 if i % 2 == 0 else 1)
        await anyio.sleep(0.2)
        now = clock.now_ns()
        first_kept_start, _end, first_kept_channel = world._switch_events[0]
        before = world.channel_over(first_kept_start - 2_000, first_kept_start - 1_000)
        return (world.channel_over(now - 100_000_000, now), world.switch_channel, before,
                3 - first_kept_channel)

    over, channel, before, expected_before = _in_world(s, body)
    assert over == channel == 2
    assert before == expected_before  # the channel set by the last evicted switch
