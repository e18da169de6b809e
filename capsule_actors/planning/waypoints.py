"""Scanning waypoints on the capsule model (paper, Sec. IV Step 4).

A grid of nominal aim angles ``(theta1, theta2)`` at increment ``alpha`` is
laid over the joint limits, centred on the direction from the remote centre
of motion (RCM) to the capsule model's centre. Each grid direction is a ray
from the RCM (the corneal incision) along the nominal tool axis, mapped into
the OCT frame through the registration ``oct_from_base``. A grid point is
*inside the ellipsoid boundary* when that ray reaches the posterior or
equatorial capsule from inside the bag, below the iris plane. Its waypoint is
the hit point pulled back by the stand-off (paper: 1 mm) along the tool axis;
inverse kinematics gives ``d3`` (and keeps the roll ``theta4``).

Every grid point gets a status; a point inside the boundary that cannot be
used (the shaft would touch the iris, the beam meets the capsule too
obliquely, inverse kinematics fails or leaves the joint limits) is reported
as *unreachable* with its reason, never dropped silently.

Conventions
-----------
* The capsule :class:`~capsule_actors.geometry.Ellipsoid` and the
  :class:`PupilAperture` are in the OCT frame ``{o}``.
* ``pupil.axis`` points posterior: from the cornea through the pupil into the
  capsule. "Below the iris plane" means a positive coordinate along it.
* The target is the ray's *exit* point from the ellipsoid: the shaft enters
  the bag through the capsulorhexis and the tool works on its inner wall.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from capsule_actors.geometry import Ellipsoid, apply_rotation, apply_transform, invert_transform
from capsule_actors.kinematics import (
    JointLimits,
    KinematicParams,
    forward_kinematics,
    tool_axis_nominal,
)

MAX_GRID_POINTS = 40_000  # 85 deg x 90 deg at 0.5 deg is ~31 k; finer is not a scan plan
ALPHA_MIN_RAD = np.deg2rad(0.5)
ALPHA_MAX_RAD = np.deg2rad(30.0)
_IK_ITERATIONS = 12  # Newton from the closed-form seed converges in 3-4 on a calibrated arm
_IK_TOLERANCE_M = 1e-7
_FD_STEP = 1e-7  # rad or m; forward differences on a smooth chain

# Grid-point status codes. OK and the "unreachable" codes are inside the
# ellipsoid boundary; the "outside" codes are not capsule targets at all.
STATUS_OK = 0
STATUS_MISS = 1  # ray misses the capsule model
STATUS_ABOVE_IRIS = 2  # exit point is not below the iris plane
STATUS_IRIS = 3  # shaft or beam crosses the iris plane outside the pupil clearance
STATUS_GRAZING = 4  # beam meets the capsule more obliquely than allowed
STATUS_IK = 5  # no inverse-kinematics solution
STATUS_LIMITS = 6  # solution outside the joint limits
STATUS_CLEARANCE = 7  # tooltip closer to the capsule wall than the clearance (grazing beam)
STATUS_NAMES: dict[int, str] = {
    STATUS_OK: "ok",
    STATUS_MISS: "ray misses the capsule model",
    STATUS_ABOVE_IRIS: "capsule hit is not below the iris plane",
    STATUS_IRIS: "shaft or beam blocked by the iris",
    STATUS_GRAZING: "beam too oblique to the capsule",
    STATUS_IK: "no inverse-kinematics solution",
    STATUS_LIMITS: "outside the joint limits",
    STATUS_CLEARANCE: "tooltip too close to the capsule wall",
}
OUTSIDE_STATUSES = (STATUS_MISS, STATUS_ABOVE_IRIS)
UNREACHABLE_STATUSES = (STATUS_IRIS, STATUS_GRAZING, STATUS_CLEARANCE, STATUS_IK,
                        STATUS_LIMITS)

REGION_PUPILLARY = 0  # target visible through the pupil
REGION_EQUATORIAL = 1  # target hidden behind the iris


@dataclass(frozen=True)
class PupilAperture:
    """The pupil as a disc in the iris plane, in the OCT frame.

    Parameters
    ----------
    center_m : (3,) float
        Pupil centre on the iris front face (m).
    axis : (3,) float
        Unit normal of the iris plane pointing posterior (into the eye).
    radius_m : float
        Pupil radius (m), > 0.
    iris_thickness_m : float
        The iris back face lies this far behind the front face; a shaft must
        pass the pupil at both faces.
    """

    center_m: NDArray[np.float64]
    axis: NDArray[np.float64]
    radius_m: float
    iris_thickness_m: float = 0.0

    def __post_init__(self) -> None:
        c = np.asarray(self.center_m, dtype=np.float64)
        a = np.asarray(self.axis, dtype=np.float64)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"center_m: expected finite (3,), got {c}")
        if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-9:
            raise ValueError(f"axis: expected a finite non-zero (3,) vector, got {a}")
        if not (np.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"radius_m: expected > 0, got {self.radius_m}")
        object.__setattr__(self, "center_m", c)
        object.__setattr__(self, "axis", a / np.linalg.norm(a))
        object.__setattr__(self, "radius_m", float(self.radius_m))
        if not (np.isfinite(self.iris_thickness_m) and self.iris_thickness_m >= 0):
            raise ValueError(f"iris_thickness_m: expected >= 0, got {self.iris_thickness_m}")
        object.__setattr__(self, "iris_thickness_m", float(self.iris_thickness_m))


@dataclass(frozen=True)
class WaypointConfig:
    """Parameters of the waypoint grid.

    ``alpha_rad`` is the grid increment; ``standoff_m`` the distance from the
    tooltip to the capsule along the tool axis (paper: 1 mm);
    ``shaft_radius_m`` the clearance the shaft needs from the pupil edge
    (a 23 G shaft is 0.64 mm across); ``max_incidence_rad`` the largest angle
    between the beam and the capsule normal at the target;
    ``min_clearance_m`` the least Euclidean distance from the tooltip to the
    capsule model (0: not checked). The stand-off is measured along the
    axis, so at an oblique incidence the wall elsewhere can be much closer
    than it: at 75 deg the tip of a 1 mm stand-off comes within ~0.1 mm of
    the model (measured, docs/planning.md).
    """

    alpha_rad: float
    standoff_m: float = 1e-3
    theta4_rad: float = 0.0
    shaft_radius_m: float = 0.32e-3
    max_incidence_rad: float = float(np.deg2rad(75.0))
    min_clearance_m: float = 0.0

    def __post_init__(self) -> None:
        if not np.isfinite(self.alpha_rad) or not (
            ALPHA_MIN_RAD <= self.alpha_rad <= ALPHA_MAX_RAD
        ):
            raise ValueError(
                f"alpha_rad: expected {np.rad2deg(ALPHA_MIN_RAD):g}..{np.rad2deg(ALPHA_MAX_RAD):g}"
                f" deg, got {np.rad2deg(self.alpha_rad):g} deg"
            )
        if not (np.isfinite(self.standoff_m) and 0 < self.standoff_m <= 5e-3):
            raise ValueError(f"standoff_m: expected 0 < standoff <= 5 mm, got {self.standoff_m}")
        if not (np.isfinite(self.shaft_radius_m) and self.shaft_radius_m >= 0):
            raise ValueError(f"shaft_radius_m: expected >= 0, got {self.shaft_radius_m}")
        if not (0 < self.max_incidence_rad <= np.pi / 2):
            raise ValueError(f"max_incidence_rad: expected (0, pi/2], got {self.max_incidence_rad}")
        if not (np.isfinite(self.min_clearance_m) and 0 <= self.min_clearance_m
                <= self.standoff_m):
            raise ValueError(f"min_clearance_m: expected 0..standoff_m, got "
                             f"{self.min_clearance_m}")
        if not np.isfinite(self.theta4_rad):
            raise ValueError("theta4_rad: expected finite")


@dataclass(frozen=True)
class Waypoints:
    """The waypoint grid and the fate of every grid point.

    Attributes
    ----------
    grid_rad : (m, 2) float
        Every nominal aim angle ``(theta1, theta2)`` of the grid (rad).
    status : (m,) int
        ``STATUS_*`` code per grid point.
    q : (n, 4) float
        Joint solutions ``(theta1_rad, theta2_rad, d3_m, theta4_rad)`` of the
        usable waypoints (status OK), in grid order.
    grid_index : (n,) int
        Row of ``grid_rad`` each waypoint came from.
    tip_in_oct_m, target_in_oct_m : (n, 3) float
        Planned tooltip and its capsule target in the OCT frame.
    region : (n,) int
        ``REGION_PUPILLARY`` or ``REGION_EQUATORIAL``.
    """

    grid_rad: NDArray[np.float64]
    status: NDArray[np.int64]
    q: NDArray[np.float64]
    grid_index: NDArray[np.int64]
    tip_in_oct_m: NDArray[np.float64]
    target_in_oct_m: NDArray[np.float64]
    region: NDArray[np.int64]

    @property
    def count(self) -> int:
        return int(self.q.shape[0])

    def unreachable(self) -> list[tuple[float, float, str]]:
        """Grid points inside the boundary that cannot be used: (theta1_rad, theta2_rad, why)."""
        rows = np.flatnonzero(np.isin(self.status, UNREACHABLE_STATUSES))
        return [(float(self.grid_rad[i, 0]), float(self.grid_rad[i, 1]),
                 STATUS_NAMES[int(self.status[i])]) for i in rows]

    def status_counts(self) -> dict[str, int]:
        return {STATUS_NAMES[code]: int(np.sum(self.status == code)) for code in STATUS_NAMES}


def aim_grid(
    center_in_base_m: ArrayLike, stage_m: ArrayLike, limits: JointLimits, alpha_rad: float
) -> NDArray[np.float64]:
    """Grid of nominal aim angles at ``alpha_rad`` inside the theta1/theta2 limits.

    The grid passes through the angles that aim the shaft from the RCM at
    ``center_in_base_m``, so it is symmetric about the capsule, not about the
    arbitrary zero of the joints.

    Returns
    -------
    ndarray, shape (m, 2)
        ``(theta1_rad, theta2_rad)``, theta1 varying slowest.
    """
    rel = np.asarray(center_in_base_m, dtype=np.float64) - np.asarray(stage_m, dtype=np.float64)
    if rel.shape != (3,) or not np.all(np.isfinite(rel)) or np.linalg.norm(rel) < 1e-9:
        raise ValueError("center_in_base_m: expected a finite point away from the RCM")
    u = rel / np.linalg.norm(rel)
    centre = (np.arctan2(u[2], u[0]), np.arcsin(np.clip(u[1], -1.0, 1.0)))
    axes = []
    for j in range(2):
        lo = np.ceil((limits.lower[j] - centre[j]) / alpha_rad - 1e-9)
        hi = np.floor((limits.upper[j] - centre[j]) / alpha_rad + 1e-9)
        axes.append(centre[j] + alpha_rad * np.arange(lo, hi + 1))
    if axes[0].size * axes[1].size > MAX_GRID_POINTS:
        raise ValueError(
            f"alpha_rad: {np.rad2deg(alpha_rad):g} deg gives "
            f"{axes[0].size * axes[1].size} grid points (max {MAX_GRID_POINTS})"
        )
    t1, t2 = np.meshgrid(axes[0], axes[1], indexing="ij")
    return np.column_stack([t1.ravel(), t2.ravel()])


def batch_inverse_kinematics(
    tips_in_base_m: ArrayLike,
    params: KinematicParams,
    theta4_rad: float,
    stage_m: ArrayLike = (0.0, 0.0, 0.0),
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Vectorised position IK: joints putting the tooltip at each target.

    Same model as :func:`capsule_actors.kinematics.inverse_kinematics`: the
    closed-form nominal solution seeds Newton steps on the given parameters
    (forward-difference Jacobian), with the roll fixed at ``theta4_rad``.

    Returns
    -------
    q : ndarray, shape (n, 4)
    position_error_m : ndarray, shape (n,)
        Remaining tooltip error; NaN where the iteration broke down.
    """
    p = np.asarray(tips_in_base_m, dtype=np.float64)
    stage = np.asarray(stage_m, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"tips_in_base_m: expected finite (n, 3), got {p.shape}")
    rel = p - stage
    dist = np.linalg.norm(rel, axis=1)
    u = rel / np.maximum(dist, 1e-12)[:, None]
    q = np.column_stack([np.arctan2(u[:, 2], u[:, 0]), np.arcsin(np.clip(u[:, 1], -1, 1)),
                         dist - params.dh_m_rad[2, 0] - params.link4[0],
                         np.full(len(p), float(theta4_rad))])
    if len(p) == 0:
        return q, np.zeros(0)
    eye3 = np.eye(4)[:, :3] * _FD_STEP
    for _ in range(_IK_ITERATIONS):
        f0 = forward_kinematics(q, params, stage)[:, :3, 3] - p
        jac = np.empty((len(p), 3, 3))
        for j in range(3):
            fj = forward_kinematics(q + eye3[:, j], params, stage)[:, :3, 3] - p
            jac[:, :, j] = (fj - f0) / _FD_STEP
        det = np.linalg.det(jac)
        good = np.abs(det) > 1e-18
        step = np.zeros((len(p), 3))
        step[good] = np.linalg.solve(jac[good], -f0[good][..., None])[..., 0]
        q[:, :3] += step
        if np.all(np.abs(step[:, 2]) < 1e-12):
            break
    err = np.linalg.norm(forward_kinematics(q, params, stage)[:, :3, 3] - p, axis=1)
    return q, np.where(np.isfinite(err), err, np.nan)


def generate_waypoints(
    capsule: Ellipsoid,
    pupil: PupilAperture,
    oct_from_base: ArrayLike,
    params: KinematicParams,
    limits: JointLimits,
    config: WaypointConfig,
    stage_m: ArrayLike = (0.0, 0.0, 0.0),
) -> Waypoints:
    """Scanning waypoints on the capsule model at grid increment ``config.alpha_rad``.

    Parameters
    ----------
    capsule : Ellipsoid
        Capsule model in the OCT frame (m).
    pupil : PupilAperture
        Pupil in the OCT frame.
    oct_from_base : (4, 4) float
        Registration (paper, Eq. 2).
    params, limits : KinematicParams, JointLimits
        The (calibrated) arm and its limits.
    config : WaypointConfig
    stage_m : (3,) float
        XYZ stage position: the RCM sits here in the base frame.

    Returns
    -------
    Waypoints
        Raises ``ValueError`` only for malformed arguments; an empty result
        is returned as an empty :class:`Waypoints` for the caller to judge.
    """
    o_from_b = _check_transform(oct_from_base)
    b_from_o = invert_transform(o_from_b)
    stage = np.asarray(stage_m, dtype=np.float64)
    grid = aim_grid(apply_transform(b_from_o, capsule.center_m), stage, limits, config.alpha_rad)
    aims = classify_aims(grid, capsule, pupil, o_from_b, params, limits, config, stage)
    keep = aims.status == STATUS_OK
    return Waypoints(grid_rad=grid, status=aims.status, q=aims.q[keep],
                     grid_index=np.flatnonzero(keep), tip_in_oct_m=aims.tip_in_oct_m[keep],
                     target_in_oct_m=aims.target_in_oct_m[keep], region=aims.region[keep])


@dataclass(frozen=True)
class AimResult:
    """Per-aim outcome of :func:`classify_aims` (rows match the aims; NaN where not OK)."""

    status: NDArray[np.int64]
    q: NDArray[np.float64]
    tip_in_oct_m: NDArray[np.float64]
    target_in_oct_m: NDArray[np.float64]
    incidence_cos: NDArray[np.float64]
    region: NDArray[np.int64]


def _check_transform(t: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(t, dtype=np.float64)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise ValueError(f"oct_from_base: expected finite (4, 4), got {a.shape}")
    return a


def classify_aims(
    aims_rad: ArrayLike,
    capsule: Ellipsoid,
    pupil: PupilAperture,
    oct_from_base: ArrayLike,
    params: KinematicParams,
    limits: JointLimits,
    config: WaypointConfig,
    stage_m: ArrayLike = (0.0, 0.0, 0.0),
) -> AimResult:
    """Status, joints, tooltip and target for arbitrary nominal aim angles.

    The building block of :func:`generate_waypoints`, also used by the
    cleaning planner to trace the mapped region finely. ``config.alpha_rad``
    is not used here.

    Parameters
    ----------
    aims_rad : (m, 2) float
        Nominal aim angles ``(theta1_rad, theta2_rad)``.
    """
    aims = np.asarray(aims_rad, dtype=np.float64)
    if aims.ndim != 2 or aims.shape[1] != 2 or not np.all(np.isfinite(aims)):
        raise ValueError(f"aims_rad: expected finite (m, 2), got {aims.shape}")
    o_from_b = _check_transform(oct_from_base)
    b_from_o = invert_transform(o_from_b)
    stage = np.asarray(stage_m, dtype=np.float64)
    rcm_oct = apply_transform(o_from_b, stage)
    dirs = apply_rotation(o_from_b, tool_axis_nominal(aims[:, 0], aims[:, 1]))
    status, hit_t, cos_inc = _classify_rays(capsule, pupil, rcm_oct, dirs, config)
    cand = np.flatnonzero(status == STATUS_OK)
    tips_oct = rcm_oct + dirs[cand] * (hit_t[cand] - config.standoff_m)[:, None]
    if config.min_clearance_m > 0 and cand.size:
        close = np.abs(capsule.signed_distance(tips_oct)) < config.min_clearance_m
        status[cand[close]] = STATUS_CLEARANCE
        cand, tips_oct = cand[~close], tips_oct[~close]
    q_c, err = batch_inverse_kinematics(apply_transform(b_from_o, tips_oct), params,
                                        config.theta4_rad, stage)
    ik_bad = ~(err <= _IK_TOLERANCE_M)
    status[cand[ik_bad]] = STATUS_IK
    status[cand[~ik_bad & ~limits.contains(q_c)]] = STATUS_LIMITS
    m = len(aims)
    q = np.full((m, 4), np.nan)
    tips = np.full((m, 3), np.nan)
    q[cand] = q_c
    tips[cand] = tips_oct
    ok = status == STATUS_OK
    q[~ok] = np.nan
    tips[~ok] = np.nan
    targets = np.where(ok[:, None], rcm_oct + dirs * np.where(ok, hit_t, 0.0)[:, None], np.nan)
    region = np.full(m, -1, dtype=np.int64)
    radial = _radial_from_axis(targets[ok], pupil)
    region[ok] = np.where(radial > pupil.radius_m, REGION_EQUATORIAL, REGION_PUPILLARY)
    return AimResult(status=status, q=q, tip_in_oct_m=tips, target_in_oct_m=targets,
                     incidence_cos=np.where(ok, cos_inc, np.nan), region=region)


def _radial_from_axis(points_m: NDArray[np.float64], pupil: PupilAperture) -> NDArray[np.float64]:
    rel = points_m - pupil.center_m
    along = rel @ pupil.axis
    return np.linalg.norm(rel - along[:, None] * pupil.axis, axis=1)


def _classify_rays(
    capsule: Ellipsoid,
    pupil: PupilAperture,
    origin_m: NDArray[np.float64],
    dirs: NDArray[np.float64],
    config: WaypointConfig,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """Status before IK, exit distance along each unit ray (NaN if missed), cos incidence."""
    origins = np.broadcast_to(origin_m, dirs.shape)
    _, t_far = capsule.ray_intersect(origins, dirs)
    status = np.full(len(dirs), STATUS_OK, dtype=np.int64)
    missed = ~np.isfinite(t_far) | (t_far <= config.standoff_m)
    status[missed] = STATUS_MISS
    t = np.where(missed, np.nan, t_far)
    hit = origins + dirs * np.where(missed, 0.0, t)[:, None]
    depth = (hit - pupil.center_m) @ pupil.axis
    status[(status == STATUS_OK) & ~(depth > 0)] = STATUS_ABOVE_IRIS
    # Where the line RCM -> target crosses the iris (front and back faces) it
    # must pass the pupil with the shaft's radius to spare (the beam beyond
    # the tip too).
    denom = dirs @ pupil.axis
    blocked = np.zeros(len(dirs), dtype=bool)
    for face_m in (0.0, pupil.iris_thickness_m):
        face_center = pupil.center_m + face_m * pupil.axis
        with np.errstate(divide="ignore", invalid="ignore"):
            t_plane = ((face_center - origins) @ pupil.axis) / denom
        crosses = (t_plane > 0) & (t_plane < t)
        cross_pt = origins + dirs * np.where(crosses, t_plane, 0.0)[:, None]
        radial = _radial_from_axis(cross_pt, pupil)
        blocked |= crosses & (radial > pupil.radius_m - config.shaft_radius_m)
    status[(status == STATUS_OK) & blocked] = STATUS_IRIS
    ok = status == STATUS_OK
    cos_inc = np.full(len(dirs), np.nan)
    if np.any(ok):
        cos_inc[ok] = np.sum(capsule.normal(hit[ok]) * dirs[ok], axis=1)
    status[ok & (cos_inc < np.cos(config.max_incidence_rad))] = STATUS_GRAZING
    return status, t, cos_inc
