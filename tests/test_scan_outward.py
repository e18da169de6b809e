"""The outward equatorial scan (capsule_actors.planning.scan_outward): the order goes
outward band by band, and the per-waypoint stand-off correction predicts a
known model error (an ellipsoid scaled about the posterior pole, so the model
is right where the V-scan saw and too large outward, as on the pig) and keeps
the stand-off where the plain plan does not."""

from __future__ import annotations

import numpy as np
import pytest

from capsule_actors.geometry import Ellipsoid
from capsule_actors.kinematics import JointLimits
from capsule_actors.planning.scan_outward import (
    OutwardScan,
    corrected_pose,
    default_band_width_m,
    model_offsets_m,
    outward_bands,
    outward_keys,
    outward_order,
    predict_offset,
    transit_poses,
)
from capsule_actors.planning.tour import joint_costs, solve_local

ALPHA_RAD = np.deg2rad(3.0)
RCM_M = np.array([0.0, 0.0, -8e-3])  # the shaft pivots 8 mm in front of the bag's centre
AXIS = np.array([0.0, 0.0, 1.0])  # pupil axis, posterior
STANDOFF_M = 1e-3
WIDE_LIMITS = JointLimits(lower=np.array([-1.5, -1.5, 0.0, -3.1]),
                          upper=np.array([1.5, 1.5, 0.025, 3.1]))


def _scene(scale: float) -> dict[str, np.ndarray]:
    """Waypoints planned 1 mm from a model that is the true bag scaled by
    ``scale`` about its posterior pole; simple arm: aim angles, d3 = distance
    from the RCM along the beam."""
    r = 4.5e-3
    truth = Ellipsoid(np.zeros(3), np.array([r, r, 0.8 * r]), np.eye(3))
    pole = np.array([0.0, 0.0, 0.8 * r])
    model = Ellipsoid(pole + scale * (truth.center_m - pole), scale * truth.radii_m, np.eye(3))
    g = np.arange(-8, 9) * ALPHA_RAD
    t1, t2 = np.meshgrid(g, g, indexing="ij")
    aims = np.column_stack([t1.ravel(), t2.ravel()])
    dirs = np.column_stack([np.tan(aims[:, 0]), np.tan(aims[:, 1]), np.ones(len(aims))])
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    keep = np.degrees(np.arccos(dirs[:, 2])) <= 24.0
    aims, dirs = aims[keep], dirs[keep]
    origins = np.repeat(RCM_M[None], len(aims), 0)
    _, t_model = model.ray_intersect(origins, dirs)
    _, t_true = truth.ray_intersect(origins, dirs)
    q = np.column_stack([aims, t_model - STANDOFF_M, np.zeros(len(aims))])
    targets = RCM_M + t_model[:, None] * dirs
    true_targets = RCM_M + t_true[:, None] * dirs
    cloud = true_targets[np.linalg.norm(true_targets[:, :2], axis=1) < 1.5e-3]  # the V-scan cap
    return {"q": q, "dirs": dirs, "t_model": t_model, "t_true": t_true, "targets": targets,
            "cloud": cloud, "model": model}


def _scan(s: dict[str, np.ndarray], correct: bool, noise_m: float = 20e-6
          ) -> tuple[np.ndarray, OutwardScan]:
    """True stand-off at every pose taken (probes included), the scan."""
    keys = outward_keys(s["targets"], s["cloud"], RCM_M, AXIS)
    width = default_band_width_m(s["targets"])
    order = outward_order(np.zeros(4), s["q"], outward_bands(keys, width)).order
    noise = np.random.default_rng(0).normal(0.0, noise_m, len(order))
    scan = OutwardScan(s["q"][order], keys[order], radius_rad=2 * ALPHA_RAD, band_width_m=width,
                       limits=WIDE_LIMITS)
    standoff = []
    offset = s["t_true"] - s["t_model"]  # measured minus modelled along the beam (d3 cancels)
    for i, j in enumerate(order):
        q = scan.pose(i) if correct else s["q"][j]
        if q is None:
            continue
        if correct and scan.probing(i):  # approached further back first, then placed
            standoff.append(s["t_true"][j] - q[2])
            q = scan.refine(i, offset[j] + noise[i])
            if q is None:
                continue
        standoff.append(s["t_true"][j] - q[2])  # true tip-to-tissue distance along the beam
        scan.record(i, offset[j] + noise[i])
    return np.array(standoff), scan


def test_order_goes_outward_band_by_band_and_is_reproducible() -> None:
    s = _scene(1.05)
    keys = outward_keys(s["targets"], s["cloud"], RCM_M, AXIS)
    bands = outward_bands(keys, default_band_width_m(s["targets"]))
    assert bands.max() >= 4  # several rings, so the test means something
    assert np.all(bands[keys == 0.0] == 0)  # where the V-scan saw: the first band
    tour = outward_order(np.zeros(4), s["q"], bands)
    assert sorted(tour.order.tolist()) == list(range(len(s["q"])))
    assert np.all(np.diff(bands[tour.order]) >= 0)
    assert tour.method.startswith("outward:")
    again = outward_order(np.zeros(4), s["q"], bands)
    assert np.array_equal(again.order, tour.order) and again.cost == tour.cost
    # One tour over all of them does not go outward (the property is the order's).
    plain = solve_local(joint_costs(np.zeros(4), s["q"]), s["q"]).order
    assert np.any(np.diff(bands[plain]) < 0)
    # Each band's tour starts near where the previous one ended: the whole
    # path costs at most 1.5x the single tour (measured 1.2x here).
    assert tour.cost <= 1.5 * solve_local(joint_costs(np.zeros(4), s["q"]), s["q"]).cost


def test_keys_without_a_cloud_are_the_distance_from_the_pupil_axis() -> None:
    pts = np.array([[0.0, 0.0, 1e-3], [3e-3, 4e-3, 2e-3]])
    assert np.allclose(outward_keys(pts, None, RCM_M, AXIS), [0.0, 5e-3])


def test_correction_keeps_the_standoff_where_the_plain_plan_does_not() -> None:
    """Model 5 % too large about the pole: the plain plan comes to 0.84 mm;
    corrected every pose stays >= 0.95 mm (it withdraws the prediction's
    uncertainty, never inserts on a guess) and the placed ones within
    ~50 um RMS of 1 mm."""
    s = _scene(1.05)
    plain, _ = _scan(s, correct=False)
    fixed, scan = _scan(s, correct=True)
    assert plain.min() < 0.87e-3
    assert fixed.min() >= 0.95e-3, fixed.min()
    assert fixed.max() <= 1.6e-3, fixed.max()  # a probe: 0.5 mm further back
    f = scan.figures()
    assert f["predicted"] == len(s["q"]) - 1  # all but the first have a measured neighbour
    assert f["skipped_model_error"] == 0  # 5 %: the model is never 0.6 mm off here
    # The prediction tracks the known error to ~ the noise (20 um) + one band's trend.
    assert f["prediction_residual_rms_m"] < 40e-6
    assert f["offset_rms_m"] > 2 * f["prediction_residual_rms_m"]
    assert f["error_rms_m"] < f["offset_rms_m"]
    assert f["max_deeper_m"] <= 0.2e-3 and f["skipped_limits"] == 0


def test_correction_on_a_large_model_error() -> None:
    """20 % (0.5 mm too large at the periphery): plain 0.50 mm; corrected every
    pose, probes included, >= 0.9 mm, and the waypoints placed after a probe
    within 0.1 mm of 1 mm."""
    s = _scene(1.20)
    plain, _ = _scan(s, correct=False)
    fixed, scan = _scan(s, correct=True)
    assert plain.min() < 0.55e-3
    assert fixed.min() >= 0.9e-3, fixed.min()
    assert scan.figures()["probed"] > 10
    assert scan.figures()["error_rms_m"] < 0.1e-3


def test_the_scan_stops_where_the_model_is_too_far_off() -> None:
    """50 % (1.4 mm too large at the periphery): waypoints predicted (or probed)
    more than 0.6 mm off are not visited; every pose taken keeps >= 0.9 mm."""
    s = _scene(1.50)
    plain, _ = _scan(s, correct=False)
    fixed, scan = _scan(s, correct=True)
    assert plain.min() < 0.2e-3
    f = scan.figures()
    assert f["skipped_model_error"] > 10
    assert fixed.min() >= 0.9e-3, fixed.min()
    assert f["offset_min_m"] >= -0.6e-3


def test_long_hops_go_withdrawn() -> None:
    lim = JointLimits()
    a = np.array([-0.5, 0.0, 8e-3, 0.0])
    b = np.array([-0.5 + ALPHA_RAD, 0.0, 7e-3, 0.0])
    assert transit_poses(a, b, ALPHA_RAD, lim) == []
    c = np.array([-0.5 + 3 * ALPHA_RAD, 0.0, 7.5e-3, 0.0])
    back, across = transit_poses(a, c, ALPHA_RAD, lim)
    assert back[2] == pytest.approx(6.5e-3) and np.allclose(back[:2], a[:2])
    assert across[2] == pytest.approx(6.5e-3) and np.allclose(across[:2], c[:2])


def test_prediction_rules() -> None:
    aims = np.array([[0.0, 0.0], [ALPHA_RAD, 0.0], [0.0, ALPHA_RAD], [ALPHA_RAD, ALPHA_RAD]])
    keys = np.array([0.0, 0.5e-3, 0.5e-3, 1.0e-3])
    # Nothing measured: no correction (the model, where the V-scan saw).
    p = predict_offset(aims[:0], keys[:0], keys[:0], [0.0, 0.0], 0.0, 2 * ALPHA_RAD)
    assert p.correction_m == 0.0 and np.isnan(p.offset_m)
    # Tissue further than the model everywhere: deeper, but never more than the cap.
    far = np.full(4, 0.6e-3)
    p = predict_offset(aims, keys, far, [ALPHA_RAD, 0.5 * ALPHA_RAD], 0.7e-3, 2 * ALPHA_RAD)
    assert p.offset_m == pytest.approx(0.6e-3) and p.correction_m == pytest.approx(0.2e-3)
    # Nearer and getting nearer outward: the trend one band out, withdraw more.
    near = np.array([0.0, -0.1e-3, -0.1e-3, -0.2e-3])
    p = predict_offset(aims, keys, near, [2 * ALPHA_RAD, ALPHA_RAD], 1.5e-3, 2 * ALPHA_RAD,
                       band_width_m=0.5e-3)
    assert p.extrapolated and p.offset_m == pytest.approx(-0.3e-3)
    assert p.correction_m <= -0.3e-3
    # ... but a trend saying "further" is not followed (median, not deeper).
    p = predict_offset(aims, keys, -near, [2 * ALPHA_RAD, ALPHA_RAD], 1.5e-3, 2 * ALPHA_RAD,
                       band_width_m=0.5e-3)
    assert not p.extrapolated and p.offset_m == pytest.approx(0.1e-3)
    # No neighbour within the radius: a withdrawal only.
    p = predict_offset(aims, keys, far, [20 * ALPHA_RAD, 0.0], 5e-3, 2 * ALPHA_RAD)
    assert not p.near and p.correction_m == 0.0
    p = predict_offset(aims, keys, -far, [20 * ALPHA_RAD, 0.0], 5e-3, 2 * ALPHA_RAD)
    assert not p.near and p.correction_m == pytest.approx(-0.6e-3)
    # A single misread (1.3 mm long) among its neighbours does not pull the pose in.
    misread = np.array([0.0, 0.0, 0.0, 1.3e-3])
    p = predict_offset(aims, keys, misread, [0.5 * ALPHA_RAD, 0.5 * ALPHA_RAD], 0.5e-3,
                       2 * ALPHA_RAD)
    assert p.correction_m <= 1e-9


def test_corrected_pose_respects_the_joint_limits() -> None:
    lim = JointLimits()
    q = np.array([-0.5, 0.1, 1.0e-3, 0.0])
    assert corrected_pose(q, -0.4e-3, lim)[2] == pytest.approx(0.6e-3)
    assert corrected_pose(q, -1.5e-3, lim) is None  # cannot withdraw enough: skip
    q[2] = 24.9e-3
    assert corrected_pose(q, 0.2e-3, lim)[2] == pytest.approx(lim.upper[2])


def test_model_offsets_along_the_beam() -> None:
    sphere = Ellipsoid(np.zeros(3), np.full(3, 5e-3), np.eye(3))
    tips = np.array([[0.0, 0.0, 3e-3]])
    axes = np.array([[0.0, 0.0, 1.0]])
    # fibre face 0.3 mm behind the tip: modelled fibre distance 2.3 mm; measured 2.0.
    assert model_offsets_m(sphere, tips, axes, -0.3e-3, [2.0e-3])[0] == pytest.approx(-0.3e-3)
