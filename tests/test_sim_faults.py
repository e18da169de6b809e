"""Fault kinds: --inject parsing, schedules, and every fault visibly changing a device."""

from __future__ import annotations

import functools
import math
from collections.abc import Awaitable, Callable
from typing import Any

import anyio
import numpy as np
import pytest
from capsule_actors.drivers.sim.faults import FAULT_KINDS, FaultSchedule, FaultSpec, parse_inject
from capsule_actors.drivers.sim.scenario import PA_PER_MMHG, Scenario, load_scenario
from capsule_actors.drivers.sim.world import SimWorld

from capsule_actors.errors import BadInput, DeviceDisconnected
from capsule_actors.messages import JointCommand, f32_array
from capsule_actors.runtime.clock import VirtualClock, run_virtual

POSE = np.array([np.deg2rad(-50.0), np.deg2rad(10.0), 6e-3, 0.0])


# ------------------------------------------------------------------ parsing


def test_parse_inject_examples() -> None:
    f = parse_inject("ascan_dropout@2.5:0.5")
    assert (f.kind, f.at_s, f.duration_s, f.params) == ("ascan_dropout", 2.5, 0.5, ())
    assert f.device == "intraocular_oct"
    g = parse_inject("second_tissue@3,offset_mm=-0.25,reflectivity=2")
    assert g.duration_s == FAULT_KINDS["second_tissue"].default_duration_s
    assert g.get("offset_m") == pytest.approx(-0.25e-3)
    assert g.get("reflectivity") == 2.0
    h = parse_inject("latency_spike@1:2,device=robot,delay_ms=300")
    assert h.device == "robot" and h.get("delay_s") == pytest.approx(0.3)
    assert parse_inject(h.to_inject()) == h
    assert parse_inject("iop_excursion@0:1").get("delta_pa") == pytest.approx(15 * PA_PER_MMHG)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("ascan_dropout", "expected NAME@T[:DURATION]"),
        ("ascan_dropout@", "expected NAME@T[:DURATION]"),
        ("ascan_dropout@x:1", "must be numbers"),
        ("ascan_dropout@1:-1", "duration_s: -1.0 is out of range"),
        ("ascan_dropout@-1", "at_s: -1.0 is out of range"),
        ("meteor@1", "unknown fault kind 'meteor'"),
        ("ascan_nan@1:1,fraction", "is not KEY=VALUE"),
        ("ascan_nan@1:1,fraction=2", "fraction: 2.0 is out of range (0..1)"),
        ("ascan_nan@1:1,gain=2", "gain: unknown key for fault ascan_nan"),
        ("motor_stall@1:1,joint=elbow", "joint: 'elbow' is not one of"),
        ("serial_disconnect@1,device=toaster", "device: 'toaster' is not one of"),
    ],
)
def test_parse_inject_rejects_bad_text_in_one_line(text: str, message: str) -> None:
    with pytest.raises(BadInput) as info:
        parse_inject(text)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_every_kind_round_trips_through_inject_and_table() -> None:
    from capsule_actors.drivers.sim.faults import make_fault

    for name in FAULT_KINDS:
        f = parse_inject(f"{name}@1.25:0.75")
        assert parse_inject(f.to_inject()) == f
        assert make_fault(f.to_dict()) == f


def test_schedule_activation_windows() -> None:
    a = parse_inject("ascan_dropout@1:0.5")
    b = parse_inject("ascan_dropout@1.4:1")
    c = parse_inject("latency_spike@0:10,device=robot")
    sched = FaultSchedule([b, c, a])
    assert sched.active("intraocular_oct", 0.99) == ()
    assert sched.active("intraocular_oct", 1.0) == (a,)
    assert sched.active("intraocular_oct", 1.45) == (a, b)
    assert sched.active("intraocular_oct", 1.5) == (b,)  # windows are half open
    assert sched.active("intraocular_oct", 2.4) == ()
    assert sched.active("robot", 5.0) == (c,)
    assert sched.active("switch", 5.0) == ()
    assert sched.overlapping("intraocular_oct", 0.9, 1.01) == (a,)
    assert sched.next_end_after("intraocular_oct", "ascan_dropout", 1.2) == pytest.approx(2.4)
    assert sched.active_kind("robot", "latency_spike", 3.0) is c
    with pytest.raises(ValueError):
        sched.active("toaster", 1.0)
    with pytest.raises(ValueError):
        FaultSpec("ascan_dropout", 1.0, 0.0)


# ------------------------------------------------------------------ effects on the probe


def _run(scenario: Scenario, body: Callable[[SimWorld, VirtualClock], Awaitable[Any]]) -> Any:
    async def main() -> Any:
        clock = VirtualClock()
        world = SimWorld.from_scenario(scenario, clock.now_ns)
        for dev in (world.robot, world.intraocular_oct, world.switch, world.iop):
            await dev.open()
        await world.robot.command(JointCommand(stamp_ns=0, theta1_rad=POSE[0],
                                               theta2_rad=POSE[1], d3_m=POSE[2],
                                               theta4_rad=POSE[3]))
        return await body(world, clock)

    return run_virtual(main)


def _blocks(scenario: Scenario, n: int) -> list:
    async def body(world: SimWorld, clock: VirtualClock) -> list:
        for _ in range(100):  # read continuously; keep blocks from t = 0.95 s (settled) on
            first = await world.intraocular_oct.read_ascan()
            if first.stamp_ns > 950_000_000:
                break
        return [first] + [await world.intraocular_oct.read_ascan() for _ in range(n - 1)]

    return _run(scenario, body)


def _samples(blocks: list) -> list[np.ndarray]:
    return [f32_array(b.samples) for b in blocks]


@functools.cache
def _clean() -> list:
    return _blocks(load_scenario(None), 4)


def _faulted(spec: str) -> list[np.ndarray]:
    return _samples(_blocks(load_scenario(None).with_faults(parse_inject(spec)), 4))


def test_dropout_skips_blocks_until_the_window_ends() -> None:
    blocks = _blocks(load_scenario(None).with_faults(parse_inject("ascan_dropout@1.0:0.3")), 2)
    assert blocks[0].stamp_ns == 1_000_000_000  # block [0.95, 1.0) before the window
    assert blocks[1].stamp_ns == 1_350_000_000  # first block entirely after 1.3 s
    assert blocks[1].seq == blocks[0].seq + 1


def test_garbage_nan_and_saturation_change_the_samples() -> None:
    clean = _samples(_clean())
    garbage = _faulted("ascan_garbage@0.9:1,fraction=1")
    nan = _faulted("ascan_nan@0.9:1,fraction=0.1")
    sat = _faulted("ascan_saturation@0.9:1,gain=10")
    for g, c in zip(garbage, clean, strict=True):
        # Uniform noise over the range: the capsule edge is gone.
        assert np.corrcoef(g, c)[0, 1] < 0.2
        assert np.all(np.isfinite(g))
    for x in nan:
        share = float(np.mean(np.isnan(x)))
        assert 0.05 < share < 0.15
    for x, c in zip(sat, clean, strict=True):
        assert np.max(x) == pytest.approx(np.max(c))  # clipped at the clean peak
        top = np.sum(x >= np.max(x) * 0.999)
        assert top > 10 * max(1, int(np.sum(c >= np.max(c) * 0.999)))  # flat-topped
        assert np.median(x) > 5 * np.median(c)  # raised floor
    assert all(np.all(np.isfinite(c)) for c in clean)


def test_second_tissue_adds_an_edge_in_front_of_the_capsule() -> None:
    clean = np.mean(_samples(_clean()), axis=0)
    extra = np.mean(_faulted("second_tissue@0.9:1,offset_mm=-0.4,reflectivity=1"), axis=0)
    spacing = _clean()[0].sample_spacing_m
    k_capsule = int(np.argmax(np.diff(clean)))
    k_expected = k_capsule - round(0.4e-3 * 1.0 / spacing)  # air: optical = physical
    window = slice(k_expected - 5, k_expected + 6)
    assert np.max(extra[window]) > 20 * np.max(clean[window])
    near = slice(k_expected - 15, k_expected + 15)
    assert int(np.argmax(np.diff(extra[near]))) + near.start in range(k_expected - 3,
                                                                       k_expected + 4)
    # The capsule edge itself is still there.
    assert np.max(extra[k_capsule - 2:k_capsule + 10]) > 0.5 * np.max(clean)


def test_latency_spike_delays_delivery_not_acquisition() -> None:
    s = load_scenario(None).with_faults(parse_inject("latency_spike@0.96:0.1,delay_ms=80"))

    async def body(world: SimWorld, clock: VirtualClock) -> tuple[int, int]:
        while (await world.intraocular_oct.read_ascan()).stamp_ns < 950_000_000:
            pass
        await anyio.sleep(0.02)  # t = 0.97 s, inside the spike window
        t0 = clock.now_ns()
        block = await world.intraocular_oct.read_ascan()
        return clock.now_ns() - t0, block.stamp_ns

    waited, stamp = _run(s, body)
    assert waited == 80_000_000  # the spike; by then block [0.95, 1.0) was waiting
    assert stamp == 1_000_000_000  # stamped at acquisition, delivered at 1.05 s


def test_disconnect_raises_on_every_device_while_active() -> None:
    for device in ("intraocular_oct", "switch", "iop", "robot"):
        s = load_scenario(None).with_faults(
            parse_inject(f"serial_disconnect@1.0:0.5,device={device}"))

        async def body(world: SimWorld, clock: VirtualClock, device: str = device) -> None:
            call = {"intraocular_oct": world.intraocular_oct.read_ascan,
                    "switch": world.switch.query_channel,
                    "iop": world.iop.read_pressure,
                    "robot": world.robot.read_state}[device]
            await call()
            await anyio.sleep(1.1 - world.t_s())
            with pytest.raises(DeviceDisconnected):
                await call()
            await anyio.sleep(0.5)
            await call()

        _run(s, body)


def test_fault_randomness_is_deterministic() -> None:
    a = _faulted("ascan_nan@0.9:1,fraction=0.3")
    b = _faulted("ascan_nan@0.9:1,fraction=0.3")
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.isnan(x), np.isnan(y))
    assert not math.isnan(float(np.nanmax(a[0])))
