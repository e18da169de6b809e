"""Shared geometry: rigid transforms and the ellipsoid used for the capsule.

Pure numpy. Points are ``(..., 3)`` arrays in metres; a transform named
``a_from_b`` is a 4x4 matrix mapping homogeneous points in frame ``b`` to
frame ``a``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation


def fiber_face(tip_m: ArrayLike, axis: ArrayLike, fiber_offset_m: float) -> NDArray[np.float64]:
    """The fibre face ``tip + fiber_offset_m * axis``: the fibre end sits ``d_tip`` along
    the shaft from the tooltip forward kinematics reports (paper Sec. IV-C).
    ``tip_m`` and ``axis`` (unit) are (..., 3) in one frame."""
    return np.asarray(tip_m, dtype=np.float64) + fiber_offset_m * np.asarray(axis, dtype=np.float64)


def make_transform(rotation: ArrayLike, translation_m: ArrayLike) -> NDArray[np.float64]:
    """4x4 homogeneous transform from a 3x3 rotation and a translation (m)."""
    r = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation_m, dtype=np.float64)
    if r.shape != (3, 3):
        raise ValueError(f"rotation: expected (3, 3), got {r.shape}")
    if t.shape != (3,):
        raise ValueError(f"translation_m: expected (3,), got {t.shape}")
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = t
    return out


def transform_from_euler(
    euler_xyz_rad: ArrayLike, translation_m: ArrayLike
) -> NDArray[np.float64]:
    """Transform from extrinsic x-y-z Euler angles (rad) and a translation (m)."""
    rot = Rotation.from_euler("xyz", np.asarray(euler_xyz_rad, dtype=np.float64)).as_matrix()
    return make_transform(rot, translation_m)


def invert_transform(a_from_b: ArrayLike) -> NDArray[np.float64]:
    t = np.asarray(a_from_b, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"a_from_b: expected (4, 4), got {t.shape}")
    r = t[:3, :3]
    return make_transform(r.T, -r.T @ t[:3, 3])


def apply_transform(a_from_b: ArrayLike, points_m: ArrayLike) -> NDArray[np.float64]:
    """Map points ``(..., 3)`` from frame b to frame a."""
    t = np.asarray(a_from_b, dtype=np.float64)
    p = np.asarray(points_m, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ValueError(f"points_m: expected (..., 3), got {p.shape}")
    return p @ t[:3, :3].T + t[:3, 3]


def apply_rotation(a_from_b: ArrayLike, vectors: ArrayLike) -> NDArray[np.float64]:
    """Rotate direction vectors ``(..., 3)`` from frame b to frame a."""
    t = np.asarray(a_from_b, dtype=np.float64)
    return np.asarray(vectors, dtype=np.float64) @ t[:3, :3].T


@dataclass(frozen=True)
class Ellipsoid:
    """An ellipsoid ``|R^T (x - c) / r|^2 = 1``.

    ``center_m`` (3,), ``radii_m`` (3,) > 0, ``rotation`` (3, 3): columns are
    the principal axes in the containing frame.
    """

    center_m: NDArray[np.float64]
    radii_m: NDArray[np.float64]
    rotation: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        c = np.asarray(self.center_m, dtype=np.float64)
        r = np.asarray(self.radii_m, dtype=np.float64)
        rot = np.asarray(self.rotation, dtype=np.float64)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"center_m: expected finite (3,), got {c}")
        if r.shape != (3,) or not np.all(np.isfinite(r)) or not np.all(r > 0):
            raise ValueError(f"radii_m: expected three positive radii, got {r}")
        if rot.shape != (3, 3) or not np.allclose(rot.T @ rot, np.eye(3), atol=1e-8):
            raise ValueError("rotation: expected a 3x3 rotation matrix")
        object.__setattr__(self, "center_m", c)
        object.__setattr__(self, "radii_m", r)
        object.__setattr__(self, "rotation", rot)

    def to_local(self, points_m: ArrayLike) -> NDArray[np.float64]:
        """Points in the ellipsoid's principal frame (centre at the origin)."""
        p = np.asarray(points_m, dtype=np.float64)
        return (p - self.center_m) @ self.rotation

    def from_local(self, local_m: ArrayLike) -> NDArray[np.float64]:
        return np.asarray(local_m, dtype=np.float64) @ self.rotation.T + self.center_m

    def implicit(self, points_m: ArrayLike) -> NDArray[np.float64]:
        """``|u|^2 - 1`` with ``u`` the scaled local point: < 0 inside, 0 on the surface."""
        u = self.to_local(points_m) / self.radii_m
        return np.sum(u * u, axis=-1) - 1.0

    def normal(self, points_m: ArrayLike) -> NDArray[np.float64]:
        """Outward unit normal of the level set through each point."""
        g_local = self.to_local(points_m) / (self.radii_m**2)
        g = g_local @ self.rotation.T
        return g / np.linalg.norm(g, axis=-1, keepdims=True)

    def surface_point(self, polar_rad: ArrayLike, azimuth_rad: ArrayLike) -> NDArray[np.float64]:
        """Point on the surface at local spherical angles (polar from +local z)."""
        th = np.asarray(polar_rad, dtype=np.float64)
        ph = np.asarray(azimuth_rad, dtype=np.float64)
        local = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=-1)
        return self.from_local(local * self.radii_m)

    def ray_intersect(
        self, origins_m: ArrayLike, directions: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Distances along rays to the entry and exit points (NaN where missed).

        ``directions`` need not be unit; distances are in units of
        ``|direction|``. Returns ``(t_near, t_far)``; either may be negative
        (behind the origin).
        """
        o = self.to_local(origins_m) / self.radii_m
        d = (np.asarray(directions, dtype=np.float64) @ self.rotation) / self.radii_m
        a = np.sum(d * d, axis=-1)
        b = 2.0 * np.sum(o * d, axis=-1)
        c = np.sum(o * o, axis=-1) - 1.0
        disc = b * b - 4.0 * a * c
        with np.errstate(invalid="ignore"):
            root = np.sqrt(np.where(disc >= 0, disc, np.nan))
        return (-b - root) / (2.0 * a), (-b + root) / (2.0 * a)

    def signed_distance(self, points_m: ArrayLike) -> NDArray[np.float64]:
        """Exact signed Euclidean distance to the surface (m): positive outside."""
        p = np.asarray(points_m, dtype=np.float64)
        d = np.linalg.norm(p - self.closest_point(p), axis=-1)
        return np.where(self.implicit(p) < 0, -d, d)

    def closest_point(self, points_m: ArrayLike, iterations: int = 30) -> NDArray[np.float64]:
        """Closest surface point to each point (Newton on the Lagrange condition)."""
        if iterations < 1 or iterations > 200:
            raise ValueError(f"iterations: expected 1..200, got {iterations}")
        y = self.to_local(points_m)
        r2 = self.radii_m**2
        # Solve sum(r_i^2 y_i^2 / (t + r_i^2)^2) = 1 for t >= -min(r^2).
        t = np.zeros(y.shape[:-1])
        t += (np.linalg.norm(y, axis=-1) - np.min(self.radii_m)) * np.min(self.radii_m)
        for _ in range(iterations):
            den = t[..., None] + r2
            g = np.sum(r2 * y * y / den**2, axis=-1) - 1.0
            dg = -2.0 * np.sum(r2 * y * y / den**3, axis=-1)
            step = g / np.where(dg != 0, dg, -1.0)
            t = np.maximum(t - step, -np.min(r2) * (1 - 1e-12))
        x_local = r2 * y / (t[..., None] + r2)
        return self.from_local(x_local)
