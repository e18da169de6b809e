"""The service's lifecycle as a pure state machine (docs/service.md draws it).

::

    idle -> connecting -> ready -> running(step) <-> held
                 ^          ^          |               |
                 |          |          +-> retracting <+
                 |          +-------------------+
    (device lost)+--- ready          fault (latched) --reset--> ready
    any state --shutdown--> shutdown (via retracting when a procedure runs)

:func:`apply` takes the current :class:`Lifecycle` and one :class:`Event`
and returns a :class:`Decision`: the next lifecycle, whether the event was
accepted, and why not. No clock, no I/O: the service feeds it what happened
(operator commands, device health, the procedure's outcome) and acts on the
decision. A fault latches: only ``reset`` leaves it, and only once the
caller reports the cause clear (``Event.cause_clear``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace


class State(enum.Enum):
    IDLE = "idle"
    CONNECTING = "connecting"
    READY = "ready"
    RUNNING = "running"
    HELD = "held"
    RETRACTING = "retracting"
    FAULT = "fault"
    SHUTDOWN = "shutdown"


class Kind(enum.Enum):
    # operator commands
    START = "start"
    HOLD = "hold"
    RESUME = "resume"
    RETRACT = "retract"
    ABORT = "abort"
    RESET = "reset"
    SHUTDOWN = "shutdown"
    # what the service observed
    CONNECT = "connect"  # begin opening the devices
    HEALTHY = "healthy"  # every device connected and reporting
    DEVICE_LOST = "device_lost"
    STEP = "step"  # the procedure entered step ``detail``
    PAUSED = "paused"  # the procedure paused itself (a supervisor retract) or resumed
    PROCEDURE_ENDED = "procedure_ended"  # done or aborted; the graph stopped
    FAULT = "fault"  # a latched fault: supervisor fault, unreconnectable device, ...


OPERATOR_COMMANDS: tuple[Kind, ...] = (Kind.START, Kind.HOLD, Kind.RESUME, Kind.RETRACT,
                                       Kind.ABORT, Kind.RESET, Kind.SHUTDOWN)
IN_PROCEDURE: frozenset[State] = frozenset({State.RUNNING, State.HELD, State.RETRACTING})


@dataclass(frozen=True)
class Event:
    kind: Kind
    detail: str = ""  # step name, device name, reason
    cause_clear: bool = False  # RESET only: the fault's cause has cleared


@dataclass(frozen=True)
class Lifecycle:
    state: State = State.IDLE
    step: str = ""  # the procedure's current step (running / held / retracting)
    fault_reason: str = ""
    reason: str = ""  # why the last transition happened
    shutdown_pending: bool = False  # shutdown asked while a procedure retracts
    procedures: int = 0  # procedures started so far


@dataclass(frozen=True)
class Decision:
    lifecycle: Lifecycle
    accepted: bool
    reason: str = ""  # why an event was refused (or what it did)


def _to(lc: Lifecycle, state: State, reason: str, **kw: object) -> Decision:
    return Decision(replace(lc, state=state, reason=reason, **kw), True, reason)  # type: ignore[arg-type]


def _refuse(lc: Lifecycle, why: str) -> Decision:
    return Decision(lc, False, why)


def apply(lc: Lifecycle, ev: Event) -> Decision:
    """The next lifecycle after ``ev``; refused events leave ``lc`` unchanged."""
    s = lc.state
    if s is State.SHUTDOWN:
        return _refuse(lc, "the service is shutting down")
    if ev.kind is Kind.SHUTDOWN:
        if s in IN_PROCEDURE:
            return _to(lc, State.RETRACTING, "shutdown: retracting first", shutdown_pending=True)
        return _to(lc, State.SHUTDOWN, "shutdown")
    if ev.kind is Kind.FAULT:
        return _to(lc, State.FAULT, f"fault: {ev.detail}", fault_reason=ev.detail, step="")
    if s is State.FAULT:
        return _in_fault(lc, ev)
    if ev.kind in (Kind.CONNECT, Kind.HEALTHY, Kind.DEVICE_LOST):
        return _devices(lc, ev)
    if s in IN_PROCEDURE or ev.kind is Kind.START:
        return _procedure(lc, ev)
    return _refuse(lc, f"{ev.kind.value}: not possible while {s.value}")


def _in_fault(lc: Lifecycle, ev: Event) -> Decision:
    if ev.kind is Kind.RESET:
        if not ev.cause_clear:
            return _refuse(lc, f"reset: the cause has not cleared ({lc.fault_reason})")
        return _to(lc, State.READY, f"reset after: {lc.fault_reason}", fault_reason="")
    if ev.kind is Kind.PROCEDURE_ENDED:
        if lc.shutdown_pending:
            return _to(lc, State.SHUTDOWN, "procedure ended; shutdown")
        return Decision(lc, True, "procedure ended (fault stays latched)")
    if ev.kind in (Kind.HEALTHY, Kind.DEVICE_LOST, Kind.STEP, Kind.PAUSED, Kind.CONNECT):
        return Decision(lc, True, "fault latched")  # observed, changes nothing
    if ev.kind is Kind.RESUME:
        return _refuse(lc, f"resume: fault latched ({lc.fault_reason}); reset first")
    return _refuse(lc, f"{ev.kind.value}: fault latched ({lc.fault_reason}); reset first")


def _devices(lc: Lifecycle, ev: Event) -> Decision:
    s = lc.state
    if ev.kind is Kind.CONNECT:
        if s is not State.IDLE:
            return _refuse(lc, f"connect: already {s.value}")
        return _to(lc, State.CONNECTING, "opening the devices")
    if ev.kind is Kind.HEALTHY:
        if s is State.CONNECTING:
            return _to(lc, State.READY, "every device connected")
        return Decision(lc, True, "healthy")
    # DEVICE_LOST: a procedure keeps its state (the supervisor's interlocks act)
    if s in (State.READY, State.IDLE):
        return _to(lc, State.CONNECTING, f"{ev.detail} lost: reconnecting")
    return Decision(lc, True, f"{ev.detail} lost: reconnecting")


def _procedure(lc: Lifecycle, ev: Event) -> Decision:
    s, k = lc.state, ev.kind
    if k is Kind.START:
        if s is not State.READY:
            why = "a procedure is running" if s in IN_PROCEDURE else f"the service is {s.value}"
            return _refuse(lc, f"start: {why}")
        return _to(lc, State.RUNNING, "start", step="", procedures=lc.procedures + 1)
    if k is Kind.STEP:
        return Decision(replace(lc, step=ev.detail), True, f"step {ev.detail}")
    if k is Kind.HOLD:
        if s is not State.RUNNING:
            return _refuse(lc, f"hold: not running ({s.value})")
        return _to(lc, State.HELD, "operator hold")
    if k is Kind.RESUME:
        if s is not State.HELD:
            return _refuse(lc, f"resume: not held ({s.value})")
        return _to(lc, State.RUNNING, "operator resume")
    if k in (Kind.RETRACT, Kind.ABORT):
        if s is State.RETRACTING:
            return _refuse(lc, f"{k.value}: already retracting")
        return _to(lc, State.RETRACTING, f"operator {k.value}")
    if k is Kind.PAUSED:
        return Decision(lc, True, ev.detail)
    if k is Kind.PROCEDURE_ENDED:
        if lc.shutdown_pending:
            return _to(lc, State.SHUTDOWN, f"procedure {ev.detail or 'ended'}; shutdown", step="")
        return _to(lc, State.READY, f"procedure {ev.detail or 'ended'}", step="")
    return _refuse(lc, f"{k.value}: not possible while {s.value}")
