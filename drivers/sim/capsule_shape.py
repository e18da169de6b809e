"""A lens-shaped (non-ellipsoidal) capsular bag: two conics of revolution and a rounded equator.

Real capsular bags are not ellipsoids: the posterior surface is steeper than
the anterior one, the equator is a rim of small radius of curvature, and each
face has its own asphericity. :class:`LensCapsule` models the bag as a convex
surface of revolution about its local ``+z`` (the eye axis, pointing
posteriorly), with the origin on the axis in the equatorial plane. Its
meridional profile (``rho`` = distance from the axis, ``z`` along the axis):

* posterior face: a conic of apex radius ``R_p`` and conic constant ``Q_p``
  with its apex (the posterior pole) at ``z = t_p``,
  ``rho^2 = 2 R s - (1 + Q) s^2`` with sag ``s = t_p - z``;
* anterior face: the same with ``R_a``, ``Q_a``, apex at ``z = -t_a``;
* equator: a circular arc of radius ``r`` centred at ``(a - r, 0)``, tangent
  to both conics, so the bag's largest radius is ``a`` (= D/2) exactly in the
  plane ``z = 0`` (the equator depth keeps its meaning).

The conic constants are not free: given the apex radius, the pole height and
the rounding, ``Q`` is the unique value for which the conic touches the
rounding circle (found by bisection, :func:`solve_face`). A posterior apex
radius smaller than ``a^2 / t_p`` (the spheroid's) gives a face steeper at
the pole and flatter towards a tighter rim than any ellipsoid with the same
poles and equator.

Both face heights are concave, non-increasing functions of ``rho``, so the
body is convex and the level function used here,
``g = max(z - h_p(rho), -z - h_a(rho))`` (``rho <= a``), is convex along any
line inside the cylinder ``rho <= a`` and ``>= 0`` on it. Ray hits are found
by golden-section minimisation of ``g`` along the ray (a point inside, or a
miss) then bisection on either side: robust, vectorised over rays, accurate
to ~1e-12 m. Closest points use a dense meridional polyline (vertex spacing
~1 um, chord error < 1e-9 m) and exact projection onto its segments.

Pure numpy/scipy; SI units; points are ``(..., 3)`` arrays in the containing
frame (``center_m``, ``rotation`` place the local frame like
:class:`~capsule_actors.geometry.Ellipsoid`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cache, cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

# Conic constants searched for the tangency: hyperbolae down to -5 (about the
# most negative central lens asphericity reported in vivo) .. tiny oblate ellipses.
_Q_LO, _Q_HI = -5.0, 200.0
_BISECT_SCALAR = 80  # scalar bisections: 2^-80 of the bracket, far below 1e-15 m
_GOLDEN_STEPS = 56  # 0.618^56 = 2e-12 of a ~20 mm bracket: 4e-14 m
_BISECT_STEPS = 22  # 2^-22 of ~20 mm: 5 nm, then one secant step
_PROFILE_CONIC_SAMPLES = 6000  # per face, in rho: segments <= ~3 um on a 10 mm bag
_PROFILE_RIM_SAMPLES = 1500  # per half rim, in angle
assert _GOLDEN_STEPS >= 40 and _BISECT_STEPS >= 20


def conic_sag(rho: NDArray[np.float64], radius_m: float, conic: float) -> NDArray[np.float64]:
    """Sag ``s(rho)`` of a conic of apex radius ``radius_m`` and conic constant ``conic``.

    ``s = rho^2 / (R (1 + sqrt(1 - (1 + Q) rho^2 / R^2)))``; NaN beyond the
    conic's largest radius (``R / sqrt(1 + Q)`` for ``Q > -1``).
    """
    r = np.asarray(rho, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        root = np.sqrt(1.0 - (1.0 + conic) * r * r / (radius_m * radius_m))
    return r * r / (radius_m * (1.0 + root))


def _sag_slope(rho: float, s: float, radius_m: float, conic: float) -> float:
    """``ds / drho`` on the conic (implicit differentiation of ``rho^2 = 2Rs - (1+Q)s^2``)."""
    den = radius_m - (1.0 + conic) * s
    return math.inf if den <= 0 else rho / den


def _last_above_equator(rho_max: float, height_m: float, radius_m: float, conic: float,
                        rounding_m: float) -> float:
    """Largest rho in [0, rho_max) whose offset point still stands above the
    equatorial plane (bisection: the offset height falls monotonically with rho)."""
    lo, hi = 0.0, rho_max * (1.0 - 1e-12)
    for _ in range(_BISECT_SCALAR):
        mid = 0.5 * (lo + hi)
        c = _offset_point(mid, height_m, radius_m, conic, rounding_m)
        if c is not None and c[1] > 0.0:
            lo = mid
        else:
            hi = mid
    return lo


def _offset_point(rho: float, height_m: float, radius_m: float, conic: float,
                  rounding_m: float) -> tuple[float, float] | None:
    """Centre of the rounding circle tangent to the face at ``rho`` (inward offset)."""
    s = float(conic_sag(np.array(rho), radius_m, conic))
    if not math.isfinite(s):
        return None
    slope = _sag_slope(rho, s, radius_m, conic)
    if not math.isfinite(slope):
        return None
    norm = math.hypot(slope, 1.0)
    return rho - rounding_m * slope / norm, height_m - s - rounding_m / norm


def _rim_miss(radius_m: float, conic: float, height_m: float, a_m: float,
              rounding_m: float) -> float:
    """Signed radial miss of the rounding circle's centre for conic ``conic``.

    The face's inward offset by ``r`` crosses the equatorial plane at some
    radius ``c``; the miss is ``c - (a - r)`` (> 0: the face is too wide).
    Monotone decreasing in ``conic``.
    """
    rho_max = a_m if conic <= -1.0 else min(a_m, radius_m / math.sqrt(1.0 + conic))
    end = _offset_point(rho_max * (1.0 - 1e-12), height_m, radius_m, conic, rounding_m)
    if end is None or end[1] > 0.0:
        # Never reaches the equatorial plane: too wide if the face still
        # stands above it at rho = a, too narrow if it closes before.
        return 1.0 if rho_max >= a_m * (1.0 - 1e-9) else -1.0
    lo = _last_above_equator(rho_max, height_m, radius_m, conic, rounding_m)
    c = _offset_point(lo, height_m, radius_m, conic, rounding_m)
    assert c is not None
    return c[0] - (a_m - rounding_m)


@cache
def solve_face(radius_m: float, height_m: float, a_m: float,
               rounding_m: float) -> tuple[float, float]:
    """Conic constant ``Q`` and tangent radius ``rho_t`` of one face.

    The face has apex radius ``radius_m`` at height ``height_m`` above the
    equatorial plane and must touch the rounding circle of radius
    ``rounding_m`` centred at ``(a_m - rounding_m, 0)``. Pure and
    deterministic (cached: eye models are rebuilt often).

    Raises
    ------
    ValueError
        When no conic with that apex radius reaches the rim (the message
        says whether the apex radius is too small or too large).
    """
    for name, v in (("radius_m", radius_m), ("height_m", height_m), ("a_m", a_m),
                    ("rounding_m", rounding_m)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name}: expected a finite length > 0, got {v!r}")
    if rounding_m >= min(height_m, a_m):
        raise ValueError(f"rounding_m: {rounding_m} must be smaller than the face height "
                         f"({height_m}) and the equatorial radius ({a_m})")
    lo, hi = _Q_LO, _Q_HI
    if _rim_miss(radius_m, lo, height_m, a_m, rounding_m) <= 0.0:
        raise ValueError(f"radius_m: apex radius {radius_m:.4g} m is too small: no conic "
                         f"through the pole reaches the equator (a = {a_m:.4g} m)")
    if _rim_miss(radius_m, hi, height_m, a_m, rounding_m) >= 0.0:
        raise ValueError(f"radius_m: apex radius {radius_m:.4g} m is too large for this "
                         "face height and equator")
    for _ in range(_BISECT_SCALAR):
        mid = 0.5 * (lo + hi)
        if _rim_miss(radius_m, mid, height_m, a_m, rounding_m) > 0.0:
            lo = mid
        else:
            hi = mid
    q = 0.5 * (lo + hi)
    rho_max = a_m if q <= -1.0 else min(a_m, radius_m / math.sqrt(1.0 + q))
    lo_r = _last_above_equator(rho_max, height_m, radius_m, q, rounding_m)
    # A genuine tangency: the conic point lies on the rim circle, short of the
    # outermost point (a face that only reaches the cylinder rho = a above the
    # equator -- a too large apex radius -- fails here).
    z_t = height_m - float(conic_sag(np.array(lo_r), radius_m, q))
    gap = abs(math.hypot(lo_r - (a_m - rounding_m), z_t) - rounding_m)
    if gap > 1e-9 or lo_r > a_m - 1e-6 * rounding_m:
        raise ValueError(f"radius_m: apex radius {radius_m:.4g} m is too large: the face "
                         f"cannot meet the rounded equator (a = {a_m:.4g} m) tangentially")
    return q, lo_r


@dataclass(frozen=True, eq=False)  # cached arrays: compare by identity
class LensCapsule:
    """A lens-shaped capsular bag (see the module docstring).

    ``center_m`` (3,): the equator centre (on the axis, in the equatorial
    plane). ``rotation`` (3, 3): columns are the local axes; local ``+z`` points
    from the anterior to the posterior pole. Lengths in metres:
    ``equatorial_radius_m`` ``a``; ``posterior_thickness_m`` /
    ``anterior_thickness_m`` the pole heights above / below the equatorial
    plane; ``posterior_radius_m`` / ``anterior_radius_m`` the apex radii of
    curvature; ``equator_rounding_m`` the rim radius. ``posterior_conic``,
    ``anterior_conic`` and the tangent radii are derived.
    """

    center_m: NDArray[np.float64]
    rotation: NDArray[np.float64]
    equatorial_radius_m: float
    posterior_thickness_m: float
    anterior_thickness_m: float
    posterior_radius_m: float
    anterior_radius_m: float
    equator_rounding_m: float
    posterior_conic: float = field(init=False)
    anterior_conic: float = field(init=False)
    posterior_tangent_rho_m: float = field(init=False)
    anterior_tangent_rho_m: float = field(init=False)

    def __post_init__(self) -> None:
        c = np.asarray(self.center_m, dtype=np.float64)
        rot = np.asarray(self.rotation, dtype=np.float64)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"center_m: expected finite (3,), got {c}")
        if rot.shape != (3, 3) or not np.allclose(rot.T @ rot, np.eye(3), atol=1e-8):
            raise ValueError("rotation: expected a 3x3 rotation matrix")
        object.__setattr__(self, "center_m", c)
        object.__setattr__(self, "rotation", rot)
        a, r = float(self.equatorial_radius_m), float(self.equator_rounding_m)
        try:
            qp, tp = solve_face(float(self.posterior_radius_m), float(self.posterior_thickness_m),
                                a, r)
        except ValueError as exc:
            raise ValueError(f"posterior_{exc}") from None
        try:
            qa, ta = solve_face(float(self.anterior_radius_m), float(self.anterior_thickness_m),
                                a, r)
        except ValueError as exc:
            raise ValueError(f"anterior_{exc}") from None
        object.__setattr__(self, "posterior_conic", qp)
        object.__setattr__(self, "anterior_conic", qa)
        object.__setattr__(self, "posterior_tangent_rho_m", tp)
        object.__setattr__(self, "anterior_tangent_rho_m", ta)

    # ------------------------------------------------------------ frames

    @property
    def thickness_m(self) -> float:
        return self.posterior_thickness_m + self.anterior_thickness_m

    @property
    def posterior_pole_m(self) -> NDArray[np.float64]:
        return self.from_local(np.array([0.0, 0.0, self.posterior_thickness_m]))

    def to_local(self, points_m: ArrayLike) -> NDArray[np.float64]:
        p = np.asarray(points_m, dtype=np.float64)
        return (p - self.center_m) @ self.rotation

    def from_local(self, local_m: ArrayLike) -> NDArray[np.float64]:
        return np.asarray(local_m, dtype=np.float64) @ self.rotation.T + self.center_m

    def translated(self, offset_m: ArrayLike) -> LensCapsule:
        """The same bag moved by ``offset_m`` (3,)."""
        return self.placed(self.center_m + np.asarray(offset_m, dtype=np.float64), self.rotation)

    def placed(self, center_m: ArrayLike, rotation: ArrayLike) -> LensCapsule:
        """The same shape with another centre and orientation."""
        return LensCapsule(np.asarray(center_m, dtype=np.float64),
                           np.asarray(rotation, dtype=np.float64), self.equatorial_radius_m,
                           self.posterior_thickness_m, self.anterior_thickness_m,
                           self.posterior_radius_m, self.anterior_radius_m,
                           self.equator_rounding_m)

    def shrunk(self, thickness_m: float) -> LensCapsule:
        """The inner surface of a layer ``thickness_m`` thick (every length reduced by it)."""
        t = float(thickness_m)
        return LensCapsule(self.center_m, self.rotation, self.equatorial_radius_m - t,
                           self.posterior_thickness_m - t, self.anterior_thickness_m - t,
                           self.posterior_radius_m - t, self.anterior_radius_m - t,
                           self.equator_rounding_m - t)

    # ------------------------------------------------------------ profile

    def _face_height(self, rho: NDArray[np.float64], posterior: bool) -> NDArray[np.float64]:
        """Height of one face above (posterior) / below (anterior) the equatorial plane."""
        if posterior:
            t, rad, q, rho_t = (self.posterior_thickness_m, self.posterior_radius_m,
                                self.posterior_conic, self.posterior_tangent_rho_m)
        else:
            t, rad, q, rho_t = (self.anterior_thickness_m, self.anterior_radius_m,
                                self.anterior_conic, self.anterior_tangent_rho_m)
        r = self.equator_rounding_m
        rho_c = self.equatorial_radius_m - r
        # conic_sag inlined (hot path of the ray search): rho <= rho_t is inside
        # the conic's domain, so the square root's argument is >= 0 up to round-off.
        rc2 = np.minimum(rho, rho_t) ** 2
        root = np.sqrt(np.maximum(1.0 - (1.0 + q) / (rad * rad) * rc2, 0.0))
        conic = t - rc2 / (rad * (1.0 + root))
        rim = np.sqrt(np.maximum(r * r - (rho - rho_c) ** 2, 0.0))
        return np.where(rho <= rho_t, conic, rim)

    def posterior_height(self, rho_m: ArrayLike) -> NDArray[np.float64]:
        """Posterior face height ``h_p(rho)`` above the equatorial plane (0 beyond ``a``)."""
        return self._face_height(np.asarray(rho_m, dtype=np.float64), True)

    def anterior_height(self, rho_m: ArrayLike) -> NDArray[np.float64]:
        """Anterior face depth ``h_a(rho)`` in front of the equatorial plane (0 beyond ``a``)."""
        return self._face_height(np.asarray(rho_m, dtype=np.float64), False)

    def _level(self, rho: NDArray[np.float64], z: NDArray[np.float64]) -> NDArray[np.float64]:
        a = self.equatorial_radius_m
        inside_cyl = np.maximum(z - self._face_height(rho, True),
                                -z - self._face_height(rho, False))
        return np.where(rho <= a, inside_cyl, np.hypot(rho - a, z))

    def implicit(self, points_m: ArrayLike) -> NDArray[np.float64]:
        """Level function (m, not a distance): < 0 inside, 0 on the surface, > 0 outside."""
        loc = self.to_local(points_m)
        return self._level(np.hypot(loc[..., 0], loc[..., 1]), loc[..., 2])

    def meridian(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Dense meridional profile ``(rho, z)`` from the posterior to the anterior pole."""
        return self._polyline[:, 0].copy(), self._polyline[:, 1].copy()

    @cached_property
    def _polyline(self) -> NDArray[np.float64]:
        r = self.equator_rounding_m
        rho_c = self.equatorial_radius_m - r
        pieces = []
        rho_p = np.linspace(0.0, self.posterior_tangent_rho_m, _PROFILE_CONIC_SAMPLES)
        pieces.append(np.column_stack([rho_p, self.posterior_height(rho_p)]))
        ang_p = math.atan2(float(self.posterior_height(self.posterior_tangent_rho_m)),
                           self.posterior_tangent_rho_m - rho_c)
        ang_a = -math.atan2(float(self.anterior_height(self.anterior_tangent_rho_m)),
                            self.anterior_tangent_rho_m - rho_c)
        ang = np.linspace(ang_p, ang_a, 2 * _PROFILE_RIM_SAMPLES)[1:-1]
        pieces.append(np.column_stack([rho_c + r * np.cos(ang), r * np.sin(ang)]))
        rho_a = np.linspace(self.anterior_tangent_rho_m, 0.0, _PROFILE_CONIC_SAMPLES)
        pieces.append(np.column_stack([rho_a, -self.anterior_height(rho_a)]))
        return np.concatenate(pieces)

    @cached_property
    def _tree(self) -> cKDTree:
        return cKDTree(self._polyline)

    # ------------------------------------------------------------ queries

    def normal(self, points_m: ArrayLike) -> NDArray[np.float64]:
        """Outward unit normal of the face at each point's ``rho`` on its side of the equator.

        Exact on the surface (analytic conic / rim gradient); off the surface
        it is the normal of the profile at the same ``rho`` and side.
        """
        loc = self.to_local(points_m)
        rho = np.hypot(loc[..., 0], loc[..., 1])
        z = loc[..., 2]
        post = z >= 0.0
        n_rho = np.empty(rho.shape)
        n_z = np.empty(rho.shape)
        rho_c = self.equatorial_radius_m - self.equator_rounding_m
        for side, mask in ((True, post), (False, ~post)):
            if side:
                rad, q, rho_t, sgn = (self.posterior_radius_m, self.posterior_conic,
                                      self.posterior_tangent_rho_m, 1.0)
            else:
                rad, q, rho_t, sgn = (self.anterior_radius_m, self.anterior_conic,
                                      self.anterior_tangent_rho_m, -1.0)
            r = np.minimum(rho[mask], rho_t)
            s = conic_sag(r, rad, q)
            slope = r / (rad - (1.0 + q) * s)  # ds/drho, finite below the tangent radius
            on_conic = rho[mask] <= rho_t
            nr = np.where(on_conic, slope, rho[mask] - rho_c)
            nz = np.where(on_conic, sgn * 1.0, z[mask])
            nz = np.where(on_conic | (np.abs(nz) > 0), nz, 0.0)
            n_rho[mask], n_z[mask] = nr, nz
        safe = np.where(rho > 0, rho, 1.0)
        ux = np.where(rho > 0, loc[..., 0] / safe, 0.0)
        uy = np.where(rho > 0, loc[..., 1] / safe, 0.0)
        g_local = np.stack([n_rho * ux, n_rho * uy, n_z], axis=-1)
        g_local /= np.linalg.norm(g_local, axis=-1, keepdims=True)
        return g_local @ self.rotation.T

    def closest_point(self, points_m: ArrayLike) -> NDArray[np.float64]:
        """Closest surface point to each point (meridional polyline projection, < 1 nm)."""
        p = np.asarray(points_m, dtype=np.float64)
        loc = self.to_local(p)
        shape = loc.shape
        loc = loc.reshape(-1, 3)
        rho = np.hypot(loc[:, 0], loc[:, 1])
        q2 = np.column_stack([rho, loc[:, 2]])
        best = self._project(q2)
        safe = np.where(rho > 0, rho, 1.0)
        ux = np.where(rho > 0, loc[:, 0] / safe, 1.0)
        uy = np.where(rho > 0, loc[:, 1] / safe, 0.0)
        out = np.column_stack([best[:, 0] * ux, best[:, 0] * uy, best[:, 1]])
        return self.from_local(out.reshape(shape))

    def _project(self, q2: NDArray[np.float64]) -> NDArray[np.float64]:
        """Closest polyline points ``(n, 2)`` to meridional points ``q2 (n, 2)``."""
        poly = self._polyline
        n_v = poly.shape[0]
        _, idx = self._tree.query(q2, k=3)
        best = np.full(q2.shape, np.nan)
        best_d = np.full(q2.shape[0], np.inf)
        for j in range(idx.shape[1]):
            for lo in (idx[:, j] - 1, idx[:, j]):
                i0 = np.clip(lo, 0, n_v - 2)
                a, b = poly[i0], poly[i0 + 1]
                ab = b - a
                u = np.clip(np.sum((q2 - a) * ab, axis=1) / np.sum(ab * ab, axis=1), 0.0, 1.0)
                c = a + u[:, None] * ab
                d = np.linalg.norm(q2 - c, axis=1)
                better = d < best_d
                best[better], best_d[better] = c[better], d[better]
        return best

    def signed_distance(self, points_m: ArrayLike) -> NDArray[np.float64]:
        """Signed Euclidean distance to the surface (m): positive outside."""
        p = np.asarray(points_m, dtype=np.float64)
        d = np.linalg.norm(p - self.closest_point(p), axis=-1)
        return np.where(self.implicit(p) < 0, -d, d)

    def ray_intersect(
        self, origins_m: ArrayLike, directions: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Distances along rays to the entry and exit points (NaN where missed).

        Same contract as :meth:`Ellipsoid.ray_intersect`: ``directions``
        need not be unit, distances are in units of ``|direction|``, either
        may be negative (behind the origin).
        """
        o_in = np.asarray(origins_m, dtype=np.float64)
        d_in = np.asarray(directions, dtype=np.float64)
        if o_in.shape[-1:] != (3,) or d_in.shape[-1:] != (3,):
            raise ValueError(f"origins_m, directions: expected (..., 3), got {o_in.shape}, "
                             f"{d_in.shape}")
        lead = np.broadcast_shapes(o_in.shape, d_in.shape)[:-1]
        o = self.to_local(np.broadcast_to(o_in, lead + (3,)).reshape(-1, 3))
        d_raw = np.broadcast_to(d_in, lead + (3,)).reshape(-1, 3) @ self.rotation
        t_near, t_far = self._intersect_flat(o, d_raw)
        return t_near.reshape(lead), t_far.reshape(lead)

    def _intersect_flat(self, o: NDArray, d_raw: NDArray) -> tuple[NDArray, NDArray]:
        """:meth:`ray_intersect` on local ``(N, 3)`` origins and directions."""
        scale = np.linalg.norm(d_raw, axis=-1)
        d = d_raw / np.where(scale > 0, scale, 1.0)[:, None]
        lo, hi = self._bracket(o, d)
        t_near = np.full(o.shape[0], np.nan)
        t_far = np.full(o.shape[0], np.nan)
        ok = np.flatnonzero(np.isfinite(lo) & (scale > 0))
        if ok.size:
            tn, tf = self._roots(o[ok], d[ok], lo[ok], hi[ok])
            t_near[ok], t_far[ok] = tn / scale[ok], tf / scale[ok]
        return t_near, t_far

    def _bracket(self, o: NDArray, d: NDArray) -> tuple[NDArray, NDArray]:
        """Interval of each unit ray inside the cylinder ``rho <= a`` and the slab of the poles."""
        a = self.equatorial_radius_m
        z_lo = -self.anterior_thickness_m * 1.001 - 1e-9
        z_hi = self.posterior_thickness_m * 1.001 + 1e-9
        aa = d[:, 0] ** 2 + d[:, 1] ** 2
        bb = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
        cc = o[:, 0] ** 2 + o[:, 1] ** 2 - a * a
        disc = bb * bb - aa * cc
        parallel = aa < 1e-24
        with np.errstate(invalid="ignore", divide="ignore"):
            root = np.sqrt(np.where(disc >= 0, disc, np.nan))
            c0 = np.where(parallel, np.where(cc <= 0, -np.inf, np.nan), (-bb - root) / aa)
            c1 = np.where(parallel, np.where(cc <= 0, np.inf, np.nan), (-bb + root) / aa)
            s0 = (z_lo - o[:, 2]) / d[:, 2]
            s1 = (z_hi - o[:, 2]) / d[:, 2]
        flat = np.abs(d[:, 2]) < 1e-15
        inside_slab = (o[:, 2] >= z_lo) & (o[:, 2] <= z_hi)
        s_lo = np.where(flat, np.where(inside_slab, -np.inf, np.nan), np.minimum(s0, s1))
        s_hi = np.where(flat, np.where(inside_slab, np.inf, np.nan), np.maximum(s0, s1))
        lo, hi = np.maximum(c0, s_lo), np.minimum(c1, s_hi)
        bad = ~(np.isfinite(lo) & np.isfinite(hi)) | (hi <= lo)
        return np.where(bad, np.nan, lo), np.where(bad, np.nan, hi)

    def _g_on_ray(self, o: NDArray, d: NDArray, t: NDArray) -> NDArray:
        p = o + t[:, None] * d
        return self._level(np.hypot(p[:, 0], p[:, 1]), p[:, 2])

    def _roots(self, o: NDArray, d: NDArray, lo: NDArray,
               hi: NDArray) -> tuple[NDArray, NDArray]:
        """Entry/exit on unit rays whose bracket ``[lo, hi]`` ends where ``g >= 0``."""
        inv_phi = (math.sqrt(5.0) - 1.0) / 2.0
        n = o.shape[0]
        t_in = np.full(n, np.nan)
        g_in = np.full(n, np.inf)
        act = np.arange(n)
        a, b = lo.copy(), hi.copy()
        c, e = b - inv_phi * (b - a), a + inv_phi * (b - a)
        fc, fe = self._g_on_ray(o, d, c), self._g_on_ray(o, d, e)
        for _ in range(_GOLDEN_STEPS):  # g is convex along the ray: unimodal
            # A ray with an inside point is done (convexity: one interval).
            done = (fc <= 0.0) | (fe <= 0.0)
            if np.any(done):
                pick = np.where(fc <= fe, c, e)[done]
                t_in[act[done]] = pick
                g_in[act[done]] = np.minimum(fc, fe)[done]
                keep = ~done
                act, a, b, c, e, fc, fe = (x[keep] for x in (act, a, b, c, e, fc, fe))
            if act.size == 0:
                break
            left = fc <= fe  # the minimum lies in [a, e]
            b = np.where(left, e, b)
            a = np.where(left, a, c)
            c_new = np.where(left, b - inv_phi * (b - a), e)
            e_new = np.where(left, c, a + inv_phi * (b - a))
            f_new = self._g_on_ray(o[act], d[act], np.where(left, c_new, e_new))
            fc, fe = np.where(left, f_new, fe), np.where(left, fc, f_new)
            c, e = c_new, e_new
        if act.size:
            t_in[act] = np.where(fc <= fe, c, e)
            g_in[act] = np.minimum(fc, fe)
        hit = np.flatnonzero(g_in <= 0.0)
        near, far = np.full(n, np.nan), np.full(n, np.nan)
        if hit.size:
            oh, dh = o[hit], d[hit]
            near[hit] = self._bisect(oh, dh, lo[hit], t_in[hit], outside_low=True)
            far[hit] = self._bisect(oh, dh, t_in[hit], hi[hit], outside_low=False)
        return near, far

    def _bisect(self, o: NDArray, d: NDArray, a: NDArray, b: NDArray,
                outside_low: bool) -> NDArray:
        """Root of ``g`` in ``[a, b]``; ``g >= 0`` at ``a`` if ``outside_low`` else at ``b``."""
        a, b = a.copy(), b.copy()
        for _ in range(_BISECT_STEPS):
            mid = 0.5 * (a + b)
            out = self._g_on_ray(o, d, mid) > 0.0
            if outside_low:
                a, b = np.where(out, mid, a), np.where(out, b, mid)
            else:
                a, b = np.where(out, a, mid), np.where(out, mid, b)
        # One secant step across the final bracket (~1e-8 m wide): g is smooth
        # there, so the root is then good to ~1e-13 m.
        ga, gb = self._g_on_ray(o, d, a), self._g_on_ray(o, d, b)
        den = ga - gb
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(den != 0, a + (b - a) * ga / den, 0.5 * (a + b))
        return np.clip(np.where(np.isfinite(t), t, 0.5 * (a + b)), np.minimum(a, b),
                       np.maximum(a, b))
