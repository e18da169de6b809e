"""Ray-optics helpers: vector Snell, Fresnel, OCT profiles, roll-off."""

from __future__ import annotations

import numpy as np
import pytest
from capsule_actors.drivers.sim.optics import (
    FWHM_PER_SIGMA,
    fresnel_reflectance,
    layer_profile,
    refract,
    rolloff_factor,
    sphere_intersect,
)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_vector_snell_obeys_scalar_snell_and_stays_in_plane() -> None:
    rng = np.random.default_rng(3)
    d = _unit(rng.normal(size=(200, 3)) + [0, 0, 3.0])
    n = _unit(rng.normal(size=(200, 3)) * 0.3 + [0, 0, -1.0])
    n1, n2 = 1.0, 1.45
    out, tir = refract(d, n, n1, n2)
    assert not tir.any()
    sin_i = np.linalg.norm(np.cross(d, n), axis=1)
    sin_t = np.linalg.norm(np.cross(out, n), axis=1)
    np.testing.assert_allclose(n1 * sin_i, n2 * sin_t, atol=1e-12)
    # Incident ray, normal and refracted ray are coplanar.
    np.testing.assert_allclose(np.sum(np.cross(d, n) * out, axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0)
    # The ray keeps going forward through the interface.
    assert np.all(np.sum(out * d, axis=1) > 0)


def test_refract_ignores_normal_orientation_and_flags_total_internal_reflection() -> None:
    d = _unit(np.array([[np.sin(0.5), 0.0, np.cos(0.5)], [np.sin(1.2), 0.0, np.cos(1.2)]]))
    n = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    a, _ = refract(d, n, 1.45, 1.0)
    b, tir = refract(d, -n, 1.45, 1.0)
    np.testing.assert_allclose(a[0], b[0])
    # Critical angle asin(1/1.45) = 0.761 rad: 0.5 passes, 1.2 is reflected.
    assert tir.tolist() == [False, True]
    assert np.all(np.isnan(b[1]))


def test_refract_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="directions"):
        refract(np.zeros((2, 2)), np.zeros((2, 2)), 1.0, 1.3)
    with pytest.raises(ValueError, match="normals"):
        refract(np.ones((2, 3)), np.ones((3, 3)), 1.0, 1.3)
    with pytest.raises(ValueError, match="n1"):
        refract(np.ones((1, 3)), np.ones((1, 3)), 0.5, 1.3)


def test_fresnel_normal_incidence_brewster_and_tir() -> None:
    n1, n2 = 1.0, 1.45
    assert fresnel_reflectance(1.0, n1, n2) == pytest.approx(((n2 - n1) / (n2 + n1)) ** 2)
    # At Brewster's angle Rp = 0, so the unpolarised R is Rs / 2.
    th = np.arctan(n2 / n1)
    tt = np.arcsin(np.sin(th) / n2)
    rs = ((np.cos(th) - n2 * np.cos(tt)) / (np.cos(th) + n2 * np.cos(tt))) ** 2
    assert fresnel_reflectance(np.cos(th), n1, n2) == pytest.approx(rs / 2, rel=1e-9)
    assert fresnel_reflectance(np.cos(1.2), 1.45, 1.0) == 1.0


def test_layer_profile_moves_continuously_with_its_edge() -> None:
    z = np.arange(200) * 9.4e-6
    sigma = 9.2e-6 / FWHM_PER_SIGMA
    base = layer_profile(z, 0.5e-3, sigma, 100e-6, 1.0)
    for shift in (0.3e-6, 2.7e-6, 4.7e-6):
        moved = layer_profile(z + shift, 0.5e-3 + shift, sigma, 100e-6, 1.0)
        np.testing.assert_allclose(moved, base, rtol=1e-9, atol=1e-15)
    # Far below the edge the profile is the pure exponential decay.
    deep = z > 0.6e-3
    np.testing.assert_allclose(base[deep], np.exp(-(z[deep] - 0.5e-3) / 100e-6) *
                               np.exp(0.5 * (sigma / 100e-6) ** 2), rtol=1e-9)
    fast = layer_profile(z.astype(np.float32), np.float32(0.5e-3), np.float32(sigma),
                         np.float32(100e-6), np.float32(1.0), fast=True)
    np.testing.assert_allclose(fast, base, rtol=1e-4, atol=1e-6)


def test_thin_layer_ends() -> None:
    z = np.arange(400) * 2e-6
    prof = layer_profile(z, 0.2e-3, 2e-6, 1.0, 100e-6)  # no decay, 100 um thick
    # exp(-50 um / 1 m) inside the layer.
    assert prof[np.argmin(abs(z - 0.25e-3))] == pytest.approx(np.exp(-50e-6), rel=1e-6)
    assert prof[np.argmin(abs(z - 0.35e-3))] < 1e-9


def test_rolloff_is_minus_6_db_at_rolloff_depth() -> None:
    assert 10 * np.log10(rolloff_factor(4e-3, 4e-3)) == pytest.approx(-6.0)
    assert rolloff_factor(0.0, 4e-3) == 1.0
    with pytest.raises(ValueError, match="rolloff_m"):
        rolloff_factor(1e-3, 0.0)


def test_sphere_intersection_distances() -> None:
    o = np.array([[0.0, 0.0, -5.0]])
    d = np.array([[0.0, 0.0, 1.0]])
    t0, t1 = sphere_intersect(o, d, np.zeros(3), 2.0)
    assert (t0[0], t1[0]) == pytest.approx((3.0, 7.0))
