"""The cleaning sweep over the mapped capsule, and how much of it it covers (paper Sec. VI-D).

The mapped region is the part of the capsule model the tool can work on at
the stand-off: every nominal aim ``(theta1, theta2)`` whose ray from the RCM
passes the pupil, meets the capsule inside the bag below the iris with an
acceptable incidence, and whose tooltip (pulled back by the stand-off) has a
joint solution inside the limits -- the same test as the scanning waypoints
(:func:`capsule_actors.waypoints.classify_aims`), traced on a fine grid. It
holds both the pupillary region and the equatorial region the scan mapped.

The sweep is a sinusoid in joint space: ``theta2`` (fast axis) follows
``c(theta1) + A(theta1) sin(phi)`` where ``[c - A, c + A]`` is the mapped
region's extent in that row, so the envelope is the region's boundary, and
``theta1`` (slow axis) advances by one pass spacing per half period. The
advance is weighted by ``sin^2(phi)``, i.e. it happens mostly while
``theta2`` turns round, so the passes cross the middle of the region nearly
parallel (a plain linear advance would leave the passes twice as far apart
at one edge as at the other for the same spacing in the middle).

Assumptions (stated, not measured on a device):

* working width ``working_width_m``: the band of capsule one pass cleans,
  taken as the tool's diameter (the scenario's ``robot.tool_diameter_mm``,
  0.64 mm for a 23 G tube);
* pass spacing = working width - 2 x ``footprint_error_m`` (50 um, the
  paper's robot-OCT registration error), converted to a ``theta1`` step with
  the largest surface stretch ``|dp/dtheta1|`` of the row, so no two passes
  are farther apart than that anywhere in the row;
* surface speed = working width x outer-loop rate / 3: the 10 Hz distance
  loop (paper Sec. VI-C) gets three corrections per working width travelled
  (2.1 mm/s for 0.64 mm); the joint speed limits bound it as well.

Coverage is measured, not assumed: the mapped region is sampled on the fine
aim grid, each sample weighted by the capsule area it stands for
(``r^2 cos(theta2) dtheta1 dtheta2 / cos(incidence)``), and a sample counts
as covered when the footprint centre of some set-point of the timed
trajectory (forward kinematics -> tool axis -> capsule model) comes within
half the working width.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from capsule_actors.geometry import Ellipsoid, apply_rotation, apply_transform, invert_transform
from capsule_actors.kinematics import JointLimits, KinematicParams, forward_kinematics
from capsule_actors.trajectory import DEFAULT_RATE_HZ, JointTrajectory, time_path
from capsule_actors.waypoints import (
    STATUS_OK,
    PupilAperture,
    WaypointConfig,
    aim_grid,
    classify_aims,
)

MAX_REGION_SAMPLES = 250_000  # fine-grid rays traced per region (~0.5 s of numpy)
MAX_PATH_SAMPLES = 400_000
_PHI_STEP_RAD = np.deg2rad(4.0)  # 90 path samples per period of the sweep


SLOW_AXES = ("theta1", "theta2", "auto")
LOOP_UPDATES_PER_WIDTH = 3.0  # outer distance-loop corrections per working width travelled


@dataclass(frozen=True)
class CleaningConfig:
    """Parameters of the sweep; see the module docstring for the reasoning.

    ``surface_speed_m_s`` None means ``working_width_m * loop_rate_hz /
    LOOP_UPDATES_PER_WIDTH``.
    """

    working_width_m: float = 0.64e-3
    footprint_error_m: float = 50e-6
    loop_rate_hz: float = 10.0
    surface_speed_m_s: float | None = None
    surface_accel_m_s2: float = 0.02
    region_step_rad: float = float(np.deg2rad(0.25))
    rate_hz: float = DEFAULT_RATE_HZ
    slow_axis: str = "auto"  # "theta1", "theta2" or "auto" (the shorter sweep)

    def __post_init__(self) -> None:
        if self.slow_axis not in SLOW_AXES:
            raise ValueError(f"slow_axis: expected one of {SLOW_AXES}, got {self.slow_axis!r}")
        speed = self.speed_m_s
        checks = {
            "working_width_m": 0.05e-3 <= self.working_width_m <= 5e-3,
            "footprint_error_m": 0 <= self.footprint_error_m < self.working_width_m / 4,
            "loop_rate_hz": 0.1 <= self.loop_rate_hz <= 1000.0,
            "surface_speed_m_s": np.isfinite(speed) and 0 < speed <= 0.05,
            "surface_accel_m_s2": 0 < self.surface_accel_m_s2 <= 10.0,
            "region_step_rad": np.deg2rad(0.05) <= self.region_step_rad <= np.deg2rad(2.0),
            "rate_hz": 1.0 <= self.rate_hz <= 10_000.0,
        }
        for name, ok in checks.items():
            value = speed if name == "surface_speed_m_s" else getattr(self, name)
            if not (np.isfinite(value) and ok):
                raise ValueError(f"{name}: {value!r} is out of range")

    @property
    def speed_m_s(self) -> float:
        if self.surface_speed_m_s is not None:
            return float(self.surface_speed_m_s)
        return self.working_width_m * self.loop_rate_hz / LOOP_UPDATES_PER_WIDTH

    @property
    def spacing_m(self) -> float:
        return self.working_width_m - 2.0 * self.footprint_error_m


@dataclass(frozen=True)
class MappedRegion:
    """Fine-grid trace of the workable capsule.

    Attributes
    ----------
    aims_rad : (m, 2) float
        Fine grid of nominal aims; rows ``theta1`` major.
    shape : (int, int)
        Grid shape (theta1 rows, theta2 columns).
    ok : (m,) bool
        Aim inside the mapped region.
    target_in_oct_m : (m, 3) float
        Capsule point of each aim (NaN outside).
    area_m2 : (m,) float
        Capsule area each OK sample stands for (0 outside).
    region : (m,) int
        ``REGION_*`` code, -1 outside.
    """

    aims_rad: NDArray[np.float64]
    shape: tuple[int, int]
    ok: NDArray[np.bool_]
    target_in_oct_m: NDArray[np.float64]
    area_m2: NDArray[np.float64]
    region: NDArray[np.int64]

    @property
    def total_area_m2(self) -> float:
        return float(self.area_m2.sum())


@dataclass(frozen=True)
class CleaningPlan:
    """The timed sweep and what it achieves.

    ``coverage`` is the area fraction of the mapped region covered;
    ``coverage_by_region`` the same per ``REGION_*`` code.
    """

    trajectory: JointTrajectory
    path_q: NDArray[np.float64]
    footprint_in_oct_m: NDArray[np.float64]
    coverage: float
    coverage_by_region: dict[int, float]
    mapped_area_m2: float
    passes: int
    path_length_m: float
    slow_axis: str = "theta1"


def trace_region(
    capsule: Ellipsoid,
    pupil: PupilAperture,
    oct_from_base: ArrayLike,
    params: KinematicParams,
    limits: JointLimits,
    waypoint_config: WaypointConfig,
    step_rad: float,
    stage_m: ArrayLike = (0.0, 0.0, 0.0),
) -> MappedRegion:
    """Trace the mapped (workable) region of the capsule model on a fine aim grid.

    A coarse pass at ``waypoint_config.alpha_rad`` finds the region's
    bounding box; the fine grid at ``step_rad`` covers that box plus one
    coarse step on each side.
    """
    o_from_b = np.asarray(oct_from_base, dtype=np.float64)
    b_from_o = invert_transform(o_from_b)
    stage = np.asarray(stage_m, dtype=np.float64)
    centre_b = apply_transform(b_from_o, capsule.center_m)
    coarse = aim_grid(centre_b, stage, limits, waypoint_config.alpha_rad)
    coarse_ok = classify_aims(coarse, capsule, pupil, o_from_b, params, limits,
                              waypoint_config, stage).status == STATUS_OK
    if not np.any(coarse_ok):
        raise ValueError("capsule: no workable region (no aim reaches the capsule model)")
    a = waypoint_config.alpha_rad
    lo = np.maximum(coarse[coarse_ok].min(axis=0) - a, limits.lower[:2])
    hi = np.minimum(coarse[coarse_ok].max(axis=0) + a, limits.upper[:2])
    t1 = np.arange(lo[0], hi[0] + 1e-12, step_rad)
    t2 = np.arange(lo[1], hi[1] + 1e-12, step_rad)
    if t1.size * t2.size > MAX_REGION_SAMPLES:
        raise ValueError(f"step_rad: {t1.size * t2.size} region samples exceed "
                         f"{MAX_REGION_SAMPLES}; use a coarser step")
    g1, g2 = np.meshgrid(t1, t2, indexing="ij")
    aims = np.column_stack([g1.ravel(), g2.ravel()])
    res = classify_aims(aims, capsule, pupil, o_from_b, params, limits, waypoint_config, stage)
    ok = res.status == STATUS_OK
    rcm = apply_transform(o_from_b, stage)
    r = np.linalg.norm(res.target_in_oct_m - rcm, axis=1)
    area = np.where(ok, r**2 * np.cos(aims[:, 1]) * step_rad**2
                    / np.where(ok, res.incidence_cos, 1.0), 0.0)
    return MappedRegion(aims_rad=aims, shape=(t1.size, t2.size), ok=ok,
                        target_in_oct_m=res.target_in_oct_m, area_m2=area, region=res.region)


def _row_envelope(region: MappedRegion, slow: int) -> tuple[NDArray[np.float64], ...]:
    """Per row of the slow axis: its angle, lower and upper fast-axis angle of the
    longest OK run, and the largest surface stretch |dp/d slow| (m/rad) in the row."""
    ok = region.ok.reshape(region.shape)
    aims = region.aims_rad.reshape(*region.shape, 2)
    pts = region.target_in_oct_m.reshape(*region.shape, 3)
    if slow == 1:  # rows of constant theta2; (slow, fast) angle order
        ok, pts = ok.T, pts.transpose(1, 0, 2)
        aims = aims.transpose(1, 0, 2)[..., ::-1]
    n1 = ok.shape[0]
    step = aims[1, 0, 0] - aims[0, 0, 0] if n1 > 1 else 1.0
    rows, lo, hi, stretch = [], [], [], []
    for i in range(n1):
        run = _longest_run(ok[i])
        if run is None:
            continue
        j0, j1 = run
        rows.append(aims[i, 0, 0])
        lo.append(aims[i, j0, 1])
        hi.append(aims[i, j1, 1])
        d = []
        for k in (i - 1, i + 1):
            if 0 <= k < n1:
                both = ok[i] & ok[k]
                if np.any(both):
                    d.append(np.max(np.linalg.norm(pts[k][both] - pts[i][both], axis=1)))
        stretch.append(max(d) / step if d else np.nan)
    out = [np.asarray(v, dtype=np.float64) for v in (rows, lo, hi, stretch)]
    if out[0].size < 2:
        raise ValueError("capsule: mapped region is a single row; nothing to sweep")
    s = out[3]
    out[3] = np.where(np.isfinite(s), s, np.nanmax(s) if np.any(np.isfinite(s)) else np.nan)
    if not np.all(np.isfinite(out[3])):
        raise ValueError("capsule: mapped region rows do not connect")
    # the envelope of a row must hold for its neighbours too (interpolation
    # between rows must not leave the region)
    lo_s = np.maximum.reduce([out[1], np.roll(out[1], 1), np.roll(out[1], -1)])
    hi_s = np.minimum.reduce([out[2], np.roll(out[2], 1), np.roll(out[2], -1)])
    lo_s[[0, -1]] = np.maximum(out[1][[0, -1]], out[1][[1, -2]])
    hi_s[[0, -1]] = np.minimum(out[2][[0, -1]], out[2][[1, -2]])
    return out[0], lo_s, hi_s, out[3]


def _longest_run(mask: NDArray[np.bool_]) -> tuple[int, int] | None:
    if not np.any(mask):
        return None
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    starts, ends = edges[0::2], edges[1::2] - 1
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k])


def sweep_aims(region: MappedRegion, spacing_m: float, slow_axis: int = 0
               ) -> tuple[NDArray[np.float64], int]:
    """The sinusoidal sweep as nominal aims ``(theta1, theta2)``, and its number of passes.

    ``slow_axis`` 0: theta1 advances, theta2 oscillates; 1: the other way round.
    """
    if slow_axis not in (0, 1):
        raise ValueError(f"slow_axis: expected 0 or 1, got {slow_axis!r}")
    rows, lo, hi, stretch = _row_envelope(region, slow_axis)
    keep = hi > lo
    if np.sum(keep) < 2:
        raise ValueError("capsule: mapped region too narrow to sweep")
    rows, lo, hi, stretch = rows[keep], lo[keep], hi[keep], stretch[keep]
    dtheta1 = spacing_m / stretch  # theta1 advance per pass, per row
    phi_list, t1_list = [-np.pi / 2], [rows[0]]
    phi, t1 = -np.pi / 2, rows[0]
    for _ in range(MAX_PATH_SAMPLES):
        if t1 >= rows[-1]:
            break
        step = float(np.interp(t1, rows, dtheta1))
        # d theta1 / d phi = step * 2 sin^2(phi) / pi: one step per half period
        mid = phi + _PHI_STEP_RAD / 2
        t1 = min(t1 + step * 2 * np.sin(mid) ** 2 / np.pi * _PHI_STEP_RAD, rows[-1])
        phi += _PHI_STEP_RAD
        phi_list.append(phi)
        t1_list.append(t1)
    else:
        raise ValueError(f"sweep: more than {MAX_PATH_SAMPLES} samples; spacing too fine")
    # finish the pass in progress so the sweep ends on the region's edge
    # (sin(phi) = +-1, i.e. phi an odd multiple of pi/2)
    phi_end = np.pi / 2 * (2 * np.ceil((phi / (np.pi / 2) - 1) / 2 - 1e-9) + 1)
    tail = np.arange(phi + _PHI_STEP_RAD, phi_end, _PHI_STEP_RAD)
    phi_list.extend([*tail.tolist(), phi_end] if phi_end > phi + 1e-12 else [])
    t1_list.extend([rows[-1]] * (len(phi_list) - len(t1_list)))
    ph = np.asarray(phi_list)
    th1 = np.asarray(t1_list)
    c = 0.5 * (np.interp(th1, rows, lo) + np.interp(th1, rows, hi))
    amp = 0.5 * (np.interp(th1, rows, hi) - np.interp(th1, rows, lo))
    passes = int(np.ceil((ph[-1] - ph[0]) / np.pi - 1e-9))
    out = np.column_stack([th1, c + amp * np.sin(ph)])
    return (out if slow_axis == 0 else out[:, ::-1].copy()), passes


def footprints(
    q: ArrayLike,
    capsule: Ellipsoid,
    oct_from_base: ArrayLike,
    params: KinematicParams,
    stage_m: ArrayLike = (0.0, 0.0, 0.0),
) -> NDArray[np.float64]:
    """Where the tool axis of each pose meets the capsule model (OCT frame; NaN if not)."""
    poses = forward_kinematics(np.asarray(q, dtype=np.float64), params, stage_m)
    o_from_b = np.asarray(oct_from_base, dtype=np.float64)
    tips = apply_transform(o_from_b, poses[:, :3, 3])
    axes = apply_rotation(o_from_b, poses[:, :3, 2])
    _, t_far = capsule.ray_intersect(tips, axes)
    ok = np.isfinite(t_far) & (t_far > 0)
    return np.where(ok[:, None], tips + axes * np.where(ok, t_far, 0.0)[:, None], np.nan)


def measure_coverage(
    region: MappedRegion, footprint_m: ArrayLike, working_width_m: float
) -> tuple[float, dict[int, float]]:
    """Area fraction of the region within ``working_width_m / 2`` of a footprint centre."""
    fp = np.asarray(footprint_m, dtype=np.float64)
    fp = fp[np.all(np.isfinite(fp), axis=1)]
    pts = region.target_in_oct_m[region.ok]
    w = region.area_m2[region.ok]
    reg = region.region[region.ok]
    if fp.size == 0 or w.sum() <= 0:
        return 0.0, {}
    dist, _ = cKDTree(fp).query(pts, distance_upper_bound=working_width_m)
    covered = dist <= working_width_m / 2
    by_region = {int(k): float(w[(reg == k) & covered].sum() / w[reg == k].sum())
                 for k in np.unique(reg)}
    return float(w[covered].sum() / w.sum()), by_region


def plan_cleaning(
    capsule: Ellipsoid,
    pupil: PupilAperture,
    oct_from_base: ArrayLike,
    params: KinematicParams,
    limits: JointLimits,
    waypoint_config: WaypointConfig,
    config: CleaningConfig | None = None,
    stage_m: ArrayLike = (0.0, 0.0, 0.0),
) -> CleaningPlan:
    """Plan, time and score the cleaning sweep on the (refitted) capsule model.

    Raises
    ------
    ValueError
        When the model leaves no workable region or the sweep leaves it (the
        CLI reports this as bad input).
    """
    cfg = config or CleaningConfig()
    region = trace_region(capsule, pupil, oct_from_base, params, limits, waypoint_config,
                          cfg.region_step_rad, stage_m)
    axes = ("theta1", "theta2") if cfg.slow_axis == "auto" else (cfg.slow_axis,)
    plans = [_sweep_plan(region, SLOW_AXES.index(a), capsule, pupil, oct_from_base, params,
                         limits, waypoint_config, cfg, stage_m) for a in axes]
    return min(plans, key=lambda p: p.trajectory.duration_s)


def _sweep_plan(region: MappedRegion, slow: int, capsule: Ellipsoid, pupil: PupilAperture,
                oct_from_base: ArrayLike, params: KinematicParams, limits: JointLimits,
                waypoint_config: WaypointConfig, cfg: CleaningConfig, stage_m: ArrayLike
                ) -> CleaningPlan:
    aims, passes = sweep_aims(region, cfg.spacing_m, slow)
    res = classify_aims(aims, capsule, pupil, oct_from_base, params, limits, waypoint_config,
                        stage_m)
    bad = res.status != STATUS_OK
    if np.any(bad):
        raise ValueError(f"sweep: {int(bad.sum())} of {len(aims)} path samples leave the "
                         "mapped region")
    traj = time_path(res.q, limits, cfg.rate_hz, res.target_in_oct_m, cfg.speed_m_s,
                     cfg.surface_accel_m_s2)
    fp = footprints(traj.q, capsule, oct_from_base, params, stage_m)
    coverage, by_region = measure_coverage(region, fp, cfg.working_width_m)
    length = float(np.sum(np.linalg.norm(np.diff(res.target_in_oct_m, axis=0), axis=1)))
    return CleaningPlan(trajectory=traj, path_q=res.q, footprint_in_oct_m=fp, coverage=coverage,
                        coverage_by_region=by_region, mapped_area_m2=region.total_area_m2,
                        passes=passes, path_length_m=length, slow_axis=SLOW_AXES[slow])
