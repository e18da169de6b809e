"""Supervisor actor: the only path to the robot; every interlock lives here.

Inputs
    ``motion_command`` (JointCommand) from the controller; ``joint_state``
    (JointState); ``distance`` (Distance: its stamp is the last A-scan's);
    ``distance_estimate`` (DistanceEstimate); ``pressure`` (Pressure);
    ``switch_command`` / ``switch_state``; ``procedure_status``
    (ProcedureStatus: arms the distance interlocks); ``safety_tick`` (Tick,
    100 Hz, for the deadlines); ``overflow`` (Drop: the runtime's overflow
    events, :meth:`Graph.overflow_topic`; the wiring selects which edges);
    ``operator`` (OperatorCommand; the service's graphs only): ``hold`` holds
    the arm where it is (only withdrawal passes) until ``resume``, with no
    hold timeout; ``retract`` / ``abort`` back the tool out along the shaft.
    They are requests this actor executes: it stays the only producer of
    ``robot_command``, and a fault stays latched whatever the operator says.
Outputs
    ``robot_command`` (JointCommand): forwarded commands, the supervisor's own
    ``supervisor:hold`` and ``supervisor:retract``; ``safety_event``
    (SafetyEvent) when a finding starts, and ``info/clear`` when all have ended.
State
    Latest observations, the active findings, hold / retract latch / fault.
Timing budget
    The rules of :mod:`capsule_actors.safety` on each tick and message:
    a few µs; the 100 Hz tick bounds the reaction latency to 10 ms.
Overflow policy
    A drop on a ``fault``-policy edge (a lost safety input) is a ``fault``
    (``channel_overflow``): retract, refuse everything. A drop on a
    latest-value edge of the distance path (``hold_on_drop_topics``, default
    the A-scan channels) while the distance interlocks are armed is a
    ``warn`` (``channel_drop``: hold) until ``DROP_HOLD_S`` without another;
    the hold timeout turns a lasting one into a retract. Other drops are
    counted (``drops_seen``) and change nothing.
Failure
    ``warn`` holds (only pure withdrawal passes) and a hold that has not
    cleared within ``hold_max_s`` (one clock across clears shorter than
    ``hold_clear_reset_s``) retracts (``hold_timeout``): the supervisor, not a
    controller deadline, decides when a hold has lasted too long. ``retract`` backs out along
    the shaft and refuses motion until clear for ``retract_hold_s``, ``fault``
    retracts and refuses everything for the rest of the run (the run command
    halts the arm and exits 1). This actor is never restarted: its
    supervision policy escalates, which ends the run as a system fault.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from capsule_actors.messages import (
    Distance,
    DistanceEstimate,
    JointCommand,
    JointState,
    Message,
    OperatorCommand,
    Pressure,
    SafetyEvent,
    SwitchCommand,
    SwitchState,
)
from capsule_actors.procedure.machine import ProcedureStatus
from capsule_actors.runtime.records import Drop, Tick
from capsule_actors.safety import (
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
    hold_command,
    overflow_finding,
    rank,
    retract_command,
    track_motion,
    worst,
)

JOINT_STATE_GRACE_NS = 1_000_000_000  # the robot must report within 1 s of start
SETPOINT_PERIOD_S = 0.01  # the controller's set-point period: credit for the first command
# A dropped A-scan on the distance path holds this long: 10 A-scan periods at 20 Hz,
# long enough for the tracker to have re-locked on fresh blocks.
DROP_HOLD_S = 0.5
DROP_HOLD_NS = round(DROP_HOLD_S * 1e9)
HOLD_ON_DROP_TOPICS = ("ascan_raw", "ascan")  # the distance feedback's latest-value path


class Supervisor:
    accepts = (JointCommand, JointState, Distance, DistanceEstimate, Pressure, SwitchCommand,
               SwitchState, ProcedureStatus, Tick, Drop, OperatorCommand)

    def __init__(self, following_error_max_m: float = 200e-6, iop_target_pa: float | None = None,
                 switch_echo_timeout_s: float = 0.1,
                 hold_on_drop_topics: list[str] | tuple[str, ...] = HOLD_ON_DROP_TOPICS,
                 weakened_limits: dict[str, float] | None = None) -> None:
        kw: dict[str, Any] = {"following_error_max_m": following_error_max_m,
                              "switch_echo_timeout_s": switch_echo_timeout_s}
        if iop_target_pa is not None:
            kw["iop_target_pa"] = iop_target_pa
        # TEST ONLY (run --test-weaken-supervisor): shows that tests and campaigns
        # catch a weakened interlock. Recorded in the config, so a replay has it too.
        kw.update(weakened_limits or {})
        self.limits = SafetyLimits(**kw)
        self.js: JointState | None = None
        self.track = MotionTrack()  # the expected arm motion (commanded vs measured)
        self.last_forwarded: JointCommand | None = None
        self.ascan_ns: int | None = None
        self.distance_m: float | None = None
        self.gated = 0
        self.iop_pa: float | None = None
        self.iop_ns: int | None = None  # stamp of the last pressure reading
        self.eye_in_place_ns: int | None = None  # when the eye was (last) put in place
        self.switch_requested: int | None = None
        self.switch_requested_ns: int | None = None
        self.switch_echo: int | None = None
        self.guarded = False
        self.eye_in_place = True  # until the procedure says the step is pre-op, in air
        self.active: dict[str, str] = {}  # reason -> level
        self.holding = False
        self.hold_since_ns = 0  # the hold clock (hold_timeout): see _start_hold
        self.hold_cleared_ns: int | None = None  # when the last hold (not a retract) cleared
        self.retracting = False  # the hold in force came from a retract
        self.retract_until_ns = -1
        self.faulted = False
        self.first_ns: int | None = None
        self.refused = 0
        self.forwarded = 0
        self.refusing: set[str] = set()  # command findings reported since the last forward
        self.last_sent: JointCommand | None = None  # whatever went to the robot last
        self.hold_on_drop_topics = frozenset(hold_on_drop_topics)
        self.overflow_fault: Finding | None = None  # latched: a safety input was lost
        self.last_path_drop: Drop | None = None  # latest drop on the distance path
        self.drops_seen = 0
        self.operator_hold = False  # the operator's hold: until resume, no timeout

    # ------------------------------------------------------------ dispatch

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        if self.first_ns is None:
            self.first_ns = now_ns
        out = self._handle(msg, now_ns)
        for topic, m in out:
            if topic == "robot_command":
                assert isinstance(m, JointCommand)
                self.last_sent = m
        return out

    def _handle(self, msg: Message, now_ns: int) -> list[tuple[str, Message]]:
        if isinstance(msg, JointCommand):
            return self._gate(msg, now_ns)
        if isinstance(msg, OperatorCommand):
            return self._operator(msg, now_ns)
        if isinstance(msg, JointState):
            self.track = track_motion(self.track, msg, self.last_sent, self.limits)
            self.js = msg
        elif isinstance(msg, Distance):
            self.ascan_ns = msg.stamp_ns
        elif isinstance(msg, DistanceEstimate):
            self.distance_m = msg.distance_m
            self.gated = self.gated + 1 if msg.innovation_gated else 0
        elif isinstance(msg, Pressure):
            self.iop_pa = msg.iop_pa
            self.iop_ns = msg.stamp_ns
        elif isinstance(msg, SwitchCommand):
            self.switch_requested = msg.channel
            self.switch_requested_ns = now_ns
            self.switch_echo = None  # only an echo after this command counts
        elif isinstance(msg, SwitchState):
            self.switch_echo = msg.channel
        elif isinstance(msg, Drop):
            self._on_drop(msg)
        elif isinstance(msg, ProcedureStatus):
            if msg.distance_guarded and not self.guarded:
                self.gated = 0
            self.guarded = msg.distance_guarded
            if msg.eye_in_place and not self.eye_in_place:
                self.eye_in_place_ns = now_ns
            self.eye_in_place = msg.eye_in_place
            return []
        return self._evaluate(now_ns)

    def _operator(self, msg: OperatorCommand, now_ns: int) -> list[tuple[str, Message]]:
        out: list[tuple[str, Message]] = []
        if msg.command in ("hold", "pause"):
            self.operator_hold = True
        elif msg.command == "resume":
            self.operator_hold = False
        elif msg.command in ("retract", "abort") and not self.faulted:
            self.operator_hold = False
            out.append(("safety_event", SafetyEvent(
                stamp_ns=now_ns, level="retract", reason="operator_retract",
                detail=f"operator {msg.command}{': ' + msg.argument if msg.argument else ''}")))
            if self.js is not None:
                out.append(("robot_command", retract_command(self.js, self.limits, now_ns)))
            self.retract_until_ns = now_ns + round(self.limits.retract_hold_s * 1e9)
            self.holding = True
            self.hold_since_ns = now_ns
            self.retracting = True
        return out + self._evaluate(now_ns)

    def _on_drop(self, drop: Drop) -> None:
        self.drops_seen += 1
        finding = overflow_finding(drop.topic, drop.subscriber, drop.policy)
        if finding.level == "fault":
            if self.overflow_fault is None:
                self.overflow_fault = Finding(
                    "fault", finding.reason,
                    f"{finding.detail}: #{drop.topic_seq} lost, inbox full "
                    f"({drop.dropped_total} on this edge)")
        elif drop.topic in self.hold_on_drop_topics:
            self.last_path_drop = drop

    # ------------------------------------------------------------ rules

    def findings(self, now_ns: int) -> list[Finding]:
        lim = self.limits
        out: list[Finding] = []
        if self.overflow_fault is not None:
            out.append(self.overflow_fault)
        drop = self.last_path_drop
        if self.guarded and drop is not None and now_ns - drop.stamp_ns <= DROP_HOLD_NS:
            out.append(Finding("warn", "channel_drop",
                               f"{drop.topic} -> {drop.subscriber} #{drop.topic_seq} dropped "
                               f"({drop.policy}): distance feedback incomplete"))
        if self.js is not None or now_ns - (self.first_ns or now_ns) > JOINT_STATE_GRACE_NS:
            out += check_joint_state(self.js, now_ns, lim)
            if self.js is not None:
                out += check_motion(self.track, self.js.stamp_ns, lim)
        if self.eye_in_place:
            out += check_iop(self.iop_pa, lim, self._iop_age_s(now_ns))
        out += check_switch(self.switch_requested, self.switch_echo, self.switch_requested_ns,
                            now_ns, lim)
        if self.guarded:
            out += check_distance(self.distance_m, self.gated, self.ascan_ns, now_ns, lim)
        return out

    def _iop_age_s(self, now_ns: int) -> float:
        """Seconds since the last pressure reading. The IOP controller gets the
        robot's 1 s grace for its first reading and after the eye is put in
        place (in air nobody watches it): a reading is due by then."""
        first = self.first_ns if self.iop_ns is None else None
        due_ns = [self.iop_ns] if self.iop_ns is not None else []
        due_ns += [start + JOINT_STATE_GRACE_NS for start in (first, self.eye_in_place_ns)
                   if start is not None]
        return max(0.0, (now_ns - max(due_ns, default=now_ns)) * 1e-9)

    def _event(self, f: Finding, now_ns: int) -> tuple[str, Message]:
        return ("safety_event", SafetyEvent(stamp_ns=now_ns, level=f.level, reason=f.reason,
                                            detail=f.detail))

    def _evaluate(self, now_ns: int) -> list[tuple[str, Message]]:
        if self.faulted:
            return []
        findings = self.findings(now_ns)
        out: list[tuple[str, Message]] = []
        current: dict[str, str] = {}
        for f in findings:
            if rank(f.level) > rank(current.get(f.reason, "")):
                current[f.reason] = f.level
            if rank(f.level) > rank(self.active.get(f.reason, "")):
                out.append(self._event(f, now_ns))
        self.active = current
        level = worst(list(current.values()))
        if level == "fault":
            self.faulted = True
            if self.js is not None:
                out.append(("robot_command", retract_command(self.js, self.limits, now_ns)))
            return out
        if level == "retract":
            self.hold_since_ns = now_ns
            self.retracting = True
            if now_ns >= self.retract_until_ns and self.js is not None:
                out.append(("robot_command", retract_command(self.js, self.limits, now_ns)))
            self.retract_until_ns = now_ns + round(self.limits.retract_hold_s * 1e9)
            self.holding = True
            return out
        if level == "warn":
            if not self.holding and self.js is not None:
                out.append(("robot_command", hold_command(self.js, now_ns)))
                self.last_forwarded = None
                self._start_hold(now_ns)
            self.holding = True
            if now_ns - self.hold_since_ns > self.limits.hold_max_s * 1e9 and self.js is not None:
                f = Finding("retract", "hold_timeout",
                            f"held {self.limits.hold_max_s:g} s without clearing: "
                            f"{', '.join(sorted(current))}")
                out.append(self._event(f, now_ns))
                out.append(("robot_command", retract_command(self.js, self.limits, now_ns)))
                self.retract_until_ns = now_ns + round(self.limits.retract_hold_s * 1e9)
                self.hold_since_ns = now_ns
                self.retracting = True
            return out
        if self.operator_hold:
            if not self.holding and self.js is not None:
                out.append(("robot_command", hold_command(self.js, now_ns)))
                self.last_forwarded = None
                self.hold_since_ns = now_ns
            self.holding = self.js is not None or self.holding
            return out
        if self.holding and now_ns >= self.retract_until_ns:
            self.holding = False
            # After a retract the step starts over: a later hold gets a fresh clock.
            self.hold_cleared_ns = None if self.retracting else now_ns
            self.retracting = False
            out.append(("safety_event", SafetyEvent(stamp_ns=now_ns, level="info", reason="clear",
                                                    detail="all interlocks clear")))
        return out

    def _start_hold(self, now_ns: int) -> None:
        """A hold begins. Its clock (``hold_max_s`` to a ``hold_timeout`` retract) is
        the one that ran before, unless the last hold has been clear for
        ``hold_clear_reset_s``: a hold that clears for a moment and recurs is
        the same hold (pig: it cleared briefly and the step's move gave up)."""
        reset_ns = round(self.limits.hold_clear_reset_s * 1e9)
        if self.hold_cleared_ns is None or now_ns - self.hold_cleared_ns >= reset_ns:
            self.hold_since_ns = now_ns
        self.hold_cleared_ns = None

    def _gate(self, cmd: JointCommand, now_ns: int) -> list[tuple[str, Message]]:
        if self.faulted or now_ns < self.retract_until_ns or self.js is None:
            self.refused += 1
            return []
        # No forwarded command yet (start, after a hold): the measured pose is the reference.
        if self.last_forwarded is not None:
            problems = check_command(cmd, self.last_forwarded, self.limits)
        else:
            problems = check_command(cmd, hold_command(self.js, self.js.stamp_ns), self.limits,
                                     SETPOINT_PERIOD_S)
        if problems:
            self.refused += 1
            out = [self._event(f, now_ns) for f in problems if f.reason not in self.refusing]
            self.refusing |= {f.reason for f in problems}
            return out
        if self.holding and not allowed_while_holding(cmd, self.js):
            self.refused += 1
            return []
        self.refusing = set()
        self.last_forwarded = cmd
        self.forwarded += 1
        return [("robot_command", cmd)]
