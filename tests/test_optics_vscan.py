"""Transpupillary V-scan forward model: refraction, Fermat depths, shadows, tool."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from capsule_actors.drivers.sim.eye import (
    SURFACE_CAPSULE,
    SURFACE_IRIS,
    SURFACE_RESIDUAL_LENS,
    SURFACE_TOOL,
    EyeModel,
    EyeParameters,
)
from capsule_actors.drivers.sim.scenario import load_scenario
from capsule_actors.drivers.sim.vscan_model import (
    ToolGeometry,
    VScanConfig,
    beam_subrays,
    render_vscan,
    trace_vscan_rays,
)

APEX_M = np.array([0.0, 0.0, 10e-3])
Z_ACT_M = 9.85e-3  # window top 0.15 mm above the apex (built-in phantom)
# A B-scan through the eye axis keeps the tests fast: 10 mm x one line.
BSCAN = VScanConfig(field_of_view_m=(10e-3, 0.0), lateral_step_m=50e-6)


def _eye(**kw: object) -> EyeModel:
    return EyeModel.from_parameters(EyeParameters(**kw), eye_position_m=APEX_M)


def _edge_index(column: np.ndarray, near: int, half: int = 30) -> float:
    """Depth index of the steepest rise in ``column`` within ``near +- half``."""
    c = column.astype(np.float64)
    smooth = np.convolve(c, np.ones(3) / 3, mode="same")
    g = np.diff(smooth)
    lo = max(near - half, 0)
    return lo + int(np.argmax(g[lo:near + half])) + 1.0


def test_apex_a_scan_shows_the_capsule_at_its_optical_path_depth() -> None:
    for medium, n in (("air", 1.0), ("gel", 1.384)):
        eye = _eye(medium=medium, medium_index=n)
        p = eye.parameters
        z_act = Z_ACT_M + (3e-3 if n > 1 else 0.0)  # deeper window for the gel
        rays = trace_vscan_rays(eye, None, BSCAN, z_act)
        centre = BSCAN.n_x // 2
        ray_idx, apparent, true = rays.first_hits(SURFACE_CAPSULE)
        k = int(np.flatnonzero(ray_idx == centre)[0])
        z_pole = APEX_M[2] + p.capsule_equator_depth_m + 0.5 * p.capsule_thickness_m
        np.testing.assert_allclose(true[k], [0.0, 0.0, z_pole], atol=1e-12)
        # Apparent depth = window top + optical path from it (Fermat, Eq. 1).
        expected = APEX_M[2] + p.cornea_index * p.cornea_thickness_m + n * (
            z_pole - APEX_M[2] - p.cornea_thickness_m)
        assert apparent[k, 2] == pytest.approx(expected, abs=1e-12)
        # Before correction the OCT shows it deeper by the extra optical path.
        assert apparent[k, 2] - true[k, 2] == pytest.approx(
            (p.cornea_index - 1) * p.cornea_thickness_m
            + (n - 1) * (z_pole - APEX_M[2] - p.cornea_thickness_m), abs=1e-12)
        # And the rendered volume has the capsule edge there (within 2 voxels).
        vol = render_vscan(eye, None, BSCAN, z_act, np.random.default_rng(1))
        k_exp = (expected - z_act) / BSCAN.axial_pixel_m
        k_img = _edge_index(vol.voxels[centre, 0], round(k_exp))
        assert abs(k_img - k_exp) <= 2.0


def test_normal_incidence_keeps_the_lateral_position() -> None:
    rays = trace_vscan_rays(_eye(), None, BSCAN, Z_ACT_M)
    ray_idx, apparent, true = rays.first_hits(SURFACE_CAPSULE)
    centre = np.flatnonzero(ray_idx == BSCAN.n_x // 2)[0]
    np.testing.assert_allclose(true[centre, :2], apparent[centre, :2], atol=1e-15)
    # Off axis the curved cornea bends the beam: lateral position differs.
    off = np.flatnonzero(np.abs(apparent[:, 0] - 2e-3) < 1e-9)[0]
    assert abs(true[off, 0] - apparent[off, 0]) > 20e-6
    # A flat "cornea" (huge radii) refracts nothing laterally at normal incidence.
    flat = _eye(cornea_outer_radius_m=50.0, cornea_inner_radius_m=50.0)
    rays = trace_vscan_rays(flat, None, BSCAN, Z_ACT_M)
    _, apparent, true = rays.first_hits(SURFACE_CAPSULE)
    assert np.max(np.abs(true[:, 0] - apparent[:, 0])) < 0.1e-6
    # ... but still stretches depth by the optical path of window and chamber.
    assert np.all(apparent[:, 2] - true[:, 2] == pytest.approx(0.45 * 0.8e-3, abs=1e-8))


def test_iris_shadows_the_equator() -> None:
    eye = _eye()
    cfg = VScanConfig(field_of_view_m=(10e-3, 10e-3), lateral_step_m=200e-6)
    rays = trace_vscan_rays(eye, None, cfg, Z_ACT_M)
    hit = rays.trace.point_m[rays.trace.kind == SURFACE_CAPSULE]
    rho = np.hypot(hit[:, 0], hit[:, 1])
    # Nothing of the capsule beyond ~the pupil is reached, so not the equator
    # (r = 4 mm); refraction lets the beams spread a little past r = 3 mm.
    assert rho.max() < 3.3e-3
    assert rho.max() > 0.8 * eye.pupil_radius_m
    iris_rays = np.any(rays.trace.kind == SURFACE_IRIS, axis=1)
    assert not np.any(np.any(rays.trace.kind == SURFACE_CAPSULE, axis=1) & iris_rays)
    # In the image: below the iris it is as dark as the noise floor.
    vol = render_vscan(eye, None, BSCAN, Z_ACT_M, np.random.default_rng(2)).voxels[:, 0]
    x = (np.arange(BSCAN.n_x) - BSCAN.n_x // 2) * BSCAN.lateral_step_m
    deep = slice(int(0.85 * BSCAN.n_z), BSCAN.n_z)
    under_iris = vol[(np.abs(x) > 3.4e-3) & (np.abs(x) < 5e-3)][:, deep]
    pupil = vol[np.abs(x) < 1.5e-3][:, deep]
    noise = vol[:, :5]  # above the cornea: noise only
    assert under_iris.mean() == pytest.approx(noise.mean(), rel=0.15)
    assert pupil.max(axis=1).mean() > 150  # the bright capsule line


def test_ground_truth_scan_without_cornea_iris_and_medium_is_undistorted() -> None:
    eye = _eye(medium="gel", medium_index=1.384).without()
    assert eye.medium_index == 1.0
    cfg = VScanConfig(field_of_view_m=(10e-3, 10e-3), lateral_step_m=250e-6)
    rays = trace_vscan_rays(eye, None, cfg, Z_ACT_M)
    assert not np.any(np.isin(rays.trace.kind, [1, 2, SURFACE_IRIS]))
    _, apparent, true = rays.first_hits(SURFACE_CAPSULE)
    np.testing.assert_allclose(apparent, true, atol=1e-12)
    # With the iris gone the beam reaches the capsule out to the equator band.
    assert np.hypot(true[:, 0], true[:, 1]).max() > 3.8e-3


def test_tool_in_air_is_bright_at_its_tip_and_shadows_below() -> None:
    cfg = VScanConfig(field_of_view_m=(4e-3, 2e-3), lateral_step_m=50e-6, depth_range_m=3e-3)
    tip = np.array([0.55e-3, 0.0, 1.5e-3])
    tool = ToolGeometry(tip_m=tip, axis=np.array([1.0, 0.0, 0.0]), radius_m=0.3e-3)
    vol = render_vscan(None, tool, cfg, 0.0, np.random.default_rng(3), keep_rays=True)
    v = vol.voxels
    assert v.shape == cfg.shape
    assert v.dtype == np.uint8
    x = vol.origin_m[0] + np.arange(cfg.n_x) * cfg.lateral_step_m
    y = vol.origin_m[1] + np.arange(cfg.n_y) * cfg.lateral_step_m
    bright = v.max(axis=2) > 120  # noise stays below ~70
    j0 = int(np.argmin(np.abs(y)))
    cols = np.flatnonzero(bright[:, j0])
    assert x[cols].max() == pytest.approx(tip[0], abs=cfg.lateral_step_m)
    assert x[cols].min() == pytest.approx(x[0], abs=1e-12)  # the shaft runs off the field
    # The top of the tube is at tip_z - radius (air: apparent = true).
    i = int(np.argmin(np.abs(x - 0.0)))
    k_top = _edge_index(v[i, j0], round((tip[2] - 0.3e-3) / cfg.axial_pixel_m))
    assert k_top * cfg.axial_pixel_m == pytest.approx(tip[2] - 0.3e-3, abs=2.5e-5)
    # Opaque: below the tube only noise.
    below = v[i, j0, round((tip[2] + 0.4e-3) / cfg.axial_pixel_m):]
    assert below.mean() < 30
    # Its width across y is the tube diameter.
    seen = v.max(axis=2) > 100  # the flanks are dimmer (diffuse ~ cos incidence)
    assert seen[i].sum() * cfg.lateral_step_m == pytest.approx(0.6e-3, abs=0.11e-3)
    assert vol.rays is not None
    assert np.any(vol.rays.trace.kind == SURFACE_TOOL)


def test_beam_supersampling_blurs_the_tool_edge_by_the_lateral_psf() -> None:
    cfg = VScanConfig(field_of_view_m=(1.0e-3, 0.2e-3), lateral_step_m=10e-6,
                      depth_range_m=2.5e-3)
    tip = np.array([0.203e-3, 0.0, 1.5e-3])
    tool = ToolGeometry(tip_m=tip, axis=np.array([1.0, 0.0, 0.0]), radius_m=0.3e-3)

    def edge_profile(k: int) -> tuple[np.ndarray, np.ndarray]:
        c = dataclasses.replace(cfg, lateral_supersampling=k)
        vol = render_vscan(None, tool, c, 0.0, np.random.default_rng(7))
        x = vol.origin_m[0] + np.arange(c.n_x) * c.lateral_step_m
        return x, vol.voxels.max(axis=2).mean(axis=1)

    x, sharp = edge_profile(1)
    _, blurred = edge_profile(3)
    past = (x > tip[0] + 5e-6) & (x < tip[0] + 25e-6)  # just beyond the tip face
    noise = sharp[x > tip[0] + 100e-6].mean()
    assert np.all(sharp[past] < noise + 10)  # one ray per A-scan: a hard edge
    assert np.all(blurred[past] > noise + 30)  # the 25 um beam still grazes the tool
    inside = x < tip[0] - 60e-6  # far from the edge both see the same tube
    assert blurred[inside].mean() == pytest.approx(sharp[inside].mean(), abs=6.0)
    offsets, weights = beam_subrays(dataclasses.replace(cfg, lateral_supersampling=3))
    assert weights.sum() == pytest.approx(1.0)
    sigma = 25e-6 / (2 * np.sqrt(2 * np.log(2)))
    assert np.sqrt(np.sum(weights * offsets[:, 0] ** 2)) == pytest.approx(sigma)


def test_tool_inside_the_eye_is_seen_through_the_cornea() -> None:
    eye = _eye()
    tip = APEX_M + np.array([1.0e-3, 0.0, 2.5e-3])
    axis = np.array([np.cos(0.6), 0.0, np.sin(0.6)])
    tool = ToolGeometry(tip_m=tip, axis=axis, radius_m=0.3e-3)
    rays = trace_vscan_rays(eye, tool, BSCAN, Z_ACT_M)
    ray_idx, apparent, true = rays.first_hits(SURFACE_TOOL)
    event = rays.trace.first(SURFACE_TOOL)[ray_idx]
    inside = event >= 2  # behind both cornea surfaces
    outside = event == 0  # the shaft above the eye (it enters through an incision)
    assert inside.sum() >= 5
    assert outside.sum() >= 5
    # Inside the air-filled chamber the tool is seen deeper than it is, by the
    # cornea's extra optical path at least; outside the eye it is where it is.
    assert np.all(apparent[inside, 2] - true[inside, 2] > 0.3 * 0.45 * 0.8e-3)
    np.testing.assert_allclose(apparent[outside, 2], true[outside, 2], atol=1e-12)


def test_pig_capsule_is_transparent_and_carries_residual_lens() -> None:
    eye = _eye(kind="pig", medium="gel", medium_index=1.384, cornea_index=1.38,
               residual_lens_thickness_m=150e-6)
    rays = trace_vscan_rays(eye, None, BSCAN, Z_ACT_M + 3e-3)
    centre = BSCAN.n_x // 2
    kinds = rays.trace.kind[centre].tolist()
    assert kinds[:4] == [1, 2, SURFACE_RESIDUAL_LENS, SURFACE_CAPSULE]
    # The thin capsule does not stop the beam: it goes on into the vitreous.
    assert rays.trace.n_after[centre, 3] == 1.384
    gap = rays.apparent_m[centre, 3, 2] - rays.apparent_m[centre, 2, 2]
    assert gap == pytest.approx(1.40 * 150e-6, rel=1e-9)
    # A rotated eye is traced in its own frame: its axial ray still hits the pole.
    tilted = EyeModel.from_parameters(EyeParameters(), eye_position_m=APEX_M,
                                      eye_rotation_rad=(0.0, 0.05, 0.0))
    rays = trace_vscan_rays(tilted, None, BSCAN, Z_ACT_M)
    _, _, true = rays.first_hits(SURFACE_CAPSULE)
    assert np.all(np.abs(tilted.capsule.implicit(true)) < 1e-9)


def test_z_actuator_moves_the_window() -> None:
    eye = _eye()
    a = render_vscan(eye, None, BSCAN, Z_ACT_M, np.random.default_rng(4)).voxels[:, 0]
    b = render_vscan(eye, None, BSCAN, Z_ACT_M - 1e-3, np.random.default_rng(4)).voxels[:, 0]
    centre = BSCAN.n_x // 2
    k_iris = round((APEX_M[2] + 3.6e-3 + 0.45 * 0.8e-3 - Z_ACT_M) / BSCAN.axial_pixel_m)
    ka = _edge_index(a[BSCAN.n_x - 10], k_iris)
    kb = _edge_index(b[BSCAN.n_x - 10], k_iris + 109)
    assert (kb - ka) * BSCAN.axial_pixel_m == pytest.approx(1e-3, abs=3 * BSCAN.axial_pixel_m)
    # Moving the window 1 mm up pushes the posterior capsule (apparent
    # 19.11 mm) out of the 9.4 mm window: it is not seen any more.
    assert a[centre, -40:].max() > 150
    assert b[centre, -300:].max() < 100


def test_same_seed_same_volume() -> None:
    eye = _eye()
    a = render_vscan(eye, None, BSCAN, Z_ACT_M, np.random.default_rng(5)).voxels
    b = render_vscan(eye, None, BSCAN, Z_ACT_M, np.random.default_rng(5)).voxels
    c = render_vscan(eye, None, BSCAN, Z_ACT_M, np.random.default_rng(6)).voxels
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_config_from_scenario_and_validation() -> None:
    s = load_scenario()
    cfg = VScanConfig.from_scenario(s)
    assert cfg.shape == (201, 201, 1024)
    assert cfg.axial_pixel_m == s.noise.oct_axial_pixel_m
    eye = _eye()
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="z_actuator_m"):
        render_vscan(eye, None, BSCAN, 1.0, rng)
    with pytest.raises(ValueError, match="rng"):
        render_vscan(eye, None, BSCAN, Z_ACT_M, None)
    with pytest.raises(ValueError, match="eye"):
        render_vscan("eye", None, BSCAN, Z_ACT_M, rng)
    with pytest.raises(ValueError, match="lateral_step_m"):
        dataclasses.replace(BSCAN, lateral_step_m=0.0)
    with pytest.raises(ValueError, match="display_max_db"):
        dataclasses.replace(BSCAN, display_max_db=-5.0)
    with pytest.raises(ValueError, match="lateral_supersampling"):
        dataclasses.replace(BSCAN, lateral_supersampling=0)
    with pytest.raises(ValueError, match="axis"):
        ToolGeometry(tip_m=np.zeros(3), axis=np.zeros(3))
    with pytest.raises(ValueError, match="radius_m"):
        ToolGeometry(tip_m=np.zeros(3), axis=np.array([1.0, 0, 0]), radius_m=-1.0)
