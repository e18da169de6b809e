"""The procedure's configuration: one typed record, one set of defaults.

The procedure actor receives it as a JSON object (recorded with the graph, so
replay rebuilds the same actor) and converts it once with
:meth:`ProcedureConfig.from_dict`; an unknown key or a wrong type is refused
there, naming the key. The setup fields (the OCT's field of view, the
design value of the registration, the cornea's index) have no default: a
procedure without them cannot run.
"""

from __future__ import annotations

import enum
from typing import Any

import msgspec

from capsule_actors.calibration.fiber_offset import N_POSES
from capsule_actors.calibration.refractive_index import N_STEPS
from capsule_actors.procedure.machine import STEPS

# Keys of older recordings' configs that no longer mean anything (dropped on
# reading so that those recordings still replay).
RETIRED_KEYS: tuple[str, ...] = ("available_steps",)


class ScanOrder(enum.StrEnum):
    """Visiting order of the equatorial scan."""

    TSP = "tsp"  # one tour over all waypoints
    OUTWARD = "outward"  # bands of increasing distance from the V-scan's footprint


class ProcedureConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Everything the procedure's steps read (SI units; angles in degrees where named)."""

    # The setup (what a real installation knows).
    oct_from_base_guess: tuple[float, ...]  # 16, row-major: the drawing's registration
    fov_min_m: tuple[float, float, float]  # transpupillary OCT field of view (OCT frame)
    fov_max_m: tuple[float, float, float]
    cornea_index: float
    z_actuator_range_m: float | None = None  # deepest window start; None: no deeper volumes
    iris_thickness_m: float = 0.0
    seed: int = 0  # registration pose selection
    skip: tuple[str, ...] = ()
    preop_in_air: bool = False  # registration before the eye is placed
    compare_open_loop: bool = False  # the sweep again without the distance loop
    # Registration (step 0).
    registration_poses: int = 12
    kinematic_calibration: bool = True
    # Refractive calibration (step 1; the figures behind these in docs/calibration.md).
    refractive_steps: int = N_STEPS  # d3 steps of 50 um (paper: 20)
    # Tracker distances per d3 step: 30 A-scans (1.5 s) keep the index's own std
    # near 0.1 %, whose error the V-scan correction carries over ~8 mm of depth.
    refractive_distances_per_step: int = 30
    refractive_max_rel_std: float = 0.01  # the index fit's relative 1-sigma the step accepts
    # Passes over the d3 positions at most (zig-zag, backwards, ...): on moving
    # tissue the index's std falls with the number of transitions.
    refractive_max_passes: int = 3
    # Fibre offset (step 3).
    fiber_alpha_deg: float = 3.0
    fiber_poses: int = N_POSES  # paper: 20 pupillary poses
    # Equatorial scan (step 4).
    scan_alpha_deg: float = 3.0
    # The outward, self-correcting scan is opt-in until measured safe on the pig
    # (docs/planning.md "outward scan").
    scan_order: ScanOrder = ScanOrder.TSP
    scan_band_width_m: float | None = None  # None: from the waypoints' spread
    scan_standoff_correction: bool = False
    scan_max_waypoints: int = 10_000
    # Cleaning (step 6).
    cleaning: dict[str, Any] = msgspec.field(default_factory=dict)  # CleaningConfig overrides
    cleaning_max_s: float | None = None  # truncate the sweep (tests, --quick)
    axial_correction: bool = True

    def __post_init__(self) -> None:
        if len(self.oct_from_base_guess) != 16:
            raise ValueError(f"oct_from_base_guess: expected 16 values, got "
                             f"{len(self.oct_from_base_guess)}")
        unknown = sorted(set(self.skip) - set(STEPS))
        if unknown:
            raise ValueError(f"skip: unknown steps {unknown}")
        if not 1 <= self.refractive_max_passes <= 10:
            raise ValueError(f"refractive_max_passes: expected 1..10, got "
                             f"{self.refractive_max_passes}")

    @classmethod
    def from_dict(cls, config: dict[str, Any]) -> ProcedureConfig:
        """The config from its JSON object; ``ValueError`` naming the bad key."""
        data = {k: v for k, v in config.items() if k not in RETIRED_KEYS}
        try:
            return msgspec.convert(data, cls)
        except msgspec.ValidationError as exc:
            raise ValueError(f"procedure config: {exc}") from exc
