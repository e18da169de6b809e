"""The arm's inner position loop: per-axis motor + inertia under a discrete PID.

Paper Sec. VI-C: the inner loop ``G_d3`` "is the closed-loop motor PID
controller which runs at 1 kHz and has a bandwidth of 18 Hz". This module
models every axis of the arm (theta1, theta2, d3, theta4) and of the XYZ stage
the same way:

* **Plant** - a DC motor driving an inertia with viscous damping, reduced to
  the joint: ``tau_m v' = K u - v``, ``x' = v``, with normalised drive
  ``u in [-1, 1]``, mechanical time constant ``tau_m`` and no-load speed
  ``K`` (axis units / s). Discretised exactly (zero-order hold) at the loop
  rate.
* **Profile** - the controller does not jump to a new target: a set-point
  generator ramps the profile towards it at the axis speed limit (half the
  motor's no-load speed, so the PID keeps drive headroom). The following
  error is profile minus actual, as a motion controller reports it.
* **PID** - ``u = (kp e + ki integral(e) - kd dy_f/dt) / K`` on the encoder
  reading ``y`` (derivative on measurement through a first-order filter, no
  kick on target changes), integration stopped while the drive saturates
  (anti-windup). Gains come from pole placement on the continuous loop,
  ``(s + w)(s^2 + 2 zeta w s + w^2)``, with ``w`` found by bisection so that
  the *discrete* closed loop (including the filter and the one-sample
  structure) has its -3 dB point at the requested bandwidth.
* **Encoder** - readings are quantised to the resolution (paper: 1 µm per
  link); the loop closes on the quantised value.

Everything is pure numpy: the simulated robot driver steps this model on the
virtual clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray

from capsule_actors.kinematics import JointLimits

N_ARM = 4
N_AXES = 7  # theta1, theta2, d3, theta4, stage x, y, z
AXIS_NAMES: tuple[str, ...] = ("theta1", "theta2", "d3", "theta4", "stage_x", "stage_y",
                               "stage_z")
STAGE_TRAVEL_M = 50e-3  # MOXYZ-02-100-100-100: 100 mm travel, centred on zero
ZETA = 0.9  # damping of the placed complex pole pair
HEADROOM = 2.0  # motor no-load speed / profile speed limit
MAX_STEPS_PER_CALL = 10_000_000  # ~2.8 h of 1 kHz steps in one advance is a bug
_BISECT_ITERATIONS = 40  # bracket / 2^40: far below any meaningful Hz

assert HEADROOM > 1.0


@dataclass(frozen=True)
class ServoDesign:
    """A tuned inner loop (normalised gains: multiply by 1/K for an axis)."""

    rate_hz: float
    motor_time_constant_s: float
    omega_rad_s: float
    kp: float
    ki: float
    kd: float
    derivative_filter_s: float

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz


def _discrete_matrices(design: ServoDesign) -> tuple[NDArray, NDArray, NDArray]:
    """State-space ``(A, B, C)`` of one linear (unsaturated) loop, ``K = 1``.

    State ``[x, v, integral, y_filtered]``; input: the profile ``r``; output:
    ``x``. Built by probing :func:`_linear_step` with unit vectors so the
    matrices are exactly the time-domain update.
    """
    a = np.zeros((4, 4))
    for i in range(4):
        s = np.zeros(4)
        s[i] = 1.0
        a[:, i] = _linear_step(design, s, 0.0)
    b = _linear_step(design, np.zeros(4), 1.0)
    c = np.array([1.0, 0.0, 0.0, 0.0])
    return a, b, c


def _linear_step(design: ServoDesign, state: NDArray, r: float) -> NDArray:
    """One loop period without saturation or quantisation (K = 1)."""
    x, v, integ, yf = state
    dt, tau = design.dt_s, design.motor_time_constant_s
    alpha = dt / (design.derivative_filter_s + dt)
    yf_new = yf + alpha * (x - yf)
    e = r - x
    integ_new = integ + e * dt
    u = design.kp * e + design.ki * integ_new - design.kd * (yf_new - yf) / dt
    a = math.exp(-dt / tau)
    v_new = a * v + (1.0 - a) * u
    x_new = x + tau * (1.0 - a) * v + (dt - tau * (1.0 - a)) * u
    return np.array([x_new, v_new, integ_new, yf_new])


def closed_loop_gain(design: ServoDesign, frequency_hz: ArrayLike) -> NDArray[np.float64]:
    """``|X/R|`` of the discrete closed loop at ``frequency_hz`` (analytic)."""
    f = np.atleast_1d(np.asarray(frequency_hz, dtype=np.float64))
    a, b, c = _discrete_matrices(design)
    z = np.exp(2j * np.pi * f * design.dt_s)
    eye = np.eye(4)
    return np.array([abs(c @ np.linalg.solve(zi * eye - a, b)) for zi in z])


def _gains(omega: float, tau: float) -> tuple[float, float, float]:
    # tau s^3 + (1 + kd) s^2 + kp s + ki  =  tau (s + w)(s^2 + 2 zeta w s + w^2)
    kd = (1.0 + 2.0 * ZETA) * omega * tau - 1.0
    kp = (2.0 * ZETA + 1.0) * omega**2 * tau
    ki = omega**3 * tau
    return kp, ki, kd


def _minus_3db_hz(design: ServoDesign) -> float:
    """First frequency where the closed-loop gain falls below 1/sqrt(2)."""
    nyquist = 0.5 * design.rate_hz
    f = np.geomspace(0.05, 0.95 * nyquist, 400)
    g = closed_loop_gain(design, f)
    below = np.nonzero(g < 1.0 / math.sqrt(2.0))[0]
    if below.size == 0:
        return math.inf
    i = int(below[0])
    if i == 0:
        return float(f[0])
    lo, hi = f[i - 1], f[i]
    for _ in range(40):  # refine the crossing
        mid = math.sqrt(lo * hi)
        if closed_loop_gain(design, mid)[0] < 1.0 / math.sqrt(2.0):
            hi = mid
        else:
            lo = mid
    return float(math.sqrt(lo * hi))


@lru_cache(maxsize=32)
def design_servo(rate_hz: float, bandwidth_hz: float, motor_time_constant_s: float) -> ServoDesign:
    """Tune the PID so the discrete closed loop's -3 dB bandwidth is ``bandwidth_hz``.

    Parameters
    ----------
    rate_hz : float
        Loop rate (paper: 1000 Hz).
    bandwidth_hz : float
        Target closed-loop -3 dB bandwidth (paper: 18 Hz); at most rate / 10.
    motor_time_constant_s : float
        Mechanical time constant of motor + load.

    Raises
    ------
    ValueError
        Bad arguments, or no stable design reaches the bandwidth.
    """
    for name, v in (("rate_hz", rate_hz), ("bandwidth_hz", bandwidth_hz),
                    ("motor_time_constant_s", motor_time_constant_s)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name}: expected a finite positive value, got {v}")
    if bandwidth_hz * 10.0 > rate_hz:
        raise ValueError(f"bandwidth_hz: {bandwidth_hz} exceeds rate_hz / 10")
    tau = motor_time_constant_s
    filter_s = 1.0 / (2.0 * math.pi * min(10.0 * bandwidth_hz, 0.25 * rate_hz))

    def make(omega: float) -> ServoDesign:
        kp, ki, kd = _gains(omega, tau)
        return ServoDesign(rate_hz, tau, omega, kp, ki, kd, filter_s)

    # kd >= 0 needs omega >= 1 / ((1 + 2 zeta) tau); search up to the loop rate.
    lo = 1.0 / ((1.0 + 2.0 * ZETA) * tau)
    hi = 2.0 * math.pi * bandwidth_hz * 4.0
    if _minus_3db_hz(make(lo)) > bandwidth_hz:
        lo = 2.0 * math.pi * bandwidth_hz / 50.0
    if not _minus_3db_hz(make(hi)) > bandwidth_hz:
        raise ValueError(f"bandwidth_hz: {bandwidth_hz} Hz not reachable at {rate_hz} Hz")
    for _ in range(_BISECT_ITERATIONS):
        mid = 0.5 * (lo + hi)
        if _minus_3db_hz(make(mid)) < bandwidth_hz:
            lo = mid
        else:
            hi = mid
    design = make(0.5 * (lo + hi))
    a, _b, _c = _discrete_matrices(design)
    if not np.all(np.abs(np.linalg.eigvals(a)) < 1.0):
        raise ValueError("design_servo: the tuned loop is not stable")
    return design


def quantize(values: ArrayLike, resolution: ArrayLike) -> NDArray[np.float64]:
    """Encoder reading: ``values`` rounded to a multiple of ``resolution``."""
    v = np.asarray(values, dtype=np.float64)
    r = np.asarray(resolution, dtype=np.float64)
    return np.round(v / r) * r


class ArmModel:
    """Seven axes (4 joints + XYZ stage) under the inner loop; SI units per axis.

    Parameters
    ----------
    design : ServoDesign
        The tuned loop shared by every axis.
    speed_limit : array_like, shape (7,)
        Profile speed limit per axis (rad/s or m/s); the motor's no-load speed
        is ``HEADROOM`` times this.
    resolution : array_like, shape (7,)
        Encoder resolution per axis (rad or m).
    initial : array_like, shape (7,)
        Power-up position (also the first target).
    lower, upper : array_like, shape (7,)
        Hard travel limits; targets are clipped to them.
    """

    def __init__(self, design: ServoDesign, speed_limit: ArrayLike, resolution: ArrayLike,
                 initial: ArrayLike, lower: ArrayLike, upper: ArrayLike) -> None:
        self.design = design
        self.speed_limit = _vec7(speed_limit, "speed_limit", positive=True)
        self.resolution = _vec7(resolution, "resolution", positive=True)
        self.lower = _vec7(lower, "lower")
        self.upper = _vec7(upper, "upper")
        if not np.all(self.lower < self.upper):
            raise ValueError("lower must be < upper on every axis")
        x0 = _vec7(initial, "initial")
        if not np.all((x0 >= self.lower) & (x0 <= self.upper)):
            raise ValueError(f"initial: {x0} outside the travel limits")
        self.no_load_speed = HEADROOM * self.speed_limit
        self.position = x0.copy()
        self.velocity = np.zeros(N_AXES)
        self.integral = np.zeros(N_AXES)
        self.target = x0.copy()
        self.profile = x0.copy()
        self._y_filtered = quantize(x0, self.resolution)
        self.steps = 0
        dt, tau = design.dt_s, design.motor_time_constant_s
        self._a = math.exp(-dt / tau)
        self._alpha = dt / (design.derivative_filter_s + dt)

    @classmethod
    def for_arm(cls, design: ServoDesign, limits: JointLimits, stage_speed_m_s: float,
                length_resolution_m: float, angle_resolution_rad: float,
                initial_joints: ArrayLike, initial_stage_m: ArrayLike) -> ArmModel:
        """The arm's four joints (limits from ``limits``) plus the XYZ stage."""
        init = np.concatenate([np.asarray(initial_joints, dtype=np.float64),
                               np.asarray(initial_stage_m, dtype=np.float64)])
        speed = np.concatenate([limits.velocity, np.full(3, stage_speed_m_s)])
        res = np.array([angle_resolution_rad, angle_resolution_rad, length_resolution_m,
                        angle_resolution_rad] + [length_resolution_m] * 3)
        lower = np.concatenate([limits.lower, np.full(3, -STAGE_TRAVEL_M)])
        upper = np.concatenate([limits.upper, np.full(3, STAGE_TRAVEL_M)])
        return cls(design, speed, res, init, lower, upper)

    # ---------------------------------------------------------------- commands

    def set_target(self, target: ArrayLike, axes: slice | None = None) -> None:
        """New target for all axes (shape (7,)) or for ``axes`` (clipped to travel)."""
        sl = slice(None) if axes is None else axes
        t = np.asarray(target, dtype=np.float64)
        if not np.all(np.isfinite(t)):
            raise ValueError(f"target: contains non-finite values {t}")
        self.target[sl] = np.clip(t, self.lower[sl], self.upper[sl])

    def hold(self) -> None:
        """Stop: target and profile jump to the current encoder reading."""
        y = self.encoder()
        self.target = y.copy()
        self.profile = y.copy()

    # ---------------------------------------------------------------- stepping

    def step(self, n: int, drive_scale: NDArray[np.float64] | None = None,
             jammed: NDArray[np.bool_] | None = None) -> None:
        """Advance ``n`` loop periods.

        ``drive_scale`` (7,) multiplies each axis's drive (1 = healthy, 0 = no
        torque); ``jammed`` (7,) axes are mechanically stuck (velocity 0).
        Axes are independent, so each is stepped as Python floats
        (:func:`_axis_steps`): bit-identical to :meth:`step_reference` and ~5x
        faster than numpy on 7-element arrays (``capsule-actors bench sim``).
        """
        if not 0 <= n <= MAX_STEPS_PER_CALL:
            raise ValueError(f"n: {n} outside 0..{MAX_STEPS_PER_CALL}")
        scale = np.ones(N_AXES) if drive_scale is None else drive_scale
        stuck = np.zeros(N_AXES, dtype=bool) if jammed is None else jammed
        d = self.design
        dt, tau = d.dt_s, d.motor_time_constant_s
        a = self._a
        kx = tau * (1.0 - a)
        gains = (d.kp, d.ki, d.kd, dt, a, self._alpha, kx, dt - kx)
        max_step = self.speed_limit * dt
        k = self.no_load_speed
        state = np.stack([self.profile, self.position, self.velocity, self.integral,
                          self._y_filtered]).tolist()
        for i in range(N_AXES):
            state[0][i], state[1][i], state[2][i], state[3][i], state[4][i] = _axis_steps(
                n, (state[0][i], state[1][i], state[2][i], state[3][i], state[4][i]),
                (float(self.target[i]), float(max_step[i]), float(self.resolution[i]),
                 float(k[i]), float(scale[i]), bool(stuck[i])), gains)
        self.profile, self.position, self.velocity, self.integral, self._y_filtered = (
            np.array(row) for row in state)
        self.steps += n

    def step_reference(self, n: int, drive_scale: NDArray[np.float64] | None = None,
                       jammed: NDArray[np.bool_] | None = None) -> None:
        """:meth:`step` on numpy arrays, one period at a time: the reference the
        scalar path is tested and benchmarked against."""
        if not 0 <= n <= MAX_STEPS_PER_CALL:
            raise ValueError(f"n: {n} outside 0..{MAX_STEPS_PER_CALL}")
        scale = np.ones(N_AXES) if drive_scale is None else drive_scale
        stuck = np.zeros(N_AXES, dtype=bool) if jammed is None else jammed
        d = self.design
        dt, tau = d.dt_s, d.motor_time_constant_s
        a, alpha = self._a, self._alpha
        kx = tau * (1.0 - a)
        ku = dt - kx
        max_step = self.speed_limit * dt
        k = self.no_load_speed
        for _ in range(n):
            self.profile = self.profile + np.clip(self.target - self.profile, -max_step, max_step)
            y = quantize(self.position, self.resolution)
            yf_new = self._y_filtered + alpha * (y - self._y_filtered)
            e = self.profile - y
            integ = self.integral + e * dt
            u = (d.kp * e + d.ki * integ - d.kd * (yf_new - self._y_filtered) / dt) / k
            saturated = np.abs(u) > 1.0
            # Anti-windup: keep the old integral where the drive saturates.
            self.integral = np.where(saturated & (np.sign(u) == np.sign(e)), self.integral, integ)
            u = np.clip(u, -1.0, 1.0) * scale
            self._y_filtered = yf_new
            x_new = self.position + kx * self.velocity + ku * k * u
            v_new = a * self.velocity + (1.0 - a) * k * u
            self.position = np.where(stuck, self.position, x_new)
            self.velocity = np.where(stuck, 0.0, v_new)
        self.steps += n

    # ---------------------------------------------------------------- readings

    def encoder(self) -> NDArray[np.float64]:
        """Quantised position readings (7,)."""
        return quantize(self.position, self.resolution)

    def following_error(self) -> NDArray[np.float64]:
        """Profile minus encoder reading per axis (7,), signed."""
        return self.profile - self.encoder()

    def settled(self, tolerance: ArrayLike | None = None) -> bool:
        """True once the profile reached the target and every axis is within tolerance."""
        tol = self.resolution if tolerance is None else np.asarray(tolerance, dtype=np.float64)
        return bool(np.all(self.profile == self.target)
                    and np.all(np.abs(self.encoder() - self.target) <= tol))


def _vec7(value: ArrayLike, name: str, positive: bool = False) -> NDArray[np.float64]:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (N_AXES,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: expected finite ({N_AXES},), got {v}")
    if positive and not np.all(v > 0):
        raise ValueError(f"{name}: expected positive values, got {v}")
    return v.copy()


def _axis_steps(n: int, state: tuple[float, float, float, float, float],
                axis: tuple[float, float, float, float, float, bool],
                gains: tuple[float, ...]) -> tuple[float, float, float, float, float]:
    """``n`` periods of one axis; state ``(profile, x, v, integral, y_filtered)``.

    The same IEEE operations in the same order as :meth:`ArmModel.step_reference`
    (numpy's rint is Python's round: half to even; a zero keeps its sign). Once
    a period leaves the state unchanged (an axis at rest on a count) the rest
    are skipped: the update is a pure function of the state and constants.
    """
    prof, x, v, integ, yf = state
    target, max_step, res, k, scale, stuck = axis
    kp, ki, kd, dt, a, alpha, kx, ku = gains
    ku_k, one_a_k = ku * k, (1.0 - a) * k
    for _ in range(n):
        diff = target - prof
        prof_new = prof + (max_step if diff > max_step else -max_step if diff < -max_step
                           else diff)
        q = x / res
        y = round(q) * res
        if y == 0.0:
            y = math.copysign(0.0, q) * res
        yf_new = yf + alpha * (y - yf)
        e = prof_new - y
        integ_new = integ + e * dt
        u = (kp * e + ki * integ_new - kd * (yf_new - yf) / dt) / k
        # Anti-windup: keep the old integral where the drive saturates.
        windup = (u > 1.0 and e > 0.0) or (u < -1.0 and e < 0.0)
        integ_new_kept = integ if windup else integ_new
        u = (1.0 if u > 1.0 else -1.0 if u < -1.0 else u) * scale
        if stuck:
            x_new, v_new = x, 0.0
        else:
            x_new = x + kx * v + ku_k * u
            v_new = a * v + one_a_k * u
        if (prof_new == prof and x_new == x and v_new == v and integ_new_kept == integ
                and yf_new == yf):
            break
        prof, x, v, integ, yf = prof_new, x_new, v_new, integ_new_kept, yf_new
    return prof, x, v, integ, yf
