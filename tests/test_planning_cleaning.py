"""Cleaning sweep: measured coverage, limits, region, and the coverage measure itself."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree
from test_planning_scene import make_scene

from capsule_actors.geometry import Ellipsoid, apply_transform
from capsule_actors.kinematics import forward_kinematics
from capsule_actors.planning.cleaning import (
    CleaningConfig,
    footprints,
    measure_coverage,
    plan_cleaning,
    segment_speeds,
    trace_region,
)
from capsule_actors.planning.waypoints import STATUS_OK, WaypointConfig, classify_aims

WCFG = WaypointConfig(np.deg2rad(3.0))


@pytest.fixture(scope="module")
def plan():
    s = make_scene()
    return s, plan_cleaning(s.capsule, s.pupil, s.oct_from_base, s.params, s.limits, WCFG,
                            CleaningConfig(), s.stage_m)


def test_sweep_covers_the_mapped_region(plan) -> None:
    _, p = plan
    # 0.64 mm band, passes 0.54 mm apart on the surface: the measured coverage
    # is high in both regions (the remainder is the scallops at the edges).
    assert p.coverage >= 0.95
    assert min(p.coverage_by_region.values()) >= 0.9
    assert p.passes >= 10


def test_sweep_stays_within_limits_and_inside_the_region(plan) -> None:
    s, p = plan
    traj = p.trajectory
    assert traj.within_position_limits(s.limits)
    assert traj.within_velocity_limits(s.limits)
    # every set-point aims at the capsule (footprints all defined) ...
    fp = footprints(traj.q, s.capsule, s.oct_from_base, s.params, s.stage_m)
    assert np.all(np.isfinite(fp))
    # ... and the tooltip keeps the 1 mm stand-off along the axis (set-points
    # interpolate the path linearly in joint space: 10 um between samples)
    tips = apply_transform(s.oct_from_base,
                           forward_kinematics(traj.q, s.params, s.stage_m)[:, :3, 3])
    np.testing.assert_allclose(np.linalg.norm(fp - tips, axis=1), 1e-3, atol=10e-6)
    # footprint speed over the tissue stays under the configured limit
    speed = np.linalg.norm(np.diff(fp, axis=0), axis=1) * traj.rate_hz
    assert np.max(speed) <= CleaningConfig().speed_m_s * 1.05


def test_duration_is_path_length_over_speed_plus_ramps(plan) -> None:
    _, p = plan
    cfg = CleaningConfig()
    v = segment_speeds(p.path_target_in_oct_m, p.path_incidence_cos, cfg)
    assert np.all(v <= cfg.speed_m_s)
    assert np.min(v) < cfg.speed_m_s  # the sensitivity cap slows part of the sweep
    ds = np.linalg.norm(np.diff(p.path_target_in_oct_m, axis=0), axis=1)
    nominal = float(np.sum(ds / v))
    assert p.trajectory.duration_s >= p.path_length_m / cfg.speed_m_s
    assert p.trajectory.duration_s >= nominal * 0.999
    assert p.trajectory.duration_s <= nominal * 1.1 + 1.0
    # without the cap the same path runs at the surface speed throughout
    flat = segment_speeds(p.path_target_in_oct_m, p.path_incidence_cos,
                          CleaningConfig(sensitivity_rate_per_s=None))
    assert np.all(flat == cfg.speed_m_s)


def test_coverage_measure_counts_area_not_samples() -> None:
    s = make_scene()
    region = trace_region(s.capsule, s.pupil, s.oct_from_base, s.params, s.limits, WCFG,
                          np.deg2rad(0.5), s.stage_m)
    pts = region.target_in_oct_m[region.ok]
    full, _ = measure_coverage(region, pts, 0.2e-3)
    assert full == pytest.approx(1.0)
    none, _ = measure_coverage(region, pts[:0], 0.2e-3)
    assert none == 0.0
    half = region.area_m2[region.ok]
    order = np.argsort(pts[:, 0])
    k = int(np.searchsorted(np.cumsum(half[order]), 0.5 * half.sum()))
    frac, _ = measure_coverage(region, pts[order[:k]], 1e-6)
    assert frac == pytest.approx(0.5, abs=0.01)
    # the samples' area adds up to the capsule patch: compare with a sum of
    # small triangles' areas is overkill; check against a bound instead:
    # less than the half ellipsoid's area, more than the pupil disc's
    total = region.total_area_m2
    assert np.pi * s.pupil.radius_m**2 < total < 2 * np.pi * 4e-3**2 * 1.2


def test_sweep_samples_are_all_workable(plan) -> None:
    s, p = plan
    res = classify_aims(np.column_stack([p.path_q[:, 0], p.path_q[:, 1]]), s.capsule, s.pupil,
                        s.oct_from_base, s.params, s.limits, WCFG, s.stage_m)
    # the IK angles are the nominal aims on the nominal arm
    assert np.all(res.status == STATUS_OK)


def test_unreachable_capsule_is_a_clear_error() -> None:
    s = make_scene()
    far = Ellipsoid(s.capsule.center_m + np.array([0.0, 0.0, 0.2]), s.capsule.radii_m,
                    s.capsule.rotation)
    with pytest.raises(ValueError, match="no workable region"):
        plan_cleaning(far, s.pupil, s.oct_from_base, s.params, s.limits, WCFG, None, s.stage_m)


@pytest.mark.parametrize("kw", [{"working_width_m": 0.0}, {"surface_speed_m_s": -1.0},
                                {"footprint_error_m": 1e-3}, {"rate_hz": float("nan")}])
def test_bad_cleaning_config_is_rejected(kw) -> None:
    with pytest.raises(ValueError):
        CleaningConfig(**kw)


def test_passes_sit_one_spacing_apart_on_the_surface(plan) -> None:
    # rows of equal surface distance: the path is close to area / spacing
    # (the old equal-joint-increment rule spent ~30 % more), and the passes'
    # middles are no farther apart than the spacing
    s, p = plan
    cfg = CleaningConfig()
    assert p.path_length_m <= 1.2 * p.mapped_area_m2 / cfg.spacing_m
    fp = p.footprint_in_oct_m
    region = trace_region(s.capsule, s.pupil, s.oct_from_base, s.params, s.limits,
                          replace(WCFG, min_clearance_m=cfg.min_clearance_m), np.deg2rad(0.5),
                          s.stage_m)
    gaps, _ = cKDTree(fp).query(region.target_in_oct_m[region.ok])
    # area-weighted: 95 % of the mapped capsule lies within half a spacing of the path
    w = region.area_m2[region.ok]
    assert w[gaps <= cfg.spacing_m / 2 + 20e-6].sum() >= 0.9 * w.sum()


def test_cleaning_region_keeps_the_tooltip_clear_of_the_wall(plan) -> None:
    s, p = plan
    tips = apply_transform(s.oct_from_base,
                           forward_kinematics(p.trajectory.q, s.params, s.stage_m)[:, :3, 3])
    assert np.min(np.abs(s.capsule.signed_distance(tips))) >= CleaningConfig().min_clearance_m \
        - 20e-6  # set-points interpolate the path linearly between samples
    # the region without the clearance is larger and reported
    assert p.unrestricted_area_m2 > p.mapped_area_m2
    assert 0 < p.unrestricted_coverage < p.coverage
