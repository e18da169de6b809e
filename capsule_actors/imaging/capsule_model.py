"""Ellipsoidal capsule model (paper, Sec. IV Step 2 and Step 4, Sec. V).

The corrected posterior-capsule point cloud from the transpupillary V-scan is
fitted with an ellipsoid "with prior knowledge of the pupil location"; the
model is later updated with intraocular (equatorial) points measured by the
fibre probe.

Through the pupil only a cap around the posterior pole is visible, and an
unconstrained ellipsoid through a cap is ill-posed (the equatorial radii and
the centre's depth trade off freely). The fit here is a maximum a posteriori
least-squares problem (Levenberg-Marquardt):

* data: the first-order geometric distance of each point to the surface,
  ``(|u|^2 - 1) / |grad |u|^2|`` with ``u = R^T (p - c) / r``, divided by the
  point noise ``point_sigma_m`` (optionally weighted per point);
* pupil prior: the capsule's symmetry axis (local z) is parallel to the pupil
  axis and passes through the pupil centre (the bag sits behind the pupil);
* shape prior (:class:`CapsulePrior`): equatorial and axial radii near
  anatomical values, and the two equatorial radii nearly equal (a spheroid).

With points all around the surface the data dominate and the prior only
breaks ties; with a cap it supplies what the cap cannot. Adding equatorial
points (:func:`update_capsule_fit`) pins the equatorial radii down.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from capsule_actors.geometry import Ellipsoid

# Nine ellipsoid parameters; fewer points cannot determine them without a prior.
MIN_POINTS_FREE = 9
MIN_POINTS_WITH_PRIOR = 6
_OUTLIER_SIGMAS = 4.0
_MAX_ROUNDS = 3
DEFAULT_POINT_SIGMA_M = 20e-6  # corrected V-scan points: ~axial pixel x 2


@dataclass(frozen=True)
class CapsulePrior:
    """Anatomical prior of the capsular bag (SI), a spheroid about the pupil axis.

    Defaults describe an adult human capsular bag loosely (equatorial
    diameter ~9 mm, thickness ~4.5 mm) with wide sigmas, so a different bag
    (the 8 x 5.5 mm phantom, a pig eye) is still within about one sigma; the
    data, not the prior, decide every radius they can see.
    """

    equatorial_radius_m: float = 4.5e-3
    axial_radius_m: float = 2.25e-3
    equatorial_sigma_m: float = 0.75e-3
    axial_sigma_m: float = 0.75e-3
    # The two equatorial radii differ by at most a few percent in a bag.
    asymmetry_sigma_m: float = 0.1e-3
    # The bag is centred behind the pupil to about a few tenths of a mm ...
    center_offset_sigma_m: float = 0.3e-3
    # ... and its axis follows the pupil axis to a few degrees.
    axis_sigma_rad: float = float(np.deg2rad(3.0))

    def __post_init__(self) -> None:
        for name in ("equatorial_radius_m", "axial_radius_m", "equatorial_sigma_m",
                     "axial_sigma_m", "asymmetry_sigma_m", "center_offset_sigma_m",
                     "axis_sigma_rad"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive finite value, got {v}")


@dataclass(frozen=True)
class CapsuleFit:
    """Result of :func:`fit_capsule_ellipsoid` / :func:`update_capsule_fit`.

    ``ellipsoid`` is in the frame of the points (OCT frame); local z is the
    capsule axis. ``residual_rms_m`` is the RMS exact distance of the inlier
    points to it. The inputs (points, weights, pupil, prior) are kept so the
    fit can be updated.
    """

    ok: bool
    reason: str
    ellipsoid: Ellipsoid | None
    residual_rms_m: float
    n_points: int
    points_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    weights: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    inliers: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    pupil_center_m: NDArray[np.float64] | None = None
    pupil_axis: NDArray[np.float64] | None = None
    prior: CapsulePrior | None = None
    point_sigma_m: float = DEFAULT_POINT_SIGMA_M


def _as_points(name: str, value: ArrayLike) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values (drop invalid rows first)")
    return arr


def _rotation_with_z(axis: NDArray[np.float64]) -> NDArray[np.float64]:
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = helper - (helper @ z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _algebraic_ellipsoid(p: NDArray[np.float64]) -> Ellipsoid | None:
    """Ellipsoid from the general quadric through the points (SVD null vector)."""
    s = p.std(axis=0).max()
    m = p.mean(axis=0)
    q = (p - m) / s
    x, y, z = q.T
    d = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z,
                         2 * x, 2 * y, 2 * z, np.ones_like(x)])
    _, _, vt = np.linalg.svd(d, full_matrices=False)
    v = vt[-1]
    a = np.array([[v[0], v[3], v[4]], [v[3], v[1], v[5]], [v[4], v[5], v[2]]])
    b = v[6:9]
    if np.linalg.det(a) == 0:
        return None
    c = -np.linalg.solve(a, b)
    k = c @ a @ c - v[9]
    evals, evecs = np.linalg.eigh(a / k if k != 0 else a)
    if k == 0 or not np.all(evals > 0):
        return None
    rot = evecs if np.linalg.det(evecs) > 0 else evecs * np.array([1, 1, -1])
    return Ellipsoid(m + c * s, s / np.sqrt(evals), rot)


def _pack(e: Ellipsoid) -> NDArray[np.float64]:
    return np.concatenate([e.center_m, Rotation.from_matrix(e.rotation).as_rotvec(),
                           np.log(e.radii_m)])


def _unpack(x: NDArray[np.float64]) -> tuple[NDArray, NDArray, NDArray]:
    return x[:3], Rotation.from_rotvec(x[3:6]).as_matrix(), np.exp(x[6:9])


def _data_residuals(x: NDArray[np.float64], p: NDArray[np.float64]) -> NDArray[np.float64]:
    c, rot, r = _unpack(x)
    u = ((p - c) @ rot) / r
    g = np.linalg.norm(u / r, axis=1)  # |grad |u|^2| / 2
    return (np.sum(u * u, axis=1) - 1.0) / (2.0 * np.maximum(g, 1e-12))


def _prior_residuals(x: NDArray[np.float64], prior: CapsulePrior | None,
                     pc: NDArray[np.float64] | None,
                     pa: NDArray[np.float64] | None) -> NDArray[np.float64]:
    c, rot, r = _unpack(x)
    out = []
    if pa is not None:
        ax_sigma = prior.axis_sigma_rad if prior is not None else CapsulePrior().axis_sigma_rad
        out.append(np.cross(rot[:, 2], pa) / ax_sigma)
        if pc is not None:
            off = c - pc
            perp = off - (off @ pa) * pa
            c_sigma = (prior.center_offset_sigma_m if prior is not None
                       else CapsulePrior().center_offset_sigma_m)
            out.append(perp / c_sigma)
    if prior is not None:
        out.append(np.array([
            (r[0] - prior.equatorial_radius_m) / prior.equatorial_sigma_m,
            (r[1] - prior.equatorial_radius_m) / prior.equatorial_sigma_m,
            (r[2] - prior.axial_radius_m) / prior.axial_sigma_m,
            (r[0] - r[1]) / prior.asymmetry_sigma_m,
        ]))
    return np.concatenate(out) if out else np.zeros(0)


def _initial(p: NDArray[np.float64], prior: CapsulePrior | None,
             pc: NDArray[np.float64] | None, pa: NDArray[np.float64] | None) -> Ellipsoid | None:
    if prior is None and pa is None:
        return _algebraic_ellipsoid(p)
    pr = prior if prior is not None else CapsulePrior()
    if pa is None:
        _, _, vt = np.linalg.svd(p - p.mean(axis=0), full_matrices=False)
        axis = vt[2] if vt[2][2] >= 0 else -vt[2]
    else:
        axis = pa
    base = pc if pc is not None else p.mean(axis=0)
    depth = (p - base) @ axis
    # The deepest points are near the posterior pole; the centre lies one
    # axial radius in front of it, on the pupil axis.
    centre = base + (float(np.max(depth)) - pr.axial_radius_m) * axis
    radii = np.array([pr.equatorial_radius_m, pr.equatorial_radius_m, pr.axial_radius_m])
    return Ellipsoid(centre, radii, _rotation_with_z(axis))


def _check_geometry(p: NDArray[np.float64], constrained: bool) -> str:
    need = MIN_POINTS_WITH_PRIOR if constrained else MIN_POINTS_FREE
    if p.shape[0] < need:
        return f"need at least {need} points, got {p.shape[0]}"
    sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    if sv[1] < 1e-6 * sv[0] or sv[0] == 0:
        return "points are collinear (or identical)"
    if not constrained and sv[2] < 1e-6 * sv[0]:
        return "points are coplanar: an ellipsoid is undetermined without a prior"
    return ""


def fit_capsule_ellipsoid(
    points_m: ArrayLike,
    pupil_center_m: ArrayLike | None = None,
    pupil_axis: ArrayLike | None = None,
    prior: CapsulePrior | None = None,
    weights: ArrayLike | None = None,
    point_sigma_m: float = DEFAULT_POINT_SIGMA_M,
    initial: Ellipsoid | None = None,
) -> CapsuleFit:
    """Least-squares ellipsoid fit to capsule points with the pupil prior.

    Parameters
    ----------
    points_m : array_like, shape (N, 3)
        Corrected capsule points (m), OCT frame.
    pupil_center_m : array_like, shape (3,), optional
        Pupil centre (m); constrains the capsule axis to pass through it.
    pupil_axis : array_like, shape (3,), optional
        Pupil (eye) axis, pointing into the eye; constrains the capsule axis.
    prior : CapsulePrior, optional
        Shape prior; with a cap of points pass it (and the pupil).
    weights : array_like, shape (N,), optional
        Per-point weights (default 1).
    point_sigma_m : float
        Standard deviation of a point's distance to the surface.
    initial : Ellipsoid, optional
        Starting ellipsoid; default from the prior/pupil, else the algebraic fit.

    Returns
    -------
    CapsuleFit
        ``ok`` False with ``reason`` on too few, collinear or (unconstrained)
        coplanar points, or when the fit fails to converge to an ellipsoid.
    """
    p = _as_points("points_m", points_m)
    w = np.ones(p.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (p.shape[0],) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"weights: expected ({p.shape[0]},) non-negative, got {w.shape}")
    if not (np.isfinite(point_sigma_m) and point_sigma_m > 0):
        raise ValueError(f"point_sigma_m: expected > 0, got {point_sigma_m}")
    pc = None if pupil_center_m is None else np.asarray(pupil_center_m, dtype=np.float64)
    if pc is not None and (pc.shape != (3,) or not np.all(np.isfinite(pc))):
        raise ValueError(f"pupil_center_m: expected finite (3,), got {pc}")
    pa = None
    if pupil_axis is not None:
        pa = np.asarray(pupil_axis, dtype=np.float64)
        if pa.shape != (3,) or not np.all(np.isfinite(pa)) or np.linalg.norm(pa) == 0:
            raise ValueError(f"pupil_axis: expected finite non-zero (3,), got {pa}")
        pa = pa / np.linalg.norm(pa)
    store = dict(points_m=p, weights=w, pupil_center_m=pc, pupil_axis=pa, prior=prior,
                 point_sigma_m=point_sigma_m)
    constrained = prior is not None or pa is not None
    why = _check_geometry(p, constrained)
    if why:
        return CapsuleFit(False, why, None, float("nan"), int(p.shape[0]), **store)
    start = initial if initial is not None else _initial(p, prior, pc, pa)
    if start is None:
        return CapsuleFit(False, "algebraic fit is not an ellipsoid: pass a prior",
                          None, float("nan"), int(p.shape[0]), **store)
    return _solve(p, w, start, **store)


def _solve(p: NDArray[np.float64], w: NDArray[np.float64], start: Ellipsoid, *,
           points_m: NDArray, weights: NDArray, pupil_center_m: NDArray | None,
           pupil_axis: NDArray | None, prior: CapsulePrior | None,
           point_sigma_m: float) -> CapsuleFit:
    store = dict(points_m=points_m, weights=weights, pupil_center_m=pupil_center_m,
                 pupil_axis=pupil_axis, prior=prior, point_sigma_m=point_sigma_m)
    keep = w > 0
    x = _pack(start)
    ok = False
    for _ in range(_MAX_ROUNDS):
        sw = np.sqrt(w[keep]) / point_sigma_m
        pk = p[keep]

        def fun(xx: NDArray[np.float64], pk: NDArray = pk, sw: NDArray = sw) -> NDArray:
            return np.concatenate([sw * _data_residuals(xx, pk),
                                   _prior_residuals(xx, prior, pupil_center_m, pupil_axis)])

        # Tolerances 1e-10: the MAP cost has a flat valley along the radii a
        # cap cannot see; at 1e-12 LM could use up max_nfev there without a
        # relative cost change it can resolve (measured: phantom seed 1, cost
        # 180.41750 at 4000 evaluations vs 180.41750 converged at 1e-10).
        sol = least_squares(fun, x, method="lm", xtol=1e-10, ftol=1e-10, max_nfev=4000)
        x, ok = sol.x, bool(sol.success)
        d = _data_residuals(x, p)
        rms = float(np.sqrt(np.mean(d[keep] ** 2)))
        new_keep = (w > 0) & (np.abs(d) <= max(_OUTLIER_SIGMAS * rms, 3 * point_sigma_m))
        if new_keep.sum() < MIN_POINTS_WITH_PRIOR or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    c, rot, r = _unpack(x)
    if not (ok and np.all(np.isfinite(x))):
        return CapsuleFit(False, "Levenberg-Marquardt did not converge", None, float("nan"),
                          int(keep.sum()), inliers=keep, **store)
    ell = Ellipsoid(c, r, rot)
    rms = float(np.sqrt(np.mean(ell.signed_distance(p[keep]) ** 2)))
    return CapsuleFit(True, "", ell, rms, int(keep.sum()), inliers=keep, **store)


def update_capsule_fit(
    fit: CapsuleFit,
    intraocular_points_m: ArrayLike,
    intraocular_weight: float = 1.0,
) -> CapsuleFit:
    """Refit the capsule with intraocular (equatorial) points added (paper, Sec. V).

    Parameters
    ----------
    fit : CapsuleFit
        A previous fit; its points, weights, pupil and prior are reused and
        its ellipsoid is the starting point.
    intraocular_points_m : array_like, shape (M, 3)
        Capsule points from the fibre probe (Eq. tissueEst), OCT frame.
    intraocular_weight : float
        Weight of each new point relative to a V-scan point (e.g. the ratio
        of their variances).
    """
    q = _as_points("intraocular_points_m", intraocular_points_m)
    if not (np.isfinite(intraocular_weight) and intraocular_weight > 0):
        raise ValueError(f"intraocular_weight: expected > 0, got {intraocular_weight}")
    p = np.concatenate([fit.points_m, q])
    w = np.concatenate([fit.weights, np.full(q.shape[0], float(intraocular_weight))])
    if fit.ellipsoid is None:
        return fit_capsule_ellipsoid(p, fit.pupil_center_m, fit.pupil_axis, fit.prior, w,
                                     fit.point_sigma_m)
    out = _solve(p, w, fit.ellipsoid, points_m=p, weights=w,
                 pupil_center_m=fit.pupil_center_m, pupil_axis=fit.pupil_axis,
                 prior=fit.prior, point_sigma_m=fit.point_sigma_m)
    return replace(out)


# ---------------------------------------------------------------- pupil


@dataclass(frozen=True)
class Pupil:
    """Result of :func:`estimate_pupil`: ``center_m`` (3,), ``axis`` (3,) unit
    normal of the iris plane pointing into the eye (+z of the OCT), ``radius_m``
    and ``plane_rms_m`` (RMS distance of the iris points to their plane)."""

    ok: bool
    reason: str
    center_m: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    axis: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    radius_m: float = float("nan")
    plane_rms_m: float = float("nan")


_PUPIL_BINS = 36


def estimate_pupil(iris_points_m: ArrayLike, inside_points_m: ArrayLike) -> Pupil:
    """Pupil centre and axis from corrected iris points (paper, Sec. VI-C).

    The iris front face is fitted with a plane (SVD); its normal is the
    pupil axis. Around a rough centre (``inside_points_m``, e.g. the capsule
    seen through the pupil, projected on the plane) the innermost iris point
    in each of ``_PUPIL_BINS`` angular sectors lies on the pupil margin; a
    circle fitted to them (linear least squares, in the plane) gives the
    pupil centre and radius.
    """
    iris = _as_points("iris_points_m", iris_points_m)
    inside = _as_points("inside_points_m", inside_points_m)
    if iris.shape[0] < 3 * _PUPIL_BINS // 2 or inside.shape[0] < 1:
        return Pupil(False, f"too few points (iris {iris.shape[0]}, inside {inside.shape[0]})")
    centroid = iris.mean(axis=0)
    _, sv, vt = np.linalg.svd(iris - centroid, full_matrices=False)
    if sv[1] < 1e-6 * sv[0]:
        return Pupil(False, "iris points are collinear")
    normal = vt[2] if vt[2][2] >= 0 else -vt[2]
    e1, e2 = vt[0], np.cross(normal, vt[0])
    plane_rms = float(np.sqrt(np.mean(((iris - centroid) @ normal) ** 2)))
    rough = inside.mean(axis=0)
    rel = iris - rough
    u, v = rel @ e1, rel @ e2
    ang = np.arctan2(v, u)
    rad = np.hypot(u, v)
    bins = np.floor((ang + np.pi) / (2 * np.pi) * _PUPIL_BINS).astype(np.int64) % _PUPIL_BINS
    order = np.lexsort((rad, bins))
    first = np.unique(bins[order], return_index=True)[1]
    sel = order[first]
    if sel.size < 8:
        return Pupil(False, f"pupil margin seen in only {sel.size} of {_PUPIL_BINS} sectors")
    a = np.column_stack([2 * u[sel], 2 * v[sel], np.ones(sel.size)])
    b = u[sel] ** 2 + v[sel] ** 2
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    r2 = sol[2] + sol[0] ** 2 + sol[1] ** 2
    if r2 <= 0:
        return Pupil(False, "pupil circle fit failed")
    centre_rel = sol[0] * e1 + sol[1] * e2
    base = rough + centre_rel
    # Put the centre on the iris plane.
    base = base - ((base - centroid) @ normal) * normal
    return Pupil(True, "", base, normal, float(np.sqrt(r2)), plane_rms)
