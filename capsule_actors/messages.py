"""Typed messages that flow between actors.

Every message is a frozen :class:`msgspec.Struct` deriving from
:class:`Message`; the runtime encodes them as MessagePack and publishes a JSON
Schema for each type as its MCAP channel schema. Units are SI and carried in
field names; timestamps are integer nanoseconds on the run's clock.

Arrays travel as little-endian ``bytes`` plus a dtype/shape description so the
encoding is exact and compact; helpers convert to numpy at the actor edge.
"""

from __future__ import annotations

from typing import ClassVar

import msgspec
import numpy as np


class Message(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Base of every message. ``stamp_ns`` is when the producer made it."""

    stamp_ns: int

    # Bumped when a type's fields change incompatibly; part of the schema name.
    schema_version: ClassVar[int] = 1
    # The type's name on the wire (MCAP schema name without the version). Every
    # concrete message sets its own and keeps it forever: moving or renaming the
    # class must not change a recording. Existing ids are the module paths the
    # types had when the ids were frozen; they are names now, not import paths.
    schema_id: ClassVar[str] = ""


def f32_bytes(values: np.ndarray) -> bytes:
    """Encode a float array as little-endian float32 bytes (exact, compact)."""
    return np.ascontiguousarray(values, dtype="<f4").tobytes()


def f32_array(data: bytes) -> np.ndarray:
    """Decode :func:`f32_bytes` output (read-only view)."""
    return np.frombuffer(data, dtype="<f4")


# --------------------------------------------------------------- devices -> system


class AScanBlock(Message, frozen=True):
    """One averaged A-scan from the intraocular OCT: intensity vs optical depth.

    ``samples`` is float32 little-endian; sample ``i`` sits at optical path
    length ``i * sample_spacing_m`` from the fibre tip (optical, i.e. n x
    geometric). ``lines_averaged`` raw lines were averaged into it.
    """

    schema_id: ClassVar[str] = "capsule_actors.messages.AScanBlock"

    seq: int
    sample_spacing_m: float
    lines_averaged: int
    samples: bytes


class JointState(Message, frozen=True):
    """Measured joint positions of the RCM arm (encoders) and the XYZ stage."""

    schema_id: ClassVar[str] = "capsule_actors.messages.JointState"

    theta1_rad: float
    theta2_rad: float
    d3_m: float
    theta4_rad: float
    stage_x_m: float = 0.0
    stage_y_m: float = 0.0
    stage_z_m: float = 0.0
    following_error_m: float = 0.0
    fault: str = ""


class Pressure(Message, frozen=True):
    """Intraocular pressure reading."""

    schema_id: ClassVar[str] = "capsule_actors.messages.Pressure"

    iop_pa: float


class SwitchState(Message, frozen=True):
    """Optical switch channel as echoed by the device (1 = intraocular, 2 = transpupillary)."""

    schema_id: ClassVar[str] = "capsule_actors.messages.SwitchState"

    channel: int


# --------------------------------------------------------------- within the system


class Distance(Message, frozen=True):
    """Tracker output: physical tool-to-tissue distance along the fibre axis.

    ``found`` is False when the window search found nothing and the previous
    value was held; ``window_m`` is the current search half-width.
    ``capsule_distance_m``: on a find, the distance to the last layer of the
    structure found (the capsule behind residual lens material, which the
    V-scan segmentation also takes; equal to ``distance_m`` when the
    structure has one layer), ``lens_led`` whether a weaker (lens) layer
    leads into it; None / False when not examined (no find, or recordings
    made before these fields existed).
    """

    schema_id: ClassVar[str] = "capsule_actors.messages.Distance"

    seq: int
    distance_m: float
    found: bool
    window_m: float
    capsule_distance_m: float | None = None
    lens_led: bool = False


class DistanceEstimate(Message, frozen=True):
    """Kalman-smoothed distance and its rate, with the filter's 1-sigma."""

    schema_id: ClassVar[str] = "capsule_actors.messages.DistanceEstimate"

    distance_m: float
    velocity_m_s: float
    sigma_m: float
    innovation_gated: bool = False


class JointCommand(Message, frozen=True):
    """Position set-point for the arm, as requested by the controller or planner."""

    schema_id: ClassVar[str] = "capsule_actors.messages.JointCommand"

    theta1_rad: float
    theta2_rad: float
    d3_m: float
    theta4_rad: float
    source: str = ""


class SwitchCommand(Message, frozen=True):
    schema_id: ClassVar[str] = "capsule_actors.messages.SwitchCommand"

    channel: int


class SafetyEvent(Message, frozen=True):
    """A supervisor decision: ``level`` is "info", "warn", "retract" or "fault"."""

    schema_id: ClassVar[str] = "capsule_actors.messages.SafetyEvent"

    level: str
    reason: str
    detail: str = ""


class OperatorCommand(Message, frozen=True):
    """An operator request: "start", "pause", "resume", "abort"."""

    schema_id: ClassVar[str] = "capsule_actors.messages.OperatorCommand"

    command: str
    argument: str = ""


class Volume(Message, frozen=True, kw_only=True):
    """One transpupillary OCT volume (V-scan), as the OCT sees it (uncorrected).

    ``voxels`` is uint8 intensity, C order, shape ``(n_x, n_y, n_z)``: x and y
    are the galvo scan axes (lateral), z is optical depth along the OCT beam.
    Voxel ``(i, j, k)`` is the apparent point ``origin_m + (i*dx, j*dy,
    k*dz)`` in the OCT frame ({o}): apparent, because depth is optical path
    length and the beam is refracted at the cornea (see
    ``capsule_actors.imaging.refraction`` for the correction). ``z_actuator_m`` is the
    position of the OCT's Z actuator when the volume was taken (already
    folded into ``origin_m``).

    ``display_min_db`` .. ``display_max_db`` is the intensity range (dB) the
    device mapped to 0..255 and ``axial_resolution_m`` its axial PSF (FWHM):
    with them the segmentation corrects the bias a dB display puts on edges
    (``capsule_actors.imaging.oct_display``). Optional (None: unknown, edges are used
    as found), so recordings made before they existed still decode; they
    precede ``voxels``, which stays the one large trailing field.
    """

    schema_id: ClassVar[str] = "capsule_actors.messages.Volume"

    seq: int
    shape: tuple[int, int, int]
    voxel_size_m: tuple[float, float, float]
    origin_m: tuple[float, float, float]
    z_actuator_m: float
    display_min_db: float | None = None
    display_max_db: float | None = None
    axial_resolution_m: float | None = None
    voxels: bytes
