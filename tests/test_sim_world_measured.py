"""SimWorld.follow_measured_joints: the OCTs see the tool where a real robot's encoders say."""

from __future__ import annotations

import numpy as np
import pytest
from capsule_actors.drivers.sim.scenario import load_scenario
from capsule_actors.drivers.sim.world import SimWorld

from capsule_actors.kinematics import forward_kinematics
from capsule_actors.messages import JointState

NS = 1_000_000_000


def _state(t_ns: int, q: list[float], stage: list[float]) -> JointState:
    return JointState(stamp_ns=t_ns, theta1_rad=q[0], theta2_rad=q[1], d3_m=q[2], theta4_rad=q[3],
                      stage_x_m=stage[0], stage_y_m=stage[1], stage_z_m=stage[2],
                      following_error_m=0.0, fault="")


class _Clock:
    def __init__(self) -> None:
        self.t_ns = 10 * NS

    def __call__(self) -> int:
        return self.t_ns


def test_measured_joints_place_the_tool_and_interpolate() -> None:
    clock = _Clock()
    world = SimWorld.from_scenario(load_scenario(None), clock)
    sim_pose = world.true_oct_from_tool()
    world.follow_measured_joints()
    assert world.follows_measured_joints
    q0, q1 = [-0.8, 0.1, 2e-3, 0.0], [-0.8, 0.1, 3e-3, 0.2]
    stage = [2e-3, -1e-3, 1.5e-3]
    world.observe_joint_state(_state(clock.t_ns, q0, stage))
    world.observe_joint_state(_state(clock.t_ns + NS // 10, q1, stage))
    # Half-way between the two readings (t_s is seconds since the world began).
    mid = world.true_axes_at(world.t_s(clock.t_ns + NS // 20))
    assert np.allclose(mid[:4], 0.5 * (np.array(q0) + np.array(q1)), rtol=0, atol=1e-12)
    assert np.allclose(mid[4:], stage, rtol=0, atol=1e-15)
    # After the latest reading it is held; before the first, the first.
    late = world.true_axes_at(world.t_s(clock.t_ns + NS))
    assert np.allclose(late[:4], q1, rtol=0, atol=0)
    assert np.allclose(world.true_axes_at(0.0)[:4], q0, rtol=0, atol=0)
    # The pose goes through the scenario's true kinematics and base pose.
    clock.t_ns += NS
    expected = world.true_oct_from_base @ forward_kinematics(np.array(q1), world.true_kinematics,
                                                             np.array(stage))
    assert np.allclose(world.true_oct_from_tool(), expected, rtol=0, atol=1e-12)
    assert not np.allclose(world.true_oct_from_tool(), sim_pose)


def test_measured_joints_ignore_stale_and_non_finite_readings() -> None:
    clock = _Clock()
    world = SimWorld.from_scenario(load_scenario(None), clock)
    world.observe_joint_state(_state(clock.t_ns, [-0.5, 0.0, 1e-3, 0.0], [0.0, 0.0, 0.0]))
    world.follow_measured_joints()  # before: ignored (simulation)
    with pytest.raises(AssertionError, match="observe_joint_state"):
        world.true_axes_at(0.0)
    world.observe_joint_state(_state(clock.t_ns, [-0.8, 0.1, 2e-3, 0.0], [0.0, 0.0, 0.0]))
    world.observe_joint_state(_state(clock.t_ns - 1, [-0.1, 0.1, 2e-3, 0.0], [0.0, 0.0, 0.0]))
    world.observe_joint_state(_state(clock.t_ns + 1, [float("nan"), 0.1, 2e-3, 0.0],
                                     [0.0, 0.0, 0.0]))
    assert world.true_axes_at(world.t_s(clock.t_ns + NS))[0] == -0.8
