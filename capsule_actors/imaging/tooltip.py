"""Tooltip detection in a transpupillary OCT volume (paper, Sec. III-A).

The pre-operative coordinate registration needs, for each robot pose, the
tooltip position and the tool axis as the OCT sees them. The paper's recipe:

1. separate the tool from the background by intensity thresholding;
2. principal component analysis of the tool point cloud gives a first axis,
   refined by Gauss-Newton;
3. "since the tool pose is not necessarily horizontal, the tooltip position
   was calculated by considering the radius of the circle fit along the tool
   orientation".

Here the refinement is a Gauss-Newton fit of a cylinder (axis line and
radius) to the tool's visible surface, so the circle fit and the axis are one
estimate; the tip is the point of that axis where the visible shaft ends.

A metal tool is opaque: each A-scan that hits it sees one bright interface
(the top of the shaft) and a shadow below. Before fitting, every A-scan of the
tool is reduced to one sub-voxel surface point (parabolic interpolation
around its brightest voxel), which is more precise than using every voxel
above the threshold and immune to speckle voxels above the shaft.

Registration is done with the tool in air (no eye in the beam), so the
apparent volume is the true one and no refraction correction is needed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

# Automatic threshold: background median + this many robust sigmas, and at
# least this fraction of the way from the background to the brightest voxel.
_NOISE_SIGMAS = 6.0
_PEAK_FRACTION = 0.25
# A tool needs enough A-scans on it to give an axis and a radius: 5
# parameters, and a margin for outlier rejection.
MIN_SURFACE_POINTS = 30
_GN_MAX_ITERATIONS = 50
_GN_STEP_TOL = 1e-12
_OUTLIER_SIGMAS = 3.0
_MAX_REFITS = 3


@dataclass(frozen=True)
class TooltipDetection:
    """Result of :func:`detect_tooltip`, in the (apparent) OCT frame.

    ``tip_m`` (3,) is the tooltip on the tool axis, ``axis`` (3,) the unit
    tool direction pointing out of the tip, ``radius_m`` the fitted shaft
    radius, ``n_points`` the number of A-scan surface points used and
    ``residual_m`` the RMS distance of those points from the fitted cylinder.
    When ``ok`` is False, ``reason`` says why and the arrays are NaN.
    """

    ok: bool
    reason: str
    tip_m: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    axis: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    radius_m: float = float("nan")
    n_points: int = 0
    residual_m: float = float("nan")


def _validate_volume(
    volume_voxels: ArrayLike, voxel_size_m: ArrayLike, origin_m: ArrayLike
) -> tuple[NDArray, NDArray[np.float64], NDArray[np.float64]]:
    vol = np.asarray(volume_voxels)
    if vol.ndim != 3 or min(vol.shape) < 2:
        raise ValueError(f"volume_voxels: expected a 3-D array (nx, ny, nz), got {vol.shape}")
    if vol.dtype.kind not in "uif":
        raise ValueError(f"volume_voxels: expected a numeric dtype, got {vol.dtype}")
    vox = np.asarray(voxel_size_m, dtype=np.float64)
    org = np.asarray(origin_m, dtype=np.float64)
    if vox.shape != (3,) or not np.all(np.isfinite(vox)) or not np.all(vox > 0):
        raise ValueError(f"voxel_size_m: expected three positive sizes, got {vox}")
    if org.shape != (3,) or not np.all(np.isfinite(org)):
        raise ValueError(f"origin_m: expected finite (3,), got {org}")
    if vol.dtype.kind == "f" and not np.all(np.isfinite(vol)):
        raise ValueError("volume_voxels: contains non-finite values")
    return vol, vox, org


def automatic_threshold(volume: NDArray) -> float:
    """Intensity threshold separating bright interfaces from speckle.

    Background level and spread from the median and the median absolute
    deviation (robust because interfaces are a small fraction of the
    voxels); the threshold is ``_NOISE_SIGMAS`` robust sigmas above the
    background, and at least ``_PEAK_FRACTION`` of the way to the maximum.
    """
    # Every other voxel per axis is plenty for two order statistics and an
    # eighth of the work.
    sample = np.asarray(volume[::2, ::2, ::2], dtype=np.float64)
    med = float(np.median(sample))
    sigma = 1.4826 * float(np.median(np.abs(sample - med)))
    peak = float(np.max(volume))
    return max(med + _NOISE_SIGMAS * sigma, med + _PEAK_FRACTION * (peak - med))


def _perpendicular_basis(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    return e1, e2


def _cylinder_residuals(
    theta: NDArray[np.float64],
    points: NDArray[np.float64],
    frame: tuple[NDArray[np.float64], ...],
) -> NDArray[np.float64]:
    c0, a0, e1, e2 = frame
    a = a0 + theta[2] * e1 + theta[3] * e2
    a = a / np.linalg.norm(a)
    c = c0 + theta[0] * e1 + theta[1] * e2
    rel = points - c
    perp = rel - np.outer(rel @ a, a)
    return np.linalg.norm(perp, axis=1) - theta[4]


def fit_cylinder_gauss_newton(
    points_m: NDArray[np.float64], axis0: NDArray[np.float64], center0_m: NDArray[np.float64],
    radius0_m: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], float, NDArray[np.float64], bool]:
    """Gauss-Newton fit of a cylinder to surface points (paper: PCA + Gauss-Newton).

    Parameters are two offsets of the axis line in the plane perpendicular to
    the initial axis, two small tilts of the axis and the radius. The
    Jacobian is by central differences (5 parameters). Returns ``(center_m,
    axis, radius_m, residuals_m, converged)``.
    """
    e1, e2 = _perpendicular_basis(axis0)
    frame = (center0_m, axis0, e1, e2)
    theta = np.array([0.0, 0.0, 0.0, 0.0, radius0_m])
    scale = max(radius0_m, 1e-6)
    steps = np.array([scale, scale, 1.0, 1.0, scale]) * 1e-6
    converged = False
    for _ in range(_GN_MAX_ITERATIONS):
        r = _cylinder_residuals(theta, points_m, frame)
        jac = np.empty((r.size, 5))
        for k in range(5):
            dt = np.zeros(5)
            dt[k] = steps[k]
            jac[:, k] = (_cylinder_residuals(theta + dt, points_m, frame)
                         - _cylinder_residuals(theta - dt, points_m, frame)) / (2 * steps[k])
        step, *_ = np.linalg.lstsq(jac, -r, rcond=None)
        theta = theta + step
        if np.max(np.abs(step / np.array([scale, scale, 1.0, 1.0, scale]))) < _GN_STEP_TOL**0.5:
            converged = True
            break
    a = axis0 + theta[2] * e1 + theta[3] * e2
    a = a / np.linalg.norm(a)
    c = center0_m + theta[0] * e1 + theta[1] * e2
    res = _cylinder_residuals(theta, points_m, frame)
    return c, a, float(theta[4]), res, converged


def _pca_axis(points: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    return centroid, vt[0]


def _distance_to_box(p: NDArray[np.float64], lo: NDArray[np.float64],
                     hi: NDArray[np.float64]) -> float:
    return float(np.min(np.concatenate([p - lo, hi - p])))


def detect_tooltip(
    volume_voxels: ArrayLike,
    voxel_size_m: ArrayLike,
    origin_m: ArrayLike,
    threshold: float | None = None,
    axis_hint: ArrayLike | None = None,
) -> TooltipDetection:
    """Detect the tooltip and tool axis in one V-scan (paper, Sec. III-A).

    Parameters
    ----------
    volume_voxels : array_like, shape (nx, ny, nz), numeric
        OCT intensities; x, y lateral (galvo), z depth.
    voxel_size_m : array_like, shape (3,)
        Voxel spacing (m) along x, y, z.
    origin_m : array_like, shape (3,)
        Position (m, OCT frame) of voxel ``(0, 0, 0)``.
    threshold : float, optional
        Intensity threshold for the tool; default :func:`automatic_threshold`.
    axis_hint : array_like, shape (3,), optional
        Rough tool direction (e.g. the nominal forward kinematics mapped into
        the OCT frame); only its sign is used, to tell the tip from the shaft.
        Without it the end of the shaft nearer a face of the volume is taken
        as where the tool enters, the other as the tip.

    Returns
    -------
    TooltipDetection
        ``ok`` False with a ``reason`` when no tool is found, too few
        A-scans see it, the fit diverges, or the tip cannot be told from the
        shaft.
    """
    vol, vox, org = _validate_volume(volume_voxels, voxel_size_m, origin_m)
    hint = None
    if axis_hint is not None:
        hint = np.asarray(axis_hint, dtype=np.float64)
        if hint.shape != (3,) or not np.all(np.isfinite(hint)) or np.linalg.norm(hint) == 0:
            raise ValueError(f"axis_hint: expected a finite non-zero (3,), got {hint}")
    if threshold is not None and not np.isfinite(threshold):
        raise ValueError(f"threshold: expected a finite number, got {threshold}")
    thr = automatic_threshold(vol) if threshold is None else float(threshold)
    seen = _tool_columns(vol, thr)
    if seen is None:
        return TooltipDetection(False, f"no voxel above the threshold {thr:.3g}")
    pts = _column_surface_points(vol, seen, thr, vox, org)
    return _fit_tool(pts, seen, vol.shape, vox, org, hint)


def _tool_columns(vol: NDArray, thr: float) -> NDArray[np.bool_] | None:
    """A-scans that see the tool: the largest 8-connected patch of columns whose
    brightest voxel exceeds ``thr`` (isolated speckle columns fall away)."""
    colmax = vol.max(axis=2).astype(np.float64)
    # The brightest of ~1000 speckle voxels is itself a random variable: the
    # columns' maxima (mostly background) give its spread.
    med = float(np.median(colmax))
    sigma = 1.4826 * float(np.median(np.abs(colmax - med)))
    seen = colmax > max(thr, med + _NOISE_SIGMAS * sigma)
    labels, n = ndimage.label(seen, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        return None
    sizes = np.bincount(labels.ravel())[1:]
    return labels == (1 + int(np.argmax(sizes)))


def _column_surface_points(vol: NDArray, seen: NDArray[np.bool_], thr: float,
                           vox: NDArray[np.float64], org: NDArray[np.float64]
                           ) -> NDArray[np.float64]:
    """One sub-voxel point per tool A-scan: its brightest voxel (the opaque metal
    is far brighter than any speckle and shadows everything below), refined by a
    parabola through the voxel and its neighbours."""
    ii, jj = np.nonzero(seen)
    nz = vol.shape[2]
    cols = vol[ii, jj, :].astype(np.float64)
    k = np.clip(np.argmax(cols, axis=1), 1, nz - 2)
    r = np.arange(k.size)
    delta = _parabola_offset(cols[r, k - 1], cols[r, k], cols[r, k + 1])
    idx = np.column_stack([ii.astype(np.float64), jj.astype(np.float64), k + delta])
    return org + idx * vox


def _parabola_offset(y0: NDArray, y1: NDArray, y2: NDArray) -> NDArray[np.float64]:
    den = y0 - 2.0 * y1 + y2
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(den < 0, 0.5 * (y0 - y2) / den, 0.0)
    return np.clip(delta, -0.5, 0.5)


def _fit_tool(
    pts: NDArray[np.float64], seen: NDArray[np.bool_], shape: tuple[int, ...],
    vox: NDArray[np.float64],
    org: NDArray[np.float64], hint: NDArray[np.float64] | None,
) -> TooltipDetection:
    if pts.shape[0] < MIN_SURFACE_POINTS:
        return TooltipDetection(False, f"only {pts.shape[0]} A-scans see the tool "
                                f"(need {MIN_SURFACE_POINTS})", n_points=int(pts.shape[0]))
    centroid, axis0 = _pca_axis(pts)
    rel = pts - centroid
    r0 = float(np.median(np.linalg.norm(rel - np.outer(rel @ axis0, axis0), axis=1)))
    keep = np.ones(pts.shape[0], dtype=bool)
    for _ in range(_MAX_REFITS):
        c, a, radius, res, converged = fit_cylinder_gauss_newton(
            pts[keep], axis0, centroid, max(r0, float(vox.min())))
        if not converged or not np.isfinite(radius) or radius <= 0:
            return TooltipDetection(False, "cylinder fit did not converge",
                                    n_points=int(keep.sum()))
        rms = float(np.sqrt(np.mean(res**2)))
        all_res = _cylinder_residuals_world(pts, c, a, radius)
        new_keep = np.abs(all_res) <= max(_OUTLIER_SIGMAS * rms, float(vox.min()))
        new_keep &= _incidence_cos(pts, c, a) >= _MIN_INCIDENCE_COS
        if new_keep.sum() < MIN_SURFACE_POINTS:
            return TooltipDetection(False, "too few points left after outlier rejection",
                                    n_points=int(new_keep.sum()))
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
        axis0, centroid, r0 = a, c, radius
    t = (pts[keep] - c) @ a
    lo = org
    hi = org + (np.array(shape, dtype=np.float64) - 1.0) * vox
    t_hi = _shaft_end(t.max(), +1.0, c, a, radius, seen, vox, org, shape[2])
    t_lo = -_shaft_end(-t.min(), -1.0, c, a, radius, seen, vox, org, shape[2])
    end_hi = c + t_hi * a
    end_lo = c + t_lo * a
    if hint is not None:
        sign = 1.0 if float(a @ hint) >= 0 else -1.0
    else:
        d_hi, d_lo = _distance_to_box(end_hi, lo, hi), _distance_to_box(end_lo, lo, hi)
        if abs(d_hi - d_lo) < 2.0 * float(vox.max()):
            return TooltipDetection(False, "both ends of the tool are equally far from the "
                                    "volume faces: pass axis_hint", n_points=int(keep.sum()))
        sign = 1.0 if d_hi > d_lo else -1.0
    axis = sign * a
    tip = end_hi if sign > 0 else end_lo
    # The visible end of the shaft is the tip only if the volume did not cut it.
    margin = 2.0 * float(max(vox[0], vox[1]))
    if _distance_to_box(tip[:2], lo[:2] + margin, hi[:2] - margin) < 0:
        return TooltipDetection(False, "the tip is at the edge of the field of view",
                                n_points=int(keep.sum()))
    return TooltipDetection(True, "", tip, axis, radius, int(keep.sum()),
                            float(np.sqrt(np.mean(res**2))))


# Only A-scans whose lateral position is within this fraction of the shaft's
# lateral half-width bracket the end: nearer the silhouette the beam grazes
# the shaft and whether it registers is decided by noise, not by the end.
_END_CORE_FRACTION = 0.7


def _shaft_end(
    t_seen_max: float, sign: float, c: NDArray[np.float64], a: NDArray[np.float64],
    radius: float, seen: NDArray[np.bool_], vox: NDArray[np.float64],
    org: NDArray[np.float64], depth_n: int,
) -> float:
    """Sub-sample position of one end of the visible shaft along ``sign * a``.

    The lateral grid samples the end coarsely (one A-scan step), but the
    fitted cylinder says, for every A-scan, where along the axis its beam
    would meet the shaft. A-scans that saw the tool bound the end from below
    (``t_seen_max``); A-scans in the shaft's core whose beam would meet the
    infinite cylinder further out, yet saw nothing, bound it from above.
    Rows of A-scans cross the end at different phases, so the bracket is much
    narrower than a step; its midpoint is returned (``sign`` = -1 measures the
    other end, with ``t`` negated).
    """
    nx, ny = seen.shape
    xs = org[0] + vox[0] * np.arange(nx)
    ys = org[1] + vox[1] * np.arange(ny)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    # Vertical beam x = (gx, gy, z): distance to the axis line is minimised
    # at the beam's closest approach; hit where it equals the radius.
    w = np.stack([gx - c[0], gy - c[1], np.full_like(gx, org[2] - c[2])], axis=-1)
    ez = np.array([0.0, 0.0, 1.0])
    dp = ez - a[2] * a
    wp = w - (w @ a)[..., None] * a
    qa = float(dp @ dp)
    if qa < 1e-12:
        return t_seen_max
    qb = 2.0 * (wp @ dp)
    qc = np.sum(wp * wp, axis=-1) - radius**2
    disc = qb * qb - 4.0 * qa * qc
    lateral = np.linalg.norm(wp - (wp @ dp)[..., None] * dp / qa, axis=-1)
    core = lateral <= _END_CORE_FRACTION * radius
    with np.errstate(invalid="ignore"):
        z_hit = (-qb - np.sqrt(np.where(disc >= 0, disc, np.nan))) / (2.0 * qa)
    t_hit = sign * (w @ a + z_hit * a[2])
    z_hit = org[2] + z_hit
    # The beam must meet the cylinder inside the imaged depth, away from its ends.
    in_depth = (z_hit > org[2] + 2 * vox[2]) & (z_hit < org[2] + (depth_n - 3) * vox[2])
    beyond = core & in_depth & ~seen & np.isfinite(t_hit) & (t_hit > t_seen_max)
    if not np.any(beyond):
        return t_seen_max
    return 0.5 * (t_seen_max + float(np.min(t_hit[beyond])))


# Where the beam grazes the shaft the lateral point-spread smears the surface
# over depth (the OCT draws it shallower by up to ~100 um at 70+ degrees
# incidence); only A-scans within ~53 degrees (around the shaft) of its top
# line are fitted.
_MIN_INCIDENCE_COS = 0.6


def _incidence_cos(pts: NDArray[np.float64], c: NDArray[np.float64],
                   a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Cosine of each point's angle around the shaft from its top line (the
    generator nearest the OCT, where the beam meets the surface most squarely)."""
    up = -(np.array([0.0, 0.0, 1.0]) - a[2] * a)
    n_up = np.linalg.norm(up)
    if n_up < 1e-9:  # shaft along the beam: every generator is alike
        return np.ones(pts.shape[0])
    rel = pts - c
    radial = rel - np.outer(rel @ a, a)
    nrm = np.linalg.norm(radial, axis=1)
    return (radial @ (up / n_up)) / np.where(nrm > 0, nrm, 1.0)


def _cylinder_residuals_world(
    pts: NDArray[np.float64], c: NDArray[np.float64], a: NDArray[np.float64], radius: float
) -> NDArray[np.float64]:
    rel = pts - c
    return np.linalg.norm(rel - np.outer(rel @ a, a), axis=1) - radius
