"""Outer-loop distance controller on the insertion joint d3 (paper Sec. VI-D).

The arm's motor PID (the inner loop, ``G_d3``) runs at 1 kHz with an 18 Hz
bandwidth and follows a d3 position set-point. The outer loop ``C_d`` runs at
10 Hz on the smoothed A-scan distance ``d`` and adds a PI correction to the
trajectory's feed-forward insertion::

    e        = d - d*                 (positive: too far from the tissue)
    d3_cmd   = d3_ff + Kp e + Ki Σ e T

Inserting (d3 up) shortens the distance one for one, so the plant from the
correction to ``d`` is ``-G_d3`` delayed by the A-scan latency; the sign above
makes the loop negative feedback.

* Ziegler–Nichols: :func:`ultimate_gain` finds the ultimate gain and period
  of that loop model under proportional control (phase crossover of
  ``e^{-s(L + T/2)} / (τ s + 1)``, the ZOH modelled as half a period of delay),
  and :func:`ziegler_nichols_pi` applies the classic PI rule
  ``Kp = 0.45 Ku, Ti = Tu / 1.2``.
* Anti-windup: conditional integration; the integral only moves when the
  correction is not clamped, or when the error drives it out of the clamp.
* Output limits: the correction is clamped to ``±correction_limit_m``, the
  command to ``[d3_min_m, d3_max_m]`` and its change per period to
  ``rate_limit_m_s * T``.

Everything here is pure: state in, new state out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import brentq

from capsule_actors.safety import ASCAN_PERIOD_S

OUTER_PERIOD_S = 0.1  # paper: the distance loop runs at 10 Hz
INNER_BANDWIDTH_HZ = 18.0  # paper: motor PID bandwidth
# Measurement latency: half an A-scan of averaging (the mean age of the lines)
# plus up to one A-scan period before the controller samples it.
MEASUREMENT_DELAY_S = 1.5 * ASCAN_PERIOD_S
SETPOINT_M = 1.0e-3  # paper: 1 mm safe stand-off during cleaning
assert OUTER_PERIOD_S >= 2 * ASCAN_PERIOD_S  # at least two fresh A-scans per control step


@dataclass(frozen=True)
class LoopModel:
    """What the outer loop sees: inner loop as a first-order lag plus a delay."""

    inner_bandwidth_hz: float = INNER_BANDWIDTH_HZ
    delay_s: float = MEASUREMENT_DELAY_S
    period_s: float = OUTER_PERIOD_S

    def __post_init__(self) -> None:
        for name in ("inner_bandwidth_hz", "period_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected finite > 0, got {v!r}")
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0):
            raise ValueError(f"delay_s: expected finite >= 0, got {self.delay_s!r}")

    @property
    def tau_s(self) -> float:
        return 1.0 / (2.0 * math.pi * self.inner_bandwidth_hz)

    @property
    def total_delay_s(self) -> float:
        return self.delay_s + self.period_s / 2.0  # ZOH ≈ half a sample of delay

    def response(self, omega_rad_s: float) -> complex:
        """Frequency response of the plant magnitude (sign of the loop excluded)."""
        return complex(np.exp(-1j * omega_rad_s * self.total_delay_s)
                       / (1j * omega_rad_s * self.tau_s + 1.0))


@dataclass(frozen=True)
class PIGains:
    kp: float  # m of correction per m of error
    ki_per_s: float  # m of correction per (m·s) of integrated error

    def __post_init__(self) -> None:
        if not (math.isfinite(self.kp) and self.kp >= 0):
            raise ValueError(f"kp: expected finite >= 0, got {self.kp!r}")
        if not (math.isfinite(self.ki_per_s) and self.ki_per_s >= 0):
            raise ValueError(f"ki_per_s: expected finite >= 0, got {self.ki_per_s!r}")


def ultimate_gain(model: LoopModel) -> tuple[float, float]:
    """(Ku, Tu_s): proportional gain and period at the stability limit.

    The phase crossover solves ``ω L + atan(ω τ) = π``; ``Ku = 1/|P(jω)|``.
    """
    def phase_excess(omega: float) -> float:
        return omega * model.total_delay_s + math.atan(omega * model.tau_s) - math.pi

    hi = math.pi / model.total_delay_s if model.total_delay_s > 0 else 1e6
    # At ω = π/L the delay alone gives -π; the lag adds more, so the crossover is below.
    omega = brentq(phase_excess, 1e-6, hi * (1 + 1e-9))
    ku = 1.0 / abs(model.response(omega))
    return ku, 2.0 * math.pi / omega


def ziegler_nichols_pi(model: LoopModel) -> PIGains:
    """Classic Ziegler–Nichols PI: ``Kp = 0.45 Ku``, ``Ti = Tu / 1.2``."""
    ku, tu = ultimate_gain(model)
    kp = 0.45 * ku
    ti = tu / 1.2
    return PIGains(kp=kp, ki_per_s=kp / ti)


@dataclass(frozen=True)
class DistanceControllerConfig:
    gains: PIGains
    setpoint_m: float = SETPOINT_M
    period_s: float = OUTER_PERIOD_S
    correction_limit_m: float = 5.0e-3  # the PI never moves d3 more than 5 mm off the plan
    rate_limit_m_s: float = 2.0e-3  # d3 speed the outer loop may ask for
    d3_min_m: float = 0.0
    d3_max_m: float = 0.025
    # "observer": the correction follows the measured feed-forward error
    # (:func:`ff_error_step`); "pi": the PI on the delayed distance (:func:`pi_step`).
    structure: str = "observer"
    observer_gain: float = 0.8  # fraction of the remaining feed-forward error taken per estimate
    deadband_sigmas: float = 1.0  # residuals within this many estimate sigmas move nothing

    def __post_init__(self) -> None:
        for name in ("setpoint_m", "period_s", "correction_limit_m", "rate_limit_m_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected finite > 0, got {v!r}")
        if self.structure not in ("pi", "observer"):
            raise ValueError(f"structure: expected 'pi' or 'observer', got {self.structure!r}")
        if not (math.isfinite(self.observer_gain) and 0 < self.observer_gain <= 1):
            raise ValueError(f"observer_gain: expected in (0, 1], got {self.observer_gain!r}")
        if not (math.isfinite(self.deadband_sigmas) and self.deadband_sigmas >= 0):
            raise ValueError(f"deadband_sigmas: expected finite >= 0, "
                             f"got {self.deadband_sigmas!r}")
        if not self.d3_min_m < self.d3_max_m:
            raise ValueError(f"d3 limits: need d3_min_m < d3_max_m, got "
                             f"{self.d3_min_m!r}, {self.d3_max_m!r}")

    @staticmethod
    def default() -> DistanceControllerConfig:
        return DistanceControllerConfig(gains=ziegler_nichols_pi(LoopModel()))


@dataclass(frozen=True)
class PIState:
    integral_m_s: float = 0.0  # Σ e T
    last_command_m: float | None = None
    saturated: bool = False


@dataclass(frozen=True)
class ControlOutput:
    d3_command_m: float
    correction_m: float
    error_m: float
    saturated: bool


def pi_step(state: PIState, config: DistanceControllerConfig, distance_m: float,
            d3_feedforward_m: float, setpoint_m: float | None = None
            ) -> tuple[PIState, ControlOutput]:
    """One outer-loop period: new state and the d3 command.

    ``distance_m`` is the smoothed distance; ``d3_feedforward_m`` the planned
    insertion at this instant; ``setpoint_m`` overrides ``config.setpoint_m``.
    """
    if not math.isfinite(distance_m):
        raise ValueError(f"distance_m: expected finite, got {distance_m!r}")
    if not math.isfinite(d3_feedforward_m):
        raise ValueError(f"d3_feedforward_m: expected finite, got {d3_feedforward_m!r}")
    target = config.setpoint_m if setpoint_m is None else setpoint_m
    g = config.gains
    error = distance_m - target
    trial_integral = state.integral_m_s + error * config.period_s
    raw = g.kp * error + g.ki_per_s * trial_integral
    lim = config.correction_limit_m
    correction = min(max(raw, -lim), lim)
    clamped = correction != raw
    # Conditional integration: keep the old integral if it would deepen saturation.
    integral = state.integral_m_s if clamped and raw * error > 0 else trial_integral
    command = d3_feedforward_m + correction
    if state.last_command_m is not None:
        step = config.rate_limit_m_s * config.period_s
        limited = min(max(command, state.last_command_m - step), state.last_command_m + step)
        if limited != command:
            clamped = True
            if error * (command - limited) > 0:  # the rate limit withheld motion: do not wind up
                integral = state.integral_m_s
            command = limited
    bounded = min(max(command, config.d3_min_m), config.d3_max_m)
    if bounded != command:
        clamped = True
        integral = state.integral_m_s
        command = bounded
    new = PIState(integral_m_s=integral, last_command_m=command, saturated=clamped)
    return new, ControlOutput(command, command - d3_feedforward_m, error, clamped)


def ff_error_step(correction_m: float, config: DistanceControllerConfig, distance_m: float,
                  d3_at_measurement_m: float, d3_feedforward_at_measurement_m: float,
                  sigma_m: float = 0.0, setpoint_m: float | None = None) -> float:
    """Feed-forward-error observer: the new d3 correction from one distance estimate.

    The distance is ``d = D - d3`` (insertion shortens it one for one), and the
    feed-forward ``d3_ff`` was planned so that the *modelled* ``D`` gives the
    set-point. What the model got wrong, at the time the A-scan saw the tissue::

        E = d - d* + (d3 - d3_ff)        (both d3 at the measurement time)

    is what the correction must add to ``d3_ff``; it does not depend on what
    the loop commanded since, so the A-scan and smoother latency and the inner
    loop's lag are not in a feedback loop any more (the PI on the delayed
    distance is, and at Ziegler-Nichols gains it rings). The correction moves
    ``observer_gain`` of the way to ``E``, less a deadband of
    ``deadband_sigmas * sigma_m`` (the estimate's own noise: where the
    feed-forward is already good the loop adds no noise of its own), clamped
    to ``±correction_limit_m``. Rate and d3 limits are the caller's (as for the PI).
    """
    for name, v in (("correction_m", correction_m), ("distance_m", distance_m),
                    ("d3_at_measurement_m", d3_at_measurement_m),
                    ("d3_feedforward_at_measurement_m", d3_feedforward_at_measurement_m)):
        if not math.isfinite(v):
            raise ValueError(f"{name}: expected finite, got {v!r}")
    if not (math.isfinite(sigma_m) and sigma_m >= 0):
        raise ValueError(f"sigma_m: expected finite >= 0, got {sigma_m!r}")
    target = config.setpoint_m if setpoint_m is None else setpoint_m
    ff_error = distance_m - target + (d3_at_measurement_m - d3_feedforward_at_measurement_m)
    residual = ff_error - correction_m
    band = config.deadband_sigmas * sigma_m
    excess = math.copysign(max(abs(residual) - band, 0.0), residual)
    lim = config.correction_limit_m
    return min(max(correction_m + config.observer_gain * excess, -lim), lim)


def reset_to(state: PIState, d3_m: float) -> PIState:
    """Bumpless start: clear the integral and take the current d3 as the last command."""
    if not math.isfinite(d3_m):
        raise ValueError(f"d3_m: expected finite, got {d3_m!r}")
    return replace(state, integral_m_s=0.0, last_command_m=d3_m, saturated=False)


@dataclass(frozen=True)
class InnerLoop:
    """Discrete model of the motor PID closed loop (first order, 18 Hz), for simulation.

    ``step(d3_m, command_m, dt_s)`` returns the new d3 after ``dt_s`` with the
    exact zero-order-hold response of ``1 / (τ s + 1)``.
    """

    bandwidth_hz: float = INNER_BANDWIDTH_HZ

    def step(self, d3_m: float, command_m: float, dt_s: float) -> float:
        tau = 1.0 / (2.0 * math.pi * self.bandwidth_hz)
        a = math.exp(-dt_s / tau)
        return a * d3_m + (1.0 - a) * command_m


def step_towards(q: np.ndarray, target: np.ndarray, velocity: np.ndarray, dt_s: float
                 ) -> np.ndarray:
    """Move joints ``q`` toward ``target`` for ``dt_s`` so that every joint arrives at
    the same time, none faster than its ``velocity`` (synchronised linear motion)."""
    q = np.asarray(q, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    velocity = np.asarray(velocity, dtype=np.float64)
    if not (q.shape == target.shape == velocity.shape):
        raise ValueError(f"shapes differ: {q.shape}, {target.shape}, {velocity.shape}")
    if not (dt_s > 0 and np.all(velocity > 0)):
        raise ValueError("dt_s and velocity must be > 0")
    delta = target - q
    time_needed = float(np.max(np.abs(delta) / velocity))
    if time_needed <= dt_s:
        return target.copy()
    return q + delta * (dt_s / time_needed)


def interpolate_trajectory(trajectory: np.ndarray, t_s: float) -> np.ndarray:
    """Joints at time ``t_s`` of a (k, 5) trajectory ``t_s, q1..q4`` (linear; clamped)."""
    traj = np.asarray(trajectory, dtype=np.float64)
    if traj.ndim != 2 or traj.shape[1] != 5 or traj.shape[0] < 1:
        raise ValueError(f"trajectory: expected (k >= 1, 5), got {traj.shape}")
    return np.array([np.interp(t_s, traj[:, 0], traj[:, j]) for j in range(1, 5)])
