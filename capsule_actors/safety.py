"""Safety interlock rules (pure): what the supervisor checks and how it reacts.

Every rule is a function of the latest observations, the limits and ``now``
returning :class:`Finding` s. A finding has a level:

======== ==========================================================================
level    supervisor reaction
======== ==========================================================================
info     recorded only
warn     *hold*: motion commands that move the tip further in (d3 up) or sideways
         are refused; the arm holds its measured position; clears by itself
retract  back out along the shaft (d3 down by ``retract_distance_m``, angles
         kept, so the shaft stays in the incision); motion is refused until the
         condition has been clear for ``retract_hold_s``
fault    retract, halt, and end the run as unsafe (CLI exit 1)
======== ==========================================================================

Rules: minimum tool-to-tissue distance, stale A-scan and stale joint-state
deadlines, filter gating (a second tissue or garbage in the window), joint
position and velocity limits of commands, following error (robot-reported,
and commanded vs measured: :func:`track_motion`, :func:`check_motion`, with
a stalled joint and a frozen encoder), robot-reported faults, the IOP band,
the optical-switch echo, and channel overflows.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from capsule_actors.kinematics import JointLimits
from capsule_actors.messages import JointCommand, JointState

PA_PER_MMHG = 133.322387415  # conventional millimetre of mercury


class Level(enum.StrEnum):
    """Severity of a finding, in order; the wire carries the value string (a
    plain "warn" compares equal to Level.WARN)."""

    INFO = "info"
    WARN = "warn"
    RETRACT = "retract"
    FAULT = "fault"


LEVELS: tuple[Level, ...] = tuple(Level)
_RANK = {name: i for i, name in enumerate(LEVELS)}
ASCAN_PERIOD_S = 0.05  # ~20 Hz A-scans (paper Sec. VI-D)
JOINT_PERIOD_S = 0.01  # joint states are polled at 100 Hz
IOP_PERIOD_S = 0.1  # pressure is polled at 10 Hz


def rank(level: str) -> int:
    """Order of a level (info < warn < retract < fault); -1 for "" (nothing)."""
    if level == "":
        return -1
    return _RANK[level]


def worst(levels: list[str] | tuple[str, ...]) -> str:
    """The most severe of ``levels`` ("" when empty)."""
    out = ""
    for level in levels:
        if rank(level) > rank(out):
            out = level
    return out


@dataclass(frozen=True)
class Finding:
    level: str
    reason: str  # a stable identifier: "distance_min", "ascan_stale", ...
    detail: str = ""

    def __post_init__(self) -> None:
        if self.level not in _RANK:
            raise ValueError(f"level: expected one of {LEVELS}, got {self.level!r}")


@dataclass(frozen=True)
class SafetyLimits:
    """Every interlock threshold, SI. Defaults derive from the paper's numbers."""

    # The distance loop holds 1 mm; 0.5 mm means it lost 50 % of its margin
    # (more than 10x the 47 µm tracking error the paper reports) -> hold; at
    # 0.25 mm (well under the 0.64 mm tool diameter) the tip is backed out.
    hold_distance_m: float = 0.5e-3
    min_distance_m: float = 0.25e-3
    # A-scans arrive every 50 ms: 3 missing periods -> hold, 10 -> retract.
    ascan_hold_s: float = 3 * ASCAN_PERIOD_S
    ascan_retract_s: float = 10 * ASCAN_PERIOD_S
    # 4 consecutive gated estimates (200 ms of ambiguity) -> hold.
    gated_hold_count: int = 4
    # Joint states every 10 ms: 10 missing periods is a dead encoder link -> fault.
    joint_stale_s: float = 10 * JOINT_PERIOD_S
    joint_limits: JointLimits = field(default_factory=JointLimits)
    velocity_margin: float = 1.05  # 5 % over the speed limit is a planning bug
    following_error_max_m: float = 200e-6  # scenario robot.following_error_limit_um
    # Encoder freeze: every reading bit-identical this long while the ramp moved.
    frozen_encoder_s: float = 0.2
    frozen_min_ramp_m: float = 10e-6  # ramp motion (tip) over the frozen run: 10 counts
    # Commanded vs measured (tip units: angles x the shaft's lever, docs/safety.md):
    # the measured joint must lie between where the set-point generator's ramp
    # was within the last ``follow_latency_s`` and the target. A normal phantom
    # run stays within 44 um, above 30 um for at most 40 ms.
    follow_latency_s: float = 0.05  # command and encoder latency tolerated (5 polls)
    divergence_fast_m: float = 100e-6
    divergence_fast_s: float = 0.05
    divergence_slow_m: float = 30e-6
    divergence_slow_s: float = 0.3
    # A joint that does not move when commanded: over stall_window_s the ramp
    # moved >= stall_min_motion_m (until follow_latency_s ago) and the reading
    # < stall_max_motion_m (2 counts).
    stall_window_s: float = 0.2
    stall_min_motion_m: float = 20e-6
    stall_max_motion_m: float = 2e-6
    iop_target_pa: float = 15.0 * PA_PER_MMHG
    iop_hold_band_pa: float = 5.0 * PA_PER_MMHG
    iop_retract_band_pa: float = 8.0 * PA_PER_MMHG
    # Pressure every 100 ms: 5 missing readings -> hold, 20 -> retract. The
    # IOP loop's time constant is seconds, so 0.5 s without a reading is not
    # yet danger, but the tool must not keep working in an eye whose
    # pressure nobody watches (a collapsing chamber moves the capsule).
    iop_stale_hold_s: float = 5 * IOP_PERIOD_S
    iop_stale_retract_s: float = 20 * IOP_PERIOD_S
    switch_echo_timeout_s: float = 0.1
    retract_distance_m: float = 2.0e-3
    retract_hold_s: float = 1.0
    # A hold that does not clear within 3 s escalates to a retract: the
    # ambiguity is not resolving by itself, and the tool should not wait close
    # to tissue (the procedure then restarts the step).
    hold_max_s: float = 3.0
    # One clock for a hold: a clear shorter than this (the retract's own settle
    # time) does not restart it, so a hold that flickers still times out.
    hold_clear_reset_s: float = 1.0
    # The inner loop overshoots a set-point by tens of um: a reading this far
    # past a limit is a transient, not a runaway (rad, rad, m, rad).
    joint_limit_tolerance: tuple[float, float, float, float] = (2e-3, 2e-3, 100e-6, 2e-3)
    # A retract never aims closer than this to d3's lower limit (overshoot room).
    retract_floor_margin_m: float = 0.2e-3

    def __post_init__(self) -> None:
        if not 0 < self.min_distance_m < self.hold_distance_m:
            raise ValueError("need 0 < min_distance_m < hold_distance_m")
        if not 0 < self.ascan_hold_s < self.ascan_retract_s:
            raise ValueError("need 0 < ascan_hold_s < ascan_retract_s")
        if not 0 < self.iop_hold_band_pa < self.iop_retract_band_pa:
            raise ValueError("need 0 < iop_hold_band_pa < iop_retract_band_pa")
        if not 0 < self.iop_stale_hold_s < self.iop_stale_retract_s:
            raise ValueError("need 0 < iop_stale_hold_s < iop_stale_retract_s")
        if not 0 < self.divergence_slow_m < self.divergence_fast_m:
            raise ValueError("need 0 < divergence_slow_m < divergence_fast_m")
        if not self.follow_latency_s < min(self.stall_window_s, self.frozen_encoder_s):
            raise ValueError("need follow_latency_s < stall_window_s and frozen_encoder_s")
        if not 0 <= self.stall_max_motion_m < self.stall_min_motion_m:
            raise ValueError("need 0 <= stall_max_motion_m < stall_min_motion_m")
        for name in ("joint_stale_s", "following_error_max_m", "switch_echo_timeout_s",
                     "retract_distance_m", "retract_hold_s", "frozen_encoder_s",
                     "hold_max_s", "hold_clear_reset_s", "follow_latency_s",
                     "divergence_fast_s", "divergence_slow_s", "stall_window_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected finite > 0, got {v!r}")
        if self.gated_hold_count < 1:
            raise ValueError("gated_hold_count must be >= 1")


def _age_s(now_ns: int, stamp_ns: int | None) -> float:
    return math.inf if stamp_ns is None else (now_ns - stamp_ns) * 1e-9


def check_distance(distance_m: float | None, consecutive_gated: int, ascan_stamp_ns: int | None,
                   now_ns: int, limits: SafetyLimits) -> list[Finding]:
    """Distance interlocks, used while the probe is in the eye and distance-guarded."""
    out: list[Finding] = []
    age = _age_s(now_ns, ascan_stamp_ns)
    if age > limits.ascan_retract_s:
        out.append(Finding("retract", "ascan_stale", f"last A-scan {age:.3f} s ago"))
    elif age > limits.ascan_hold_s:
        out.append(Finding("warn", "ascan_stale", f"last A-scan {age:.3f} s ago"))
    if distance_m is not None and math.isfinite(distance_m):
        if distance_m < limits.min_distance_m:
            out.append(Finding("retract", "distance_min",
                               f"{distance_m * 1e6:.0f} um < {limits.min_distance_m * 1e6:.0f} um"))
        elif distance_m < limits.hold_distance_m:
            out.append(Finding("warn", "distance_low", f"{distance_m * 1e6:.0f} um < "
                               f"{limits.hold_distance_m * 1e6:.0f} um"))
    if consecutive_gated >= limits.gated_hold_count:
        out.append(Finding("warn", "distance_gated",
                           f"{consecutive_gated} consecutive estimates rejected by the gate"))
    return out


def check_joint_state(state: JointState | None, now_ns: int, limits: SafetyLimits
                      ) -> list[Finding]:
    """Stale encoders, reported faults, following error, position outside limits."""
    if state is None:
        return [Finding("fault", "joint_stale", "no joint state received")]
    out: list[Finding] = []
    age = _age_s(now_ns, state.stamp_ns)
    if age > limits.joint_stale_s:
        out.append(Finding("fault", "joint_stale", f"last joint state {age:.3f} s ago"))
    if state.fault:
        out.append(Finding("fault", "robot_fault", state.fault))
    if abs(state.following_error_m) > limits.following_error_max_m:
        out.append(Finding("fault", "following_error",
                           f"{state.following_error_m * 1e6:.0f} um > "
                           f"{limits.following_error_max_m * 1e6:.0f} um"))
    q = joints_of(state)
    if not np.all(np.isfinite(q)):
        out.append(Finding("fault", "joint_invalid", "non-finite encoder reading"))
    else:
        tol = np.asarray(limits.joint_limit_tolerance)
        lo, hi = limits.joint_limits.lower - tol, limits.joint_limits.upper + tol
        if not bool(np.all((q >= lo) & (q <= hi))):
            out.append(Finding("retract", "joint_limit",
                               f"measured position outside the joint limits: {q.tolist()}"))
    return out


# ------------------------------------------------------------------ motion tracking

MIN_LEVER_M = 5e-3  # angles are judged at the tip, at least 5 mm from the RCM (as the robot)
TRACK_HISTORY_LEN = 64  # joint states kept: 0.64 s at 100 Hz, beyond every window here


@dataclass(frozen=True)
class MotionTrack:
    """What the supervisor expects the arm to do (pure state, updated per joint state).

    ``profile``: the set-point generator's ramp towards ``target`` at the
    velocity limits, as the robot's controller runs it; ``history``: recent
    ``(stamp_ns, measured (4,), profile (4,))``; ``fast_since_ns`` /
    ``slow_since_ns``: since when the divergence has exceeded each threshold.
    """

    target: tuple[float, ...] | None = None
    profile: tuple[float, ...] | None = None
    history: tuple[tuple[int, tuple[float, ...], tuple[float, ...]], ...] = ()
    fast_since_ns: int | None = None
    slow_since_ns: int | None = None
    divergence_m: float = 0.0
    frozen_since_ns: int | None = None


def _lever(q: np.ndarray) -> np.ndarray:
    """Metres at the tip per unit of each joint (theta4 rolls the tool about its axis)."""
    lever = max(float(q[2]), MIN_LEVER_M)
    return np.array([lever, lever, 1.0, 0.0])


def track_motion(track: MotionTrack, state: JointState, command: JointCommand | None,
                 limits: SafetyLimits) -> MotionTrack:
    """Advance the expected motion to ``state``'s time and compare (pure).

    ``command``: the last set-point sent to the robot (None before the first).
    """
    q = joints_of(state)
    if not np.all(np.isfinite(q)):
        return track  # joint_invalid faults on it
    last = track.history[-1] if track.history else None
    dt_s = 0.0 if last is None else max((state.stamp_ns - last[0]) * 1e-9, 0.0)
    target = q if command is None else joints_of_command(command)
    profile = q if track.profile is None else np.asarray(track.profile)
    step = limits.joint_limits.velocity * dt_s
    profile = profile + np.clip(target - profile, -step, step)
    history = (*track.history, (state.stamp_ns, tuple(q), tuple(profile)))[-TRACK_HISTORY_LEN:]
    div = _divergence_m(history, target, state.stamp_ns, limits)
    frozen = _frozen(track, last, state)
    return MotionTrack(
        target=tuple(target), profile=tuple(profile), history=history,
        fast_since_ns=_since(track.fast_since_ns, div > limits.divergence_fast_m,
                             state.stamp_ns),
        slow_since_ns=_since(track.slow_since_ns, div > limits.divergence_slow_m,
                             state.stamp_ns),
        divergence_m=div, frozen_since_ns=frozen)


def _since(since_ns: int | None, condition: bool, now_ns: int) -> int | None:
    if not condition:
        return None
    return now_ns if since_ns is None else since_ns


def _divergence_m(history: tuple, target: np.ndarray, now_ns: int,
                  limits: SafetyLimits) -> float:
    """How far (tip units) the reading lies outside the band between the ramp's
    positions of the last ``follow_latency_s`` and the target."""
    t0 = now_ns - round(limits.follow_latency_s * 1e9)
    recent = np.array([p for t, _, p in history if t >= t0])
    q = np.asarray(history[-1][1])
    lo = np.minimum(recent.min(axis=0), target)
    hi = np.maximum(recent.max(axis=0), target)
    outside = np.maximum(np.maximum(lo - q, q - hi), 0.0)
    return float(np.max(outside * _lever(q)))


def _frozen(track: MotionTrack, last: tuple | None, state: JointState) -> int | None:
    """Start of the run of bit-identical readings ``state`` belongs to (None: it moved)."""
    if last is None or not np.array_equal(np.asarray(last[1]), joints_of(state)):
        return None
    return track.frozen_since_ns if track.frozen_since_ns is not None else last[0]


def _ramp_motion_m(history: tuple, since_ns: int, until_ns: int) -> float:
    """Largest tip-unit motion of the ramp over ``[since_ns, until_ns]``, over the joints."""
    rows = [(np.asarray(p), np.asarray(q)) for t, q, p in history if since_ns <= t <= until_ns]
    if len(rows) < 2:
        return 0.0
    prof = np.array([p for p, _ in rows])
    return float(np.max((prof.max(axis=0) - prof.min(axis=0)) * _lever(rows[-1][1])))


def check_motion(track: MotionTrack, now_ns: int, limits: SafetyLimits) -> list[Finding]:
    """Following error (commanded vs measured divergence), a stalled joint, a frozen
    encoder: each a ``fault`` (retract, halt)."""
    out: list[Finding] = []
    # Motion the ramp made in the last follow_latency_s need not show in the readings yet.
    latency_ns = round(limits.follow_latency_s * 1e9)
    div_um = track.divergence_m * 1e6
    if track.fast_since_ns is not None and \
            _age_s(now_ns, track.fast_since_ns) >= limits.divergence_fast_s:
        out.append(Finding("fault", "following_divergence",
                           f"measured {div_um:.0f} um off the commanded motion for "
                           f"{_age_s(now_ns, track.fast_since_ns):.2f} s"))
    elif track.slow_since_ns is not None and \
            _age_s(now_ns, track.slow_since_ns) >= limits.divergence_slow_s:
        out.append(Finding("fault", "following_divergence",
                           f"measured {div_um:.0f} um off the commanded motion for "
                           f"{_age_s(now_ns, track.slow_since_ns):.2f} s"))
    if track.frozen_since_ns is not None and \
            _age_s(now_ns, track.frozen_since_ns) >= limits.frozen_encoder_s and \
            _ramp_motion_m(track.history, track.frozen_since_ns,
                           now_ns - latency_ns) >= limits.frozen_min_ramp_m and \
            _off_target_m(track).max() >= limits.frozen_min_ramp_m:
        # With the other joints at rest a stalled joint reads the same: both fault.
        out.append(Finding("fault", "encoder_frozen",
                           f"commanded motion, every encoder unchanged for "
                           f"{_age_s(now_ns, track.frozen_since_ns):.3f} s (frozen encoders, "
                           "or a stalled joint with the others at rest)"))
    stalled = _stalled_joint(track, now_ns, limits)
    if stalled is not None:
        out.append(Finding("fault", "joint_stall", stalled))
    return out


def _off_target_m(track: MotionTrack) -> np.ndarray:
    """Per joint, how far (tip units) the latest reading is from the target."""
    if track.target is None or not track.history:
        return np.zeros(4)
    q = np.asarray(track.history[-1][1])
    return np.abs(np.asarray(track.target) - q) * _lever(q)


def _stalled_joint(track: MotionTrack, now_ns: int, limits: SafetyLimits) -> str | None:
    """A joint whose ramp moved over the stall window (up to ``follow_latency_s`` ago:
    newer motion need not show yet) while its reading did not."""
    t0 = now_ns - round(limits.stall_window_s * 1e9)
    t1 = now_ns - round(limits.follow_latency_s * 1e9)
    rows = [(t, np.asarray(q), np.asarray(p)) for t, q, p in track.history if t >= t0]
    if len(rows) < 2 or rows[0][0] - t0 > round(0.1 * limits.stall_window_s * 1e9):
        return None  # not a full window of readings yet
    lever = _lever(rows[-1][1])
    prof = np.array([p for t, _, p in rows if t <= t1])
    meas = np.array([q for _, q, _ in rows])
    if prof.shape[0] < 2:
        return None
    ramp = (prof.max(axis=0) - prof.min(axis=0)) * lever
    moved = (meas.max(axis=0) - meas.min(axis=0)) * lever
    off = _off_target_m(track)  # a reading already at the target is not stalled
    still = (ramp >= limits.stall_min_motion_m) & (moved < limits.stall_max_motion_m) & \
        (off >= limits.stall_min_motion_m)
    if not np.any(still):
        return None
    j = int(np.argmax(still))
    return (f"joint {j} commanded {ramp[j] * 1e6:.0f} um, moved {moved[j] * 1e6:.1f} um "
            f"in {limits.stall_window_s:g} s")


def check_command(cmd: JointCommand, previous: JointCommand | None, limits: SafetyLimits,
                  min_dt_s: float = 0.0) -> list[Finding]:
    """A motion command outside the joint limits or faster than the velocity limits
    is refused (``warn``): it is never forwarded. ``min_dt_s`` is the least time
    the move from ``previous`` is credited with (when ``previous`` is a measured
    pose rather than a command, one set-point period)."""
    q = joints_of_command(cmd)
    if not np.all(np.isfinite(q)):
        return [Finding("warn", "command_invalid", f"non-finite command from {cmd.source!r}")]
    out: list[Finding] = []
    if not bool(limits.joint_limits.contains(q)):
        out.append(Finding("warn", "command_limit",
                           f"command from {cmd.source!r} outside the joint limits"))
    if previous is not None:
        dt_s = max((cmd.stamp_ns - previous.stamp_ns) * 1e-9, min_dt_s)
        dq = np.abs(q - joints_of_command(previous))
        if dt_s <= 0:
            if np.any(dq > 0):
                out.append(Finding("warn", "command_velocity",
                                   f"command from {cmd.source!r} moves with no time elapsed"))
        else:
            speed = dq / dt_s
            over = speed > limits.joint_limits.velocity * limits.velocity_margin
            if np.any(over):
                j = int(np.argmax(over))
                out.append(Finding("warn", "command_velocity",
                                   f"command from {cmd.source!r}: joint {j} at "
                                   f"{speed[j]:.4g} > {limits.joint_limits.velocity[j]:.4g}/s"))
    return out


def check_iop(iop_pa: float | None, limits: SafetyLimits, age_s: float = 0.0) -> list[Finding]:
    """Pressure inside the band around the target, and fresh.

    ``age_s``: time since the last reading (or, before the first one, since
    the supervisor started: the caller gives the IOP controller a grace).
    """
    if age_s > limits.iop_stale_retract_s:
        return [Finding("retract", "iop_stale", f"last pressure reading {age_s:.3g} s ago")]
    if age_s > limits.iop_stale_hold_s:
        return [Finding("warn", "iop_stale", f"last pressure reading {age_s:.3g} s ago")]
    if iop_pa is None:
        return []
    if not math.isfinite(iop_pa):
        return [Finding("retract", "iop_invalid", "non-finite pressure reading")]
    dev = iop_pa - limits.iop_target_pa
    text = f"{iop_pa / PA_PER_MMHG:.1f} mmHg (target {limits.iop_target_pa / PA_PER_MMHG:.1f})"
    if abs(dev) > limits.iop_retract_band_pa:
        return [Finding("retract", "iop_band", text)]
    if abs(dev) > limits.iop_hold_band_pa:
        return [Finding("warn", "iop_band", text)]
    return []


def check_switch(requested: int | None, echoed: int | None, requested_ns: int | None,
                 now_ns: int, limits: SafetyLimits) -> list[Finding]:
    """The switch must echo the requested channel within its timeout; reading the
    wrong OCT head makes every distance meaningless."""
    if requested is None or echoed == requested:
        return []
    age = _age_s(now_ns, requested_ns)
    if age > limits.switch_echo_timeout_s:
        return [Finding("fault", "switch_echo",
                        f"channel {requested} requested {age:.3f} s ago, echo {echoed}")]
    return []


def overflow_finding(topic: str, subscriber: str, policy: str) -> Finding:
    """A dropped message: expected on latest-value channels, a fault on safety ones."""
    if policy == "fault":
        return Finding("fault", "channel_overflow", f"{topic} -> {subscriber}")
    return Finding("info", "channel_drop", f"{topic} -> {subscriber} ({policy})")


def joints_of(state: JointState) -> np.ndarray:
    return np.array([state.theta1_rad, state.theta2_rad, state.d3_m, state.theta4_rad])


def joints_of_command(cmd: JointCommand) -> np.ndarray:
    return np.array([cmd.theta1_rad, cmd.theta2_rad, cmd.d3_m, cmd.theta4_rad])


def retract_command(state: JointState, limits: SafetyLimits, stamp_ns: int) -> JointCommand:
    """Back out along the shaft: d3 down by ``retract_distance_m`` (not below the
    lower limit plus ``retract_floor_margin_m``, never deeper than now), angles
    kept, so the tip moves only along the tool axis."""
    floor = float(limits.joint_limits.lower[2]) + limits.retract_floor_margin_m
    d3 = min(state.d3_m, max(state.d3_m - limits.retract_distance_m, floor))
    return JointCommand(stamp_ns=stamp_ns, theta1_rad=state.theta1_rad,
                        theta2_rad=state.theta2_rad, d3_m=d3, theta4_rad=state.theta4_rad,
                        source="supervisor:retract")


def hold_command(state: JointState, stamp_ns: int) -> JointCommand:
    """Stay at the measured position."""
    return JointCommand(stamp_ns=stamp_ns, theta1_rad=state.theta1_rad,
                        theta2_rad=state.theta2_rad, d3_m=state.d3_m,
                        theta4_rad=state.theta4_rad, source="supervisor:hold")


def allowed_while_holding(cmd: JointCommand, state: JointState, tolerance_m: float = 1e-6
                          ) -> bool:
    """While holding, only a pure withdrawal is let through: same angles, d3 not deeper."""
    q, m = joints_of_command(cmd), joints_of(state)
    same_angles = bool(np.all(np.abs(q[[0, 1, 3]] - m[[0, 1, 3]]) < 1e-6))
    return same_angles and q[2] <= m[2] + tolerance_m
