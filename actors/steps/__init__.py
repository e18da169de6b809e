"""Step scripts of the procedure actor (:mod:`capsule_actors.actors.procedure`), a module a step.

:mod:`.context` holds what every script sees (:class:`~.context.StepContext`)
and the waits it yields; :mod:`.poses` the pose visiting the fibre-offset and
scan steps share. :data:`SCRIPTS` maps each step of
:data:`capsule_actors.procedure.machine.STEPS` to its script.
"""

from __future__ import annotations

from collections.abc import Callable

from capsule_actors.actors.steps.cleaning import cleaning
from capsule_actors.actors.steps.context import (
    AWAITING_EYE,
    MAX_IMMEDIATE_WAITS,
    NOT_YET,
    OPEN_LOOP,
    Script,
    StepContext,
)
from capsule_actors.actors.steps.equatorial_scan import equatorial_scan
from capsule_actors.actors.steps.fiber_offset import fiber_offset
from capsule_actors.actors.steps.model_update import model_update
from capsule_actors.actors.steps.pc_modelling import pc_modelling
from capsule_actors.actors.steps.refractive import refractive_calibration
from capsule_actors.actors.steps.registration import registration

__all__ = ["AWAITING_EYE", "MAX_IMMEDIATE_WAITS", "NOT_YET", "OPEN_LOOP", "SCRIPTS", "StepContext"]

SCRIPTS: dict[str, Callable[[StepContext], Script]] = {
    "registration": registration,
    "refractive_calibration": refractive_calibration,
    "pc_modelling": pc_modelling,
    "fiber_offset": fiber_offset,
    "equatorial_scan": equatorial_scan,
    "model_update": model_update,
    "cleaning": cleaning,
}
