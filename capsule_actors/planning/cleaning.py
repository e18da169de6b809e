"""The cleaning sweep over the mapped capsule, and how much of it it covers (paper Sec. VI-D).

The mapped region is the part of the capsule model the tool can work on at
the stand-off: every nominal aim ``(theta1, theta2)`` whose ray from the RCM
passes the pupil, meets the capsule inside the bag below the iris with an
acceptable incidence, and whose tooltip (pulled back by the stand-off) has a
joint solution inside the limits -- the same test as the scanning waypoints
(:func:`capsule_actors.planning.waypoints.classify_aims`), traced on a fine grid. It
holds both the pupillary region and the equatorial region the scan mapped.

Since a 1 mm stand-off along the axis leaves the tooltip much closer to the
wall elsewhere when the beam is oblique (at the waypoints' 75 deg the tip
of the simulated sweeps came within 0.1 mm of the capsule model, and the
closed loop drove it into the pig's residual-lens layer), the cleaning
region also requires the tooltip to keep ``min_clearance_m`` (0.3 mm) from
the capsule model (``WaypointConfig.min_clearance_m``). The plan reports
the area and coverage of the region without that clearance too.

The sweep is a sinusoid: the fast axis (``theta2`` or ``theta1``, the
shorter sweep is kept) follows ``c(s) + A(s) sin(phi)`` where
``[c - A, c + A]`` is the region's extent on row ``s``, and ``s`` -- the
surface distance along the slow axis, measured per column on the capsule
model (:func:`_geodesic_grid`) -- advances one pass spacing per half period.
Rows of constant ``s`` are exactly one spacing apart along the slow axis
everywhere on the capsule, so no pass is wasted on the rows where equal
joint increments would bunch up (the previous rule took the row's largest
surface stretch and spent ~30 % more path). The advance is weighted by
``sin^2(phi)``: it happens mostly while the fast axis turns round, so the
passes cross the middle of the region parallel and the turnarounds are
U-turns at full speed, slowed only by the joint accelerations.

Parameters (stated, with their reasons):

* working width ``working_width_m``: the band of capsule one pass cleans,
  taken as the tool's diameter (the scenario's ``robot.tool_diameter_mm``,
  0.64 mm for a 23 G tube). It is an assumption: the paper does not give
  the footprint of its polishing flow; a tool held at 1 mm cleans by the
  irrigation/aspiration stream, whose width at the tissue is about the
  tube's bore, not more. Every duration scales as 1 / width.
* pass spacing = working width - 2 x ``footprint_error_m`` (50 um, the
  paper's robot-OCT registration error). Measured on the simulated eyes:
  25 um (0.59 mm spacing) still gives >= 95 % but with ~0.2 % to spare on
  the phantom, so the 50 um margin is kept.
* surface speed ``surface_speed_m_s``: :data:`DEFAULT_SURFACE_SPEED_M_S`,
  capped per segment where the axial sensitivity ``sec(incidence)``
  changes faster than ``sensitivity_rate_per_s`` along the path
  (:func:`segment_speeds`): both the fastest values at which the closed
  distance loop kept the stand-off safe on the built-in scenarios
  (:mod:`capsule_actors.lab.cleaning_speed`, curves in docs/planning.md); the
  joint speeds (``d3`` minus the PI's reserve) and accelerations
  (:data:`capsule_actors.planning.trajectory.DEFAULT_ACCEL`) bound it as well.

Coverage is measured, not assumed: the mapped region is sampled on the fine
aim grid, each sample weighted by the capsule area it stands for
(``r^2 cos(theta2) dtheta1 dtheta2 / cos(incidence)``), and a sample counts
as covered when the footprint centre of some set-point of the timed
trajectory (forward kinematics -> tool axis -> capsule model) comes within
half the working width.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import RegularGridInterpolator
from scipy.spatial import cKDTree

from capsule_actors.geometry import Ellipsoid, apply_rotation, apply_transform, invert_transform
from capsule_actors.kinematics import JointLimits, KinematicParams, forward_kinematics
from capsule_actors.planning.trajectory import (
    DEFAULT_ACCEL,
    DEFAULT_RATE_HZ,
    JointTrajectory,
    time_path,
)
from capsule_actors.planning.waypoints import (
    STATUS_OK,
    PupilAperture,
    WaypointConfig,
    aim_grid,
    classify_aims,
)

MAX_REGION_SAMPLES = 250_000  # fine-grid rays traced per region (~0.5 s of numpy)
MAX_PATH_SAMPLES = 400_000
_PHI_STEP_RAD = np.deg2rad(4.0)  # 90 path samples per period of the sweep
MAX_ERODE = 4  # fine steps (1 deg at 0.25 deg) the sweep may give up at the region's edge


SLOW_AXES = ("theta1", "theta2", "auto")
# Measured with the closed loop (cleaning_speed, whole sweeps, seed of the
# scenario; docs/planning.md). At one uniform speed the sweep is safe up to
# 3.5 mm/s on the phantom but only 1.5 mm/s on the pig eye, whose residual
# lens in the equatorial band, seen at 55-65 deg incidence, changes the axial
# distance ~5x faster per mm than the pupillary capsule does. With the
# sensitivity cap below, 3.5 mm/s is safe on both (4.0 on the phantom too).
DEFAULT_SURFACE_SPEED_M_S = 3.5e-3
# Largest safe rate of change of the axial sensitivity sec(incidence):
# measured on the pig at 3.5 mm/s, 0.5 /s safe (d >= 0.81 mm), 0.75 /s not
# (0.799 mm).
DEFAULT_SENSITIVITY_RATE_PER_S = 0.5
# The same cap when the feed-forward d3 carries the scan's measured-minus-
# modelled tissue distance (plan_cleaning's ``axial_correction``): the error
# the loop must follow is then the interpolation residual between waypoints
# (open loop ~15-21 um mean on the lens-shaped pig instead of ~215 um), so
# the sensitivity may change faster, and the surface speed be higher.
# Measured with the closed loop on the pig (scenario seeds 2 and 3) and the
# phantom (docs/planning.md): at 3.5 mm/s, 1.0 /s safe on both pig seeds
# (d >= 0.90 mm, 15 um mean error), 2.0 /s within 11 um of the 0.8 mm floor;
# at 1.0 /s, 3.5, 4, 4.5, 5 and 6 mm/s all safe on both pig seeds and the
# phantom (5 mm/s: pig d >= 0.90 mm, mean 15-18 um; phantom 0.96 mm, 10 um),
# and 0.75 / 1.25 /s safe at 5 mm/s. 5 mm/s and 1.0 /s have safe neighbours
# on every side.
CORRECTED_SENSITIVITY_RATE_PER_S = 1.0
CORRECTED_SURFACE_SPEED_M_S = 5.0e-3


@dataclass(frozen=True)
class CleaningConfig:
    """Parameters of the sweep; see the module docstring for the reasoning.

    ``surface_speed_m_s`` None means :data:`DEFAULT_SURFACE_SPEED_M_S`.
    ``loop_rate_hz`` is kept for configuration compatibility; the speed no
    longer follows a rule of thumb on it.
    """

    working_width_m: float = 0.64e-3
    footprint_error_m: float = 50e-6
    loop_rate_hz: float = 10.0
    surface_speed_m_s: float | None = None
    surface_accel_m_s2: float = 0.02
    region_step_rad: float = float(np.deg2rad(0.25))
    rate_hz: float = DEFAULT_RATE_HZ
    slow_axis: str = "auto"  # "theta1", "theta2" or "auto" (the shorter sweep)
    # The PI correction moves d3 at up to its rate limit (distance_control:
    # 2 mm/s) on top of the feed-forward; the inner loop's profile cannot go
    # faster than the joint limit (5 mm/s), so the feed-forward keeps this
    # much in reserve (measured: without it the arm falls behind a fast d3
    # retraction and the stand-off collapses, docs/planning.md).
    d3_velocity_reserve_m_s: float = 2.0e-3
    # Least tooltip-to-capsule-model distance while cleaning (see the module
    # docstring): the mapped region excludes aims whose tip would be closer.
    min_clearance_m: float = 0.3e-3
    # Slow down where the axial stand-off is sensitive and that sensitivity
    # changes: a normal model error delta appears along the beam as
    # delta * sec(incidence), so sweeping across incidences makes the error
    # the loop must follow change at v * |d sec / ds| * delta. The speed is
    # capped so that |d sec(incidence) / dt| <= this rate (1/s); None: the
    # surface speed everywhere.
    sensitivity_rate_per_s: float | None = DEFAULT_SENSITIVITY_RATE_PER_S
    joint_accel: tuple[float, float, float, float] = tuple(float(a) for a in DEFAULT_ACCEL)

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
            "d3_velocity_reserve_m_s": 0 <= self.d3_velocity_reserve_m_s < 5e-3,
            "min_clearance_m": 0 <= self.min_clearance_m <= 1e-3,
            "sensitivity_rate_per_s": self.sensitivity_rate_per_s is None
            or 0 < self.sensitivity_rate_per_s <= 100,
        }
        for name, ok in checks.items():
            value = speed if name == "surface_speed_m_s" else getattr(self, name)
            value = 1.0 if value is None else value
            if not (np.isfinite(value) and ok):
                raise ValueError(f"{name}: {value!r} is out of range")

    @property
    def speed_m_s(self) -> float:
        if self.surface_speed_m_s is not None:
            return float(self.surface_speed_m_s)
        return DEFAULT_SURFACE_SPEED_M_S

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
    ``path_target_in_oct_m`` (m, 3) the capsule-model point of each path
    sample (the surface the speed limit applies to).
    ``unrestricted_area_m2`` / ``unrestricted_coverage``: the region and its
    covered fraction without the cleaning clearance (the scanning waypoints'
    test alone), for comparison; NaN when the clearance did not restrict it.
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
    path_target_in_oct_m: NDArray[np.float64] | None = None
    path_incidence_cos: NDArray[np.float64] | None = None
    unrestricted_area_m2: float = float("nan")
    unrestricted_coverage: float = float("nan")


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


def _geodesic_grid(region: MappedRegion, slow: int) -> tuple[NDArray[np.float64], ...]:
    """The region resampled on rows of equal surface distance along the slow axis.

    Per fast-axis column, ``s`` is the arc length on the capsule model along
    the slow axis from the grid's first row (outside the region, where the
    model has no point, each step counts as the row's median step). Rows of
    constant ``s`` are the sweep's passes: neighbouring rows are the same
    surface distance apart measured along the slow axis everywhere, and at
    most that apart measured across them.

    Returns
    -------
    s_m : (S,) float
        Row coordinates (m of surface), uniform.
    fast_rad : (n2,) float
        Fast-axis angles of the columns.
    ok : (S, n2) bool
        Sample inside the region (nearest fine-grid cell).
    slow_rad : (S, n2) float
        Slow-axis angle of each sample.
    """
    ok = region.ok.reshape(region.shape)
    aims = region.aims_rad.reshape(*region.shape, 2)
    pts = region.target_in_oct_m.reshape(*region.shape, 3)
    if slow == 1:  # rows of constant theta2; (slow, fast) angle order
        ok, pts = ok.T, pts.transpose(1, 0, 2)
        aims = aims.transpose(1, 0, 2)[..., ::-1]
    n1, n2 = ok.shape
    if n1 < 2 or n2 < 2:
        raise ValueError("capsule: mapped region is a single row; nothing to sweep")
    slow_axis = aims[:, 0, 0]
    fast_axis = aims[0, :, 1]
    inc = np.linalg.norm(np.diff(pts, axis=0), axis=2)  # (n1 - 1, n2), NaN outside
    if not np.any(np.isfinite(inc)):
        raise ValueError("capsule: mapped region rows do not connect")
    fin = np.isfinite(inc)
    overall = float(np.median(inc[fin]))
    row_med = np.array([float(np.median(r[f])) if np.any(f) else overall
                        for r, f in zip(inc, fin, strict=True)])
    inc = np.where(np.isfinite(inc), inc, row_med[:, None])
    s_col = np.vstack([np.zeros((1, n2)), np.cumsum(inc, axis=0)])  # (n1, n2), increasing
    okc = np.flatnonzero(ok.any(axis=0))
    s_lo = min(float(s_col[ok[:, j], j].min()) for j in okc)
    s_hi = max(float(s_col[ok[:, j], j].max()) for j in okc)
    ds = overall
    s_rows = np.arange(s_lo, s_hi + 0.5 * ds, ds)
    slow_s = np.column_stack([np.interp(s_rows, s_col[:, j], slow_axis) for j in range(n2)])
    step = slow_axis[1] - slow_axis[0]
    # inside only when both fine cells around the sample are (conservative)
    pos = (slow_s - slow_axis[0]) / step
    i0 = np.clip(np.floor(pos).astype(np.int64), 0, n1 - 1)
    i1 = np.clip(i0 + 1, 0, n1 - 1)
    cols = np.arange(n2)[None, :]
    ok_s = ok[i0, cols] & ok[i1, cols]
    return s_rows, fast_axis, ok_s, slow_s


def _envelope(s_rows: NDArray[np.float64], fast: NDArray[np.float64], ok: NDArray[np.bool_]
              ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Per row with a run inside the region: its coordinate and fast-axis extent,
    narrowed to its neighbours' (interpolating between rows must not leave it)."""
    rows, lo, hi = [], [], []
    for i in range(len(s_rows)):
        run = _longest_run(ok[i])
        if run is None:
            continue
        rows.append(s_rows[i])
        lo.append(fast[run[0]])
        hi.append(fast[run[1]])
    r, lo_a, hi_a = (np.asarray(v, dtype=np.float64) for v in (rows, lo, hi))
    if r.size < 2:
        raise ValueError("capsule: mapped region is a single row; nothing to sweep")
    lo_s = np.maximum.reduce([lo_a, np.roll(lo_a, 1), np.roll(lo_a, -1)])
    hi_s = np.minimum.reduce([hi_a, np.roll(hi_a, 1), np.roll(hi_a, -1)])
    lo_s[[0, -1]] = np.maximum(lo_a[[0, -1]], lo_a[[1, -2]])
    hi_s[[0, -1]] = np.minimum(hi_a[[0, -1]], hi_a[[1, -2]])
    return r, lo_s, hi_s


def _longest_run(mask: NDArray[np.bool_]) -> tuple[int, int] | None:
    if not np.any(mask):
        return None
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    starts, ends = edges[0::2], edges[1::2] - 1
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k])


def sweep_aims(region: MappedRegion, spacing_m: float, slow_axis: int = 0,
               erode: int = 0) -> tuple[NDArray[np.float64], int]:
    """The sinusoidal sweep as nominal aims ``(theta1, theta2)``, and its number of passes.

    ``slow_axis`` 0: theta1 advances, theta2 oscillates; 1: the other way round.
    Passes are rows of constant surface distance ``s`` along the slow axis
    (:func:`_geodesic_grid`), at most ``spacing_m`` apart (whole passes from
    edge to edge); the middle of the first and last pass lies half a
    spacing inside the region's edge rows, so their bands reach the edge.
    ``erode`` narrows every row's fast-axis extent by that many fine steps
    (the caller's retry when interpolation between rows grazes the edge).
    """
    if slow_axis not in (0, 1):
        raise ValueError(f"slow_axis: expected 0 or 1, got {slow_axis!r}")
    if not (np.isfinite(spacing_m) and spacing_m > 0):
        raise ValueError(f"spacing_m: expected > 0, got {spacing_m!r}")
    s_rows, fast, ok_s, slow_s = _geodesic_grid(region, slow_axis)
    rows, lo, hi = _envelope(s_rows, fast, ok_s)
    lo, hi = lo + erode * (fast[1] - fast[0]), hi - erode * (fast[1] - fast[0])
    keep = hi > lo
    if np.sum(keep) < 2:
        raise ValueError("capsule: mapped region too narrow to sweep")
    rows, lo, hi = rows[keep], lo[keep], hi[keep]
    ph, s = _serpentine(rows[0], rows[-1], spacing_m)
    c = 0.5 * (np.interp(s, rows, lo) + np.interp(s, rows, hi))
    amp = 0.5 * (np.interp(s, rows, hi) - np.interp(s, rows, lo))
    fast_path = c + amp * np.sin(ph)
    slow_path = RegularGridInterpolator((s_rows, fast), slow_s, bounds_error=False,
                                        fill_value=None)(np.column_stack([s, fast_path]))
    passes = int(np.ceil((ph[-1] - ph[0]) / np.pi - 1e-9))
    out = np.column_stack([slow_path, fast_path])
    return (out if slow_axis == 0 else out[:, ::-1].copy()), passes


def _serpentine(first: float, last: float, spacing: float
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Phase ``phi`` and row coordinate ``s`` of the sweep from ``first`` to ``last``.

    ``s`` advances one ``spacing`` per half period, weighted by ``sin^2(phi)``
    (mostly while the fast axis turns round); the sweep starts and ends on
    the fast axis's edge (``sin(phi) = -+1``).
    """
    n_half = max(1, int(np.ceil((last - first) / spacing - 1e-9)))
    step = (last - first) / n_half  # <= spacing: whole passes from edge to edge
    n = int(np.ceil(np.pi / _PHI_STEP_RAD)) * n_half
    if n + 1 > MAX_PATH_SAMPLES:
        raise ValueError(f"sweep: more than {MAX_PATH_SAMPLES} samples; spacing too fine")
    ph = -np.pi / 2 + np.linspace(0.0, n_half * np.pi, n + 1)
    # d s / d phi = step * 2 sin^2(phi) / pi integrates to step per half period
    u = ph + np.pi / 2
    s = first + step / np.pi * (u + 0.5 * np.sin(2 * u))
    return ph, np.minimum(s, last)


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
    axial_correction: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None = None,
) -> CleaningPlan:
    """Plan, time and score the cleaning sweep on the (refitted) capsule model.

    ``axial_correction`` (optional): maps aims ``(m, 2)`` ``(theta1, theta2)``
    to a ``d3`` offset (m) added to the model's insertion -- the measured
    minus modelled tissue distance of the scan
    (:class:`capsule_actors.planning.axial_correction.AxialCorrection`), so the feed-forward
    holds the stand-off to the tissue the scan saw. Samples the offset
    pushes out of the joint limits leave the region (eroded like any other).

    Raises
    ------
    ValueError
        When the model leaves no workable region or the sweep leaves it (the
        CLI reports this as bad input).
    """
    cfg = config or CleaningConfig()
    clean_wcfg = replace(waypoint_config, min_clearance_m=max(
        waypoint_config.min_clearance_m, min(cfg.min_clearance_m, waypoint_config.standoff_m)))
    region = trace_region(capsule, pupil, oct_from_base, params, limits, clean_wcfg,
                          cfg.region_step_rad, stage_m)
    axes = ("theta1", "theta2") if cfg.slow_axis == "auto" else (cfg.slow_axis,)
    plans = [_sweep_plan(region, SLOW_AXES.index(a), capsule, pupil, oct_from_base, params,
                         limits, clean_wcfg, cfg, stage_m, axial_correction) for a in axes]
    best = min(plans, key=lambda p: p.trajectory.duration_s)
    if clean_wcfg.min_clearance_m <= waypoint_config.min_clearance_m:
        return best
    full = trace_region(capsule, pupil, oct_from_base, params, limits, waypoint_config,
                        cfg.region_step_rad, stage_m)
    cov, _ = measure_coverage(full, best.footprint_in_oct_m, cfg.working_width_m)
    return replace(best, unrestricted_area_m2=full.total_area_m2, unrestricted_coverage=cov)


SENSITIVITY_LENGTH_M = 0.5e-3  # d sec / ds over +-0.5 mm of path: the loop's ~1 s at ~1 mm/s


def segment_speeds(surface_points_m: ArrayLike, incidence_cos: ArrayLike,
                   config: CleaningConfig) -> NDArray[np.float64]:
    """Surface speed per path segment: ``config.speed_m_s``, capped where the axial
    sensitivity ``sec(incidence)`` changes faster than ``sensitivity_rate_per_s``."""
    p = np.asarray(surface_points_m, dtype=np.float64)
    c = np.asarray(incidence_cos, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or c.shape != (p.shape[0],):
        raise ValueError(f"surface_points_m, incidence_cos: expected (m, 3), (m,); got "
                         f"{p.shape}, {c.shape}")
    if not (np.all(np.isfinite(c)) and np.all((c > 0) & (c <= 1 + 1e-9))):
        raise ValueError("incidence_cos: expected finite values in (0, 1]")
    v = np.full(p.shape[0] - 1, config.speed_m_s)
    if config.sensitivity_rate_per_s is None:
        return v
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    mid = 0.5 * (s[:-1] + s[1:])
    h = SENSITIVITY_LENGTH_M
    sec = 1.0 / c
    slope = np.abs(np.interp(mid + h, s, sec) - np.interp(mid - h, s, sec)) / (2 * h)
    with np.errstate(divide="ignore"):
        cap = np.where(slope > 0, config.sensitivity_rate_per_s / np.where(slope > 0, slope, 1),
                       np.inf)
    return np.minimum(v, cap)


def time_sweep(q_path: ArrayLike, surface_points_m: ArrayLike, limits: JointLimits,
               config: CleaningConfig, incidence_cos: ArrayLike | None = None
               ) -> JointTrajectory:
    """Time the sweep: surface speed (per segment, :func:`segment_speeds`, when the
    incidence is given), joint speeds (d3 less the PI's reserve), joint
    accelerations and rest-to-rest ramps (:func:`capsule_actors.planning.trajectory.time_path`)."""
    vel = limits.velocity.copy()
    if not config.d3_velocity_reserve_m_s < vel[2]:
        raise ValueError(f"d3_velocity_reserve_m_s: {config.d3_velocity_reserve_m_s} leaves "
                         f"no d3 speed of {vel[2]}")
    vel[2] -= config.d3_velocity_reserve_m_s
    timing = JointLimits(lower=limits.lower, upper=limits.upper, velocity=vel)
    speed: float | NDArray[np.float64] = config.speed_m_s
    if incidence_cos is not None:
        speed = segment_speeds(surface_points_m, incidence_cos, config)
    return time_path(q_path, timing, config.rate_hz, surface_points_m, speed,
                     config.surface_accel_m_s2, np.asarray(config.joint_accel))


def _sweep_plan(region: MappedRegion, slow: int, capsule: Ellipsoid, pupil: PupilAperture,
                oct_from_base: ArrayLike, params: KinematicParams, limits: JointLimits,
                waypoint_config: WaypointConfig, cfg: CleaningConfig, stage_m: ArrayLike,
                axial_correction: Callable[[NDArray[np.float64]], NDArray[np.float64]] | None
                = None) -> CleaningPlan:
    for erode in range(MAX_ERODE + 1):
        aims, passes = sweep_aims(region, cfg.spacing_m, slow, erode)
        res = classify_aims(aims, capsule, pupil, oct_from_base, params, limits,
                            waypoint_config, stage_m)
        bad = res.status != STATUS_OK
        if axial_correction is not None and not np.any(bad):
            q = res.q.copy()
            off = np.asarray(axial_correction(aims), dtype=np.float64)
            if off.shape != (len(aims),) or not np.all(np.isfinite(off)):
                raise ValueError("axial_correction: expected a finite offset per aim")
            q[:, 2] += off
            res = replace(res, q=q)
            bad = ~limits.contains(q)
        if not np.any(bad):
            break
    else:
        raise ValueError(f"sweep: {int(bad.sum())} of {len(aims)} path samples leave the "
                         "mapped region")
    traj = time_sweep(res.q, res.target_in_oct_m, limits, cfg, res.incidence_cos)
    fp = footprints(traj.q, capsule, oct_from_base, params, stage_m)
    coverage, by_region = measure_coverage(region, fp, cfg.working_width_m)
    length = float(np.sum(np.linalg.norm(np.diff(res.target_in_oct_m, axis=0), axis=1)))
    return CleaningPlan(trajectory=traj, path_q=res.q, footprint_in_oct_m=fp, coverage=coverage,
                        coverage_by_region=by_region, mapped_area_m2=region.total_area_m2,
                        passes=passes, path_length_m=length, slow_axis=SLOW_AXES[slow],
                        path_target_in_oct_m=res.target_in_oct_m,
                        path_incidence_cos=res.incidence_cos)
