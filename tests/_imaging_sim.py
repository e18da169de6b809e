"""Tiny forward renderers used by the imaging tests (test-side, not product code).

Independent of ``capsule_actors.drivers.sim.vscan_model`` so the algorithms can be tested
with a known answer even where the optics module is absent.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def render_tool_volume(
    tip_m: NDArray[np.float64], axis: NDArray[np.float64], radius_m: float,
    shape: tuple[int, int, int], voxel_size_m: tuple[float, float, float],
    origin_m: tuple[float, float, float], rng: np.random.Generator,
    noise_level: float = 8.0, peak: float = 200.0, psf_voxels: float = 1.0,
) -> NDArray[np.uint8]:
    """An opaque flat-ended cylinder seen from above: one Gaussian peak per A-scan
    at the first hit of the vertical beam with the shaft (behind the tip),
    speckle-like Rayleigh background."""
    nx, ny, nz = shape
    dx, dy, dz = voxel_size_m
    x = origin_m[0] + dx * np.arange(nx)
    y = origin_m[1] + dy * np.arange(ny)
    xx, yy = np.meshgrid(x, y, indexing="ij")
    o = np.stack([xx, yy, np.full_like(xx, origin_m[2])], axis=-1).reshape(-1, 3)
    d = np.array([0.0, 0.0, 1.0])
    a = axis / np.linalg.norm(axis)
    w = o - tip_m
    dp = d - (d @ a) * a
    wp = w - (w @ a)[:, None] * a
    qa = dp @ dp
    qb = 2 * wp @ dp
    qc = np.sum(wp * wp, axis=1) - radius_m**2
    disc = qb * qb - 4 * qa * qc
    t = np.where(disc >= 0, (-qb - np.sqrt(np.maximum(disc, 0))) / (2 * qa), np.nan)
    hit = o + t[:, None] * d
    along = (hit - tip_m) @ a
    t = np.where(along <= 0, t, np.nan)
    depth_vox = (t.reshape(nx, ny)) / dz
    k = np.arange(nz)
    vol = rng.rayleigh(noise_level, size=shape)
    with np.errstate(invalid="ignore"):
        prof = peak * np.exp(-0.5 * ((k[None, None, :] - depth_vox[..., None]) / psf_voxels) ** 2)
    vol += np.nan_to_num(prof)
    return np.clip(vol, 0, 255).astype(np.uint8)


def render_eye_volume(
    eye, shape: tuple[int, int, int], voxel_size_m: tuple[float, float, float],
    origin_m: tuple[float, float, float], rng: np.random.Generator,
    noise_level: float = 6.0, cornea_peak: float = 60.0, capsule_peak: float = 200.0,
    iris_peak: float = 60.0, psf_sigma_m: float = 4.0e-6,
) -> NDArray[np.uint8]:
    """A V-scan of ``eye`` (an ``EyeModel``) drawn from its own ray tracer:
    a Gaussian peak per cornea interface, a decaying scattering layer for the
    iris and the (opaque) capsule, each at depth = optical path length from
    the top of the window along the refracted beam; Rayleigh background."""
    from capsule_actors.drivers.sim.eye import (
        SURFACE_CAPSULE,
        SURFACE_CORNEA_INNER,
        SURFACE_CORNEA_OUTER,
        SURFACE_IRIS,
    )
    from capsule_actors.drivers.sim.optics import layer_profile, peak_profile

    nx, ny, nz = shape
    dx, dy, dz = voxel_size_m
    x = origin_m[0] + dx * np.arange(nx)
    y = origin_m[1] + dy * np.arange(ny)
    xx, yy = np.meshgrid(x, y, indexing="ij")
    o = np.stack([xx.ravel(), yy.ravel(), np.full(nx * ny, origin_m[2])], axis=1)
    d = np.tile([0.0, 0.0, 1.0], (o.shape[0], 1))
    tr = eye.trace(o, d, start_index=1.0, max_events=6)
    vol = rng.rayleigh(noise_level, size=(nx * ny, nz))
    for ev in range(tr.kind.shape[1]):
        kind = tr.kind[:, ev]
        opl = tr.optical_path_m[:, ev]
        for code, amp, decay in ((SURFACE_CORNEA_OUTER, cornea_peak, 0.0),
                                 (SURFACE_CORNEA_INNER, cornea_peak, 0.0),
                                 (SURFACE_CAPSULE, capsule_peak, 150e-6),
                                 (SURFACE_IRIS, iris_peak, 40e-6)):
            rows = np.nonzero(kind == code)[0]
            if rows.size == 0:
                continue
            # Evaluate each profile only in a window around its surface.
            k0 = np.floor(opl[rows] / dz).astype(np.int64) - 12
            width = 25 + int(8 * decay / dz)
            ks = k0[:, None] + np.arange(width)[None, :]
            inside = (ks >= 0) & (ks < nz)
            zs = ks * dz
            if decay == 0.0:
                prof = peak_profile(zs, opl[rows][:, None], np.array(psf_sigma_m))
            else:
                prof = layer_profile(zs, opl[rows][:, None], np.array(psf_sigma_m),
                                     np.array(decay), np.array(1.0))
            rr = np.broadcast_to(rows[:, None], ks.shape)
            np.add.at(vol, (rr[inside], ks[inside]), amp * prof[inside])
    return np.clip(vol, 0, 255).astype(np.uint8).reshape(nx, ny, nz)
