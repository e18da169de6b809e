"""The simulated eye: the true scene both OCTs look at, in the OCT frame.

Anatomy follows the paper's phantom (Sec. II-C): an acrylic cornea (two
spherical surfaces), an opaque polypropylene iris, and a white polypropylene
capsular bag machined as an ellipsoid of 8 mm equatorial diameter and 5.5 mm
thickness, open anteriorly (capsulorhexis). The pig eye (Sec. VI) uses the same
layout with tissue indices, a lens-shaped bag (``capsule_shape = "lens"``) and
a thin, transparent capsule carrying a residual-lens layer.

Eye frame
---------
Origin at the cornea front apex, ``+z`` along the eye axis into the eye. At
zero rotation it is parallel to the OCT frame ``{o}`` (``+z`` = OCT beam).
``oct_from_eye`` places the eye: ``p_o = R p_e + eye_position_m``.

Surfaces (eye frame)
--------------------
* cornea outer sphere, radius ``cornea_outer_radius_m``, apex at ``z = 0``;
* cornea inner sphere, radius ``cornea_inner_radius_m``, apex at
  ``z = cornea_thickness_m``;
* both cornea surfaces end at the limbus (``limbus_diameter_m``);
* iris: an opaque annular slab, front face at ``z = cornea_thickness_m +
  anterior_chamber_depth_m``, ``iris_thickness_m`` thick, from the pupil to
  the limbus;
* capsule (``capsule_shape``): ``"ellipsoid"``, the ellipsoid ``(D/2, D/2,
  T/2)`` centred at ``z = capsule_equator_depth_m``; or ``"lens"``, a
  :class:`~capsule_actors.drivers.sim.capsule_shape.LensCapsule` (posterior and anterior
  conics joined by a rounded equator of largest radius D/2 in the plane
  ``z = capsule_equator_depth_m``, poles ``T * (1 - anterior_fraction)``
  behind and ``T * anterior_fraction`` in front of it). Modelled where
  ``z >= equator`` (posterior capsule) and, in front of the equator, outside
  the capsulorhexis (the anterior opening the probe enters through);
* residual lens: a layer of ``residual_lens_thickness_m`` on the inner side of
  the capsule (inner surface = the capsule surface shrunk by the thickness).

The truth is :attr:`EyeModel.capsule_surface` (either type: same methods);
:attr:`EyeModel.capsule` is the nominal ellipsoid (exact for the ellipsoid
shape; for the lens the spheroid through its equator and posterior pole).
Hits are analytic for quadrics and planes, bracketed root finding for the
lens, vectorised over rays.
:meth:`EyeModel.trace` follows rays surface to surface with vector Snell
refraction (paper Eq. 2) and accumulates optical path ``sum n_i L_i`` (Eq. 1):
the one tracer both the A-scan and V-scan forward models use.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from capsule_actors.drivers.sim.capsule_shape import LensCapsule
from capsule_actors.drivers.sim.optics import (
    fresnel_reflectance,
    nan_to,
    plane_intersect,
    refract,
    sphere_intersect,
)
from numpy.typing import ArrayLike, NDArray

from capsule_actors.geometry import Ellipsoid, apply_rotation, apply_transform, transform_from_euler
from capsule_actors.media import AIR_INDEX, LENS_INDEX

# Surface codes used in traces; index into SURFACE_NAMES.
SURFACE_NONE = 0
SURFACE_CORNEA_OUTER = 1
SURFACE_CORNEA_INNER = 2
SURFACE_IRIS = 3
SURFACE_RESIDUAL_LENS = 4
SURFACE_CAPSULE = 5
SURFACE_TOOL = 6
SURFACE_NAMES: tuple[str, ...] = (
    "none", "cornea_outer", "cornea_inner", "iris", "residual_lens", "capsule", "tool",
)
# Self-intersection guard after a hit (1 nm, far below any feature size).
_T_MIN_M = 1e-9
MAX_TRACE_EVENTS = 12
EYE_KINDS = ("phantom", "pig")
CAPSULE_SHAPES = ("ellipsoid", "lens")
CapsuleSurface = Ellipsoid | LensCapsule


@dataclass(frozen=True)
class EyeParameters:
    """Anatomy of the eye in its own frame (SI). Defaults: the built-in phantom.

    Dimensions the paper gives: capsule 8 mm x 5.5 mm (Sec. II-C), cornea
    index 1.45 acrylic / 1.38 tissue (Sec. IV-B), lens index 1.40 (Table II).
    The other defaults follow ``capsule_actors/data/phantom.toml`` (chosen
    there to make the geometry consistent). Field names match
    ``scenario.eye``.
    """

    kind: str = "phantom"
    capsule_equatorial_diameter_m: float = 8.0e-3
    capsule_thickness_m: float = 5.5e-3
    capsulorhexis_diameter_m: float = 5.0e-3
    cornea_index: float = 1.45
    cornea_thickness_m: float = 0.8e-3
    cornea_outer_radius_m: float = 7.8e-3
    cornea_inner_radius_m: float = 6.8e-3
    limbus_diameter_m: float = 11.0e-3
    anterior_chamber_depth_m: float = 2.8e-3
    iris_thickness_m: float = 0.4e-3
    capsule_equator_depth_m: float = 6.0e-3
    pupil_diameter_m: float = 6.0e-3
    medium: str = "air"
    medium_index: float = 1.0
    residual_lens_thickness_m: float = 0.0
    residual_lens_index: float = LENS_INDEX
    # The paper's ground truth is imaged with the cornea and iris removed
    # (Sec. IV-B, V-B): :meth:`EyeModel.without`.
    cornea_present: bool = True
    iris_present: bool = True
    # Capsule shape (see the module docstring). The lens parameters are used
    # only when capsule_shape == "lens"; defaults: human-like proportions
    # (docs/scenario.md gives the sources).
    capsule_shape: str = "ellipsoid"
    capsule_anterior_fraction: float = 0.41
    capsule_posterior_radius_m: float = 4.5e-3
    capsule_anterior_radius_m: float = 7.0e-3
    capsule_equator_rounding_m: float = 0.8e-3

    def __post_init__(self) -> None:
        if self.kind not in EYE_KINDS:
            raise ValueError(f"kind: expected one of {EYE_KINDS}, got {self.kind!r}")
        positive = (
            "capsule_equatorial_diameter_m", "capsule_thickness_m", "cornea_thickness_m",
            "cornea_outer_radius_m", "cornea_inner_radius_m", "limbus_diameter_m",
            "anterior_chamber_depth_m", "iris_thickness_m", "capsule_equator_depth_m",
            "pupil_diameter_m",
        )
        for name in positive:
            v = getattr(self, name)
            # Cornea radii may be huge (a flat window); everything else is eye-sized.
            hi = 100.0 if name.startswith("cornea_") and name.endswith("radius_m") else 0.1
            if not (np.isfinite(v) and 0.0 < v < hi):
                raise ValueError(f"{name}: expected a finite length in (0, {hi:g}) m, got {v}")
        for name in ("cornea_index", "medium_index", "residual_lens_index"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 1.0 <= v <= 2.0):
                raise ValueError(f"{name}: expected an index in [1, 2], got {v}")
        t = self.residual_lens_thickness_m
        half_t = 0.5 * self.capsule_thickness_m
        if not (np.isfinite(t) and 0.0 <= t < 0.5 * half_t):
            raise ValueError(f"residual_lens_thickness_m: expected in [0, {0.5 * half_t}), got {t}")
        r_limbus = 0.5 * self.limbus_diameter_m
        if r_limbus >= min(self.cornea_outer_radius_m, self.cornea_inner_radius_m):
            raise ValueError("limbus_diameter_m: the limbus radius must be smaller than both "
                             "cornea radii")
        if self.pupil_diameter_m >= self.limbus_diameter_m:
            raise ValueError("pupil_diameter_m: must be smaller than limbus_diameter_m")
        c = self.capsulorhexis_diameter_m
        if not (np.isfinite(c) and 0.0 <= c < self.capsule_equatorial_diameter_m):
            raise ValueError(f"capsulorhexis_diameter_m: expected in [0, D), got {c}")
        if self.capsule_equator_depth_m <= self.iris_back_depth_m:
            raise ValueError("capsule_equator_depth_m: the equator must lie behind the iris")
        if self.capsule_shape not in CAPSULE_SHAPES:
            raise ValueError(f"capsule_shape: expected one of {CAPSULE_SHAPES}, "
                             f"got {self.capsule_shape!r}")
        f = self.capsule_anterior_fraction
        if not (np.isfinite(f) and 0.1 <= f <= 0.9):
            raise ValueError(f"capsule_anterior_fraction: expected in [0.1, 0.9], got {f}")
        for name in ("capsule_posterior_radius_m", "capsule_anterior_radius_m",
                     "capsule_equator_rounding_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0.0 < v < 0.1):
                raise ValueError(f"{name}: expected a finite length in (0, 0.1) m, got {v}")
        if self.capsule_shape == "lens":
            if t >= self.capsule_equator_rounding_m:
                raise ValueError("residual_lens_thickness_m: must be thinner than "
                                 "capsule_equator_rounding_m for the lens shape")
            self.lens_capsule_local()  # raises ValueError naming the face

    @property
    def capsule_posterior_thickness_m(self) -> float:
        """Equatorial plane to the posterior pole."""
        if self.capsule_shape == "ellipsoid":
            return 0.5 * self.capsule_thickness_m
        return (1.0 - self.capsule_anterior_fraction) * self.capsule_thickness_m

    @property
    def capsule_anterior_thickness_m(self) -> float:
        """Anterior pole to the equatorial plane."""
        return self.capsule_thickness_m - self.capsule_posterior_thickness_m

    def lens_capsule_local(self) -> LensCapsule:
        """The lens-shaped capsule in the eye frame (equator centre on the axis)."""
        try:
            return LensCapsule(
                np.array([0.0, 0.0, self.capsule_equator_depth_m]), np.eye(3),
                0.5 * self.capsule_equatorial_diameter_m, self.capsule_posterior_thickness_m,
                self.capsule_anterior_thickness_m, self.capsule_posterior_radius_m,
                self.capsule_anterior_radius_m, self.capsule_equator_rounding_m)
        except ValueError as exc:
            raise ValueError(f"capsule_{exc}") from None

    @property
    def iris_front_depth_m(self) -> float:
        return self.cornea_thickness_m + self.anterior_chamber_depth_m

    @property
    def iris_back_depth_m(self) -> float:
        return self.iris_front_depth_m + self.iris_thickness_m

    @property
    def capsulorhexis_radius_m(self) -> float:
        return 0.5 * self.capsulorhexis_diameter_m

    @property
    def limbus_radius_m(self) -> float:
        """Lateral extent of the cornea and outer radius of the iris."""
        return 0.5 * self.limbus_diameter_m


@dataclass(frozen=True)
class TissueOptics:
    """Backscatter and attenuation of each tissue (relative, dimensionless).

    ``*_backscatter`` is the mean backscattered intensity of a layer relative
    to the instrument's reference reflector (the one that gives the
    scenario's ``snr_db``); ``*_decay_length_m`` is the optical-path length
    over which the backscattered intensity falls by 1/e (round trip);
    ``*_thickness_m`` is the layer's optical thickness. The paper gives only
    the materials (white / black polypropylene, acrylic); these numbers are
    modelling assumptions chosen so the relative brightness matches the
    paper's description (bright capsule, dark shadowing iris, faint cornea).
    """

    capsule_backscatter: float = 0.5
    capsule_decay_length_m: float = 100e-6
    capsule_thickness_m: float = 600e-6
    capsule_opaque: bool = True
    iris_backscatter: float = 0.02
    iris_decay_length_m: float = 40e-6
    cornea_diffuse_backscatter: float = 5e-3
    cornea_bulk_backscatter: float = 0.0
    cornea_decay_length_m: float = 1e-3
    residual_lens_backscatter: float = 0.02
    residual_lens_decay_length_m: float = 400e-6
    # Index behind an opaque surface, for its mirror (Fresnel) reflection:
    # polypropylene ~1.49 (phantom iris and bag).
    opaque_surface_index: float = 1.49
    # Metal tool (stainless tube): diffuse (rough) and mirror reflectance.
    tool_backscatter: float = 0.2
    tool_reflectance: float = 0.6

    @classmethod
    def for_kind(cls, kind: str) -> TissueOptics:
        if kind == "phantom":
            return cls()
        if kind == "pig":
            # Thin transparent capsule (~20 um) behind residual lens; scattering stroma.
            return cls(capsule_backscatter=0.1, capsule_decay_length_m=30e-6,
                       capsule_thickness_m=28e-6, capsule_opaque=False,
                       iris_backscatter=0.1, iris_decay_length_m=60e-6,
                       cornea_diffuse_backscatter=2e-3, cornea_bulk_backscatter=2e-3,
                       cornea_decay_length_m=1.5e-3)
        raise ValueError(f"kind: expected one of {EYE_KINDS}, got {kind!r}")


class Occluder(Protocol):
    """Anything else in the scene a ray can hit (e.g. the tool): opaque."""

    def intersect(
        self, origins_m: NDArray[np.float64], directions: NDArray[np.float64], t_min_m: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """First hit distance beyond ``t_min_m`` (NaN if none) and the unit normal there."""
        ...


@dataclass(frozen=True, eq=False)  # holds arrays: compare by identity
class RayTrace:
    """Result of :meth:`EyeModel.trace`: per ray, per event (surface crossing).

    Arrays are ``(N, E)`` (or ``(N, E, 3)``); unused events have
    ``kind == SURFACE_NONE`` and NaN geometry. ``optical_path_m`` and
    ``path_m`` are cumulative from the ray origin to the hit;
    ``transmission`` is the one-way power transmission (Fresnel losses)
    accumulated *before* the hit; ``n_before``/``n_after`` the indices either
    side (``n_after`` is NaN for an opaque surface, which ends the ray).
    """

    origins_m: NDArray[np.float64]
    directions: NDArray[np.float64]
    point_m: NDArray[np.float64]
    normal: NDArray[np.float64]
    kind: NDArray[np.int8]
    cos_incidence: NDArray[np.float64]
    n_before: NDArray[np.float64]
    n_after: NDArray[np.float64]
    path_m: NDArray[np.float64]
    optical_path_m: NDArray[np.float64]
    transmission: NDArray[np.float64]
    direction_before: NDArray[np.float64]

    def first(self, kind: int) -> NDArray[np.int64]:
        """Event index of the first hit of ``kind`` on each ray (-1 if none)."""
        m = self.kind == kind
        return np.where(m.any(axis=1), np.argmax(m, axis=1), -1)


def _vec3(value: ArrayLike, name: str) -> NDArray[np.float64]:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: expected a finite (3,) vector, got {value!r}")
    return v


@dataclass(frozen=True, eq=False)  # holds arrays: compare by identity
class EyeModel:
    """The true scene in the OCT frame: construct with :meth:`from_parameters`.

    Attributes set at construction: ``parameters`` (anatomy, eye frame),
    ``oct_from_eye`` (4x4), ``tissue`` (optics). Derived, OCT frame:
    ``capsule_surface`` (the true capsule: :class:`Ellipsoid` or
    :class:`~capsule_actors.drivers.sim.capsule_shape.LensCapsule`; use it for every
    truth evaluation), ``capsule`` (the nominal :class:`Ellipsoid`: the
    truth itself for the ellipsoid shape, for the lens the spheroid with the
    same equator and posterior pole), ``cornea_outer_center_m``,
    ``cornea_inner_center_m``, ``iris_center_m`` (front face on the axis),
    ``axis`` (unit eye axis, into the eye).
    """

    parameters: EyeParameters
    oct_from_eye: NDArray[np.float64]
    tissue: TissueOptics
    capsule: Ellipsoid = field(init=False)
    capsule_surface: CapsuleSurface = field(init=False)
    residual_lens_surface: CapsuleSurface | None = field(init=False)
    _capsule_eye: CapsuleSurface = field(init=False, repr=False)
    _residual_eye: CapsuleSurface | None = field(init=False, repr=False)
    cornea_outer_center_m: NDArray[np.float64] = field(init=False)
    cornea_inner_center_m: NDArray[np.float64] = field(init=False)
    iris_center_m: NDArray[np.float64] = field(init=False)
    axis: NDArray[np.float64] = field(init=False)

    def __post_init__(self) -> None:
        t = np.asarray(self.oct_from_eye, dtype=np.float64)
        if t.shape != (4, 4) or not np.all(np.isfinite(t)):
            raise ValueError("oct_from_eye: expected a finite 4x4 transform")
        rot = t[:3, :3]
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-9):
            raise ValueError("oct_from_eye: rotation part is not orthonormal")
        p = self.parameters
        object.__setattr__(self, "oct_from_eye", t)
        centre = apply_transform(t, [0.0, 0.0, p.capsule_equator_depth_m])
        half_d = 0.5 * p.capsule_equatorial_diameter_m
        radii = np.array([half_d, half_d, p.capsule_posterior_thickness_m])
        object.__setattr__(self, "capsule", Ellipsoid(centre, radii, rot))
        centre_eye = np.array([0.0, 0.0, p.capsule_equator_depth_m])
        cap_eye: CapsuleSurface
        if p.capsule_shape == "ellipsoid":
            cap_eye = Ellipsoid(centre_eye, radii)
            cap = self.capsule
        else:
            cap_eye = p.lens_capsule_local()
            cap = cap_eye.placed(centre, rot)
        object.__setattr__(self, "capsule_surface", cap)
        object.__setattr__(self, "_capsule_eye", cap_eye)
        rl, rl_eye = None, None
        if p.residual_lens_thickness_m > 0:
            t_rl = p.residual_lens_thickness_m
            if isinstance(cap, Ellipsoid):
                rl = Ellipsoid(centre, radii - t_rl, rot)
                rl_eye = Ellipsoid(centre_eye, radii - t_rl)
            else:
                assert isinstance(cap_eye, LensCapsule)
                rl_eye = cap_eye.shrunk(t_rl)
                rl = rl_eye.placed(centre, rot)
        object.__setattr__(self, "residual_lens_surface", rl)
        object.__setattr__(self, "_residual_eye", rl_eye)
        object.__setattr__(self, "cornea_outer_center_m",
                           apply_transform(t, [0.0, 0.0, p.cornea_outer_radius_m]))
        object.__setattr__(self, "cornea_inner_center_m", apply_transform(
            t, [0.0, 0.0, p.cornea_thickness_m + p.cornea_inner_radius_m]))
        object.__setattr__(self, "iris_center_m",
                           apply_transform(t, [0.0, 0.0, p.iris_front_depth_m]))
        object.__setattr__(self, "axis", rot[:, 2].copy())

    # ------------------------------------------------------------ construction

    @classmethod
    def from_parameters(
        cls,
        parameters: EyeParameters | None = None,
        eye_position_m: ArrayLike = (0.0, 0.0, 0.0),
        eye_rotation_rad: ArrayLike = (0.0, 0.0, 0.0),
        tissue: TissueOptics | None = None,
    ) -> EyeModel:
        """Place an eye (anatomy ``parameters``) with its cornea apex at ``eye_position_m``.

        ``eye_rotation_rad`` is the extrinsic x-y-z Euler rotation of the eye
        frame in the OCT frame. ``tissue`` defaults to the kind's optics.
        """
        params = EyeParameters() if parameters is None else parameters
        pos = _vec3(eye_position_m, "eye_position_m")
        rot = _vec3(eye_rotation_rad, "eye_rotation_rad")
        optics = TissueOptics.for_kind(params.kind) if tissue is None else tissue
        return cls(params, transform_from_euler(rot, pos), optics)

    @classmethod
    def from_scenario(cls, scenario: Any) -> EyeModel:
        """Build the true eye from ``scenario.eye`` (``capsule_actors.drivers.sim.scenario``)."""
        e = scenario.eye
        params = EyeParameters(
            kind=str(e.kind),
            capsule_equatorial_diameter_m=float(e.capsule_equatorial_diameter_m),
            capsule_thickness_m=float(e.capsule_thickness_m),
            capsulorhexis_diameter_m=float(e.capsulorhexis_diameter_m),
            cornea_index=float(e.cornea_index),
            cornea_thickness_m=float(e.cornea_thickness_m),
            cornea_outer_radius_m=float(e.cornea_outer_radius_m),
            cornea_inner_radius_m=float(e.cornea_inner_radius_m),
            limbus_diameter_m=float(e.limbus_diameter_m),
            anterior_chamber_depth_m=float(e.anterior_chamber_depth_m),
            iris_thickness_m=float(e.iris_thickness_m),
            capsule_equator_depth_m=float(e.capsule_equator_depth_m),
            pupil_diameter_m=float(e.pupil_diameter_m),
            medium=str(e.medium),
            medium_index=float(e.medium_index),
            residual_lens_thickness_m=float(e.residual_lens_thickness_m),
            residual_lens_index=float(e.residual_lens_index),
            capsule_shape=str(getattr(e, "capsule_shape", "ellipsoid")),
            capsule_anterior_fraction=float(getattr(e, "capsule_anterior_fraction", 0.41)),
            capsule_posterior_radius_m=float(getattr(e, "capsule_posterior_radius_m", 4.5e-3)),
            capsule_anterior_radius_m=float(getattr(e, "capsule_anterior_radius_m", 7.0e-3)),
            capsule_equator_rounding_m=float(getattr(e, "capsule_equator_rounding_m", 0.8e-3)),
        )
        return cls.from_parameters(params, e.eye_position_m, e.eye_rotation_rad)

    def translated(self, offset_m: ArrayLike) -> EyeModel:
        """The same eye moved rigidly by ``offset_m`` (3,) in the OCT frame."""
        off = _vec3(offset_m, "offset_m")
        t = self.oct_from_eye.copy()
        t[:3, 3] += off
        return replace(self, oct_from_eye=t)

    def without(self, cornea: bool = True, iris: bool = True, medium: bool = True) -> EyeModel:
        """The eye with parts removed, as for the paper's ground-truth V-scans.

        ``cornea``/``iris``: drop those surfaces; ``medium``: drain the
        chamber and the bag (air). Sec. IV-B: "acquired when the cornea was
        removed with no medium present"; Sec. V-B: cornea and iris removed.
        """
        p = replace(self.parameters, cornea_present=self.parameters.cornea_present and not cornea,
                    iris_present=self.parameters.iris_present and not iris)
        if medium:
            p = replace(p, medium="air", medium_index=AIR_INDEX)
        return replace(self, parameters=p)

    def with_medium(self, medium: str, medium_index: float) -> EyeModel:
        """The same eye with another fluid in the chamber and the bag."""
        return replace(self, parameters=replace(self.parameters, medium=medium,
                                                medium_index=float(medium_index)))

    # ------------------------------------------------------------ properties

    @property
    def medium_index(self) -> float:
        return self.parameters.medium_index

    @property
    def cornea_index(self) -> float:
        return self.parameters.cornea_index

    @property
    def cornea_outer_radius_m(self) -> float:
        return self.parameters.cornea_outer_radius_m

    @property
    def cornea_inner_radius_m(self) -> float:
        return self.parameters.cornea_inner_radius_m

    @property
    def apex_m(self) -> NDArray[np.float64]:
        """Cornea front apex in the OCT frame (= ``eye_position_m``)."""
        return self.oct_from_eye[:3, 3].copy()

    @property
    def pupil_center_m(self) -> NDArray[np.float64]:
        """Centre of the pupil (iris front face, on the eye axis), OCT frame."""
        return self.iris_center_m.copy()

    @property
    def pupil_radius_m(self) -> float:
        return 0.5 * self.parameters.pupil_diameter_m

    @property
    def iris_outer_radius_m(self) -> float:
        return self.parameters.limbus_radius_m

    @property
    def equator_center_m(self) -> NDArray[np.float64]:
        return self.capsule.center_m.copy()

    # ------------------------------------------------------------ frames

    def _to_eye(self, points_m: NDArray[np.float64]) -> NDArray[np.float64]:
        r = self.oct_from_eye[:3, :3]
        return (points_m - self.oct_from_eye[:3, 3]) @ r

    def _dir_to_eye(self, directions: NDArray[np.float64]) -> NDArray[np.float64]:
        return directions @ self.oct_from_eye[:3, :3]

    def _dir_to_oct(self, directions: NDArray[np.float64]) -> NDArray[np.float64]:
        return apply_rotation(self.oct_from_eye, directions)

    # ------------------------------------------------------------ ground truth

    def capsule_mask_eye(self, points_eye_m: NDArray[np.float64]) -> NDArray[np.bool_]:
        """True where an eye-frame point on the capsule ellipsoid belongs to the model."""
        p = self.parameters
        z = points_eye_m[..., 2]
        rho = np.hypot(points_eye_m[..., 0], points_eye_m[..., 1])
        posterior = z >= p.capsule_equator_depth_m
        # Open anteriorly inside the capsulorhexis (the probe enters through it).
        return posterior | (rho >= p.capsulorhexis_radius_m)

    def posterior_capsule_points(self, spacing_m: float) -> NDArray[np.float64]:
        """Dense ground-truth points (N, 3), OCT frame, on the modelled capsule.

        The posterior capsule plus the equatorial band up to the iris, sampled
        on rings of constant polar angle about the posterior pole, about
        ``spacing_m`` apart along and across the meridians.
        """
        if not (np.isfinite(spacing_m) and 1e-6 <= spacing_m <= 1e-3):
            raise ValueError(f"spacing_m: expected in [1e-6, 1e-3] m, got {spacing_m}")
        p = self.parameters
        if isinstance(self._capsule_eye, LensCapsule):
            return self._lens_capsule_points(self._capsule_eye, spacing_m)
        a = 0.5 * p.capsule_equatorial_diameter_m
        c = 0.5 * p.capsule_thickness_m
        # Polar angle from the posterior pole; the band ends at the iris back face.
        cos_end = np.clip((p.iris_back_depth_m - p.capsule_equator_depth_m) / c, -1.0, 1.0)
        theta_end = float(np.arccos(cos_end))  # measured from +z (posterior pole)
        fine = np.linspace(0.0, theta_end, 20001)
        ds = np.hypot(a * np.cos(fine), c * np.sin(fine))
        arc = np.concatenate([[0.0], np.cumsum(0.5 * (ds[1:] + ds[:-1]) * np.diff(fine))])
        rings = np.interp(np.arange(0.0, arc[-1], spacing_m), arc, fine)
        n_phi = np.maximum(1, np.round(2 * np.pi * a * np.sin(rings) / spacing_m)).astype(np.int64)
        theta = np.repeat(rings, n_phi)
        ring_start = np.cumsum(n_phi) - n_phi
        k = np.arange(theta.size) - np.repeat(ring_start, n_phi)
        phi = 2 * np.pi * k / np.repeat(n_phi, n_phi)
        local = np.stack([a * np.sin(theta) * np.cos(phi), a * np.sin(theta) * np.sin(phi),
                          c * np.cos(theta)], axis=1)
        eye_pts = local + np.array([0.0, 0.0, p.capsule_equator_depth_m])
        eye_pts = eye_pts[self.capsule_mask_eye(eye_pts)]
        return apply_transform(self.oct_from_eye, eye_pts)

    def _lens_capsule_points(self, lens: LensCapsule, spacing_m: float) -> NDArray[np.float64]:
        """:meth:`posterior_capsule_points` for the lens shape: rings along the meridian."""
        p = self.parameters
        rho, z = lens.meridian()  # posterior pole -> anterior pole, z falls monotonically
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(rho), np.diff(z)))])
        z_end = p.iris_back_depth_m - p.capsule_equator_depth_m  # local z of the iris back
        arc_end = float(np.interp(-z_end, -z, arc)) if z_end > z[-1] else float(arc[-1])
        s = np.arange(0.0, arc_end, spacing_m)
        ring_rho, ring_z = np.interp(s, arc, rho), np.interp(s, arc, z)
        n_phi = np.maximum(1, np.round(2 * np.pi * ring_rho / spacing_m)).astype(np.int64)
        r = np.repeat(ring_rho, n_phi)
        ring_start = np.cumsum(n_phi) - n_phi
        k = np.arange(r.size) - np.repeat(ring_start, n_phi)
        phi = 2 * np.pi * k / np.repeat(n_phi, n_phi)
        eye_pts = np.stack([r * np.cos(phi), r * np.sin(phi),
                            np.repeat(ring_z, n_phi) + p.capsule_equator_depth_m], axis=1)
        eye_pts = eye_pts[self.capsule_mask_eye(eye_pts)]
        return apply_transform(self.oct_from_eye, eye_pts)

    def index_at(self, points_m: ArrayLike) -> NDArray[np.float64]:
        """Refractive index of the material at OCT-frame points (N, 3)."""
        pts = np.asarray(points_m, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise ValueError(f"points_m: expected finite (N, 3), got {pts.shape}")
        p = self.parameters
        e = self._to_eye(pts)
        rho = np.hypot(e[:, 0], e[:, 1])
        d_out = np.linalg.norm(e - [0.0, 0.0, p.cornea_outer_radius_m], axis=1)
        d_in = np.linalg.norm(e - [0.0, 0.0, p.cornea_thickness_m + p.cornea_inner_radius_m],
                              axis=1)
        front = e[:, 2] < p.iris_front_depth_m
        air = front & (d_out > p.cornea_outer_radius_m)
        cornea = front & ~air & (d_in > p.cornea_inner_radius_m) & (
            rho <= p.limbus_radius_m)
        out = np.full(pts.shape[0], p.medium_index)
        out[air | (front & (rho > p.limbus_radius_m) & ~cornea)] = AIR_INDEX
        out[cornea] = p.cornea_index if p.cornea_present else p.medium_index
        if self.residual_lens_surface is not None:
            inside_bag = self.capsule_surface.implicit(pts) < 0
            in_layer = inside_bag & (self.residual_lens_surface.implicit(pts) > 0)
            out[in_layer & self.capsule_mask_eye(e)] = p.residual_lens_index
        return out

    # ------------------------------------------------------------ ray hits

    def _sphere_cap_hit(
        self, o: NDArray, d: NDArray, apex_z: float, radius: float, t_min: float
    ) -> NDArray:
        """Distance to the front cap of a cornea sphere (eye frame), NaN if missed."""
        p = self.parameters
        centre = np.array([0.0, 0.0, apex_z + radius])
        t0, t1 = sphere_intersect(o, d, centre, radius)
        best = np.full(o.shape[0], np.nan)
        for t in (t1, t0):  # t0 last so it wins when both valid
            pt = o + nan_to(t)[:, None] * d
            rho = np.hypot(pt[:, 0], pt[:, 1])
            ok = (t > t_min) & (pt[:, 2] < centre[2]) & (rho <= p.limbus_radius_m)
            best = np.where(ok, t, best)
        return best

    def _iris_hit(self, o: NDArray, d: NDArray, t_min: float) -> NDArray:
        """Distance to the iris slab (faces and pupil-margin wall), NaN if missed."""
        p = self.parameters
        r_p = 0.5 * p.pupil_diameter_m
        r_out = p.limbus_radius_m
        z_f, z_b = p.iris_front_depth_m, p.iris_back_depth_m
        ez = np.array([0.0, 0.0, 1.0])
        best = np.full(o.shape[0], np.inf)
        for z_plane in (z_f, z_b):
            t = plane_intersect(o, d, np.array([0.0, 0.0, z_plane]), ez)
            pt = o + nan_to(t)[:, None] * d
            rho = np.hypot(pt[:, 0], pt[:, 1])
            best = np.where((t > t_min) & (rho >= r_p) & (rho <= r_out) & (t < best), t, best)
        # Pupil margin: the cylinder rho = r_p between the faces.
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
        c = o[:, 0] ** 2 + o[:, 1] ** 2 - r_p * r_p
        disc = b * b - a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            root = np.sqrt(np.where((disc >= 0) & (a > 1e-15), disc, np.nan))
            for t in ((-b - root) / a, (-b + root) / a):
                z = o[:, 2] + nan_to(t) * d[:, 2]
                ok = (t > t_min) & (z >= z_f) & (z <= z_b) & (t < best)
                best = np.where(ok, t, best)
        return np.where(np.isinf(best), np.nan, best)

    def _capsule_hit(self, o: NDArray, d: NDArray, surface: CapsuleSurface,
                     t_min: float) -> NDArray:
        """Distance to the modelled part of an eye-frame capsule surface, NaN if missed."""
        t0, t1 = surface.ray_intersect(o, d)
        best = np.full(o.shape[0], np.nan)
        for t in (t1, t0):
            pt = o + nan_to(t)[:, None] * d
            ok = (t > t_min) & self.capsule_mask_eye(pt)
            best = np.where(ok, t, best)
        return best

    def _surface_distances(self, o: NDArray, d: NDArray, t_min: float) -> NDArray:
        """Eye-frame rays: distances ``(5, N)`` to surface codes 1..5 (NaN: missed)."""
        p = self.parameters
        nan = np.full(o.shape[0], np.nan)
        rl = (self._capsule_hit(o, d, self._residual_eye, t_min)
              if self._residual_eye is not None else nan)
        return np.stack([
            self._sphere_cap_hit(o, d, 0.0, p.cornea_outer_radius_m, t_min)
            if p.cornea_present else nan,
            self._sphere_cap_hit(o, d, p.cornea_thickness_m, p.cornea_inner_radius_m, t_min)
            if p.cornea_present else nan,
            self._iris_hit(o, d, t_min) if p.iris_present else nan,
            rl,
            self._capsule_hit(o, d, self._capsule_eye, t_min),
        ])

    def _normals_eye(self, code: NDArray, pt: NDArray) -> NDArray:
        """Outward unit normals (eye frame) of surface ``code`` at eye-frame points ``pt``."""
        p = self.parameters
        out = np.full(pt.shape, np.nan)
        for c, apex, radius in ((SURFACE_CORNEA_OUTER, 0.0, p.cornea_outer_radius_m),
                                (SURFACE_CORNEA_INNER, p.cornea_thickness_m,
                                 p.cornea_inner_radius_m)):
            m = code == c
            out[m] = (pt[m] - [0.0, 0.0, apex + radius]) / radius
        m = code == SURFACE_IRIS
        if np.any(m):
            q = pt[m]
            rad = np.stack([q[:, 0], q[:, 1], np.zeros(len(q))], axis=1)
            nrm = np.linalg.norm(rad, axis=1, keepdims=True)
            wall = -rad / np.where(nrm > 0, nrm, 1.0)  # margin: towards the axis
            front = np.abs(q[:, 2] - p.iris_front_depth_m) <= 1e-10
            back = np.abs(q[:, 2] - p.iris_back_depth_m) <= 1e-10
            wall[front] = [0.0, 0.0, -1.0]
            wall[back] = [0.0, 0.0, 1.0]
            out[m] = wall
        centre = np.array([0.0, 0.0, p.capsule_equator_depth_m])
        for c, surf in ((SURFACE_RESIDUAL_LENS, self._residual_eye),
                        (SURFACE_CAPSULE, self._capsule_eye)):
            m = code == c
            if surf is None or not np.any(m):
                continue
            if isinstance(surf, Ellipsoid):
                g = (pt[m] - centre) / surf.radii_m**2
                out[m] = g / np.linalg.norm(g, axis=1, keepdims=True)
            else:
                out[m] = surf.normal(pt[m])
        return out

    def surface_hits(
        self, origins_m: NDArray[np.float64], directions: NDArray[np.float64],
        t_min_m: float = _T_MIN_M,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Distances ``(S, N)`` to each eye surface and OCT-frame outward normals ``(S, N, 3)``.

        Row ``s`` is surface code ``s + 1`` (cornea outer, cornea inner, iris,
        residual lens, capsule). NaN where a ray misses that surface.
        """
        o = self._to_eye(np.asarray(origins_m, dtype=np.float64))
        d = self._dir_to_eye(np.asarray(directions, dtype=np.float64))
        t = self._surface_distances(o, d, t_min_m)
        normals = []
        for s in range(t.shape[0]):
            pt = o + nan_to(t[s])[:, None] * d
            n_e = self._normals_eye(np.where(np.isfinite(t[s]), s + 1, SURFACE_NONE), pt)
            normals.append(self._dir_to_oct(n_e))
        return t, np.stack(normals)

    def _index_after(self, code: NDArray, entering: NDArray) -> NDArray[np.float64]:
        """Index on the far side of a surface; NaN for opaque surfaces."""
        p = self.parameters
        lens = p.residual_lens_index if self.residual_lens_surface is not None else p.medium_index
        out = np.full(code.shape, np.nan)
        out = np.where(code == SURFACE_CORNEA_OUTER,
                       np.where(entering, p.cornea_index, AIR_INDEX), out)
        out = np.where(code == SURFACE_CORNEA_INNER,
                       np.where(entering, p.medium_index, p.cornea_index), out)
        out = np.where(code == SURFACE_RESIDUAL_LENS,
                       np.where(entering, p.medium_index, p.residual_lens_index), out)
        if not self.tissue.capsule_opaque:
            out = np.where(code == SURFACE_CAPSULE,
                           np.where(entering, lens, p.medium_index), out)
        return out

    def trace(
        self,
        origins_m: ArrayLike,
        directions: ArrayLike,
        start_index: ArrayLike | None = None,
        max_events: int = 6,
        occluders: Sequence[Occluder] = (),
    ) -> RayTrace:
        """Follow rays through the eye, refracting at every interface (Snell, Eq. 2).

        Parameters
        ----------
        origins_m : (N, 3) float
            Ray starts, OCT frame.
        directions : (N, 3) float
            Directions (normalised here).
        start_index : float or (N,) float, optional
            Index of the material at the origins; default :meth:`index_at`.
        max_events : int
            Surface crossings recorded per ray (1..MAX_TRACE_EVENTS).
        occluders : sequence of :class:`Occluder`
            Extra opaque objects (e.g. the tool).

        Returns
        -------
        RayTrace
            Hits in order along each ray with cumulative optical path
            ``sum n_i L_i`` (Fermat, Eq. 1) and Fresnel transmission.
        """
        o = np.asarray(origins_m, dtype=np.float64)
        d = np.asarray(directions, dtype=np.float64)
        if o.ndim != 2 or o.shape[1] != 3 or not np.all(np.isfinite(o)):
            raise ValueError(f"origins_m: expected finite (N, 3), got {o.shape}")
        if d.shape != o.shape or not np.all(np.isfinite(d)):
            raise ValueError(f"directions: expected finite {o.shape}, got {d.shape}")
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        if np.any(norm == 0):
            raise ValueError("directions: zero vector")
        if not 1 <= max_events <= MAX_TRACE_EVENTS:
            raise ValueError(f"max_events: expected 1..{MAX_TRACE_EVENTS}, got {max_events}")
        d = d / norm
        n_rays = o.shape[0]
        if start_index is None:
            n_cur = self.index_at(o)
        else:
            n_cur = np.broadcast_to(np.asarray(start_index, dtype=np.float64), (n_rays,)).copy()
            if not np.all((n_cur >= 1.0) & (n_cur <= 2.0)):
                raise ValueError("start_index: expected indices in [1, 2]")
        return _trace_loop(self, o, d, n_cur, max_events, occluders)


def _trace_loop(
    eye: EyeModel, o: NDArray, d: NDArray, n_cur: NDArray, max_events: int,
    occluders: Sequence[Occluder],
) -> RayTrace:
    n_rays = o.shape[0]
    shape = (n_rays, max_events)
    rec = {
        "point_m": np.full(shape + (3,), np.nan), "normal": np.full(shape + (3,), np.nan),
        "direction_before": np.full(shape + (3,), np.nan),
        "kind": np.zeros(shape, dtype=np.int8), "cos_incidence": np.full(shape, np.nan),
        "n_before": np.full(shape, np.nan), "n_after": np.full(shape, np.nan),
        "path_m": np.full(shape, np.nan), "optical_path_m": np.full(shape, np.nan),
        "transmission": np.full(shape, np.nan),
    }
    origins, directions0 = o.copy(), d.copy()
    # State of the rays still travelling (compacted each step).
    idx = np.arange(n_rays)
    o, d, n_cur = o.copy(), d.copy(), n_cur.copy()
    opl, geo, trans = np.zeros(n_rays), np.zeros(n_rays), np.ones(n_rays)
    for ev in range(max_events):
        if idx.size == 0:
            break
        o_e, d_e = eye._to_eye(o), eye._dir_to_eye(d)
        t_list = [eye._surface_distances(o_e, d_e, _T_MIN_M)]
        occ_normals = []
        for occ in occluders:
            t_o, n_o = occ.intersect(o, d, _T_MIN_M)
            t_list.append(t_o[None])
            occ_normals.append(n_o)
        t_all = np.concatenate(t_list)
        t_inf = np.where(np.isnan(t_all), np.inf, t_all)
        winner = np.argmin(t_inf, axis=0)
        t_best = t_inf[winner, np.arange(winner.size)]
        code = np.minimum(winner + 1, SURFACE_TOOL)  # every occluder reports as the tool
        hit = np.isfinite(t_best)
        normal = eye._dir_to_oct(eye._normals_eye(
            np.where(hit, code, SURFACE_NONE), o_e + np.where(hit, t_best, 0.0)[:, None] * d_e))
        for j, n_o in enumerate(occ_normals):
            m = winner == 5 + j
            normal[m] = n_o[m]
        keep = np.flatnonzero(hit)
        if keep.size == 0:
            break
        o, d, n_cur, opl, geo, trans = o[keep], d[keep], n_cur[keep], opl[keep], geo[keep], (
            trans[keep])
        idx, t_best, normal, code = idx[keep], t_best[keep], normal[keep], code[keep]
        point = o + t_best[:, None] * d
        geo = geo + t_best
        opl = opl + n_cur * t_best
        cos_dn = np.sum(d * normal, axis=1)
        n_next = np.where(code == SURFACE_TOOL, np.nan, eye._index_after(code, cos_dn < 0))
        r = fresnel_reflectance(np.abs(cos_dn), n_cur, np.where(np.isnan(n_next), n_cur, n_next))
        for key, val in (("point_m", point), ("normal", normal), ("direction_before", d),
                         ("kind", code), ("cos_incidence", np.abs(cos_dn)), ("n_before", n_cur),
                         ("n_after", n_next), ("path_m", geo), ("optical_path_m", opl),
                         ("transmission", trans)):
            rec[key][idx, ev] = val
        passing = np.isfinite(n_next)
        if np.any(passing):
            out, tir = refract(d[passing], normal[passing], n_cur[passing], n_next[passing])
            d = d.copy()
            d[passing] = out
            passing[np.flatnonzero(passing)[tir]] = False
        go = np.flatnonzero(passing)
        idx, o, d, n_cur = idx[go], point[go], d[go], n_next[go]
        opl, geo, trans = opl[go], geo[go], (trans * (1.0 - r))[go]
    return RayTrace(origins_m=origins, directions=directions0, **rec)


@dataclass(frozen=True, eq=False)  # holds arrays: compare by identity
class EventBackscatter:
    """What one traced event contributes to an OCT line, vectorised over rays.

    All arrays ``(N,)``; zero amplitude where a ray has no such event. Depths
    are optical path from the ray origin. Three components, each convolved
    with the axial PSF: a scattering *layer* (step times exponential decay,
    :func:`~capsule_actors.drivers.sim.optics.layer_profile`), a thin *diffuse* surface
    peak and a *specular* (mirror, Fresnel) peak seen only near normal
    incidence. Amplitudes are relative to the reference reflector and include
    the round-trip Fresnel transmission of the interfaces crossed before.
    """

    depth_m: NDArray[np.float64]
    layer_amplitude: NDArray[np.float64]
    layer_decay_m: NDArray[np.float64]
    layer_thickness_m: NDArray[np.float64]
    sigma_m: NDArray[np.float64]
    diffuse_amplitude: NDArray[np.float64]
    specular_amplitude: NDArray[np.float64]
    specular_sigma_m: float


OPAQUE_THICKNESS_M = 1.0  # an opaque layer never ends within an OCT range


def event_backscatter(
    eye: EyeModel | None,
    trace: RayTrace,
    event: int,
    psf_sigma_m: float,
    beam_sigma_m: float,
    specular_lobe_rad: float,
    tissue: TissueOptics | None = None,
) -> EventBackscatter:
    """Backscatter components of event ``event`` on every ray of ``trace``.

    Parameters
    ----------
    eye : EyeModel or None
        The scene (None: only the tool); supplies the tissue optics.
    trace : RayTrace
    event : int
        Event slot (0-based, in order along the rays).
    psf_sigma_m : float
        Axial intensity PSF standard deviation (optical path).
    beam_sigma_m : float
        Lateral intensity standard deviation of the beam on the surface; a
        surface tilted by ``phi`` spreads it over ``n sigma tan(phi)`` of
        optical depth, which widens the edge.
    specular_lobe_rad : float
        Angular acceptance of the collecting optics for mirror reflection:
        the specular return falls as ``exp(-(2 phi / lobe)^2)``.
    tissue : TissueOptics, optional
        Overrides ``eye.tissue`` (required when ``eye`` is None).
    """
    t = tissue if tissue is not None else (eye.tissue if eye is not None else TissueOptics())
    kind = trace.kind[:, event]
    n_ev = trace.kind.shape[1]
    depth = trace.optical_path_m[:, event]
    cos_i = np.clip(nan_to(trace.cos_incidence[:, event], 1.0), 1e-6, 1.0)
    # Capped at 5 (79 deg): at grazing incidence the spread is bounded by the
    # extent of the structure, not by the beam.
    tan_i = np.minimum(np.sqrt(1.0 - cos_i * cos_i) / cos_i, 5.0)
    n1 = nan_to(trace.n_before[:, event], 1.0)
    n2 = trace.n_after[:, event]
    sigma = np.hypot(psf_sigma_m, n1 * beam_sigma_m * tan_i)
    t2 = nan_to(trace.transmission[:, event]) ** 2
    if event + 1 < n_ev:
        nxt = trace.optical_path_m[:, event + 1] - depth
        nxt = np.where(np.isfinite(nxt), nxt, OPAQUE_THICKNESS_M)
    else:
        nxt = np.full(depth.shape, OPAQUE_THICKNESS_M)
    nxt = np.maximum(nxt, 1e-9)
    zeros = np.zeros(depth.shape)
    layer_amp, decay, thick, diffuse = zeros.copy(), np.ones(depth.shape), nxt.copy(), zeros.copy()
    cap = kind == SURFACE_CAPSULE
    layer_amp[cap] = t.capsule_backscatter
    decay[cap] = t.capsule_decay_length_m
    thick[cap] = OPAQUE_THICKNESS_M if t.capsule_opaque else t.capsule_thickness_m
    iris = kind == SURFACE_IRIS
    layer_amp[iris] = t.iris_backscatter
    decay[iris] = t.iris_decay_length_m
    thick[iris] = OPAQUE_THICKNESS_M
    rl = kind == SURFACE_RESIDUAL_LENS
    layer_amp[rl] = t.residual_lens_backscatter
    decay[rl] = t.residual_lens_decay_length_m
    cornea = (kind == SURFACE_CORNEA_OUTER) | (kind == SURFACE_CORNEA_INNER)
    diffuse[cornea] = t.cornea_diffuse_backscatter
    if eye is not None and t.cornea_bulk_backscatter > 0:
        stroma = cornea & (n2 == eye.cornea_index)
        layer_amp[stroma] = t.cornea_bulk_backscatter
        decay[stroma] = t.cornea_decay_length_m
    tool = kind == SURFACE_TOOL
    diffuse[tool] = t.tool_backscatter
    # Lambertian-like fall of diffuse backscatter with incidence.
    layer_amp = layer_amp * cos_i * t2
    diffuse = diffuse * cos_i * t2
    n_far = np.where(np.isfinite(n2), n2, t.opaque_surface_index)
    r = fresnel_reflectance(cos_i, n1, n_far)
    r = np.where(tool, t.tool_reflectance, r)
    lobe = np.exp(-((2.0 * np.arccos(cos_i) / specular_lobe_rad) ** 2))
    present = kind != SURFACE_NONE
    return EventBackscatter(
        depth_m=np.where(present, depth, np.inf),
        layer_amplitude=np.where(present, layer_amp, 0.0),
        layer_decay_m=decay,
        layer_thickness_m=thick,
        sigma_m=sigma,
        diffuse_amplitude=np.where(present, diffuse, 0.0),
        specular_amplitude=np.where(present, r * lobe * t2, 0.0),
        specular_sigma_m=float(psf_sigma_m),
    )
