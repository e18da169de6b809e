"""In-situ refractive-index calibration from d3 steps (paper Sec. IV-A, Table II).

The probe aims at a target tissue; the robot inserts the tool along its
shaft in ``d3`` steps of 50 um, 20 positions in all; at each position the
tracker's converged *optical* distance is recorded. Inserting the tool by
``delta`` shortens the physical distance by ``delta`` and the optical one by
``n * delta``, so the slope of optical distance against the ``d3`` encoder
reading is ``-n``: the calibration result is ``n = -slope``. The robot's
1 um resolution and the fact that its motion does not depend on the medium
are what make the method work.

:func:`fit_refractive_index` is an ordinary least-squares line fit with one
pass of outlier rejection (a tracker that jumped to another reflector would
otherwise bend the slope); its uncertainty is the slope's standard error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

STEP_M = 50e-6  # paper: d3 increments of 50 um
N_STEPS = 20  # paper: 20 data points
MIN_POINTS = 5
MAX_POINTS = 10_000
# Plausible group indices of ocular media and phantom materials; a slope
# outside this range means the tracker lost the target, not a new material.
INDEX_RANGE = (0.9, 2.0)
# Residuals larger than this many robust sigmas (1.4826 MAD) are rejected once.
OUTLIER_SIGMAS = 4.0
# The MAD of a good fit is dominated by ~5-10 um tracker noise; never reject
# points closer to the line than this, so quantised residuals keep their data.
MIN_REJECT_RESIDUAL_M = 10e-6


@dataclass(frozen=True)
class RefractiveIndexFit:
    """Result of :func:`fit_refractive_index`.

    Attributes
    ----------
    ok : bool
        False when the fit is not trustworthy (see ``reason``).
    refractive_index : float
        ``-slope`` of optical distance vs d3 (dimensionless).
    refractive_index_std : float
        Standard error of the slope.
    intercept_m : float
        Optical distance at ``d3 = 0`` of the fitted line (m).
    residual_rms_m : float
        RMS of the kept residuals (m, optical).
    n_points, n_rejected : int
        Points used and points rejected as outliers.
    reason : str
    """

    ok: bool
    refractive_index: float
    refractive_index_std: float
    intercept_m: float
    residual_rms_m: float
    n_points: int
    n_rejected: int
    reason: str = ""


def step_positions(d3_start_m: float, step_m: float = STEP_M, n_steps: int = N_STEPS
                   ) -> NDArray[np.float64]:
    """The commanded d3 positions: ``d3_start_m + k * step_m`` for ``k = 0..n_steps-1``."""
    if not np.isfinite(d3_start_m):
        raise ValueError(f"d3_start_m: expected finite, got {d3_start_m!r}")
    if not (np.isfinite(step_m) and 0 < abs(step_m) <= 1e-3):
        raise ValueError(f"step_m: expected 0 < |step| <= 1 mm, got {step_m!r}")
    if not MIN_POINTS <= n_steps <= MAX_POINTS:
        raise ValueError(f"n_steps: expected {MIN_POINTS}..{MAX_POINTS}, got {n_steps}")
    return d3_start_m + step_m * np.arange(n_steps, dtype=np.float64)


def _line(x: NDArray[np.float64], y: NDArray[np.float64]):
    return stats.linregress(x, y)


def fit_refractive_index(d3_m: ArrayLike, optical_distance_m: ArrayLike) -> RefractiveIndexFit:
    """Refractive index as minus the slope of optical distance vs d3 (paper Sec. IV-A).

    Parameters
    ----------
    d3_m : array_like, shape (k,)
        d3 encoder readings (m) at which the distances were recorded.
    optical_distance_m : array_like, shape (k,)
        Converged tracker distances in optical path length (m). NaN marks a
        position where the tracker found nothing; it is dropped.

    Returns
    -------
    RefractiveIndexFit
    """
    x = np.asarray(d3_m, dtype=np.float64)
    y = np.asarray(optical_distance_m, dtype=np.float64)
    if x.ndim != 1 or not MIN_POINTS <= x.size <= MAX_POINTS:
        raise ValueError(f"d3_m: expected 1-D with {MIN_POINTS}..{MAX_POINTS} values, got "
                         f"shape {x.shape}")
    if y.shape != x.shape:
        raise ValueError(f"optical_distance_m: expected shape {x.shape}, got {y.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("d3_m: contains non-finite values")
    keep = np.isfinite(y)
    nan = float("nan")
    if keep.sum() < MIN_POINTS:
        return RefractiveIndexFit(False, nan, nan, nan, nan, int(keep.sum()), 0,
                                  f"only {int(keep.sum())} finite distances")
    if np.ptp(x[keep]) <= 0:
        return RefractiveIndexFit(False, nan, nan, nan, nan, int(keep.sum()), 0,
                                  "d3 did not move")
    fit = _line(x[keep], y[keep])
    resid = y - (fit.intercept + fit.slope * x)
    mad = 1.4826 * float(np.median(np.abs(resid[keep] - np.median(resid[keep]))))
    limit = max(OUTLIER_SIGMAS * mad, MIN_REJECT_RESIDUAL_M)
    inlier = keep & (np.abs(resid) <= limit)
    n_rejected = int(keep.sum() - inlier.sum())
    if n_rejected and inlier.sum() >= MIN_POINTS and np.ptp(x[inlier]) > 0:
        fit = _line(x[inlier], y[inlier])
        resid = y - (fit.intercept + fit.slope * x)
    else:
        inlier = keep
        n_rejected = 0
    n = -float(fit.slope)
    rms = float(np.sqrt(np.mean(resid[inlier] ** 2)))
    ok, reason = True, ""
    if not INDEX_RANGE[0] <= n <= INDEX_RANGE[1]:
        ok, reason = False, f"index {n:.4f} outside plausible {INDEX_RANGE}"
    elif n_rejected > inlier.sum() // 2:
        ok, reason = False, f"{n_rejected} of {int(keep.sum())} points rejected"
    return RefractiveIndexFit(ok, n, float(fit.stderr), float(fit.intercept), rms,
                              int(inlier.sum()), n_rejected, reason)
