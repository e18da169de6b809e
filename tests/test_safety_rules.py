"""Pure interlock rules: each threshold, just inside and just outside."""

from __future__ import annotations

import math

import numpy as np
import pytest

from capsule_actors.messages import JointCommand, JointState
from capsule_actors.safety import (
    PA_PER_MMHG,
    Finding,
    MotionTrack,
    SafetyLimits,
    allowed_while_holding,
    check_command,
    check_distance,
    check_iop,
    check_joint_state,
    check_motion,
    check_switch,
    overflow_finding,
    retract_command,
    track_motion,
    worst,
)

L = SafetyLimits()
MS = 1_000_000


def _js(t_ns=0, d3=5e-3, **kw):
    base = dict(stamp_ns=t_ns, theta1_rad=-0.8, theta2_rad=0.1, d3_m=d3, theta4_rad=0.0)
    base.update(kw)
    return JointState(**base)


def _cmd(t_ns=0, d3=5e-3, t1=-0.8, source="controller"):
    return JointCommand(stamp_ns=t_ns, theta1_rad=t1, theta2_rad=0.1, d3_m=d3, theta4_rad=0.0,
                        source=source)


def _levels(findings):
    return {(f.level, f.reason) for f in findings}


def test_distance_thresholds():
    now = 1000 * MS
    assert check_distance(1e-3, 0, now, now, L) == []
    assert _levels(check_distance(0.49e-3, 0, now, now, L)) == {("warn", "distance_low")}
    assert _levels(check_distance(0.51e-3, 0, now, now, L)) == set()
    assert _levels(check_distance(0.24e-3, 0, now, now, L)) == {("retract", "distance_min")}


def test_stale_ascan_holds_then_retracts():
    t0 = 0
    assert check_distance(1e-3, 0, t0, t0 + 140 * MS, L) == []
    assert _levels(check_distance(1e-3, 0, t0, t0 + 160 * MS, L)) == {("warn", "ascan_stale")}
    assert _levels(check_distance(1e-3, 0, t0, t0 + 510 * MS, L)) == {("retract", "ascan_stale")}
    assert _levels(check_distance(None, 0, None, 0, L)) == {("retract", "ascan_stale")}


def test_gated_estimates_hold():
    assert _levels(check_distance(1e-3, 3, 0, 0, L)) == set()
    assert _levels(check_distance(1e-3, 4, 0, 0, L)) == {("warn", "distance_gated")}


def test_joint_state_rules():
    now = 50 * MS
    assert check_joint_state(_js(now), now, L) == []
    assert _levels(check_joint_state(_js(0), 101 * MS, L)) == {("fault", "joint_stale")}
    assert _levels(check_joint_state(None, now, L)) == {("fault", "joint_stale")}
    assert _levels(check_joint_state(_js(now, following_error_m=201e-6), now, L)) == \
        {("fault", "following_error")}
    assert check_joint_state(_js(now, following_error_m=199e-6), now, L) == []
    assert _levels(check_joint_state(_js(now, fault="E-STOP"), now, L)) == \
        {("fault", "robot_fault")}
    assert _levels(check_joint_state(_js(now, d3=0.026), now, L)) == {("retract", "joint_limit")}
    assert check_joint_state(_js(now, d3=-60e-6), now, L) == []  # overshoot within tolerance
    assert _levels(check_joint_state(_js(now, d3=math.nan), now, L)) == \
        {("fault", "joint_invalid")}


def _drive(commands_d3, measured_d3, t0_ms=0, period_ms=10, **js_kw):
    """Feed paired commands and readings, one every ``period_ms``; the findings seen."""
    track, seen = MotionTrack(), []
    for k, (c, m) in enumerate(zip(commands_d3, measured_d3, strict=True)):
        t = (t0_ms + k * period_ms) * MS
        track = track_motion(track, _js(t, d3=m, **js_kw), _cmd(t, d3=c), L)
        seen.append({(f.level, f.reason) for f in check_motion(track, t, L)})
    return track, seen


def test_an_arm_that_follows_its_ramp_raises_nothing():
    # 2.5 mm/s (half the d3 limit) for 0.5 s, the reading 20 ms behind the ramp.
    ramp = [5e-3 + 25e-6 * k for k in range(50)]
    _, seen = _drive(ramp, [ramp[max(k - 2, 0)] for k in range(50)])
    assert not set().union(*seen)
    # A faster robot (reading at the target at once) is not a divergence either.
    _, seen = _drive([6e-3] * 30, [5e-3] + [6e-3] * 29)
    assert not set().union(*seen)


def test_a_move_from_rest_whose_reading_starts_late_is_not_a_fault():
    # At rest 1 s (readings bit-identical), then a 2 mm retract; the reading starts
    # moving 30 ms later and then follows the ramp (the dropout run's false stall).
    rest = [5e-3] * 100
    ramp = [5e-3 - min(50e-6 * k, 2e-3) for k in range(60)]
    reading = [5e-3] * 3 + ramp[:57]
    _, seen = _drive(rest + [3e-3] * 60, rest + reading)
    assert not set().union(*seen)


def test_divergence_beyond_the_band_faults():
    # Commanded 1 mm at the ramp's 5 mm/s; the reading creeps at 0.5 mm/s (weak drive).
    creep = [5e-3 + 5e-6 * k for k in range(40)]
    _, seen = _drive([6e-3] * 40, creep)
    first = next(k for k, f in enumerate(seen) if ("fault", "following_divergence") in f)
    # Outside the band (the ramp of 50 ms ago) by 45 um per 10 ms, less 250 um: over
    # 100 um from the 8th reading, held 50 ms.
    assert first == 13
    # Just inside the slow band (30 um) never faults; just outside does after 0.3 s.
    _, seen = _drive([5e-3 + 29e-6] * 60, [5e-3] * 60)
    assert not any(("fault", "following_divergence") in f for f in seen)
    _, seen = _drive([5e-3 + 31e-6] * 60, [5e-3] * 60)
    first = next(k for k, f in enumerate(seen) if ("fault", "following_divergence") in f)
    assert first == 36  # off the band once the start leaves the 50 ms latency window, + 0.3 s


def test_a_joint_that_does_not_move_when_commanded_is_a_stall():
    # d3 commanded on at 0.2 mm/s; the reading stays put while theta1 still moves.
    track = MotionTrack()
    seen = set()
    for k in range(40):
        t = k * 10 * MS
        js = _js(t, d3=5e-3, theta1_rad=-0.8 + 1e-5 * k)
        cmd = _cmd(t, d3=5e-3 + 2e-6 * k, t1=-0.8 + 1e-5 * k)
        track = track_motion(track, js, cmd, L)
        seen |= {(f.level, f.reason) for f in check_motion(track, t, L)}
    assert ("fault", "joint_stall") in seen
    assert ("fault", "encoder_frozen") not in seen  # theta1's reading moves


def test_frozen_encoders_while_the_ramp_moves_fault_and_a_still_arm_does_not():
    # A refractive step: 50 um deeper, every reading stuck (the old 50 um gap rule missed it).
    _, seen = _drive([5.05e-3] * 30, [5e-3] * 30)
    frozen = [k for k, f in enumerate(seen) if ("fault", "encoder_frozen") in f]
    assert frozen and frozen[0] * 10 >= 200  # after frozen_encoder_s
    _, seen = _drive([5e-3] * 60, [5e-3] * 60)  # at rest, readings identical: fine
    assert not set().union(*seen)


def test_command_limits_and_velocity():
    prev = _cmd(0, d3=5e-3)
    vmax = L.joint_limits.velocity[2]
    ok = _cmd(10 * MS, d3=5e-3 + vmax * 0.01)
    assert check_command(ok, prev, L) == []
    fast = _cmd(10 * MS, d3=5e-3 + vmax * 0.01 * 1.1)
    assert _levels(check_command(fast, prev, L)) == {("warn", "command_velocity")}
    assert _levels(check_command(_cmd(10 * MS, d3=0.03), None, L)) == {("warn", "command_limit")}
    assert _levels(check_command(_cmd(10 * MS, d3=math.inf), None, L)) == \
        {("warn", "command_invalid")}
    assert _levels(check_command(_cmd(0, d3=5.1e-3), prev, L)) == {("warn", "command_velocity")}


def test_iop_band():
    target = 15 * PA_PER_MMHG
    assert check_iop(target + 4.9 * PA_PER_MMHG, L) == []
    assert _levels(check_iop(target + 5.1 * PA_PER_MMHG, L)) == {("warn", "iop_band")}
    assert _levels(check_iop(target - 8.1 * PA_PER_MMHG, L)) == {("retract", "iop_band")}
    assert _levels(check_iop(math.nan, L)) == {("retract", "iop_invalid")}
    assert check_iop(None, L) == []
    # stale readings: hold after 0.5 s, retract after 2 s, whatever the last value said
    assert check_iop(target, L, age_s=0.4) == []
    assert _levels(check_iop(target, L, age_s=0.6)) == {("warn", "iop_stale")}
    assert _levels(check_iop(None, L, age_s=2.1)) == {("retract", "iop_stale")}


def test_switch_echo():
    assert check_switch(2, 2, 0, 10**9, L) == []
    assert check_switch(2, 1, 0, 99 * MS, L) == []  # still within the timeout
    assert _levels(check_switch(2, 1, 0, 101 * MS, L)) == {("fault", "switch_echo")}
    assert check_switch(None, 1, None, 0, L) == []


def test_overflow_and_worst():
    assert overflow_finding("safety", "supervisor", "fault").level == "fault"
    assert overflow_finding("ascan", "tracker", "drop_oldest").level == "info"
    assert worst(["info", "retract", "warn"]) == "retract"
    assert worst([]) == ""
    with pytest.raises(ValueError, match="level"):
        Finding("panic", "x")


def test_retract_backs_out_along_the_shaft():
    js = _js(0, d3=1.5e-3)
    cmd = retract_command(js, L, 7)
    assert (cmd.theta1_rad, cmd.theta2_rad, cmd.theta4_rad) == (js.theta1_rad, js.theta2_rad,
                                                                 js.theta4_rad)
    assert cmd.d3_m == pytest.approx(0.2e-3)  # floor: lower limit + 0.2 mm overshoot room
    assert retract_command(_js(0, d3=0.1e-3), L, 7).d3_m == 0.1e-3  # never deeper
    assert retract_command(_js(0, d3=5e-3), L, 7).d3_m == pytest.approx(3e-3)
    assert cmd.source == "supervisor:retract"


def test_hold_allows_only_withdrawal():
    js = _js(0, d3=5e-3)
    assert allowed_while_holding(_cmd(d3=4.9e-3), js)
    assert not allowed_while_holding(_cmd(d3=5.1e-3), js)
    assert not allowed_while_holding(_cmd(d3=4.9e-3, t1=-0.79), js)


def test_limits_validation():
    with pytest.raises(ValueError):
        SafetyLimits(min_distance_m=1e-3, hold_distance_m=0.5e-3)
    with pytest.raises(ValueError):
        SafetyLimits(ascan_hold_s=1.0, ascan_retract_s=0.5)
    assert np.all(L.joint_limits.velocity > 0)
