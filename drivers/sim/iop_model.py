"""Intraocular pressure under the IOP controller: first-order response plus sensor noise.

The paper keeps IOP under active control during cleaning (Sec. VI-A, the
system of its reference [lai2024add]). The closed loop is modelled as a
first-order lag of time constant ``time_constant_s`` from the set-point (plus
any disturbance, e.g. an occluded line or a leak) to the true pressure, and a
pressure sensor with white Gaussian noise of ``noise_pa``. The true pressure is
advanced with the exact exponential update, so the result does not depend on
how often it is read; disturbances must be applied piecewise (advance to each
change, then continue).
"""

from __future__ import annotations

import math

import numpy as np

MAX_TARGET_PA = 10_000.0  # ~75 mmHg: above any clinical infusion pressure


class IOPModel:
    """True IOP and its noisy sensor.

    Parameters
    ----------
    target_pa, initial_pa : float
        Controller set-point and pressure at ``t = 0`` (Pa, gauge).
    time_constant_s : float
        Closed-loop time constant (s), > 0.
    noise_pa : float
        Sensor noise standard deviation (Pa), >= 0.
    rng : numpy.random.Generator
        Stream for the sensor noise.
    """

    def __init__(self, target_pa: float, initial_pa: float, time_constant_s: float,
                 noise_pa: float, rng: np.random.Generator) -> None:
        _check_target(target_pa, "target_pa")
        _check_target(initial_pa, "initial_pa")
        if not (math.isfinite(time_constant_s) and time_constant_s > 0):
            raise ValueError(f"time_constant_s: expected > 0, got {time_constant_s}")
        if not (math.isfinite(noise_pa) and noise_pa >= 0):
            raise ValueError(f"noise_pa: expected >= 0, got {noise_pa}")
        self.target_pa = float(target_pa)
        self.pressure_pa = float(initial_pa)
        self.time_constant_s = float(time_constant_s)
        self.noise_pa = float(noise_pa)
        self.t_s = 0.0
        self._rng = rng

    def set_target(self, target_pa: float) -> None:
        """New set-point (takes effect from the current model time)."""
        _check_target(target_pa, "target_pa")
        self.target_pa = float(target_pa)

    def advance_to(self, t_s: float, disturbance_pa: float = 0.0) -> None:
        """Advance the true pressure to ``t_s`` with a constant disturbance.

        The pressure relaxes towards ``target_pa + disturbance_pa``:
        ``p(t) = p_inf + (p0 - p_inf) exp(-(t - t0) / tau)``.
        """
        if not math.isfinite(t_s) or t_s < self.t_s:
            raise ValueError(f"t_s: {t_s} is before the model time {self.t_s}")
        if not math.isfinite(disturbance_pa):
            raise ValueError(f"disturbance_pa: expected finite, got {disturbance_pa}")
        p_inf = self.target_pa + disturbance_pa
        decay = math.exp(-(t_s - self.t_s) / self.time_constant_s)
        self.pressure_pa = p_inf + (self.pressure_pa - p_inf) * decay
        self.t_s = t_s

    def read_pa(self) -> float:
        """One sensor reading of the current true pressure (Pa)."""
        return self.pressure_pa + float(self._rng.normal(0.0, self.noise_pa))


def _check_target(value: float, name: str) -> None:
    if not (math.isfinite(value) and 0.0 <= value <= MAX_TARGET_PA):
        raise ValueError(f"{name}: {value} Pa outside 0..{MAX_TARGET_PA:g}")
