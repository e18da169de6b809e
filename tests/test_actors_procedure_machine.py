"""The pure procedure state machine."""

from __future__ import annotations

import pytest

from capsule_actors.procedure.machine import (
    MAX_STEP_ATTEMPTS,
    STEPS,
    initial_state,
    operator,
    safety,
    start,
    step_finished,
)


def _run_all(state):
    while not state.finished:
        state = step_finished(state, state.current_step, True)
    return state


def test_runs_every_step_in_the_paper_order():
    state = start(initial_state())
    seen = []
    while not state.finished:
        seen.append(state.current_step)
        state = step_finished(state, state.current_step, True, "ok")
    assert tuple(seen) == STEPS
    assert state.phase == "done"
    assert all(s == "done" for s in state.steps)


def test_a_skipped_step_skips_its_dependants():
    state = _run_all(start(initial_state({"pc_modelling"})))
    assert state.phase == "done"
    assert state.step_state("pc_modelling") == "skipped"
    for dependant in ("fiber_offset", "equatorial_scan", "model_update", "cleaning"):
        assert state.step_state(dependant) == "skipped"
        assert "pc_modelling" in state.reasons[STEPS.index(dependant)] or \
            "equatorial_scan" in state.reasons[STEPS.index(dependant)]
    assert state.step_state("refractive_calibration") == "done"


def test_failure_aborts():
    state = start(initial_state())
    state = step_finished(state, "registration", False, "residual 2 mm")
    assert state.phase == "aborted"
    assert "residual" in state.abort_reason
    assert state.step_state("registration") == "failed"


def test_stale_report_is_ignored():
    state = start(initial_state())
    assert step_finished(state, "cleaning", True) == state


def test_retract_pauses_and_clear_restarts_the_step_up_to_a_limit():
    state = start(initial_state())
    for attempt in range(1, MAX_STEP_ATTEMPTS):
        state = safety(state, "retract", "distance")
        assert state.phase == "paused"
        state = safety(state, "clear")
        assert state.phase == "running"
        assert state.attempts == attempt + 1
    state = safety(safety(state, "retract"), "clear")
    assert state.phase == "aborted"


def test_fault_aborts_and_operator_commands():
    state = start(initial_state())
    assert safety(state, "fault", "encoder").phase == "aborted"
    assert safety(state, "warn").phase == "running"
    paused = operator(state, "pause")
    assert paused.phase == "paused"
    assert operator(paused, "resume").phase == "running"
    assert operator(state, "abort").abort_reason == "operator abort"
    idle = initial_state()
    assert idle.phase == "idle"
    assert operator(idle, "start").current_step == "registration"


def test_unknown_step_rejected():
    with pytest.raises(ValueError, match="unknown"):
        initial_state({"teleport"})


def test_operator_hold_is_not_resumed_by_a_supervisor_clear():
    state = operator(initial_state(), "start")
    held = operator(state, "hold")
    assert (held.phase, held.operator_hold) == ("paused", True)
    assert safety(held, "clear").phase == "paused"
    resumed = operator(held, "resume")
    assert (resumed.phase, resumed.operator_hold) == ("running", False)
    # a supervisor retract still pauses and its clear still restarts the step
    assert safety(safety(resumed, "retract"), "clear").phase == "running"


def test_operator_retract_ends_the_procedure():
    state = operator(initial_state(), "start")
    for command in ("retract", "abort"):
        done = operator(operator(state, "hold"), command)
        assert done.phase == "aborted"
        assert done.abort_reason == f"operator {command}"
        assert done.step_state("registration") == "failed"
