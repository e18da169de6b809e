"""Fibre-offset (d_tip) fit against a point cloud (paper Sec. IV-C, Eq. 8)."""

from __future__ import annotations

import numpy as np
import pytest

from capsule_actors.calibration.fiber_offset import fit_fiber_offset, tissue_points
from capsule_actors.geometry import Ellipsoid


def _bowl_cloud(rng: np.random.Generator, spacing_m: float = 25e-6, noise_m: float = 5e-6):
    """Posterior-capsule-like cap of an ellipsoid sampled on a lateral grid."""
    e = Ellipsoid(np.array([0.0, 0.0, 0.0]), np.array([4e-3, 4.2e-3, 2.75e-3]))
    g = np.arange(-2.5e-3, 2.5e-3, spacing_m)
    x, y = np.meshgrid(g, g)
    inside = (x / 4e-3) ** 2 + (y / 4.2e-3) ** 2 < 1
    z = -2.75e-3 * np.sqrt(1 - (x / 4e-3) ** 2 - (y / 4.2e-3) ** 2)
    cloud = np.stack([x[inside], y[inside], z[inside]], axis=1)
    return e, cloud + rng.normal(0, noise_m, cloud.shape)


def _poses(e: Ellipsoid, rng: np.random.Generator, n: int = 20):
    polar = np.deg2rad(180 - rng.uniform(0, 25, n))
    az = rng.uniform(0, 2 * np.pi, n)
    surf = e.surface_point(polar, az)
    axis = rng.normal(0, 0.15, (n, 3)) + np.array([0.0, 0.0, -1.0])
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    standoff = rng.uniform(0.8e-3, 1.5e-3, n)
    tip = surf - axis * standoff[:, None]
    # Distance along the (tilted) axis to the true surface from the tip.
    _t_near, t_far = e.ray_intersect(tip, axis)
    return tip, axis, t_far


@pytest.mark.parametrize("d_tip", [-0.35e-3, 0.0, 0.6e-3])
def test_recovers_the_offset(d_tip: float) -> None:
    rng = np.random.default_rng(20)
    e, cloud = _bowl_cloud(rng)
    tip, axis, dist_from_tip = _poses(e, rng)
    # The fibre end sits d_tip ahead of the tooltip: it measures d - d_tip.
    measured = dist_from_tip - d_tip + rng.normal(0, 5e-6, dist_from_tip.size)
    fit = fit_fiber_offset(tip, axis, measured, cloud)
    assert fit.ok, fit.reason
    assert fit.fiber_offset_m == pytest.approx(d_tip, abs=10e-6)
    assert fit.mean_distance_m < 15e-6
    if d_tip != 0.0:
        assert fit.mean_distance_before_m > 0.5 * abs(d_tip)
    p = tissue_points(tip, axis, measured, fit.fiber_offset_m)
    assert np.sqrt(np.mean(e.signed_distance(p) ** 2)) < 15e-6


def test_offset_beyond_the_bound_is_reported() -> None:
    rng = np.random.default_rng(21)
    e, cloud = _bowl_cloud(rng, spacing_m=50e-6)
    tip, axis, d = _poses(e, rng)
    fit = fit_fiber_offset(tip, axis, d - 1.0e-3, cloud, bound_m=0.5e-3)
    assert not fit.ok
    assert "border" in fit.reason


def test_bad_inputs_are_rejected() -> None:
    tip = np.zeros((5, 3))
    axis = np.tile([0.0, 0.0, 1.0], (5, 1))
    cloud = np.zeros((10, 3))
    with pytest.raises(ValueError, match="axis"):
        fit_fiber_offset(tip, axis * 2, np.ones(5), cloud)
    with pytest.raises(ValueError, match="distance_m"):
        fit_fiber_offset(tip, axis, np.ones(4), cloud)
    with pytest.raises(ValueError, match="tip_m"):
        fit_fiber_offset(tip[:2], axis[:2], np.ones(2), cloud)
    with pytest.raises(ValueError, match="reference_points_m"):
        fit_fiber_offset(tip, axis, np.ones(5), np.zeros((10, 2)))


def test_standard_error_follows_the_poses_scatter() -> None:
    """Per-pose distance errors of 40 um (the pig's pulsation at random phases)
    over 20 poses: the stated std is ~40 / sqrt(20) = 9 um and the error of
    the estimate is of that size (8 seeds: error / std within 3)."""
    errs, stds = [], []
    for seed in range(8):
        rng = np.random.default_rng(40 + seed)
        e, cloud = _bowl_cloud(rng)
        tip, axis, d = _poses(e, rng)
        fit = fit_fiber_offset(tip, axis, d + 0.3e-3 + rng.normal(0, 40e-6, d.size), cloud)
        assert fit.ok, fit.reason
        assert 20e-6 < fit.pose_spread_m < 70e-6, seed
        errs.append(fit.fiber_offset_m + 0.3e-3)
        stds.append(fit.fiber_offset_std_m)
    assert np.mean(stds) == pytest.approx(40e-6 / np.sqrt(20), rel=0.35)
    assert np.all(np.abs(errs) < 3 * np.array(stds))


def test_uncertainty_adds_what_is_common_to_every_pose() -> None:
    from capsule_actors.actors.steps.fiber_offset import uncertainty

    fit = {"fiber_offset_std_m": 5e-6}
    # Pig-like: index 1.384 +- 0.85 %, 8 mm of gel, 41.5 um optical pulsation,
    # 27.7 um optical OU drift (10 s), A-scans 30 s after the V-scan.
    results = {"refractive_index": 1.384, "vscan_s": 10.0,
               "capsule": {"medium_depth_m": 8.0e-3},
               "refractive_fit": {"refractive_index_std": 0.0085 * 1.384,
                                  "motion_amplitude_m": 41.5e-6, "drift_std_m": 27.7e-6,
                                  "drift_time_constant_s": 10.0}}
    u = uncertainty(fit, results, 1.0e-3, 40.0)
    assert u["fiber_offset_std_index_m"] == pytest.approx(7e-3 * 0.0085)
    amp, drift = 41.5e-6 / 1.384, 27.7e-6 / 1.384
    assert u["fiber_offset_std_motion_m"] == pytest.approx(
        np.hypot(amp / np.sqrt(2), drift * np.sqrt(2 * (1 - np.exp(-3.0)))))
    assert u["fiber_offset_std_m"] > 60e-6  # > twice the 30 um target: the pig's budget
    still = uncertainty(fit, {"refractive_index": 1.0}, 1.0e-3, 40.0)
    assert still["fiber_offset_std_m"] == pytest.approx(5e-6)


def test_standard_error_leaves_out_poses_aimed_past_the_cloud() -> None:
    """As on the phantom --quick run (seed 3): 4 of 8 poses aimed past the
    cloud's edge; their rays only come nearest to it, at offsets that say
    nothing about d_tip. Measured there: spread 43 um with them, 9.6 without."""
    rng = np.random.default_rng(50)
    e, cloud = _bowl_cloud(rng)
    tip, axis, d = _poses(e, rng, n=4)
    measured = d + 0.3e-3 + rng.normal(0, 5e-6, d.size)
    # Straight down 0.6 mm beyond the cloud's edge (it ends at 2.5 mm): the
    # nearest approach is level with the edge; place it at -0.3 mm +- 0.2 mm.
    far = np.array([[3.1e-3, 0.0, -3e-3], [-3.1e-3, 0.3e-3, -3e-3],
                    [0.2e-3, 3.1e-3, -3e-3], [-0.3e-3, -3.1e-3, -3e-3]])
    edge_z = np.array([cloud[np.argmin(np.linalg.norm(cloud[:, :2] - f[:2], axis=1)), 2]
                       for f in far])
    d_far = edge_z - far[:, 2] + 0.3e-3 + np.array([-0.2e-3, 0.2e-3, -0.1e-3, 0.1e-3])
    fit = fit_fiber_offset(np.vstack([tip, far]), np.vstack([axis, np.tile([0, 0, 1.0], (4, 1))]),
                           np.concatenate([measured, d_far]), cloud)
    assert fit.ok, fit.reason
    assert fit.pose_spread_m < 12e-6, fit.pose_spread_m
