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
:mod:`capsule_actors.refraction`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

_NOISE_SIGMAS = 5.0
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

    @property
    def n_points(self) -> int:
        return int(self.points_m.shape[0])


@dataclass(frozen=True)
class VScanSegmentation:
    """Result of :func:`segment_vscan` (apparent OCT frame).

    ``ok`` is False (with ``reason``) when a layer the spatial calibration
    needs (both cornea boundaries and the posterior capsule) was not found.
    ``threshold`` is the intensity threshold used on the smoothed volume.
    """

    ok: bool
    reason: str
    cornea_outer: LayerPoints
    cornea_inner: LayerPoints
    posterior_capsule: LayerPoints
    iris: LayerPoints
    threshold: float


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


def _refine(prof: NDArray[np.float32], start: NDArray[np.int64], mode: str) -> NDArray:
    """Sub-voxel depth (voxels) of each structure: 'peak' or rising 'edge'."""
    nz = prof.shape[1]
    rows = np.arange(prof.shape[0])
    if mode == "peak":
        offs = np.arange(_PEAK_WINDOW_VOXELS)
        sig = prof
    else:
        offs = np.arange(-_EDGE_WINDOW_VOXELS, _EDGE_WINDOW_VOXELS + 1)
        sig = np.zeros_like(prof)
        sig[:, 1:-1] = 0.5 * (prof[:, 2:] - prof[:, :-2])
    ks = np.clip(start[:, None] + offs[None, :], 1, nz - 2)
    best = ks[rows, np.argmax(sig[rows[:, None], ks], axis=1)]
    delta = _parabolic(sig[rows, best - 1].astype(np.float64), sig[rows, best].astype(np.float64),
                       sig[rows, best + 1].astype(np.float64))
    return best + delta


def _structures_chunk(
    block: NDArray, smoothing_voxels: float, threshold: float, bridge: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """Per column of ``block`` (m, nz): rank (0, 1, 2) and sub-voxel depth of
    its first three structures. Returns (column, rank, depth_voxels)."""
    prof = ndimage.gaussian_filter1d(block.astype(np.float32), smoothing_voxels, axis=1)
    above = prof > threshold
    if bridge > 1:
        above = ndimage.binary_closing(above, structure=np.ones((1, bridge), dtype=bool))
    starts = above.copy()
    starts[:, 1:] &= ~above[:, :-1]
    col, k = np.nonzero(starts)
    if col.size == 0:
        return col, col, np.zeros(0)
    first = np.searchsorted(col, col, side="left")
    rank = np.arange(col.size) - first
    sel = rank < 3
    col, k, rank = col[sel], k[sel], rank[sel]
    depth = np.empty(col.size)
    thin = rank < 2
    if np.any(thin):
        depth[thin] = _refine(prof[col[thin]], k[thin], "peak")
    if np.any(~thin):
        depth[~thin] = _refine(prof[col[~thin]], k[~thin], "edge")
    return col, rank, depth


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
           org: NDArray[np.float64]) -> LayerPoints:
    ii, jj = np.nonzero(keep)
    pts = org + np.column_stack([ii * vox[0], jj * vox[1], depth_vox[ii, jj] * vox[2]])
    return LayerPoints(pts, np.column_stack([ii, jj]).astype(np.int64))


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
    bridge_m: float = 60e-6,
    jump_tolerance_m: float | None = None,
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

    Returns
    -------
    VScanSegmentation
    """
    vol, vox, org = _validate(volume_voxels, voxel_size_m, origin_m)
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
    maps = np.full((3, nx * ny), np.nan)
    bridge = round(float(bridge_m / vox[2]))
    for s in range(0, nx * ny, _CHUNK_COLUMNS):
        col, rank, depth = _structures_chunk(flat[s:s + _CHUNK_COLUMNS], smoothing_voxels, thr,
                                             bridge)
        maps[rank, s + col] = depth
    maps = maps.reshape(3, nx, ny)
    return _assign_layers(maps, vox, org, tol, thr)


def _assign_layers(maps: NDArray[np.float64], vox: NDArray[np.float64],
                   org: NDArray[np.float64], tol: float, thr: float) -> VScanSegmentation:
    layers: list[LayerPoints] = []
    for r in (0, 1):
        labels = _components(maps[r] * vox[2], tol)
        stats = _piece_stats(labels, maps[r])
        if not stats:
            layers.append(LayerPoints())
            continue
        lab = max(stats, key=lambda t: t[1])[0]
        layers.append(_layer(maps[r], labels == lab, vox, org))
    labels = _components(maps[2] * vox[2], tol)
    stats = _piece_stats(labels, maps[2])
    capsule, iris = LayerPoints(), LayerPoints()
    if stats:
        cap = max(stats, key=lambda t: t[2])
        capsule = _layer(maps[2], labels == cap[0], vox, org)
        rest = [t for t in stats if t[0] != cap[0]]
        if rest:
            iris = _layer(maps[2], labels == max(rest, key=lambda t: t[1])[0], vox, org)
    missing = [name for name, lay in (("cornea outer boundary", layers[0]),
                                      ("cornea inner boundary", layers[1]),
                                      ("posterior capsule", capsule)) if lay.n_points == 0]
    reason = ("not found: " + ", ".join(missing)) if missing else ""
    return VScanSegmentation(not missing, reason, layers[0], layers[1], capsule, iris, thr)
