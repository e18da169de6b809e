"""The simulated eye: geometry, ray tracing, ground truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from capsule_actors.drivers.sim.eye import (
    SURFACE_CAPSULE,
    SURFACE_CORNEA_INNER,
    SURFACE_CORNEA_OUTER,
    SURFACE_IRIS,
    SURFACE_RESIDUAL_LENS,
    EyeModel,
    EyeParameters,
)
from capsule_actors.drivers.sim.scenario import load_scenario, scenario_from_dict
from scipy.spatial import cKDTree

APEX_M = np.array([0.0, 0.0, 10e-3])


def _eye(**kw: object) -> EyeModel:
    return EyeModel.from_parameters(EyeParameters(**kw), eye_position_m=APEX_M)


def test_axial_ray_hits_cornea_then_posterior_pole_with_fermat_path() -> None:
    eye = _eye(medium="gel", medium_index=1.384)
    p = eye.parameters
    tr = eye.trace(np.array([[0.0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]]))
    assert tr.kind[0, :3].tolist() == [SURFACE_CORNEA_OUTER, SURFACE_CORNEA_INNER,
                                       SURFACE_CAPSULE]
    z_pole = APEX_M[2] + p.capsule_equator_depth_m + 0.5 * p.capsule_thickness_m
    np.testing.assert_allclose(tr.point_m[0, :3, 2],
                               [APEX_M[2], APEX_M[2] + p.cornea_thickness_m, z_pole])
    # Optical path: air, cornea, gel (paper Eq. 1 segment by segment).
    expected = APEX_M[2] + p.cornea_index * p.cornea_thickness_m + 1.384 * (
        z_pole - APEX_M[2] - p.cornea_thickness_m)
    assert tr.optical_path_m[0, 2] == pytest.approx(expected, rel=1e-12)
    assert tr.n_before[0, 2] == 1.384
    # Fresnel losses were paid at the two cornea surfaces.
    r1 = ((1.45 - 1.0) / 2.45) ** 2
    r2 = ((1.45 - 1.384) / (1.45 + 1.384)) ** 2
    assert tr.transmission[0, 2] == pytest.approx((1 - r1) * (1 - r2))


def test_off_axis_ray_refracts_like_a_2d_snell_construction() -> None:
    eye = _eye()
    p = eye.parameters
    x0 = 2.0e-3
    tr = eye.trace(np.array([[x0, 0.0, 0.0]]), np.array([[0.0, 0.0, 1.0]]))
    # Independent 2-D construction with angles (paper Eq. 2).
    r_o = p.cornea_outer_radius_m
    phi1 = np.arcsin(x0 / r_o)  # incidence at the outer surface
    phi1t = np.arcsin(np.sin(phi1) / p.cornea_index)
    gamma1 = phi1 - phi1t  # ray angle from +z after the outer surface (towards the axis)
    d_expected = np.array([-np.sin(gamma1), 0.0, np.cos(gamma1)])
    np.testing.assert_allclose(tr.direction_before[0, 1], d_expected, atol=1e-12)
    z_hit = APEX_M[2] + r_o - np.sqrt(r_o**2 - x0**2)
    np.testing.assert_allclose(tr.point_m[0, 0], [x0, 0.0, z_hit], atol=1e-12)


def test_iris_blocks_rays_outside_the_pupil() -> None:
    eye = _eye()
    x = np.linspace(3.6e-3, 5.2e-3, 9)
    o = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    tr = eye.trace(o, np.tile([0.0, 0.0, 1.0], (x.size, 1)))
    assert np.all(tr.kind[:, 2] == SURFACE_IRIS)
    assert np.all(tr.kind[:, 3:] == 0)  # opaque: nothing after the iris


def test_posterior_capsule_points_lie_on_the_capsule_at_the_requested_spacing() -> None:
    eye = EyeModel.from_parameters(eye_position_m=APEX_M, eye_rotation_rad=(0.05, -0.1, 0.2))
    pts = eye.posterior_capsule_points(50e-6)
    assert np.max(np.abs(eye.capsule.implicit(pts))) < 1e-12
    nn = cKDTree(pts).query(pts, k=2)[0][:, 1]
    assert np.median(nn) == pytest.approx(50e-6, rel=0.05)
    # Posterior half plus the band up to the iris back face, nothing in front of it.
    depth = (pts - eye.apex_m) @ eye.axis
    assert depth.min() >= eye.parameters.iris_back_depth_m - 1e-12
    assert depth.max() == pytest.approx(eye.parameters.capsule_equator_depth_m
                                        + 0.5 * eye.parameters.capsule_thickness_m, abs=1e-9)
    coarse = eye.posterior_capsule_points(100e-6)
    assert pts.shape[0] / coarse.shape[0] == pytest.approx(4.0, rel=0.05)


def test_translated_and_rotated_eye_moves_everything() -> None:
    eye = _eye()
    off = np.array([1e-3, -2e-3, 0.5e-3])
    moved = eye.translated(off)
    np.testing.assert_allclose(moved.posterior_capsule_points(200e-6),
                               eye.posterior_capsule_points(200e-6) + off, atol=1e-15)
    np.testing.assert_allclose(moved.pupil_center_m, eye.pupil_center_m + off)
    tilted = EyeModel.from_parameters(eye_position_m=APEX_M, eye_rotation_rad=(0.2, 0.0, 0.0))
    tr = tilted.trace(tilted.apex_m[None] - tilted.axis[None] * 1e-3, tilted.axis[None])
    pole = tilted.capsule.center_m + tilted.axis * tilted.capsule.radii_m[2]
    k = tr.first(SURFACE_CAPSULE)[0]
    np.testing.assert_allclose(tr.point_m[0, k], pole, atol=1e-12)


def test_index_at_each_material() -> None:
    eye = _eye(medium="bss", medium_index=1.3345, residual_lens_thickness_m=200e-6)
    p = eye.parameters
    z_post = p.capsule_equator_depth_m + 0.5 * p.capsule_thickness_m
    pts = APEX_M + np.array([[0, 0, -1e-3], [0, 0, 0.4e-3], [0, 0, 2e-3],
                             [0, 0, z_post - 100e-6], [0, 0, z_post - 300e-6]])
    np.testing.assert_allclose(eye.index_at(pts), [1.0, 1.45, 1.3345, 1.40, 1.3345])


def test_residual_lens_layer_is_crossed_before_the_capsule() -> None:
    eye = _eye(kind="pig", medium="gel", medium_index=1.384, residual_lens_thickness_m=150e-6)
    p = eye.parameters
    z_post = APEX_M[2] + p.capsule_equator_depth_m + 0.5 * p.capsule_thickness_m
    tr = eye.trace(np.array([[0.0, 0.0, z_post - 1e-3]]), np.array([[0.0, 0.0, 1.0]]))
    assert tr.kind[0, :2].tolist() == [SURFACE_RESIDUAL_LENS, SURFACE_CAPSULE]
    assert tr.n_before[0, 1] == 1.40
    opt = tr.optical_path_m[0, 1] - tr.optical_path_m[0, 0]
    assert opt == pytest.approx(1.40 * 150e-6, rel=1e-9)


def test_from_scenario_matches_the_scenario() -> None:
    for kind in ("phantom", "pig"):
        s = scenario_from_dict({"eye": {"kind": kind}})
        eye = EyeModel.from_scenario(s)
        np.testing.assert_allclose(eye.apex_m, s.eye.eye_position_m)
        np.testing.assert_allclose(eye.oct_from_eye, s.eye.true_oct_from_eye())
        assert eye.medium_index == s.eye.medium_index
        np.testing.assert_allclose(eye.capsule.radii_m, s.eye.capsule_radii_m)
    assert EyeModel.from_scenario(load_scenario()).parameters == EyeParameters()


@pytest.mark.parametrize(("field", "value"), [
    ("capsule_thickness_m", -1.0), ("cornea_index", 0.9), ("medium_index", float("nan")),
    ("limbus_diameter_m", 20e-3), ("kind", "dog"), ("residual_lens_thickness_m", 5e-3),
    ("capsule_equator_depth_m", 3.5e-3),
])
def test_parameters_are_validated(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(EyeParameters(), **{field: value})


def test_bad_rays_and_poses_are_rejected() -> None:
    eye = _eye()
    with pytest.raises(ValueError, match="origins_m"):
        eye.trace(np.zeros((2, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="directions"):
        eye.trace(np.zeros((1, 3)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="eye_position_m"):
        EyeModel.from_parameters(eye_position_m=(0.0, np.nan, 0.0))
    with pytest.raises(ValueError, match="spacing_m"):
        eye.posterior_capsule_points(0.0)
