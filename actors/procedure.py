"""Procedure actor: sequences the paper's steps and collects their measurements.

Inputs
    ``operator`` (OperatorCommand), ``procedure_tick`` (Tick, 10 Hz),
    ``motion_status`` (MotionStatus), ``distance`` (Distance),
    ``joint_state`` (JointState, latest-value), ``switch_state`` (SwitchState),
    ``fit_result_calibrator`` / ``fit_result_modeler`` (FitResult),
    ``safety_event`` (SafetyEvent).
Outputs
    ``motion_request``, ``sensor_config``, ``switch_request``, ``volume_request``,
    ``fit_request_calibrator``, ``fit_request_modeler``, ``procedure_status``,
    ``step_report``.
State
    The pure :class:`capsule_actors.procedure.machine.ProcedureState`, the running
    step's script (a generator, see :mod:`capsule_actors.actors.steps`), the
    results of finished steps (registration, index, model, ...).
Timing budget
    Event dispatch is microseconds; the step scripts do light numpy work
    (forward kinematics, medians). Fits run in the calibrator / modeller.
Failure
    A step that times out (``STEP_TIMEOUT_S`` without progress) or whose fit
    fails is reported failed and the procedure aborts. ``retract`` pauses and
    restarts the step after ``info/clear``; ``fault`` aborts. A handler
    exception escalates (system fault): the procedure is never restarted
    half-way.
"""

from __future__ import annotations

import json
from collections.abc import Generator, Iterable
from typing import Any

from capsule_actors.actors import steps

from capsule_actors.messages import (
    Distance,
    JointState,
    Message,
    OperatorCommand,
    SafetyEvent,
    SwitchState,
)
from capsule_actors.procedure.config import ProcedureConfig
from capsule_actors.procedure.machine import (
    FitResult,
    MotionStatus,
    ProcedureState,
    ProcedureStatus,
    StepReport,
    initial_state,
    operator,
    safety,
    step_finished,
)
from capsule_actors.runtime.records import Tick

STEP_TIMEOUT_S = 60.0  # no progress for a minute of clock time: the step is stuck


class Procedure:
    accepts = (OperatorCommand, Tick, MotionStatus, Distance, JointState, SwitchState, FitResult,
               SafetyEvent)

    def __init__(self, config: dict[str, Any] | None = None) -> None:
        # A JSON object on the wire (recorded with the graph); typed once here.
        self.config = ProcedureConfig.from_dict(dict(config or {}))
        self.state: ProcedureState = initial_state(set(self.config.skip))
        self.ctx = steps.StepContext(self.config)
        self.script: Generator[Any, Any, Any] | None = None
        self.waiting: Any = None
        self.progress_ns = 0
        self.guarded = False
        self.detail = ""
        self.eye_placed = False
        self.announced = False  # the first message of the run announces the idle state

    # ------------------------------------------------------------ dispatch

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        ctx = self.ctx
        ctx.now_ns = now_ns
        ctx.out = []
        before = self.state
        if isinstance(msg, OperatorCommand) and msg.command == "eye_placed":
            ctx.eye_placed = True
            if self.script is not None and self.state.phase == "running":
                self._feed(msg)
        elif isinstance(msg, OperatorCommand):
            self.state = operator(self.state, msg.command)
        elif isinstance(msg, SafetyEvent):
            self.state = safety(self.state, msg.level if msg.reason != "clear" else "clear",
                                msg.reason)
        else:
            ctx.observe(msg)
            if self.script is not None and self.state.phase == "running":
                self._feed(msg)
        self._transition(before)
        return ctx.out

    def _transition(self, before: ProcedureState) -> None:
        ctx = self.ctx
        st = self.state
        changed = st != before
        if st.phase != "running" and self.script is not None:
            self.script.close()  # paused or finished: the step restarts from scratch
            self.script = None
            ctx.stop_motion()
        if st.phase == "running" and self.script is None:
            self._begin(st.current_step)
            changed = True
        # Motions carry their own deadlines (the controller reports "aborted").
        waiting_motion = self.waiting is not None and self.waiting[0] == "motion"
        if st.phase == "running" and self.script is not None and not waiting_motion and \
                ctx.now_ns - self.progress_ns > STEP_TIMEOUT_S * 1e9:
            self._finish(False, f"no progress for {STEP_TIMEOUT_S:g} s (waiting for "
                         f"{self.waiting!r})", {})
            changed = True
        if changed or ctx.guarded != self.guarded or ctx.detail != self.detail \
                or ctx.eye_placed != self.eye_placed or not self.announced:
            self.announced = True
            self.guarded = ctx.guarded
            self.detail = ctx.detail
            self.eye_placed = ctx.eye_placed
            self._status()

    def _status(self) -> None:
        st = self.state
        detail = st.abort_reason if st.phase == "aborted" else self.ctx.detail
        self.ctx.emit("procedure_status", ProcedureStatus(
            stamp_ns=self.ctx.now_ns, phase=st.phase, step=st.current_step or "",
            step_states=st.steps, distance_guarded=self.ctx.guarded and st.phase == "running",
            detail=detail, eye_in_place=self.ctx.eye_placed or not self.ctx.config.preop_in_air))

    # ------------------------------------------------------------ scripts

    def _begin(self, step: str | None) -> None:
        assert step is not None
        self.ctx.reset_step()
        self.script = steps.SCRIPTS[step](self.ctx)
        self.progress_ns = self.ctx.now_ns
        self._advance(None)

    def _feed(self, msg: Message) -> None:
        if self.waiting is None:
            return
        result = self.ctx.satisfies(self.waiting, msg)
        if result is not steps.NOT_YET:
            self._advance(result)

    def _advance(self, value: Any) -> None:
        """Resume the script with ``value`` until it waits on something not yet there."""
        assert self.script is not None
        for _ in range(steps.MAX_IMMEDIATE_WAITS + 1):  # one resumption per wait resolved at once
            try:
                self.waiting = self.script.send(value)
            except StopIteration as stop:
                ok, reason, figures = stop.value
                self._finish(ok, reason, figures)
                return
            self.progress_ns = self.ctx.now_ns
            value = self.ctx.immediate(self.waiting)
            if value is steps.NOT_YET:
                return
        raise AssertionError(f"step script resolved more than {steps.MAX_IMMEDIATE_WAITS} waits "
                             "in a row without a message: it never waits")

    def _finish(self, ok: bool, reason: str, figures: dict[str, Any]) -> None:
        step = self.state.current_step
        assert step is not None
        if self.script is not None:
            self.script.close()
        self.script = None
        self.waiting = None
        self.ctx.stop_motion()
        self.ctx.guarded = False
        self.ctx.emit("step_report", StepReport(stamp_ns=self.ctx.now_ns, step=step, ok=ok,
                                                reason=reason,
                                                figures_json=json.dumps(figures, sort_keys=True)))
        self.state = step_finished(self.state, step, ok, reason)
        if self.state.phase == "running":
            self._begin(self.state.current_step)
