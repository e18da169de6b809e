"""The paper's window-search distance tracker (Sec. III-C), as a pure step function.

One call of :func:`track` consumes one averaged A-scan and the previous
:class:`TrackerState` and returns the next state with a :class:`TrackResult`;
nothing is mutated, so an actor can hold the state in its own state and
replay reproduces every output exactly.

Per A-scan (paper Sec. III-C, Fig. 8):

1. low-pass the signal with a zero-phase Butterworth filter and
   differentiate it (:mod:`capsule_actors.sensing.ascan`);
2. threshold = mean of the last 20 % of the raw signal (noise beyond the
   working distance) x ``gain``;
3. search window: centred on the previous distance, half-width
   ``window_half_width_m``; the first upward crossing of the threshold by the
   raw averaged signal in it is the coarse estimate;
4. a narrow edge window around the coarse estimate is searched for the
   maximum slope; if an edge is found it becomes the distance, otherwise the
   coarse (threshold) estimate is kept;
5. if nothing crosses the threshold the previous distance is kept and the
   window grows by ``window_growth`` (up to ``max_window_half_width_m``) for
   the next A-scan; every find resets it to ``initial_window_half_width_m``.

The tracker works in optical path length (the A-scan's native axis) and
reports the physical distance ``optical / refractive_index``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from capsule_actors.sensing import ascan

Method = Literal["edge", "threshold", "none"]
# Where a plan puts the tissue (1 mm stand-off) the model is good to a few
# hundred um: search +-0.5 mm around it, clear of the fibre face (a window
# reaching 0.2 mm locked onto the near-field signal: a false 200 um retract).
PLANNED_WINDOW_M = 0.5e-3


@dataclass(frozen=True)
class TrackerConfig:
    """Tuning of the window-search tracker. Lengths are optical (m) except where named.

    Attributes
    ----------
    refractive_index : float
        Group index of the medium in front of the fibre; physical distance =
        optical / index (calibrate it with :mod:`capsule_actors.calibration.refractive_index`).
    gain : float
        Threshold = noise floor x gain (paper: "empirically determined gain").
    tail_fraction : float
        Fraction of the A-scan at its far end taken as noise (paper: 20 %).
    initial_window_half_width_m : float
        Half-width of the search window after a find.
    window_growth : float
        Factor applied to the half-width after each miss (> 1).
    max_window_half_width_m : float
        Cap of the growing window.
    edge_half_width_m : float
        Half-width of the edge window around the threshold estimate.
    cutoff_length_m, filter_order
        Zero-phase low-pass (see :func:`capsule_actors.sensing.ascan.low_pass`).
    """

    refractive_index: float = 1.0
    gain: float = 4.0
    tail_fraction: float = ascan.NOISE_TAIL_FRACTION
    initial_window_half_width_m: float = 150e-6
    window_growth: float = 2.0
    max_window_half_width_m: float = 5e-3
    edge_half_width_m: float = 40e-6
    cutoff_length_m: float = ascan.DEFAULT_CUTOFF_LENGTH_M
    filter_order: int = ascan.DEFAULT_FILTER_ORDER

    def __post_init__(self) -> None:
        _positive_finite("refractive_index", self.refractive_index)
        if not 1.0 <= self.refractive_index <= 3.0:
            raise ValueError(f"refractive_index: expected 1..3, got {self.refractive_index}")
        _positive_finite("gain", self.gain)
        if not 0.0 < self.tail_fraction < 0.5:
            raise ValueError(f"tail_fraction: expected in (0, 0.5), got {self.tail_fraction}")
        _positive_finite("initial_window_half_width_m", self.initial_window_half_width_m)
        _positive_finite("max_window_half_width_m", self.max_window_half_width_m)
        _positive_finite("edge_half_width_m", self.edge_half_width_m)
        if not 1.0 < self.window_growth <= 10.0:
            raise ValueError(f"window_growth: expected in (1, 10], got {self.window_growth}")
        if self.max_window_half_width_m < self.initial_window_half_width_m:
            raise ValueError("max_window_half_width_m: must be >= initial_window_half_width_m")

    def with_refractive_index(self, refractive_index: float) -> TrackerConfig:
        return replace(self, refractive_index=float(refractive_index))


@dataclass(frozen=True)
class TrackerState:
    """What the tracker carries from one A-scan to the next.

    ``optical_distance_m`` is the current distance estimate (centre of the
    next search window), ``window_half_width_m`` the next window's
    half-width and ``misses`` the number of consecutive A-scans without a
    threshold crossing.
    """

    optical_distance_m: float
    window_half_width_m: float
    misses: int = 0

    def __post_init__(self) -> None:
        if not math.isfinite(self.optical_distance_m) or self.optical_distance_m < 0:
            raise ValueError(
                f"optical_distance_m: expected finite >= 0, got {self.optical_distance_m}"
            )
        _positive_finite("window_half_width_m", self.window_half_width_m)
        if self.misses < 0:
            raise ValueError(f"misses: expected >= 0, got {self.misses}")

    @classmethod
    def start(cls, initial_distance_m: float, config: TrackerConfig) -> TrackerState:
        """Initial state from a *physical* initial distance (m) (paper: "initial distance")."""
        d = float(initial_distance_m)
        if not math.isfinite(d) or d < 0:
            raise ValueError(f"initial_distance_m: expected finite >= 0, got {initial_distance_m}")
        return cls(d * config.refractive_index, config.initial_window_half_width_m)


@dataclass(frozen=True)
class TrackResult:
    """Outcome of one tracker step.

    ``found`` is True when something crossed the threshold in the window;
    ``method`` says which estimate became the distance (``"edge"``,
    ``"threshold"`` or ``"none"`` when the previous distance was kept).
    ``distance_m`` is physical (optical / refractive index).
    """

    found: bool
    method: Method
    optical_distance_m: float
    distance_m: float
    threshold: float
    window_lo_m: float
    window_hi_m: float


def _positive_finite(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name}: expected finite > 0, got {value!r}")


def _index_range(lo_m: float, hi_m: float, spacing_m: float, n_max: int) -> tuple[int, int]:
    lo = max(0, math.floor(lo_m / spacing_m))
    hi = min(n_max, math.ceil(hi_m / spacing_m) + 1)
    return lo, hi


def track(
    state: TrackerState, samples: ArrayLike, sample_spacing_m: float, config: TrackerConfig,
    low_passed: NDArray[np.float64] | None = None,
) -> tuple[TrackerState, TrackResult]:
    """Advance the tracker by one A-scan (paper Sec. III-C).

    Parameters
    ----------
    state : TrackerState
        State after the previous A-scan (or :meth:`TrackerState.start`).
    samples : array_like, shape (n,)
        Averaged A-scan intensities; sample ``i`` at optical depth
        ``i * sample_spacing_m``.
    sample_spacing_m : float
        Optical depth per sample (m).
    config : TrackerConfig
    low_passed : ndarray, shape (n,), optional
        :func:`filtered` of these samples when the caller has it already
        (the tracker actor shares it with :func:`~capsule_actors.lab.mapping.layer_edges`).

    Returns
    -------
    (TrackerState, TrackResult)
        The next state and what this A-scan produced.
    """
    raw = ascan.as_ascan(samples)
    lp = filtered(raw, sample_spacing_m, config) if low_passed is None else low_passed
    if lp.shape != raw.shape:
        raise ValueError(f"low_passed: expected shape {raw.shape}, got {lp.shape}")
    slope = ascan.slope(lp, sample_spacing_m)
    threshold = ascan.noise_floor(raw, config.tail_fraction) * config.gain
    # Search only the working range: the tail is noise by definition.
    n_work = raw.size - max(1, round(raw.size * config.tail_fraction))
    centre = state.optical_distance_m
    half = state.window_half_width_m
    lo, hi = _index_range(centre - half, centre + half, sample_spacing_m, n_work)
    # Threshold the raw averaged signal: the low-pass rings slightly ahead of a
    # near-step edge, which a threshold a few noise floors high would catch.
    coarse = (
        ascan.detect_threshold(raw, sample_spacing_m, threshold, lo, hi)
        if lo < hi and threshold > 0
        else ascan.Detection.missed("empty window or non-positive noise floor")
    )
    if not coarse.ok:
        grown = min(half * config.window_growth, config.max_window_half_width_m)
        nxt = TrackerState(centre, grown, state.misses + 1)
        res = TrackResult(False, "none", centre, centre / config.refractive_index, threshold,
                          lo * sample_spacing_m, hi * sample_spacing_m)
        return nxt, res
    e = config.edge_half_width_m
    elo, ehi = _index_range(coarse.optical_distance_m - e, coarse.optical_distance_m + e,
                            sample_spacing_m, raw.size)
    edge = ascan.detect_max_slope(slope, sample_spacing_m, elo, ehi) if elo < ehi else coarse
    chosen, method = (edge, "edge") if edge.ok and edge is not coarse else (coarse, "threshold")
    d_opt = float(chosen.optical_distance_m)
    nxt = TrackerState(max(d_opt, 0.0), config.initial_window_half_width_m, 0)
    res = TrackResult(True, method, d_opt, d_opt / config.refractive_index, threshold,
                      lo * sample_spacing_m, hi * sample_spacing_m)
    return nxt, res


def filtered(samples: ArrayLike, sample_spacing_m: float,
             config: TrackerConfig) -> NDArray[np.float64]:
    """The tracker's zero-phase low-pass of an A-scan (its edge search runs on it)."""
    return ascan.low_pass(samples, sample_spacing_m, config.cutoff_length_m,
                          config.filter_order)


def track_many(
    state: TrackerState,
    scans: ArrayLike,
    sample_spacing_m: float,
    config: TrackerConfig,
) -> tuple[TrackerState, list[TrackResult]]:
    """Run :func:`track` over A-scans ``scans`` (shape (k, n)) in order."""
    block = np.asarray(scans)
    if block.ndim != 2 or block.shape[0] < 1:
        raise ValueError(f"scans: expected shape (k >= 1, n), got {block.shape}")
    results = []
    for row in block:
        state, res = track(state, row, sample_spacing_m, config)
        results.append(res)
    return state, results
