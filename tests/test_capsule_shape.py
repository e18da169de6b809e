"""The lens-shaped capsule surface: profile, ray hits, normals, distances (capsule_shape.py).

Every answer is checked against an independent brute force: dense sampling
along rays, finite differences, dense meridional sampling.
"""

from __future__ import annotations

import numpy as np
import pytest
from capsule_actors.drivers.sim.capsule_shape import LensCapsule, conic_sag, solve_face
from scipy.spatial.transform import Rotation

A_M, TP_M, TA_M, RP_M, RA_M, RIM_M = 5e-3, 4.13e-3, 2.87e-3, 5.5e-3, 8e-3, 1e-3


def _lens(rotated: bool = True) -> LensCapsule:
    rot = Rotation.from_euler("xyz", [0.03, -0.05, 0.2]).as_matrix() if rotated else np.eye(3)
    return LensCapsule(np.array([0.4e-3, -0.3e-3, 16.8e-3]), rot, A_M, TP_M, TA_M, RP_M, RA_M,
                       RIM_M)


def _surface_points(lens: LensCapsule, n: int, rng: np.random.Generator) -> np.ndarray:
    rho, z = lens.meridian()
    k = rng.integers(0, rho.size, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    local = np.column_stack([rho[k] * np.cos(phi), rho[k] * np.sin(phi), z[k]])
    return lens.from_local(local)


def test_faces_are_tangent_to_the_rim_and_the_equator_is_where_the_keys_say() -> None:
    lens = _lens(rotated=False)
    rho, z = lens.meridian()
    # Largest radius a, in the equatorial plane; poles at +t_p and -t_a.
    assert rho.max() == pytest.approx(A_M, abs=1e-9)
    assert abs(z[np.argmax(rho)]) < 2e-6
    assert z.max() == pytest.approx(TP_M, abs=1e-15)
    assert z.min() == pytest.approx(-TA_M, abs=1e-15)
    for q, rho_t, h, rad in ((lens.posterior_conic, lens.posterior_tangent_rho_m, TP_M, RP_M),
                             (lens.anterior_conic, lens.anterior_tangent_rho_m, TA_M, RA_M)):
        # The conic point at rho_t lies on the rim circle, with the same slope (C1 join).
        z_t = h - conic_sag(np.array(rho_t), rad, q)
        centre = np.array([A_M - RIM_M, 0.0])
        assert np.hypot(rho_t - centre[0], z_t) == pytest.approx(RIM_M, abs=1e-9)
        eps = 1e-9
        slope_conic = (conic_sag(np.array(rho_t + eps), rad, q)
                       - conic_sag(np.array(rho_t - eps), rad, q)) / (2 * eps)
        slope_rim = (rho_t - centre[0]) / z_t  # -dz/drho of the circle
        assert slope_conic == pytest.approx(slope_rim, rel=1e-5)
    # The posterior face is steeper at the pole than the spheroid with the same
    # pole and equator (apex radius a^2 / t_p = 6.05 mm > 5.5 mm) yet reaches it.
    assert RP_M < A_M**2 / TP_M
    # The profile is convex: every meridional vertex turns the same way.
    pts = np.column_stack([rho, z])
    e1, e2 = np.diff(pts, axis=0)[:-1], np.diff(pts, axis=0)[1:]
    cross = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    assert np.all(cross <= 1e-18)


def test_solve_face_rejects_radii_that_cannot_reach_the_equator() -> None:
    with pytest.raises(ValueError, match="too small"):
        solve_face(0.5e-3, TA_M, A_M, RIM_M)
    with pytest.raises(ValueError, match="too large"):
        solve_face(10e-3, TP_M, A_M, RIM_M)
    with pytest.raises(ValueError, match="rounding_m"):
        solve_face(RP_M, TP_M, A_M, 4.5e-3)
    with pytest.raises(ValueError, match="posterior_radius_m"):
        LensCapsule(np.zeros(3), np.eye(3), A_M, TP_M, TA_M, 10e-3, RA_M, RIM_M)


def test_ray_hits_match_a_brute_force_scan_along_each_ray() -> None:
    lens = _lens()
    rng = np.random.default_rng(3)
    n = 300
    targets = lens.from_local(rng.uniform(-1, 1, (n, 3)) * [6e-3, 6e-3, 5e-3])
    origins = lens.center_m + rng.normal(size=(n, 3)) * 12e-3
    dirs = targets - origins
    dirs *= rng.uniform(0.5, 2.0, (n, 1))  # not unit: distances in units of |d|
    t_near, t_far = lens.ray_intersect(origins, dirs)
    ts = np.linspace(-3.0, 3.0, 60001)  # step 1e-4 |d|: ~2 um along these rays
    step = ts[1] - ts[0]
    n_hit = 0
    for i in range(n):
        inside = lens.implicit(origins[i] + ts[:, None] * dirs[i]) < 0
        if not inside.any():
            assert np.isnan(t_near[i]) or (t_far[i] - t_near[i]) < 2 * step
            continue
        n_hit += 1
        k = np.flatnonzero(inside)
        assert t_near[i] == pytest.approx(ts[k[0]], abs=step)
        assert t_far[i] == pytest.approx(ts[k[-1]], abs=step)
    assert n_hit > 100
    hit = np.isfinite(t_near)
    for t in (t_near, t_far):
        p = origins[hit] + t[hit, None] * dirs[hit]
        assert np.max(np.abs(lens.signed_distance(p))) < 1e-9


def test_rays_along_the_axis_from_inside_and_grazing_the_rim() -> None:
    lens = _lens(rotated=False)
    axis = np.array([0.0, 0.0, 1.0])
    o = lens.center_m[None, :] + [[0.0, 0.0, 0.0]]
    t_near, t_far = lens.ray_intersect(o, axis[None])
    assert t_far[0] == pytest.approx(TP_M, abs=1e-12)
    assert t_near[0] == pytest.approx(-TA_M, abs=1e-12)
    # A ray in the equatorial plane just inside / outside the rim.
    side = np.array([[0.0, 1.0, 0.0]])
    for x, hits in ((A_M - 1e-6, True), (A_M + 1e-6, False)):
        start = lens.center_m + [x, -8e-3, 0.0]
        tn, tf = lens.ray_intersect(start[None], side)
        assert np.isfinite(tn[0]) == hits
        if hits:  # chord of a 1 mm rim at 1 um depth: 2 sqrt(2 r h) ... of the full circle
            assert tf[0] - tn[0] == pytest.approx(2 * np.sqrt(A_M**2 - x**2), rel=1e-3)


def test_normals_match_finite_differences_of_the_level_function() -> None:
    lens = _lens()
    rng = np.random.default_rng(5)
    pts = _surface_points(lens, 2000, rng)
    loc = lens.to_local(pts)
    # The level function has a crease at z = 0 and is singular at the rim's
    # outermost point; stay 50 um away (the rim is then 1.25 um inside rho = a).
    pts = pts[np.abs(loc[:, 2]) > 50e-6]
    h = 1e-10
    grad = np.stack([(lens.implicit(pts + h * e) - lens.implicit(pts - h * e)) / (2 * h)
                     for e in np.eye(3)], axis=1)
    grad /= np.linalg.norm(grad, axis=1, keepdims=True)
    n = lens.normal(pts)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    angle = np.arccos(np.clip(np.sum(n * grad, axis=1), -1, 1))
    assert np.max(angle) < 1e-5
    # Outward: a small step along the normal leaves the bag.
    assert np.all(lens.implicit(pts + 1e-6 * n) > 0)
    assert np.all(lens.implicit(pts - 1e-6 * n) < 0)


def test_signed_distance_is_accurate_near_the_surface() -> None:
    lens = _lens()
    rng = np.random.default_rng(7)
    q = _surface_points(lens, 3000, rng)
    n = lens.normal(q)
    delta = rng.uniform(-300e-6, 300e-6, q.shape[0])  # well inside the 1 mm rim radius
    p = q + delta[:, None] * n
    sd = lens.signed_distance(p)
    np.testing.assert_allclose(sd, delta, atol=1e-9)  # far below the 1 um requirement
    # The foot point is tangentially good to ~delta x (segment angle) ~ 0.2 um:
    # within the 1 um requirement; the distance itself is second-order exact.
    np.testing.assert_allclose(lens.closest_point(p), q, atol=0.5e-6)
    # Sign agrees with the inside test everywhere (random points in the box).
    box = lens.from_local(rng.uniform(-1, 1, (5000, 3)) * [6e-3, 6e-3, 5e-3])
    assert np.array_equal(lens.signed_distance(box) < 0, lens.implicit(box) < 0)
    # Brute force against dense surface samples for points off the surface.
    far = box[:200]
    dense = _surface_points(lens, 400_000, np.random.default_rng(1))
    brute = np.min(np.linalg.norm(far[:, None, :] - dense[None, ::4, :], axis=2), axis=1)
    assert np.all(np.abs(lens.signed_distance(far)) <= brute + 1e-9)
    assert np.median(brute - np.abs(lens.signed_distance(far))) < 40e-6  # sample spacing


def test_shrunk_translated_and_deterministic() -> None:
    lens = _lens()
    inner = lens.shrunk(150e-6)
    pole_gap = np.linalg.norm(lens.posterior_pole_m - inner.posterior_pole_m)
    assert pole_gap == pytest.approx(150e-6, abs=1e-12)
    moved = lens.translated([1e-3, 0.0, 0.0])
    o = np.array([[0.0, 0.0, 0.0], [1e-3, 1e-3, 0.0]])
    d = np.array([[0.0, 0.0, 1.0], [0.05, 0.0, 1.0]])
    tn0, tf0 = lens.ray_intersect(o, d)
    tn1, tf1 = moved.ray_intersect(o + [1e-3, 0.0, 0.0], d)
    np.testing.assert_allclose(tn1, tn0, atol=1e-12)
    np.testing.assert_allclose(tf1, tf0, atol=1e-12)
    again = _lens().ray_intersect(o, d)
    assert again[0].tobytes() == tn0.tobytes()
    assert again[1].tobytes() == tf0.tobytes()
    # Any leading shape, like Ellipsoid.ray_intersect: a grid of rays.
    grid_o = np.broadcast_to(o[:, None, :], (2, 3, 3))
    tn_g, tf_g = lens.ray_intersect(grid_o, d[:, None, :])
    assert tn_g.shape == (2, 3)
    np.testing.assert_array_equal(tn_g[:, 0], tn0)
    np.testing.assert_array_equal(tf_g[:, 2], tf0)
