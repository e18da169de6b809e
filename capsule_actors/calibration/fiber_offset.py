"""Fibre-offset calibration against the corrected V-scan (paper Sec. IV-C, Eqs. 7-8).

The fibre sits inside the metal tube at an unknown axial offset ``d_tip``
from the tooltip that forward kinematics reports. With the probe at ~20
poses over the pupillary capsule, each A-scan distance ``d`` gives a tissue
point (Eq. 7, with the offset made explicit)::

    p = p_tip + z_tip * (d_tip + d)

where ``p_tip`` and ``z_tip`` are the tooltip position and shaft direction
in the OCT frame (forward kinematics through the robot-OCT registration).
The same tissue is visible in the refraction-corrected transpupillary V-scan
as a point cloud; ``d_tip`` minimises the mean Euclidean distance from the
tissue points to their nearest cloud points (Eq. 8), found with a
``scipy.spatial.cKDTree``.

Sign convention: ``fiber_offset_m`` (= ``d_tip``) is the position of the
fibre end along the shaft direction relative to the metal tooltip, positive
when the fibre end lies ahead of (deeper than) the tooltip.

The paper minimises Eq. 8 by gradient descent. The mean nearest-neighbour
distance of a discrete cloud is piecewise smooth with small ripples at the
cloud's sample spacing, so here a coarse grid over the search interval
finds the basin and a bounded Brent search
(``scipy.optimize.minimize_scalar``) refines it; this cannot stall on a
ripple and never leaves the interval.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize
from scipy.spatial import cKDTree

N_POSES = 20  # paper: 20 robot positions in the pupillary region
DEFAULT_BOUND_M = 2e-3  # search d_tip in [-2, 2] mm: larger than any fibre mounting error
GRID_STEP_M = 10e-6  # coarse grid spacing; below the 25 um lateral V-scan spacing
MIN_POINTS = 3
# A pose's own best offset is looked for this close to the joint estimate: its
# ray crosses the pupillary capsule once there (the poses' scatter on the pig
# is tens of um); further out a ray may meet another piece of the cloud.
PER_POSE_WINDOW_M = 0.5e-3
# A ray that meets the cloud passes within about the grid step of a point (25
# um V-scan spacing); one aimed past the cloud's edge (6 of the phantom's 20
# poses, 4 of the pig --quick's 8) only comes nearest to the edge, and its
# "crossing" says nothing about d_tip: its scatter is left out.
CROSSING_TOLERANCE_M = 50e-6
MAX_POINTS = 100_000
MAX_CLOUD = 20_000_000


@dataclass(frozen=True)
class FiberOffsetFit:
    """Result of :func:`fit_fiber_offset`.

    Attributes
    ----------
    ok : bool
        False when the minimum sits on the search interval's border or the
        inputs could not constrain it (see ``reason``).
    fiber_offset_m : float
        Estimated ``d_tip`` (m), see the module's sign convention.
    mean_distance_m : float
        Eq. 8 objective at the estimate (m).
    mean_distance_before_m : float
        Eq. 8 objective at ``d_tip = 0`` (uncalibrated), for comparison.
    residual_rms_m : float
        RMS of the nearest-neighbour distances at the estimate (m).
    n_points : int
    n_evaluations : int
    reason : str
    fiber_offset_std_m : float
        Standard error of ``fiber_offset_m`` from the poses' scatter: the
        spread of each pose's own best offset (its ray's crossing of the
        cloud, within PER_POSE_WINDOW_M of the estimate; poses whose ray
        passes the cloud by are left out) over sqrt(poses).
        What is common to every pose (the index's scaling of the V-scan, the
        eye's displacement between the V-scan and the A-scans) is not in it.
    pose_spread_m : float
        That spread (std of the poses within 4 robust sigmas of their median), m.
    """

    ok: bool
    fiber_offset_m: float
    mean_distance_m: float
    mean_distance_before_m: float
    residual_rms_m: float
    n_points: int
    n_evaluations: int
    reason: str = ""
    fiber_offset_std_m: float = float("nan")
    pose_spread_m: float = float("nan")


def _points(name: str, value: ArrayLike, max_rows: int) -> NDArray[np.float64]:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (n, 3), got {a.shape}")
    if not 1 <= a.shape[0] <= max_rows:
        raise ValueError(f"{name}: expected 1..{max_rows} rows, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    return a


def _unit_axes(axis: ArrayLike, n: int) -> NDArray[np.float64]:
    z = _points("axis", axis, MAX_POINTS)
    if z.shape[0] != n:
        raise ValueError(f"axis: expected {n} rows, got {z.shape[0]}")
    norm = np.linalg.norm(z, axis=1)
    if not np.all(np.abs(norm - 1.0) < 1e-6):
        raise ValueError("axis: expected unit vectors")
    return z


def tissue_points(
    tip_m: ArrayLike, axis: ArrayLike, distance_m: ArrayLike, fiber_offset_m: float = 0.0
) -> NDArray[np.float64]:
    """Tissue points ``p = tip + axis * (fiber_offset_m + distance)`` (paper Eq. 7).

    Parameters
    ----------
    tip_m : array_like, shape (n, 3)
        Tooltip positions (m) in the frame the result is wanted in.
    axis : array_like, shape (n, 3)
        Unit shaft directions in the same frame.
    distance_m : array_like, shape (n,)
        Physical A-scan distances from the fibre end (m).
    fiber_offset_m : float
        ``d_tip`` (m).

    Returns
    -------
    ndarray, shape (n, 3)
    """
    tip = _points("tip_m", tip_m, MAX_POINTS)
    z = _unit_axes(axis, tip.shape[0])
    d = np.asarray(distance_m, dtype=np.float64)
    if d.shape != (tip.shape[0],) or not np.all(np.isfinite(d)):
        raise ValueError(f"distance_m: expected finite ({tip.shape[0]},), got {d.shape}")
    if not np.isfinite(fiber_offset_m):
        raise ValueError(f"fiber_offset_m: expected finite, got {fiber_offset_m!r}")
    return tip + z * (float(fiber_offset_m) + d)[:, None]


def fit_fiber_offset(
    tip_m: ArrayLike,
    axis: ArrayLike,
    distance_m: ArrayLike,
    reference_points_m: ArrayLike,
    bound_m: float = DEFAULT_BOUND_M,
    tree: cKDTree | None = None,
) -> FiberOffsetFit:
    """Estimate ``d_tip`` by minimising the mean nearest-neighbour distance (paper Eq. 8).

    Parameters
    ----------
    tip_m, axis, distance_m
        As in :func:`tissue_points`, expressed in the reference cloud's frame.
    reference_points_m : array_like, shape (m, 3)
        The refraction-corrected V-scan point cloud of the same tissue (m).
    bound_m : float
        Search ``d_tip`` in ``[-bound_m, bound_m]``.
    tree : cKDTree, optional
        A tree already built on ``reference_points_m`` (saves the build).

    Returns
    -------
    FiberOffsetFit
    """
    tip = _points("tip_m", tip_m, MAX_POINTS)
    z = _unit_axes(axis, tip.shape[0])
    d = np.asarray(distance_m, dtype=np.float64)
    if d.shape != (tip.shape[0],) or not np.all(np.isfinite(d)):
        raise ValueError(f"distance_m: expected finite ({tip.shape[0]},), got {d.shape}")
    if tip.shape[0] < MIN_POINTS:
        raise ValueError(f"tip_m: expected >= {MIN_POINTS} poses, got {tip.shape[0]}")
    if not (np.isfinite(bound_m) and 0 < bound_m <= 0.02):
        raise ValueError(f"bound_m: expected 0 < bound <= 20 mm, got {bound_m!r}")
    if tree is None:
        tree = cKDTree(_points("reference_points_m", reference_points_m, MAX_CLOUD))
    base = tip + z * d[:, None]
    n_eval = 0

    def nn(offset_m: float) -> NDArray[np.float64]:
        nonlocal n_eval
        n_eval += 1
        dist, _ = tree.query(base + z * offset_m, k=1)
        return dist

    def objective(offset_m: float) -> float:
        return float(np.mean(nn(offset_m)))

    n_grid = int(np.ceil(2 * bound_m / GRID_STEP_M)) + 1
    grid = np.linspace(-bound_m, bound_m, n_grid)
    # One vectorised query for the whole grid: (grid, poses, 3).
    cand = base[None, :, :] + grid[:, None, None] * z[None, :, :]
    dist, _ = tree.query(cand.reshape(-1, 3), k=1)
    means = dist.reshape(n_grid, -1).mean(axis=1)
    n_eval += n_grid
    k = int(np.argmin(means))
    lo = grid[max(k - 1, 0)]
    hi = grid[min(k + 1, n_grid - 1)]
    sol = optimize.minimize_scalar(objective, bounds=(lo, hi), method="bounded",
                                   options={"xatol": 1e-7, "maxiter": 100})
    best = float(sol.x) if sol.fun <= means[k] else float(grid[k])
    after = nn(best)
    before = float(np.mean(nn(0.0)))
    spread, std = _pose_scatter(grid, dist.reshape(n_grid, -1), best)
    ok, reason = True, ""
    if k in (0, n_grid - 1):
        ok, reason = False, f"minimum on the search border (+-{bound_m * 1e3:g} mm)"
    return FiberOffsetFit(ok, best, float(np.mean(after)), before,
                          float(np.sqrt(np.mean(after**2))), int(tip.shape[0]), n_eval, reason,
                          std, spread)


def _pose_scatter(grid: NDArray[np.float64], dist: NDArray[np.float64], best_m: float
                  ) -> tuple[float, float]:
    """(robust spread, standard error) of the poses' own best offsets near ``best_m``."""
    near = np.abs(grid - best_m) <= PER_POSE_WINDOW_M
    crosses = dist[near].min(axis=0) <= CROSSING_TOLERANCE_M
    if crosses.sum() >= MIN_POINTS:  # a ray past the cloud's edge has no crossing
        dist = dist[:, crosses]
    own = grid[near][np.argmin(dist[near], axis=0)]
    # The std of the poses within 4 robust sigmas (the MAD alone is a poor
    # estimate from 20 poses), the grid's 10 um quantisation as a floor.
    mad = 1.4826 * float(np.median(np.abs(own - np.median(own))))
    floor = GRID_STEP_M / np.sqrt(12.0)
    keep = own[np.abs(own - np.median(own)) <= 4.0 * max(mad, floor)]
    spread = max(float(np.std(keep, ddof=1)) if keep.size > 1 else 0.0, floor)
    return spread, spread / np.sqrt(keep.size)
