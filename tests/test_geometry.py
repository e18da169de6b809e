from __future__ import annotations

import numpy as np
import pytest

from capsule_actors.geometry import (
    Ellipsoid,
    apply_transform,
    invert_transform,
    transform_from_euler,
)


def _capsule() -> Ellipsoid:
    rot = transform_from_euler([0.1, -0.2, 0.3], [0, 0, 0])[:3, :3]
    return Ellipsoid(np.array([1e-3, -2e-3, 6e-3]), np.array([4e-3, 4.2e-3, 2.75e-3]), rot)


def test_transform_inverse_round_trip() -> None:
    t = transform_from_euler([0.3, -0.5, 1.1], [0.01, -0.02, 0.005])
    p = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_allclose(apply_transform(invert_transform(t), apply_transform(t, p)), p,
                               atol=1e-12)


def test_surface_points_are_on_surface_and_normals_unit() -> None:
    e = _capsule()
    pts = e.surface_point(np.linspace(0.1, 3.0, 20), np.linspace(0, 6, 20))
    np.testing.assert_allclose(e.implicit(pts), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(e.normal(pts), axis=-1), 1.0)


def test_ray_intersection_hits_surface() -> None:
    e = _capsule()
    o = e.center_m + np.array([0.0, 0.0, -0.02])
    d = np.array([0.05, 0.02, 1.0])
    t0, t1 = e.ray_intersect(o, d)
    assert t0 < t1
    for t in (t0, t1):
        assert abs(e.implicit(o + t * d)) < 1e-9
    miss0, _ = e.ray_intersect(o + np.array([0.05, 0, 0]), np.array([0, 0, 1.0]))
    assert np.isnan(miss0)


def test_closest_point_and_distance_agree() -> None:
    e = _capsule()
    rng = np.random.default_rng(1)
    surf = e.surface_point(rng.uniform(0, np.pi, 200), rng.uniform(0, 2 * np.pi, 200))
    offset = rng.uniform(-5e-4, 1e-3, 200)
    pts = surf + e.normal(surf) * offset[:, None]
    cp = e.closest_point(pts)
    np.testing.assert_allclose(e.implicit(cp), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(pts - cp, axis=-1), np.abs(offset), atol=1e-9)
    np.testing.assert_allclose(e.signed_distance(pts), offset, atol=1e-9)


def test_bad_ellipsoid_rejected() -> None:
    with pytest.raises(ValueError, match="radii_m"):
        Ellipsoid(np.zeros(3), np.array([1.0, -1.0, 1.0]))
