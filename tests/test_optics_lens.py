"""A-scans and V-scans of a lens-shaped capsule: the rendered edge is the true surface.

The pig scenario's capsule is a :class:`~capsule_actors.drivers.sim.capsule_shape.LensCapsule`;
its posterior face differs from the nominal spheroid (same equator and
posterior pole) by ~55 um at 2.5 mm from the axis, so matching the lens and
not the spheroid shows the renderers use the true surface.
"""

from __future__ import annotations

import numpy as np
import pytest
from capsule_actors.drivers.sim.ascan_model import AScanConfig, synthesize_ascan
from capsule_actors.drivers.sim.capsule_shape import LensCapsule
from capsule_actors.drivers.sim.eye import SURFACE_CAPSULE, EyeModel
from capsule_actors.drivers.sim.scenario import scenario_from_dict
from capsule_actors.drivers.sim.vscan_model import VScanConfig, render_vscan

from tests.test_optics_ascan import detect_edge_m


def _pig(**eye: object) -> tuple[object, EyeModel]:
    s = scenario_from_dict({"eye": {"kind": "pig", "residual_lens_thickness_um": 0.0, **eye}})
    return s, EyeModel.from_scenario(s)


def test_pig_capsule_differs_from_its_nominal_spheroid() -> None:
    _, eye = _pig()
    lens = eye.capsule_surface
    assert isinstance(lens, LensCapsule)
    pts = eye.posterior_capsule_points(100e-6)
    assert np.max(np.abs(lens.signed_distance(pts))) < 1e-9  # truth points lie on the lens
    post = pts[lens.to_local(pts)[:, 2] >= 0]  # behind the equator
    d_nominal = np.abs(eye.capsule.signed_distance(post))
    assert 40e-6 < np.max(d_nominal) < 200e-6


def test_ascan_edge_matches_the_lens_surface_off_axis() -> None:
    s, eye = _pig(medium="air")
    cfg = AScanConfig.from_scenario(s)
    lens = eye.capsule_surface
    rng = np.random.default_rng(4)
    # Fibre inside the bag, 1 mm from the posterior face, 2.5 mm off the axis,
    # looking along the true surface normal there.
    local = np.array([2.5e-3, 0.0, float(lens.posterior_height(2.5e-3))])
    target = lens.from_local(local)
    normal = lens.normal(target[None])[0]
    origin = target - 1e-3 * normal
    scans = [synthesize_ascan(eye, origin, normal, cfg, rng) for _ in range(10)]
    assert scans[0].surface_kind == "capsule"
    assert scans[0].true_distance_m == pytest.approx(1e-3, abs=1e-10)
    d = np.array([detect_edge_m(sc.samples, cfg.sample_spacing_m) for sc in scans])
    # Air: optical = physical. The thin (28 um) transparent pig capsule pulls
    # the max-slope edge ~5 um early (measured); within one sample (9.4 um).
    assert abs(np.mean(d) - 1e-3) < cfg.sample_spacing_m
    # The nominal spheroid would put the surface tens of um away along this beam.
    _, tf = eye.capsule.ray_intersect(origin[None], normal[None])
    assert abs(tf[0] - 1e-3) > 30e-6
    # Deterministic: same seed, same samples.
    again = synthesize_ascan(eye, origin, normal, cfg, np.random.default_rng(4))
    assert again.samples.tobytes() == scans[0].samples.tobytes()


def test_vscan_edge_matches_the_lens_surface_not_the_spheroid() -> None:
    _, eye = _pig()
    bare = eye.without(cornea=True, iris=True, medium=True)  # undistorted, Sec. V-B
    cfg = VScanConfig(field_of_view_m=(5e-3, 5e-3), lateral_step_m=100e-6)
    z_act = float(bare.apex_m[2]) + 8.5e-3
    vol = render_vscan(bare, None, cfg, z_act, np.random.default_rng(9), keep_rays=True)
    rays = vol.rays
    assert rays is not None
    idx, apparent, true = rays.first_hits(SURFACE_CAPSULE)
    rel = true - bare.capsule_surface.center_m
    rho = np.linalg.norm(rel - np.outer(rel @ bare.axis, bare.axis), axis=1)
    sel = (rho < 2.4e-3) & (rho > 1.5e-3)  # inside the capsulorhexis: the posterior face
    assert sel.sum() > 200
    idx, apparent, true = idx[sel], apparent[sel], true[sel]
    assert np.max(np.abs(bare.capsule_surface.signed_distance(true))) < 1e-9
    cols = vol.voxels.reshape(-1, cfg.n_z)[idx].astype(np.float64)
    k = np.arange(cfg.n_z)
    detected = np.empty(len(idx))
    for i, c in enumerate(cols):  # first voxel above 13 dB (3-voxel mean; noise: 0 dB)
        sm = np.convolve(c, np.ones(3) / 3, mode="same")
        above = np.flatnonzero(sm > 255 * 13 / (cfg.display_max_db - cfg.display_min_db))
        detected[i] = k[above[0]] if above.size else np.nan
    z_det = z_act + detected * cfg.axial_pixel_m  # air, no cornea: apparent depth = true z
    err_lens = z_det - true[:, 2]
    assert np.mean(np.isfinite(detected)) > 0.9
    assert np.nanmedian(np.abs(err_lens)) < 1.5 * cfg.axial_pixel_m
    # Against the spheroid along the same galvo lines (hits of the nominal ellipsoid).
    o = np.column_stack([apparent[:, 0], apparent[:, 1], np.full(len(idx), rays.z_top_m)])
    # The first capsule hit inside the capsulorhexis is the posterior (far) face.
    _, tf = bare.capsule.ray_intersect(o, np.tile([0.0, 0.0, 1.0], (len(idx), 1)))
    err_spheroid = z_det - (rays.z_top_m + tf)
    assert np.nanmedian(np.abs(err_spheroid)) > 2 * cfg.axial_pixel_m
