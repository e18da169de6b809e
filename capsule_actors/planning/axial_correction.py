"""The axial correction of a cleaning plan: measured minus modelled distance per scanned waypoint.

The equatorial scan measured the distance to the tissue at each waypoint;
the difference from the capsule model along the same axis, interpolated in
joint angles, moves the sweep's set-points along the beam (docs/planning.md).
Built by the procedure's cleaning step from its scan rows and by the lab's
mapping study from its simulated scan.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class AxialCorrection:
    """Measured minus modelled distance to the first tissue surface along the beam.

    At each scanned waypoint ``aims_rad`` (k, 2) ``(theta1, theta2)`` the
    tracker measured the distance to the tissue it follows (the residual lens
    where it lines the bag); ``offset_m`` (k,) is that minus the distance the
    capsule model predicts along the same planned axis. Added to a pose's
    ``d3`` it moves the tip along the beam so that the stand-off is measured
    to the tissue, not the model: what remains for the distance loop is the
    interpolation error between waypoints and the motion of the eye.
    :meth:`at` interpolates linearly between the waypoints (Delaunay, in
    joint angles) and takes the nearest waypoint outside their hull.
    """

    aims_rad: NDArray[np.float64]
    offset_m: NDArray[np.float64]

    def at(self, aims_rad: ArrayLike) -> NDArray[np.float64]:
        a = np.asarray(aims_rad, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 2:
            raise ValueError(f"aims_rad: expected (m, 2), got {a.shape}")
        out = LinearNDInterpolator(self.aims_rad, self.offset_m)(a)
        miss = ~np.isfinite(out)
        if np.any(miss):
            out[miss] = NearestNDInterpolator(self.aims_rad, self.offset_m)(a[miss])
        return np.asarray(out, dtype=np.float64)


MIN_CORRECTION_POINTS = 4
# A measured offset is an outlier when it differs from the median of its
# nearest waypoints (in joint angles) by more than _OUTLIER_MADS robust
# sigmas of those differences and by more than _OUTLIER_FLOOR_M (neighbours
# 3 deg apart at 60-75 deg incidence differ by ~0.1-0.2 mm along the beam;
# the misread that motivated this was 1.3 mm, see docs/planning.md).
_NEIGHBOURS = 6
_OUTLIER_MADS = 5.0
_OUTLIER_FLOOR_M = 0.25e-3


def consistent_offsets(aims_rad: ArrayLike, offset_m: ArrayLike) -> NDArray[np.bool_]:
    """Which offsets agree with their neighbours (for scans that cannot mark a
    find unresolved, e.g. the procedure's distances without A-scans)."""
    a = np.asarray(aims_rad, dtype=np.float64)
    o = np.asarray(offset_m, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or o.shape != (a.shape[0],):
        raise ValueError(f"aims_rad, offset_m: expected (k, 2), (k,); got {a.shape}, {o.shape}")
    if len(o) <= _NEIGHBOURS:
        return np.ones(len(o), dtype=bool)
    _, idx = cKDTree(a).query(a, k=_NEIGHBOURS + 1)
    r = o - np.median(o[idx[:, 1:]], axis=1)
    scale = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    return np.abs(r) <= max(_OUTLIER_MADS * scale, _OUTLIER_FLOOR_M)
