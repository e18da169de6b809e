"""Controller actor: point-to-point moves and trajectory following with the
outer PI distance loop on d3 (paper Sec. VI-D, Fig. 18).

Inputs
    ``motion_request`` (MotionRequest) from the procedure; ``control_tick``
    (Tick, 100 Hz); ``distance_estimate`` (DistanceEstimate) and
    ``joint_state`` (JointState), latest-value; ``safety_event`` (SafetyEvent).
Outputs
    ``motion_command`` (JointCommand, to the supervisor, never to the robot);
    ``motion_status`` (MotionStatus) back to the procedure.
State
    The current request, the last commanded joints, the trajectory clock, the
    PI state (:mod:`capsule_actors.control.distance_control`), the applied correction.
Timing budget
    Every 10 ms tick: one interpolation and one command; every 100 ms (10 Hz,
    the paper's outer-loop rate) one PI step. Well under 1 ms.
Failure
    ``warn`` (hold) pauses the trajectory clock; ``info/clear`` resumes it from
    the measured position; ``retract``/``fault`` abort the request (status
    "aborted") and reset the PI. A move that does not arrive within its
    expected time + 3 s, not counting the time it was held, is reported
    "aborted"; how long a hold may last is the supervisor's decision
    (``hold_timeout``), not this deadline's. The distance loop only uses
    estimates younger than 200 ms that passed the smoother's gate; otherwise
    the last correction is held (the supervisor's interlocks cover the rest).
Distance loop
    ``pi_config.structure`` "observer" (default): each new estimate moves the
    correction toward the feed-forward error measured at its A-scan's time
    (:func:`capsule_actors.control.distance_control.ff_error_step`, from 0.64 s
    histories of joint states and set-points); "pi": the 10 Hz PI as before.
    Measured in docs/distance_loop.md.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable

import numpy as np

from capsule_actors.control.distance_control import (
    ASCAN_PERIOD_S,
    DistanceControllerConfig,
    PIState,
    ff_error_step,
    interpolate_trajectory,
    pi_step,
    reset_to,
    step_towards,
)
from capsule_actors.kinematics import JointLimits
from capsule_actors.messages import (
    DistanceEstimate,
    JointCommand,
    JointState,
    Message,
    SafetyEvent,
)
from capsule_actors.procedure.machine import MotionMode, MotionRequest, MotionStatus, f8_array
from capsule_actors.runtime.records import Tick

TICK_PERIOD_S = 0.01  # 100 Hz set-points to the 1 kHz inner loop
PI_EVERY_TICKS = 10  # 10 Hz outer loop (paper)
ESTIMATE_MAX_AGE_NS = 200_000_000  # 4 A-scan periods
ARRIVAL_TOLERANCE = np.array([2e-5, 2e-5, 5e-6, 2e-5])  # rad, rad, m, rad
SETTLE_TICKS = 10  # 100 ms inside the tolerance
MOVE_TIMEOUT_MARGIN_S = 3.0
FOLLOW_PAUSE_BUDGET_S = 30.0  # total hold time a trajectory may accumulate
# A held move's time does not run: the supervisor's hold timeout (3 s, one clock
# across brief clears) decides. This is only a backstop should no decision come.
MOVE_PAUSE_BACKSTOP_S = 30.0
RESYNC_LAG_S = 0.2  # commanded pose this far ahead of the arm (at full speed): start over
REFUSAL_PREFIX = "command_"  # safety.check_command's findings: a refused set-point, no hold
# An A-scan block is stamped at its end; the tissue it saw is that of the block's middle.
HALF_BLOCK_NS = round(ASCAN_PERIOD_S / 2 * 1e9)
HISTORY_LEN = 64  # 0.64 s of joint states and set-points: longer than ESTIMATE_MAX_AGE_NS
assert PI_EVERY_TICKS * TICK_PERIOD_S == 0.1


def _q(js: JointState) -> np.ndarray:
    return np.array([js.theta1_rad, js.theta2_rad, js.d3_m, js.theta4_rad])


class Controller:
    accepts = (MotionRequest, Tick, DistanceEstimate, JointState, SafetyEvent)

    def __init__(self) -> None:
        self.limits = JointLimits()
        self.pi_config = DistanceControllerConfig.default()
        self.pi = PIState()
        self.request: MotionRequest | None = None
        self.mode = "idle"
        self.q_cmd: np.ndarray | None = None
        self.q_meas: np.ndarray | None = None
        self.estimate: DistanceEstimate | None = None
        self.paused = False
        self.paused_since_ns = 0
        self.traj: np.ndarray | None = None
        self.t_s = 0.0
        self.correction_m = 0.0
        self.correction_target_m = 0.0
        self.settled = 0
        self.deadline_ns = 0
        self.last_cmd_ns: int | None = None
        # (stamp_ns, d3) of the measured joints and of the follow feed-forward, for the
        # observer: an estimate is compared with both at the time its A-scan was taken.
        self.d3_history: deque[tuple[int, float]] = deque(maxlen=HISTORY_LEN)
        self.ff_history: deque[tuple[int, float]] = deque(maxlen=HISTORY_LEN)
        self.used_estimate_ns: int | None = None

    # ------------------------------------------------------------ dispatch

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        if isinstance(msg, JointState):
            self.q_meas = _q(msg)
            self.d3_history.append((msg.stamp_ns, msg.d3_m))
            return ()
        if isinstance(msg, DistanceEstimate):
            self.estimate = msg
            return ()
        if isinstance(msg, SafetyEvent):
            return self._on_safety(msg, now_ns)
        if isinstance(msg, MotionRequest):
            return self._on_request(msg, now_ns)
        assert isinstance(msg, Tick)
        return self._on_tick(msg, now_ns)

    def _status(self, state: str, now_ns: int, detail: str = "") -> tuple[str, Message]:
        assert self.request is not None
        return ("motion_status", MotionStatus(stamp_ns=now_ns, request_id=self.request.request_id,
                                              state=state, detail=detail))

    def _on_safety(self, msg: SafetyEvent, now_ns: int) -> list[tuple[str, Message]]:
        if msg.level == "warn" and msg.reason.startswith(REFUSAL_PREFIX):
            # One set-point refused (too fast or outside the limits): the supervisor
            # does not hold for it and will send no "clear", so pausing here would
            # stop the motion for good (seen on the wall clock, where a late tick
            # makes a set-point look fast). Carry on from the measured position.
            self.q_cmd = None
            return []
        if msg.level == "warn":
            if not self.paused:
                self.paused_since_ns = now_ns
            self.paused = True
            return []
        if msg.level == "info" and msg.reason == "clear":
            if self.paused and self.mode == "move":  # the hold's time is not the move's
                self.deadline_ns += now_ns - self.paused_since_ns
            self.paused = False
            self.q_cmd = None  # re-synchronise on the measured position
            return []
        if msg.level in ("retract", "fault"):
            out = []
            if self.mode != "idle" and self.request is not None:
                out.append(self._status("aborted", now_ns, f"{msg.level}: {msg.reason}"))
            self.mode = "idle"
            self.q_cmd = None
            self.pi = PIState()
            self.correction_m = self.correction_target_m = 0.0
            return out
        return []

    def _on_request(self, msg: MotionRequest, now_ns: int) -> list[tuple[str, Message]]:
        out = []
        if self.mode != "idle" and self.request is not None:
            out.append(self._status("aborted", now_ns, "superseded"))
        self.request = msg
        self.settled = 0
        if msg.mode == MotionMode.MOVE:
            target = np.array([msg.theta1_rad, msg.theta2_rad, msg.d3_m, msg.theta4_rad])
            if not (bool(self.limits.contains(target)) and 0 < msg.speed_fraction <= 1):
                self.mode = "idle"
                return [*out, self._status("refused", now_ns, "target or speed out of range")]
            self.mode = "move"
            start = self.q_cmd if self.q_cmd is not None else self.q_meas
            travel_s = 0.0 if start is None else float(
                np.max(np.abs(target - start) / (self.limits.velocity * msg.speed_fraction)))
            self.deadline_ns = now_ns + round((travel_s + MOVE_TIMEOUT_MARGIN_S) * 1e9)
        elif msg.mode == MotionMode.FOLLOW:
            traj = f8_array(msg.trajectory, 5)
            if traj.shape[0] < 2 or not np.all(np.diff(traj[:, 0]) > 0):
                self.mode = "idle"
                return [*out, self._status("refused", now_ns, "trajectory needs increasing t")]
            self.mode = "follow"
            self.traj = traj
            self.t_s = float(traj[0, 0])
            # Holds pause the trajectory clock; more than this much pausing is stuck.
            self.deadline_ns = now_ns + round((float(traj[-1, 0] - traj[0, 0])
                                               + FOLLOW_PAUSE_BUDGET_S) * 1e9)
            self.pi = reset_to(PIState(), float(traj[0, 3]))
            self.correction_m = self.correction_target_m = 0.0
            self.ff_history.clear()
            self.used_estimate_ns = None
        else:  # MotionMode.STOP
            self.mode = "idle"
        return out

    # ------------------------------------------------------------ periodic

    def _on_tick(self, tick: Tick, now_ns: int) -> list[tuple[str, Message]]:
        if self.mode == "move" and self.paused \
                and now_ns - self.paused_since_ns > MOVE_PAUSE_BACKSTOP_S * 1e9:
            self.mode = "idle"  # the supervisor never decided: give up, say so
            return [self._status("aborted", now_ns,
                                 f"held {MOVE_PAUSE_BACKSTOP_S:g} s with no decision "
                                 "from the supervisor")]
        if self.q_meas is None or self.paused or self.mode == "idle":
            return []
        if self.q_cmd is None or self._diverged():
            self.q_cmd = self.q_meas.copy()
        if self.mode == "move":
            return self._tick_move(now_ns)
        return self._tick_follow(tick, now_ns)

    def _diverged(self) -> bool:
        """The arm is far from what we commanded (commands refused, a retract): re-sync."""
        assert self.q_cmd is not None and self.q_meas is not None
        lag_s = np.abs(self.q_cmd - self.q_meas) / self.limits.velocity
        return bool(np.max(lag_s) > RESYNC_LAG_S)

    def _command(self, q: np.ndarray, now_ns: int, source: str) -> tuple[str, Message]:
        self.q_cmd = q
        self.last_cmd_ns = now_ns
        return ("motion_command", JointCommand(stamp_ns=now_ns, theta1_rad=float(q[0]),
                                               theta2_rad=float(q[1]), d3_m=float(q[2]),
                                               theta4_rad=float(q[3]), source=source))

    def _tick_move(self, now_ns: int) -> list[tuple[str, Message]]:
        req = self.request
        assert req is not None and self.q_cmd is not None and self.q_meas is not None
        target = np.array([req.theta1_rad, req.theta2_rad, req.d3_m, req.theta4_rad])
        out = []
        if not np.array_equal(self.q_cmd, target):
            # Step by the time since the last set-point: on the wall clock ticks
            # jitter, and the supervisor checks speed against the stamps.
            elapsed_s = math.inf if self.last_cmd_ns is None else (now_ns - self.last_cmd_ns) * 1e-9
            dt_s = elapsed_s if elapsed_s <= 2 * TICK_PERIOD_S else TICK_PERIOD_S
            nxt = step_towards(self.q_cmd, target, self.limits.velocity * req.speed_fraction,
                               max(dt_s, 1e-6))
            out.append(self._command(nxt, now_ns, "controller:move"))
        if np.all(np.abs(self.q_meas - target) <= ARRIVAL_TOLERANCE):
            self.settled += 1
        else:
            self.settled = 0
        if self.settled >= SETTLE_TICKS:
            self.mode = "idle"
            out.append(self._status("arrived", now_ns))
        elif now_ns > self.deadline_ns:
            self.mode = "idle"
            err = np.abs(self.q_meas - target)
            out.append(self._status("aborted", now_ns, f"did not arrive: |q - target| = {err}"))
        return out

    def _tick_follow(self, tick: Tick, now_ns: int) -> list[tuple[str, Message]]:
        req, traj = self.request, self.traj
        assert req is not None and traj is not None
        self.t_s += TICK_PERIOD_S
        ff = interpolate_trajectory(traj, self.t_s)
        if req.distance_control and self.pi_config.structure == "observer":
            self._observe(now_ns, req.setpoint_m)
        elif req.distance_control and tick.seq % PI_EVERY_TICKS == 0:
            est = self.estimate
            if est is not None and not est.innovation_gated \
                    and now_ns - est.stamp_ns <= ESTIMATE_MAX_AGE_NS:
                self.pi, res = pi_step(self.pi, self.pi_config, est.distance_m, float(ff[2]),
                                       req.setpoint_m)
                self.correction_target_m = res.correction_m
        # Spread the 10 Hz correction over the 100 Hz set-points at the PI's rate limit.
        step = self.pi_config.rate_limit_m_s * TICK_PERIOD_S
        delta = self.correction_target_m - self.correction_m
        self.correction_m += max(-step, min(step, delta))
        q = ff.copy()
        q[2] = min(max(q[2] + self.correction_m, self.pi_config.d3_min_m),
                   self.pi_config.d3_max_m)
        # Stamped with the tick's scheduled time, which the path time advances with
        # (one period per tick): the supervisor checks speed from the stamps, and on
        # the wall clock a late tick handled right before the next made set-points
        # look up to 10x too fast (77 refusals in one --realtime sweep, measured).
        # On the virtual clock the two times are equal.
        out = [self._command(q, tick.stamp_ns, "controller:follow")]
        self.ff_history.append((tick.stamp_ns, float(ff[2])))
        if self.t_s >= traj[-1, 0]:
            self.mode = "idle"
            out.append(self._status("finished", now_ns))
        elif now_ns > self.deadline_ns:
            self.mode = "idle"
            out.append(self._status("aborted", now_ns, "trajectory paused for too long"))
        return out

    def _observe(self, now_ns: int, setpoint_m: float) -> None:
        """Fold a new estimate into the correction (observer structure, once per estimate).

        The estimate is compared with the measured d3 and the feed-forward at the
        time its A-scan saw the tissue (the block's middle), both interpolated
        from the histories: so the A-scan, tracker and smoother latency, whatever
        it is on the wall clock, is not inside a feedback loop. Estimates older than 200 ms, gated,
        already used or from before this follow began move nothing.
        """
        est = self.estimate
        if est is None or est.innovation_gated or now_ns - est.stamp_ns > ESTIMATE_MAX_AGE_NS:
            return
        if self.used_estimate_ns is not None and est.stamp_ns <= self.used_estimate_ns:
            return
        seen_ns = est.stamp_ns - HALF_BLOCK_NS
        d3 = _at(self.d3_history, seen_ns)
        ff = _at(self.ff_history, seen_ns)
        if d3 is None or ff is None:
            return
        self.used_estimate_ns = est.stamp_ns
        self.correction_target_m = ff_error_step(self.correction_target_m, self.pi_config,
                                                 est.distance_m, d3, ff, est.sigma_m, setpoint_m)


def _at(history: deque[tuple[int, float]], t_ns: int) -> float | None:
    """Linear interpolation in a (stamp_ns, value) history; None before it or when
    empty, the latest value after it (the arm where it was last measured)."""
    if not history or t_ns < history[0][0]:
        return None
    if t_ns >= history[-1][0]:
        return history[-1][1]
    prev = history[0]
    for item in history:
        if item[0] >= t_ns:
            if item[0] == prev[0]:
                return item[1]
            f = (t_ns - prev[0]) / (item[0] - prev[0])
            return prev[1] + f * (item[1] - prev[1])
        prev = item
    return None
