"""Shared ray-optics helpers for the forward OCT models.

Pure numpy/scipy, vectorised over rays. Directions are ``(N, 3)`` unit
vectors, points ``(N, 3)`` in metres, distances along a ray in metres.

These are the *forward* pieces (what light does): vector Snell refraction
(paper Eq. 2), unpolarised Fresnel reflectance, ray intersections with the
primitive surfaces of the simulated eye, and the axial intensity profiles an
OCT A-line shows for a thin interface and for a scattering layer. The
*correction* of distorted volumes lives in :mod:`capsule_actors.imaging.refraction`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import log_ndtr, ndtr

# FWHM of a Gaussian = 2 sqrt(2 ln 2) sigma.
FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))
# -6 dB (intensity) at the roll-off depth: factor 10**(-0.6) = 0.251.
ROLLOFF_DB_AT_ROLLOFF_DEPTH = 6.0


def _as_rays(arr: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(arr, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values")
    return a


def normalize(vectors: ArrayLike) -> NDArray[np.float64]:
    """Unit vectors along ``vectors`` (..., 3); raises on a zero vector."""
    v = np.asarray(vectors, dtype=np.float64)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(norm == 0) or not np.all(np.isfinite(norm)):
        raise ValueError("vectors: expected finite non-zero vectors")
    return v / norm


def refract(
    directions: ArrayLike, normals: ArrayLike, n1: ArrayLike, n2: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Refract rays at an interface with the vector form of Snell's law.

    ``n1 sin(phi) = n2 sin(phi')`` (paper Eq. 2), written for vectors so it
    works in 3-D without angles: with ``eta = n1 / n2``, ``c = -N . D`` (N
    turned to face the incoming ray) and ``k = 1 - eta^2 (1 - c^2)``, the
    transmitted direction is ``eta D + (eta c - sqrt(k)) N``.

    Parameters
    ----------
    directions : (N, 3) float
        Unit propagation directions of the incoming rays.
    normals : (N, 3) float
        Unit surface normals at the hit points (either orientation).
    n1, n2 : float or (N,) float
        Refractive indices before and after the interface.

    Returns
    -------
    out : (N, 3) float64
        Unit transmitted directions; NaN where total internal reflection.
    tir : (N,) bool
        True where the ray is totally internally reflected.
    """
    d = _as_rays(directions, "directions")
    n = _as_rays(normals, "normals")
    if d.shape != n.shape:
        raise ValueError(f"normals: expected shape {d.shape}, got {n.shape}")
    i1 = np.broadcast_to(np.asarray(n1, dtype=np.float64), d.shape[:1])
    i2 = np.broadcast_to(np.asarray(n2, dtype=np.float64), d.shape[:1])
    if not (np.all(i1 >= 1.0) and np.all(i2 >= 1.0)):
        raise ValueError("n1, n2: refractive indices must be >= 1")
    cos_i = -np.sum(n * d, axis=1)
    facing = np.where(cos_i < 0.0, -1.0, 1.0)
    n = n * facing[:, None]
    cos_i = cos_i * facing
    eta = i1 / i2
    k = 1.0 - eta * eta * (1.0 - cos_i * cos_i)
    tir = k < 0.0
    root = np.sqrt(np.where(tir, 0.0, k))
    out = eta[:, None] * d + (eta * cos_i - root)[:, None] * n
    out = out / np.linalg.norm(out, axis=1, keepdims=True)
    out[tir] = np.nan
    return out, tir


def nan_to(values: NDArray[np.float64], fill: float = 0.0) -> NDArray[np.float64]:
    """``values`` with NaN replaced by ``fill``: :func:`numpy.nan_to_num` for arrays
    that hold no infinities (ray distances, cosines, indices here), bit for bit,
    at a quarter of its cost on the one-ray arrays of an A-scan trace."""
    return np.where(np.isnan(values), fill, values)


def fresnel_reflectance(cos_incidence: ArrayLike, n1: ArrayLike, n2: ArrayLike) -> NDArray:
    """Unpolarised Fresnel power reflectance ``(Rs + Rp) / 2``.

    Parameters
    ----------
    cos_incidence : array of float
        ``|cos|`` of the angle between the ray and the surface normal.
    n1, n2 : float or array
        Indices on the incident and transmitted sides.

    Returns
    -------
    R : float64 array in [0, 1]; 1 under total internal reflection.
    """
    c1 = np.clip(np.abs(np.asarray(cos_incidence, dtype=np.float64)), 0.0, 1.0)
    a = np.asarray(n1, dtype=np.float64)
    b = np.asarray(n2, dtype=np.float64)
    sin2_t = (a / b) ** 2 * (1.0 - c1 * c1)
    tir = sin2_t >= 1.0
    c2 = np.sqrt(np.clip(1.0 - sin2_t, 0.0, 1.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        rs = ((a * c1 - b * c2) / (a * c1 + b * c2)) ** 2
        rp = ((a * c2 - b * c1) / (a * c2 + b * c1)) ** 2
    r = 0.5 * (rs + rp)
    return np.where(tir, 1.0, nan_to(r, 1.0))  # r: finite or NaN (0/0 at grazing)


def sphere_intersect(
    origins_m: NDArray[np.float64],
    directions: NDArray[np.float64],
    center_m: NDArray[np.float64],
    radius_m: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Distances to the two crossings of unit-direction rays with a sphere (NaN if missed)."""
    oc = origins_m - center_m
    b = np.sum(oc * directions, axis=1)
    c = np.sum(oc * oc, axis=1) - radius_m * radius_m
    disc = b * b - c
    root = np.sqrt(np.where(disc >= 0.0, disc, np.nan))
    return -b - root, -b + root


def plane_intersect(
    origins_m: NDArray[np.float64],
    directions: NDArray[np.float64],
    point_m: NDArray[np.float64],
    normal: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Distance along each ray to a plane (NaN for rays parallel to it)."""
    den = directions @ normal
    num = (point_m - origins_m) @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = num / den
    return np.where(np.abs(den) > 1e-15, t, np.nan)


def cylinder_intersect(
    origins_m: NDArray[np.float64],
    directions: NDArray[np.float64],
    axis_point_m: NDArray[np.float64],
    axis: NDArray[np.float64],
    radius_m: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Distances to the two crossings with an infinite circular cylinder (NaN if missed)."""
    oc = origins_m - axis_point_m
    d_perp = directions - np.outer(directions @ axis, axis)
    o_perp = oc - np.outer(oc @ axis, axis)
    a = np.sum(d_perp * d_perp, axis=1)
    b = np.sum(o_perp * d_perp, axis=1)
    c = np.sum(o_perp * o_perp, axis=1) - radius_m * radius_m
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        root = np.sqrt(np.where((disc >= 0.0) & (a > 1e-15), disc, np.nan))
        return (-b - root) / a, (-b + root) / a


def rolloff_factor(optical_depth_m: ArrayLike, rolloff_m: float) -> NDArray[np.float64]:
    """SD-OCT sensitivity roll-off (intensity factor), Gaussian in depth.

    ``10 ** (-0.6 (z / rolloff_m)^2)``: 1 at zero delay, -6 dB at ``rolloff_m``
    (finite spectrometer resolution; paper Sec. II-B engine, Telesto 1060LR).
    """
    if not (np.isfinite(rolloff_m) and rolloff_m > 0):
        raise ValueError(f"rolloff_m: expected > 0, got {rolloff_m}")
    z = np.asarray(optical_depth_m, dtype=np.float64) / rolloff_m
    return np.power(10.0, -ROLLOFF_DB_AT_ROLLOFF_DEPTH / 10.0 * z * z)


def layer_profile(
    depth_m: NDArray[np.float64],
    edge_m: NDArray[np.float64],
    sigma_m: NDArray[np.float64],
    decay_length_m: NDArray[np.float64],
    thickness_m: NDArray[np.float64],
    fast: bool = False,
) -> NDArray[np.float64]:
    """Mean OCT intensity of a scattering layer seen along a line (unit peak scale).

    A layer that starts at optical depth ``edge_m`` and whose backscatter
    decays as ``exp(-(z - edge) / decay_length)`` (round-trip attenuation in
    optical path), ending ``thickness_m`` (optical) later, convolved with the
    Gaussian axial PSF of standard deviation ``sigma_m``. The convolution of a
    step times an exponential with a Gaussian is closed form
    (exponentially-modified Gaussian), so the edge position is continuous, not
    snapped to a grid:

    ``f(u) = exp(-a u + a^2 s^2 / 2) Phi(u / s - a s)``, ``a = 1/decay``,
    profile ``= f(z - edge) - exp(-a T) f(z - edge - T)``.

    All arguments broadcast; the result has their common dtype. ``fast``
    evaluates ``Phi`` directly instead of in log space (fine in float32 for
    windows that start a few sigma before the edge).
    """
    a = 1.0 / decay_length_m
    s = sigma_m

    def emg(u: NDArray[np.float64]) -> NDArray[np.float64]:
        arg = u / s - a * s
        expo = -a * u + 0.5 * (a * s) ** 2
        if fast:
            # Phi directly; the exponent is clipped (never reached inside windows
            # that start a few sigma before the edge).
            return np.exp(np.minimum(expo, 80.0)) * ndtr(arg)
        return np.exp(expo + log_ndtr(arg))

    u = depth_m - edge_m
    far = np.exp(-a * thickness_m)
    if np.all(far < 1e-12):  # layer ends far below: its end is invisible
        return np.maximum(emg(u), 0.0)
    return np.maximum(emg(u) - far * emg(u - thickness_m), 0.0)


def peak_profile(
    depth_m: NDArray[np.float64], center_m: NDArray[np.float64], sigma_m: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Intensity PSF of a thin specular interface: a unit-peak Gaussian in depth."""
    u = (depth_m - center_m) / sigma_m
    return np.exp(-0.5 * u * u)
