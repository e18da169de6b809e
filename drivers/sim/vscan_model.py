"""Forward model of the transpupillary SD-OCT: one volume scan (V-scan).

Physics (paper Sec. II-B, IV-B):

* the galvos scan a grid of A-scans, each entering parallel to the OCT axis
  ``+z`` at its galvo position ``(x, y)``;
* each A-scan is traced through the true scene with vector Snell refraction
  at the outer and inner cornea surfaces (and at the residual-lens surface),
  :meth:`~capsule_actors.drivers.sim.eye.EyeModel.trace`; it stops at an opaque surface
  (iris, phantom capsule, metal tool), which therefore casts a shadow;
* the OCT plots every interface at lateral position = the galvo position
  (not where the refracted beam really is) and depth = accumulated optical
  path ``sum n_i L_i`` (Fermat, Eq. 1) from the top of the scan window at
  ``z_actuator_m``: exactly the distortion the spatial calibration
  (Sec. IV-B, Eq. 3) has to undo. Only depths inside ``[z_actuator_m,
  z_actuator_m + depth_range_m)`` are seen;
* every hit contributes its backscatter profile
  (:func:`~capsule_actors.drivers.sim.eye.event_backscatter`) convolved with the axial
  PSF (FWHM ``axial_resolution_m``, 9.18 um) and the depth spread of the
  lateral PSF (``lateral_resolution_m``, 25 um) over tilted surfaces, scaled
  by round-trip Fresnel losses, the SNR and the depth roll-off;
* each voxel is one line with fully developed speckle plus detection noise,
  ``|s a + n|^2``, which is exponential with mean ``S + 1`` (noise-floor
  units); it is shown in dB, ``display_min_db..display_max_db`` mapped to
  0..255 (uint8).

Rendering is analytic per A-scan (intersections, then a short blurred profile
splatted along depth); only voxels near a surface are computed, the rest are
noise drawn through a lookup table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from capsule_actors.drivers.sim.eye import (
    SURFACE_NONE,
    SURFACE_TOOL,
    EyeModel,
    RayTrace,
    TissueOptics,
    event_backscatter,
)
from capsule_actors.drivers.sim.optics import (
    FWHM_PER_SIGMA,
    cylinder_intersect,
    layer_profile,
    peak_profile,
    plane_intersect,
    rolloff_factor,
)
from numpy.typing import ArrayLike, NDArray

from capsule_actors.imaging.oct_display import DisplayScale

MAX_VOXELS = 128 * 1024 * 1024  # same cap as the scenario loader
MAX_WINDOW_SAMPLES = 512  # longest splatted profile (4.7 mm at 9.18 um)
# Below this mean signal (noise-floor units) a profile is invisible in the noise.
_VISIBLE_FRACTION = 0.02
MAX_SUPERSAMPLING = 5
_CHUNK_RAYS = 4096  # dense accumulation buffer: 4096 x 1024 float32 = 16 MiB
# Windows come in steps of 16 samples; a profile fainter than the visibility
# fraction of the noise floor changes the dB display by < 0.1 dB.
assert MAX_WINDOW_SAMPLES % 16 == 0
assert 0.0 < _VISIBLE_FRACTION < 0.05


@dataclass(frozen=True)
class VScanConfig:
    """Transpupillary OCT parameters (SI).

    Paper values (Sec. II-B): lateral resolution 25 um, axial resolution
    9.18 um, imaging depth 9.4 mm, ~10 Hz volumes, Z actuator of ~40 mm
    range. Field of view, lateral step and ``snr_db`` come from the scenario.
    ``rolloff_m`` (-6 dB depth), ``specular_lobe_rad`` (angular acceptance of
    the objective for mirror reflections, ~ the beam divergence
    ``lambda / (pi w0)`` = 1.06 um / (pi 21 um) = 0.016 rad) and the display
    range are model assumptions.
    """

    field_of_view_m: tuple[float, float] = (10e-3, 10e-3)
    lateral_step_m: float = 50e-6
    depth_range_m: float = 9.4e-3
    axial_pixel_m: float = 9.18e-6
    axial_resolution_m: float = 9.18e-6
    lateral_resolution_m: float = 25e-6
    snr_db: float = 35.0
    rolloff_m: float = 9.4e-3
    specular_lobe_rad: float = 0.016
    display_min_db: float = 0.0
    display_max_db: float = 40.0
    max_events: int = 6
    z_actuator_range_m: float = 40e-3
    # Sub-rays per axis sampling the Gaussian beam (Gauss-Hermite nodes): 1 =
    # one ray per A-scan (the lateral PSF then only widens tilted edges); 3 =
    # 9 sub-rays, which also blurs occluding edges (partial volume), ~8x slower.
    lateral_supersampling: int = 1

    def __post_init__(self) -> None:
        if not (isinstance(self.lateral_supersampling, int)
                and 1 <= self.lateral_supersampling <= MAX_SUPERSAMPLING):
            raise ValueError(f"lateral_supersampling: expected an int in 1..{MAX_SUPERSAMPLING}, "
                             f"got {self.lateral_supersampling!r}")
        fov = tuple(float(v) for v in self.field_of_view_m)
        if len(fov) != 2 or not all(np.isfinite(v) and v >= 0 for v in fov):
            raise ValueError(f"field_of_view_m: expected two lengths >= 0, got "
                             f"{self.field_of_view_m!r}")
        object.__setattr__(self, "field_of_view_m", fov)
        for name in ("lateral_step_m", "depth_range_m", "axial_pixel_m", "axial_resolution_m",
                     "lateral_resolution_m", "rolloff_m", "specular_lobe_rad",
                     "z_actuator_range_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a finite value > 0, got {v!r}")
        if not (np.isfinite(self.snr_db) and -20.0 <= self.snr_db <= 150.0):
            raise ValueError(f"snr_db: expected in [-20, 150] dB, got {self.snr_db!r}")
        if not (np.isfinite(self.display_min_db) and np.isfinite(self.display_max_db)
                and self.display_max_db > self.display_min_db):
            raise ValueError("display_max_db: must exceed display_min_db")
        if not (isinstance(self.max_events, int) and 1 <= self.max_events <= 8):
            raise ValueError(f"max_events: expected an int in 1..8, got {self.max_events!r}")
        if self.n_x * self.n_y * self.n_z > MAX_VOXELS:
            raise ValueError(f"lateral_step_m: {self.shape} voxels exceed the {MAX_VOXELS} cap")

    @classmethod
    def from_scenario(cls, scenario: Any) -> VScanConfig:
        """Parameters from ``scenario.transpupillary_oct`` and ``scenario.noise``."""
        t = scenario.transpupillary_oct
        n = scenario.noise
        snr = float(t.snr_db)
        return cls(field_of_view_m=tuple(float(v) for v in t.field_of_view_m),
                   lateral_step_m=float(t.lateral_step_m),
                   depth_range_m=float(t.depth_range_m),
                   axial_pixel_m=float(n.oct_axial_pixel_m),
                   axial_resolution_m=float(n.oct_axial_pixel_m),
                   lateral_resolution_m=float(n.oct_lateral_resolution_m),
                   snr_db=snr, display_max_db=snr + 5.0,
                   rolloff_m=float(t.depth_range_m),  # assumption: -6 dB at the window bottom
                   z_actuator_range_m=float(t.z_actuator_range_m))

    def display_scale(self) -> DisplayScale:
        """The dB display range and axial PSF of the volumes this configuration draws."""
        return DisplayScale(self.display_min_db, self.display_max_db, self.axial_resolution_m)

    @property
    def n_x(self) -> int:
        return math.floor(self.field_of_view_m[0] / self.lateral_step_m + 1e-9) + 1

    @property
    def n_y(self) -> int:
        return math.floor(self.field_of_view_m[1] / self.lateral_step_m + 1e-9) + 1

    @property
    def n_z(self) -> int:
        return math.ceil(self.depth_range_m / self.axial_pixel_m - 1e-9)

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.n_x, self.n_y, self.n_z)

    def galvo_grid_m(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Galvo positions ``x (n_x,)``, ``y (n_y,)``, centred on the OCT axis."""
        s = self.lateral_step_m
        x = (np.arange(self.n_x) - 0.5 * (self.n_x - 1)) * s
        y = (np.arange(self.n_y) - 0.5 * (self.n_y - 1)) * s
        return x, y


@dataclass(frozen=True, eq=False)  # holds arrays: compare by identity
class ToolGeometry:
    """The metal needle: a cylinder of ``radius_m`` ending in a flat face at ``tip_m``.

    ``axis`` points from the shaft towards the tip (the tool frame's ``+z``,
    into the eye). The shaft extends ``length_m`` back from the tip. Opaque:
    a bright (diffuse + mirror) reflector that shadows what lies below.
    """

    tip_m: NDArray[np.float64]
    axis: NDArray[np.float64]
    radius_m: float = 0.3e-3
    length_m: float = 25e-3

    def __post_init__(self) -> None:
        tip = np.asarray(self.tip_m, dtype=np.float64)
        ax = np.asarray(self.axis, dtype=np.float64)
        if tip.shape != (3,) or not np.all(np.isfinite(tip)):
            raise ValueError(f"tip_m: expected a finite (3,) point, got {self.tip_m!r}")
        if ax.shape != (3,) or not np.all(np.isfinite(ax)) or np.linalg.norm(ax) < 1e-12:
            raise ValueError(f"axis: expected a finite non-zero (3,) vector, got {self.axis!r}")
        if not (np.isfinite(self.radius_m) and 1e-6 <= self.radius_m <= 5e-3):
            raise ValueError(f"radius_m: expected in [1e-6, 5e-3] m, got {self.radius_m!r}")
        if not (np.isfinite(self.length_m) and 0 < self.length_m <= 0.2):
            raise ValueError(f"length_m: expected in (0, 0.2] m, got {self.length_m!r}")
        object.__setattr__(self, "tip_m", tip)
        object.__setattr__(self, "axis", ax / np.linalg.norm(ax))

    @property
    def top_z_m(self) -> float:
        """Smallest OCT z the tool reaches (for starting rays above it)."""
        back = self.tip_m - self.length_m * self.axis
        return float(min(self.tip_m[2], back[2]) - self.radius_m)

    def intersect(
        self, origins_m: NDArray[np.float64], directions: NDArray[np.float64], t_min_m: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """First hit beyond ``t_min_m`` (NaN if none) and the outward unit normal."""
        t0, t1 = cylinder_intersect(origins_m, directions, self.tip_m, self.axis, self.radius_m)
        cands, normals = [], []
        for t in (t0, t1):
            p = origins_m + np.nan_to_num(t)[:, None] * directions
            s = (p - self.tip_m) @ self.axis
            ok = (t > t_min_m) & (s <= 0.0) & (s >= -self.length_m)
            cands.append(np.where(ok, t, np.nan))
            radial = p - self.tip_m - s[:, None] * self.axis
            nrm = np.linalg.norm(radial, axis=1, keepdims=True)
            normals.append(radial / np.where(nrm > 0, nrm, 1.0))
        for centre, nz in ((self.tip_m, self.axis), (self.tip_m - self.length_m * self.axis,
                                                      -self.axis)):
            t = plane_intersect(origins_m, directions, centre, nz)
            p = origins_m + np.nan_to_num(t)[:, None] * directions
            ok = (t > t_min_m) & (np.linalg.norm(p - centre, axis=1) <= self.radius_m)
            cands.append(np.where(ok, t, np.nan))
            normals.append(np.broadcast_to(nz, origins_m.shape))
        t_all = np.stack(cands)
        k = np.argmin(np.where(np.isnan(t_all), np.inf, t_all), axis=0)
        cols = np.arange(origins_m.shape[0])
        return t_all[k, cols], np.stack(normals)[k, cols]


@dataclass(frozen=True, eq=False)  # holds arrays: compare by identity
class VScanRays:
    """The true and the apparent geometry of every A-scan of a V-scan.

    ``galvo_x_m``/``galvo_y_m`` (n_x,)/(n_y,); ``trace`` has one ray per
    A-scan in C order of ``(i_x, i_y)``. ``apparent_m`` (N, E, 3) is where the
    OCT *shows* each event: ``(galvo x, galvo y, z_top + optical path)``;
    ``trace.point_m`` (N, E, 3) is where it really is. ``in_window`` (N, E)
    says whether the apparent depth falls inside the imaging window.
    """

    galvo_x_m: NDArray[np.float64]
    galvo_y_m: NDArray[np.float64]
    z_top_m: float
    z_actuator_m: float
    trace: RayTrace
    apparent_m: NDArray[np.float64]
    in_window: NDArray[np.bool_]

    def first_hits(self, kind: int) -> tuple[NDArray, NDArray, NDArray]:
        """For rays whose first ``kind`` hit is in the window: ray index, apparent, true (M,3)."""
        ev = self.trace.first(kind)
        rays = np.flatnonzero(ev >= 0)
        ev = ev[rays]
        keep = self.in_window[rays, ev]
        rays, ev = rays[keep], ev[keep]
        return rays, self.apparent_m[rays, ev], self.trace.point_m[rays, ev]


@dataclass(frozen=True, eq=False)  # holds arrays: compare by identity
class VolumeData:
    """A rendered V-scan, as the OCT sees it (uncorrected).

    ``voxels`` uint8 ``(n_x, n_y, n_z)``; voxel ``(i, j, k)`` is the apparent
    point ``origin_m + (i dx, j dy, k dz)`` (OCT frame, depth = optical path),
    matching :class:`capsule_actors.messages.Volume`. ``rays`` (optional)
    holds the true and apparent geometry behind it.
    """

    voxels: NDArray[np.uint8]
    voxel_size_m: tuple[float, float, float]
    origin_m: tuple[float, float, float]
    z_actuator_m: float
    rays: VScanRays | None = None
    # How the values were drawn (dB range, axial PSF), for edge-bias correction.
    display: DisplayScale | None = None

    def apparent_point_m(self, index: ArrayLike) -> NDArray[np.float64]:
        """Apparent OCT-frame points of voxel indices ``(..., 3)``."""
        idx = np.asarray(index, dtype=np.float64)
        return np.asarray(self.origin_m) + idx * np.asarray(self.voxel_size_m)


def _check_common(eye: Any, tool: Any, config: Any, z_actuator_m: Any) -> None:
    if eye is not None and not isinstance(eye, EyeModel):
        raise ValueError(f"eye: expected an EyeModel or None, got {type(eye).__name__}")
    if tool is not None and not isinstance(tool, ToolGeometry):
        raise ValueError(f"tool: expected a ToolGeometry or None, got {type(tool).__name__}")
    if not isinstance(config, VScanConfig):
        raise ValueError(f"config: expected a VScanConfig, got {type(config).__name__}")
    z = float(z_actuator_m)
    if not (np.isfinite(z) and -config.z_actuator_range_m <= z <= config.z_actuator_range_m):
        raise ValueError(f"z_actuator_m: expected within +-{config.z_actuator_range_m} m, "
                         f"got {z_actuator_m!r}")


def _tool_only_trace(tool: ToolGeometry | None, o: NDArray, d: NDArray) -> RayTrace:
    """A one-event trace in air with only the tool (or nothing) in the scene."""
    n = o.shape[0]
    if tool is None:
        t = np.full(n, np.nan)
        nrm = np.full((n, 3), np.nan)
    else:
        t, nrm = tool.intersect(o, d, 1e-9)
    hit = np.isfinite(t)
    pt = o + np.nan_to_num(t)[:, None] * d
    col = lambda a: a[:, None]  # noqa: E731 - local reshaping helper
    nan3 = np.full((n, 3), np.nan)
    return RayTrace(
        origins_m=o, directions=d,
        point_m=np.where(hit[:, None], pt, nan3)[:, None, :],
        normal=np.where(hit[:, None], nrm, nan3)[:, None, :],
        kind=col(np.where(hit, SURFACE_TOOL, SURFACE_NONE).astype(np.int8)),
        cos_incidence=col(np.where(hit, np.abs(np.sum(d * np.nan_to_num(nrm), axis=1)), np.nan)),
        n_before=col(np.where(hit, 1.0, np.nan)), n_after=col(np.full(n, np.nan)),
        path_m=col(np.where(hit, t, np.nan)), optical_path_m=col(np.where(hit, t, np.nan)),
        transmission=col(np.where(hit, 1.0, np.nan)),
        direction_before=np.where(hit[:, None], d, nan3)[:, None, :],
    )


def trace_vscan_rays(
    eye: EyeModel | None,
    tool: ToolGeometry | None,
    config: VScanConfig,
    z_actuator_m: float,
) -> VScanRays:
    """Trace every A-scan of the galvo grid; true and apparent geometry.

    Rays start in air on a plane above everything in the scene (``z_top_m``)
    travelling along ``+z``; the apparent depth of an event is ``z_top_m`` plus
    its optical path, which equals ``z_actuator_m`` plus the optical path from
    the window top, as the OCT measures it (the path above the window is in
    air, n = 1). These are the beam-centre rays.
    """
    _check_common(eye, tool, config, z_actuator_m)
    return _trace_grid(eye, tool, config, float(z_actuator_m), (0.0, 0.0))


def _trace_grid(eye: EyeModel | None, tool: ToolGeometry | None, config: VScanConfig,
                z_act: float, offset_m: tuple[float, float]) -> VScanRays:
    """The galvo grid traced with every ray shifted laterally by ``offset_m``
    (a sub-ray of the beam); apparent positions stay at the galvo positions."""
    gx, gy = config.galvo_grid_m()
    tops = [z_act]
    if tool is not None:
        tops.append(tool.top_z_m)
    if eye is not None:
        tops.append(float(eye.apex_m[2]) - eye.parameters.limbus_radius_m
                    - eye.parameters.capsule_thickness_m)
    z_top = min(tops) - 1e-3
    xx, yy = np.meshgrid(gx, gy, indexing="ij")
    o = np.stack([xx.ravel() + offset_m[0], yy.ravel() + offset_m[1],
                  np.full(xx.size, z_top)], axis=1)
    d = np.tile([0.0, 0.0, 1.0], (o.shape[0], 1))
    if eye is None:
        trace = _tool_only_trace(tool, o, d)
    else:
        occ = () if tool is None else (tool,)
        trace = eye.trace(o, d, start_index=1.0, max_events=config.max_events, occluders=occ)
    apparent = np.empty(trace.point_m.shape)
    apparent[..., 0] = xx.ravel()[:, None]
    apparent[..., 1] = yy.ravel()[:, None]
    apparent[..., 2] = z_top + trace.optical_path_m
    rel = apparent[..., 2] - z_act
    in_window = (trace.kind != SURFACE_NONE) & (rel >= 0) & (
        rel < config.n_z * config.axial_pixel_m)
    return VScanRays(gx, gy, z_top, z_act, trace, apparent, in_window)


def beam_subrays(config: VScanConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Lateral offsets ``(K*K, 2)`` and weights ``(K*K,)`` sampling the beam.

    Gauss-Hermite nodes of the Gaussian intensity profile whose FWHM is
    ``lateral_resolution_m``; weights sum to 1. ``K = 1``: the centre ray.
    """
    k = config.lateral_supersampling
    if k == 1:
        return np.zeros((1, 2)), np.ones(1)
    nodes, w = np.polynomial.hermite_e.hermegauss(k)
    sigma = config.lateral_resolution_m / FWHM_PER_SIGMA
    ox, oy = np.meshgrid(nodes * sigma, nodes * sigma, indexing="ij")
    ww = np.outer(w, w).ravel()
    return np.stack([ox.ravel(), oy.ravel()], axis=1), ww / ww.sum()


def _noise_lut(config: VScanConfig) -> NDArray[np.uint8]:
    """uint8 display level of pure noise for each of 256 equiprobable quantile bins."""
    u = (np.arange(256, dtype=np.float64) + 0.5) / 256.0
    return _to_display(-np.log1p(-u), config)


def _to_display(intensity: NDArray, config: VScanConfig) -> NDArray[np.uint8]:
    db = 10.0 * np.log10(np.maximum(intensity, 1e-30))
    scale = 255.0 / (config.display_max_db - config.display_min_db)
    return np.clip(np.rint((db - config.display_min_db) * scale), 0, 255).astype(np.uint8)


def _noise_volume(config: VScanConfig, rng: np.random.Generator) -> NDArray[np.uint8]:
    """Noise-floor voxels: exponential intensity (unit mean), drawn by quantile bins.

    Each byte picks one of 256 equiprobable bins of Exp(1); within a bin the
    display level is that of the bin's mid-quantile (bins are narrower than a
    grey level except in the tail), and the top bin is redrawn exactly
    (memoryless tail: ``ln 256 + Exp(1)``).
    """
    n = config.n_x * config.n_y * config.n_z
    n_even = n + (n % 2)
    raw = np.frombuffer(rng.bytes(n_even), dtype=np.uint8)
    lut = _noise_lut(config)
    # Look bytes up in pairs (a 128 KiB table, little-endian): half the gathers.
    pair = np.arange(65536)
    lut2 = lut[pair & 255].astype(np.uint16) | (lut[pair >> 8].astype(np.uint16) << 8)
    vol = lut2[raw.view("<u2")].view(np.uint8)[:n]
    raw = raw[:n]
    top = np.flatnonzero(raw == 255)
    vol[top] = _to_display(np.log(256.0) + rng.standard_exponential(top.size), config)
    return vol


@dataclass(frozen=True, eq=False)  # holds arrays: compare by identity
class _Splat:
    """Window entries of one (event slot, surface kind) group."""

    ray: NDArray[np.int64]
    k: NDArray[np.int64]  # (n, K) depth indices
    value: NDArray[np.float32]  # (n, K) mean signal, noise-floor units
    valid: NDArray[np.bool_]


def _event_splats(
    eye: EyeModel | None, rays: VScanRays, config: VScanConfig, tissue: TissueOptics,
    weight: float = 1.0,
) -> list[_Splat]:
    """Mean-signal windows of every event, grouped by slot, kind and window length.

    ``weight`` is the share of the beam carried by these rays (sub-rays).
    """
    trace = rays.trace
    sigma_psf = config.axial_resolution_m / FWHM_PER_SIGMA
    # With sub-rays the beam footprint is sampled explicitly: no analytic widening.
    beam_sigma = (config.lateral_resolution_m / FWHM_PER_SIGMA
                  if config.lateral_supersampling == 1 else 0.0)
    gain = weight * 10.0 ** (config.snr_db / 10.0)
    z = np.arange(config.n_z + MAX_WINDOW_SAMPLES + 1) * config.axial_pixel_m
    rolloff = rolloff_factor(z, config.rolloff_m).astype(np.float32)
    depth_m = config.n_z * config.axial_pixel_m
    out: list[_Splat] = []
    for e in range(trace.kind.shape[1]):  # bounded by config.max_events
        kinds = trace.kind[:, e]
        if not np.any(kinds != SURFACE_NONE):
            break
        ev = event_backscatter(eye, trace, e, sigma_psf, beam_sigma, config.specular_lobe_rad,
                               tissue)
        rel = rays.apparent_m[:, e, 2] - rays.z_actuator_m  # window-relative optical depth
        length = _window_length(ev, gain / max(weight, 1e-12), config)  # whole beam
        near = (kinds != SURFACE_NONE) & np.isfinite(rel) & (rel < depth_m + 8 * ev.sigma_m) & (
            rel + length * config.axial_pixel_m > 0)
        # Bucket by kind and by window length (steps of 16 samples) so no group
        # pays for its longest member.
        length = np.minimum(length, MAX_WINDOW_SAMPLES)
        bucket = (length + 15) // 16
        for kind in np.unique(kinds[near]):
            for bk in np.unique(bucket[near & (kinds == kind)]):
                sel = np.flatnonzero(near & (kinds == kind) & (bucket == bk))
                out.append(_group_splat(ev, sel, rel[sel], 16 * int(bk), config, gain, rolloff))
    return out


def _window_length(ev: Any, gain: float, config: VScanConfig) -> NDArray[np.int64]:
    """Samples from 5 sigma before an edge until its profile sinks into the noise."""
    peak = gain * np.maximum(ev.layer_amplitude + ev.diffuse_amplitude
                             + ev.specular_amplitude, 1e-30)
    tail = np.where(ev.layer_amplitude > 0, np.minimum(
        ev.layer_thickness_m,
        ev.layer_decay_m * np.log(np.maximum(peak / _VISIBLE_FRACTION, 1.0))), 0.0)
    return np.ceil((tail + 10.0 * ev.sigma_m) / config.axial_pixel_m).astype(np.int64) + 1


def _group_splat(ev: Any, sel: NDArray, rel: NDArray, n_k: int, config: VScanConfig,
                 gain: float, rolloff: NDArray[np.float32]) -> _Splat:
    """Mean signal on a window of ``n_k`` samples from 5 sigma above each edge.

    The edge region (the first ~12 sigma) gets the full PSF-convolved
    profiles; below it an opaque layer is the pure exponential tail of
    :func:`~capsule_actors.drivers.sim.optics.layer_profile` (``Phi = 1`` there), which is
    much cheaper to evaluate.
    """
    dz = config.axial_pixel_m
    f32 = np.float32
    sig = ev.sigma_m[sel].astype(f32)[:, None]
    start = np.floor((rel - 5.0 * ev.sigma_m[sel]) / dz).astype(np.int64)
    k = start[:, None] + np.arange(n_k)[None, :]
    z = (k * dz).astype(f32)
    c = rel.astype(f32)[:, None]
    amp_l, amp_d, amp_s = (x[sel].astype(f32)[:, None] for x in (
        ev.layer_amplitude, ev.diffuse_amplitude, ev.specular_amplitude))
    decay = ev.layer_decay_m[sel].astype(f32)[:, None]
    thick = ev.layer_thickness_m[sel].astype(f32)[:, None]
    head = n_k
    if np.all(thick >= n_k * dz):  # layers end below the window: split head / tail
        head = int(min(n_k, np.ceil(12.5 * float(sig.max()) / dz) + 2))
    val = np.zeros(k.shape, dtype=f32)
    zh, ch, sh = z[:, :head], c, sig
    if np.any(amp_l > 0):
        val[:, :head] = amp_l * layer_profile(zh, ch, sh, decay, thick, fast=True)
        if head < n_k:
            a = f32(1.0) / decay
            val[:, head:] = amp_l * np.exp(-a * (z[:, head:] - c) + f32(0.5) * (a * sig) ** 2)
    if np.any(amp_d > 0):
        val[:, :head] += amp_d * peak_profile(zh, ch, sh)
    if np.any(amp_s > 0):
        val[:, :head] += amp_s * peak_profile(zh, ch, f32(ev.specular_sigma_m))
    val *= f32(gain) * rolloff[np.clip(k, 0, rolloff.size - 1)]
    valid = (k >= 0) & (k < config.n_z) & (val > 1e-4)
    return _Splat(sel.astype(np.int64), k, val, valid)


def _composite(vol: NDArray[np.uint8], splats: list[_Splat], config: VScanConfig,
               n_rays: int, rng: np.random.Generator) -> None:
    """Write speckled signal voxels into ``vol`` (flat, in place), summing overlaps.

    Overlapping profiles on one A-scan are summed in a dense per-chunk
    buffer, then each signal voxel is drawn once from Exp(mean S + 1).
    """
    nz = config.n_z
    flat = [((sp.ray[:, None] * nz + sp.k)[sp.valid], sp.value[sp.valid]) for sp in splats]
    flat = [(i, v) for i, v in flat if i.size]
    if not flat:
        return
    chunk = _CHUNK_RAYS * nz
    buf = np.zeros(chunk, dtype=np.float32)
    touched = np.zeros(chunk, dtype=bool)
    bounds = [np.searchsorted(i, np.arange(0, n_rays + _CHUNK_RAYS, _CHUNK_RAYS) * nz)
              for i, _ in flat]
    for c, r0 in enumerate(range(0, n_rays, _CHUNK_RAYS)):  # bounded: n_rays / 4096 chunks
        base = r0 * nz
        for (idx, val), bd in zip(flat, bounds, strict=True):
            a, b = bd[c], bd[c + 1]
            local = idx[a:b] - base
            buf[local] += val[a:b]  # unique within a group
            touched[local] = True
        local = np.flatnonzero(touched)
        if local.size == 0:
            continue
        e = rng.standard_exponential(local.size, dtype=np.float32)
        vol[base + local] = _to_display((buf[local] + np.float32(1.0)) * e, config)
        buf[local] = 0.0
        touched[local] = False


def render_vscan(
    eye: EyeModel | None,
    tool: ToolGeometry | None,
    config: VScanConfig,
    z_actuator_m: float,
    rng: np.random.Generator,
    keep_rays: bool = False,
) -> VolumeData:
    """Render one V-scan of the scene (eye and/or tool), as the OCT would show it.

    Parameters
    ----------
    eye : EyeModel or None
        The true eye (None: nothing but the tool, in air).
    tool : ToolGeometry or None
    config : VScanConfig
    z_actuator_m : float
        Z-actuator position = OCT-frame z of the window top (zero delay).
    rng : numpy.random.Generator
        The only source of randomness (speckle and noise).
    keep_rays : bool
        Attach the :class:`VScanRays` truth to the result.

    Returns
    -------
    VolumeData
        ``voxels`` uint8 (n_x, n_y, n_z) in dB display scale.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    rays = trace_vscan_rays(eye, tool, config, z_actuator_m)
    tissue = eye.tissue if eye is not None else TissueOptics()
    vol = _noise_volume(config, rng)
    offsets, weights = beam_subrays(config)
    splats: list[_Splat] = []
    for off, w in zip(offsets, weights, strict=True):  # bounded: <= 25 sub-rays
        sub = rays if not np.any(off) else _trace_grid(eye, tool, config,
                                                       float(z_actuator_m), tuple(off))
        splats += _event_splats(eye, sub, config, tissue, float(w))
    _composite(vol, splats, config, rays.trace.kind.shape[0], rng)
    return VolumeData(
        voxels=vol.reshape(config.shape),
        voxel_size_m=(config.lateral_step_m, config.lateral_step_m, config.axial_pixel_m),
        origin_m=(float(rays.galvo_x_m[0]), float(rays.galvo_y_m[0]), float(z_actuator_m)),
        z_actuator_m=float(z_actuator_m),
        rays=rays if keep_rays else None,
        display=config.display_scale(),
    )
