"""Scanning waypoints: stand-off, IK, iris clearance, status accounting, bad input."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_planning_scene import make_scene

from capsule_actors.geometry import Ellipsoid, apply_rotation, apply_transform
from capsule_actors.kinematics import (
    JointLimits,
    KinematicParams,
    forward_kinematics,
    inverse_kinematics,
)
from capsule_actors.planning.waypoints import (
    REGION_EQUATORIAL,
    REGION_PUPILLARY,
    STATUS_LIMITS,
    STATUS_NAMES,
    STATUS_OK,
    UNREACHABLE_STATUSES,
    WaypointConfig,
    aim_grid,
    batch_inverse_kinematics,
    generate_waypoints,
)


def _wp(alpha_deg: float = 3.0, **kw):
    s = make_scene(kw.pop("params", None))
    limits = kw.pop("limits", s.limits)
    cfg = WaypointConfig(np.deg2rad(alpha_deg), **kw)
    return s, generate_waypoints(s.capsule, s.pupil, s.oct_from_base, s.params, limits, cfg,
                                 s.stage_m)


def test_waypoints_sit_standoff_from_the_capsule_along_the_tool_axis() -> None:
    s, wp = _wp(3.0)
    assert wp.count > 50
    # the capsule target is on the model surface (|implicit| ~ 0) and below the iris
    np.testing.assert_allclose(s.capsule.implicit(wp.target_in_oct_m), 0.0, atol=1e-9)
    assert np.all((wp.target_in_oct_m - s.pupil.center_m) @ s.pupil.axis > 0)
    # the tooltip from forward kinematics is the planned tooltip (1 nm)
    poses = forward_kinematics(wp.q, s.params, s.stage_m)
    tips = apply_transform(s.oct_from_base, poses[:, :3, 3])
    np.testing.assert_allclose(tips, wp.tip_in_oct_m, atol=1e-9)
    # and the tool axis reaches the capsule exactly 1 mm further on
    axes = apply_rotation(s.oct_from_base, poses[:, :3, 2])
    _, t_far = s.capsule.ray_intersect(tips, axes)
    np.testing.assert_allclose(t_far, 1e-3, atol=1e-9)
    assert np.all(s.limits.contains(wp.q))


def test_shaft_passes_the_pupil_with_clearance() -> None:
    s, wp = _wp(2.0)
    rcm = apply_transform(s.oct_from_base, s.stage_m)
    for face in (0.0, s.pupil.iris_thickness_m):
        c = s.pupil.center_m + face * s.pupil.axis
        d = wp.target_in_oct_m - rcm
        t = ((c - rcm) @ s.pupil.axis) / (d @ s.pupil.axis)
        cross = rcm + d * t[:, None]
        rel = cross - s.pupil.center_m
        radial = np.linalg.norm(rel - np.outer(rel @ s.pupil.axis, s.pupil.axis), axis=1)
        assert np.all(radial <= s.pupil.radius_m - 0.32e-3 + 1e-12)


def test_both_regions_are_scanned() -> None:
    _, wp = _wp(3.0)
    assert np.sum(wp.region == REGION_PUPILLARY) > 10
    assert np.sum(wp.region == REGION_EQUATORIAL) > 10


def test_every_grid_point_is_accounted_for() -> None:
    _, wp = _wp(3.0)
    counts = wp.status_counts()
    assert sum(counts.values()) == len(wp.grid_rad)
    assert counts[STATUS_NAMES[STATUS_OK]] == wp.count
    assert len(wp.unreachable()) == int(np.isin(wp.status, UNREACHABLE_STATUSES).sum())


def test_points_beyond_the_insertion_limit_are_reported_not_dropped() -> None:
    _, full = _wp(3.0)
    d3 = np.sort(full.q[:, 2])
    cap = float(d3[len(d3) // 2])  # half the waypoints need more insertion than this
    lim = JointLimits()
    tight = replace(lim, upper=np.array([lim.upper[0], lim.upper[1], cap, lim.upper[3]]))
    _, wp = _wp(3.0, limits=tight)
    n_limit = int(np.sum(wp.status == STATUS_LIMITS))
    assert n_limit == int(np.sum(full.q[:, 2] > cap))
    assert wp.count + n_limit == full.count
    assert sum(1 for *_, why in wp.unreachable() if why == STATUS_NAMES[STATUS_LIMITS]) == n_limit


def test_perturbed_arm_reaches_its_waypoints() -> None:
    params = KinematicParams.nominal().perturbed(np.random.default_rng(4), 50e-6, np.deg2rad(0.2))
    s, wp = _wp(4.0, params=params)
    poses = forward_kinematics(wp.q, params, s.stage_m)
    np.testing.assert_allclose(apply_transform(s.oct_from_base, poses[:, :3, 3]),
                               wp.tip_in_oct_m, atol=1e-8)


def test_batch_ik_matches_the_scalar_ik() -> None:
    params = KinematicParams.nominal().perturbed(np.random.default_rng(7), 50e-6, np.deg2rad(0.3))
    rng = np.random.default_rng(8)
    stage = np.array([0.001, 0.0, -0.002])
    tips = stage + rng.uniform([0.002, -0.004, -0.012], [0.008, 0.004, -0.004], (20, 3))
    q, err = batch_inverse_kinematics(tips, params, 0.3, stage)
    assert np.all(err < 1e-9)
    for i in range(0, 20, 5):
        ref = inverse_kinematics(tips[i], params, 0.3, stage)
        np.testing.assert_allclose(q[i], ref.q, atol=1e-9)


def test_grid_passes_through_the_aim_at_the_capsule_centre() -> None:
    lim = JointLimits()
    centre = np.array([0.004, 0.001, -0.006])
    g = aim_grid(centre, np.zeros(3), lim, np.deg2rad(2.0))
    aim = (np.arctan2(centre[2], centre[0]), np.arcsin(centre[1] / np.linalg.norm(centre)))
    assert np.min(np.linalg.norm(g - aim, axis=1)) < 1e-12
    assert np.all(g[:, 0] >= lim.lower[0] - 1e-12)
    assert np.all(g[:, 1] <= lim.upper[1] + 1e-12)


@pytest.mark.parametrize("alpha_deg", [0.0, -2.0, 0.1, 45.0, float("nan"), float("inf")])
def test_bad_alpha_is_rejected(alpha_deg: float) -> None:
    with pytest.raises(ValueError, match="alpha_rad"):
        WaypointConfig(np.deg2rad(alpha_deg))


def test_capsule_out_of_reach_gives_an_empty_plan() -> None:
    s = make_scene()
    far = Ellipsoid(s.capsule.center_m + np.array([0.0, 0.0, 0.2]), s.capsule.radii_m,
                    s.capsule.rotation)
    wp = generate_waypoints(far, s.pupil, s.oct_from_base, s.params, s.limits,
                            WaypointConfig(np.deg2rad(3.0)), s.stage_m)
    assert wp.count == 0
    assert wp.q.shape == (0, 4)


def test_clearance_excludes_tips_close_to_the_wall_and_reports_them() -> None:
    from capsule_actors.planning.waypoints import STATUS_CLEARANCE

    _, loose = _wp(2.0)
    s, tight = _wp(2.0, min_clearance_m=0.3e-3)
    # at the oblique equatorial aims a 1 mm axial stand-off leaves the tip
    # much closer to the wall than 1 mm
    assert np.min(np.abs(s.capsule.signed_distance(loose.tip_in_oct_m))) < 0.3e-3
    assert np.min(np.abs(s.capsule.signed_distance(tight.tip_in_oct_m))) >= 0.3e-3
    n_close = int(np.sum(tight.status == STATUS_CLEARANCE))
    assert n_close > 0
    assert tight.count + n_close == loose.count
    assert STATUS_CLEARANCE in UNREACHABLE_STATUSES
    with pytest.raises(ValueError, match="min_clearance_m"):
        WaypointConfig(np.deg2rad(3.0), min_clearance_m=2e-3)
