"""Ground-truth records the simulated devices keep (for tests and evaluation only)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class AScanTruth:
    """What was really there when A-scan ``seq`` was acquired (for evaluation)."""

    seq: int
    stamp_ns: int
    t_mid_s: float
    fiber_origin_m: NDArray[np.float64]
    fiber_direction: NDArray[np.float64]
    true_distance_m: float
    true_optical_distance_m: float
    surface_kind: str
    faults: tuple[str, ...]


@dataclass(frozen=True)
class VolumeTruth:
    """What was really there when volume ``seq`` was acquired."""

    seq: int
    stamp_ns: int
    t_mid_s: float
    oct_from_tool: NDArray[np.float64]
    imaged: bool  # False when the switch was not on the transpupillary channel
    faults: tuple[str, ...]
