"""Robot-OCT coordinate registration and kinematic calibration (paper, Sec. III-A).

The tooltip is detected in OCT volumes at N robot poses
(:func:`capsule_actors.imaging.tooltip.detect_tooltip`) and predicted by the forward
kinematics in the base frame. The registration ``oct_from_base`` minimises the
paper's Eq. (error definition) summed over the poses,

.. math::

    e_i = \\begin{bmatrix} p_{o,i} - (R\\,p_{b,i} + p_{ob}) \\\\
                          w\\,(z_{o,i} - R\\,z_{b,i}) \\end{bmatrix},

by Levenberg-Marquardt (``scipy.optimize.least_squares(method="lm")``),
started from the closed-form (Kabsch/SVD) alignment of the tip positions.
``w`` (``orientation_weight_m``) converts an axis difference into metres.

:func:`calibrate_kinematics` extends the fit to the link parameters that the
poses can identify: the candidates are ranked by a column-pivoted QR of the
Jacobian (scaled by each parameter's prior uncertainty, after removing what
the registration itself can absorb), and only those whose effect on the
residuals stands clear of the measurement noise are estimated; the others
keep their nominal values and the result says why.

:func:`choose_registration_poses` picks N well-spread poses within the joint
limits whose tooltip and a length of shaft fall inside the OCT field of view.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from scipy.stats import qmc

from capsule_actors.geometry import apply_rotation, apply_transform, make_transform
from capsule_actors.kinematics import JointLimits, KinematicParams, forward_kinematics

# Default position/orientation weight: a tool-axis error of 1 mrad costs as
# much as 1 um of tip error. Tip detections are good to ~10 um and axes to a
# few mrad, so this keeps the orientation term informative but secondary.
DEFAULT_ORIENTATION_WEIGHT_M = 1e-3
# Poses whose tip residual exceeds this many robust sigmas (and the floor
# below) are treated as failed detections and dropped, at most
# _MAX_REJECTION_ROUNDS times.
_OUTLIER_SIGMAS = 5.0
_OUTLIER_FLOOR_M = 30e-6
_MAX_REJECTION_ROUNDS = 3
# A parameter is identified when the data can shrink its prior uncertainty by
# at least this factor (posterior sigma <= prior sigma / factor).
IDENTIFIABILITY_FACTOR = 3.0

KINEMATIC_PARAMETER_NAMES: tuple[str, ...] = (
    "d1_m", "theta1_offset_rad", "a1_m", "alpha1_rad",
    "d2_m", "theta2_offset_rad", "a2_m", "alpha2_rad",
    "d3_m", "theta3_offset_rad", "a3_m", "alpha3_rad",
    "d4_m", "theta4_offset_rad", "b4_m", "beta4_rad", "a4_m", "alpha4_rad",
)
assert len(KINEMATIC_PARAMETER_NAMES) == 18


@dataclass(frozen=True)
class Registration:
    """Result of :func:`register_robot_to_oct`.

    ``oct_from_base`` (4, 4); ``residual_rms_m`` the RMS tip distance between
    detections and registered FK over the poses used; ``orientation_rms_rad``
    the RMS angle between detected and registered axes; ``n_poses`` the poses
    used and ``inliers`` (N,) which of the given poses they were;
    ``residuals_m`` (N,) each given pose's tip distance.
    """

    ok: bool
    reason: str
    oct_from_base: NDArray[np.float64] = field(default_factory=lambda: np.full((4, 4), np.nan))
    residual_rms_m: float = float("nan")
    orientation_rms_rad: float = float("nan")
    n_poses: int = 0
    inliers: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    residuals_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))


def _as_points(name: str, value: ArrayLike, n: int | None = None) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name}: expected {n} rows like tips_oct_m, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def _unit_rows(name: str, value: NDArray[np.float64]) -> NDArray[np.float64]:
    norms = np.linalg.norm(value, axis=1)
    if np.any(norms < 1e-9):
        raise ValueError(f"{name}: contains a zero vector")
    return value / norms[:, None]


def kabsch(src_m: NDArray[np.float64], dst_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Least-squares rigid transform ``dst_from_src`` (4x4) between point sets (SVD)."""
    cs, cd = src_m.mean(axis=0), dst_m.mean(axis=0)
    h = (src_m - cs).T @ (dst_m - cd)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return make_transform(rot, cd - rot @ cs)


def _params_to_transform(x: NDArray[np.float64]) -> NDArray[np.float64]:
    return make_transform(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:6])


def _transform_to_params(t: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.concatenate([Rotation.from_matrix(t[:3, :3]).as_rotvec(), t[:3, 3]])


def registration_residuals(
    oct_from_base: NDArray[np.float64],
    tips_oct_m: NDArray[np.float64], axes_oct: NDArray[np.float64],
    tips_base_m: NDArray[np.float64], axes_base: NDArray[np.float64],
    orientation_weight_m: float,
) -> NDArray[np.float64]:
    """The paper's per-pose error ``e_i`` (Eq. error definition), shape (N, 6)."""
    pos = tips_oct_m - apply_transform(oct_from_base, tips_base_m)
    ori = orientation_weight_m * (axes_oct - apply_rotation(oct_from_base, axes_base))
    return np.concatenate([pos, ori], axis=1)


def _angles(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1))


def _fit_rigid_lm(
    x0: NDArray[np.float64], po: NDArray[np.float64], zo: NDArray[np.float64],
    pb: NDArray[np.float64], zb: NDArray[np.float64], w: float,
) -> tuple[NDArray[np.float64], bool]:
    def fun(x: NDArray[np.float64]) -> NDArray[np.float64]:
        return registration_residuals(_params_to_transform(x), po, zo, pb, zb, w).ravel()

    sol = least_squares(fun, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15,
                        max_nfev=2000)
    return sol.x, bool(sol.success)


def register_robot_to_oct(
    tips_oct_m: ArrayLike,
    axes_oct: ArrayLike,
    tips_base_m: ArrayLike,
    axes_base: ArrayLike,
    orientation_weight_m: float = DEFAULT_ORIENTATION_WEIGHT_M,
    initial: ArrayLike | None = None,
    reject_outliers: bool = True,
) -> Registration:
    """Register the robot base to the OCT frame from tooltip correspondences.

    Parameters
    ----------
    tips_oct_m, axes_oct : array_like, shape (N, 3)
        Detected tooltips (m) and tool axes in the OCT frame (the paper's
        ``p_{o,i}``, ``z_{o,i}``); axes are normalised here.
    tips_base_m, axes_base : array_like, shape (N, 3)
        Tooltips (m) and axes from forward kinematics in the base frame
        (``p_{b,i}``, ``z_{b,i}``).
    orientation_weight_m : float
        The paper's weight ``w`` (m) between position and orientation error.
    initial : array_like, shape (4, 4), optional
        Starting ``oct_from_base``; default the Kabsch alignment of the tips.
    reject_outliers : bool
        Drop poses whose tip residual exceeds ``_OUTLIER_SIGMAS`` robust
        sigmas (a failed detection) and refit.

    Returns
    -------
    Registration
        ``ok`` False when fewer than 3 poses, collinear tips, or LM failure.
    """
    po = _as_points("tips_oct_m", tips_oct_m)
    n = po.shape[0]
    zo = _unit_rows("axes_oct", _as_points("axes_oct", axes_oct, n))
    pb = _as_points("tips_base_m", tips_base_m, n)
    zb = _unit_rows("axes_base", _as_points("axes_base", axes_base, n))
    if not (np.isfinite(orientation_weight_m) and orientation_weight_m >= 0):
        raise ValueError(f"orientation_weight_m: expected >= 0, got {orientation_weight_m}")
    if n < 3:
        return Registration(False, f"need at least 3 poses, got {n}", n_poses=n)
    sv = np.linalg.svd(pb - pb.mean(axis=0), compute_uv=False)
    if sv[1] < 1e-6 * max(sv[0], 1e-12) or sv[0] == 0:
        return Registration(False, "robot tip positions are collinear", n_poses=n)
    if initial is None:
        t0 = kabsch(pb, po)
    else:
        t0 = np.asarray(initial, dtype=np.float64)
        if t0.shape != (4, 4) or not np.all(np.isfinite(t0)):
            raise ValueError(f"initial: expected a finite (4, 4) transform, got {t0.shape}")
    x = _transform_to_params(t0)
    keep = np.ones(n, dtype=bool)
    success = False
    for _ in range(_MAX_REJECTION_ROUNDS + 1):
        x, success = _fit_rigid_lm(x, po[keep], zo[keep], pb[keep], zb[keep],
                                   orientation_weight_m)
        dist = np.linalg.norm(po - apply_transform(_params_to_transform(x), pb), axis=1)
        if not reject_outliers:
            break
        sigma = 1.4826 * float(np.median(dist[keep]))
        new_keep = dist <= max(_OUTLIER_SIGMAS * sigma, _OUTLIER_FLOOR_M)
        if new_keep.sum() < 3 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    t = _params_to_transform(x)
    rms = float(np.sqrt(np.mean(dist[keep] ** 2)))
    ang = _angles(zo[keep], apply_rotation(t, zb[keep]))
    ok = success and bool(np.all(np.isfinite(t)))
    return Registration(ok, "" if ok else "Levenberg-Marquardt did not converge", t, rms,
                        float(np.sqrt(np.mean(ang**2))), int(keep.sum()), keep, dist)


# ---------------------------------------------------------------- kinematics


@dataclass(frozen=True)
class KinematicCalibration:
    """Result of :func:`calibrate_kinematics`.

    ``params`` are the calibrated link parameters (nominal where not
    identified), ``oct_from_base`` the jointly refined registration,
    ``identified`` the names of the estimated parameters, ``excluded`` maps
    every other candidate to the reason it was left at its nominal value,
    ``sensitivity`` maps each candidate to its identifiability ratio (the
    noise-normalised size of its independent effect on the residuals; >=
    ``IDENTIFIABILITY_FACTOR`` means identified). Residuals are over the
    calibration poses.
    """

    ok: bool
    reason: str
    params: KinematicParams
    oct_from_base: NDArray[np.float64]
    identified: tuple[str, ...]
    excluded: dict[str, str]
    sensitivity: dict[str, float]
    residual_rms_m: float
    orientation_rms_rad: float
    n_poses: int


def _prior_sigmas(length_sigma_m: float, angle_sigma_rad: float) -> NDArray[np.float64]:
    per_link = [length_sigma_m, angle_sigma_rad, length_sigma_m, angle_sigma_rad]
    return np.array(per_link * 3 + [length_sigma_m, angle_sigma_rad, length_sigma_m,
                                    angle_sigma_rad, length_sigma_m, angle_sigma_rad])


def _joint_residuals(
    x_reg: NDArray[np.float64], kin_vec: NDArray[np.float64], q: NDArray[np.float64],
    params: KinematicParams, stage: NDArray[np.float64], po: NDArray[np.float64],
    zo: NDArray[np.float64], w: float,
) -> NDArray[np.float64]:
    fk = forward_kinematics(q, params.with_vector(kin_vec), stage)
    return registration_residuals(_params_to_transform(x_reg), po, zo, fk[:, :3, 3],
                                  fk[:, :3, 2], w).ravel()


def _select_identifiable(
    jac_reg: NDArray[np.float64], jac_kin: NDArray[np.float64], noise_sigma_m: float,
    candidates: list[int],
) -> tuple[list[int], dict[str, str], dict[str, float]]:
    """Rank candidate parameters by pivoted QR after projecting out the registration."""
    q_reg, _ = np.linalg.qr(jac_reg)
    sub = jac_kin[:, candidates]
    raw = np.linalg.norm(sub, axis=0)
    proj = sub - q_reg @ (q_reg.T @ sub)
    _, r, piv = scipy.linalg.qr(proj, mode="economic", pivoting=True)
    diag = np.abs(np.diag(r))
    chosen: list[int] = []
    excluded: dict[str, str] = {}
    sens: dict[str, float] = {}
    for rank, col in enumerate(piv):
        idx = candidates[col]
        name = KINEMATIC_PARAMETER_NAMES[idx]
        ratio = float(diag[rank] / noise_sigma_m) if rank < diag.size else 0.0
        sens[name] = ratio
        if ratio >= IDENTIFIABILITY_FACTOR:
            chosen.append(idx)
        elif raw[col] / noise_sigma_m < IDENTIFIABILITY_FACTOR:
            excluded[name] = "not excited: a 1-sigma error moves the residuals less than the noise"
        elif np.linalg.norm(proj[:, col]) < 1e-3 * raw[col]:
            excluded[name] = "absorbed by the registration (same effect as a rigid motion)"
        else:
            excluded[name] = (f"not separable from the parameters already chosen "
                              f"(independent effect {ratio:.2f} x noise < "
                              f"{IDENTIFIABILITY_FACTOR:g})")
    return chosen, excluded, sens


def calibrate_kinematics(
    q: ArrayLike,
    tips_oct_m: ArrayLike,
    axes_oct: ArrayLike,
    params: KinematicParams,
    registration: Registration,
    stage_m: ArrayLike = (0.0, 0.0, 0.0),
    orientation_weight_m: float = DEFAULT_ORIENTATION_WEIGHT_M,
    length_sigma_m: float = 50e-6,
    angle_sigma_rad: float = float(np.deg2rad(0.2)),
    noise_sigma_m: float = 10e-6,
    candidates: tuple[str, ...] | None = None,
) -> KinematicCalibration:
    """Jointly refine the registration and the identifiable link parameters.

    Parameters
    ----------
    q : array_like, shape (N, 4)
        Joint positions of the calibration poses.
    tips_oct_m, axes_oct : array_like, shape (N, 3)
        Detected tooltips (m) and axes in the OCT frame.
    params : KinematicParams
        Nominal (design) parameters, the starting point and the prior mean.
    registration : Registration
        A registration done with ``params`` (its inliers select the poses).
    stage_m : array_like, shape (3,)
        XYZ stage position during the calibration.
    orientation_weight_m : float
        Weight ``w`` of the orientation error (m), as in registration.
    length_sigma_m, angle_sigma_rad : float
        Prior (manufacturing) uncertainty of length and angle parameters.
    noise_sigma_m : float
        Expected per-coordinate residual noise (tip detection), used for the
        identifiability test and the strength of the prior.
    candidates : tuple of str, optional
        Names from ``KINEMATIC_PARAMETER_NAMES`` to consider; default all 18.

    Returns
    -------
    KinematicCalibration
        A maximum a posteriori fit (Levenberg-Marquardt on the data plus a
        prior residual ``noise * delta / prior_sigma`` per identified
        parameter) of the registration and the identified parameters.
    """
    qa, po, zo, stage, cand = _calibration_inputs(q, tips_oct_m, axes_oct, stage_m, candidates,
                                                  length_sigma_m, angle_sigma_rad,
                                                  noise_sigma_m)
    n = qa.shape[0]
    if not registration.ok or registration.inliers.shape != (n,):
        return KinematicCalibration(False, "registration is not ok or does not match q", params,
                                    registration.oct_from_base, (), {}, {}, float("nan"),
                                    float("nan"), n)
    keep = registration.inliers
    qk, pok, zok = qa[keep], po[keep], zo[keep]
    sig = _prior_sigmas(length_sigma_m, angle_sigma_rad)
    v0 = params.as_vector()
    x0 = _transform_to_params(registration.oct_from_base)
    jac_reg, jac_kin = _numeric_jacobians(x0, v0, sig, qk, params, stage, pok, zok,
                                          orientation_weight_m)
    chosen, excluded, sens = _select_identifiable(jac_reg, jac_kin, noise_sigma_m, cand)
    xs, ok = _fit_joint(x0, v0, sig, chosen, qk, params, stage, pok, zok,
                        orientation_weight_m, noise_sigma_m)
    v = v0.copy()
    v[chosen] += xs[6:] * sig[chosen]
    cal = params.with_vector(v)
    t = _params_to_transform(xs[:6])
    fk = forward_kinematics(qk, cal, stage)
    dist = np.linalg.norm(pok - apply_transform(t, fk[:, :3, 3]), axis=1)
    ang = _angles(zok, apply_rotation(t, fk[:, :3, 2]))
    ident = tuple(KINEMATIC_PARAMETER_NAMES[i] for i in chosen)
    return KinematicCalibration(ok, "" if ok else "Levenberg-Marquardt did not converge", cal,
                                t, ident, excluded, sens, float(np.sqrt(np.mean(dist**2))),
                                float(np.sqrt(np.mean(ang**2))), int(keep.sum()))


def _calibration_inputs(
    q: ArrayLike, tips_oct_m: ArrayLike, axes_oct: ArrayLike, stage_m: ArrayLike,
    candidates: tuple[str, ...] | None, length_sigma_m: float, angle_sigma_rad: float,
    noise_sigma_m: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
           list[int]]:
    """Validate :func:`calibrate_kinematics` arguments; candidate names -> indices."""
    qa = np.asarray(q, dtype=np.float64)
    if qa.ndim != 2 or qa.shape[1] != 4 or not np.all(np.isfinite(qa)):
        raise ValueError(f"q: expected finite (N, 4), got {qa.shape}")
    n = qa.shape[0]
    po = _as_points("tips_oct_m", tips_oct_m, n)
    zo = _unit_rows("axes_oct", _as_points("axes_oct", axes_oct, n))
    stage = np.asarray(stage_m, dtype=np.float64)
    if stage.shape != (3,):
        raise ValueError(f"stage_m: expected (3,), got {stage.shape}")
    for name, val in (("length_sigma_m", length_sigma_m), ("angle_sigma_rad", angle_sigma_rad),
                      ("noise_sigma_m", noise_sigma_m)):
        if not (np.isfinite(val) and val > 0):
            raise ValueError(f"{name}: expected > 0, got {val}")
    names = KINEMATIC_PARAMETER_NAMES if candidates is None else tuple(candidates)
    unknown = [c for c in names if c not in KINEMATIC_PARAMETER_NAMES]
    if unknown:
        raise ValueError(f"candidates: unknown parameter names {unknown}")
    return qa, po, zo, stage, [KINEMATIC_PARAMETER_NAMES.index(c) for c in names]


def _numeric_jacobians(
    x0: NDArray[np.float64], v0: NDArray[np.float64], sig: NDArray[np.float64],
    q: NDArray[np.float64], params: KinematicParams, stage: NDArray[np.float64],
    po: NDArray[np.float64], zo: NDArray[np.float64], w: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Central-difference Jacobians wrt the 6 registration parameters and, per
    1-sigma prior unit, the 18 link parameters."""
    def f(xr: NDArray[np.float64], vk: NDArray[np.float64]) -> NDArray[np.float64]:
        return _joint_residuals(xr, vk, q, params, stage, po, zo, w)

    h_reg = np.array([1e-6] * 3 + [1e-7] * 3)
    jac_reg = np.stack([(f(x0 + h_reg[k] * np.eye(6)[k], v0) - f(x0 - h_reg[k] * np.eye(6)[k], v0))
                        / (2 * h_reg[k]) for k in range(6)], axis=1)
    cols = []
    for k in range(18):
        dv = np.zeros(18)
        dv[k] = 1e-3 * sig[k]
        cols.append((f(x0, v0 + dv) - f(x0, v0 - dv)) / 2e-3)
    return jac_reg, np.stack(cols, axis=1)


def _fit_joint(
    x0: NDArray[np.float64], v0: NDArray[np.float64], sig: NDArray[np.float64],
    chosen: list[int], q: NDArray[np.float64], params: KinematicParams,
    stage: NDArray[np.float64], po: NDArray[np.float64], zo: NDArray[np.float64],
    w: float, noise_sigma_m: float,
) -> tuple[NDArray[np.float64], bool]:
    def fun(xs: NDArray[np.float64]) -> NDArray[np.float64]:
        v = v0.copy()
        v[chosen] += xs[6:] * sig[chosen]
        data = _joint_residuals(xs[:6], v, q, params, stage, po, zo, w)
        return np.concatenate([data, noise_sigma_m * xs[6:]])

    start = np.concatenate([x0, np.zeros(len(chosen))])
    sol = least_squares(fun, start, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15,
                        max_nfev=200 * (start.size + 1))
    return sol.x, bool(sol.success)


# ---------------------------------------------------------------- pose selection


@dataclass(frozen=True)
class PoseSelection:
    """Result of :func:`choose_registration_poses`: ``q`` (N, 4) joint
    positions and ``tips_oct_m`` (N, 3) their predicted tooltips."""

    ok: bool
    reason: str
    q: NDArray[np.float64]
    tips_oct_m: NDArray[np.float64]


def choose_registration_poses(
    n_poses: int,
    params: KinematicParams,
    oct_from_base_guess: ArrayLike,
    fov_min_m: ArrayLike,
    fov_max_m: ArrayLike,
    limits: JointLimits | None = None,
    stage_m: ArrayLike = (0.0, 0.0, 0.0),
    theta4_rad: float = 0.0,
    margin_m: float = 0.3e-3,
    visible_shaft_m: float = 1.5e-3,
    n_candidates: int = 4096,
    seed: int = 0,
) -> PoseSelection:
    """Choose ``n_poses`` well-spread registration poses.

    Candidates come from a scrambled Halton sequence over (theta1, theta2,
    d3) within ``limits``; a candidate is kept when its predicted tooltip
    (nominal ``params`` mapped by ``oct_from_base_guess``) lies inside the
    field of view shrunk by ``margin_m`` and the shaft point
    ``visible_shaft_m`` behind the tip lies inside it laterally (so PCA has a
    shaft to work on). Farthest-point sampling over the tips, started next to
    the field's centre, spreads the chosen poses.

    Parameters
    ----------
    fov_min_m, fov_max_m : array_like, shape (3,)
        Corners of the OCT field of view (m, OCT frame).
    """
    if not 3 <= n_poses <= 1000:
        raise ValueError(f"n_poses: expected 3..1000, got {n_poses}")
    if not 16 <= n_candidates <= 1_000_000:
        raise ValueError(f"n_candidates: expected 16..1e6, got {n_candidates}")
    lo = np.asarray(fov_min_m, dtype=np.float64)
    hi = np.asarray(fov_max_m, dtype=np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi - lo > 2 * margin_m):
        raise ValueError("fov_min_m/fov_max_m: expected (3,) corners wider than 2*margin_m")
    guess = np.asarray(oct_from_base_guess, dtype=np.float64)
    if guess.shape != (4, 4):
        raise ValueError(f"oct_from_base_guess: expected (4, 4), got {guess.shape}")
    lim = JointLimits() if limits is None else limits
    sampler = qmc.Halton(d=3, scramble=True, seed=seed)
    u = sampler.random(n_candidates)
    q = np.empty((n_candidates, 4))
    q[:, :3] = lim.lower[:3] + u * (lim.upper[:3] - lim.lower[:3])
    q[:, 3] = theta4_rad
    fk = forward_kinematics(q, params, np.asarray(stage_m, dtype=np.float64))
    tips = apply_transform(guess, fk[:, :3, 3])
    axes = apply_rotation(guess, fk[:, :3, 2])
    shaft = tips - visible_shaft_m * axes
    inside = np.all((tips >= lo + margin_m) & (tips <= hi - margin_m), axis=1)
    inside &= np.all((shaft[:, :2] >= lo[:2]) & (shaft[:, :2] <= hi[:2]), axis=1)
    inside &= lim.contains(q)
    idx = np.nonzero(inside)[0]
    if idx.size < n_poses:
        return PoseSelection(False, f"only {idx.size} candidate poses see the tool in the "
                             f"field of view (need {n_poses})", q[idx], tips[idx])
    chosen = _farthest_points(tips[idx], n_poses, 0.5 * (lo + hi))
    sel = idx[chosen]
    return PoseSelection(True, "", q[sel], tips[sel])


def _farthest_points(points: NDArray[np.float64], n: int,
                     start_near: NDArray[np.float64]) -> NDArray[np.intp]:
    first = int(np.argmin(np.linalg.norm(points - start_near, axis=1)))
    chosen = [first]
    dmin = np.linalg.norm(points - points[first], axis=1)
    for _ in range(n - 1):
        nxt = int(np.argmax(dmin))
        chosen.append(nxt)
        dmin = np.minimum(dmin, np.linalg.norm(points - points[nxt], axis=1))
    return np.array(chosen, dtype=np.intp)
