"""How an OCT volume is displayed, and the bias that puts on a located edge.

The transpupillary OCT shows intensity in dB: ``display_min_db ..
display_max_db`` of ``10 log10(I)`` mapped linearly to 0..255 (rounded,
clipped). Each voxel is fully developed speckle, exponential intensity about
its mean. Segmentation locates a scattering layer's rising edge as the
steepest rise of the depth-smoothed *display* (the paper's edge model): in
linear intensity that would be the half-height of the PSF-blurred step, but
the log compression moves the steepest rise towards the foot of the step,
ahead of the surface. Measured on the simulator: -3 to -7 um for the
phantom's capsule (32 dB above the noise), -14 um for the pig's thin capsule
over residual lens; the linear intensity itself is unbiased but its speckle
makes the edge twice as noisy (measured sd 10.6 vs 4.9 um).

:func:`edge_bias_voxels` is the model of that bias: for a step from a mean
level ``B`` to ``P`` (dB) blurred by the axial PSF, the *expected* display
(mean over the speckle of the rounded, clipped dB value) is smoothed like the
segmentation smooths it, and the position of its steepest rise is the bias.
Speckle noise on top of it moves the estimate by well under a micrometre on
average (Monte Carlo, 4000 A-scans per case: model -7.2 / -6.3 / -5.5 / -7.2
um vs measured -7.3 / -6.1 / -5.2 / -7.2 um for layers 0, -5, -10 dB below
35 dB and a 25 um layer). The levels are read off the data around each edge
(:func:`display_to_level_db`), so nothing is tuned to a scenario.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage
from scipy.special import ndtr

FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))
DISPLAY_LEVELS = 255
# Exp(1) speckle sampled at this many equiprobable quantiles: the expected
# display of a level is exact to ~0.01 counts.
_SPECKLE_QUANTILES = 2048
# Mean levels tabulated (dB of intensity), beyond any display range in use.
_LEVEL_STEP_DB = 0.125
# Step model: base levels and rises (dB), and the fine depth grid (voxels).
_BASE_STEP_DB = 2.0
_RISE_MIN_DB = 1.0
_RISE_MAX_DB = 70.0
_RISE_STEP_DB = 2.0
_FINE_PER_VOXEL = 32
_FINE_HALF_VOXELS = 10.0
assert _FINE_HALF_VOXELS > 6.0  # holds the PSF and smoothing tails (a few sigma)


@dataclass(frozen=True)
class DisplayScale:
    """The display mapping of a V-scan and its axial PSF (FWHM ``axial_resolution_m``)."""

    display_min_db: float
    display_max_db: float
    axial_resolution_m: float

    def __post_init__(self) -> None:
        lo, hi = float(self.display_min_db), float(self.display_max_db)
        if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
            raise ValueError(f"display_max_db: expected finite and > display_min_db, got "
                             f"{self.display_min_db!r}..{self.display_max_db!r}")
        r = float(self.axial_resolution_m)
        if not (np.isfinite(r) and 0 < r < 1e-3):
            raise ValueError(f"axial_resolution_m: expected in (0, 1 mm), got "
                             f"{self.axial_resolution_m!r}")

    @property
    def counts_per_db(self) -> float:
        return DISPLAY_LEVELS / (self.display_max_db - self.display_min_db)


@lru_cache(maxsize=8)
def _level_table(lo_db: float, hi_db: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(mean levels in dB, expected display of a voxel at each level)."""
    u = (np.arange(_SPECKLE_QUANTILES) + 0.5) / _SPECKLE_QUANTILES
    speckle_db = 10.0 * np.log10(-np.log1p(-u))
    levels = np.arange(lo_db - 30.0, hi_db + 30.0, _LEVEL_STEP_DB)
    c = DISPLAY_LEVELS / (hi_db - lo_db)
    disp = np.clip(np.rint((levels[:, None] + speckle_db[None, :] - lo_db) * c), 0,
                   DISPLAY_LEVELS).mean(axis=1)
    # Strictly increasing where it is not saturated, so the inverse is a function.
    disp = np.maximum.accumulate(disp + 1e-9 * np.arange(levels.size))
    return levels, disp


def expected_display(level_db: ArrayLike, scale: DisplayScale) -> NDArray[np.float64]:
    """Expected display value of a speckle voxel whose mean intensity is ``level_db``."""
    levels, disp = _level_table(float(scale.display_min_db), float(scale.display_max_db))
    return np.interp(np.asarray(level_db, dtype=np.float64), levels, disp)


def display_to_level_db(display: ArrayLike, scale: DisplayScale) -> NDArray[np.float64]:
    """Mean intensity level (dB) whose expected display is ``display`` (inverse of
    :func:`expected_display`; clipped to the table at saturation)."""
    levels, disp = _level_table(float(scale.display_min_db), float(scale.display_max_db))
    return np.interp(np.asarray(display, dtype=np.float64), disp, levels)


@lru_cache(maxsize=8)
def _bias_table(lo_db: float, hi_db: float, psf_sigma_vox: float, smoothing_vox: float
                ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(base grid dB, rise grid dB, steepest-rise offset in voxels (n_base, n_rise))."""
    scale = DisplayScale(lo_db, hi_db, 1e-6)
    bases = np.arange(lo_db - 10.0, hi_db + _BASE_STEP_DB, _BASE_STEP_DB)
    rises = np.arange(_RISE_MIN_DB, _RISE_MAX_DB + _RISE_STEP_DB, _RISE_STEP_DB)
    u = np.arange(-_FINE_HALF_VOXELS, _FINE_HALF_VOXELS, 1.0 / _FINE_PER_VOXEL)
    b = 10.0 ** (bases[:, None, None] / 10.0)
    p = 10.0 ** ((bases[:, None, None] + rises[None, :, None]) / 10.0)
    mean = b + (p - b) * ndtr(u[None, None, :] / psf_sigma_vox)
    disp = expected_display(10.0 * np.log10(mean), scale)
    smooth = ndimage.gaussian_filter1d(disp, smoothing_vox * _FINE_PER_VOXEL, axis=2,
                                       mode="nearest")
    grad = np.gradient(smooth, axis=2)
    k = np.clip(np.argmax(grad, axis=2), 1, u.size - 2)
    g0 = np.take_along_axis(grad, k[..., None], axis=2)[..., 0]
    gm = np.take_along_axis(grad, (k - 1)[..., None], axis=2)[..., 0]
    gp = np.take_along_axis(grad, (k + 1)[..., None], axis=2)[..., 0]
    den = gm - 2.0 * g0 + gp
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(den < 0, 0.5 * (gm - gp) / den, 0.0)
    offset = u[k] + np.clip(delta, -0.5, 0.5) / _FINE_PER_VOXEL
    return bases, rises, offset


def edge_bias_voxels(base_db: ArrayLike, top_db: ArrayLike, scale: DisplayScale,
                     voxel_z_m: float, smoothing_voxels: float) -> NDArray[np.float64]:
    """Where the steepest rise of the smoothed display lies relative to the true
    edge (voxels, negative = ahead of it), for steps from mean level
    ``base_db`` to ``top_db`` (dB of intensity, broadcast). A falling edge from
    ``top_db`` to ``base_db`` is the mirror image: its bias is the negative.

    Bilinear in the tabulated (base, rise); rises below 1 dB count as 1 dB and
    levels outside the table are clamped to it.
    """
    if not (np.isfinite(voxel_z_m) and voxel_z_m > 0):
        raise ValueError(f"voxel_z_m: expected > 0, got {voxel_z_m!r}")
    if not (np.isfinite(smoothing_voxels) and smoothing_voxels > 0):
        raise ValueError(f"smoothing_voxels: expected > 0, got {smoothing_voxels!r}")
    psf = float(scale.axial_resolution_m) / FWHM_PER_SIGMA / float(voxel_z_m)
    bases, rises, off = _bias_table(float(scale.display_min_db), float(scale.display_max_db),
                                    round(psf, 4), round(float(smoothing_voxels), 4))
    b = np.asarray(base_db, dtype=np.float64)
    r = np.asarray(top_db, dtype=np.float64) - b
    fb = np.clip((b - bases[0]) / _BASE_STEP_DB, 0.0, bases.size - 1.0)
    fr = np.clip((r - rises[0]) / _RISE_STEP_DB, 0.0, rises.size - 1.0)
    ib = np.minimum(np.floor(fb).astype(np.int64), bases.size - 2)
    ir = np.minimum(np.floor(fr).astype(np.int64), rises.size - 2)
    tb, tr = fb - ib, fr - ir
    return ((1 - tb) * (1 - tr) * off[ib, ir] + tb * (1 - tr) * off[ib + 1, ir]
            + (1 - tb) * tr * off[ib, ir + 1] + tb * tr * off[ib + 1, ir + 1])


def display_scale_of(volume: object) -> DisplayScale | None:
    """The :class:`DisplayScale` a volume message carries
    (:class:`capsule_actors.messages.Volume` ``display_min_db``,
    ``display_max_db``, ``axial_resolution_m``), or None where any is missing."""
    vals = [getattr(volume, name, None) for name in ("display_min_db", "display_max_db",
                                                     "axial_resolution_m")]
    if any(v is None for v in vals):
        return None
    return DisplayScale(float(vals[0]), float(vals[1]), float(vals[2]))
