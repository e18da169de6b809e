from __future__ import annotations

import numpy as np
import pytest

from capsule_actors.kinematics import (
    JointLimits,
    KinematicParams,
    forward_kinematics,
    inverse_kinematics,
    tool_axis_nominal,
)


def test_nominal_shaft_direction_matches_closed_form() -> None:
    rng = np.random.default_rng(3)
    q = np.column_stack([rng.uniform(-1.4, 0, 50), rng.uniform(-0.7, 0.7, 50),
                         rng.uniform(0, 0.02, 50), rng.uniform(-3, 3, 50)])
    poses = forward_kinematics(q, KinematicParams.nominal())
    axis = tool_axis_nominal(q[:, 0], q[:, 1])
    np.testing.assert_allclose(poses[:, :3, 2], axis, atol=1e-12)
    # the tooltip lies on the shaft, d3 from the RCM
    np.testing.assert_allclose(poses[:, :3, 3], axis * q[:, 2:3], atol=1e-12)
    # rotations stay orthonormal
    r = poses[:, :3, :3]
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape),
                               atol=1e-12)


def test_theta1_negative_points_down() -> None:
    pose = forward_kinematics([np.deg2rad(-50), np.deg2rad(10), 0.0, 0.0],
                              KinematicParams.nominal())
    assert pose[2, 2] < -0.7


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ik_round_trip_on_perturbed_arm(seed: int) -> None:
    rng = np.random.default_rng(seed)
    true = KinematicParams.nominal().perturbed(rng, 50e-6, np.deg2rad(0.3))
    stage = np.array([0.001, -0.002, 0.0005])
    for _ in range(20):
        q = np.array([rng.uniform(-1.2, -0.2), rng.uniform(-0.5, 0.5),
                      rng.uniform(0.002, 0.02), rng.uniform(-1, 1)])
        tip = forward_kinematics(q, true, stage)[:3, 3]
        res = inverse_kinematics(tip, true, q[3], stage)
        assert res.ok, res.reason
        np.testing.assert_allclose(res.q, q, atol=1e-9)


def test_ik_reports_limits_and_unreachable() -> None:
    params = KinematicParams.nominal()
    limits = JointLimits()
    up = inverse_kinematics([0.0, 0.0, 0.01], params, limits=limits)  # pointing up: theta1 > 0
    assert not up.ok
    assert "limits" in up.reason
    at_rcm = inverse_kinematics([0.0, 0.0, 0.0], params)
    assert not at_rcm.ok


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="q"):
        forward_kinematics([0.0, 0.0, np.nan, 0.0], KinematicParams.nominal())
    with pytest.raises(ValueError, match="dh_m_rad"):
        KinematicParams(dh_m_rad=np.zeros((2, 4)), link4=np.zeros(6))
