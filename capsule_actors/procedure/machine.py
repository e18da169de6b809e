"""The procedure as a pure state machine (paper Fig. 5 and Fig. 17 workflow).

Steps, in order::

    registration -> refractive_calibration -> pc_modelling -> fiber_offset
      -> equatorial_scan -> model_update -> cleaning -> done

Any state can go to ``aborted`` (safety fault, a failed step, operator
abort). A ``retract`` from the supervisor pauses the procedure; when the
supervisor reports the condition clear the interrupted step starts again
(at most :data:`MAX_STEP_ATTEMPTS` times). A step skipped on request, or
whose prerequisite was skipped, is marked ``skipped`` (with the reason) and
never faked; every step's code is part of the install (a missing module is an
install error, never a skipped step).

This module also defines the procedure's messages (frozen msgspec Structs,
like :mod:`capsule_actors.messages`): motion requests to the controller,
fit requests to the calibrator / modeller, and the procedure's status.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from capsule_actors.messages import Message

STEPS: tuple[str, ...] = (
    "registration",
    "refractive_calibration",
    "pc_modelling",
    "fiber_offset",
    "equatorial_scan",
    "model_update",
    "cleaning",
)
# What each step consumes from earlier steps.
REQUIRES: dict[str, tuple[str, ...]] = {
    "registration": (),
    "refractive_calibration": (),
    "pc_modelling": ("registration",),
    "fiber_offset": ("registration", "pc_modelling"),
    "equatorial_scan": ("registration", "pc_modelling"),
    "model_update": ("equatorial_scan",),
    "cleaning": ("registration", "pc_modelling"),
}
STEP_STATES: tuple[str, ...] = ("pending", "running", "done", "skipped", "failed")
MAX_STEP_ATTEMPTS = 3  # a step interrupted by three retracts aborts the procedure
assert set(REQUIRES) == set(STEPS)


@dataclass(frozen=True)
class ProcedureState:
    """``steps[i]`` is the state of ``STEPS[i]``; ``phase`` is the machine's state:
    "idle", "running", "paused", "done" or "aborted"."""

    steps: tuple[str, ...]
    reasons: tuple[str, ...]
    phase: str = "idle"
    current: int = -1
    attempts: int = 0
    abort_reason: str = ""
    operator_hold: bool = False  # paused by the operator: only the operator resumes

    @property
    def current_step(self) -> str | None:
        return STEPS[self.current] if 0 <= self.current < len(STEPS) else None

    @property
    def finished(self) -> bool:
        return self.phase in ("done", "aborted")

    def step_state(self, step: str) -> str:
        return self.steps[STEPS.index(step)]


def initial_state(skip: set[str] | frozenset[str] = frozenset()) -> ProcedureState:
    """All steps pending, except those asked to skip."""
    unknown = set(skip) - set(STEPS)
    if unknown:
        raise ValueError(f"unknown steps: {sorted(unknown)}")
    steps, reasons = [], []
    for step in STEPS:
        if step in skip:
            steps.append("skipped")
            reasons.append("skipped on request")
        else:
            steps.append("pending")
            reasons.append("")
    return ProcedureState(tuple(steps), tuple(reasons))


def _set(state: ProcedureState, index: int, value: str, reason: str = "") -> ProcedureState:
    steps = list(state.steps)
    reasons = list(state.reasons)
    steps[index] = value
    reasons[index] = reason
    return replace(state, steps=tuple(steps), reasons=tuple(reasons))


def _advance(state: ProcedureState, start: int) -> ProcedureState:
    """Move to the first pending step at or after ``start`` whose prerequisites are done."""
    for i in range(start, len(STEPS)):
        if state.steps[i] != "pending":
            continue
        missing = [r for r in REQUIRES[STEPS[i]] if state.step_state(r) != "done"]
        if missing:
            state = _set(state, i, "skipped", f"needs {', '.join(missing)}")
            continue
        state = _set(state, i, "running")
        return replace(state, phase="running", current=i, attempts=1)
    return replace(state, phase="done", current=len(STEPS))


def start(state: ProcedureState) -> ProcedureState:
    if state.phase != "idle":
        return state
    return _advance(state, 0)


def step_finished(state: ProcedureState, step: str, ok: bool, reason: str = "") -> ProcedureState:
    """The running step reported its outcome. A failure aborts the procedure."""
    if state.finished or state.current_step != step or state.phase != "running":
        return state  # a late or stale report changes nothing
    if ok:
        return _advance(_set(state, state.current, "done", reason), state.current + 1)
    failed = _set(state, state.current, "failed", reason)
    return replace(failed, phase="aborted", abort_reason=f"{step} failed: {reason}")


def safety(state: ProcedureState, level: str, reason: str = "") -> ProcedureState:
    """React to a supervisor event: fault aborts, retract pauses, clear resumes."""
    if state.finished:
        return state
    if level == "fault":
        if state.current_step is not None:
            state = _set(state, state.current, "failed", f"safety fault: {reason}")
        return replace(state, phase="aborted", abort_reason=f"safety fault: {reason}")
    if level == "retract" and state.phase == "running":
        return replace(state, phase="paused")
    if level == "clear" and state.phase == "paused" and not state.operator_hold:
        if state.attempts >= MAX_STEP_ATTEMPTS:
            state = _set(state, state.current, "failed", f"interrupted {state.attempts} times")
            return replace(state, phase="aborted",
                           abort_reason=f"{state.current_step} interrupted {state.attempts} times")
        return replace(state, phase="running", attempts=state.attempts + 1)
    return state


def operator(state: ProcedureState, command: str) -> ProcedureState:
    """``start``; ``pause``/``hold`` (the operator's hold: a supervisor clear does
    not resume it); ``resume``; ``abort``/``retract`` (the supervisor backs the
    tool out; the procedure ends either way)."""
    if command == "start":
        return start(state)
    if command in ("abort", "retract") and not state.finished:
        why = f"operator {command}"
        if state.current_step is not None:
            state = _set(state, state.current, "failed", why)
        return replace(state, phase="aborted", abort_reason=why, operator_hold=False)
    if command in ("pause", "hold") and state.phase in ("running", "paused"):
        return replace(state, phase="paused", operator_hold=True)
    if command == "resume" and state.phase == "paused":
        return replace(state, phase="running", attempts=state.attempts + 1, operator_hold=False)
    return state


# ------------------------------------------------------------------ messages


class MotionMode(enum.StrEnum):
    """``MotionRequest.mode`` (the wire carries the value string)."""

    MOVE = "move"  # to the joint target at speed_fraction of the limits, then "arrived"
    FOLLOW = "follow"  # play the trajectory, the PI distance loop on d3 if distance_control
    STOP = "stop"


class MotionRequest(Message, frozen=True):
    """Procedure -> controller.

    ``mode``: a :class:`MotionMode`: "move" (go to the joint target at
    ``speed_fraction`` of the joint speed limits, then report "arrived"),
    "follow" (play the joint trajectory ``trajectory`` = float64 (k, 5) rows
    ``t_s, theta1, theta2, d3, theta4`` as feed-forward, with the PI distance
    loop on d3 when ``distance_control``), or "stop".
    """

    schema_id: ClassVar[str] = "capsule_actors.procedure.MotionRequest"

    request_id: int
    mode: str
    theta1_rad: float = 0.0
    theta2_rad: float = 0.0
    d3_m: float = 0.0
    theta4_rad: float = 0.0
    speed_fraction: float = 0.5
    distance_control: bool = False
    setpoint_m: float = 1.0e-3
    trajectory: bytes = b""


class MotionStatus(Message, frozen=True):
    """Controller -> procedure: ``state`` is "arrived", "finished", "refused" or "aborted"."""

    schema_id: ClassVar[str] = "capsule_actors.procedure.MotionStatus"

    request_id: int
    state: str
    detail: str = ""


class ProcedureStatus(Message, frozen=True):
    """The procedure's progress; also tells the supervisor which guards apply.

    ``distance_guarded``: the tip is in the eye close to tissue, so the
    distance and stale-A-scan interlocks are armed.
    """

    schema_id: ClassVar[str] = "capsule_actors.procedure.ProcedureStatus"

    phase: str
    step: str
    step_states: tuple[str, ...]
    distance_guarded: bool
    detail: str = ""
    eye_in_place: bool = True  # False during a pre-op step in air: no IOP interlock


class StepReport(Message, frozen=True):
    """The outcome of one step with its measured figures (JSON text, SI)."""

    schema_id: ClassVar[str] = "capsule_actors.procedure.StepReport"

    step: str
    ok: bool
    reason: str
    figures_json: str = "{}"


class SensorConfig(Message, frozen=True):
    """Procedure -> tracker: calibration to apply and where to look.

    ``refractive_index`` converts optical to physical distance;
    ``fiber_offset_m`` (d_tip) is added so the distance is from the metal tip;
    ``expected_distance_m`` > 0 re-centres the search window (0: keep) with
    half-width ``window_m`` (physical; 0: the tracker's widest window).
    """

    schema_id: ClassVar[str] = "capsule_actors.procedure.SensorConfig"

    refractive_index: float
    fiber_offset_m: float
    expected_distance_m: float = 0.0
    window_m: float = 0.0


class SwitchRequest(Message, frozen=True):
    """Procedure -> acquisition: which OCT head the engine should read."""

    schema_id: ClassVar[str] = "capsule_actors.procedure.SwitchRequest"

    channel: int


class VolumeRequest(Message, frozen=True):
    """Procedure -> transpupillary OCT: one V-scan, its ``seq`` set to ``request_id``.

    ``z_actuator_m``: move the scan window there first (a deeper volume, e.g.
    a gel-filled eye's capsule below the first window); None: where it is.
    """

    schema_id: ClassVar[str] = "capsule_actors.procedure.VolumeRequest"

    request_id: int
    z_actuator_m: float | None = None


def f8_bytes(values: np.ndarray) -> bytes:
    """float64 little-endian bytes (exact)."""
    return np.ascontiguousarray(values, dtype="<f8").tobytes()


def f8_array(data: bytes, columns: int) -> np.ndarray:
    arr = np.frombuffer(data, dtype="<f8")
    if columns <= 0 or arr.size % columns:
        raise ValueError(f"data: {arr.size} values do not form rows of {columns}")
    return arr.reshape(-1, columns)


class FitRequest(Message, frozen=True):
    """Procedure -> calibrator / modeller: fit ``kind`` to ``data`` (float64 rows of
    ``columns``) with ``params_json`` (JSON object, SI)."""

    schema_id: ClassVar[str] = "capsule_actors.procedure.FitRequest"

    request_id: int
    kind: str
    columns: int
    data: bytes
    params_json: str = "{}"
    columns2: int = 0
    data2: bytes = b""


class FitResult(Message, frozen=True):
    """The fit's outcome; ``values_json`` holds its results (JSON object, SI)."""

    schema_id: ClassVar[str] = "capsule_actors.procedure.FitResult"

    request_id: int
    kind: str
    ok: bool
    reason: str = ""
    values_json: str = "{}"
    columns: int = 0
    data: bytes = b""
