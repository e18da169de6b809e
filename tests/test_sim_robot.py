"""SimRobot through the world on the virtual clock: commands, encoders, limits, faults."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any

import anyio
import numpy as np
import pytest
from capsule_actors.drivers.base import RobotDriver
from capsule_actors.drivers.sim.faults import parse_inject
from capsule_actors.drivers.sim.scenario import Scenario, load_scenario
from capsule_actors.drivers.sim.world import SimWorld

from capsule_actors.errors import DeviceDisconnected, DeviceRejected
from capsule_actors.kinematics import forward_kinematics, inverse_kinematics
from capsule_actors.messages import JointCommand, JointState
from capsule_actors.runtime.clock import VirtualClock, run_virtual


def _in_world(scenario: Scenario, body: Callable[[SimWorld, VirtualClock], Awaitable[Any]]) -> Any:
    async def main() -> Any:
        clock = VirtualClock()
        world = SimWorld.from_scenario(scenario, clock.now_ns)
        await world.robot.open()
        return await body(world, clock)

    return run_virtual(main)


def _cmd(q: np.ndarray) -> JointCommand:
    return JointCommand(stamp_ns=0, theta1_rad=float(q[0]), theta2_rad=float(q[1]),
                        d3_m=float(q[2]), theta4_rad=float(q[3]))


def _joints(s: JointState) -> np.ndarray:
    return np.array([s.theta1_rad, s.theta2_rad, s.d3_m, s.theta4_rad])


def test_sim_robot_implements_the_driver_interface() -> None:
    world = SimWorld.from_scenario(load_scenario(None), lambda: 0)
    assert isinstance(world.robot, RobotDriver)


def test_commanded_pose_settles_on_the_encoder_within_resolution() -> None:
    s = load_scenario(None)
    res = np.array([s.noise.robot_angle_resolution_rad] * 2 + [s.noise.robot_resolution_m]
                   + [s.noise.robot_angle_resolution_rad])

    async def body(world: SimWorld, clock: VirtualClock) -> None:
        # A target point in {b} reached through IK with the NOMINAL model (what the
        # software knows), commanded, read back from the encoders.
        stage = np.asarray(s.robot.stage_m)
        q_goal = np.array([np.deg2rad(-55.0), np.deg2rad(12.0), 6.5e-3, 0.2])
        tip_b = forward_kinematics(q_goal, world.nominal_kinematics, stage)[:3, 3]
        ik = inverse_kinematics(tip_b, world.nominal_kinematics, 0.2, stage, world.limits)
        assert ik.ok
        await world.robot.command(_cmd(ik.q))
        await anyio.sleep(3.0)
        state = await world.robot.read_state()
        err = np.abs(_joints(state) - ik.q)
        assert np.all(err <= res * 0.5 + 1e-12), err / res
        assert abs(state.following_error_m) <= s.noise.robot_resolution_m
        assert state.fault == ""
        assert state.stamp_ns == clock.now_ns()
        # FK of the encoder reading (nominal) is within a micrometre of the target...
        tip_read = forward_kinematics(_joints(state), world.nominal_kinematics,
                                      [state.stage_x_m, state.stage_y_m, state.stage_z_m])
        assert np.linalg.norm(tip_read[:3, 3] - tip_b) < 1.5e-6
        # ...while the TRUE tip is off by the hidden kinematic errors (tens of um).
        true_tip_b = np.linalg.inv(world.true_oct_from_base) @ world.true_oct_from_tool()
        miss = np.linalg.norm(true_tip_b[:3, 3] - tip_b)
        assert 5e-6 < miss < 500e-6

    _in_world(s, body)


def test_moving_reports_following_error_and_stage_moves() -> None:
    s = load_scenario(None)

    async def body(world: SimWorld, clock: VirtualClock) -> None:
        first = await world.robot.read_state()
        q = _joints(first)
        q[2] += 3e-3
        await world.robot.command(_cmd(q))
        await anyio.sleep(0.015)
        mid = await world.robot.read_state()
        assert first.d3_m < mid.d3_m < q[2]
        # The profile leads the axis as the ramp starts; a type-2 loop (PID on an
        # integrating plant) then tracks the ramp with no steady lag.
        assert mid.following_error_m > 10e-6
        assert mid.fault == ""  # within the limit while tracking normally
        await anyio.sleep(0.2)
        assert abs((await world.robot.read_state()).following_error_m) < 10e-6
        await world.robot.move_stage(3e-3, -1e-3, 1.5e-3)
        await anyio.sleep(2.0)
        st = await world.robot.read_state()
        assert st.stage_x_m == pytest.approx(3e-3, abs=1e-6)
        assert st.d3_m == pytest.approx(q[2], abs=1e-6)

    _in_world(s, body)


def test_limits_are_refused_and_halt_holds() -> None:
    s = load_scenario(None)

    async def body(world: SimWorld, clock: VirtualClock) -> None:
        q = _joints(await world.robot.read_state())
        bad = q.copy()
        bad[1] = np.deg2rad(50.0)
        with pytest.raises(DeviceRejected, match="LIMIT theta2"):
            await world.robot.command(_cmd(bad))
        with pytest.raises(DeviceRejected, match="RANGE"):
            await world.robot.command(_cmd(np.array([np.nan, 0.0, 0.0, 0.0])))
        with pytest.raises(DeviceRejected, match="stage"):
            await world.robot.move_stage(0.2, 0.0, 0.0)
        goal = q.copy()
        goal[2] += 5e-3
        await world.robot.command(_cmd(goal))
        await anyio.sleep(0.3)
        await world.robot.halt()
        held = await world.robot.read_state()
        await anyio.sleep(1.0)
        later = await world.robot.read_state()
        assert held.d3_m < goal[2] - 1e-3
        assert later.d3_m == pytest.approx(held.d3_m, abs=20e-6)

    _in_world(s, body)


def _run_move(scenario: Scenario, probe_s: float) -> tuple[JointState, JointState, np.ndarray]:
    async def body(world: SimWorld, clock: VirtualClock) -> tuple[JointState, JointState,
                                                                   np.ndarray]:
        q = _joints(await world.robot.read_state())
        q[0] -= np.deg2rad(5.0)
        q[2] += 2e-3
        await world.robot.command(_cmd(q))
        await anyio.sleep(probe_s)
        a = await world.robot.read_state()
        await anyio.sleep(0.3)
        b = await world.robot.read_state()
        return a, b, world.arm.position.copy()

    return _in_world(scenario, body)


def test_encoder_freeze_fault() -> None:
    s = load_scenario(None).with_faults(parse_inject("encoder_freeze@0.1:2"))
    a, b, true_axes = _run_move(s, 0.3)
    assert _joints(a).tolist() == _joints(b).tolist()  # frozen readings
    assert abs(true_axes[2] - b.d3_m) > 1e-4  # while the arm really moved on
    clean_a, clean_b, _ = _run_move(load_scenario(None), 0.3)
    assert clean_a.d3_m != clean_b.d3_m


@pytest.mark.parametrize("spec", ["motor_stall@0:2,joint=d3",
                                  "following_error@0:2,joint=d3,drive_factor=0.02"])
def test_stall_and_following_error_faults(spec: str) -> None:
    s = load_scenario(None).with_faults(parse_inject(spec))
    _a, b, _ = _run_move(s, 0.5)
    assert abs(b.following_error_m) > s.robot.following_error_limit_m
    assert b.fault == "FOLLOWING"
    _clean_a, clean_b, _ = _run_move(load_scenario(None), 0.5)
    assert clean_b.fault == ""


def test_stalled_rotary_joint_is_flagged_at_the_tip() -> None:
    s = load_scenario(None).with_faults(parse_inject("motor_stall@0:2,joint=theta1"))
    _a, b, _ = _run_move(s, 0.5)
    assert b.fault == "FOLLOWING"
    assert abs(b.following_error_m) < s.robot.following_error_limit_m  # d3 itself is fine


def test_disconnect_and_latency_faults() -> None:
    s = load_scenario(None).with_faults(parse_inject("serial_disconnect@1:0.5,device=robot"),
                                        parse_inject("latency_spike@2:0.5,device=robot,"
                                                     "delay_ms=150"))

    async def body(world: SimWorld, clock: VirtualClock) -> None:
        await anyio.sleep(1.1)
        with pytest.raises(DeviceDisconnected):
            await world.robot.read_state()
        await anyio.sleep(0.5)
        t0 = clock.now_ns()
        await world.robot.read_state()
        assert clock.now_ns() == t0  # healthy: no delay
        await anyio.sleep(2.1 - world.t_s())
        t0 = clock.now_ns()
        st = await world.robot.read_state()
        assert clock.now_ns() - t0 == 150_000_000
        assert st.stamp_ns == clock.now_ns()

    _in_world(s, body)
