"""Layer segmentation of a transpupillary V-scan (paper, Sec. IV Step 2).

"Through segmentation of each B-scan image, it is possible to detect the
outer and inner boundaries of the cornea, as well as the posterior capsule."
Each A-scan (column ``(i, j)`` of the volume) is smoothed along depth and cut
into *structures*: runs of samples above a noise threshold (short dips, such
as speckle nulls inside a scattering layer, are bridged). Along the beam the
first structure is the cornea's outer boundary, the second its inner
boundary, the third whatever the beam meets next in the chamber: the
posterior capsule through the pupil, the iris (opaque: shadow below) behind
it, or the anterior capsule outside the capsulorhexis.

Sub-voxel positions: the cornea boundaries are thin specular interfaces,
drawn by the OCT as a symmetric point-spread peak, so their position is the
peak (parabolic interpolation); the capsule and the iris are scattering
layers whose signal starts at the surface and decays with depth, so their
position is the rising edge, the maximum of the depth gradient after
smoothing (the paper's edge model, Sec. III-B), also interpolated.

Lateral consistency rejects what the per-A-scan rule gets wrong: a layer's
columns are split into pieces wherever neighbouring depths jump by more than
a smooth surface could (``jump_tolerance_m``). The cornea layers keep their
largest piece; for the third structure the deepest large piece is the
posterior capsule (the iris and the anterior capsule lie in front of it) and
the largest other piece is returned as the iris, for the pupil estimate.

All positions are *apparent* (depth = optical path length): correct them with
:mod:`capsule_actors.imaging.refraction`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from capsule_actors.imaging.oct_display import DisplayScale, display_to_level_db, edge_bias_voxels

_NOISE_SIGMAS = 5.0
# Structures kept per A-scan: cornea (2), a few speckle blips, the chamber layer.
MAX_RUNS_PER_ASCAN = 12
# A scattering layer in the chamber (capsule, iris) stays above the noise for
# many samples (its backscatter decays over 40-150 um); speckle blips and thin
# specular peaks (cornea: a 9 um PSF, ~4 samples wide even at 45 dB) do not.
MIN_LAYER_VOXELS = 6
# Columns processed at once (bounds the float32 working copy of the volume).
_CHUNK_COLUMNS = 4096
# Search windows (voxels) around a structure's first sample.
_PEAK_WINDOW_VOXELS = 8
_EDGE_WINDOW_VOXELS = 4
# Steepest apparent slope a segmented surface may have between neighbouring
# A-scans without being cut (cornea periphery ~40 deg, capsule ~30-50 deg).
_MAX_SLOPE_RAD = np.deg2rad(60.0)
MIN_COMPONENT_FRACTION = 0.02


@dataclass(frozen=True)
class LayerPoints:
    """Apparent points of one layer: ``points_m`` (N, 3) and their A-scan
    ``columns`` (N, 2) integer indices ``(i, j)`` into the volume."""

    points_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    columns: NDArray[np.int64] = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    # (N,) apparent z (m) where lens material in front of the point begins on
    # the same A-scan (residual lens over a posterior capsule); NaN where the
    # point is itself the front of what the beam meets; None: not looked for.
    lead_z_m: NDArray[np.float64] | None = None
    # (N,) True where the structure the point starts is still above the
    # threshold at the window's last sample: what ends it (e.g. a capsule
    # behind lens material) may lie beyond the window. None: not looked for.
    truncated: NDArray[np.bool_] | None = None

    @property
    def n_points(self) -> int:
        return int(self.points_m.shape[0])


@dataclass(frozen=True)
class VScanSegmentation:
    """Result of :func:`segment_vscan` (apparent OCT frame).

    ``ok`` is False (with ``reason``) when a layer the spatial calibration
    needs (both cornea boundaries and the posterior capsule) was not found.
    ``threshold`` is the intensity threshold used on the smoothed volume.
    ``chamber_pieces`` are all large jump-free pieces of the chamber layer
    (posterior capsule, iris, anterior capsule ...), deepest first, for a
    caller that can tell them apart better after refraction correction
    (:func:`capsule_actors.imaging.refraction.spatially_calibrate_vscan`).
    """

    ok: bool
    reason: str
    cornea_outer: LayerPoints
    cornea_inner: LayerPoints
    posterior_capsule: LayerPoints
    iris: LayerPoints
    threshold: float
    chamber_pieces: tuple[LayerPoints, ...] = ()


def _validate(volume_voxels: ArrayLike, voxel_size_m: ArrayLike,
              origin_m: ArrayLike) -> tuple[NDArray, NDArray[np.float64], NDArray[np.float64]]:
    vol = np.asarray(volume_voxels)
    if vol.ndim != 3 or min(vol.shape) < 3:
        raise ValueError(f"volume_voxels: expected a 3-D array (nx, ny, nz), got {vol.shape}")
    if vol.dtype.kind not in "uif":
        raise ValueError(f"volume_voxels: expected a numeric dtype, got {vol.dtype}")
    if vol.dtype.kind == "f" and not np.all(np.isfinite(vol)):
        raise ValueError("volume_voxels: contains non-finite values")
    vox = np.asarray(voxel_size_m, dtype=np.float64)
    org = np.asarray(origin_m, dtype=np.float64)
    if vox.shape != (3,) or not np.all(np.isfinite(vox)) or not np.all(vox > 0):
        raise ValueError(f"voxel_size_m: expected three positive sizes, got {vox}")
    if org.shape != (3,) or not np.all(np.isfinite(org)):
        raise ValueError(f"origin_m: expected finite (3,), got {org}")
    return vol, vox, org


def _parabolic(ym: NDArray, y0: NDArray, yp: NDArray) -> NDArray[np.float64]:
    den = ym - 2.0 * y0 + yp
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(den < 0, 0.5 * (ym - yp) / den, 0.0)
    return np.clip(delta, -0.5, 0.5)


def _refine(prof: NDArray[np.float32], rows: NDArray[np.int64], start: NDArray[np.int64],
            mode: str) -> NDArray[np.float64]:
    """Sub-voxel depth (voxels) of structures starting at ``start`` on ``rows``
    of ``prof``: the 'peak' after the start, the rising 'edge' around it or
    (``start`` = the structure's end) the falling edge 'fall' around it."""
    nz = prof.shape[1]
    if mode == "peak":
        offs = np.arange(-1, _PEAK_WINDOW_VOXELS + 2)
    else:
        offs = np.arange(-_EDGE_WINDOW_VOXELS - 2, _EDGE_WINDOW_VOXELS + 3)
    ks = np.clip(start[:, None] + offs[None, :], 0, nz - 1)
    win = prof[rows[:, None], ks].astype(np.float64)
    if mode != "peak":
        sig = np.zeros_like(win)
        sig[:, 1:-1] = 0.5 * (win[:, 2:] - win[:, :-2]) * (1.0 if mode == "edge" else -1.0)
    else:
        sig = win
    # Search the interior of the window (its first and last samples are neighbours only).
    inner = np.arange(1, win.shape[1] - 1) if mode == "peak" else np.arange(2, win.shape[1] - 2)
    m = inner[np.argmax(sig[:, inner], axis=1)]
    r = np.arange(win.shape[0])
    delta = _parabolic(sig[r, m - 1], sig[r, m], sig[r, m + 1])
    return ks[r, m] + delta


@dataclass(frozen=True)
class _Runs:
    """Structures found along every A-scan, sorted by (column, depth)."""

    col: NDArray[np.int64]  # flat column index i * ny + j
    start: NDArray[np.int64]  # first sample above the threshold
    length: NDArray[np.int64]  # samples above the threshold
    peak: NDArray[np.float64]  # sub-voxel peak depth (voxels)
    edge: NDArray[np.float64]  # sub-voxel rising-edge depth (voxels)
    fall: NDArray[np.float64]  # sub-voxel falling-edge depth (voxels): the structure's end
    # Rising edge of the layer that ends the structure: ``edge`` unless a
    # weaker diffuse band (residual lens) leads into a brighter thin layer
    # (posterior capsule) at its end; then that layer's rising edge.
    last_edge: NDArray[np.float64]
    # The structure is still above the threshold at the window's last sample.
    open_end: NDArray[np.bool_]


# Levels either side of an edge for its bias model: the base is the median of
# the smoothed display _BASE_SPAN_VOXELS samples ending _BASE_GAP_VOXELS before
# it (clear of the blurred rise: 4 samples = 3.7 sigma of the PSF and the
# smoothing combined, where a 35 dB step has risen by < 0.1 dB), the top is
# the largest of the _TOP_SPAN_VOXELS samples from it on (a thin layer peaks
# within ~2 samples).
_BASE_GAP_VOXELS = 4
_BASE_SPAN_VOXELS = 5
_TOP_SPAN_VOXELS = 4


def _debias(prof: NDArray[np.float32], rows: NDArray[np.int64], pos: NDArray[np.float64],
            display: DisplayScale, dz_m: float, smoothing_voxels: float,
            falling: bool = False) -> NDArray[np.float64]:
    """Edge positions (voxels) corrected by the display's edge-bias model
    (:func:`capsule_actors.imaging.oct_display.edge_bias_voxels`), levels read off ``prof``."""
    if pos.size == 0:
        return pos
    nz = prof.shape[1]
    k = np.rint(pos).astype(np.int64)
    side = 1 if falling else -1  # where the base (the low side) lies
    base_k = k[:, None] + side * (_BASE_GAP_VOXELS + np.arange(_BASE_SPAN_VOXELS))[None, :]
    top_k = k[:, None] - side * np.arange(_TOP_SPAN_VOXELS)[None, :]
    base = np.median(prof[rows[:, None], np.clip(base_k, 0, nz - 1)], axis=1)
    top = prof[rows[:, None], np.clip(top_k, 0, nz - 1)].max(axis=1)
    bias = edge_bias_voxels(display_to_level_db(base, display), display_to_level_db(top, display),
                            display, dz_m, smoothing_voxels)
    return pos + bias if falling else pos - bias


def _structures_chunk(block: NDArray, smoothing_voxels: float, threshold: float,
                      bridge: int, offset: int, display: DisplayScale | None = None,
                      dz_m: float = 1.0) -> _Runs:
    """All runs above ``threshold`` (at most ``MAX_RUNS_PER_ASCAN`` per column)
    of the smoothed columns of ``block`` (m, nz); edges corrected for the
    display's bias when its scale is known."""
    prof = ndimage.gaussian_filter1d(block.astype(np.float32), smoothing_voxels, axis=1)
    above = prof > threshold
    if bridge > 2:
        above = ndimage.binary_closing(above, structure=np.ones((1, bridge), dtype=bool))
    elif bridge == 2:  # fill single-sample dips
        above[:, 1:-1] |= above[:, :-2] & above[:, 2:]
    rising = above.copy()
    rising[:, 1:] &= ~above[:, :-1]
    falling = above.copy()
    falling[:, :-1] &= ~above[:, 1:]
    col, k = np.nonzero(rising)
    col_e, k_e = np.nonzero(falling)
    assert np.array_equal(col, col_e)
    k_e = k_e + 1
    first = np.searchsorted(col, col, side="left")
    sel = (np.arange(col.size) - first) < MAX_RUNS_PER_ASCAN
    col, k, k_e = col[sel], k[sel], k_e[sel]
    if not col.size:
        z = np.zeros(0)
        return _Runs(col + offset, k, k_e - k, z, z, z, z, np.zeros(0, dtype=bool))
    peak = _refine(prof, col, k, "peak")
    edge = _refine(prof, col, k, "edge")
    fall = _refine(prof, col, k_e - 1, "fall")
    last = _last_edge(prof, col, k, k_e, edge)
    if display is not None:
        inner = last != edge
        edge = _debias(prof, col, edge, display, dz_m, smoothing_voxels)
        fall = _debias(prof, col, fall, display, dz_m, smoothing_voxels, falling=True)
        last = np.where(inner, last, edge)
        last[inner] = _debias(prof, col[inner], last[inner], display, dz_m, smoothing_voxels)
    return _Runs(col + offset, k, k_e - k, peak, edge, fall, last, k_e >= block.shape[1])


# A thin layer at the end of a longer structure (posterior capsule behind
# residual lens material: ~30 um capsule after ~200 um of lens, optical) is
# looked for in the structure's last _TAIL_VOXELS samples (~75 um: the thin
# layer, its decay and the PSF; a longer window lets lens speckle win), and
# counts when its smoothed peak stands above the median level of the
# structure's first _TAIL_VOXELS samples by a fraction _TAIL_MARGIN (display
# counts above the volume's floor; measured on the pig: lens ~72, capsule
# peak ~108, speckle sd ~11 after lateral averaging) and above the brightest
# of those first samples (an opaque layer's front). Its rising edge is the
# steepest rise in the _TAIL_EDGE_VOXELS samples before that peak. An opaque
# layer (phantom capsule, iris) is brightest at its start and decays, so it
# keeps its leading edge.
_TAIL_VOXELS = 8
_TAIL_MARGIN = 0.25
_TAIL_EDGE_VOXELS = 3


def _last_edge(prof: NDArray[np.float32], rows: NDArray[np.int64], k: NDArray[np.int64],
               k_e: NDArray[np.int64], edge: NDArray[np.float64]) -> NDArray[np.float64]:
    nz = prof.shape[1]
    offs = np.arange(_TAIL_VOXELS)
    front = prof[rows[:, None], np.clip(k[:, None] + offs, 0, nz - 1)]
    lead = np.median(front, axis=1)
    tail_k = np.clip(k_e[:, None] - _TAIL_VOXELS + offs, 0, nz - 1)
    tail = prof[rows[:, None], tail_k]
    top = tail.argmax(axis=1)
    peak_v = tail[np.arange(rows.size), top]
    floor = float(prof.min())
    use = (((k_e - k) >= 2 * _TAIL_VOXELS) & (peak_v > front.max(axis=1))
           & (peak_v - floor > (1.0 + _TAIL_MARGIN) * (lead - floor)))
    out = edge.copy()
    if not np.any(use):
        return out
    r = rows[use]
    ks = np.clip(tail_k[use, top[use]][:, None] + np.arange(-_TAIL_EDGE_VOXELS, 1), 2, nz - 3)
    grad = 0.5 * (prof[r[:, None], ks + 1] - prof[r[:, None], ks - 1]).astype(np.float64)
    km = ks[np.arange(r.size), grad.argmax(axis=1)]
    g = [0.5 * (prof[r, km + d + 1] - prof[r, km + d - 1]).astype(np.float64) for d in (-1, 0, 1)]
    out[use] = km + _parabolic(*g)
    return out


def _concat_runs(parts: list[_Runs]) -> _Runs:
    return _Runs(*(np.concatenate([getattr(r, f) for r in parts]) if parts else np.zeros(0)
                   for f in ("col", "start", "length", "peak", "edge", "fall", "last_edge",
                             "open_end")))


def _noise_threshold(vol: NDArray, smoothing_voxels: float) -> float:
    # Every other A-scan of every other row: enough for two order statistics.
    sample = ndimage.gaussian_filter1d(vol[::2, ::2, :].astype(np.float32), smoothing_voxels,
                                       axis=2)
    med = float(np.median(sample))
    sigma = 1.4826 * float(np.median(np.abs(sample - med)))
    return med + _NOISE_SIGMAS * max(sigma, 1e-6)


def _components(depth: NDArray[np.float64], tol_m: float) -> NDArray[np.int64]:
    """Label valid columns of a depth map (nx, ny) into pieces without jumps > tol."""
    nx, ny = depth.shape
    valid = np.isfinite(depth)
    idx = np.arange(nx * ny).reshape(nx, ny)
    rows, cols = [], []
    for a, b in (((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
                 ((slice(None), slice(None, -1)), (slice(None), slice(1, None)))):
        ok = valid[a] & valid[b]
        with np.errstate(invalid="ignore"):
            ok &= np.abs(depth[a] - depth[b]) <= tol_m
        rows.append(idx[a][ok])
        cols.append(idx[b][ok])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    graph = coo_matrix((np.ones(r.size), (r, c)), shape=(nx * ny, nx * ny))
    _, labels = connected_components(graph, directed=False)
    labels = labels.reshape(nx, ny).astype(np.int64)
    labels[~valid] = -1
    return labels


def _layer(depth_vox: NDArray[np.float64], keep: NDArray[np.bool_], vox: NDArray[np.float64],
           org: NDArray[np.float64], lead_vox: NDArray[np.float64] | None = None,
           truncated: NDArray[np.float64] | None = None) -> LayerPoints:
    ii, jj = np.nonzero(keep)
    pts = org + np.column_stack([ii * vox[0], jj * vox[1], depth_vox[ii, jj] * vox[2]])
    lead = None if lead_vox is None else org[2] + lead_vox[ii, jj] * vox[2]
    trunc = None if truncated is None else truncated[ii, jj] > 0.5
    return LayerPoints(pts, np.column_stack([ii, jj]).astype(np.int64), lead, trunc)


# Outlier test: a smooth surface (polynomial in x, y of this degree) is fitted
# to each layer and points further than _OUTLIER_SIGMAS robust sigmas (and
# at least _OUTLIER_FLOOR_VOXELS axial samples) from it are rejected.
_SURFACE_DEGREE = 4
_OUTLIER_SIGMAS = 5.0
_OUTLIER_FLOOR_VOXELS = 3.0
_OUTLIER_ROUNDS = 3


def _piece_stats(labels: NDArray[np.int64], depth: NDArray[np.float64]) -> list[tuple]:
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    total = int(counts.sum()) if counts.size else 0
    out = []
    for lab, cnt in zip(ids, counts, strict=True):
        if cnt >= max(MIN_COMPONENT_FRACTION * total, 3):
            out.append((int(lab), int(cnt), float(np.median(depth[labels == lab]))))
    return out


def segment_vscan(
    volume_voxels: ArrayLike,
    voxel_size_m: ArrayLike,
    origin_m: ArrayLike,
    smoothing_voxels: float = 1.0,
    threshold: float | None = None,
    bridge_m: float = 20e-6,
    jump_tolerance_m: float | None = None,
    cornea_in_view: bool = True,
    cornea_lateral_smoothing: float = 1.0,
    display: DisplayScale | None = None,
) -> VScanSegmentation:
    """Segment cornea outer/inner boundaries, posterior capsule and iris.

    Parameters
    ----------
    volume_voxels : array_like, shape (nx, ny, nz), numeric
        The (distorted) V-scan; z is optical depth.
    voxel_size_m, origin_m : array_like, shape (3,)
        Voxel spacing and the position of voxel (0, 0, 0), OCT frame (m).
    smoothing_voxels : float
        Standard deviation (voxels) of the Gaussian smoothing along depth.
    threshold : float, optional
        Intensity threshold on the smoothed volume; default: the smoothed
        background's median plus ``_NOISE_SIGMAS`` robust sigmas.
    bridge_m : float
        Dips shorter than this (optical, m) inside a structure are bridged.
    jump_tolerance_m : float, optional
        Largest depth step between neighbouring A-scans within one surface;
        default: a ``_MAX_SLOPE_RAD`` slope over two lateral steps plus three
        axial samples.
    cornea_in_view : bool
        False for a volume taken deeper (Z actuator moved, e.g. in a gel
        whose optical depth exceeds the window) that shows only the chamber:
        the first scattering layer of each A-scan is then the chamber layer.
        Segment the cornea from a second, shallower volume; both give points
        in the OCT frame, so they combine directly.
    display : DisplayScale, optional
        How the volume's values were drawn (dB range, axial PSF; carried by
        :class:`capsule_actors.messages.Volume`). Given, every rising and
        falling edge is corrected by the model of the bias the dB display
        puts on it (:mod:`capsule_actors.imaging.oct_display`: ~0.4-1.5 voxel ahead
        of the surface otherwise); None keeps the uncorrected edges.

    Returns
    -------
    VScanSegmentation
    """
    vol, vox, org = _validate(volume_voxels, voxel_size_m, origin_m)
    if display is not None and not isinstance(display, DisplayScale):
        raise ValueError(f"display: expected a DisplayScale or None, got {type(display).__name__}")
    if not (np.isfinite(smoothing_voxels) and 0 < smoothing_voxels <= 20):
        raise ValueError(f"smoothing_voxels: expected in (0, 20], got {smoothing_voxels}")
    if not (np.isfinite(bridge_m) and bridge_m >= 0):
        raise ValueError(f"bridge_m: expected >= 0, got {bridge_m}")
    thr = _noise_threshold(vol, smoothing_voxels) if threshold is None else float(threshold)
    tol = (2.0 * float(max(vox[0], vox[1])) * np.tan(_MAX_SLOPE_RAD) + 3.0 * float(vox[2])
           if jump_tolerance_m is None else float(jump_tolerance_m))
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"jump_tolerance_m: expected > 0, got {jump_tolerance_m}")
    nx, ny, nz = vol.shape
    flat = vol.reshape(nx * ny, nz)
    bridge = round(float(bridge_m / vox[2]))
    runs = _runs_of(flat, smoothing_voxels, thr, bridge, display, float(vox[2]))
    plain = _assign_layers(runs, runs, (nx, ny), vox, org, tol, thr, cornea_in_view)
    if cornea_in_view and cornea_lateral_smoothing > 0:
        # The cornea is faint (diffuse backscatter near the noise floor away
        # from the apex): average neighbouring A-scans before looking for it.
        # A smooth surface stays centred (bias ~ curvature x sigma^2 / 2, well
        # below a micrometre for a 7.8 mm radius and one 50 um step).
        lat = ndimage.gaussian_filter(vol.astype(np.float32), (cornea_lateral_smoothing,
                                                              cornea_lateral_smoothing, 0.0))
        thr_lat = _noise_threshold(lat, smoothing_voxels)
        runs_cornea = _runs_of(lat.reshape(nx * ny, nz), smoothing_voxels, thr_lat, bridge,
                               display, float(vox[2]))
        del lat
        averaged = _assign_layers(runs, runs_cornea, (nx, ny), vox, org, tol, thr,
                                  cornea_in_view)
        # Averaging helps a faint cornea and smears a steep one (coarse steps,
        # a tilted eye): keep whichever finds more of both boundaries.
        best = averaged if _cornea_count(averaged) > _cornea_count(plain) else plain
        # A scattering (tissue) cornea: the chamber layers (weak residual lens
        # over a thin capsule) are found on the averaged A-scans as well.
        band = _band_cornea(runs_cornea, runs_cornea, (nx, ny), vox, org, tol, thr)
        if _thickness_m(band) > _thickness_m(best) + _BAND_MARGIN_VOXELS * float(vox[2]):
            return band
        return best
    return plain


# A scattering cornea (tissue: the stroma backscatters) is one long band on
# laterally averaged A-scans: outer boundary = its rising edge, inner = its
# falling edge. A clear cornea (acrylic phantom) draws two thin peaks, with
# at most a faint diffuse band between them that ends at (or, where it sinks
# into the noise, before) the inner peak. The two readings are told apart by
# the optical thickness they give: the thin-peak reading of a scattering
# cornea takes stroma speckle just behind the outer boundary for the inner
# one (a few samples), so the band is used when it is thicker than the
# thin-peak cornea by more than _BAND_MARGIN_VOXELS (median over A-scans).
_BAND_MARGIN_VOXELS = 10.0


def _thickness_m(seg: VScanSegmentation) -> float:
    """Median optical thickness of the cornea over A-scans with both boundaries."""
    o, i = seg.cornea_outer, seg.cornea_inner
    if o.n_points == 0 or i.n_points == 0:
        return -np.inf
    key_o = o.columns[:, 0] * (1 << 20) + o.columns[:, 1]
    key_i = i.columns[:, 0] * (1 << 20) + i.columns[:, 1]
    common, io, ii = np.intersect1d(key_o, key_i, return_indices=True)
    if common.size == 0:
        return -np.inf
    return float(np.median(i.points_m[ii, 2] - o.points_m[io, 2]))


def _first_run_index(rc: _Runs, n: int) -> NDArray[np.int64]:
    """Index (into ``rc``) of each column's first run, -1 where it has none."""
    out = np.full(n, -1, dtype=np.int64)
    cols, first = np.unique(rc.col, return_index=True)
    out[cols] = first
    return out


def _band_cornea(rc: _Runs, runs_chamber: _Runs, shape: tuple[int, int],
                 vox: NDArray[np.float64], org: NDArray[np.float64], tol: float,
                 thr: float) -> VScanSegmentation:
    n = shape[0] * shape[1]
    dz = float(vox[2])
    band = _first_run_index(rc, n)
    use = band >= 0
    use[use] = rc.length[band[use]] >= MIN_LAYER_VOXELS
    b = np.maximum(band, 0)
    outer = np.where(use, rc.edge[b], np.nan)
    inner = np.where(use, rc.fall[b], np.nan)
    keep0, _ = _surface_model(outer, shape, dz, tol)
    keep1, surf1 = _surface_model(inner, shape, dz, tol)
    if not np.all(np.isfinite(surf1)):
        surf1 = np.where(np.isfinite(inner), inner, np.inf)
    rk = runs_chamber
    sel = (rk.length >= MIN_LAYER_VOXELS) & _behind(rk, surf1)
    return _finish(keep0, outer, keep1, inner, _chamber_map(rk, sel, n), shape, vox, org, tol,
                   thr)


def _lead_of(r: _Runs) -> NDArray[np.float64]:
    """Front (rising edge) of the structure where its last layer is not its front."""
    return np.where(r.last_edge != r.edge, r.edge, np.nan)


def _cornea_count(seg: VScanSegmentation) -> int:
    return min(seg.cornea_outer.n_points, seg.cornea_inner.n_points)


def _runs_of(flat: NDArray, smoothing_voxels: float, thr: float, bridge: int,
             display: DisplayScale | None, dz_m: float) -> _Runs:
    return _concat_runs([_structures_chunk(flat[s:s + _CHUNK_COLUMNS], smoothing_voxels, thr,
                                           bridge, s, display, dz_m)
                         for s in range(0, flat.shape[0], _CHUNK_COLUMNS)])


def _first_per_column(runs: _Runs, sel: NDArray[np.bool_], values: NDArray[np.float64],
                      n_columns: int) -> NDArray[np.float64]:
    """Depth map (flat): ``values`` of the first selected run of each column."""
    out = np.full(n_columns, np.nan)
    idx = np.flatnonzero(sel)
    cols, first = np.unique(runs.col[idx], return_index=True)
    out[cols] = values[idx[first]]
    return out


def _nearest_per_column(runs: _Runs, values: NDArray[np.float64], predicted: NDArray[np.float64],
                        tol_vox: float, n_columns: int) -> NDArray[np.float64]:
    """Depth map (flat): the run of each column nearest the predicted surface, if within tol."""
    dist = np.abs(values - predicted[runs.col])
    ok = np.isfinite(dist) & (dist <= tol_vox)
    out = np.full(n_columns, np.nan)
    best = np.full(n_columns, np.inf)
    idx = np.flatnonzero(ok)
    order = idx[np.argsort(-dist[idx])]  # farthest first, so the nearest is written last
    out[runs.col[order]] = values[order]
    best[runs.col[order]] = dist[order]
    return out


def _surface_model(depth: NDArray[np.float64], shape: tuple[int, int],
                   dz_m: float, tol_m: float) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Largest jump-free piece of a depth map (voxels, flat), cleaned by a smooth
    polynomial surface; returns (kept columns, surface predicted at every column)."""
    labels = _components((depth * dz_m).reshape(shape), tol_m).ravel()
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    if ids.size == 0:
        return np.zeros(depth.size, dtype=bool), np.full(depth.size, np.nan)
    keep = labels == ids[np.argmax(counts)]
    return _poly_clean(depth, keep, shape, dz_m)


def _design(shape: tuple[int, int], cols: NDArray[np.int64]) -> NDArray[np.float64]:
    ii, jj = np.divmod(cols, shape[1])
    u = 2.0 * ii / max(shape[0] - 1, 1) - 1.0
    v = 2.0 * jj / max(shape[1] - 1, 1) - 1.0
    return np.column_stack([u**a * v**b for a in range(_SURFACE_DEGREE + 1)
                            for b in range(_SURFACE_DEGREE + 1 - a)])


def _poly_clean(depth: NDArray[np.float64], keep: NDArray[np.bool_], shape: tuple[int, int],
                dz_m: float) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Drop columns that leave a smooth polynomial surface fitted to ``depth[keep]``
    (wrong structure, grazing beam) and predict the surface everywhere."""
    n_terms = (_SURFACE_DEGREE + 1) * (_SURFACE_DEGREE + 2) // 2
    cols = np.flatnonzero(keep)
    pred = np.full(depth.size, np.nan)
    if cols.size < 3 * n_terms:
        return keep, pred
    a = _design(shape, cols)
    good = np.ones(cols.size, dtype=bool)
    coef = np.zeros(n_terms)
    for _ in range(_OUTLIER_ROUNDS):
        ag = a[good]
        # Normal equations: 15 unknowns on a [-1, 1] grid are well conditioned.
        coef = np.linalg.solve(ag.T @ ag + 1e-12 * np.eye(n_terms), ag.T @ depth[cols[good]])
        res = depth[cols] - a @ coef
        sigma = 1.4826 * float(np.median(np.abs(res[good])))
        new_good = np.abs(res) <= max(_OUTLIER_SIGMAS * sigma, _OUTLIER_FLOOR_VOXELS)
        if np.array_equal(new_good, good):
            break
        good = new_good
    out = np.zeros(depth.size, dtype=bool)
    out[cols[good]] = True
    pred[:] = _design(shape, np.arange(depth.size)) @ coef
    return out, pred


def _cornea_layer(guide: _Runs, guide_sel: NDArray[np.bool_], pick: _Runs,
                  pick_sel: NDArray[np.bool_], shape: tuple[int, int], dz_m: float, tol_m: float
                  ) -> tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64]]:
    """A thin boundary. The first selected ``guide`` run per column (laterally
    averaged A-scans) gives a smooth surface; every A-scan is then re-picked at
    its own (``pick``) run nearest that surface, or the guide's where it has
    none (which also recovers A-scans where a speckle blip came first).
    Returns (kept columns, depth map, smooth surface predicted at every column)."""
    n = shape[0] * shape[1]
    first = _first_per_column(guide, guide_sel, guide.peak, n)
    keep, pred = _surface_model(first, shape, dz_m, tol_m)
    if not keep.any() or not np.all(np.isfinite(pred)):
        return keep, first, pred
    resid = first[keep] - pred[keep]
    window = max(_OUTLIER_SIGMAS * 1.4826 * float(np.median(np.abs(resid))),
                 _OUTLIER_FLOOR_VOXELS)
    near = _nearest_per_column(pick, np.where(pick_sel, pick.peak, np.nan), pred, window, n)
    near_guide = _nearest_per_column(guide, np.where(guide_sel, guide.peak, np.nan), pred,
                                     window, n)
    near = np.where(np.isfinite(near), near, near_guide)
    keep2, pred2 = _poly_clean(near, np.isfinite(near), shape, dz_m)
    return keep2, near, pred2


def _thin_runs(r: _Runs, n: int) -> NDArray[np.bool_]:
    """Short runs in front of each column's first long run (the chamber layer)."""
    long_r = r.length >= MIN_LAYER_VOXELS
    chamber_start = _first_per_column(r, long_r, r.start.astype(np.float64), n)
    with np.errstate(invalid="ignore"):
        before = ~(r.start >= chamber_start[r.col])
    return ~long_r & before


def _behind(r: _Runs, surface: NDArray[np.float64]) -> NDArray[np.bool_]:
    with np.errstate(invalid="ignore"):
        return r.start > surface[r.col] + _OUTLIER_FLOOR_VOXELS


def _assign_layers(runs: _Runs, runs_cornea: _Runs, shape: tuple[int, int],
                   vox: NDArray[np.float64], org: NDArray[np.float64], tol: float, thr: float,
                   cornea_in_view: bool) -> VScanSegmentation:
    n = shape[0] * shape[1]
    dz = float(vox[2])
    if not cornea_in_view:
        long_r = runs.length >= MIN_LAYER_VOXELS
        capsule, iris, pieces = _chamber_layers(_chamber_map(runs, long_r, n), shape, vox, org,
                                                tol)
        why = _capsule_problem(capsule)
        return VScanSegmentation(not why, why, LayerPoints(), LayerPoints(), capsule, iris, thr,
                                 pieces)
    # The cornea's boundaries are thin specular peaks in front of the first
    # long run (the chamber layer: iris or capsule). Outer = the first thin
    # run, inner = the first thin run behind the outer boundary's smooth
    # surface (so an A-scan whose outer peak was lost still counts). A faint
    # cornea is then never replaced by the iris or the capsule.
    rc = runs_cornea
    thin_c = _thin_runs(rc, n)
    # Re-pick on the averaged A-scans too: at a low SNR a single A-scan's run
    # near the surface is as likely speckle as cornea (measured: 28 dB).
    keep0, d0, surf0 = _cornea_layer(rc, thin_c, rc, thin_c, shape, dz, tol)
    inner_sel = thin_c & _behind(rc, surf0)
    keep1, d1, _ = _cornea_layer(rc, inner_sel, rc, inner_sel, shape, dz, tol)
    long_r = runs.length >= MIN_LAYER_VOXELS
    return _finish(keep0, d0, keep1, d1, _chamber_map(runs, long_r, n), shape, vox, org, tol,
                   thr)


@dataclass(frozen=True)
class _ChamberMap:
    """Flat depth maps (voxels) of the chamber layer: ``depth`` of the layer,
    ``lead`` where lens material in front of it begins (NaN: none) and
    ``truncated`` (1.0 where the structure runs out of the window, else 0.0;
    NaN where the column has no layer)."""

    depth: NDArray[np.float64]
    lead: NDArray[np.float64]
    truncated: NDArray[np.float64]


def _chamber_map(runs: _Runs, sel: NDArray[np.bool_], n: int) -> _ChamberMap:
    """The first selected run of each column as the chamber layer."""
    return _ChamberMap(_first_per_column(runs, sel, runs.last_edge, n),
                       _first_per_column(runs, sel, _lead_of(runs), n),
                       _first_per_column(runs, sel, runs.open_end.astype(np.float64), n))


def truncated_fraction(layer: LayerPoints) -> float:
    """Fraction of a layer's points whose structure runs out of the window (0 if unknown).

    Such a structure may end in a layer beyond the window (a capsule behind
    lens material: the front seen is then another surface), or be an opaque
    layer whose decaying tail the window cuts off (the phantom's capsule near
    the window's bottom). One A-scan cannot tell the two apart; a caller that
    can image deeper should (:mod:`capsule_actors.imaging.stitching`).
    """
    if layer.truncated is None or layer.n_points == 0:
        return 0.0
    return float(np.mean(layer.truncated))


def _capsule_problem(capsule: LayerPoints) -> str:
    return "not found: posterior capsule" if capsule.n_points == 0 else ""


def _finish(keep0: NDArray[np.bool_], d0: NDArray[np.float64], keep1: NDArray[np.bool_],
            d1: NDArray[np.float64], chamber: _ChamberMap, shape: tuple[int, int],
            vox: NDArray[np.float64], org: NDArray[np.float64], tol: float, thr: float
            ) -> VScanSegmentation:
    capsule, iris, pieces = _chamber_layers(chamber, shape, vox, org, tol)
    outer = _layer(d0.reshape(shape), keep0.reshape(shape), vox, org)
    inner = _layer(d1.reshape(shape), keep1.reshape(shape), vox, org)
    missing = [name for name, lay in (("cornea outer boundary", outer),
                                      ("cornea inner boundary", inner)) if lay.n_points == 0]
    reason = ("not found: " + ", ".join(missing)) if missing else ""
    why = _capsule_problem(capsule)
    if why:
        reason = f"{reason}; {why}" if reason else why
    return VScanSegmentation(not reason, reason, outer, inner, capsule, iris, thr, pieces)


# Posterior capsule = a bowl seen from the OCT: its apparent depth is largest
# at the middle (negative curvature of z(x, y)); the anterior capsule curves
# the other way and the iris is flat. A radius of curvature below 100 mm
# (trace of the depth Hessian below -2/100 mm) counts as a bowl.
_BOWL_TRACE_PER_M = -2.0 / 0.1
# The pole of a posterior capsule is seen through the pupil, which is centred
# on the lens axis (the capsule model's pupil prior): the pole lies on the
# piece (a piece column within this fraction of the piece's narrower width:
# one lateral step is ~1 % of it) and the piece extends on every side of it
# by at least this fraction of its width (a 6 deg eye tilt moves the pole
# ~0.6 mm off the middle of a ~6 mm pupil patch: ~0.4 of the width is left
# on the near side; the pig's capsule: 0.49). A nearly flat layer (the iris
# seen through the cornea: apparent Hessian trace +13 /m and -25 /m on pig
# seeds 3 and 6, radii 150 and 80 mm) has its fitted apex wherever the noise
# puts it: in the pupil hole of the iris annulus or at the edge of the field.
_POLE_GAP_FRACTION = 0.1
_POLE_MARGIN_FRACTION = 0.25


def is_posterior_bowl(points_m: NDArray[np.float64], bowl_trace_per_m: float) -> bool:
    """A posterior capsule seen through the pupil: z(x, y) is a bowl (Hessian
    trace below ``bowl_trace_per_m``) whose deepest point (the posterior
    pole, a few tenths of a millimetre off-centre for a tilted eye) lies
    on the piece, well inside it: the pupil around the pole bounds the patch
    on every side. A patch of the iris or the periphery seen in a corner of
    the field can curve the same way, but its fitted apex lies far outside
    it; the nearly flat iris annulus (pig, seed 6: apparent trace -25 /m,
    apex 0.17 mm from the field's edge) can dip below the bowl threshold,
    but its apex is then not surrounded by it. A capsule whose pole lies
    beyond the window is not a bowl here (the caller images deeper)."""
    if points_m.shape[0] < 6:
        return False
    c = points_m - points_m.mean(axis=0)
    x, y, z = c.T
    a = np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])
    coef, *_ = np.linalg.lstsq(a, z, rcond=None)
    if 2.0 * (coef[3] + coef[5]) >= bowl_trace_per_m:
        return False
    hess = np.array([[2.0 * coef[3], coef[4]], [coef[4], 2.0 * coef[5]]])
    if abs(float(np.linalg.det(hess))) < 1e-12:
        return False
    apex = np.linalg.solve(hess, -coef[1:3])
    lo, hi = c[:, :2].min(axis=0), c[:, :2].max(axis=0)
    width = hi - lo
    if not np.all(np.minimum(apex - lo, hi - apex) >= _POLE_MARGIN_FRACTION * width):
        return False
    gap = float(np.min(np.hypot(c[:, 0] - apex[0], c[:, 1] - apex[1])))
    return gap <= _POLE_GAP_FRACTION * float(np.min(width))


def _resolve_lens(d2: NDArray[np.float64], lead: NDArray[np.float64],
                  labels: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                                     NDArray[np.bool_]]:
    """Per piece: where most columns show lens material in front of the layer,
    the lens lines the whole bag, so a column without it is a lens front whose
    capsule was not resolved (dropped: returned mask False). Where few do, those
    readings are speckle in an opaque layer's tail: the layer's front is used."""
    d2 = d2.copy()
    lead = lead.copy()
    keep = np.isfinite(d2)
    lab = labels.ravel()
    has = np.isfinite(lead)
    for t in np.unique(lab[has & (lab >= 0)]):  # bounded by the number of pieces
        piece = lab == t
        if has[piece].sum() > 0.5 * piece.sum():
            keep[piece & ~has] = False
        else:
            minority = piece & has
            d2[minority] = lead[minority]
            lead[minority] = np.nan
    return d2, lead, keep


def _chamber_layers(chamber: _ChamberMap, shape: tuple[int, int], vox: NDArray[np.float64],
                    org: NDArray[np.float64], tol: float
                    ) -> tuple[LayerPoints, LayerPoints, tuple[LayerPoints, ...]]:
    """Posterior capsule = the deepest large jump-free piece shaped like a bowl;
    iris = the largest other piece; and every large piece, deepest first, each
    cleaned by its smooth surface (a column whose pick fell on another
    structure, e.g. a lens front where the capsule was not resolved)."""
    labels = _components((chamber.depth * vox[2]).reshape(shape), tol)
    d2, lead, resolved = _resolve_lens(chamber.depth, chamber.lead, labels)
    labels = np.where(resolved.reshape(shape), labels, -1)
    stats = _piece_stats(labels, d2.reshape(shape))
    lead2 = lead.reshape(shape)
    trunc2 = chamber.truncated.reshape(shape)
    depth2 = d2.reshape(shape)
    dz = float(vox[2])
    cleaned = {t[0]: _poly_clean(d2, (labels == t[0]).ravel(), shape, dz)[0].reshape(shape)
               for t in stats}
    layers = {lab: _layer(depth2, keep, vox, org, lead2, trunc2)
              for lab, keep in cleaned.items()}
    pieces = tuple(layers[t[0]] for t in sorted(stats, key=lambda t: -t[2]))
    bowls = [t for t in stats if is_posterior_bowl(layers[t[0]].points_m, _BOWL_TRACE_PER_M)]
    capsule, cap_label = LayerPoints(), None
    if bowls:
        cap_label = max(bowls, key=lambda t: t[2])[0]
        capsule = layers[cap_label]
    rest = [t for t in stats if t[0] != cap_label]
    iris = LayerPoints()
    if rest:
        iris = _layer(depth2, labels == max(rest, key=lambda t: t[1])[0], vox, org)
    return capsule, iris, pieces
