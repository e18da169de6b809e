"""A-scan distance models: thresholding, peak detection and edge detection.

The intraocular OCT fibre returns an A-scan: intensity against *optical*
depth from the fibre tip, sample ``i`` at ``i * sample_spacing_m`` (optical
path length, i.e. refractive index x geometric length). Paper Sec. III-B
compares three ways of turning one A-scan into the distance to the target
surface:

* **thresholding** -- the first depth at which the signal rises above a
  threshold (the threshold derives from the noise floor, see
  :func:`noise_floor`);
* **peak detection** -- the depth of the highest sample (biased into the
  tissue: the brightest return is below the surface);
* **edge detection** -- the depth of the largest slope of the signal after a
  zero-phase low-pass filter (``scipy.signal.butter`` + ``filtfilt``), the
  model the paper selects (Table I: 7 um RMS).

All detectors search a half-open index window ``[start, stop)`` so the
window-search tracker (:mod:`capsule_actors.sensing.tracker`) can reuse them, locate
the feature to a fraction of a sample (linear interpolation for a crossing,
a parabola through the three samples around a maximum) and return a
:class:`Detection` that says whether they found anything. Distances returned
here are optical; dividing by the medium's refractive index gives the
physical distance (:mod:`capsule_actors.sensing.tracker` does that).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

# The paper treats the last 20 % of an A-scan as noise: it lies beyond the
# probe's working distance (Sec. III-C).
NOISE_TAIL_FRACTION = 0.2
# Zero-phase Butterworth low-pass used before differentiating. The cutoff is
# given as a length: structures shorter than ``cutoff_length_m`` (optical) are
# attenuated. 40 um is about 4x the probe's 9.2 um axial resolution: speckle
# grains (one resolution cell) are smoothed, and the edge, widened to a few
# cells, is located by a smooth derivative peak that a parabola fits well.
# Order 2 because a sharper filter rings on the near-step surface edge
# (order 4 at a 25 um cutoff rang at 5 % of the edge height ahead of it).
# Checked on the optics model at 4.7 and 9.4 um sample spacing and 0 / 25 deg
# incidence: max-slope error std 2-3.5 um, bias <= 1 um (tests/test_calib_ascan*.py).
DEFAULT_CUTOFF_LENGTH_M = 40e-6
DEFAULT_FILTER_ORDER = 2
MAX_FILTER_ORDER = 10
MIN_SAMPLES = 16
MAX_SAMPLES = 1 << 20


@dataclass(frozen=True)
class Detection:
    """Outcome of one distance model on one A-scan window.

    Attributes
    ----------
    ok : bool
        True when the model found its feature inside the window.
    optical_distance_m : float
        Optical path length from the fibre tip to the feature (m); NaN when
        ``ok`` is False.
    index : float
        Fractional sample index of the feature; NaN when ``ok`` is False.
    strength : float
        The value that decided the detection (signal at the crossing, peak
        height or maximum slope per metre); NaN when ``ok`` is False.
    reason : str
        Why nothing was found (empty when ``ok``).
    """

    ok: bool
    optical_distance_m: float
    index: float
    strength: float
    reason: str = ""

    @classmethod
    def missed(cls, reason: str) -> Detection:
        return cls(False, float("nan"), float("nan"), float("nan"), reason)


def as_ascan(samples: ArrayLike, name: str = "samples") -> NDArray[np.float64]:
    """Validate an A-scan: 1-D, real, finite, ``MIN_SAMPLES..MAX_SAMPLES`` long."""
    a = np.asarray(samples)
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {a.shape}")
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{name}: expected a real numeric dtype, got {a.dtype}")
    if not MIN_SAMPLES <= a.size <= MAX_SAMPLES:
        raise ValueError(f"{name}: expected {MIN_SAMPLES}..{MAX_SAMPLES} samples, got {a.size}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    return a


def _check_spacing(sample_spacing_m: float) -> float:
    s = float(sample_spacing_m)
    if not np.isfinite(s) or not 1e-9 <= s <= 1e-3:
        raise ValueError(f"sample_spacing_m: expected 1 nm..1 mm, got {sample_spacing_m!r}")
    return s


def _window(size: int, start: int, stop: int | None) -> tuple[int, int]:
    lo = int(start)
    hi = size if stop is None else int(stop)
    if not 0 <= lo < size:
        raise ValueError(f"start: expected 0..{size - 1}, got {start}")
    if not lo < hi <= size:
        raise ValueError(f"stop: expected {lo + 1}..{size}, got {stop}")
    return lo, hi


def noise_floor(samples: ArrayLike, tail_fraction: float = NOISE_TAIL_FRACTION) -> float:
    """Mean of the last ``tail_fraction`` of the A-scan (paper Sec. III-C).

    The tail lies beyond the probe's working distance and is taken as noise;
    the tracker multiplies this by a gain to get its threshold.
    """
    a = as_ascan(samples)
    if not 0.0 < tail_fraction < 1.0:
        raise ValueError(f"tail_fraction: expected in (0, 1), got {tail_fraction}")
    n_tail = max(1, round(a.size * tail_fraction))
    return float(np.mean(a[-n_tail:]))


def low_pass(
    samples: ArrayLike,
    sample_spacing_m: float,
    cutoff_length_m: float = DEFAULT_CUTOFF_LENGTH_M,
    order: int = DEFAULT_FILTER_ORDER,
) -> NDArray[np.float64]:
    """Zero-phase Butterworth low-pass of an A-scan (forward-backward ``filtfilt``).

    Zero phase matters: a causal filter would delay the edge and bias every
    distance by its group delay (paper Sec. III-C, "zero-phase low-pass").

    Parameters
    ----------
    samples : array_like, shape (n,)
        The A-scan.
    sample_spacing_m : float
        Optical depth per sample (m).
    cutoff_length_m : float
        Shortest preserved length (m, optical): the cutoff spatial frequency
        is ``1 / cutoff_length_m``. Must be longer than two samples.
    order : int
        Butterworth order (the forward-backward pass doubles it).

    Returns
    -------
    ndarray, shape (n,), float64
    """
    a = as_ascan(samples)
    spacing = _check_spacing(sample_spacing_m)
    if not 1 <= int(order) <= MAX_FILTER_ORDER:
        raise ValueError(f"order: expected 1..{MAX_FILTER_ORDER}, got {order}")
    wn = 2.0 * spacing / float(cutoff_length_m)  # cutoff / Nyquist
    if not 0.0 < wn < 1.0:
        raise ValueError(
            f"cutoff_length_m: expected > 2 samples ({2 * spacing:g} m), got {cutoff_length_m!r}"
        )
    b, a_coef = _butter(int(order), wn)
    return signal.filtfilt(b, a_coef, a, method="gust")


@lru_cache(maxsize=64)  # (order, cutoff) pairs: a handful per run
def _butter(order: int, wn: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``signal.butter(order, wn)``, designed once: half the cost of a filtfilt
    of 1024 samples; read-only, so a caller cannot change the cached design."""
    b, a = signal.butter(order, wn)
    b.flags.writeable = False
    a.flags.writeable = False
    return b, a


def slope(filtered: ArrayLike, sample_spacing_m: float) -> NDArray[np.float64]:
    """First derivative per metre of optical depth (central differences)."""
    a = as_ascan(filtered, "filtered")
    return np.gradient(a, _check_spacing(sample_spacing_m))


def _parabolic_offset(y_minus: float, y0: float, y_plus: float) -> float:
    """Vertex of the parabola through three equally spaced samples, in samples."""
    den = y_minus - 2.0 * y0 + y_plus
    if den >= 0.0:  # not a strict maximum: keep the sample itself
        return 0.0
    return float(np.clip(0.5 * (y_minus - y_plus) / den, -0.5, 0.5))


def _at(index: float, spacing: float, strength: float) -> Detection:
    return Detection(True, index * spacing, index, strength)


def detect_threshold(
    samples: ArrayLike,
    sample_spacing_m: float,
    threshold: float,
    start: int = 0,
    stop: int | None = None,
) -> Detection:
    """Thresholding model: first upward crossing of ``threshold`` in ``[start, stop)``.

    The crossing is interpolated linearly between the last sample below and
    the first sample at or above the threshold. If the window already starts
    above the threshold the crossing is reported at ``start``.
    """
    a = as_ascan(samples)
    spacing = _check_spacing(sample_spacing_m)
    if not np.isfinite(threshold):
        raise ValueError(f"threshold: expected a finite value, got {threshold!r}")
    lo, hi = _window(a.size, start, stop)
    above = np.flatnonzero(a[lo:hi] >= threshold)
    if above.size == 0:
        return Detection.missed(f"no sample >= threshold {threshold:.4g} in [{lo}, {hi})")
    i = lo + int(above[0])
    if i == lo:
        return _at(float(i), spacing, float(a[i]))
    rise = a[i] - a[i - 1]
    frac = (threshold - a[i - 1]) / rise if rise > 0 else 1.0
    return _at(i - 1 + float(frac), spacing, float(a[i]))


def _refined(a: NDArray[np.float64], i: int) -> float:
    """Sample index ``i`` of a local maximum, refined by a parabola through its neighbours."""
    return i + (_parabolic_offset(a[i - 1], a[i], a[i + 1]) if 0 < i < a.size - 1 else 0.0)


def detect_peak(
    samples: ArrayLike, sample_spacing_m: float, start: int = 0, stop: int | None = None
) -> Detection:
    """Peak-detection model: the highest sample in ``[start, stop)``, parabola-refined."""
    a = as_ascan(samples)
    spacing = _check_spacing(sample_spacing_m)
    lo, hi = _window(a.size, start, stop)
    i = lo + int(np.argmax(a[lo:hi]))
    return _at(_refined(a, i), spacing, float(a[i]))


def detect_max_slope(
    slope_per_m: ArrayLike,
    sample_spacing_m: float,
    start: int = 0,
    stop: int | None = None,
    min_slope_per_m: float = 0.0,
) -> Detection:
    """Largest positive slope in ``[start, stop)`` of an already differentiated A-scan.

    The maximum must be strictly inside the window (a maximum on the window's
    border means the edge lies outside it) and exceed ``min_slope_per_m``.
    """
    g = as_ascan(slope_per_m, "slope_per_m")
    spacing = _check_spacing(sample_spacing_m)
    lo, hi = _window(g.size, start, stop)
    i = lo + int(np.argmax(g[lo:hi]))
    if g[i] <= min_slope_per_m:
        return Detection.missed(f"max slope {g[i]:.4g}/m <= {min_slope_per_m:.4g}/m")
    if hi - lo >= 3 and (i == lo or i == hi - 1) and not (i == 0 or i == g.size - 1):
        return Detection.missed("max slope on the window border")
    return _at(_refined(g, i), spacing, float(g[i]))


def detect_edge(
    samples: ArrayLike,
    sample_spacing_m: float,
    start: int = 0,
    stop: int | None = None,
    cutoff_length_m: float = DEFAULT_CUTOFF_LENGTH_M,
    order: int = DEFAULT_FILTER_ORDER,
    min_slope_per_m: float = 0.0,
) -> Detection:
    """Edge-detection model: maximum slope after a zero-phase low-pass (paper Sec. III-B/C).

    The whole A-scan is filtered (so the window border sees no filter
    transient), differentiated, and the largest slope inside ``[start,
    stop)`` is located to a fraction of a sample.
    """
    spacing = _check_spacing(sample_spacing_m)
    g = slope(low_pass(samples, spacing, cutoff_length_m, order), spacing)
    return detect_max_slope(g, spacing, start, stop, min_slope_per_m)
