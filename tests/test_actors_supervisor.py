"""Supervisor actor handler: gating, hold, retract latch, fault, clear (pure, no runtime)."""

from __future__ import annotations

import pytest
from capsule_actors.actors.supervisor import Supervisor

from capsule_actors.messages import (
    Distance,
    DistanceEstimate,
    JointCommand,
    JointState,
    Pressure,
    SwitchCommand,
    SwitchState,
)
from capsule_actors.procedure.machine import ProcedureStatus
from capsule_actors.runtime.records import Tick
from capsule_actors.safety import PA_PER_MMHG

MS = 1_000_000


def _js(t, d3=5e-3, **kw):
    return JointState(stamp_ns=t, theta1_rad=-0.8, theta2_rad=0.1, d3_m=d3, theta4_rad=0.0, **kw)


def _cmd(t, d3=5e-3, t1=-0.8):
    return JointCommand(stamp_ns=t, theta1_rad=t1, theta2_rad=0.1, d3_m=d3, theta4_rad=0.0,
                        source="controller:move")


def _status(guarded):
    return ProcedureStatus(stamp_ns=0, phase="running", step="cleaning",
                           step_states=("running",) * 7, distance_guarded=guarded)


def _topics(out):
    return [t for t, _ in out]


def _events(out):
    return [(m.level, m.reason) for t, m in out if t == "safety_event"]


class _Recording(Supervisor):
    """The supervisor, keeping every output (events fire on whichever message
    made the finding true, not only on ticks)."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.log = []

    def handle(self, msg, now_ns):
        out = list(super().handle(msg, now_ns))
        self.log += out
        return out

    def take(self):
        out, self.log = self.log, []
        return out


def _ready(sup=None, t=0, **kw):
    sup = sup or _Recording(**kw)
    sup.handle(_js(t), t)
    sup.handle(Pressure(stamp_ns=t, iop_pa=15 * PA_PER_MMHG), t)
    sup.take()
    return sup


def _tick(sup, t):
    sup.handle(Tick(stamp_ns=t, seq=0, period_ns=10 * MS), t)
    return sup.take()


def test_forwards_a_command_within_limits_and_refuses_a_jump():
    sup = _ready()
    out = list(sup.handle(_cmd(10 * MS, d3=5.02e-3), 10 * MS))
    assert _topics(out) == ["robot_command"]
    out = list(sup.handle(_cmd(20 * MS, d3=6e-3), 20 * MS))  # 1 mm in 10 ms: 100 mm/s
    assert _events(out) == [("warn", "command_velocity")]
    assert "robot_command" not in _topics(out)
    # the same refusal is not re-reported on every command
    assert _events(sup.handle(_cmd(30 * MS, d3=6e-3), 30 * MS)) == []


def test_stale_ascan_holds_then_retracts_then_clears():
    sup = _ready()
    sup.handle(_status(True), 0)
    sup.handle(Distance(stamp_ns=0, seq=0, distance_m=1e-3, found=True, window_m=1e-4), 0)
    sup.handle(DistanceEstimate(stamp_ns=0, distance_m=1e-3, velocity_m_s=0, sigma_m=5e-6), 0)
    t = 160 * MS
    sup.handle(_js(t), t)
    out = _tick(sup, t)
    assert ("warn", "ascan_stale") in _events(out)
    assert any(m.source == "supervisor:hold" for tp, m in out if tp == "robot_command")
    # while holding, a deeper command is refused, a withdrawal passes
    assert "robot_command" not in _topics(sup.handle(_cmd(t + 1 * MS, d3=5.01e-3), t + MS))
    assert "robot_command" in _topics(sup.handle(_cmd(t + 2 * MS, d3=4.99e-3), t + 2 * MS))
    t = 510 * MS
    sup.take()
    sup.handle(_js(t, d3=4.99e-3), t)  # the arm withdrew as commanded
    out = _tick(sup, t)
    assert ("retract", "ascan_stale") in _events(out)
    retract = [m for tp, m in out if tp == "robot_command"]
    assert retract and retract[0].source == "supervisor:retract"
    assert retract[0].d3_m < 4.99e-3
    # A-scans come back: clear only after the retract hold time
    for k in range(1, 200):
        tk = t + k * 10 * MS
        sup.handle(_js(tk, d3=retract[0].d3_m), tk)  # backed out where told
        if k % 10 == 0:  # the IOP controller reports at 10 Hz
            sup.handle(Pressure(stamp_ns=tk, iop_pa=15 * PA_PER_MMHG), tk)
        sup.handle(Distance(stamp_ns=tk, seq=k, distance_m=3e-3, found=True, window_m=1e-4), tk)
        sup.handle(DistanceEstimate(stamp_ns=tk, distance_m=3e-3, velocity_m_s=0,
                                    sigma_m=5e-6), tk)
        out = _tick(sup, tk)
        if ("info", "clear") in _events(out):
            break
    assert 0.95 <= (tk - t) * 1e-9 <= 1.1


def test_fault_latches_and_refuses_everything():
    sup = _ready()
    t = 10 * MS
    sup.handle(_js(t, following_error_m=500e-6), t)
    out = _tick(sup, t)
    assert ("fault", "following_error") in _events(out)
    assert sup.faulted
    assert list(sup.handle(_cmd(20 * MS, d3=4.9e-3), 20 * MS)) == []


def test_switch_without_echo_faults_after_the_deadline():
    sup = _ready(switch_echo_timeout_s=0.1)
    sup.handle(SwitchState(stamp_ns=0, channel=1), 0)
    sup.handle(SwitchCommand(stamp_ns=0, channel=2), 0)
    sup.handle(_js(50 * MS), 50 * MS)
    assert _events(_tick(sup, 50 * MS)) == []
    sup.handle(_js(110 * MS), 110 * MS)
    assert ("fault", "switch_echo") in _events(_tick(sup, 110 * MS))


def test_iop_excursion_retracts():
    sup = _ready()
    out = list(sup.handle(Pressure(stamp_ns=10 * MS, iop_pa=24 * PA_PER_MMHG), 10 * MS))
    assert ("retract", "iop_band") in _events(out)


def test_encoder_freeze_faults():
    sup = _ready()
    sup.handle(_cmd(10 * MS, d3=5.02e-3), 10 * MS)
    far = _cmd(20 * MS, d3=5.04e-3)
    sup.handle(far, 20 * MS)
    events = []
    for k in range(3, 40):  # encoders stuck at 5 mm while the commands ramp on
        t = k * 10 * MS
        sup.handle(_cmd(t, d3=5e-3 + k * 20e-6), t)
        events += _events(sup.handle(_js(t), t))
    # The readings stand still while the commands run away: the divergence (100 um
    # for 50 ms) comes before the 0.2 s of identical readings; either faults.
    faults = {e for e in events if e[0] == "fault"}
    assert faults & {("fault", "encoder_frozen"), ("fault", "following_divergence")}


def test_distance_interlocks_only_when_guarded():
    sup = _ready()
    sup.handle(DistanceEstimate(stamp_ns=0, distance_m=0.1e-3, velocity_m_s=0, sigma_m=5e-6), 0)
    assert _events(_tick(sup, 10 * MS)) == []
    sup.handle(_status(True), 10 * MS)
    sup.handle(Distance(stamp_ns=20 * MS, seq=1, distance_m=0.1e-3, found=True, window_m=1e-4),
               20 * MS)
    assert ("retract", "distance_min") in _events(_tick(sup, 20 * MS))


def _run_without_pressure(sup, t0, t1, step=10 * MS):
    """Joint states and ticks from t0 to t1 with no pressure reading; the events seen."""
    seen = []
    for t in range(t0, t1 + 1, step):
        sup.handle(_js(t), t)
        seen += [(t, e) for e in _events(_tick(sup, t))]
    return seen


def test_silent_iop_controller_holds_then_retracts():
    sup = _ready()  # one reading at t = 0, then nothing
    seen = _run_without_pressure(sup, 10 * MS, 2500 * MS)
    first = {e: t for t, e in reversed(seen)}
    assert ("warn", "iop_stale") in first and ("retract", "iop_stale") in first
    assert 0.5 < first[("warn", "iop_stale")] * 1e-9 <= 0.52
    assert 2.0 < first[("retract", "iop_stale")] * 1e-9 <= 2.02


def test_iop_readings_keep_it_quiet_and_no_reading_ever_gets_a_grace():
    sup = _ready()
    for k in range(1, 300):
        t = k * 10 * MS
        sup.handle(_js(t), t)
        if k % 10 == 0:
            sup.handle(Pressure(stamp_ns=t, iop_pa=15 * PA_PER_MMHG), t)
        assert _events(_tick(sup, t)) == [], t
    # a controller that never reported: quiet for the 1 s grace, then stale
    sup = _Recording()
    seen = _run_without_pressure(sup, 0, 1600 * MS)
    assert next(t for t, e in seen if e == ("warn", "iop_stale")) * 1e-9 > 1.5


def test_no_iop_interlock_in_air_and_a_grace_when_the_eye_arrives():
    sup = _ready()
    sup.handle(ProcedureStatus(stamp_ns=0, phase="running", step="registration",
                               step_states=("running",) * 7, distance_guarded=False,
                               eye_in_place=False), 0)
    assert not any(e[1] == "iop_stale" for _, e in _run_without_pressure(sup, 10 * MS, 3000 * MS))
    t = 3000 * MS
    sup.handle(_status(False), t)  # the eye is in place now
    seen = _run_without_pressure(sup, t + 10 * MS, t + 1400 * MS)
    assert [e for _, e in seen if e[1] == "iop_stale"] == []
    seen = _run_without_pressure(sup, t + 1410 * MS, t + 1600 * MS)
    assert ("warn", "iop_stale") in [e for _, e in seen]


def _op(command, t=0):
    from capsule_actors.messages import OperatorCommand

    return OperatorCommand(stamp_ns=t, command=command)


def test_operator_hold_holds_without_timeout_until_resume():
    sup = _ready()
    out = list(sup.handle(_op("hold", 10 * MS), 10 * MS))
    assert [m.source for tp, m in out if tp == "robot_command"] == ["supervisor:hold"]
    # deeper motion refused, withdrawal passes; no hold timeout turns it into a retract
    assert "robot_command" not in _topics(sup.handle(_cmd(20 * MS, d3=5.01e-3), 20 * MS))
    for k in range(1, 600):  # 6 s, twice hold_max_s
        tk = 20 * MS + k * 10 * MS
        sup.handle(_js(tk), tk)
        if k % 10 == 0:
            sup.handle(Pressure(stamp_ns=tk, iop_pa=15 * PA_PER_MMHG), tk)
        assert _events(_tick(sup, tk)) == [], tk
    out = list(sup.handle(_op("resume", tk), tk))
    assert ("info", "clear") in _events(out)
    assert "robot_command" in _topics(sup.handle(_cmd(tk + 10 * MS, d3=5.01e-3), tk + 10 * MS))


def test_operator_retract_backs_out_and_a_fault_stays_latched():
    sup = _ready()
    out = list(sup.handle(_op("retract", 10 * MS), 10 * MS))
    assert ("retract", "operator_retract") in _events(out)
    cmds = [m for tp, m in out if tp == "robot_command"]
    assert [c.source for c in cmds] == ["supervisor:retract"]
    assert cmds[0].d3_m < 5e-3
    assert "robot_command" not in _topics(sup.handle(_cmd(20 * MS, d3=5e-3), 20 * MS))
    faulted = _ready()
    faulted.handle(_js(10 * MS, following_error_m=500e-6), 10 * MS)
    _tick(faulted, 10 * MS)
    assert faulted.faulted
    for command in ("resume", "retract", "hold"):
        assert list(faulted.handle(_op(command, 20 * MS), 20 * MS)) == []
    assert faulted.faulted


def _guarded_tick(sup, t, distance_m):
    """One 10 ms period of a guarded step: an A-scan distance, its estimate, joints, a tick."""
    sup.handle(Distance(stamp_ns=t, seq=t // MS, distance_m=distance_m, found=True,
                        window_m=1e-4), t)
    sup.handle(DistanceEstimate(stamp_ns=t, distance_m=distance_m, velocity_m_s=0,
                                sigma_m=5e-6), t)
    sup.handle(_js(t), t)
    if t % (100 * MS) == 0:
        sup.handle(Pressure(stamp_ns=t, iop_pa=15 * PA_PER_MMHG), t)
    return [(t, e) for e in _events(_tick(sup, t))]


def _hold_pattern(sup, spans_s):
    """Drive ``(seconds, distance_m)`` spans; every (t_s, event) seen."""
    seen, t = [], 0
    for seconds, d in spans_s:
        for _ in range(round(seconds / 0.01)):
            t += 10 * MS
            seen += [(tk * 1e-9, e) for tk, e in _guarded_tick(sup, t, d)]
    return seen


def test_a_hold_that_clears_for_a_moment_and_recurs_keeps_its_clock():
    """Pig: the hold cleared briefly, recurred, and the move's own deadline gave up
    2.7-3.0 s after the hold began. One clock: the hold timeout retracts 3 s after
    the first hold began, across a 0.3 s clear; the hold is the supervisor's."""
    sup = _ready()
    sup.handle(_status(True), 0)
    seen = _hold_pattern(sup, [(0.5, 1e-3), (1.5, 0.4e-3), (0.3, 1e-3), (3.0, 0.4e-3)])
    holds = [t for t, e in seen if e == ("warn", "distance_low")]
    clears = [t for t, e in seen if e == ("info", "clear")]
    timeouts = [t for t, e in seen if e == ("retract", "hold_timeout")]
    assert len(holds) == 2 and len(clears) == 1  # held, cleared for 0.3 s, held again
    assert timeouts, seen
    assert timeouts[0] - holds[0] == pytest.approx(3.0, abs=0.02)  # not 3 s after the 2nd


def test_a_hold_clear_for_long_enough_starts_a_fresh_clock():
    sup = _ready()
    sup.handle(_status(True), 0)
    seen = _hold_pattern(sup, [(0.5, 1e-3), (1.5, 0.4e-3), (1.2, 1e-3), (3.5, 0.4e-3)])
    holds = [t for t, e in seen if e == ("warn", "distance_low")]
    timeouts = [t for t, e in seen if e == ("retract", "hold_timeout")]
    assert len(holds) == 2
    assert timeouts and timeouts[0] - holds[1] == pytest.approx(3.0, abs=0.02)
