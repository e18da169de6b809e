"""Tissue motion: where the eye is displaced to at time ``t``.

The phantom sits on a stage and does not move (paper Sec. II-C); the ex-vivo
pig eye moves under pressure control and tool contact (Sec. VI-C: "to account
for tissue movement during polishing"). The paper gives no figures for this
motion, so the model is deliberately simple and its parameters are scenario
inputs: a sinusoid of ``amplitude_m`` at ``frequency_hz`` along ``direction``
(eye frame; random phase from the seed) plus an isotropic Ornstein-Uhlenbeck
drift with stationary standard deviation ``drift_m`` per axis and correlation
time ``drift_time_constant_s``.

The drift is sampled on a fixed time grid with the exact OU update and
interpolated linearly, so the path depends only on the seed, never on when or
how often it is queried. Queries may go back at most :data:`HISTORY_SAMPLES`
grid steps behind the newest query.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from capsule_actors.drivers.sim.scenario import MotionConfig
from numpy.typing import ArrayLike, NDArray

GRID_S = 0.01  # drift grid: 100 Hz, well above any plausible drift bandwidth
HISTORY_SAMPLES = 4096  # ~41 s of look-back for late consumers
MAX_GRID_STEPS_PER_QUERY = 100_000_000


class TissueMotion:
    """Displacement of the eye (eye frame, metres) as a function of time.

    Parameters
    ----------
    amplitude_m, frequency_hz : float
        Sinusoid amplitude (m, >= 0) and frequency (Hz, >= 0).
    direction : array_like, shape (3,)
        Sinusoid direction in the eye frame (normalised here; non-zero).
    drift_m, drift_time_constant_s : float
        OU stationary sigma per axis (m, >= 0) and correlation time (s, > 0).
    rng : numpy.random.Generator
        The motion stream (phase and drift increments).
    """

    def __init__(self, amplitude_m: float, frequency_hz: float, direction: ArrayLike,
                 drift_m: float, drift_time_constant_s: float,
                 rng: np.random.Generator) -> None:
        for name, v in (("amplitude_m", amplitude_m), ("frequency_hz", frequency_hz),
                        ("drift_m", drift_m)):
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected finite >= 0, got {v}")
        if not (math.isfinite(drift_time_constant_s) and drift_time_constant_s > 0):
            raise ValueError(f"drift_time_constant_s: expected > 0, got {drift_time_constant_s}")
        d = np.asarray(direction, dtype=np.float64)
        norm = float(np.linalg.norm(d)) if d.shape == (3,) else 0.0
        if not (math.isfinite(norm) and norm > 0):
            raise ValueError(f"direction: expected a non-zero (3,) vector, got {direction}")
        self.amplitude_m = float(amplitude_m)
        self.frequency_hz = float(frequency_hz)
        self.direction = d / norm
        self.drift_m = float(drift_m)
        self.drift_time_constant_s = float(drift_time_constant_s)
        self._rng = rng
        self.phase_rad = float(rng.uniform(0.0, 2.0 * math.pi))
        self._decay = math.exp(-GRID_S / self.drift_time_constant_s)
        self._kick = self.drift_m * math.sqrt(1.0 - self._decay**2)
        first = rng.normal(0.0, 1.0, 3) * self.drift_m  # start in the stationary state
        self._grid: deque[NDArray[np.float64]] = deque([first], maxlen=HISTORY_SAMPLES)
        self._last_index = 0  # grid index of self._grid[-1]

    @classmethod
    def from_config(cls, config: MotionConfig, rng: np.random.Generator) -> TissueMotion:
        """From the scenario's ``[motion]`` section."""
        return cls(config.amplitude_m, config.frequency_hz, config.direction, config.drift_m,
                   config.drift_time_constant_s, rng)

    @property
    def still(self) -> bool:
        """True when the eye never moves (amplitude and drift both zero)."""
        return self.amplitude_m == 0.0 and self.drift_m == 0.0

    def _grid_point(self, index: int) -> NDArray[np.float64]:
        while self._last_index < index:
            if index - self._last_index > MAX_GRID_STEPS_PER_QUERY:
                raise ValueError(f"query {index * GRID_S} s is too far ahead")
            nxt = self._grid[-1] * self._decay + self._rng.normal(0.0, 1.0, 3) * self._kick
            self._grid.append(nxt)
            self._last_index += 1
        back = self._last_index - index
        if back >= len(self._grid):
            raise ValueError(f"query {index * GRID_S:.3f} s is older than the kept history")
        return self._grid[-1 - back]

    def offset_m(self, t_s: float) -> NDArray[np.float64]:
        """Displacement (3,) of the eye at ``t_s`` (s, >= 0), in the eye frame."""
        if not (math.isfinite(t_s) and t_s >= 0):
            raise ValueError(f"t_s: expected finite >= 0, got {t_s}")
        wave = self.amplitude_m * math.sin(2.0 * math.pi * self.frequency_hz * t_s
                                           + self.phase_rad)
        out = self.direction * wave
        if self.drift_m > 0:
            i = math.floor(t_s / GRID_S)
            frac = t_s / GRID_S - i
            p0 = self._grid_point(i).copy()
            p1 = self._grid_point(i + 1)
            out = out + p0 + frac * (p1 - p0)
        return out
