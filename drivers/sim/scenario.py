"""Scenarios: the simulated world (eye, devices, noise, hidden truth, faults).

A scenario is a TOML file in file units (mm, µm, deg, ms, mmHg); this module
validates every key and converts it to SI, exposing frozen dataclasses::

    Scenario
    ├── seed: int
    ├── eye: EyeConfig                     geometry and media of the eye / phantom
    ├── noise: NoiseConfig                 sensor noise, encoder resolution, hidden d_tip
    ├── motion: MotionConfig               tissue motion
    ├── robot: RobotConfig                 hidden kinematic errors and base pose, inner loop
    ├── intraocular_oct: IntraocularOCTConfig
    ├── transpupillary_oct: TranspupillaryOCTConfig
    ├── switch: SwitchConfig
    ├── iop: IOPConfig
    └── faults: tuple[FaultSpec, ...]

Every key is optional: a missing key takes its value from the built-in
scenario of the same ``eye.kind`` (``data/phantom.toml`` or ``data/pig.toml``).
Unknown keys, wrong types and out-of-range values raise
:class:`~capsule_actors.errors.ScenarioError` naming the key, e.g.
``eye.pupil_diameter_mm: 0.0 is out of range (0.5..12)``. Every key is
documented in ``docs/scenario.md``.

Some values are *hidden truth* (the true kinematic errors, the true base pose,
the fibre offset, the eye pose): only the simulated world may read them. Their
accessors carry ``true`` in their name.
"""

from __future__ import annotations

import math
import tomllib
import zlib
from dataclasses import dataclass, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from capsule_actors.drivers.sim.capsule_shape import LensCapsule, solve_face
from capsule_actors.drivers.sim.faults import MAX_FAULTS, FaultSpec, make_fault
from capsule_actors.drivers.tomlfile import read_toml_file
from numpy.typing import NDArray

from capsule_actors.errors import ScenarioError
from capsule_actors.geometry import apply_transform, invert_transform, transform_from_euler
from capsule_actors.kinematics import KinematicParams
from capsule_actors.media import MEDIUM_INDEX
from capsule_actors.safety import PA_PER_MMHG

EYE_KINDS: tuple[str, ...] = ("phantom", "pig")
CAPSULE_SHAPES: tuple[str, ...] = ("ellipsoid", "lens")  # same as eye.CAPSULE_SHAPES
CUSTOM_MEDIUM = "custom"  # name used when the file gives medium_index instead of medium
MAX_VOLUME_VOXELS = 128 * 1024 * 1024  # 128 MiB of uint8 per V-scan is the rendering cap
# The built-in scenarios are ~5 KiB; a file 200x that is not a scenario (or is a mistake).
MAX_SCENARIO_FILE_BYTES = 1024 * 1024
# The file's table, a section ([eye], [[faults]] in its array), a vector value.
MAX_SCENARIO_DEPTH = 3

# File unit -> SI factor. Lengths divide by an exact integer so that
# mm -> m -> mm round-trips print cleanly.
_DIVISORS: dict[str, float] = {"mm": 1e3, "um": 1e6, "ms": 1e3, "urad": 1e6, "mm_s": 1e3}
_FACTORS: dict[str, float] = {"deg": math.pi / 180.0, "mmhg": PA_PER_MMHG, "": 1.0}


def _to_si(value: float, unit: str) -> float:
    return value / _DIVISORS[unit] if unit in _DIVISORS else value * _FACTORS[unit]


def _from_si(value: float, unit: str) -> float:
    raw = value * _DIVISORS[unit] if unit in _DIVISORS else value / _FACTORS[unit]
    short = float(f"{raw:.12g}")
    return short if _to_si(short, unit) == value else raw


@dataclass(frozen=True)
class _Key:
    """One file key: its SI attribute, type, unit and range (in file units)."""

    name: str
    attr: str
    kind: str  # "float", "int", "str", "vec2", "vec3"
    unit: str = ""
    lo: float = -math.inf
    hi: float = math.inf
    choices: tuple[str, ...] = ()


# ------------------------------------------------------------------ sections


@dataclass(frozen=True)
class EyeConfig:
    """The eye (or phantom) in its own frame: origin at the cornea front apex,
    ``+z`` into the eye, parallel to the OCT frame at zero rotation.

    The capsule (``capsule_shape = "ellipsoid"``) is an ellipsoid with
    semi-axes ``(D/2, D/2, T/2)`` centred on the eye axis at ``z =
    capsule_equator_depth_m``; with ``"lens"`` it is two conics of revolution
    (apex radii ``capsule_posterior_radius_m`` / ``capsule_anterior_radius_m``,
    poles ``T (1 - f)`` behind / ``T f`` in front of the equatorial plane,
    ``f = capsule_anterior_fraction``) joined by a rounded equator of radius
    ``capsule_equator_rounding_m`` whose largest diameter is D, in the plane
    ``z = capsule_equator_depth_m`` (:mod:`capsule_actors.drivers.sim.capsule_shape`);
    the cornea is bounded by
    two spheres (front apex at 0, back apex at ``cornea_thickness_m``) out to
    the limbus; the iris is an opaque annulus (pupil to limbus) whose front
    face lies ``anterior_chamber_depth_m`` behind the cornea's back apex.
    """

    kind: str
    capsule_equatorial_diameter_m: float
    capsule_thickness_m: float
    capsulorhexis_diameter_m: float
    cornea_index: float
    cornea_thickness_m: float
    cornea_outer_radius_m: float
    cornea_inner_radius_m: float
    limbus_diameter_m: float
    anterior_chamber_depth_m: float
    iris_thickness_m: float
    capsule_equator_depth_m: float
    pupil_diameter_m: float
    medium: str
    medium_index: float
    residual_lens_thickness_m: float
    residual_lens_index: float
    eye_position_m: tuple[float, float, float]
    eye_rotation_rad: tuple[float, float, float]
    capsule_shape: str
    capsule_anterior_fraction: float
    capsule_posterior_radius_m: float
    capsule_anterior_radius_m: float
    capsule_equator_rounding_m: float

    @property
    def capsule_anterior_thickness_m(self) -> float:
        """Anterior pole to the equatorial plane (T/2 for the ellipsoid)."""
        if self.capsule_shape == "ellipsoid":
            return self.capsule_thickness_m / 2.0
        return self.capsule_anterior_fraction * self.capsule_thickness_m

    @property
    def iris_front_depth_m(self) -> float:
        """Depth of the iris front face below the cornea front apex (eye frame z)."""
        return self.cornea_thickness_m + self.anterior_chamber_depth_m

    @property
    def iris_back_depth_m(self) -> float:
        return self.iris_front_depth_m + self.iris_thickness_m

    @property
    def capsule_radii_m(self) -> tuple[float, float, float]:
        """Semi-axes of the (nominal) capsule ellipsoid: D/2, D/2 and the posterior
        pole height (T/2 for the ellipsoid; ``T (1 - f)`` for the lens shape)."""
        r = self.capsule_equatorial_diameter_m / 2.0
        return (r, r, self.capsule_thickness_m - self.capsule_anterior_thickness_m)

    def true_oct_from_eye(self) -> NDArray[np.float64]:
        """Hidden truth: the eye frame in the OCT frame (4x4)."""
        return transform_from_euler(self.eye_rotation_rad, self.eye_position_m)


@dataclass(frozen=True)
class NoiseConfig:
    """Sensor noise and hidden offsets (paper Sec. II-B, III-B)."""

    ascan_precision_m: float
    oct_lateral_resolution_m: float
    oct_axial_pixel_m: float
    robot_resolution_m: float
    robot_angle_resolution_rad: float
    fiber_offset_m: float


@dataclass(frozen=True)
class MotionConfig:
    """Tissue motion: a sinusoid along ``direction`` (eye frame) plus an OU drift."""

    amplitude_m: float
    frequency_hz: float
    direction: tuple[float, float, float]
    drift_m: float
    drift_time_constant_s: float


@dataclass(frozen=True)
class RobotConfig:
    """The arm: hidden link errors and base pose, stage, inner position loop."""

    kinematic_error_length_m: float
    kinematic_error_angle_rad: float
    base_position_m: tuple[float, float, float]
    base_rotation_rad: tuple[float, float, float]
    stage_m: tuple[float, float, float]
    stage_speed_m_s: float
    inner_loop_rate_hz: float
    inner_loop_bandwidth_hz: float
    motor_time_constant_s: float
    following_error_limit_m: float
    tool_diameter_m: float
    initial_theta1_rad: float
    initial_theta2_rad: float
    initial_d3_m: float
    initial_theta4_rad: float

    def true_oct_from_base(self) -> NDArray[np.float64]:
        """Hidden truth: the robot base frame {b} in the OCT frame {o} (4x4)."""
        return transform_from_euler(self.base_rotation_rad, self.base_position_m)

    @property
    def initial_joints(self) -> NDArray[np.float64]:
        """``(theta1_rad, theta2_rad, d3_m, theta4_rad)`` at power-up."""
        return np.array([self.initial_theta1_rad, self.initial_theta2_rad,
                         self.initial_d3_m, self.initial_theta4_rad])


@dataclass(frozen=True)
class IntraocularOCTConfig:
    """The fibre probe's A-scans (paper Sec. II-B, VI-C)."""

    line_rate_hz: float
    lines_averaged: int
    n_samples: int
    sample_spacing_m: float
    snr_db: float
    rolloff_m: float

    @property
    def ascan_rate_hz(self) -> float:
        """Averaged A-scans per second (2000 lines/s / 100 = 20 Hz)."""
        return self.line_rate_hz / self.lines_averaged

    @property
    def block_period_s(self) -> float:
        return self.lines_averaged / self.line_rate_hz


@dataclass(frozen=True)
class TranspupillaryOCTConfig:
    """The V-scan OCT (paper Sec. II-B)."""

    field_of_view_m: tuple[float, float]
    lateral_step_m: float
    depth_range_m: float
    volume_rate_hz: float
    z_actuator_m: float
    z_actuator_range_m: float
    z_actuator_speed_m_s: float
    snr_db: float


@dataclass(frozen=True)
class SwitchConfig:
    """The 1x2 optical switch (channel 1 = intraocular probe, 2 = transpupillary)."""

    latency_s: float
    initial_channel: int
    echo_timeout_s: float


@dataclass(frozen=True)
class IOPConfig:
    """The IOP controller: first-order pressure response with sensor noise."""

    target_pa: float
    initial_pa: float
    time_constant_s: float
    noise_pa: float


_K = _Key
_SECTIONS: dict[str, tuple[type, tuple[_Key, ...]]] = {
    "eye": (EyeConfig, (
        _K("kind", "kind", "str", choices=EYE_KINDS),
        _K("capsule_equatorial_diameter_mm", "capsule_equatorial_diameter_m", "float", "mm",
           1.0, 20.0),
        _K("capsule_thickness_mm", "capsule_thickness_m", "float", "mm", 0.5, 15.0),
        _K("capsulorhexis_diameter_mm", "capsulorhexis_diameter_m", "float", "mm", 0.0, 15.0),
        _K("cornea_index", "cornea_index", "float", "", 1.0, 2.0),
        _K("cornea_thickness_mm", "cornea_thickness_m", "float", "mm", 0.1, 3.0),
        _K("cornea_outer_radius_mm", "cornea_outer_radius_m", "float", "mm", 3.0, 30.0),
        _K("cornea_inner_radius_mm", "cornea_inner_radius_m", "float", "mm", 3.0, 30.0),
        _K("limbus_diameter_mm", "limbus_diameter_m", "float", "mm", 4.0, 20.0),
        _K("anterior_chamber_depth_mm", "anterior_chamber_depth_m", "float", "mm", 0.2, 8.0),
        _K("iris_thickness_mm", "iris_thickness_m", "float", "mm", 0.05, 2.0),
        _K("capsule_equator_depth_mm", "capsule_equator_depth_m", "float", "mm", 1.0, 25.0),
        _K("pupil_diameter_mm", "pupil_diameter_m", "float", "mm", 0.5, 12.0),
        _K("medium", "medium", "str", choices=tuple(MEDIUM_INDEX)),
        _K("medium_index", "medium_index", "float", "", 1.0, 2.0),
        _K("residual_lens_thickness_um", "residual_lens_thickness_m", "float", "um", 0.0,
           3000.0),
        _K("residual_lens_index", "residual_lens_index", "float", "", 1.0, 2.0),
        _K("eye_position_mm", "eye_position_m", "vec3", "mm", -200.0, 200.0),
        _K("eye_rotation_deg", "eye_rotation_rad", "vec3", "deg", -180.0, 180.0),
        _K("capsule_shape", "capsule_shape", "str", choices=CAPSULE_SHAPES),
        _K("capsule_anterior_fraction", "capsule_anterior_fraction", "float", "", 0.2, 0.8),
        _K("capsule_posterior_radius_mm", "capsule_posterior_radius_m", "float", "mm", 1.0, 30.0),
        _K("capsule_anterior_radius_mm", "capsule_anterior_radius_m", "float", "mm", 1.0, 30.0),
        _K("capsule_equator_rounding_mm", "capsule_equator_rounding_m", "float", "mm", 0.05,
           5.0),
    )),
    "noise": (NoiseConfig, (
        _K("ascan_precision_um", "ascan_precision_m", "float", "um", 0.0, 1000.0),
        _K("oct_lateral_resolution_um", "oct_lateral_resolution_m", "float", "um", 1.0, 1000.0),
        _K("oct_axial_pixel_um", "oct_axial_pixel_m", "float", "um", 0.5, 200.0),
        _K("robot_resolution_um", "robot_resolution_m", "float", "um", 0.001, 100.0),
        _K("robot_angle_resolution_urad", "robot_angle_resolution_rad", "float", "urad",
           0.01, 10_000.0),
        _K("fiber_offset_mm", "fiber_offset_m", "float", "mm", -5.0, 5.0),
    )),
    "motion": (MotionConfig, (
        _K("amplitude_um", "amplitude_m", "float", "um", 0.0, 2000.0),
        _K("frequency_hz", "frequency_hz", "float", "", 0.0, 50.0),
        _K("direction", "direction", "vec3", "", -1.0, 1.0),
        _K("drift_um", "drift_m", "float", "um", 0.0, 2000.0),
        _K("drift_time_constant_s", "drift_time_constant_s", "float", "", 0.01, 3600.0),
    )),
    "robot": (RobotConfig, (
        _K("kinematic_error_length_um", "kinematic_error_length_m", "float", "um", 0.0, 2000.0),
        _K("kinematic_error_angle_deg", "kinematic_error_angle_rad", "float", "deg", 0.0, 5.0),
        _K("base_position_mm", "base_position_m", "vec3", "mm", -1000.0, 1000.0),
        _K("base_rotation_deg", "base_rotation_rad", "vec3", "deg", -180.0, 180.0),
        _K("stage_mm", "stage_m", "vec3", "mm", -50.0, 50.0),
        _K("stage_speed_mm_s", "stage_speed_m_s", "float", "mm_s", 0.01, 50.0),
        _K("inner_loop_rate_hz", "inner_loop_rate_hz", "float", "", 100.0, 20_000.0),
        _K("inner_loop_bandwidth_hz", "inner_loop_bandwidth_hz", "float", "", 0.5, 200.0),
        _K("motor_time_constant_ms", "motor_time_constant_s", "float", "ms", 0.1, 1000.0),
        _K("following_error_limit_um", "following_error_limit_m", "float", "um", 1.0, 20_000.0),
        _K("tool_diameter_mm", "tool_diameter_m", "float", "mm", 0.05, 3.0),
        _K("initial_theta1_deg", "initial_theta1_rad", "float", "deg", -85.0, 0.0),
        _K("initial_theta2_deg", "initial_theta2_rad", "float", "deg", -45.0, 45.0),
        _K("initial_d3_mm", "initial_d3_m", "float", "mm", 0.0, 25.0),
        _K("initial_theta4_deg", "initial_theta4_rad", "float", "deg", -180.0, 180.0),
    )),
    "intraocular_oct": (IntraocularOCTConfig, (
        _K("line_rate_hz", "line_rate_hz", "float", "", 10.0, 1e6),
        _K("lines_averaged", "lines_averaged", "int", "", 1, 10_000),
        _K("n_samples", "n_samples", "int", "", 16, 16_384),
        _K("sample_spacing_um", "sample_spacing_m", "float", "um", 0.5, 100.0),
        _K("snr_db", "snr_db", "float", "", 0.0, 120.0),
        _K("rolloff_mm", "rolloff_m", "float", "mm", 0.1, 100.0),
    )),
    "transpupillary_oct": (TranspupillaryOCTConfig, (
        _K("field_of_view_mm", "field_of_view_m", "vec2", "mm", 0.1, 30.0),
        _K("lateral_step_um", "lateral_step_m", "float", "um", 1.0, 1000.0),
        _K("depth_range_mm", "depth_range_m", "float", "mm", 0.5, 50.0),
        _K("volume_rate_hz", "volume_rate_hz", "float", "", 0.01, 100.0),
        _K("z_actuator_mm", "z_actuator_m", "float", "mm", 0.0, 100.0),
        _K("z_actuator_range_mm", "z_actuator_range_m", "float", "mm", 1.0, 100.0),
        _K("z_actuator_speed_mm_s", "z_actuator_speed_m_s", "float", "mm_s", 0.1, 100.0),
        _K("snr_db", "snr_db", "float", "", 0.0, 120.0),
    )),
    "switch": (SwitchConfig, (
        _K("latency_ms", "latency_s", "float", "ms", 0.0, 1000.0),
        _K("initial_channel", "initial_channel", "int", "", 1, 2),
        _K("echo_timeout_ms", "echo_timeout_s", "float", "ms", 1.0, 10_000.0),
    )),
    "iop": (IOPConfig, (
        _K("target_mmhg", "target_pa", "float", "mmhg", 0.0, 75.0),
        _K("initial_mmhg", "initial_pa", "float", "mmhg", 0.0, 75.0),
        _K("time_constant_s", "time_constant_s", "float", "", 0.01, 600.0),
        _K("noise_mmhg", "noise_pa", "float", "mmhg", 0.0, 20.0),
    )),
}
_SEED_MAX = 2**63 - 1


@dataclass(frozen=True)
class Scenario:
    """A validated scenario, SI inside. Build with :func:`load_scenario` or
    :func:`scenario_from_dict`; ``to_dict`` gives the file-unit form back."""

    seed: int
    eye: EyeConfig
    noise: NoiseConfig
    motion: MotionConfig
    robot: RobotConfig
    intraocular_oct: IntraocularOCTConfig
    transpupillary_oct: TranspupillaryOCTConfig
    switch: SwitchConfig
    iop: IOPConfig
    faults: tuple[FaultSpec, ...] = ()

    def rng(self, stream: str) -> np.random.Generator:
        """The seeded generator of a named stream (e.g. ``"intraocular_oct"``).

        Each name gets its own child of ``SeedSequence(seed)`` keyed by the
        name's CRC-32, so adding a device or a stream never changes another
        stream. Calling twice returns two generators in the same state.
        """
        if not stream:
            raise ValueError("stream: expected a non-empty name")
        key = zlib.crc32(stream.encode("utf-8"))
        return np.random.Generator(np.random.PCG64(
            np.random.SeedSequence(self.seed, spawn_key=(key,))))

    def true_kinematics(self) -> KinematicParams:
        """Hidden truth: the arm's real link parameters (nominal + seeded errors)."""
        return KinematicParams.nominal().perturbed(
            self.rng("robot.kinematics"), self.robot.kinematic_error_length_m,
            self.robot.kinematic_error_angle_rad)

    def with_seed(self, seed: int) -> Scenario:
        """The same scenario with another seed."""
        return replace(self, seed=_check_seed(seed, "seed"))

    def with_faults(self, *faults: FaultSpec) -> Scenario:
        """The same scenario with ``faults`` appended to its schedule."""
        combined = self.faults + tuple(faults)
        if len(combined) > MAX_FAULTS:
            raise ScenarioError(f"faults: {len(combined)} faults exceed {MAX_FAULTS}")
        return replace(self, faults=combined)

    def to_dict(self) -> dict[str, Any]:
        """File-unit form; ``scenario_from_dict(s.to_dict()) == s``."""
        out: dict[str, Any] = {"seed": self.seed}
        for section, (_cls, keys) in _SECTIONS.items():
            obj = getattr(self, section)
            table: dict[str, Any] = {}
            for key in keys:
                if section == "eye" and key.name in ("medium", "medium_index"):
                    continue
                table[key.name] = _value_to_file(getattr(obj, key.attr), key)
            if section == "eye":
                if self.eye.medium == CUSTOM_MEDIUM:
                    table["medium_index"] = self.eye.medium_index
                else:
                    table["medium"] = self.eye.medium
            out[section] = table
        out["faults"] = [f.to_dict() for f in self.faults]
        return out

    def to_toml(self) -> str:
        """The resolved scenario as TOML text (file units)."""
        return dict_to_toml(self.to_dict())


# ----------------------------------------------------------------- building


def _check_seed(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(f"{where}: expected an integer, got {value!r}")
    if not 0 <= value <= _SEED_MAX:
        raise ScenarioError(f"{where}: {value} is out of range (0..{_SEED_MAX})")
    return value


def _value_to_file(value: Any, key: _Key) -> Any:
    if key.kind in ("vec2", "vec3"):
        return [_from_si(v, key.unit) for v in value]
    if key.kind == "float":
        return _from_si(value, key.unit)
    return value


def _range_text(key: _Key) -> str:
    return f"{key.lo:g}..{key.hi:g}"


def _parse_number(value: Any, key: _Key, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(f"{where}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or not key.lo <= v <= key.hi:
        raise ScenarioError(f"{where}: {value!r} is out of range ({_range_text(key)})")
    return v


def _parse_value(value: Any, key: _Key, where: str) -> Any:
    if key.kind == "str":
        if not isinstance(value, str) or value not in key.choices:
            raise ScenarioError(f"{where}: {value!r} is not one of {', '.join(key.choices)}")
        return value
    if key.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where}: expected an integer, got {value!r}")
        if not key.lo <= value <= key.hi:
            raise ScenarioError(f"{where}: {value} is out of range ({_range_text(key)})")
        return value
    if key.kind in ("vec2", "vec3"):
        n = int(key.kind[-1])
        if not isinstance(value, list) or len(value) != n:
            raise ScenarioError(f"{where}: expected a list of {n} numbers, got {value!r}")
        return tuple(_to_si(_parse_number(v, key, f"{where}[{i}]"), key.unit)
                     for i, v in enumerate(value))
    return _to_si(_parse_number(value, key, where), key.unit)


def builtin_table(kind: str) -> dict[str, Any]:
    """A fresh copy of the built-in scenario table ``kind`` ("phantom", "pig") as parsed TOML."""
    return _builtin(kind)


def _builtin(kind: str) -> dict[str, Any]:
    """The built-in scenario table for an eye kind (package data)."""
    text = resources.files("capsule_actors").joinpath(f"data/{kind}.toml").read_text("utf-8")
    return tomllib.loads(text)


def _merged(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` overlaid on the built-in scenario of its eye kind (after key checks)."""
    allowed = {"seed", "faults", *_SECTIONS}
    for top in d:
        if top not in allowed:
            raise ScenarioError(f"{top}: unknown key (known: {', '.join(sorted(allowed))})")
    for section, (_cls, keys) in _SECTIONS.items():
        table = d.get(section, {})
        if not isinstance(table, dict):
            raise ScenarioError(f"{section}: expected a table, got {table!r}")
        names = {k.name for k in keys}
        for name in table:
            if name not in names:
                raise ScenarioError(f"{section}.{name}: unknown key")
    eye_in = d.get("eye", {})
    if "medium" in eye_in and "medium_index" in eye_in:
        raise ScenarioError("eye.medium_index: give exactly one of eye.medium and "
                            "eye.medium_index, not both")
    kind = eye_in.get("kind", "phantom")
    if kind not in EYE_KINDS:
        raise ScenarioError(f"eye.kind: {kind!r} is not one of {', '.join(EYE_KINDS)}")
    base = _builtin(kind)
    out: dict[str, Any] = {"seed": d.get("seed", base["seed"]),
                           "faults": d.get("faults", base.get("faults", []))}
    for section in _SECTIONS:
        table = dict(base.get(section, {}))
        given = d.get(section, {})
        if section == "eye" and ("medium" in given or "medium_index" in given):
            table.pop("medium", None)
            table.pop("medium_index", None)
        table.update(given)
        out[section] = table
    return out


def _build_section(section: str, table: dict[str, Any]) -> Any:
    cls, keys = _SECTIONS[section]
    values: dict[str, Any] = {}
    for key in keys:
        if section == "eye" and key.name in ("medium", "medium_index"):
            continue
        if key.name not in table:
            raise ScenarioError(f"{section}.{key.name}: missing")
        values[key.attr] = _parse_value(table[key.name], key, f"{section}.{key.name}")
    if section == "eye":
        values.update(_medium(table))
    assert {f.name for f in fields(cls)} == set(values), section
    return cls(**values)


def _medium(table: dict[str, Any]) -> dict[str, Any]:
    keys = dict((k.name, k) for k in _SECTIONS["eye"][1])
    if ("medium" in table) == ("medium_index" in table):
        raise ScenarioError("eye.medium: give exactly one of eye.medium and eye.medium_index")
    if "medium" in table:
        name = _parse_value(table["medium"], keys["medium"], "eye.medium")
        return {"medium": name, "medium_index": MEDIUM_INDEX[name]}
    index = _parse_value(table["medium_index"], keys["medium_index"], "eye.medium_index")
    return {"medium": CUSTOM_MEDIUM, "medium_index": index}


def _check_eye(eye: EyeConfig) -> None:
    mm = 1e3
    if eye.pupil_diameter_m >= eye.limbus_diameter_m:
        raise ScenarioError(f"eye.pupil_diameter_mm: {eye.pupil_diameter_m * mm:g} must be "
                            f"smaller than eye.limbus_diameter_mm ({eye.limbus_diameter_m * mm:g})")
    if eye.capsulorhexis_diameter_m >= eye.capsule_equatorial_diameter_m:
        raise ScenarioError("eye.capsulorhexis_diameter_mm: must be smaller than "
                            "eye.capsule_equatorial_diameter_mm")
    if eye.limbus_diameter_m / 2.0 >= eye.cornea_outer_radius_m:
        raise ScenarioError("eye.limbus_diameter_mm: the limbus radius must be smaller than "
                            "eye.cornea_outer_radius_mm")
    if eye.limbus_diameter_m / 2.0 >= eye.cornea_inner_radius_m:
        raise ScenarioError("eye.limbus_diameter_mm: the limbus radius must be smaller than "
                            "eye.cornea_inner_radius_mm")
    if eye.residual_lens_thickness_m >= eye.capsule_thickness_m / 4.0:
        um, quarter_mm = eye.residual_lens_thickness_m * 1e6, eye.capsule_thickness_m * mm / 4
        raise ScenarioError(f"eye.residual_lens_thickness_um: {um:g} must be below a quarter "
                            f"of eye.capsule_thickness_mm ({quarter_mm:g} mm)")
    anterior_pole_m = eye.capsule_equator_depth_m - eye.capsule_anterior_thickness_m
    if anterior_pole_m <= eye.cornea_thickness_m:
        raise ScenarioError(f"eye.capsule_equator_depth_mm: the capsule's anterior pole "
                            f"({anterior_pole_m * mm:.3g} mm) must lie behind the cornea "
                            f"({eye.cornea_thickness_m * mm:g} mm)")
    if eye.iris_back_depth_m >= eye.capsule_equator_depth_m:
        raise ScenarioError("eye.capsule_equator_depth_mm: the equator must lie behind the "
                            f"iris back face ({eye.iris_back_depth_m * mm:.3g} mm)")
    if eye.capsule_shape == "lens":
        _check_lens(eye)


def _check_lens(eye: EyeConfig) -> None:
    """The lens shape exists: each face's conic can reach the rounded equator."""
    mm = 1e3
    r = eye.capsule_equator_rounding_m
    if eye.residual_lens_thickness_m >= r:
        um = eye.residual_lens_thickness_m * 1e6
        raise ScenarioError(f"eye.residual_lens_thickness_um: {um:g} must be below "
                            f"eye.capsule_equator_rounding_mm ({r * mm:g} mm)")
    a = eye.capsule_equatorial_diameter_m / 2.0
    t_a = eye.capsule_anterior_thickness_m
    t_p = eye.capsule_thickness_m - t_a
    if r >= 0.9 * min(a, t_a, t_p):
        raise ScenarioError(f"eye.capsule_equator_rounding_mm: {r * mm:g} must be below 0.9 x "
                            f"the smallest of D/2 and the pole heights "
                            f"({min(a, t_a, t_p) * mm:.3g} mm)")
    for face, radius, height in (("posterior", eye.capsule_posterior_radius_m, t_p),
                                 ("anterior", eye.capsule_anterior_radius_m, t_a)):
        try:
            solve_face(radius, height, a, r)
        except ValueError as exc:
            raise ScenarioError(f"eye.capsule_{face}_radius_mm: {radius * mm:g} does not give a "
                                f"{face} face reaching the equator ({exc})") from None


def _check_devices(s: Scenario) -> None:
    r = s.robot
    if r.inner_loop_bandwidth_hz * 10.0 > r.inner_loop_rate_hz:
        raise ScenarioError(f"robot.inner_loop_bandwidth_hz: {r.inner_loop_bandwidth_hz:g} must "
                            f"be at most a tenth of robot.inner_loop_rate_hz "
                            f"({r.inner_loop_rate_hz:g})")
    t = s.transpupillary_oct
    if t.z_actuator_m > t.z_actuator_range_m:
        raise ScenarioError(f"transpupillary_oct.z_actuator_mm: {t.z_actuator_m * 1e3:g} is "
                            f"outside the actuator range (0..{t.z_actuator_range_m * 1e3:g})")
    # Same grid arithmetic as vscan_model.VScanConfig (1e-9 guards float round-off).
    nx = math.floor(t.field_of_view_m[0] / t.lateral_step_m + 1e-9) + 1
    ny = math.floor(t.field_of_view_m[1] / t.lateral_step_m + 1e-9) + 1
    nz = math.ceil(t.depth_range_m / s.noise.oct_axial_pixel_m - 1e-9)
    if nx * ny * nz > MAX_VOLUME_VOXELS:
        raise ScenarioError(f"transpupillary_oct.lateral_step_um: {nx}x{ny}x{nz} voxels exceed "
                            f"the {MAX_VOLUME_VOXELS} voxel cap")
    if s.switch.echo_timeout_s <= s.switch.latency_s:
        raise ScenarioError("switch.echo_timeout_ms: must exceed switch.latency_ms")
    if math.hypot(*s.motion.direction) == 0.0:
        raise ScenarioError("motion.direction: must not be the zero vector")


PROFILE_SAMPLES = 256  # radii at which the capsule's anterior face is checked against the eye


def _anterior_depth_m(eye: EyeConfig, rho_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Eye-frame depth of the capsule's anterior face at radii ``rho_m`` (< D/2)."""
    a = eye.capsule_equatorial_diameter_m / 2.0
    if eye.capsule_shape == "lens":
        lens = LensCapsule(np.array([0.0, 0.0, eye.capsule_equator_depth_m]), np.eye(3), a,
                           eye.capsule_thickness_m - eye.capsule_anterior_thickness_m,
                           eye.capsule_anterior_thickness_m, eye.capsule_posterior_radius_m,
                           eye.capsule_anterior_radius_m, eye.capsule_equator_rounding_m)
        return eye.capsule_equator_depth_m - lens.anterior_height(rho_m)
    height = eye.capsule_anterior_thickness_m * np.sqrt(np.maximum(1.0 - (rho_m / a) ** 2, 0.0))
    return eye.capsule_equator_depth_m - height


def _cornea_back_depth_m(eye: EyeConfig, rho_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Eye-frame depth of the cornea's back surface (a sphere) at radii ``rho_m``."""
    r = eye.cornea_inner_radius_m
    return eye.cornea_thickness_m + r - np.sqrt(np.maximum(r * r - rho_m**2, 0.0))


def _check_capsule_fits(eye: EyeConfig) -> None:
    """The capsule lies inside the eye: within the limbus, behind the cornea, and
    through the pupil where it comes forward of the iris (never into the iris)."""
    mm = 1e3
    a = eye.capsule_equatorial_diameter_m / 2.0
    if a >= eye.limbus_diameter_m / 2.0:
        raise ScenarioError(f"eye.capsule_equatorial_diameter_mm: {2 * a * mm:g} must be smaller "
                            f"than eye.limbus_diameter_mm ({eye.limbus_diameter_m * mm:g}): the "
                            "capsule does not fit the eye")
    rho = np.linspace(0.0, a, PROFILE_SAMPLES, endpoint=False)
    gap = _anterior_depth_m(eye, rho) - _cornea_back_depth_m(eye, rho)
    if np.any(gap <= 0.0):
        k = int(np.argmin(gap))
        raise ScenarioError(f"eye.capsule_equator_depth_mm, eye.capsule_thickness_mm: the "
                            f"capsule's anterior face crosses the cornea's back surface "
                            f"({rho[k] * mm:.2f} mm off the axis): the capsule does not fit "
                            "the eye")
    pupil_m = eye.pupil_diameter_m / 2.0
    front_at_pupil_m = float(_anterior_depth_m(eye, np.array([pupil_m]))[0])
    if front_at_pupil_m < eye.iris_back_depth_m:
        depth_mm = front_at_pupil_m * mm
        raise ScenarioError(f"eye.pupil_diameter_mm, eye.capsule_equator_depth_mm: the capsule "
                            f"reaches into the iris (its anterior face is {depth_mm:.2f} mm deep "
                            f"at the pupil's edge, the iris back face "
                            f"{eye.iris_back_depth_m * mm:.2f} mm): the capsule does not fit the "
                            "eye")


def _check_placement(s: Scenario) -> None:
    """The eye sits where the instruments can work on it: in front of the scan head
    with the cornea in the first imaging window, and the probe's entry (the RCM)
    not inside the eye."""
    mm = 1e3
    e, t = s.eye, s.transpupillary_oct
    apex_z_m = e.eye_position_m[2]  # the eye frame's origin is the cornea's front apex
    if apex_z_m <= 0.0:
        raise ScenarioError(f"eye.eye_position_mm: the cornea apex (OCT z = {apex_z_m * mm:g} "
                            "mm) lies behind the scan head (z must be > 0)")
    top_m, bottom_m = t.z_actuator_m, t.z_actuator_m + t.depth_range_m
    if not top_m <= apex_z_m <= bottom_m:
        where = "above" if apex_z_m < top_m else "below"
        raise ScenarioError(f"eye.eye_position_mm, transpupillary_oct.z_actuator_mm: the cornea "
                            f"apex (OCT z = {apex_z_m * mm:g} mm) lies {where} the imaging window "
                            f"({top_m * mm:g}..{bottom_m * mm:g} mm)")
    eye_from_base = invert_transform(e.true_oct_from_eye()) @ s.robot.true_oct_from_base()
    rcm = apply_transform(eye_from_base, np.asarray(s.robot.stage_m))
    rho = float(np.hypot(rcm[0], rcm[1]))
    if rho < e.limbus_diameter_m / 2.0 and rcm[2] > _cornea_back_depth_m(e, np.array([rho]))[0]:
        raise ScenarioError(f"robot.base_position_mm, robot.stage_mm: the probe's entry (the "
                            f"RCM, eye frame ({rcm[0] * mm:.2f}, {rcm[1] * mm:.2f}, "
                            f"{rcm[2] * mm:.2f}) mm) lies inside the eye behind the cornea: the "
                            "eye intersects the probe's entry")


def scenario_from_dict(d: dict[str, Any]) -> Scenario:
    """Validate a file-unit table (as read from TOML) and convert it to SI.

    Raises
    ------
    ScenarioError
        One line naming the offending key.
    """
    if not isinstance(d, dict):
        raise ScenarioError(f"scenario: expected a table, got {type(d).__name__}")
    m = _merged(d)
    faults_in = m["faults"]
    if not isinstance(faults_in, list):
        raise ScenarioError("faults: expected an array of tables ([[faults]])")
    if len(faults_in) > MAX_FAULTS:
        raise ScenarioError(f"faults: {len(faults_in)} faults exceed {MAX_FAULTS}")
    faults = tuple(make_fault(f, f"faults[{i}]") for i, f in enumerate(faults_in))
    sections = {name: _build_section(name, m[name]) for name in _SECTIONS}
    _check_eye(sections["eye"])
    _check_capsule_fits(sections["eye"])
    motion = sections["motion"]
    norm = math.sqrt(sum(v * v for v in motion.direction))
    if norm > 0:
        sections["motion"] = replace(motion, direction=tuple(v / norm for v in motion.direction))
    scenario = Scenario(seed=_check_seed(m["seed"], "seed"), faults=faults, **sections)
    _check_devices(scenario)
    _check_placement(scenario)
    return scenario


def _read_toml(p: Path) -> dict[str, Any]:
    """A scenario file's TOML table: a regular file, bounded, UTF-8, valid TOML."""
    return read_toml_file(p, where=str(p), max_bytes=MAX_SCENARIO_FILE_BYTES, kind="a scenario",
                          max_depth=MAX_SCENARIO_DEPTH, error=ScenarioError,
                          missing="no such scenario file")


def load_scenario(path: str | Path | None = None, seed: int | None = None,
                  faults: tuple[FaultSpec, ...] = ()) -> Scenario:
    """Read and validate a scenario file (``None``: the built-in phantom).

    ``seed`` overrides the file's seed; ``faults`` are appended to its schedule.

    Raises
    ------
    ScenarioError
        File missing, not TOML, or any key invalid (one line naming it).
    """
    if path is None:
        data = _builtin("phantom")
        where = "built-in phantom"
    else:
        p = Path(path)
        where = str(p)
        data = _read_toml(p)
    try:
        scenario = scenario_from_dict(data)
    except ScenarioError as exc:
        raise ScenarioError(f"{where}: {exc}") from None
    if seed is not None:
        scenario = scenario.with_seed(seed)
    return scenario.with_faults(*faults) if faults else scenario


# ------------------------------------------------------------------ TOML out


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def dict_to_toml(d: dict[str, Any]) -> str:
    """Write the scenario's table shape (scalars, sub-tables, array of tables) as TOML."""
    lines: list[str] = []
    for k, v in d.items():
        if not isinstance(v, dict | list) or (isinstance(v, list) and not
                                              any(isinstance(x, dict) for x in v)):
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in d.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
    for k, v in d.items():
        if isinstance(v, list) and any(isinstance(x, dict) for x in v):
            for item in v:
                lines += ["", f"[[{k}]]"] + [f"{kk} = {_toml_value(vv)}"
                                             for kk, vv in item.items()]
    return "\n".join(lines) + "\n"
