"""Spatial calibration (paper Sec. IV Step 2): cornea fit and Snell/Fermat correction.

Known answers three ways: points traced with this module's own forward model
(exact inverse), volumes drawn by a small test renderer from the eye's ray
tracer, and volumes from ``capsule_actors.drivers.sim.vscan_model`` (speckle, dB display).
Measured on the default phantom V-scan (seed 0): apparent posterior capsule
~334 um RMS from the truth, corrected ~11 um; a tilted gel-filled eye with a
13 mm window: ~3.3 mm -> ~10 um.
"""

from __future__ import annotations

import numpy as np
import pytest
from _imaging_sim import render_eye_volume
from capsule_actors.drivers.sim.eye import EyeModel, EyeParameters
from scipy.spatial import cKDTree

from capsule_actors.geometry import Ellipsoid
from capsule_actors.imaging.refraction import (
    CorneaModel,
    apparent_points,
    correct_vscan_points,
    fit_cornea,
    fit_sphere,
    refract,
    simple_depth_correction,
    spatially_calibrate_vscan,
)
from capsule_actors.imaging.segmentation import segment_vscan


def _tilted_gel_eye() -> EyeModel:
    return EyeModel.from_parameters(EyeParameters(medium="gel", medium_index=1.384),
                                    eye_position_m=(0.3e-3, -0.2e-3, 10e-3),
                                    eye_rotation_rad=np.deg2rad([7.0, -5.0, 0.0]))


def _surfaces(eye: EyeModel) -> tuple[Ellipsoid, Ellipsoid]:
    p = eye.parameters
    outer = Ellipsoid(eye.cornea_outer_center_m, np.full(3, p.cornea_outer_radius_m))
    inner = Ellipsoid(eye.cornea_inner_center_m, np.full(3, p.cornea_inner_radius_m))
    return outer, inner


def _grid(half_m: float, n: int) -> np.ndarray:
    g = np.linspace(-half_m, half_m, n)
    xx, yy = np.meshgrid(g, g)
    return np.column_stack([xx.ravel(), yy.ravel()])


def test_refract_obeys_snell() -> None:
    d = np.array([[np.sin(0.4), 0.0, np.cos(0.4)]])
    n = np.array([[0.0, 0.0, -1.0]])
    t = refract(d, n, 1.0, 1.45)
    assert np.isclose(np.linalg.norm(t), 1.0)
    assert np.isclose(np.sin(0.4), 1.45 * t[0, 0])
    assert np.all(np.isnan(refract(np.array([[np.sin(1.2), 0, np.cos(1.2)]]), n, 1.45, 1.0)))


def test_fit_sphere_recovers_cap_and_reports_degenerate() -> None:
    rng = np.random.default_rng(1)
    c, r = np.array([0.2e-3, -0.1e-3, 17.8e-3]), 7.8e-3
    xy = rng.uniform(-4e-3, 4e-3, (2000, 2))
    z = c[2] - np.sqrt(r**2 - np.sum((xy - c[:2]) ** 2, axis=1))
    pts = np.column_stack([xy, z + rng.normal(0, 3e-6, 2000)])
    pts[:20, 2] += 0.5e-3  # segmentation outliers
    fit = fit_sphere(pts)
    assert fit.ok
    assert abs(fit.radius_m - r) < 5e-6
    assert np.linalg.norm(fit.center_m - c) < 10e-6
    assert fit.n_points <= 1980
    flat = np.column_stack([xy, np.zeros(2000)])
    assert not fit_sphere(flat).ok
    assert not fit_sphere(pts[:5]).ok


@pytest.mark.parametrize("which", ["default", "tilted_gel"])
def test_correction_inverts_the_forward_model_exactly(which: str) -> None:
    eye = EyeModel.from_parameters(eye_position_m=(0, 0, 10e-3)) if which == "default" \
        else _tilted_gel_eye()
    p = eye.parameters
    outer, inner = _surfaces(eye)
    xy = _grid(2.4e-3, 25) + eye.capsule.center_m[:2]
    app = apparent_points(xy, outer, inner, eye.capsule, p.cornea_index, p.medium_index, 9.8e-3)
    app = app[np.isfinite(app[:, 2])]
    outer_pts = _outer_points(_grid(4e-3, 30), outer)
    # Apparent inner boundary = outer entry + cornea optical path.
    inner_app = _inner_apparent(_grid(4e-3, 30), outer, inner, p.cornea_index)
    cornea = fit_cornea(outer_pts, inner_app, p.cornea_index)
    assert cornea.ok, cornea.reason
    out = correct_vscan_points(app, cornea, p.medium_index)
    assert out.valid.all()
    before = np.sqrt(np.mean(eye.capsule.signed_distance(app) ** 2))
    after = np.sqrt(np.mean(eye.capsule.signed_distance(out.points_m) ** 2))
    assert before > 100e-6
    assert after < 1e-8, f"after {after:.3g} m"


def _outer_points(xy, outer):
    from capsule_actors.imaging.refraction import _entry_points
    return _entry_points(outer, xy, 9.8e-3)


def _inner_apparent(xy, outer, inner, n_c):
    from capsule_actors.imaging.refraction import BEAM_DIRECTION, _entry_points, _first_hit
    p1 = _entry_points(outer, xy, 9.8e-3)
    d1 = refract(np.broadcast_to(BEAM_DIRECTION, p1.shape), outer.normal(p1), 1.0, n_c)
    s1 = _first_hit(inner, p1, d1)
    return np.column_stack([xy, p1[:, 2] + n_c * s1])


def test_simple_depth_formula_is_worse_than_snell_off_axis() -> None:
    eye = _tilted_gel_eye()
    p = eye.parameters
    outer, inner = _surfaces(eye)
    cornea_fit = fit_cornea(
        _outer_points(_grid(4e-3, 30), outer),
        _inner_apparent(_grid(4e-3, 30), outer, inner, p.cornea_index), p.cornea_index)
    c = eye.capsule.center_m[:2]
    rho = np.linalg.norm(_grid(2.4e-3, 25), axis=1)
    xy = _grid(2.4e-3, 25)[rho > 1.5e-3] + c
    app = apparent_points(xy, outer, inner, eye.capsule, p.cornea_index, p.medium_index, 9.8e-3)
    app = app[np.isfinite(app[:, 2])]
    snell = correct_vscan_points(app, cornea_fit, p.medium_index).points_m
    simple = simple_depth_correction(app, cornea_fit.outer.surface(), p.medium_index).points_m
    e_snell = np.sqrt(np.mean(eye.capsule.signed_distance(snell) ** 2))
    e_simple = np.sqrt(np.mean(eye.capsule.signed_distance(simple) ** 2))
    assert e_simple > 50e-6, f"simple formula {e_simple * 1e6:.1f} um"
    assert e_snell < 0.1 * e_simple


def _rms_to_truth(eye: EyeModel, pts: np.ndarray) -> float:
    tree = cKDTree(eye.posterior_capsule_points(20e-6))
    return float(np.sqrt(np.mean(tree.query(pts)[0] ** 2)))


def test_test_renderer_volume_tilted_gel_eye() -> None:
    eye = _tilted_gel_eye()
    rng = np.random.default_rng(5)
    shape, vox, org = (90, 90, 1400), (90e-6, 90e-6, 9.18e-6), (-4e-3, -4e-3, 9.85e-3)
    vol = render_eye_volume(eye, shape, vox, org, rng)
    seg = segment_vscan(vol, vox, org)
    assert seg.ok, seg.reason
    cornea = fit_cornea(seg.cornea_outer.points_m, seg.cornea_inner.points_m, 1.45)
    assert cornea.ok
    assert abs(cornea.outer.radius_m - 7.8e-3) < 10e-6
    assert np.linalg.norm(cornea.outer.center_m - eye.cornea_outer_center_m) < 30e-6
    out = correct_vscan_points(seg.posterior_capsule.points_m, cornea, 1.384)
    before = _rms_to_truth(eye, seg.posterior_capsule.points_m)
    after = _rms_to_truth(eye, out.points_m[out.valid])
    assert before > 1e-3
    assert after < 15e-6, f"{before * 1e6:.0f} -> {after * 1e6:.1f} um"


vscan_model = pytest.importorskip("capsule_actors.drivers.sim.vscan_model")


def _scenario_volume(medium: str, rotation_deg, depth_mm: float, seed: int,
                     lateral_step_um: float = 50.0, eye_overrides=None):
    from capsule_actors.drivers.sim.scenario import load_scenario, scenario_from_dict
    d = load_scenario().to_dict()
    d["eye"].update(eye_overrides or {})
    d["eye"]["medium"] = medium
    d["eye"]["eye_rotation_deg"] = list(rotation_deg)
    d["transpupillary_oct"]["depth_range_mm"] = depth_mm
    d["transpupillary_oct"]["lateral_step_um"] = lateral_step_um
    s = scenario_from_dict(d)
    eye = EyeModel.from_scenario(s)
    cfg = vscan_model.VScanConfig.from_scenario(s)
    vd = vscan_model.render_vscan(eye, None, cfg, s.transpupillary_oct.z_actuator_m,
                                  np.random.default_rng(seed))
    return s, eye, vd


# A larger, flatter bag behind a steeper human-like cornea and a smaller pupil (its
# anterior face clears the iris at the pupil edge: 4.09 mm deep, the iris back 4.0 mm).
BIG_BAG = {"capsule_equatorial_diameter_mm": 9.5, "capsule_thickness_mm": 4.5,
           "capsule_equator_depth_mm": 6.0, "pupil_diameter_mm": 5.0,
           "cornea_outer_radius_mm": 7.5, "cornea_inner_radius_mm": 6.4, "cornea_index": 1.376}


@pytest.mark.parametrize(("medium", "rotation", "depth_mm", "step_um", "anatomy", "before_min_m"), [
    ("air", (0.0, 0.0, 0.0), 9.4, 50.0, None, 250e-6),     # the default phantom
    ("gel", (6.0, -4.0, 0.0), 13.0, 100.0, None, 2e-3),    # tilted, gel-filled, deeper window
    ("air", (4.0, 6.0, 0.0), 9.4, 100.0, BIG_BAG, 200e-6),  # other anatomy, tilted
])
def test_rendered_vscan_spatial_calibration(medium, rotation, depth_mm, step_um, anatomy,
                                            before_min_m) -> None:
    s, eye, vd = _scenario_volume(medium, rotation, depth_mm, seed=0, lateral_step_um=step_um,
                                  eye_overrides=anatomy)
    sc = spatially_calibrate_vscan(vd.voxels, vd.voxel_size_m, vd.origin_m, s.eye.cornea_index,
                                   s.eye.medium_index)
    assert sc.ok, sc.reason
    assert sc.capsule_points_m.shape[0] > 1000
    before = _rms_to_truth(eye, sc.capsule_apparent_m)
    after = _rms_to_truth(eye, sc.capsule_points_m)
    assert before > before_min_m
    assert after < 20e-6, f"{before * 1e6:.0f} -> {after * 1e6:.1f} um"


def test_gel_eye_with_capsule_out_of_window_is_reported() -> None:
    # 9.4 mm of optical depth does not reach the posterior capsule through gel.
    s, _, vd = _scenario_volume("gel", (6.0, -4.0, 0.0), 9.4, seed=0, lateral_step_um=100.0)
    sc = spatially_calibrate_vscan(vd.voxels, vd.voxel_size_m, vd.origin_m, s.eye.cornea_index,
                                   s.eye.medium_index)
    assert not sc.ok
    assert "posterior capsule" in sc.reason


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="points_m"):
        fit_sphere(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="cornea_index"):
        fit_cornea(np.zeros((10, 3)), np.zeros((10, 3)), 0.5)


def test_pig_eye_scattering_cornea_and_residual_lens() -> None:
    # The built-in pig eye (in air, as for Step 2): the stroma draws the cornea
    # as one band, and 150 um of residual lens (n 1.40) lies in front of a thin
    # transparent capsule; a 14.5 mm window reaches it with the cornea in view.
    from pathlib import Path

    from capsule_actors.drivers.sim.scenario import load_scenario, scenario_from_dict
    path = Path(__file__).parents[1] / "capsule_actors" / "data" / "pig.toml"
    d = load_scenario(path).to_dict()
    d["eye"]["medium"] = "air"
    d["transpupillary_oct"]["depth_range_mm"] = 14.5
    s = scenario_from_dict(d)
    eye = EyeModel.from_scenario(s)
    cfg = vscan_model.VScanConfig.from_scenario(s)
    vd = vscan_model.render_vscan(eye, None, cfg, s.transpupillary_oct.z_actuator_m,
                                  np.random.default_rng(0))
    sc = spatially_calibrate_vscan(vd.voxels, vd.voxel_size_m, vd.origin_m, s.eye.cornea_index,
                                   s.eye.medium_index, s.eye.residual_lens_index)
    assert sc.ok, sc.reason
    assert abs(sc.cornea.outer.radius_m - s.eye.cornea_outer_radius_m) < 0.1e-3
    assert abs(sc.cornea.inner.radius_m - s.eye.cornea_inner_radius_m) < 0.1e-3
    assert sc.capsule_points_m.shape[0] > 500
    before = _rms_to_truth(eye, sc.capsule_apparent_m)
    after = _rms_to_truth(eye, sc.capsule_points_m)
    # Measured (seed 0): see docs/imaging.md; the thin capsule's edge is found
    # ~1.5 samples early in the dB display, the largest part of the error.
    assert before > 250e-6
    assert after < 35e-6, f"{before * 1e6:.0f} -> {after * 1e6:.1f} um"


def test_lens_material_in_front_of_a_point_is_walked_at_its_index() -> None:
    def cap(center_z_m: float, radius_m: float) -> np.ndarray:
        xy = np.stack(np.meshgrid(np.linspace(-3e-3, 3e-3, 9), np.linspace(-3e-3, 3e-3, 9)),
                      axis=-1).reshape(-1, 2)
        z = center_z_m - np.sqrt(radius_m**2 - np.sum(xy**2, axis=1))
        return np.column_stack([xy, z])

    outer = fit_sphere(cap(10e-3 + 7.8e-3, 7.8e-3))
    inner = fit_sphere(cap(10.6e-3 + 6.5e-3, 6.5e-3))
    assert outer.ok
    assert inner.ok
    cornea = CorneaModel(True, "", outer, inner, 1.45)
    p = np.array([[0.0, 0.0, 20e-3], [0.0, 0.0, 20e-3]])
    plain = correct_vscan_points(p, cornea, 1.0)
    lens = correct_vscan_points(p, cornea, 1.0, np.array([np.nan, 19.8e-3]), 1.40)
    assert np.allclose(lens.points_m[0], plain.points_m[0])
    # On the axis: 0.2 mm of OPL in lens is 0.2 / 1.40 mm long, not 0.2 mm.
    assert lens.points_m[1, 2] == pytest.approx(plain.points_m[1, 2] - 0.2e-3 * (1 - 1 / 1.40),
                                                abs=1e-9)


def _pig_gel_volume(depth_mm: float):
    from pathlib import Path

    from capsule_actors.drivers.sim.scenario import load_scenario, scenario_from_dict
    path = Path(__file__).parents[1] / "capsule_actors" / "data" / "pig.toml"
    d = load_scenario(path).to_dict()
    d["transpupillary_oct"]["depth_range_mm"] = depth_mm
    d["transpupillary_oct"]["lateral_step_um"] = 100.0
    s = scenario_from_dict(d)
    eye = EyeModel.from_scenario(s)
    cfg = vscan_model.VScanConfig.from_scenario(s)
    vd = vscan_model.render_vscan(eye, None, cfg, s.transpupillary_oct.z_actuator_m,
                                  np.random.default_rng(1))
    return s, eye, vd


def test_pig_gel_capsule_beyond_the_window_is_flagged_not_passed_off() -> None:
    # Pig eye in gel: a 14.0 mm window ends between the residual lens front
    # (apparent ~23.76 mm at the pole) and the capsule behind it (~23.97 mm).
    # The lens front is bowl-shaped too; it must come back flagged (its
    # A-scans run out of the window), and a deeper window must find the capsule.
    s, eye, vd = _pig_gel_volume(14.0)
    sc = spatially_calibrate_vscan(vd.voxels, vd.voxel_size_m, vd.origin_m, s.eye.cornea_index,
                                   s.eye.medium_index, s.eye.residual_lens_index)
    assert (not sc.ok) or sc.capsule_truncated_fraction > 0.5, sc.capsule_truncated_fraction
    s, eye, vd = _pig_gel_volume(15.0)
    sc = spatially_calibrate_vscan(vd.voxels, vd.voxel_size_m, vd.origin_m, s.eye.cornea_index,
                                   s.eye.medium_index, s.eye.residual_lens_index)
    assert sc.ok, sc.reason
    assert sc.capsule_truncated_fraction <= 0.05
    after = _rms_to_truth(eye, sc.capsule_points_m)
    assert after < 30e-6, f"{after * 1e6:.1f} um"


def _spheroid(center_m, equatorial_m: float, axial_m: float) -> Ellipsoid:
    return Ellipsoid(np.asarray(center_m, dtype=np.float64),
                     np.array([equatorial_m, equatorial_m, axial_m]))


def test_conic_cornea_is_fitted_where_the_data_need_it_and_sphere_otherwise() -> None:
    from capsule_actors.imaging.refraction import fit_conic_of_revolution

    rng = np.random.default_rng(3)
    n_c, n_m = 1.38, 1.0
    # A spheroidal cornea (equatorial 7.6 mm, axial 9.2 mm: apex curvature radius
    # 7.6^2 / 9.2 = 6.3 mm, flattening outwards) and a spheroidal inner surface.
    outer = _spheroid([0.0, 0.0, 10e-3 + 9.2e-3], 7.6e-3, 9.2e-3)
    inner = _spheroid([0.0, 0.0, 10.6e-3 + 8.0e-3], 6.6e-3, 8.0e-3)
    bag = Ellipsoid(np.array([0.0, 0.0, 16e-3]), np.array([4.5e-3, 4.5e-3, 2.3e-3]))
    xy = _grid(4e-3, 40)
    outer_pts = _outer_points(xy, outer) + rng.normal(0, 1e-6, (xy.shape[0], 3)) * [0, 0, 1]
    inner_app = _inner_apparent(xy, outer, inner, n_c) + rng.normal(0, 1e-6, (xy.shape[0], 3)
                                                                     ) * [0, 0, 1]
    cap_xy = _grid(2.4e-3, 25)
    app = apparent_points(cap_xy, outer, inner, bag, n_c, n_m, 9.8e-3)
    app = app[np.isfinite(app[:, 2])]
    errs = {}
    for conic in (False, True):
        cornea = fit_cornea(outer_pts, inner_app, n_c, conic=conic)
        assert cornea.ok, cornea.reason
        out = correct_vscan_points(app, cornea, n_m)
        errs[conic] = float(np.sqrt(np.mean(bag.signed_distance(out.points_m) ** 2)))
    assert cornea.outer_conic is not None and cornea.outer_conic.ok, cornea.outer_conic
    assert abs(cornea.outer_conic.equatorial_radius_m - 7.6e-3) < 20e-6
    assert abs(cornea.outer_conic.axial_radius_m - 9.2e-3) < 40e-6
    assert errs[True] < 2e-6, errs
    assert errs[False] > 3 * errs[True], errs
    # Sphere data: the conic is not supported and the sphere is kept.
    sphere = _spheroid([0.0, 0.0, 17.8e-3], 7.8e-3, 7.8e-3)
    pts = _outer_points(xy, sphere) + rng.normal(0, 2e-6, (xy.shape[0], 3)) * [0, 0, 1]
    fit = fit_sphere(pts)
    conic = fit_conic_of_revolution(pts, fit)
    assert not conic.ok
    assert "not supported" in conic.reason
    cornea = fit_cornea(pts, _inner_apparent(xy, sphere, _spheroid([0, 0, 17.6e-3], 6.8e-3,
                                                                   6.8e-3), n_c), n_c)
    assert cornea.outer_surface().radii_m[0] == cornea.outer.radius_m


def test_posterior_bowl_needs_its_pole_seen_and_surrounded() -> None:
    """The posterior pole is seen through the pupil: on the piece, well inside it.

    A nearly flat iris annulus (apparent trace -25 /m as pig seed 6's iris
    through the cornea) is not a capsule, whether its fitted apex falls at the
    edge of the field or in the pupil hole; a 6 mm bowl patch is, also with
    its pole 0.6 mm off the patch's middle (a tilted eye)."""
    from capsule_actors.imaging.segmentation import _BOWL_TRACE_PER_M, is_posterior_bowl

    g = np.arange(-5e-3, 5e-3 + 1e-9, 1e-4)
    x, y = (a.ravel() for a in np.meshgrid(g, g, indexing="ij"))
    r2_pupil = 3.5e-3 ** 2
    iris = (x * x + y * y) > r2_pupil
    k = -12.5  # z = z0 + k/2 ((x - xa)^2 + (y - ya)^2): trace 2k = -25 /m
    for xa in (4.83e-3, 0.0):  # apex at the field's edge; apex in the pupil hole
        z = 13.8e-3 + 0.5 * k * ((x - xa) ** 2 + (y - 1e-3 * (xa > 0)) ** 2)
        pts = np.column_stack([x, y, z])[iris]
        assert not is_posterior_bowl(pts, _BOWL_TRACE_PER_M)
    pupil = ~iris
    for xa in (0.0, 0.6e-3):
        z = 20.5e-3 - ((x - xa) ** 2 + y * y) / (2 * 5e-3)  # radius 5 mm bowl
        assert is_posterior_bowl(np.column_stack([x, y, z])[pupil], _BOWL_TRACE_PER_M)


def test_medium_depth_is_the_vertical_path_below_the_inner_cornea() -> None:
    from capsule_actors.imaging.refraction import CorneaModel, SphereFit, medium_depth_m

    # Inner cornea: a sphere of 7.5 mm whose apex is at z = 3.5 mm (OCT z down).
    inner = SphereFit(True, "", np.array([0.0, 0.0, 11.0e-3]), 7.5e-3)
    outer = SphereFit(True, "", np.array([0.0, 0.0, 10.5e-3]), 8.5e-3)
    cornea = CorneaModel(True, "", outer, inner, 1.38)
    pts = np.array([[0.0, 0.0, 11.5e-3], [1e-3, 0.0, 11.5e-3], [0.0, -2e-3, 11.5e-3]])
    top = 11.0e-3 - np.sqrt(7.5e-3**2 - np.array([0.0, 1e-3, 2e-3]) ** 2)
    assert medium_depth_m(cornea, pts) == pytest.approx(float(np.median(11.5e-3 - top)))
    assert np.isnan(medium_depth_m(cornea, np.zeros((0, 3))))
