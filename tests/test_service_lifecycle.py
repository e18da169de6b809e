"""The service lifecycle machine: every documented transition, and the refusals."""

from __future__ import annotations

import pytest

from capsule_actors.service.lifecycle import (
    IN_PROCEDURE,
    Event,
    Kind,
    Lifecycle,
    State,
    apply,
)


def run(*events: Event, lc: Lifecycle | None = None) -> Lifecycle:
    lc = lc or Lifecycle()
    for ev in events:
        d = apply(lc, ev)
        assert d.accepted, (lc.state, ev, d.reason)
        lc = d.lifecycle
    return lc


def ready() -> Lifecycle:
    return run(Event(Kind.CONNECT), Event(Kind.HEALTHY))


def test_comes_up_idle_connecting_ready() -> None:
    lc = Lifecycle()
    assert lc.state is State.IDLE
    lc = run(Event(Kind.CONNECT), lc=lc)
    assert lc.state is State.CONNECTING
    assert run(Event(Kind.HEALTHY), lc=lc).state is State.READY


def test_procedure_cycle_with_hold_resume_and_retract() -> None:
    lc = run(Event(Kind.START), lc=ready())
    assert (lc.state, lc.procedures) == (State.RUNNING, 1)
    lc = run(Event(Kind.STEP, "cleaning"), lc=lc)
    assert lc.step == "cleaning"
    lc = run(Event(Kind.HOLD), lc=lc)
    assert (lc.state, lc.step) == (State.HELD, "cleaning")
    lc = run(Event(Kind.RESUME), lc=lc)
    assert lc.state is State.RUNNING
    lc = run(Event(Kind.RETRACT), lc=lc)
    assert lc.state is State.RETRACTING
    lc = run(Event(Kind.PROCEDURE_ENDED, "aborted"), lc=lc)
    assert (lc.state, lc.step) == (State.READY, "")
    assert run(Event(Kind.START), lc=lc).procedures == 2


@pytest.mark.parametrize("kind", [Kind.RETRACT, Kind.ABORT])
def test_retract_and_abort_from_held(kind: Kind) -> None:
    lc = run(Event(Kind.START), Event(Kind.HOLD), Event(kind), lc=ready())
    assert lc.state is State.RETRACTING


def test_a_procedure_that_finishes_returns_to_ready() -> None:
    lc = run(Event(Kind.START), Event(Kind.PROCEDURE_ENDED, "done"), lc=ready())
    assert lc.state is State.READY
    assert "done" in lc.reason


@pytest.mark.parametrize(("state_events", "kind"), [
    ((), Kind.HOLD), ((), Kind.RESUME), ((), Kind.RETRACT), ((), Kind.ABORT), ((), Kind.RESET),
    ((Kind.START,), Kind.START), ((Kind.START,), Kind.RESUME), ((Kind.START,), Kind.RESET),
    ((Kind.START, Kind.HOLD), Kind.HOLD), ((Kind.START, Kind.RETRACT), Kind.RETRACT),
    ((Kind.START, Kind.RETRACT), Kind.HOLD), ((Kind.START, Kind.RETRACT), Kind.RESUME),
])
def test_refusals_leave_the_state_unchanged(state_events: tuple[Kind, ...], kind: Kind) -> None:
    lc = run(*(Event(k) for k in state_events), lc=ready())
    d = apply(lc, Event(kind))
    assert not d.accepted
    assert d.lifecycle == lc
    assert kind.value in d.reason


def test_start_refused_before_ready() -> None:
    for lc in (Lifecycle(), run(Event(Kind.CONNECT))):
        d = apply(lc, Event(Kind.START))
        assert not d.accepted
        assert lc.state.value in d.reason


def test_fault_latches_until_reset_with_the_cause_clear() -> None:
    lc = run(Event(Kind.START), Event(Kind.FAULT, "joint_state_stale"), lc=ready())
    assert (lc.state, lc.fault_reason) == (State.FAULT, "joint_state_stale")
    for kind in (Kind.START, Kind.RESUME, Kind.HOLD):
        d = apply(lc, Event(kind))
        assert not d.accepted
        assert "reset first" in d.reason
    # health coming back, the graph ending: observed, still latched
    lc = run(Event(Kind.PROCEDURE_ENDED, "aborted"), Event(Kind.HEALTHY), lc=lc)
    assert lc.state is State.FAULT
    d = apply(lc, Event(Kind.RESET, cause_clear=False))
    assert not d.accepted
    assert "not cleared" in d.reason
    lc = run(Event(Kind.RESET, cause_clear=True), lc=lc)
    assert (lc.state, lc.fault_reason) == (State.READY, "")


def test_device_lost_while_ready_reconnects_then_ready() -> None:
    lc = run(Event(Kind.DEVICE_LOST, "robot"), lc=ready())
    assert lc.state is State.CONNECTING
    assert "robot" in lc.reason
    assert run(Event(Kind.HEALTHY), lc=lc).state is State.READY


def test_device_lost_in_a_procedure_leaves_it_to_the_interlocks() -> None:
    lc = run(Event(Kind.START), Event(Kind.DEVICE_LOST, "intraocular_oct"), lc=ready())
    assert lc.state is State.RUNNING


def test_shutdown_retracts_a_running_procedure_first() -> None:
    lc = run(Event(Kind.START), Event(Kind.SHUTDOWN), lc=ready())
    assert (lc.state, lc.shutdown_pending) == (State.RETRACTING, True)
    lc = run(Event(Kind.PROCEDURE_ENDED, "aborted"), lc=lc)
    assert lc.state is State.SHUTDOWN


def test_shutdown_pending_survives_a_fault() -> None:
    lc = run(Event(Kind.START), Event(Kind.SHUTDOWN), Event(Kind.FAULT, "x"),
             Event(Kind.PROCEDURE_ENDED), lc=ready())
    assert lc.state is State.SHUTDOWN


@pytest.mark.parametrize("state", [State.IDLE, State.READY, State.FAULT])
def test_shutdown_outside_a_procedure_is_immediate(state: State) -> None:
    assert state not in IN_PROCEDURE
    lc = run(Event(Kind.SHUTDOWN), lc=Lifecycle(state=state))
    assert lc.state is State.SHUTDOWN
    d = apply(lc, Event(Kind.START))
    assert not d.accepted
