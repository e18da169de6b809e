"""The simulated world every simulated device looks at.

One :class:`SimWorld` per run holds the scenario, its seeded streams, the
*true* state (robot joints under the inner loop with the hidden kinematic
errors and base pose, the eye with tissue motion, the optical switch, the
IOP), and the fault schedule. The five simulated drivers are views of it::

    world = SimWorld.from_scenario(scenario, now_ns)
    world.robot                # RobotDriver          (drivers/sim/robot.py)
    world.intraocular_oct      # IntraocularOCTDriver (drivers/sim/intraocular_oct.py)
    world.transpupillary_oct   # TranspupillaryOCTDriver (drivers/sim/transpupillary_oct.py)
    world.switch               # OpticalSwitchDriver  (drivers/sim/switch.py)
    world.iop                  # IOPDriver            (drivers/sim/iop.py)

Time: ``now_ns`` is injected (the runtime's clock); waiting uses
``anyio.sleep``, which runs on the virtual clock under the runtime's virtual
loop. Fault times are seconds since the world was created. Models advance
lazily to "now" on every device call, on fixed grids (1 kHz robot loop, 10 ms
drift grid, exact exponential IOP update), so the truth never depends on who
reads it when.

Truth (``true_*`` methods, :attr:`ascan_truth`, :attr:`volume_truth`) is for
tests and evaluation only; actors and algorithms never see the world.
"""

from __future__ import annotations

import functools
import math
import threading
from collections import deque
from collections.abc import Callable
from typing import Any, TypeVar

import anyio
import numpy as np
from capsule_actors.drivers.sim.eye import SURFACE_NAMES, SURFACE_NONE, EyeModel
from capsule_actors.drivers.sim.faults import FaultSchedule, FaultSpec
from capsule_actors.drivers.sim.intraocular_oct import SimIntraocularOCT
from capsule_actors.drivers.sim.iop import SimIOP
from capsule_actors.drivers.sim.iop_model import IOPModel
from capsule_actors.drivers.sim.robot import SimRobot
from capsule_actors.drivers.sim.robot_model import ArmModel, design_servo
from capsule_actors.drivers.sim.scenario import Scenario
from capsule_actors.drivers.sim.switch import SimSwitch
from capsule_actors.drivers.sim.tissue_motion import TissueMotion
from capsule_actors.drivers.sim.transpupillary_oct import SimTranspupillaryOCT
from capsule_actors.drivers.sim.truth import AScanTruth, VolumeTruth
from numpy.typing import NDArray

from capsule_actors.errors import DeviceDisconnected
from capsule_actors.geometry import apply_rotation, fiber_face
from capsule_actors.kinematics import JointLimits, KinematicParams, forward_kinematics
from capsule_actors.messages import JointState

NS_PER_S = 1_000_000_000
POSE_HISTORY_PERIOD_STEPS = 5  # keep the true joints every 5 loop periods (5 ms at 1 kHz)
POSE_HISTORY_LEN = 2000  # 10 s of look-back at 5 ms for OCT mid-block poses
SWITCH_HISTORY_LEN = 256
TRUTH_HISTORY_LEN = 72_000  # A-scan truths kept: one hour at 20 Hz (~300 B each)
# Bench dry run: measured joint states kept for the OCTs' look-back, 10 s at 100 Hz
# (as POSE_HISTORY_LEN); the A-scan block and V-scan mid-times lie within 0.1 s.
MEASURED_HISTORY_LEN = 1000
ROBOT_FAULT_KINDS = ("motor_stall", "following_error", "encoder_freeze")
_JOINT_INDEX = {"theta1": 0, "theta2": 1, "d3": 2, "theta4": 3}
# Eye out of view: 50 mm deeper along the OCT axis, far beyond the 9.4 mm V-scan
# window (z actuator at most 40 mm) and the intraocular probe's few-mm range.
EYE_OUT_OF_VIEW_M = (0.0, 0.0, 0.05)


F = TypeVar("F", bound=Callable[..., Any])


def _locked(method: F) -> F:
    """Run ``method`` holding the world's lock (see :attr:`SimWorld.lock`)."""
    @functools.wraps(method)
    def wrapper(self: SimWorld, *args: Any, **kwargs: Any) -> Any:
        with self.lock:
            return method(self, *args, **kwargs)
    return wrapper  # type: ignore[return-value]


class SimWorld:
    """The true world of a simulated run (see the module docstring).

    Parameters
    ----------
    scenario : Scenario
    now_ns : callable returning int nanoseconds
        The run's clock; ``now_ns()`` at construction is fault time zero.
    eye : optional
        The true :class:`capsule_actors.drivers.sim.eye.EyeModel`; built from the
        scenario when omitted.
    """

    def __init__(self, scenario: Scenario, now_ns: Callable[[], int],
                 eye: EyeModel | None = None) -> None:
        self.scenario = scenario
        self.now_ns = now_ns
        self.start_ns = int(now_ns())
        # Guards the robot model, its pose history, the measured joints, the switch
        # history and the tissue motion's lazy drift: on the wall clock the A-scan
        # synthesis reads them from a worker thread while the robot and switch
        # drivers change them on the loop. Held only for those short reads and
        # updates, never around a ray trace.
        self.lock = threading.RLock()
        self.schedule = FaultSchedule(scenario.faults)
        r = scenario.robot
        self.limits = JointLimits()
        self.nominal_kinematics = KinematicParams.nominal()
        self._true_kinematics = scenario.true_kinematics()
        self._oct_from_base = r.true_oct_from_base()
        self.servo = design_servo(r.inner_loop_rate_hz, r.inner_loop_bandwidth_hz,
                                  r.motor_time_constant_s)
        self.arm = ArmModel.for_arm(self.servo, self.limits, r.stage_speed_m_s,
                                    scenario.noise.robot_resolution_m,
                                    scenario.noise.robot_angle_resolution_rad,
                                    r.initial_joints, r.stage_m)
        self._step_ns = round(NS_PER_S / r.inner_loop_rate_hz)
        self._pose_history: deque[tuple[int, NDArray[np.float64]]] = deque(
            [(0, self.arm.position.copy())], maxlen=POSE_HISTORY_LEN)
        self.frozen_snapshot: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        self._robot_boundaries = self._boundaries_steps()
        self.eye = EyeModel.from_scenario(scenario) if eye is None else eye
        self._eye_in_place: EyeModel | None = None  # set while the eye is out of view
        self.motion = TissueMotion.from_config(scenario.motion, scenario.rng("motion"))
        self.switch_channel = scenario.switch.initial_channel
        self._switch_events: deque[tuple[int, int, int]] = deque(maxlen=SWITCH_HISTORY_LEN)
        self._switch_base_channel = scenario.switch.initial_channel
        self.iop_model = IOPModel(scenario.iop.target_pa, scenario.iop.initial_pa,
                                  scenario.iop.time_constant_s, scenario.iop.noise_pa,
                                  scenario.rng("iop"))
        self.ascan_truth: deque[AScanTruth] = deque(maxlen=TRUTH_HISTORY_LEN)
        self.volume_truth: deque[VolumeTruth] = deque(maxlen=TRUTH_HISTORY_LEN)
        self.robot = SimRobot(self)
        self.intraocular_oct = SimIntraocularOCT(self)
        self.transpupillary_oct = SimTranspupillaryOCT(self)
        self.switch = SimSwitch(self)
        self.iop = SimIOP(self)

    @classmethod
    def from_scenario(cls, scenario: Scenario, now_ns: Callable[[], int]) -> SimWorld:
        """The world of ``scenario`` on the clock ``now_ns``."""
        return cls(scenario, now_ns)

    # ------------------------------------------------------------------ time

    def t_s(self, t_ns: int | None = None) -> float:
        """Seconds since the world was created (fault time) at ``t_ns`` (default now)."""
        ns = int(self.now_ns()) if t_ns is None else t_ns
        return (ns - self.start_ns) / NS_PER_S

    def ns_at(self, t_s: float) -> int:
        return self.start_ns + round(t_s * NS_PER_S)

    async def sleep_until_ns(self, t_ns: int) -> None:
        """Sleep on the run's clock until ``t_ns`` (a checkpoint if already past)."""
        await anyio.sleep(max(0, t_ns - int(self.now_ns())) / NS_PER_S)

    # ------------------------------------------------------------------ faults

    async def fault_gate(self, device: str) -> tuple[FaultSpec, ...]:
        """Apply the generic faults of ``device`` at a call: link down, latency spike.

        Returns the faults active now (for device-specific handling).
        """
        active = self.schedule.active(device, self.t_s())
        self.check_link(device, active)
        delay = sum(float(f.get("delay_s")) for f in active if f.kind == "latency_spike")
        if delay > 0:
            await anyio.sleep(delay)
            active = self.schedule.active(device, self.t_s())
            self.check_link(device, active)
        return active

    def inject(self, fault: FaultSpec) -> None:
        """Add ``fault`` to the schedule of a running world (the service's ``ctl inject``).

        Robot-model faults are planned into the arm's stepping when the world
        is built, so they are refused here (``ValueError``): schedule them in
        the scenario instead.
        """
        if fault.kind in ROBOT_FAULT_KINDS:
            raise ValueError(f"{fault.kind}: robot-model faults are scheduled at start only")
        self.schedule = FaultSchedule((*self.schedule.faults, fault))

    def check_link(self, device: str, active: tuple[FaultSpec, ...] | None = None) -> None:
        """Raise :class:`DeviceDisconnected` while a ``serial_disconnect`` is active."""
        faults = self.schedule.active(device, self.t_s()) if active is None else active
        for f in faults:
            if f.kind == "serial_disconnect":
                raise DeviceDisconnected(f"sim {device}: link down (injected fault until "
                                         f"t={f.end_s:g} s)")

    # ------------------------------------------------------------------ robot

    def _boundaries_steps(self) -> list[int]:
        rate = self.scenario.robot.inner_loop_rate_hz
        out: set[int] = set()
        for f in self.schedule.for_device("robot"):
            if f.kind in ROBOT_FAULT_KINDS:
                out.add(math.ceil(f.at_s * rate))
                if math.isfinite(f.end_s):
                    out.add(math.ceil(f.end_s * rate))
        return sorted(out)

    def _drive(self, step: int) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        t = step / self.scenario.robot.inner_loop_rate_hz
        scale = np.ones(7)
        jammed = np.zeros(7, dtype=bool)
        for f in self.schedule.active("robot", t):
            if f.kind == "motor_stall":
                j = _JOINT_INDEX[str(f.get("joint"))]
                jammed[j] = True
                scale[j] = 0.0
            elif f.kind == "following_error":
                j = _JOINT_INDEX[str(f.get("joint"))]
                scale[j] *= float(f.get("drive_factor"))
        return scale, jammed

    @_locked
    def advance_robot(self) -> None:
        """Step the inner loop up to now (whole loop periods), honouring robot faults."""
        if self._measured is not None:
            return  # bench: a real robot moves the tool (follow_measured_joints)
        target = (int(self.now_ns()) - self.start_ns) // self._step_ns
        rate = self.scenario.robot.inner_loop_rate_hz
        while self.arm.steps < target:
            k = self.arm.steps
            nxt = min([b for b in self._robot_boundaries if b > k] + [target])
            freeze = self.schedule.active_kind("robot", "encoder_freeze", k / rate)
            if freeze is None:
                self.frozen_snapshot = None
            elif self.frozen_snapshot is None:
                self.frozen_snapshot = (self.arm.encoder(), self.arm.following_error())
            scale, jammed = self._drive(k)
            while self.arm.steps < nxt:  # record history on a fixed grid
                period = POSE_HISTORY_PERIOD_STEPS
                n = min(nxt, (self.arm.steps // period + 1) * period) - self.arm.steps
                self.arm.step(n, scale, jammed)
                if self.arm.steps % period == 0:
                    self._pose_history.append((self.arm.steps, self.arm.position.copy()))
        freeze = self.schedule.active_kind("robot", "encoder_freeze", self.arm.steps / rate)
        if freeze is None:
            self.frozen_snapshot = None
        elif self.frozen_snapshot is None:
            self.frozen_snapshot = (self.arm.encoder(), self.arm.following_error())

    @_locked
    def true_axes_at(self, t_s: float) -> NDArray[np.float64]:
        """True positions of the 7 axes at ``t_s`` (interpolated from the recent history)."""
        if self._measured is not None:
            return self._measured_axes_at(t_s)
        self.advance_robot()
        rate = self.scenario.robot.inner_loop_rate_hz
        step = t_s * rate
        hist = self._pose_history
        if step >= hist[-1][0]:
            s0, p0 = hist[-1]
            if step >= self.arm.steps or self.arm.steps == s0:
                return self.arm.position.copy()
            return p0 + (step - s0) / (self.arm.steps - s0) * (self.arm.position - p0)
        if step <= hist[0][0]:
            return hist[0][1].copy()
        i = int((step - hist[0][0]) // POSE_HISTORY_PERIOD_STEPS)
        i = min(max(i, 0), len(hist) - 2)
        (s0, p0), (s1, p1) = hist[i], hist[i + 1]
        frac = (step - s0) / (s1 - s0)
        return p0 + frac * (p1 - p0)

    def true_oct_from_tool(self, t_s: float | None = None) -> NDArray[np.float64]:
        """Hidden truth: the tool frame in the OCT frame (4x4) at ``t_s`` (default now)."""
        axes = self.true_axes_at(self.t_s() if t_s is None else t_s)
        base_from_tool = forward_kinematics(axes[:4], self._true_kinematics, axes[4:])
        return self._oct_from_base @ base_from_tool

    def true_fiber_ray(self, t_s: float | None = None) -> tuple[NDArray, NDArray]:
        """Fibre face and axis in the OCT frame: the product's
        :func:`capsule_actors.geometry.fiber_face` on the true pose."""
        h = self.true_oct_from_tool(t_s)
        axis = h[:3, 2] / np.linalg.norm(h[:3, 2])
        return fiber_face(h[:3, 3], axis, self.scenario.noise.fiber_offset_m), axis

    def true_surface(self, t_s: float | None = None) -> tuple[float, float, str]:
        """Hidden truth: what the fibre looks at, ``(distance_m, optical_m, surface)``.

        Physical and optical path from the fibre face to the first surface on
        its axis (NaN, NaN, "none" if it hits nothing), at ``t_s`` (default now).
        """
        t = self.t_s() if t_s is None else t_s
        origin, axis = self.true_fiber_ray(t)
        trace = self.eye_at(t).trace(origin[None], axis[None], max_events=1)
        code = int(trace.kind[0, 0])
        if code == SURFACE_NONE:
            return math.nan, math.nan, "none"
        return (float(trace.path_m[0, 0]), float(trace.optical_path_m[0, 0]),
                SURFACE_NAMES[code])

    # ------------------------------------------------------------------ bench robot

    # None in simulation. In a bench dry run (docs/lab.md) the joint states read
    # from the real robot, ``(stamp_ns, 7 axes)``; they then place the tool.
    _measured: deque[tuple[int, NDArray[np.float64]]] | None = None

    def follow_measured_joints(self) -> None:
        """Bench dry run: place the tool where a real robot's encoders say it is.

        From now on :meth:`true_axes_at` (and so every OCT view of the tool)
        interpolates the joint states given to :meth:`observe_joint_state`,
        holding the latest one after it; the internal arm model is no longer
        stepped and robot faults of the schedule do nothing. The encoders are
        the best knowledge of the real pose there is: the virtual eye sees the
        tool at the measured joints through the scenario's true kinematics and
        base pose. Call :meth:`observe_joint_state` once before any OCT reads.
        """
        if self._measured is None:
            self._measured = deque(maxlen=MEASURED_HISTORY_LEN)

    @property
    def follows_measured_joints(self) -> bool:
        return self._measured is not None

    @_locked
    def observe_joint_state(self, state: JointState) -> None:
        """A joint state read from the real robot (ignored unless following measured joints).

        Readings older than the latest are dropped (the history stays ordered);
        a non-finite one is dropped too (the supervisor faults on it).
        """
        if self._measured is None:
            return
        axes = np.array([state.theta1_rad, state.theta2_rad, state.d3_m, state.theta4_rad,
                         state.stage_x_m, state.stage_y_m, state.stage_z_m], dtype=np.float64)
        if not np.all(np.isfinite(axes)):
            return
        if self._measured and state.stamp_ns < self._measured[-1][0]:
            return
        self._measured.append((int(state.stamp_ns), axes))

    def _measured_axes_at(self, t_s: float) -> NDArray[np.float64]:
        # A snapshot (tuple() of a deque is one C call): an OCT may read from a worker thread.
        hist = tuple(self._measured)
        assert hist, "SimWorld: observe_joint_state() before the OCTs look at the tool"
        t_ns = self.ns_at(t_s)
        if t_ns >= hist[-1][0]:
            return hist[-1][1].copy()
        if t_ns <= hist[0][0]:
            return hist[0][1].copy()
        stamps = [s for s, _ in hist]
        i = int(np.searchsorted(stamps, t_ns, side="right")) - 1
        (s0, p0), (s1, p1) = hist[i], hist[i + 1]
        frac = (t_ns - s0) / (s1 - s0) if s1 > s0 else 1.0
        return p0 + frac * (p1 - p0)

    @property
    def true_kinematics(self) -> KinematicParams:
        return self._true_kinematics

    @property
    def true_oct_from_base(self) -> NDArray[np.float64]:
        return self._oct_from_base.copy()

    # ------------------------------------------------------------------ eye

    def move_eye_out_of_view(self, offset_m: tuple[float, float, float] = EYE_OUT_OF_VIEW_M
                             ) -> None:
        """Take the eye away from both OCTs (pre-op, in-air steps); :meth:`restore_eye` undoes it.

        ``offset_m`` is a translation in the OCT frame; the default moves the
        eye 50 mm deeper along the OCT axis, beyond the 9.4 mm V-scan window
        and the intraocular probe's range. Idempotent: a second call while
        out of view keeps the first offset.
        """
        off = np.asarray(offset_m, dtype=float)
        if off.shape != (3,) or not np.all(np.isfinite(off)) or not np.any(off):
            raise ValueError(f"offset_m: expected 3 finite numbers, not all zero, got {offset_m!r}")
        if self._eye_in_place is None:
            self._eye_in_place = self.eye
            self.eye = self.eye.translated(tuple(float(v) for v in off))

    def restore_eye(self) -> None:
        """Put the eye back where :meth:`move_eye_out_of_view` found it (no-op if in view)."""
        if self._eye_in_place is not None:
            self.eye = self._eye_in_place
            self._eye_in_place = None

    @property
    def eye_in_view(self) -> bool:
        """False between :meth:`move_eye_out_of_view` and :meth:`restore_eye`."""
        return self._eye_in_place is None

    @_locked  # tissue motion draws its drift lazily from a generator
    def eye_at(self, t_s: float) -> EyeModel:
        """The true eye at ``t_s``, displaced by the tissue motion."""
        if self.motion.still:
            return self.eye
        offset_eye = self.motion.offset_m(max(0.0, t_s))
        return self.eye.translated(apply_rotation(self.eye.oct_from_eye, offset_eye))

    # ------------------------------------------------------------------ switch

    @_locked
    def record_switch(self, t0_ns: int, t1_ns: int, channel: int) -> None:
        """The switch moves to ``channel`` during ``[t0_ns, t1_ns)``."""
        if len(self._switch_events) == self._switch_events.maxlen:
            # The oldest event leaves the history: its channel becomes the baseline.
            self._switch_base_channel = self._switch_events[0][2]
        self._switch_events.append((t0_ns, t1_ns, channel))

    @_locked
    def channel_over(self, t0_ns: int, t1_ns: int) -> int | None:
        """The channel selected throughout ``[t0_ns, t1_ns)``; None if it switched meanwhile.

        Exact for intervals after the oldest kept event (the last
        :data:`SWITCH_HISTORY_LEN` switches), which covers every A-scan block
        still in the probe's buffer.
        """
        channel = self._switch_base_channel
        for s0, s1, ch in tuple(self._switch_events):  # a snapshot: an OCT may read off-loop
            if s0 < t1_ns and t0_ns < s1:
                return None
            if s1 <= t0_ns:
                channel = ch
        return channel

    # ------------------------------------------------------------------ IOP

    def advance_iop(self) -> None:
        """Advance the true IOP to now, piecewise over ``iop_excursion`` windows."""
        t_now = self.t_s()
        faults = [f for f in self.schedule.for_device("iop") if f.kind == "iop_excursion"]
        edges = sorted({e for f in faults for e in (f.at_s, f.end_s)
                        if self.iop_model.t_s < e < t_now})
        for t in [*edges, t_now]:
            t_probe = 0.5 * (self.iop_model.t_s + t)
            extra = sum(float(f.get("delta_pa")) for f in faults if f.active_at(t_probe))
            self.iop_model.advance_to(t, extra)
