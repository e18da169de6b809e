"""Kalman smoother for the tracker's tool-to-tissue distance.

A constant-velocity filter (filterpy ``KalmanFilter``) on the state
``[distance_m, velocity_m_s]``. The insertion joint is a known input: when
``d3`` advances by ``Δd3`` the tip moves ``Δd3`` along the fibre axis, so the
distance drops by exactly ``Δd3`` (paper Eq. 7: the tissue point lies on the
tool axis). The velocity state therefore carries only what the robot's own
insertion does not explain: tissue motion (pressure pulsation, deformation)
and the distance change from the lateral sweep over a curved capsule.

Gating
------
filterpy's ``mahalanobis`` is computed *after* ``update()`` and so cannot
gate. We gate on the pre-update residual ``y = z - H x⁻`` with
``S = H P⁻ Hᵀ + R``: a measurement with ``y² / S > gate_sigma²`` is rejected
and the filter only predicts. That rejects a garbage A-scan or a second tissue
entering the search window (a jump of hundreds of µm against a predicted
sigma of a few µm). While coasting, ``P`` grows with the process noise, so a
change that persists (about 0.25 s for a 0.7 mm jump with the default tuning)
is eventually accepted: the filter does not lock out a real obstacle forever,
and the supervisor holds motion while estimates are gated.

Tuning (SI)
-----------
* ``measurement_sigma_m`` = 5.6 µm: the A-scan precision measured in the paper
  (Sec. III-B, 30 repeated A-scans at one stage position).
* ``accel_sigma_m_s2`` = 2e-3 m/s²: a 20 µm, 1 Hz pressure pulsation has a peak
  acceleration of 20e-6 * (2π)² ≈ 0.8e-3 m/s²; a 2 mm/s sweep over a 5 mm
  radius capsule changes the distance at up to v²/R ≈ 0.8e-3 m/s²; the sum,
  rounded up, is the white-noise acceleration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

ASCAN_PRECISION_M = 5.6e-6  # paper Sec. III-B: repeatability of one A-scan distance
TISSUE_ACCEL_SIGMA_M_S2 = 2.0e-3  # see the module docstring for the arithmetic
MAX_GAP_S = 0.5  # 10 A-scan periods without data: the old estimate is meaningless
# After 10 rejected A-scans in a row (0.5 s) the prediction is no longer worth
# defending: re-initialise from the next measurement. The supervisor has been
# holding the arm since the 4th (SafetyLimits.gated_hold_count), and a
# re-acquired distance goes through the same interlocks as any other.
MAX_COAST = 10
INITIAL_VELOCITY_SIGMA_M_S = 1.0e-3  # tissue does not move faster than ~1 mm/s
assert INITIAL_VELOCITY_SIGMA_M_S > TISSUE_ACCEL_SIGMA_M_S2 * 0.05  # one period of accel


@dataclass(frozen=True)
class SmootherConfig:
    """Noise model and gate of the distance smoother (SI)."""

    measurement_sigma_m: float = ASCAN_PRECISION_M
    accel_sigma_m_s2: float = TISSUE_ACCEL_SIGMA_M_S2
    gate_sigma: float = 5.0
    max_gap_s: float = MAX_GAP_S
    max_coast: int = MAX_COAST

    def __post_init__(self) -> None:
        if self.max_coast < 1:
            raise ValueError(f"max_coast: expected >= 1, got {self.max_coast!r}")
        for name in ("measurement_sigma_m", "accel_sigma_m_s2", "gate_sigma", "max_gap_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a finite value > 0, got {value!r}")


@dataclass(frozen=True)
class SmootherState:
    """Filter state between measurements; ``initialised`` False until the first one."""

    x: NDArray[np.float64]  # (2,) distance_m, velocity_m_s
    p: NDArray[np.float64]  # (2, 2) covariance
    stamp_ns: int
    d3_m: float | None
    initialised: bool = False
    consecutive_rejects: int = 0
    accepted: int = 0
    rejected: int = 0

    @staticmethod
    def empty() -> SmootherState:
        return SmootherState(np.zeros(2), np.eye(2), 0, None)


@dataclass(frozen=True)
class SmootherOutput:
    distance_m: float
    velocity_m_s: float
    sigma_m: float
    gated: bool  # True: this measurement was rejected by the gate
    normalised_innovation: float  # |y| / sqrt(S) of the pre-update residual


def _filter(state: SmootherState, config: SmootherConfig) -> KalmanFilter:
    kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
    kf.x = state.x.reshape(2, 1).copy()
    kf.P = state.p.copy()
    kf.H = np.array([[1.0, 0.0]])
    kf.R = np.array([[config.measurement_sigma_m**2]])
    kf.B = np.array([[-1.0], [0.0]])  # insertion shortens the distance one for one
    return kf


def _initial(distance_m: float, stamp_ns: int, d3_m: float | None,
             config: SmootherConfig, prior: SmootherState) -> tuple[SmootherState, SmootherOutput]:
    p = np.diag([config.measurement_sigma_m**2, INITIAL_VELOCITY_SIGMA_M_S**2])
    state = SmootherState(np.array([distance_m, 0.0]), p, stamp_ns, d3_m, True, 0,
                          prior.accepted + 1, prior.rejected)
    return state, SmootherOutput(distance_m, 0.0, config.measurement_sigma_m, False, 0.0)


def smoother_step(state: SmootherState, distance_m: float, found: bool, stamp_ns: int,
                  config: SmootherConfig, d3_m: float | None = None,
                  input_sigma_m: float = 0.0) -> tuple[SmootherState, SmootherOutput]:
    """Fold one tracker distance into the filter.

    Parameters
    ----------
    state : SmootherState
        The previous state (not modified).
    distance_m : float
        Tracker distance (physical, m). Ignored (predict only) when ``found``
        is False or it is not finite.
    found : bool
        The tracker's flag: False means it held its previous value.
    stamp_ns : int
        Acquisition time of the A-scan (ns); must not go backwards.
    config : SmootherConfig
    d3_m : float, optional
        Measured insertion at that time; its change since the last call is the
        known input. None: no input (the robot is assumed still).
    input_sigma_m : float
        1-sigma of the distance change the input does not explain since the
        last call (m): when the arm also rotated, the tip swept sideways over
        a curved surface, which changes the distance by up to the sweep.

    Returns
    -------
    (SmootherState, SmootherOutput)
    """
    if d3_m is not None and not math.isfinite(d3_m):
        raise ValueError(f"d3_m: expected finite, got {d3_m!r}")
    if not (math.isfinite(input_sigma_m) and input_sigma_m >= 0):
        raise ValueError(f"input_sigma_m: expected finite >= 0, got {input_sigma_m!r}")
    usable = bool(found) and math.isfinite(distance_m)
    stale = (stamp_ns - state.stamp_ns) * 1e-9 > config.max_gap_s
    if not state.initialised or stale or (usable and state.consecutive_rejects >= config.max_coast):
        if not usable:
            return state, SmootherOutput(math.nan, math.nan, math.inf, True, math.nan)
        return _initial(distance_m, stamp_ns, d3_m, config, state)
    dt_s = (stamp_ns - state.stamp_ns) * 1e-9
    if dt_s < 0:
        raise ValueError(f"stamp_ns went backwards by {-dt_s:.6f} s")
    kf = _filter(state, config)
    kf.F = np.array([[1.0, dt_s], [0.0, 1.0]])
    kf.Q = Q_discrete_white_noise(2, dt=max(dt_s, 1e-6), var=config.accel_sigma_m_s2**2)
    kf.Q[0, 0] += input_sigma_m**2
    u = 0.0 if d3_m is None or state.d3_m is None else d3_m - state.d3_m
    kf.predict(u=np.array([[u]]))
    d3_next = state.d3_m if d3_m is None else d3_m
    s = float(kf.P[0, 0]) + config.measurement_sigma_m**2  # H P⁻ Hᵀ + R
    if not usable:
        return _coast(state, kf, stamp_ns, d3_next, math.nan)
    y = distance_m - float(kf.x[0, 0])  # pre-update residual
    nis = abs(y) / math.sqrt(s)
    if nis > config.gate_sigma:
        return _coast(state, kf, stamp_ns, d3_next, nis)
    kf.update(np.array([[distance_m]]))
    new = SmootherState(kf.x.ravel().copy(), kf.P.copy(), stamp_ns, d3_next, True, 0,
                        state.accepted + 1, state.rejected)
    return new, _output(new, False, nis)


def _coast(state: SmootherState, kf: KalmanFilter, stamp_ns: int, d3_m: float | None,
           nis: float) -> tuple[SmootherState, SmootherOutput]:
    new = SmootherState(kf.x.ravel().copy(), kf.P.copy(), stamp_ns, d3_m, True,
                        state.consecutive_rejects + 1, state.accepted, state.rejected + 1)
    return new, _output(new, True, nis)


def _output(state: SmootherState, gated: bool, nis: float) -> SmootherOutput:
    return SmootherOutput(float(state.x[0]), float(state.x[1]), math.sqrt(float(state.p[0, 0])),
                          gated, nis)
