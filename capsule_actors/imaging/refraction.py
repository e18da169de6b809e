"""Spatial calibration of transpupillary V-scans (paper, Sec. IV, Step 2).

The transpupillary OCT draws an interface at the galvo's lateral position and
at a depth equal to the optical path length (OPL) accumulated along the real,
refracted beam. Through the curved cornea the picture is therefore distorted
twice: the beam bends at each interface (Snell's law, Eq. snells_law) and
every geometric length is stretched by its medium's index (Fermat's
principle, Eq. fermats_principle, ``n1 d1 = n2 d1'``).

The correction follows the paper and Tan et al. (2022), segment by segment
along each A-scan:

1. the cornea's outer boundary is seen undistorted (air above it): fit a
   sphere to its points (:func:`fit_sphere`);
2. each inner-boundary point is corrected through the fitted outer surface
   (refract air -> cornea, walk its OPL / ``cornea_index``) and a sphere is
   fitted to the corrected points (:func:`fit_cornea`);
3. every deeper point (posterior capsule, iris) is corrected by refracting at
   the outer surface, walking to the fitted inner surface, refracting
   cornea -> medium and walking the remaining OPL / ``medium_index``
   (:func:`correct_vscan_points`).

``medium_index`` comes from the in-situ refractive calibration (Step 1) and is
an argument here. :func:`simple_depth_correction` is the paper's depth-only
formula ``z' = z_e + n (z - z_e)`` (no refraction), kept as the baseline, and
:func:`apparent_points` is the forward model that the correction inverts.

The incident beam is taken along the OCT's +z axis at every lateral
position (telecentric scanning, as the OCT model draws it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from capsule_actors.geometry import Ellipsoid
from capsule_actors.imaging.oct_display import DisplayScale
from capsule_actors.media import LENS_INDEX

BEAM_DIRECTION = np.array([0.0, 0.0, 1.0])
# A sphere needs 4 points; a fit from a handful is too fragile to trust.
MIN_SPHERE_POINTS = 10
_OUTLIER_SIGMAS = 3.0
_MAX_REFITS = 5
# Refractive indices below 1 or absurdly high are programmer errors.
_INDEX_RANGE = (1.0, 3.0)


@dataclass(frozen=True)
class SphereFit:
    """A fitted sphere: ``center_m`` (3,), ``radius_m``; ``residual_rms_m`` of the
    ``n_points`` inliers' radial distances; ``inliers`` over the input points."""

    ok: bool
    reason: str
    center_m: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    radius_m: float = float("nan")
    residual_rms_m: float = float("nan")
    n_points: int = 0
    inliers: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def surface(self) -> Ellipsoid:
        """The sphere as an :class:`~capsule_actors.geometry.Ellipsoid`."""
        if not self.ok:
            raise ValueError("surface: the fit failed, there is no surface")
        return Ellipsoid(self.center_m, np.full(3, self.radius_m))


def _as_points(name: str, value: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def _check_index(name: str, value: float) -> float:
    if not (np.isfinite(value) and _INDEX_RANGE[0] <= value <= _INDEX_RANGE[1]):
        raise ValueError(f"{name}: expected a refractive index in {_INDEX_RANGE}, got {value}")
    return float(value)


def _algebraic_sphere(p: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    # |p|^2 = 2 c.p + (R^2 - |c|^2): linear in (c, k).
    a = np.concatenate([2.0 * p, np.ones((p.shape[0], 1))], axis=1)
    b = np.sum(p * p, axis=1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    c = sol[:3]
    r2 = sol[3] + c @ c
    return c, float(np.sqrt(r2)) if r2 > 0 else float("nan")


def fit_sphere(points_m: ArrayLike) -> SphereFit:
    """Geometric least-squares sphere through ``points_m`` (N, 3).

    Algebraic (linear) fit for the start, then Levenberg-Marquardt on the
    radial distances ``|p - c| - R``; points beyond ``_OUTLIER_SIGMAS`` RMS
    are dropped and the fit repeated (segmentation outliers).
    """
    p = _as_points("points_m", points_m)
    n = p.shape[0]
    if n < MIN_SPHERE_POINTS:
        return SphereFit(False, f"need at least {MIN_SPHERE_POINTS} points, got {n}", n_points=n)
    sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    if sv[2] < 1e-9 * sv[0]:
        return SphereFit(False, "points are coplanar or collinear: no unique sphere", n_points=n)
    keep = np.ones(n, dtype=bool)
    c, r = _algebraic_sphere(p)
    if not np.isfinite(r):
        return SphereFit(False, "algebraic sphere fit failed", n_points=n)
    rms = float("nan")
    for _ in range(_MAX_REFITS):
        sol = least_squares(
            lambda x, q=p[keep]: np.linalg.norm(q - x[:3], axis=1) - x[3],
            np.concatenate([c, [r]]), method="lm", xtol=1e-15, ftol=1e-15)
        c, r = sol.x[:3], float(sol.x[3])
        res = np.linalg.norm(p - c, axis=1) - r
        rms = float(np.sqrt(np.mean(res[keep] ** 2)))
        new_keep = np.abs(res) <= max(_OUTLIER_SIGMAS * rms, 1e-9)
        if new_keep.sum() < MIN_SPHERE_POINTS or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    if not (np.isfinite(r) and r > 0):
        return SphereFit(False, "sphere fit diverged", n_points=n)
    return SphereFit(True, "", c, abs(r), rms, int(keep.sum()), keep)


# A conic of revolution (ellipsoid of revolution: the paper's "ellipse fitted
# to the cornea edges", in 3-D) is kept instead of the sphere only where the
# data support the two extra shape parameters and the tilt of the axis: an F
# test of the residual sums on the sphere's inliers at this significance, and
# a plausible shape (axial / equatorial radius within this ratio of 1).
CONIC_F_QUANTILE = 0.999
CONIC_MAX_ASPECT = 2.0
# With tens of thousands of points the F test calls differences of a few
# nanometres significant; a conic must also lower the RMS residual by this
# much (a hundredth of the 9 um axial resolution) to count.
CONIC_MIN_GAIN_M = 0.1e-6


@dataclass(frozen=True)
class ConicFit:
    """An ellipsoid of revolution: ``center_m`` (3,), symmetry ``axis`` (3,),
    ``equatorial_radius_m`` (perpendicular to the axis), ``axial_radius_m``;
    ``residual_rms_m`` of the ``n_points`` points (first-order geometric
    distance); ``f_statistic`` against the sphere on the same points."""

    ok: bool
    reason: str
    center_m: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    axis: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    equatorial_radius_m: float = float("nan")
    axial_radius_m: float = float("nan")
    residual_rms_m: float = float("nan")
    n_points: int = 0
    f_statistic: float = float("nan")

    def surface(self) -> Ellipsoid:
        if not self.ok:
            raise ValueError("surface: the fit failed, there is no surface")
        return Ellipsoid(self.center_m, np.array([self.equatorial_radius_m,
                                                  self.equatorial_radius_m,
                                                  self.axial_radius_m]), _frame_of(self.axis))


def _frame_of(axis: NDArray[np.float64]) -> NDArray[np.float64]:
    """A rotation whose third column is ``axis`` (unit)."""
    a = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(helper, a)
    e1 /= np.linalg.norm(e1)
    return np.column_stack([e1, np.cross(a, e1), a])


def _spheroid_distance(x: NDArray[np.float64], p: NDArray[np.float64],
                       frame0: NDArray[np.float64]) -> NDArray[np.float64]:
    """First-order geometric distance of ``p`` to the spheroid of parameters ``x``:
    centre (3), axis tilt (2, about the start frame's first two axes), log radii (2)."""
    tilt = np.array([x[3], x[4], 0.0])
    axis = frame0 @ np.array([np.sin(tilt[1]), -np.sin(tilt[0]) * np.cos(tilt[1]),
                              np.cos(tilt[0]) * np.cos(tilt[1])])
    rot = _frame_of(axis)
    radii = np.exp(np.array([x[5], x[5], x[6]]))
    loc = (p - x[:3]) @ rot
    u = loc / radii
    f = np.sum(u * u, axis=1) - 1.0
    grad = 2.0 * loc / radii**2
    return f / np.maximum(np.linalg.norm(grad, axis=1), 1e-12)


def fit_conic_of_revolution(points_m: ArrayLike, sphere: SphereFit) -> ConicFit:
    """Least-squares ellipsoid of revolution through the ``sphere``'s inliers,
    started from it (axis from the centre towards the points); ``ok`` False with
    the reason where the data do not support it (F test against the sphere at
    :data:`CONIC_F_QUANTILE`, shape within :data:`CONIC_MAX_ASPECT`), so the
    caller keeps the sphere."""
    from scipy.stats import f as f_dist

    p = _as_points("points_m", points_m)
    if not sphere.ok or sphere.inliers.shape != (p.shape[0],):
        return ConicFit(False, "no sphere fit of these points to start from")
    q = p[sphere.inliers]
    n = q.shape[0]
    if n < 3 * MIN_SPHERE_POINTS:
        return ConicFit(False, f"need at least {3 * MIN_SPHERE_POINTS} points, got {n}",
                        n_points=n)
    axis0 = q.mean(axis=0) - sphere.center_m
    frame0 = _frame_of(axis0 / np.linalg.norm(axis0))
    r0 = float(np.log(sphere.radius_m))
    # A hair off the sphere, where the axis would be undetermined.
    x0 = np.concatenate([sphere.center_m, [0.0, 0.0, r0, r0 + 1e-3]])
    sol = least_squares(_spheroid_distance, x0, args=(q, frame0), method="lm", xtol=1e-12,
                        ftol=1e-12, x_scale=np.array([1e-3, 1e-3, 1e-3, 0.01, 0.01, 0.01, 0.01]))
    res = _spheroid_distance(sol.x, q, frame0)
    rss_c = float(np.sum(res**2))
    rss_s = float(np.sum((np.linalg.norm(q - sphere.center_m, axis=1) - sphere.radius_m) ** 2))
    dof = n - 7
    f_stat = ((rss_s - rss_c) / 3.0) / max(rss_c / dof, 1e-30)
    a, c = float(np.exp(sol.x[5])), float(np.exp(sol.x[6]))
    tilt = sol.x[3:5]
    axis = frame0 @ np.array([np.sin(tilt[1]), -np.sin(tilt[0]) * np.cos(tilt[1]),
                              np.cos(tilt[0]) * np.cos(tilt[1])])
    base = {"n_points": n, "f_statistic": f_stat}
    if not (sol.success and np.all(np.isfinite(sol.x))):
        return ConicFit(False, f"did not converge ({sol.message})", **base)
    if not (1.0 / CONIC_MAX_ASPECT <= c / a <= CONIC_MAX_ASPECT):
        return ConicFit(False, f"implausible shape (axial/equatorial {c / a:.2f})", **base)
    gain = float(np.sqrt(rss_s / n) - np.sqrt(rss_c / n))
    if f_stat < float(f_dist.ppf(CONIC_F_QUANTILE, 3, dof)) or gain < CONIC_MIN_GAIN_M:
        return ConicFit(False, f"not supported by the data (F = {f_stat:.2f}, RMS gain "
                        f"{gain * 1e6:.3f} um)", **base)
    return ConicFit(True, "", sol.x[:3].copy(), axis, a, c, float(np.sqrt(rss_c / n)), n,
                    f_stat)


# ---------------------------------------------------------------- ray optics


def refract(directions: NDArray[np.float64], normals: NDArray[np.float64],
            n1: float, n2: float) -> NDArray[np.float64]:
    """Vector form of Snell's law (Eq. snells_law), rows of unit vectors.

    ``normals`` may point either way; they are flipped to face the incoming
    ray. Total internal reflection gives NaN rows.
    """
    d = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    nrm = normals / np.linalg.norm(normals, axis=-1, keepdims=True)
    cos_i = -np.sum(nrm * d, axis=-1)
    nrm = np.where((cos_i < 0)[..., None], -nrm, nrm)
    cos_i = np.abs(cos_i)
    eta = n1 / n2
    k = 1.0 - eta**2 * (1.0 - cos_i**2)
    with np.errstate(invalid="ignore"):
        t = eta * d + (eta * cos_i - np.sqrt(np.where(k >= 0, k, np.nan)))[..., None] * nrm
    return t


def _first_hit(surface: Ellipsoid, origins: NDArray[np.float64],
               directions: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distance to the first intersection in front of each ray (NaN if none)."""
    t_near, t_far = surface.ray_intersect(origins, directions)
    eps = 1e-12
    return np.where(t_near > eps, t_near, np.where(t_far > eps, t_far, np.nan))


def _entry_points(surface: Ellipsoid, xy: NDArray[np.float64],
                  z_top_m: float) -> NDArray[np.float64]:
    origins = np.column_stack([xy, np.full(xy.shape[0], z_top_m)])
    t = _first_hit(surface, origins, np.broadcast_to(BEAM_DIRECTION, origins.shape))
    return origins + t[:, None] * BEAM_DIRECTION


@dataclass(frozen=True)
class CorneaModel:
    """The fitted cornea: ``outer`` fitted to the apparent outer boundary,
    ``inner`` fitted to the inner boundary corrected through the outer
    surface, and the ``cornea_index`` used for that correction. Spheres always;
    ``outer_conic`` / ``inner_conic`` are the conic-of-revolution fits
    (:func:`fit_conic_of_revolution`, None where not tried), used by
    :meth:`outer_surface` / :meth:`inner_surface` where ``ok``."""

    ok: bool
    reason: str
    outer: SphereFit
    inner: SphereFit
    cornea_index: float
    outer_conic: ConicFit | None = None
    inner_conic: ConicFit | None = None

    def outer_surface(self) -> Ellipsoid:
        return (self.outer_conic.surface() if self.outer_conic is not None
                and self.outer_conic.ok else self.outer.surface())

    def inner_surface(self) -> Ellipsoid:
        return (self.inner_conic.surface() if self.inner_conic is not None
                and self.inner_conic.ok else self.inner.surface())


def _top_of(points: NDArray[np.float64], surface: Ellipsoid) -> float:
    """A plane above every point and the whole ``surface``: the beam starts there, in air."""
    half_height = float(np.linalg.norm(surface.rotation[2, :] * surface.radii_m))
    return min(float(np.min(points[:, 2])), float(surface.center_m[2]) - half_height) - 1e-3


def correct_inner_points(points_apparent_m: ArrayLike, outer: Ellipsoid,
                         cornea_index: float) -> NDArray[np.float64]:
    """Correct apparent inner-cornea points through the outer surface (NaN where
    the beam misses it): refract air -> cornea, walk OPL / cornea_index."""
    p = _as_points("points_apparent_m", points_apparent_m)
    n_c = _check_index("cornea_index", cornea_index)
    p1 = _entry_points(outer, p[:, :2], _top_of(p, outer))
    d1 = refract(np.broadcast_to(BEAM_DIRECTION, p.shape), outer.normal(p1), 1.0, n_c)
    opl = p[:, 2] - p1[:, 2]
    return p1 + (opl / n_c)[:, None] * d1


# A cornea bulges towards the OCT: its sphere's centre lies behind the points,
# and its radius is comparable to the imaged patch (7-8 mm over a few mm), not
# a near-plane. A fit violating either comes from a failed segmentation.
_MAX_RADIUS_PER_EXTENT = 10.0


def _implausible_cornea(fit: SphereFit, points: NDArray[np.float64]) -> str:
    extent = float(np.max(np.ptp(points[:, :2], axis=0)))
    if fit.center_m[2] <= float(np.mean(points[:, 2])):
        return "fitted sphere does not bulge towards the OCT"
    if fit.radius_m > _MAX_RADIUS_PER_EXTENT * max(extent, 1e-9):
        return (f"fitted sphere is nearly flat (radius {fit.radius_m * 1e3:.1f} mm over a "
                f"{extent * 1e3:.1f} mm patch): segmentation probably failed")
    return ""


def fit_cornea(outer_points_m: ArrayLike, inner_points_apparent_m: ArrayLike,
               cornea_index: float, conic: bool = True) -> CorneaModel:
    """Fit the cornea's outer and (corrected) inner surfaces (Step 2).

    Parameters
    ----------
    outer_points_m : array_like, shape (N, 3)
        Segmented outer-boundary points (apparent = true: air above).
    inner_points_apparent_m : array_like, shape (M, 3)
        Segmented inner-boundary points as the OCT drew them.
    cornea_index : float
        Group refractive index of the cornea (paper: 1.38 human, 1.45 acrylic).
    conic : bool
        Also fit conics of revolution (paper: an ellipse) and use them where
        the data support them (:func:`fit_conic_of_revolution`); the spheres
        stay the fallback.
    """
    outer_pts = _as_points("outer_points_m", outer_points_m)
    inner_pts = _as_points("inner_points_apparent_m", inner_points_apparent_m)
    n_c = _check_index("cornea_index", cornea_index)
    outer = fit_sphere(outer_pts)
    why = outer.reason if not outer.ok else _implausible_cornea(outer, outer_pts)
    if why:
        return CorneaModel(False, f"outer surface: {why}", outer, SphereFit(False, ""), n_c)
    outer_conic = fit_conic_of_revolution(outer_pts, outer) if conic else None
    outer_surface = outer_conic.surface() if outer_conic is not None and outer_conic.ok \
        else outer.surface()
    corrected = correct_inner_points(inner_pts, outer_surface, n_c)
    good = np.all(np.isfinite(corrected), axis=1)
    inner = fit_sphere(corrected[good])
    why = inner.reason if not inner.ok else _implausible_cornea(inner, corrected[good])
    if why:
        return CorneaModel(False, f"inner surface: {why}", outer, inner, n_c, outer_conic)
    inner_conic = fit_conic_of_revolution(corrected[good], inner) if conic else None
    return CorneaModel(True, "", outer, inner, n_c, outer_conic, inner_conic)


@dataclass(frozen=True)
class CorrectedPoints:
    """Output of :func:`correct_vscan_points`: ``points_m`` (N, 3) in the true
    OCT frame, ``valid`` (N,) False where the beam missed a surface or was
    totally reflected (those rows are NaN)."""

    points_m: NDArray[np.float64]
    valid: NDArray[np.bool_]


def correct_vscan_points(points_apparent_m: ArrayLike, cornea: CorneaModel,
                         medium_index: float, lens_front_z_m: ArrayLike | None = None,
                         lens_index: float = LENS_INDEX) -> CorrectedPoints:
    """Correct apparent V-scan points segment by segment (Step 2, Tan et al.).

    For each point ``(x, y, z_app)``: the beam enters the fitted outer surface
    at ``(x, y)``, refracts (1 -> ``cornea_index``), travels to the fitted
    inner surface (its OPL there is ``cornea_index`` times the geometric
    length), refracts (``cornea_index`` -> ``medium_index``) and walks the
    remaining OPL ``z_app - z_inner_app`` divided by ``medium_index``. Points
    above the cornea are returned unchanged; points inside it are walked
    within the cornea.

    Parameters
    ----------
    points_apparent_m : array_like, shape (N, 3)
        Apparent points (m) in the OCT frame, depth = optical path length.
    cornea : CorneaModel
        From :func:`fit_cornea`.
    medium_index : float
        Refractive index of the chamber's medium (in-situ calibration).
    lens_front_z_m : array_like, shape (N,), optional
        Apparent z (m) where lens material (residual lens, index
        ``lens_index``) in front of each point begins on its A-scan; NaN
        where there is none (:attr:`LayerPoints.lead_z_m`). The OPL from
        there to the point is walked at ``lens_index`` along the same
        direction: the refraction at the lens face is neglected (the face is
        nearly parallel to the capsule behind it; for a 150 um layer at
        20 deg incidence the path changes by well under a micrometre).
    lens_index : float
        Refractive index of lens material (paper Table II: 1.40).
    """
    p = _as_points("points_apparent_m", points_apparent_m)
    n_m = _check_index("medium_index", medium_index)
    n_l = _check_index("lens_index", lens_index)
    lens_opl = np.zeros(p.shape[0])
    if lens_front_z_m is not None:
        lf = np.asarray(lens_front_z_m, dtype=np.float64)
        if lf.shape != (p.shape[0],):
            raise ValueError(f"lens_front_z_m: expected shape ({p.shape[0]},), got {lf.shape}")
        lens_opl = np.where(np.isfinite(lf), np.clip(p[:, 2] - lf, 0.0, None), 0.0)
    if not cornea.ok:
        raise ValueError(f"cornea: the cornea fit failed ({cornea.reason})")
    n_c = cornea.cornea_index
    outer, inner = cornea.outer_surface(), cornea.inner_surface()
    d0 = np.broadcast_to(BEAM_DIRECTION, p.shape)
    p1 = _entry_points(outer, p[:, :2], _top_of(p, outer))
    d1 = refract(d0, outer.normal(p1), 1.0, n_c)
    s1 = _first_hit(inner, p1, d1)
    p2 = p1 + s1[:, None] * d1
    d2 = refract(d1, inner.normal(p2), n_c, n_m)
    opl_cornea = n_c * s1
    opl = p[:, 2] - p1[:, 2]
    walk = (opl - opl_cornea - lens_opl) / n_m + lens_opl / n_l
    out = p2 + walk[:, None] * d2
    in_cornea = opl < opl_cornea
    out = np.where(in_cornea[:, None], p1 + (opl / n_c)[:, None] * d1, out)
    above = opl <= 0
    out = np.where(above[:, None], p, out)
    missed = ~np.isfinite(p1[:, 2])
    out = np.where(missed[:, None], np.nan, out)
    valid = np.all(np.isfinite(out), axis=1)
    return CorrectedPoints(out, valid)


def simple_depth_correction(points_apparent_m: ArrayLike, outer: Ellipsoid,
                            medium_index: float) -> CorrectedPoints:
    """The paper's depth-only correction, ``z' = z_e + n (z - z_e)`` for ``z >= z_e``.

    ``z_e`` is the outer cornea surface in each point's column (from the
    fitted ``outer`` surface) and ``n = 1 / medium_index`` the ratio of the
    air's index over the medium's. No refraction and no cornea index: the
    baseline that full Snell correction is compared with.
    """
    p = _as_points("points_apparent_m", points_apparent_m)
    n_m = _check_index("medium_index", medium_index)
    z_e = _entry_points(outer, p[:, :2], _top_of(p, outer))[:, 2]
    z = p[:, 2]
    below = np.isfinite(z_e) & (z >= z_e)
    z_new = np.where(below, z_e + (z - z_e) / n_m, z)
    out = p.copy()
    out[:, 2] = z_new
    return CorrectedPoints(out, np.ones(p.shape[0], dtype=bool))


def apparent_points(
    lateral_xy_m: ArrayLike, outer: Ellipsoid, inner: Ellipsoid, target: Ellipsoid,
    cornea_index: float, medium_index: float, z_top_m: float, hit: str = "far",
) -> NDArray[np.float64]:
    """Forward model: where the OCT draws ``target`` in each A-scan column.

    The beam starts at ``(x, y, z_top_m)`` along +z, refracts at ``outer``
    and ``inner`` and hits ``target``; the apparent point is ``(x, y, z_top_m
    + OPL)``. ``hit`` "far" takes the target's exit intersection (the
    posterior capsule of a capsule ellipsoid), "near" its entry. NaN rows
    where the beam misses.
    """
    xy = np.asarray(lateral_xy_m, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or not np.all(np.isfinite(xy)):
        raise ValueError(f"lateral_xy_m: expected finite (N, 2), got {xy.shape}")
    if hit not in ("far", "near"):
        raise ValueError(f"hit: expected 'far' or 'near', got {hit!r}")
    n_c = _check_index("cornea_index", cornea_index)
    n_m = _check_index("medium_index", medium_index)
    p1 = _entry_points(outer, xy, z_top_m)
    d0 = np.broadcast_to(BEAM_DIRECTION, p1.shape)
    d1 = refract(d0, outer.normal(p1), 1.0, n_c)
    s1 = _first_hit(inner, p1, d1)
    p2 = p1 + s1[:, None] * d1
    d2 = refract(d1, inner.normal(p2), n_c, n_m)
    t_near, t_far = target.ray_intersect(p2, d2)
    s2 = t_far if hit == "far" else t_near
    s2 = np.where(s2 > 0, s2, np.nan)
    opl = (p1[:, 2] - z_top_m) + n_c * s1 + n_m * s2
    return np.column_stack([xy, z_top_m + opl])


# ---------------------------------------------------------------- pipeline


def medium_depth_m(cornea: CorneaModel, points_m: ArrayLike) -> float:
    """Median vertical depth (m) of ``points_m`` (n, 3; OCT frame, z down) below
    the inner cornea: the path in the chamber medium that its index scales
    (an index off by dn/n moves a corrected point by about depth x dn/n). NaN
    when no point lies below the surface."""
    pts = np.asarray(points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_m: expected (n, 3), got {pts.shape}")
    if pts.shape[0] == 0:
        return float("nan")
    up = np.tile([0.0, 0.0, -1.0], (pts.shape[0], 1))
    t_near, t_far = cornea.inner_surface().ray_intersect(pts, up)
    with np.errstate(invalid="ignore"):
        depth = np.fmax(t_near, t_far)  # the upward crossing is the top of the surface
    depth = depth[np.isfinite(depth) & (depth > 0)]
    return float(np.median(depth)) if depth.size else float("nan")


@dataclass(frozen=True)
class SpatialCalibration:
    """Result of :func:`spatially_calibrate_vscan` (OCT frame).

    ``capsule_points_m`` (N, 3) are the corrected posterior-capsule points
    (``capsule_apparent_m`` before correction), ``iris_points_m`` the
    corrected iris points (for the pupil), ``cornea`` the fitted cornea.
    ``capsule_truncated_fraction``: share of the capsule's A-scans that run
    out of the window (what ends them, e.g. a capsule behind lens material,
    may lie deeper).
    """

    ok: bool
    reason: str
    cornea: CorneaModel | None
    capsule_points_m: NDArray[np.float64]
    capsule_apparent_m: NDArray[np.float64]
    iris_points_m: NDArray[np.float64]
    # Fraction of the capsule's A-scans whose structure runs out of the
    # window (:func:`capsule_actors.imaging.segmentation.truncated_fraction`): above a
    # few per cent, image deeper and compare.
    capsule_truncated_fraction: float = 0.0


# After correction the true shapes tell the chamber pieces apart: the
# posterior capsule is a bowl (depth largest in the middle: Hessian trace of
# z(x, y) below -2 / 100 mm), the anterior capsule a dome, the iris flat.
_BOWL_TRACE_PER_M = -2.0 / 0.1
_FLAT_TRACE_PER_M = 2.0 / 0.1


def _hessian_trace(points_m: NDArray[np.float64]) -> float:
    x, y, z = (points_m - points_m.mean(axis=0)).T
    a = np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])
    coef, *_ = np.linalg.lstsq(a, z, rcond=None)
    return float(2.0 * (coef[3] + coef[5]))


def _classify_pieces(pieces: list[NDArray[np.float64]]
                     ) -> tuple[NDArray[np.float64] | None, NDArray[np.float64] | None]:
    """(posterior capsule, iris) among corrected chamber pieces, or None."""
    from capsule_actors.imaging.segmentation import is_posterior_bowl

    big = [p for p in pieces if p.shape[0] >= 10]
    traces = [_hessian_trace(p) for p in big]
    bowls = [p for p in big if is_posterior_bowl(p, _BOWL_TRACE_PER_M)]
    capsule = max(bowls, key=lambda p: float(np.median(p[:, 2]))) if bowls else None
    flats = [p for p, t in zip(big, traces, strict=True)
             if abs(t) < _FLAT_TRACE_PER_M and p is not capsule]
    iris = max(flats, key=lambda p: p.shape[0]) if flats else None
    return capsule, iris


def spatially_calibrate_vscan(
    volume_voxels: ArrayLike, voxel_size_m: ArrayLike, origin_m: ArrayLike,
    cornea_index: float, medium_index: float, lens_index: float = LENS_INDEX,
    display: DisplayScale | None = None, conic_cornea: bool = True,
) -> SpatialCalibration:
    """Step 2 end to end: segment the V-scan, fit the cornea, correct the capsule.

    Every large piece of the chamber layer is corrected; the posterior
    capsule is the deepest one that is bowl-shaped *after* correction (a flat
    iris seen through the cornea can look curved, the corrected one does not)
    and the iris the largest flat one. When the posterior capsule is out of
    the imaging window (e.g. a gel-filled eye with a 9.4 mm window), ``ok``
    is False rather than another surface passed off as the capsule.

    Parameters
    ----------
    volume_voxels, voxel_size_m, origin_m
        The V-scan as in :func:`capsule_actors.imaging.segmentation.segment_vscan`.
    cornea_index : float
        Known cornea index (paper: 1.38 human, 1.45 acrylic).
    medium_index : float
        Chamber medium index from the in-situ refractive calibration.
    lens_index : float
        Index of lens material found in front of the posterior capsule
        (a pig eye's residual lens; paper Table II: 1.40).
    display : DisplayScale, optional
        The volume's display scale: edges are then corrected for the dB
        display's bias (:func:`capsule_actors.imaging.segmentation.segment_vscan`).
    conic_cornea : bool
        Fit conics of revolution to the cornea where the data support them
        (:func:`fit_cornea`); False: spheres only.
    """
    from capsule_actors.imaging.segmentation import segment_vscan, truncated_fraction

    _check_index("cornea_index", cornea_index)
    _check_index("medium_index", medium_index)
    empty = np.zeros((0, 3))
    seg = segment_vscan(volume_voxels, voxel_size_m, origin_m, display=display)
    if not seg.ok:
        return SpatialCalibration(False, f"segmentation: {seg.reason}", None, empty, empty, empty)
    cornea = fit_cornea(seg.cornea_outer.points_m, seg.cornea_inner.points_m, cornea_index,
                        conic_cornea)
    if not cornea.ok:
        return SpatialCalibration(False, f"cornea fit: {cornea.reason}", cornea, empty, empty,
                                  empty)
    corrected, apparent = [], []
    for piece in seg.chamber_pieces:
        c = correct_vscan_points(piece.points_m, cornea, medium_index, piece.lead_z_m,
                                 lens_index)
        corrected.append(c.points_m[c.valid])
        apparent.append(piece.points_m[c.valid])
    capsule, iris = _classify_pieces(corrected)
    if capsule is None:
        return SpatialCalibration(False, "no chamber layer is shaped like a posterior capsule "
                                  "(out of the imaging window?)", cornea, empty, empty,
                                  empty if iris is None else iris)
    k = next(i for i, c in enumerate(corrected) if c is capsule)
    return SpatialCalibration(True, "", cornea, capsule, apparent[k],
                              empty if iris is None else iris,
                              truncated_fraction(seg.chamber_pieces[k]))
