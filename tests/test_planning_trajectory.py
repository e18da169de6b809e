"""Timed set-points: velocity limits, rest-to-rest, arrivals, byte round trip."""

from __future__ import annotations

import numpy as np
import pytest

from capsule_actors.kinematics import JointLimits
from capsule_actors.planning.trajectory import JointTrajectory, point_to_point, time_path


def _arc(n: int = 400) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)
    return np.column_stack([-0.9 + 0.3 * s, 0.2 * np.sin(6 * s), 0.008 + 0.002 * s, 0 * s])


def test_time_path_respects_velocity_limits_and_starts_and_ends_at_rest() -> None:
    lim = JointLimits()
    traj = time_path(_arc(), lim, 100.0)
    assert traj.within_velocity_limits(lim)
    np.testing.assert_allclose(traj.q[0], _arc()[0])
    np.testing.assert_allclose(traj.q[-1], _arc()[-1])
    assert np.all(traj.qdot[-1] == 0.0)
    # the set-points change smoothly: the first step is tiny (accelerating from rest)
    assert np.max(np.abs(traj.q[1] - traj.q[0])) < 1e-3
    # feed-forward velocity matches the set-points' finite differences
    fd = np.diff(traj.q, axis=0) * traj.rate_hz
    assert np.median(np.abs(fd - traj.qdot[:-1])) < 1e-3 * np.max(np.abs(traj.qdot))


def test_surface_speed_limit_is_obeyed() -> None:
    q = _arc()
    surface = np.column_stack([np.linspace(0, 0.01, len(q)), np.zeros(len(q)),
                               np.zeros(len(q))])  # 10 mm of tissue
    traj = time_path(q, JointLimits(), 100.0, surface, 2e-3)
    assert traj.duration_s >= 10e-3 / 2e-3
    assert traj.duration_s < 10e-3 / 2e-3 + 1.0  # plus the ramps at 0.02 m/s^2


def test_point_to_point_arrives_dwells_and_stays_within_limits() -> None:
    lim = JointLimits()
    targets = np.array([[-0.8, 0.1, 0.009, 0.0], [-0.85, 0.15, 0.010, 0.0],
                        [-0.80, 0.05, 0.0095, 0.0]])
    traj, arrival = point_to_point(np.array([-0.87, 0.17, 0.002, 0.0]), targets, lim, 100.0, 0.2)
    assert traj.within_velocity_limits(lim)
    for k, t in enumerate(arrival):
        i = round(t * traj.rate_hz)
        np.testing.assert_allclose(traj.q[i], targets[k], atol=1e-12)
        np.testing.assert_allclose(traj.q[i + 19], targets[k], atol=1e-12)  # dwell
        np.testing.assert_allclose(traj.qdot[i], 0.0, atol=1e-12)
    assert traj.duration_s == pytest.approx(arrival[-1] + 0.2)


def test_bytes_round_trip_is_exact() -> None:
    traj = time_path(_arc(50), JointLimits(), 100.0)
    q, qd = traj.to_bytes()
    back = JointTrajectory.from_bytes(traj.rate_hz, q, qd)
    assert np.array_equal(back.q, traj.q)
    assert np.array_equal(back.qdot, traj.qdot)
    with pytest.raises(ValueError):
        JointTrajectory.from_bytes(100.0, q[:-8], qd)


def test_bad_paths_are_rejected() -> None:
    with pytest.raises(ValueError, match="q_path"):
        time_path(np.zeros((1, 4)), JointLimits())
    bad = _arc()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        time_path(bad, JointLimits())
    with pytest.raises(ValueError, match="rate_hz"):
        time_path(_arc(), JointLimits(), 0.0)


def test_joint_accelerations_bound_the_speed_at_a_corner() -> None:
    # theta2 reverses at a corner: without joint accelerations it flips its
    # velocity in one sample; with them the path slows down to turn.
    n = 200
    s = np.linspace(0.0, 1.0, n)
    tri = np.where(s < 0.5, s, 1.0 - s) * 0.2
    q = np.column_stack([-0.8 + 0.05 * s, tri, 0.008 + 0 * s, 0 * s])
    surface = np.column_stack([np.cumsum(np.r_[0, np.linalg.norm(np.diff(q[:, :2], axis=0),
                                                                 axis=1)]) * 8e-3,
                               np.zeros(n), np.zeros(n)])
    lim = JointLimits()
    a = np.array([np.deg2rad(120.0), np.deg2rad(120.0), 0.02, np.deg2rad(360.0)])
    fast = time_path(q, lim, 100.0, surface, 4e-3)
    slow = time_path(q, lim, 100.0, surface, 4e-3, accel=a)
    assert slow.duration_s > fast.duration_s
    acc = np.abs(np.diff(slow.qdot[:-1], axis=0)) * slow.rate_hz
    # the polyline is timed within the limit; its segment velocities sampled
    # at 100 Hz differ by up to a few samples' worth at the corner (3x margin)
    # -- against ~50x without the joint limits
    assert np.all(acc[:, 1] <= 3.0 * a[1])
    assert np.max(np.abs(np.diff(fast.qdot[:-1, 1]))) * fast.rate_hz > 20.0 * a[1]
    with pytest.raises(ValueError, match="accel"):
        time_path(q, lim, 100.0, surface, 4e-3, accel=[1.0, 1.0, 0.0, 1.0])
