"""Capsule localisation error (paper Sec. V-B, Eq. 10, Fig. 16, Table V).

For every capsule point ``p_b^c`` estimated by the intraocular probe the
error is the Euclidean distance to the closest ground-truth capsule point
``p_g^c``; the paper searches only the 200 um cube centred on ``p_b^c``
(a local fast nearest-neighbour search on the dense ground truth).

A point whose cube holds no ground truth (an error above 100 um along some
axis, as in the paper's uncalibrated gel run with ~0.9 mm errors) would have
no error at all under a strict cube search; such points fall back to the
global nearest neighbour from the same ``scipy.spatial.cKDTree`` and are
counted in ``n_outside_cube`` so a report can say how many there were.
Dropping them instead would hide exactly the errors calibration removes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

CUBE_SIZE_M = 200e-6  # paper: 200 um cubic search area centred at each point
MAX_POINTS = 1_000_000
MAX_TRUTH = 50_000_000


@dataclass(frozen=True)
class LocalizationErrors:
    """Per-point errors and their statistics.

    Attributes
    ----------
    errors_m : ndarray, shape (n,)
        Distance of each point to its nearest ground-truth point (m).
    in_cube : ndarray of bool, shape (n,)
        True where the nearest point was found inside the search cube.
    rms_m, std_m, mean_m : float
        Statistics of ``errors_m`` (NaN when ``n == 0``).
    n_points, n_outside_cube : int
    """

    errors_m: NDArray[np.float64]
    in_cube: NDArray[np.bool_]
    rms_m: float
    std_m: float
    mean_m: float
    n_points: int
    n_outside_cube: int

    def subset(self, mask: ArrayLike) -> LocalizationErrors:
        """Statistics over the points selected by a boolean ``mask`` (e.g. pupillary)."""
        m = np.asarray(mask, dtype=bool)
        if m.shape != self.errors_m.shape:
            raise ValueError(f"mask: expected shape {self.errors_m.shape}, got {m.shape}")
        return _summarise(self.errors_m[m], self.in_cube[m])


def _summarise(errors_m: NDArray[np.float64], in_cube: NDArray[np.bool_]) -> LocalizationErrors:
    nan = float("nan")
    if errors_m.size == 0:
        return LocalizationErrors(errors_m, in_cube, nan, nan, nan, 0, 0)
    return LocalizationErrors(
        errors_m, in_cube,
        float(np.sqrt(np.mean(errors_m**2))), float(np.std(errors_m)), float(np.mean(errors_m)),
        int(errors_m.size), int(np.count_nonzero(~in_cube)),
    )


def _points(name: str, value: ArrayLike, max_rows: int) -> NDArray[np.float64]:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (n, 3), got {a.shape}")
    if a.shape[0] > max_rows:
        raise ValueError(f"{name}: expected at most {max_rows} rows, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    return a


def localization_errors(
    points_m: ArrayLike,
    truth_points_m: ArrayLike | None = None,
    cube_size_m: float = CUBE_SIZE_M,
    tree: cKDTree | None = None,
) -> LocalizationErrors:
    """Distance from each estimated capsule point to the nearest ground truth (paper Eq. 10).

    Parameters
    ----------
    points_m : array_like, shape (n, 3)
        Estimated capsule points ``p_b^c`` (m), in the truth's frame.
    truth_points_m : array_like, shape (m, 3), optional
        Dense ground-truth capsule points (m). Not needed if ``tree`` is given.
    cube_size_m : float
        Edge of the search cube centred on each point (paper: 200 um).
    tree : cKDTree, optional
        A tree on the ground truth, reused across calls.

    Returns
    -------
    LocalizationErrors
    """
    p = _points("points_m", points_m, MAX_POINTS)
    if not (np.isfinite(cube_size_m) and cube_size_m > 0):
        raise ValueError(f"cube_size_m: expected finite > 0, got {cube_size_m!r}")
    if tree is None:
        if truth_points_m is None:
            raise ValueError("truth_points_m: required when tree is not given")
        truth = _points("truth_points_m", truth_points_m, MAX_TRUTH)
        if truth.shape[0] == 0:
            raise ValueError("truth_points_m: expected at least one point")
        tree = cKDTree(truth)
    if p.shape[0] == 0:
        return _summarise(np.zeros(0), np.zeros(0, dtype=bool))
    half = 0.5 * cube_size_m
    errors = np.empty(p.shape[0])
    in_cube = np.zeros(p.shape[0], dtype=bool)
    # Chebyshev ball of radius half = the cube; nearest Euclidean point inside it.
    for i, idx in enumerate(tree.query_ball_point(p, r=half, p=np.inf)):
        if idx:
            errors[i] = float(np.min(np.linalg.norm(tree.data[idx] - p[i], axis=1)))
            in_cube[i] = True
    outside = ~in_cube
    if np.any(outside):
        errors[outside], _ = tree.query(p[outside], k=1)
    return _summarise(errors, in_cube)
