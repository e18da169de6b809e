"""The context a step script sees, and the waits it yields.

Each step is a generator over a :class:`StepContext`: it emits messages
through the context and ``yield`` s what it waits for (a motion status, a
fit result, a time, N tracker distances, a switch echo); the actor resumes it
when the awaited message arrives. The generator returns ``(ok, reason,
figures)``. Everything here is a deterministic function of the config and
the messages consumed, so replay reproduces it.

Only the kinematics and registration the procedure measured (the joint
registration + kinematic calibration of the registration step, nominal link
parameters where it could not identify them) and the calibrations it
measured are used: never the simulator's truth.
"""

from __future__ import annotations

import enum
import json
from collections.abc import Generator
from typing import Any

import numpy as np

from capsule_actors.kinematics import JointLimits, KinematicParams, forward_kinematics
from capsule_actors.messages import Distance, JointState, Message, SwitchState
from capsule_actors.procedure.config import ProcedureConfig
from capsule_actors.procedure.machine import (
    FitRequest,
    FitResult,
    MotionMode,
    MotionRequest,
    MotionStatus,
    SensorConfig,
    SwitchRequest,
    VolumeRequest,
    f8_bytes,
)
from capsule_actors.runtime.records import Tick

NOT_YET = object()


class Wait(enum.StrEnum):
    """What a step script waits for: the first element of each wait it yields."""

    MOTION = "motion"  # (MOTION, request_id): the controller's MotionStatus
    FIT = "fit"  # (FIT, request_id): a FitResult
    UNTIL = "until"  # (UNTIL, t_ns): the clock
    DISTANCES = "distances"  # (DISTANCES, n, deadline_ns): n found distances or the deadline
    SWITCH = "switch"  # (SWITCH, channel): the switch's echo
    JOINTS = "joints"  # (JOINTS,): a joint state (at once when one has arrived)
    EYE_PLACED = "eye_placed"  # (EYE_PLACED,): the operator placed the eye


# Waits that can resolve without a new message: JOINTS once a joint state is in
# and EYE_PLACED once reported (UNTIL never: wait_s asserts a positive time;
# SWITCH never: switch_to forgets the old echo). No script yields more than two
# of them in a row, so a resumption loop longer than this is a script that
# never waits (a bug).
MAX_IMMEDIATE_WAITS = 4
AWAITING_EYE = "awaiting eye placement"  # procedure_status detail the operator acts on
OPEN_LOOP = "open-loop comparison pass"  # procedure_status detail during that pass
SETTLE_S = 0.25  # inner loop (18 Hz) settles in ~50 ms; the tracker needs 2-3 A-scans
DISTANCES_PER_POSE = 5  # median of 5 A-scans (0.25 s at 20 Hz)
DISTANCE_WAIT_S = 2.0  # a pose whose tracker finds nothing for 2 s is skipped
FRESH_ASCAN_S = 0.2  # after a switch echo: the first whole intraocular A-scans are in

Script = Generator[Any, Any, tuple[bool, str, dict[str, Any]]]


class StepContext:
    """What a step script sees: emit helpers, latest observations, results so far."""
    def __init__(self, config: ProcedureConfig) -> None:
        self.config = config
        self.now_ns = 0
        self.out: list[tuple[str, Message]] = []
        self.js: JointState | None = None
        self.switch_echo: int | None = None
        self.results: dict[str, Any] = {}
        self.guarded = False
        self.next_id = 1
        self.collected: list[tuple[Distance, float]] = []
        self.params = KinematicParams.nominal()
        self.limits = JointLimits()
        self.eye_placed = False
        self.detail = ""  # shown in procedure_status

    # ------------------------------------------------------------ plumbing

    def emit(self, topic: str, msg: Message) -> None:
        self.out.append((topic, msg))

    def new_id(self) -> int:
        self.next_id += 1
        return self.next_id

    def reset_step(self) -> None:
        self.collected = []

    def observe(self, msg: Message) -> None:
        if isinstance(msg, JointState):
            self.js = msg
        elif isinstance(msg, SwitchState):
            self.switch_echo = msg.channel

    def stop_motion(self) -> None:
        self.emit("motion_request", MotionRequest(stamp_ns=self.now_ns, request_id=self.new_id(),
                                                  mode=MotionMode.STOP))

    def immediate(self, waiting: Any) -> Any:
        """The value of a wait that is already satisfied (else NOT_YET)."""
        kind = waiting[0]
        if kind is Wait.SWITCH and self.switch_echo == waiting[1]:
            return waiting[1]
        if kind is Wait.UNTIL and self.now_ns >= waiting[1]:
            return None
        if kind is Wait.JOINTS and self.js is not None:
            return self.js
        if kind is Wait.EYE_PLACED and self.eye_placed:
            return True
        return NOT_YET

    def satisfies(self, waiting: Any, msg: Message) -> Any:
        kind = waiting[0]
        if kind is Wait.MOTION and isinstance(msg, MotionStatus) and msg.request_id == waiting[1]:
            return msg
        if kind is Wait.FIT and isinstance(msg, FitResult) and msg.request_id == waiting[1]:
            return msg
        if kind is Wait.DISTANCES:
            _, n, deadline_ns = waiting
            if isinstance(msg, Distance) and msg.found and self.js is not None:
                self.collected.append((msg, self.js.d3_m))
                if len(self.collected) >= n:
                    got, self.collected = self.collected, []
                    return got
            if isinstance(msg, Tick) and self.now_ns >= deadline_ns:
                got, self.collected = self.collected, []
                return got
            return NOT_YET
        if kind in (Wait.UNTIL, Wait.SWITCH, Wait.JOINTS, Wait.EYE_PLACED):
            return self.immediate(waiting)
        return NOT_YET

    # ------------------------------------------------------------ primitives

    def move_to(self, q: np.ndarray, speed_fraction: float = 0.5) -> Generator[Any, Any,
                                                                                MotionStatus]:
        rid = self.new_id()
        self.emit("motion_request", MotionRequest(
            stamp_ns=self.now_ns, request_id=rid, mode=MotionMode.MOVE, theta1_rad=float(q[0]),
            theta2_rad=float(q[1]), d3_m=float(q[2]), theta4_rad=float(q[3]),
            speed_fraction=speed_fraction))
        status = yield (Wait.MOTION, rid)
        return status

    def follow(self, trajectory: np.ndarray, setpoint_m: float, distance_control: bool = True
               ) -> Generator[Any, Any, MotionStatus]:
        rid = self.new_id()
        self.emit("motion_request", MotionRequest(
            stamp_ns=self.now_ns, request_id=rid, mode=MotionMode.FOLLOW,
            distance_control=distance_control,
            setpoint_m=setpoint_m, trajectory=f8_bytes(trajectory)))
        status = yield (Wait.MOTION, rid)
        return status

    def wait_s(self, seconds: float) -> Generator[Any, Any, None]:
        assert seconds > 0, seconds  # so an UNTIL wait never resolves at once (MAX_IMMEDIATE_WAITS)
        yield (Wait.UNTIL, self.now_ns + round(seconds * 1e9))

    def switch_to(self, channel: int) -> Generator[Any, Any, None]:
        """Command the switch (always: a step never trusts an old echo) and wait
        for its echo; the supervisor faults if it does not come."""
        self.switch_echo = None
        self.emit("switch_request", SwitchRequest(stamp_ns=self.now_ns, channel=channel))
        yield (Wait.SWITCH, channel)

    def distances(self, n: int = DISTANCES_PER_POSE, wait_s: float = DISTANCE_WAIT_S
                  ) -> Generator[Any, Any, list[tuple[Distance, float]]]:
        self.collected = []
        got = yield (Wait.DISTANCES, n, self.now_ns + round(wait_s * 1e9))
        return got

    def fit(self, actor: str, kind: str, data: np.ndarray | None = None,
            params: dict[str, Any] | None = None, data2: np.ndarray | None = None,
            volume: bool = False, volume_z_m: tuple[float, ...] = ()
            ) -> Generator[Any, Any, FitResult]:
        rid = self.new_id()
        cols = 0 if data is None else int(data.shape[1])
        cols2 = 0 if data2 is None else int(data2.shape[1])
        self.emit(f"fit_request_{actor}", FitRequest(
            stamp_ns=self.now_ns, request_id=rid, kind=kind, columns=cols,
            data=b"" if data is None else f8_bytes(data), params_json=json.dumps(params or {}),
            columns2=cols2, data2=b"" if data2 is None else f8_bytes(data2)))
        if volume:
            self.emit("volume_request", VolumeRequest(stamp_ns=self.now_ns, request_id=rid))
        for z in volume_z_m:  # V-scans with the window at these Z actuator positions
            self.emit("volume_request", VolumeRequest(stamp_ns=self.now_ns, request_id=rid,
                                                      z_actuator_m=float(z)))
        result = yield (Wait.FIT, rid)
        return result

    def sensor(self, refractive_index: float, fiber_offset_m: float,
               expected_distance_m: float = 0.0, window_m: float = 0.0) -> None:
        self.emit("sensor_config", SensorConfig(stamp_ns=self.now_ns,
                                                refractive_index=refractive_index,
                                                fiber_offset_m=fiber_offset_m,
                                                expected_distance_m=expected_distance_m,
                                                window_m=window_m))

    # ------------------------------------------------------------ geometry

    def q_now(self) -> np.ndarray:
        assert self.js is not None
        js = self.js
        return np.array([js.theta1_rad, js.theta2_rad, js.d3_m, js.theta4_rad])

    def stage_m(self) -> np.ndarray:
        assert self.js is not None
        return np.array([self.js.stage_x_m, self.js.stage_y_m, self.js.stage_z_m])

    def tool_in_base(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = forward_kinematics(q, self.params, self.stage_m())
        return h[:3, 3].copy(), h[:3, 2].copy()

    def tool_in_oct(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        oct_from_base = np.asarray(self.results["oct_from_base"])
        tip, axis = self.tool_in_base(q)
        return oct_from_base[:3, :3] @ tip + oct_from_base[:3, 3], oct_from_base[:3, :3] @ axis



def median_distance(samples: list[tuple[Distance, float]]) -> tuple[float, float]:
    d = np.median([s[0].distance_m for s in samples])
    d3 = np.median([s[1] for s in samples])
    return float(d), float(d3)
