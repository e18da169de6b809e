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

:func:`fit_refractive_index_motion` takes every time-stamped tracker distance
instead of per-step medians and fits the tissue's motion beside the line (a
sinusoid of unknown frequency, an Ornstein-Uhlenbeck drift), each only where
the data support it: a moving eye (the pig) no longer scatters the slope by
its motion, a still one keeps the line's precision.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize, stats
from scipy.interpolate import BSpline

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


# ---------------------------------------------------------------- under tissue motion
#
# Model: optical = c - n * d3 + a sin(2 pi f t) + b cos(2 pi f t) + drift(t) + noise.
# Stage 1 finds the sinusoid (if any) and the outliers with the drift as a
# smooth B-spline (ordinary least squares). Stage 2 estimates n by
# generalised least squares with the drift as an Ornstein-Uhlenbeck process
# (exponential covariance) on top of white tracker noise: the drift is rough
# (its increments across a d3 move are confounded with the step and a spline
# cannot follow them), so stage 1's own slope is off and its standard error
# too small (Monte-Carlo, pig motion, 10 zig-zag steps, 24 seeds: std of
# error / stated std 1.7, 2.6, 4.8, 4.9 for knots 1, 2, 3, 4 s apart; mean
# |error| 1.0-2.6 %); stage 2's ratio is 0.76-1.22 over every protocol and
# motion studied (docs/calibration.md).

# Band searched for a periodic tissue motion (pulsation, ventilation, the
# pressure controller's cycle): 0.2-3 Hz (the pig scenario: 0.5 Hz).
MOTION_BAND_HZ = (0.2, 3.0)
# Frequency grid of the search, per 1 / (time span): the RSS dip of a sinusoid
# is ~1 / span wide, so 5 points across it cannot miss it; the best grid point
# is then refined by a bounded scalar minimisation.
FREQUENCY_OVERSAMPLING = 5
FREQUENCY_BLOCK = 256  # frequencies evaluated at once (memory: samples x 512 floats)
# Stage 1's drift spline: cubic, knots <= 4 s apart. Closer knots follow the
# d3 steps themselves (the pig's zig-zag steps take ~2.4 s); the spline only
# has to keep the drift out of the frequency search and the outlier test.
DRIFT_KNOT_SPACING_S = 4.0
# Bounds of one motion fit: the procedure sends at most 20 steps x 3 passes x
# 30 distances = 1800 samples over ~170 s; the frequency search costs
# samples x span, the OU likelihood grid samples x 168.
MAX_MOTION_POINTS = 3000
MAX_SPAN_S = 300.0
# Fewer samples than this: no nuisance terms (a sinusoid and a drift need a
# few cycles of 20 Hz data; the plain line is fitted).
MIN_MOTION_POINTS = 20
# Stage 2's OU hyper-parameters, by restricted maximum likelihood on a grid:
# drift variance / white variance 1e-2..1e4 (half decades), correlation time
# 0.3..100 s (a quarter decade); then a 5 x 5 grid a grid step around the best.
LOG10_VARIANCE_RATIO = np.linspace(-2.0, 4.0, 13)
LOG10_TIME_CONSTANT_S = np.linspace(np.log10(0.3), 2.0, 11)
REFINE_POINTS = 5
# A second reflecting surface in the tracker's window (a membrane, a bubble,
# a lens fragment) moves the distance by its offset from one A-scan to the
# next; the eye cannot (the pig's 30 um at 0.5 Hz moves <= 5 um in 50 ms).
# The motion model absorbs the plateau between two such jumps as drift: on
# the phantom a surface 0.1 mm in front for 5 s gave n = 1.0146 +- 0.92 %,
# under the 1 % gate, with two jumps of 96-98 um (16 sigma). Consecutive
# distances at most JUMP_MAX_GAP_S apart are compared, d3's own move taken
# out with the fitted index; JUMP_SIGMAS robust sigmas (1.4826 MAD of all
# such differences) make a jump. Clean runs: docs/calibration.md.
JUMP_MAX_GAP_S = 0.2
JUMP_SIGMAS = 8.0
MIN_JUMP_PAIRS = 20  # fewer pairs: no robust sigma, no test
# A surface that comes or goes during a d3 move is seen across it: the
# differences across moves (<= JUMP_MAX_MOVE_S; the zig-zag's longest, 0.45
# mm, takes ~1.1 s) carry the drift's increment too, so they get their own
# robust sigma over all moves of the sweep (>= MIN_MOVE_PAIRS of them) and a
# lower multiple (a Gaussian passes 6 sigma once in 5e8 pairs).
JUMP_MAX_MOVE_S = 3.0
MIN_MOVE_PAIRS = 9
MOVE_JUMP_SIGMAS = 6.0
assert MIN_POINTS <= MIN_MOTION_POINTS <= MAX_MOTION_POINTS
assert 0 < MOTION_BAND_HZ[0] < MOTION_BAND_HZ[1]
assert REFINE_POINTS % 2 == 1  # the refined grid is centred on the coarse best point


@dataclass(frozen=True)
class MotionRefractiveFit:
    """Result of :func:`fit_refractive_index_motion`.

    Attributes
    ----------
    ok : bool
        False when the fit is not trustworthy (see ``reason``).
    refractive_index, refractive_index_std : float
        ``n`` and its standard error (GLS covariance, scaled by the residuals).
    intercept_m : float
        Optical distance of the fitted line at ``d3 = 0`` (m).
    residual_rms_m : float
        RMS of the kept samples about stage 1's fit (line, sinusoid, smooth
        drift), m optical: the tracker's noise plus the drift the spline missed.
    n_points, n_rejected : int
        Samples used and samples rejected as outliers.
    motion_model : str
        Nuisance terms the information criterion kept: "none", "sinusoid",
        "drift" or "sinusoid+drift".
    motion_amplitude_m, motion_frequency_hz : float
        The fitted sinusoid (optical amplitude, m); 0 and NaN without one.
    drift_std_m, drift_time_constant_s : float
        The fitted OU drift (stationary std, m optical; correlation time, s);
        0 and NaN without one.
    reason : str
    """

    ok: bool
    refractive_index: float
    refractive_index_std: float
    intercept_m: float
    residual_rms_m: float
    n_points: int
    n_rejected: int
    motion_model: str
    motion_amplitude_m: float
    motion_frequency_hz: float
    drift_std_m: float
    drift_time_constant_s: float
    reason: str = ""
    n_jumps: int = 0
    largest_jump_m: float = 0.0


def surface_jumps(t_s: ArrayLike, d3_m: ArrayLike, optical_distance_m: ArrayLike,
                  refractive_index: float, kept: ArrayLike | None = None,
                  motion_m: ArrayLike | None = None) -> tuple[int, float, float]:
    """Jumps of the tracker distance that neither d3 nor tissue motion explain.

    d3's move is taken out with ``refractive_index``, the fitted periodic
    motion (``motion_m``, optical, per sample) if given; NaN distances are
    dropped. Consecutive samples <= JUMP_MAX_GAP_S apart are compared against
    the robust sigma of all such differences, those across a d3 move (up to
    JUMP_MAX_MOVE_S) against that of all differences across a move (the
    drift's increment included). A jump counts only when samples on both
    sides of it, up to the next jump, were ``kept`` by the fit (default: all):
    a surface whose samples the outlier test removed no longer bends the fit.

    Returns (jumps that count, the largest of them (m optical), robust sigma
    of consecutive differences (m)); (0, 0, NaN) with too few consecutive pairs.
    """
    y = np.asarray(optical_distance_m, dtype=np.float64)
    fin = np.isfinite(y)
    keep = (np.ones(y.shape, dtype=bool) if kept is None else np.asarray(kept, bool))[fin]
    t = np.asarray(t_s, dtype=np.float64)[fin]
    u = y[fin] + refractive_index * np.asarray(d3_m, dtype=np.float64)[fin]
    if motion_m is not None:
        u = u - np.asarray(motion_m, dtype=np.float64)[fin]
    dt = np.diff(t)
    near = dt <= JUMP_MAX_GAP_S
    if near.sum() < MIN_JUMP_PAIRS or u.size < 3:
        return 0, 0.0, float("nan")
    # Tested on the 3-sample running median: a one-sample glitch is the
    # outlier test's business; a second surface stays.
    med = np.concatenate([u[:1], np.median(np.stack([u[:-2], u[1:-1], u[2:]]), axis=0),
                          u[-1:]])
    step = np.abs(np.diff(med))
    sigma = _robust_sigma(np.diff(u)[near])
    jump = near & (step > JUMP_SIGMAS * max(sigma, 1e-9))
    moved = ~near & (dt <= JUMP_MAX_MOVE_S)
    if moved.sum() >= MIN_MOVE_PAIRS:
        across = _robust_sigma(np.diff(med)[moved])
        jump |= moved & (step > MOVE_JUMP_SIGMAS * max(across, sigma, 1e-9))
    seg = np.concatenate([[0], np.cumsum(jump)])  # segment of each sample
    kept_in = np.bincount(seg, weights=keep, minlength=int(seg[-1]) + 1) > 0
    at = np.flatnonzero(jump)
    counts = kept_in[seg[at]] & kept_in[seg[at] + 1]
    largest = float(step[at[counts]].max()) if counts.any() else 0.0
    return int(counts.sum()), largest, sigma


def _robust_sigma(v: NDArray[np.float64]) -> float:
    return 1.4826 * float(np.median(np.abs(v - np.median(v))))


def _validate_motion_inputs(t_s: ArrayLike, d3_m: ArrayLike, optical_distance_m: ArrayLike,
                            band_hz: tuple[float, float], knot_spacing_s: float
                            ) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                       NDArray[np.float64]]:
    t = np.asarray(t_s, dtype=np.float64)
    x = np.asarray(d3_m, dtype=np.float64)
    y = np.asarray(optical_distance_m, dtype=np.float64)
    if t.ndim != 1 or not MIN_POINTS <= t.size <= MAX_MOTION_POINTS:
        raise ValueError(f"t_s: expected 1-D with {MIN_POINTS}..{MAX_MOTION_POINTS} values, "
                         f"got shape {t.shape}")
    if x.shape != t.shape:
        raise ValueError(f"d3_m: expected shape {t.shape}, got {x.shape}")
    if y.shape != t.shape:
        raise ValueError(f"optical_distance_m: expected shape {t.shape}, got {y.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s: contains non-finite values")
    if not np.all(np.diff(t) > 0):
        raise ValueError("t_s: expected strictly increasing time stamps")
    if not t[-1] - t[0] <= MAX_SPAN_S:
        raise ValueError(f"t_s: spans {t[-1] - t[0]:.1f} s, expected <= {MAX_SPAN_S:g} s")
    if not np.all(np.isfinite(x)):
        raise ValueError("d3_m: contains non-finite values")
    lo, hi = (float(band_hz[0]), float(band_hz[1]))
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"band_hz: expected finite 0 < low < high, got {band_hz!r}")
    if not (np.isfinite(knot_spacing_s) and knot_spacing_s > 0):
        raise ValueError(f"knot_spacing_s: expected finite > 0, got {knot_spacing_s!r}")
    return t, x, y


def _drift_basis(t: NDArray[np.float64], knot_spacing_s: float) -> NDArray[np.float64]:
    """Cubic B-spline basis in ``t`` (uniform knots, spacing <= ``knot_spacing_s``);
    its columns sum to 1, so it replaces the line's constant."""
    span = float(t[-1] - t[0])
    intervals = max(1, int(np.ceil(span / knot_spacing_s)))
    inner = np.linspace(t[0], t[-1], intervals + 1)
    knots = np.concatenate([np.full(3, inner[0]), inner, np.full(3, inner[-1])])
    return BSpline.design_matrix(t, knots, 3).toarray()


def _sine_columns(t: NDArray[np.float64], f: NDArray[np.float64]) -> NDArray[np.float64]:
    ph = 2.0 * np.pi * t[:, None] * f[None, :]
    return np.concatenate([np.sin(ph), np.cos(ph)], axis=1)


def _explained(t: NDArray[np.float64], q: NDArray[np.float64], r0: NDArray[np.float64],
               fs: NDArray[np.float64]) -> NDArray[np.float64]:
    """RSS reduction of adding sin / cos at each of ``fs`` to the base with
    orthonormal columns ``q`` and residual ``r0``."""
    s = _sine_columns(t, fs)
    s = s - q @ (q.T @ s)
    m = fs.size
    a, b = s[:, :m], s[:, m:]
    saa, sbb, sab = (a * a).sum(0), (b * b).sum(0), (a * b).sum(0)
    ra, rb = r0 @ a, r0 @ b
    det = np.maximum(saa * sbb - sab**2, 1e-300)
    return (sbb * ra**2 - 2 * sab * ra * rb + saa * rb**2) / det


def _best_frequency(t: NDArray[np.float64], base: NDArray[np.float64], y: NDArray[np.float64],
                    band_hz: tuple[float, float]) -> float:
    """Variable projection: for each frequency the rest is linear least squares;
    the RSS over a grid, then its best point refined by a bounded minimisation."""
    q, _ = np.linalg.qr(base)
    r0 = y - q @ (q.T @ y)
    step = 1.0 / (FREQUENCY_OVERSAMPLING * float(t[-1] - t[0]))
    grid = np.arange(band_hz[0], band_hz[1] + 0.5 * step, step)
    gain = np.concatenate([_explained(t, q, r0, grid[i:i + FREQUENCY_BLOCK])
                           for i in range(0, grid.size, FREQUENCY_BLOCK)])
    i = int(np.argmax(gain))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    res = optimize.minimize_scalar(lambda f: -_explained(t, q, r0, np.array([f]))[0],
                                   bounds=(lo, hi), method="bounded",
                                   options={"xatol": step * 1e-3})
    return float(res.x) if -res.fun >= gain[i] else float(grid[i])


@dataclass(frozen=True)
class _Stage1:
    model: str
    residual: NDArray[np.float64]
    frequency_hz: float
    bic: float


def _stage1_model(model: str, t: NDArray[np.float64], x: NDArray[np.float64],
                  y: NDArray[np.float64], band_hz: tuple[float, float],
                  knot_spacing_s: float) -> _Stage1:
    """OLS of one candidate: line (+ smooth drift) (+ sinusoid of searched f)."""
    if "drift" in model:  # the B-spline's partition of unity is the line's constant
        base = np.concatenate([x[:, None], _drift_basis(t, knot_spacing_s)], axis=1)
    else:
        base = np.stack([x, np.ones_like(x)], axis=1)
    f, design = float("nan"), base
    if "sinusoid" in model:
        f = _best_frequency(t, base, y, band_hz)
        design = np.concatenate([base, _sine_columns(t, np.array([f]))], axis=1)
    coef = np.linalg.lstsq(design, y, rcond=None)[0]
    r = y - design @ coef
    k = design.shape[1] + (1 if "sinusoid" in model else 0)
    bic = y.size * np.log(max(float(r @ r), 1e-300) / y.size) + k * np.log(y.size)
    return _Stage1(model, r, f, float(bic))


def _stage1(t: NDArray[np.float64], x: NDArray[np.float64], y: NDArray[np.float64],
            band_hz: tuple[float, float], knot_spacing_s: float) -> _Stage1:
    """The candidate with the lowest BIC (ties: the simpler, listed first)."""
    models = ["none"]
    if t.size >= MIN_MOTION_POINTS:
        intervals = max(1, int(np.ceil((t[-1] - t[0]) / knot_spacing_s)))
        smooth_ok = t.size >= 2 * (intervals + 3 + 4)  # >= 2 samples per parameter
        models += ["sinusoid"] + (["drift", "sinusoid+drift"] if smooth_ok else [])
    fits = [_stage1_model(m, t, x, y, band_hz, knot_spacing_s) for m in models]
    return min(fits, key=lambda f: f.bic)


def _ou_whiten(t: NDArray[np.float64], v: NDArray[np.float64], ratio: NDArray[np.float64],
               tau_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Innovations of a scalar Kalman filter for OU(variance ``ratio``, time
    ``tau_s``) + unit white noise, applied to every column of ``v`` (N, c) for
    each of the G hyper-parameter pairs: whitened data (G, N, c) and the log
    determinant of the covariance (G,). O(N G c), exact (the OU is Markov)."""
    g, (n, c) = ratio.size, v.shape
    state = np.zeros((g, c))
    p = ratio.copy()  # stationary start
    out = np.empty((g, n, c))
    logdet = np.zeros(g)
    dt = np.diff(t, prepend=t[0])
    for k in range(n):
        a = np.exp(-dt[k] / tau_s)
        p_pred = a * a * p + ratio * (1.0 - a * a)
        innov = v[k][None, :] - a[:, None] * state
        var = p_pred + 1.0
        out[:, k, :] = innov / np.sqrt(var)[:, None]
        gain = p_pred / var
        state = a[:, None] * state + gain[:, None] * innov
        p = p_pred * (1.0 - gain)
        logdet += np.log(var)
    return out, logdet


@dataclass(frozen=True)
class _Gls:
    reml: NDArray[np.float64]  # -2 log restricted likelihood (+ const), (G,)
    beta: NDArray[np.float64]  # (G, p)
    slope_var: NDArray[np.float64]  # (G,)
    white_var: NDArray[np.float64]  # (G,)


def _gls(w: NDArray[np.float64], logdet: NDArray[np.float64]) -> _Gls:
    """Batched GLS on whitened [design | y] (G, N, p + 1)."""
    xw, yw = w[:, :, :-1], w[:, :, -1]
    n, p = xw.shape[1], xw.shape[2]
    xtx = np.einsum("gni,gnj->gij", xw, xw)
    xty = np.einsum("gni,gn->gi", xw, yw)
    beta = np.linalg.solve(xtx, xty[:, :, None])[:, :, 0]
    rss = np.maximum(np.einsum("gn,gn->g", yw, yw) - np.einsum("gi,gi->g", beta, xty), 1e-300)
    s2 = rss / (n - p)
    reml = (n - p) * np.log(s2) + logdet + np.linalg.slogdet(xtx)[1]
    return _Gls(reml, beta, s2 * np.linalg.inv(xtx)[:, 0, 0], s2)


def _stage2(t: NDArray[np.float64], design: NDArray[np.float64], y: NDArray[np.float64]
            ) -> tuple[_Gls, float, float]:
    """White noise vs white + OU drift by BIC (the OU's two hyper-parameters cost
    2 ln N); the OU's by REML on a grid, refined once. Returns the chosen fit and
    its (variance ratio, time constant), (0, NaN) for white."""
    v = np.column_stack([design, y])
    white = _gls(v[None], np.zeros(1))
    if t.size < MIN_MOTION_POINTS:
        return white, 0.0, float("nan")
    lr, lt = np.meshgrid(LOG10_VARIANCE_RATIO, LOG10_TIME_CONSTANT_S)
    best = None
    for _ in range(2):
        ratio, tau = 10.0 ** lr.ravel(), 10.0 ** lt.ravel()
        fit = _gls(*_ou_whiten(t, v, ratio, tau))
        i = int(np.argmin(fit.reml))
        best = (fit, i, ratio[i], tau[i])
        d_r = np.diff(LOG10_VARIANCE_RATIO[:2])[0]
        d_t = np.diff(LOG10_TIME_CONSTANT_S[:2])[0]
        lr, lt = np.meshgrid(np.log10(ratio[i]) + np.linspace(-d_r, d_r, REFINE_POINTS),
                             np.log10(tau[i]) + np.linspace(-d_t, d_t, REFINE_POINTS))
    assert best is not None
    fit, i, ratio_i, tau_i = best
    if float(white.reml[0]) <= float(fit.reml[i]) + 2.0 * np.log(t.size):
        return white, 0.0, float("nan")
    one = _Gls(fit.reml[i:i + 1], fit.beta[i:i + 1], fit.slope_var[i:i + 1],
               fit.white_var[i:i + 1])
    return one, float(ratio_i), float(tau_i)


def fit_refractive_index_motion(t_s: ArrayLike, d3_m: ArrayLike, optical_distance_m: ArrayLike,
                                *, band_hz: tuple[float, float] = MOTION_BAND_HZ,
                                knot_spacing_s: float = DRIFT_KNOT_SPACING_S
                                ) -> MotionRefractiveFit:
    """Refractive index from time-stamped distances of a moving target (Sec. IV-A).

    Fits ``optical = c - n * d3 + motion(t)`` to every tracker distance; the
    motion is nuisance terms, kept only where an information criterion (BIC)
    supports them, so a still target keeps the plain line's precision:

    1. a sinusoid of unknown frequency in ``band_hz`` (variable projection:
       for each frequency the rest is linear; grid, then
       :func:`scipy.optimize.minimize_scalar`), searched with a smooth drift
       (cubic B-spline in ``t``, knots ``knot_spacing_s`` apart) beside it;
       its residuals give one pass of outlier rejection as in
       :func:`fit_refractive_index`;
    2. ``n`` by generalised least squares of line + sinusoid with the drift
       as an Ornstein-Uhlenbeck process over white tracker noise
       (hyper-parameters by REML; the Kalman filter whitens in O(N)); its
       standard error is the GLS covariance scaled by the residuals.

    Monte-Carlo (``tests/_refractive_motion_sim.py``, the pig's motion, 5.6 um
    tracker noise): see docs/calibration.md, "Refractive calibration under
    tissue motion".

    Parameters
    ----------
    t_s : array_like, shape (k,)
        Acquisition times of the distances (s), strictly increasing, span <= 300 s.
    d3_m : array_like, shape (k,)
        d3 encoder readings (m) at those times.
    optical_distance_m : array_like, shape (k,)
        Tracker distances in optical path length (m); NaN samples are dropped.
    band_hz : (float, float)
        Frequency band searched for the sinusoid.
    knot_spacing_s : float
        Largest knot spacing of stage 1's drift spline (s).

    Returns
    -------
    MotionRefractiveFit
    """
    t, x, y = _validate_motion_inputs(t_s, d3_m, optical_distance_m, band_hz, knot_spacing_s)
    keep = np.isfinite(y)
    nan = float("nan")
    if keep.sum() < MIN_POINTS or np.ptp(x[keep]) <= 0:
        reason = "d3 did not move" if keep.sum() >= MIN_POINTS else \
            f"only {int(keep.sum())} finite distances"
        return MotionRefractiveFit(False, nan, nan, nan, nan, int(keep.sum()), 0, "none", 0.0,
                                   nan, 0.0, nan, reason)
    # Scaled problem: time from the first sample, d3 and distance in mm about their means.
    x0, y0 = float(np.mean(x[keep])), float(np.mean(y[keep]))
    ts, xs, ys = t - t[0], (x - x0) * 1e3, (y - y0) * 1e3
    band = (float(band_hz[0]), float(band_hz[1]))
    s1 = _stage1(ts[keep], xs[keep], ys[keep], band, knot_spacing_s)
    mad = 1.4826 * float(np.median(np.abs(s1.residual - np.median(s1.residual))))
    inlier = keep.copy()
    inlier[keep] = np.abs(s1.residual) <= max(OUTLIER_SIGMAS * mad, MIN_REJECT_RESIDUAL_M * 1e3)
    n_rejected = int(keep.sum() - inlier.sum())
    if n_rejected and inlier.sum() >= MIN_POINTS and np.ptp(x[inlier]) > 0:
        s1 = _stage1(ts[inlier], xs[inlier], ys[inlier], band, knot_spacing_s)
    else:
        inlier, n_rejected = keep, 0
    cols = [xs[inlier], np.ones(int(inlier.sum()))]
    if "sinusoid" in s1.model:
        cols += list(_sine_columns(ts[inlier], np.array([s1.frequency_hz])).T)
    fit, ratio, tau_s = _stage2(ts[inlier], np.column_stack(cols), ys[inlier])
    res = _motion_result(s1, fit, ratio, tau_s, n_rejected, x0, y0)
    motion = None
    if "sinusoid" in s1.model:
        motion = _sine_columns(ts, np.array([s1.frequency_hz])) @ fit.beta[0][2:4] * 1e-3
    jumps, largest_m, sigma_m = surface_jumps(t, x, y, res.refractive_index, inlier, motion)
    res = replace(res, n_jumps=jumps, largest_jump_m=largest_m)
    if jumps and res.ok:
        res = replace(res, ok=False, reason=(
            f"a second surface: {jumps} jump(s) of up to {largest_m * 1e6:.0f} um that "
            f"neither d3 nor the tissue's motion explain (A-scan to A-scan sigma "
            f"{sigma_m * 1e6:.1f} um)"))
    return res


def _motion_result(s1: _Stage1, fit: _Gls, ratio: float, tau_s: float, n_rejected: int,
                   x0_m: float, y0_m: float) -> MotionRefractiveFit:
    beta = fit.beta[0]
    n = -float(beta[0])
    std = float(np.sqrt(max(float(fit.slope_var[0]), 0.0)))
    n_points = int(s1.residual.size)
    sinusoid = "sinusoid" in s1.model
    amp = float(np.hypot(beta[2], beta[3])) * 1e-3 if sinusoid else 0.0
    drift_std = float(np.sqrt(ratio * fit.white_var[0])) * 1e-3
    model = "+".join([m for m, on in (("sinusoid", sinusoid), ("drift", ratio > 0)) if on]) \
        or "none"
    intercept = y0_m + n * x0_m + float(beta[1]) * 1e-3
    rms = float(np.sqrt(np.mean(s1.residual**2))) * 1e-3
    ok, reason = True, ""
    if not INDEX_RANGE[0] <= n <= INDEX_RANGE[1]:
        ok, reason = False, f"index {n:.4f} outside plausible {INDEX_RANGE}"
    elif n_rejected > n_points // 2:
        ok, reason = False, f"{n_rejected} of {n_points + n_rejected} points rejected"
    return MotionRefractiveFit(ok, n, std, intercept, rms, n_points, n_rejected, model, amp,
                               s1.frequency_hz if sinusoid else float("nan"), drift_std, tau_s,
                               reason)
