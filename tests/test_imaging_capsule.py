"""Capsule ellipsoid fit with the pupil prior and its intraocular update (paper Sec. IV-V).

Known answers: points sampled on a known (tilted, non-default) ellipsoid with
noise. Measured (seeds below): full surface -> radii within ~1 um; a 38 deg
cap seen through the pupil with the prior -> equatorial error ~50 um; after
adding 60 equatorial points -> ~6 um.
"""

from __future__ import annotations

import numpy as np
import pytest

from capsule_actors.geometry import Ellipsoid, transform_from_euler
from capsule_actors.imaging.capsule_model import (
    CapsulePrior,
    estimate_pupil,
    fit_capsule_ellipsoid,
    update_capsule_fit,
)

ROT = transform_from_euler([0.1, -0.15, 0.3], [0, 0, 0])[:3, :3]
TRUE = Ellipsoid(np.array([0.5e-3, -0.3e-3, 16e-3]), np.array([4.0e-3, 4.1e-3, 2.75e-3]), ROT)
AXIS = ROT[:, 2]


def _surface(rng, n, polar_lo_rad, polar_hi_rad, noise_m):
    th = np.arccos(rng.uniform(np.cos(polar_hi_rad), np.cos(polar_lo_rad), n))
    ph = rng.uniform(0, 2 * np.pi, n)
    return TRUE.surface_point(th, ph) + rng.normal(0, noise_m, (n, 3))


def _equator_truth():
    th = np.linspace(np.deg2rad(75), np.deg2rad(105), 30)
    ph = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    tt, pp = np.meshgrid(th, ph)
    return TRUE.surface_point(tt.ravel(), pp.ravel())


def _rms(e: Ellipsoid, pts: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e.signed_distance(pts) ** 2)))


def test_full_surface_recovers_known_ellipsoid() -> None:
    rng = np.random.default_rng(0)
    pts = _surface(rng, 2000, 0.0, np.pi, 10e-6)
    fit = fit_capsule_ellipsoid(pts)
    assert fit.ok, fit.reason
    assert np.allclose(np.sort(fit.ellipsoid.radii_m), np.sort(TRUE.radii_m), atol=5e-6)
    assert np.linalg.norm(fit.ellipsoid.center_m - TRUE.center_m) < 5e-6
    assert 8e-6 < fit.residual_rms_m < 12e-6  # the 10 um noise, not less
    assert _rms(fit.ellipsoid, TRUE.surface_point(*np.meshgrid(np.linspace(0, 3, 20),
                                                               np.linspace(0, 6, 20)))) < 3e-6


def test_cap_with_pupil_prior_is_sane_and_update_fixes_the_equator() -> None:
    rng = np.random.default_rng(1)
    cap = _surface(rng, 1500, 0.0, np.deg2rad(38), 10e-6)  # posterior pole region
    pupil_center = TRUE.center_m - 2.5e-3 * AXIS
    fit = fit_capsule_ellipsoid(cap, pupil_center, AXIS, CapsulePrior())
    assert fit.ok, fit.reason
    r = fit.ellipsoid.radii_m
    assert np.all(np.abs(r[:2] - 4.05e-3) < 0.3e-3), r
    assert abs(r[2] - 2.75e-3) < 0.3e-3
    assert abs(fit.ellipsoid.rotation[:, 2] @ AXIS) > np.cos(np.deg2rad(3))
    eq = _equator_truth()
    before = _rms(fit.ellipsoid, eq)
    equatorial = _surface(rng, 60, np.deg2rad(70), np.deg2rad(110), 20e-6)
    upd = update_capsule_fit(fit, equatorial)
    assert upd.ok, upd.reason
    after = _rms(upd.ellipsoid, eq)
    assert after < 0.5 * before, f"equatorial error {before * 1e6:.0f} -> {after * 1e6:.0f} um"
    assert after < 20e-6
    assert upd.points_m.shape[0] == 1560
    assert upd.n_points >= 1550  # a 4-sigma outlier rejection may drop one or two


def test_unconstrained_fit_of_a_flat_patch_is_refused() -> None:
    rng = np.random.default_rng(2)
    flat = np.column_stack([rng.uniform(-1e-3, 1e-3, (200, 2)), np.zeros(200)])
    res = fit_capsule_ellipsoid(flat)
    assert not res.ok
    assert "coplanar" in res.reason


def test_degenerate_inputs() -> None:
    assert not fit_capsule_ellipsoid(np.zeros((5, 3))).ok
    line = np.column_stack([np.linspace(0, 1e-3, 50), np.zeros(50), np.zeros(50)])
    res = fit_capsule_ellipsoid(line, prior=CapsulePrior())
    assert not res.ok
    assert "collinear" in res.reason
    bad = np.ones((20, 3))
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="points_m"):
        fit_capsule_ellipsoid(bad)
    with pytest.raises(ValueError, match="pupil_axis"):
        fit_capsule_ellipsoid(np.random.default_rng(0).normal(size=(20, 3)),
                              pupil_axis=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="equatorial_sigma_m"):
        CapsulePrior(equatorial_sigma_m=0.0)


def test_pupil_from_iris_annulus() -> None:
    rng = np.random.default_rng(3)
    centre = np.array([0.4e-3, -0.2e-3, 13.6e-3])
    rot = transform_from_euler(np.deg2rad([6.0, -4.0, 0.0]), [0, 0, 0])[:3, :3]
    rad = rng.uniform(3.0e-3, 5.5e-3, 4000)
    ang = rng.uniform(0, 2 * np.pi, 4000)
    local = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), rng.normal(0, 3e-6, 4000)])
    iris = centre + local @ rot.T
    inside = centre + np.array([0.2e-3, 0.1e-3, 4e-3])
    pupil = estimate_pupil(iris, inside[None, :])
    assert pupil.ok, pupil.reason
    assert np.linalg.norm(pupil.center_m - centre) < 30e-6
    assert pupil.axis @ rot[:, 2] > np.cos(np.deg2rad(0.2))
    assert abs(pupil.radius_m - 3.0e-3) < 30e-6
    assert not estimate_pupil(iris[:10], inside[None, :]).ok
