"""THE graph: every actor, topic, type, capacity (with its reason), policy and rate.

::

  intraocular_oct -ascan_raw-> acquisition -ascan-> tracker -distance-> smoother
      smoother -distance_estimate-> controller, supervisor
  acquisition -switch_command-> switch -switch_state-> acquisition, supervisor, procedure
  transpupillary_oct -volume-> calibrator, modeler -fit_result_*-> procedure
  procedure -motion_request-> controller -motion_command-> supervisor -robot_command-> robot
  robot -joint_state-> smoother, controller, supervisor, procedure
  iop -pressure-> supervisor -safety_event-> controller, procedure, monitor
  (kernel) -overflow-> supervisor   drops on its safety inputs and the A-scan path
  operator -operator-> procedure -procedure_status-> supervisor, monitor
  operator -operator-> supervisor   (the service only: operator hold / retract)

The supervisor is the only producer of ``robot_command``: nothing else can
move the arm. :func:`build_graph` declares it for any set of drivers that
implement :mod:`capsule_actors.drivers.base` (simulated or serial); the
graph is validated before anything runs (types, capacities, producers).

Drivers (device I/O) live here as async functions; they are not replayed:
what they publish is recorded input. Driving the tool to safety (a
``supervisor:retract`` command, the final halt) runs shielded from
cancellation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import anyio
import msgspec
import numpy as np

from capsule_actors.actors.steps import AWAITING_EYE, OPEN_LOOP
from capsule_actors.actors.supervisor import HOLD_ON_DROP_TOPICS
from capsule_actors.errors import DeviceError
from capsule_actors.messages import (
    AScanBlock,
    Distance,
    DistanceEstimate,
    JointCommand,
    JointState,
    OperatorCommand,
    Pressure,
    SafetyEvent,
    SwitchCommand,
    SwitchState,
    Volume,
)
from capsule_actors.procedure.machine import (
    FitRequest,
    FitResult,
    MotionRequest,
    MotionStatus,
    ProcedureStatus,
    SensorConfig,
    StepReport,
    SwitchRequest,
    VolumeRequest,
)
from capsule_actors.runtime.graph import Graph, restart
from capsule_actors.runtime.kernel import OVERFLOW_RESERVE

# ------------------------------------------------------------------ rates
CONTROL_RATE_HZ = 100.0  # controller set-points to the 1 kHz inner loop (PI at 10 Hz inside)
SAFETY_RATE_HZ = 100.0  # supervisor deadline checks: 10 ms reaction latency
PROCEDURE_RATE_HZ = 10.0  # procedure timeouts and waits: 100 ms granularity is plenty
JOINT_POLL_HZ = 100.0  # encoder reads
IOP_POLL_HZ = 10.0  # pressure reads (the IOP loop's time constant is seconds)
ASCAN_READ_TIMEOUT_S = 0.5  # the driver's own deadline; here only a cap on a stuck call
VOLUME_TIMEOUT_S = 5.0  # a V-scan takes 0.1 s; 50x is a dead device
Z_MOVE_TIMEOUT_S = 20.0  # the whole 40 mm actuator range at 5 mm/s is 8 s (paper)
COMMAND_TIMEOUT_S = 0.5  # a set-point write
RETRACT_TIMEOUT_S = 2.0  # the shielded retract write + halt
ASCAN_PAUSE_POLL_S = 0.05  # while A-scans are paused, look again every A-scan period

# ------------------------------------------------------------------ capacities
# Inbox sizes, each with the burst it absorbs.
ACQUISITION_CAPACITY = 8  # 20 Hz A-scans: 400 ms of stall before the oldest is dropped
TRACKER_CAPACITY = 8  # same A-scan stream after validation
SMOOTHER_CAPACITY = 32  # 100 Hz joint states + 20 Hz distances: ~250 ms
CONTROLLER_CAPACITY = 64  # 100 Hz ticks + joints + 20 Hz estimates: ~250 ms
SUPERVISOR_CAPACITY = 256  # ~8 topics at up to 100 Hz: ~0.5 s before a safety overflow faults
PROCEDURE_CAPACITY = 128  # joints (100 Hz) + distances (20 Hz) + ticks: ~0.9 s
FIT_CAPACITY = 16  # one fit in flight at a time; V-scans come on request only
ROBOT_CAPACITY = 64  # 100 Hz set-points: 640 ms of a slow serial link
SWITCH_CAPACITY = 4  # a handful of switch commands per step
VOLUME_CAPACITY = 4  # one V-scan request in flight
OPERATOR_CAPACITY = 64  # procedure status changes: a few per step
MONITOR_CAPACITY = 4096  # every distance during cleaning (20 Hz) between progress redraws
assert ACQUISITION_CAPACITY / 20.0 >= 0.4
assert SUPERVISOR_CAPACITY >= 0.5 * (3 * SAFETY_RATE_HZ)

ACTOR_MODULE = "capsule_actors.actors"

# ------------------------------------------------------------------ overflow events
SUPERVISOR_SAFETY_INPUTS = ("joint_state", "distance", "distance_estimate", "pressure",
                            "switch_command", "switch_state")
# The only drops the supervisor hears of (on the "overflow" topic): its own safety
# inputs and the A-scan path into acquisition and tracker.
OVERFLOW_EDGES = (*(f"{t}->supervisor" for t in SUPERVISOR_SAFETY_INPUTS),
                  "ascan_raw->acquisition", "ascan->tracker")
assert len(OVERFLOW_EDGES) <= OVERFLOW_RESERVE  # one reserved slot per edge (superseded events)


@dataclass
class Monitor:
    """What the run command sees of a run (filled by the monitor driver; not replayed)."""

    safety_events: list[SafetyEvent] = field(default_factory=list)
    step_reports: list[StepReport] = field(default_factory=list)
    status: ProcedureStatus | None = None
    cleaning_distances: list[tuple[int, int, float]] = field(default_factory=list)
    open_loop_distances: list[tuple[int, int, float]] = field(default_factory=list)
    device_errors: dict[str, int] = field(default_factory=dict)
    faulted: bool = False
    fault_reason: str = ""
    stop: anyio.Event | None = None
    on_update: Any = None
    place_eye: Any = None  # sim only: put the eye in front of the OCT after pre-op
    # A-scans are not fetched while the pre-op registration runs in air: there
    # is nothing in front of the fibre, and simulating them costs ~15 ms each.
    ascans_paused: bool = False
    # Sim only, for evaluation: returns the world's latest A-scan truth; the
    # monitor snapshots it at every safety event (never seen by an actor).
    truth_probe: Any = None
    event_truths: list[Any] = field(default_factory=list)
    # Sim only, for evaluation: [start_ns, end_ns] spans during which the
    # equatorial scan had the distance interlocks armed (end -1: still open).
    scan_spans: list[list[int]] = field(default_factory=list)
    # The service (capsule_actors.service): the operator's commands, a receive
    # stream of OperatorCommand built by the service; None: the simulated operator.
    operator_commands: Any = None
    # Sim only, for evaluation: the truth monitor (drivers/sim/truth_monitor.py),
    # sampled from the robot's poll, told of safety events and steps.
    truth_monitor: Any = None

    def count_error(self, device: str) -> None:
        self.device_errors[device] = self.device_errors.get(device, 0) + 1

    def request_stop(self) -> None:
        if self.stop is not None:
            self.stop.set()


@dataclass(frozen=True)
class RunOptions:
    seed: int
    quick: bool = False
    skip_steps: tuple[str, ...] = ()
    preop_in_air: bool = True  # registration before the eye is placed (simulation)
    compare_open_loop: bool = False  # repeat the sweep without the distance loop
    overrides: tuple[tuple[str, Any], ...] = ()  # procedure config keys (tests: tiny runs)
    # The service's graphs: the supervisor hears the operator (hold / retract are
    # requests it executes). Off for batch runs, whose recordings stay as they were.
    operator_to_supervisor: bool = False
    # TEST ONLY: SafetyLimits fields replaced in the supervisor's config, so a
    # campaign can show that it finds a weakened interlock (run --test-weaken-supervisor).
    weakened_limits: tuple[tuple[str, float], ...] = ()


def procedure_config(scenario: Any, options: RunOptions) -> dict[str, Any]:
    """The procedure's JSON config: only what a real setup would know."""
    tp = scenario.transpupillary_oct
    half_x, half_y = tp.field_of_view_m[0] / 2, tp.field_of_view_m[1] / 2
    fov_min = [-half_x, -half_y, tp.z_actuator_m]
    fov_max = [half_x, half_y, tp.z_actuator_m + tp.depth_range_m]
    cfg: dict[str, Any] = {
        "seed": options.seed,
        "skip": list(options.skip_steps),
        "oct_from_base_guess": setup_guess(scenario).ravel().tolist(),
        "fov_min_m": fov_min, "fov_max_m": fov_max,
        "z_actuator_range_m": tp.z_actuator_range_m,
        "cornea_index": scenario.eye.cornea_index,
        "iris_thickness_m": scenario.eye.iris_thickness_m,
        "preop_in_air": options.preop_in_air,
        "compare_open_loop": options.compare_open_loop,
        "registration_poses": 6 if options.quick else 12,
        "refractive_steps": 10 if options.quick else 20,
        "fiber_poses": 8 if options.quick else 20,
        "scan_alpha_deg": 6.0 if options.quick else 3.0,
        "scan_max_waypoints": 30 if options.quick else 10_000,
    }
    if options.quick:
        cfg["cleaning_max_s"] = 15.0
    cfg.update(dict(options.overrides))
    return cfg


def setup_guess(scenario: Any) -> np.ndarray:
    """The setup's design value of ``oct_from_base`` that pose selection starts from.

    The scenario carries no separate CAD value, so this stands in for one:
    the true base pose with its rotation rounded to the nearest 5 deg and its
    position to the nearest 5 mm (errors of up to 2.5 deg / 2.5 mm, what a
    drawing of the setup gives). Only pose selection and the tooltip
    detector's axis hint use it; the registration fits from the detections.
    """
    from capsule_actors.geometry import transform_from_euler

    r = scenario.robot
    rot = np.deg2rad(np.round(np.rad2deg(np.asarray(r.base_rotation_rad)) / 5.0) * 5.0)
    pos = np.round(np.asarray(r.base_position_m) / 5e-3) * 5e-3
    return transform_from_euler(tuple(rot), tuple(pos))


def build_graph(scenario: Any, drivers: Any, options: RunOptions, monitor: Monitor) -> Graph:
    """The whole system for ``scenario`` on ``drivers`` (``.robot``, ``.intraocular_oct``,
    ``.transpupillary_oct``, ``.switch``, ``.iop``)."""
    g = Graph(name="capsule-cleaning", seed=options.seed,
              config={"quick": options.quick, "seed": options.seed,
                      "scenario": scenario.to_dict()})
    m = ACTOR_MODULE
    g.timer("control_tick", period_s=1.0 / CONTROL_RATE_HZ)
    g.timer("safety_tick", period_s=1.0 / SAFETY_RATE_HZ, phase_s=0.005)
    g.timer("procedure_tick", period_s=1.0 / PROCEDURE_RATE_HZ, phase_s=0.002)

    g.actor("acquisition", f"{m}.acquisition:Acquisition", capacity=ACQUISITION_CAPACITY,
            inputs={"ascan_raw": "drop_oldest", "switch_state": "block",
                    "switch_request": "block"},
            outputs={"ascan": AScanBlock, "switch_command": SwitchCommand},
            config={"initial_channel": scenario.switch.initial_channel})
    g.actor("tracker", f"{m}.tracker:Tracker", capacity=TRACKER_CAPACITY,
            inputs={"ascan": "drop_oldest", "sensor_config": "block"},
            outputs={"distance": Distance}, supervision=restart(3, 0.05, 0.5))
    g.actor("smoother", f"{m}.smoother:Smoother", capacity=SMOOTHER_CAPACITY,
            inputs={"distance": "block", "joint_state": "drop_oldest",
                    "sensor_config": "block"},
            outputs={"distance_estimate": DistanceEstimate},
            supervision=restart(3, 0.05, 0.5))
    g.actor("controller", f"{m}.controller:Controller", capacity=CONTROLLER_CAPACITY,
            inputs={"motion_request": "block", "control_tick": "drop_oldest",
                    "distance_estimate": "drop_oldest", "joint_state": "drop_oldest",
                    "safety_event": "block"},
            outputs={"motion_command": JointCommand, "motion_status": MotionStatus})
    # Safety inputs use the fault policy: a supervisor that cannot keep up is unsafe.
    # Their drops, and those of the A-scan path, reach it as overflow events
    # (policy in actors/supervisor.py: fault -> retract and refuse; A-scan drop
    # while guarded -> hold). If even its reserved room is full, ChannelOverflow.
    g.overflow_topic("overflow", edges=OVERFLOW_EDGES)
    g.actor("supervisor", f"{m}.supervisor:Supervisor", capacity=SUPERVISOR_CAPACITY,
            inputs={"motion_command": "block", **dict.fromkeys(SUPERVISOR_SAFETY_INPUTS, "fault"),
                    "procedure_status": "block", "safety_tick": "drop_oldest",
                    "overflow": "fault",
                    **({"operator": "block"} if options.operator_to_supervisor else {})},
            outputs={"robot_command": JointCommand, "safety_event": SafetyEvent},
            config={"following_error_max_m": scenario.robot.following_error_limit_m,
                    "iop_target_pa": scenario.iop.target_pa,
                    "switch_echo_timeout_s": 2 * scenario.switch.echo_timeout_s,
                    "hold_on_drop_topics": list(HOLD_ON_DROP_TOPICS),
                    **({"weakened_limits": dict(options.weakened_limits)}
                       if options.weakened_limits else {})})
    g.actor("procedure", f"{m}.procedure:Procedure", capacity=PROCEDURE_CAPACITY,
            inputs={"operator": "block", "procedure_tick": "drop_oldest",
                    "motion_status": "block", "distance": "block",
                    "joint_state": "drop_oldest", "switch_state": "block",
                    "fit_result_calibrator": "block", "fit_result_modeler": "block",
                    "safety_event": "block"},
            outputs={"motion_request": MotionRequest, "sensor_config": SensorConfig,
                     "switch_request": SwitchRequest, "volume_request": VolumeRequest,
                     "fit_request_calibrator": FitRequest, "fit_request_modeler": FitRequest,
                     "procedure_status": ProcedureStatus, "step_report": StepReport},
            config={"config": procedure_config(scenario, options)},
            offload=True)  # its step scripts plan tours and sweeps: ~2 s of CPU at once
    # Fits take seconds of CPU (tooltip detection, segmentation, refraction): on the
    # wall clock their handlers run in a worker thread so the loop keeps polling
    # joints and checking deadlines; on the virtual clock inline (deterministic).
    g.actor("calibrator", f"{m}.calibrator:Calibrator", capacity=FIT_CAPACITY,
            inputs={"fit_request_calibrator": "block", "volume": "block"},
            outputs={"fit_result_calibrator": FitResult}, offload=True)
    g.actor("modeler", f"{m}.modeler:Modeler", capacity=FIT_CAPACITY,
            inputs={"fit_request_modeler": "block", "volume": "block"},
            outputs={"fit_result_modeler": FitResult}, offload=True)
    _drivers(g, drivers, monitor)
    g.validate()
    return g


# ------------------------------------------------------------------ drivers


def _drivers(g: Graph, d: Any, monitor: Monitor) -> None:
    g.driver("intraocular_oct", _ascan_driver(d.intraocular_oct, monitor),
             outputs={"ascan_raw": AScanBlock})
    g.driver("robot", _robot_driver(d.robot, monitor), outputs={"joint_state": JointState},
             inputs={"robot_command": "block"}, capacity=ROBOT_CAPACITY)
    g.driver("switch", _switch_driver(d.switch, monitor), outputs={"switch_state": SwitchState},
             inputs={"switch_command": "block"}, capacity=SWITCH_CAPACITY)
    g.driver("transpupillary_oct", _volume_driver(d.transpupillary_oct, monitor),
             outputs={"volume": Volume}, inputs={"volume_request": "block"},
             capacity=VOLUME_CAPACITY)
    g.driver("iop", _iop_driver(d.iop, monitor), outputs={"pressure": Pressure})
    operator = (_operator_driver(monitor) if monitor.operator_commands is None
                else _service_operator_driver(monitor))
    g.driver("operator", operator, outputs={"operator": OperatorCommand},
             inputs={"procedure_status": "block"}, capacity=OPERATOR_CAPACITY)
    g.driver("monitor", _monitor_driver(monitor), capacity=MONITOR_CAPACITY,
             inputs={"safety_event": "block", "step_report": "block",
                     "procedure_status": "block", "distance": "drop_oldest"})


def preop_world(world: Any, monitor: Monitor) -> None:
    """Simulation: the eye is not in place for the pre-op registration
    (:meth:`SimWorld.move_eye_out_of_view`); the operator driver puts it back
    (``monitor.place_eye`` -> :meth:`SimWorld.restore_eye`) when that step ends."""
    world.move_eye_out_of_view()

    def place() -> None:
        world.restore_eye()
        monitor.ascans_paused = False

    monitor.place_eye = place
    monitor.ascans_paused = True


MAX_LOOPS = 1 << 40  # every driver loop is bounded; this one far beyond any run


def _ascan_driver(oct_: Any, monitor: Monitor):
    async def run(ctx: Any) -> None:
        await oct_.open()
        try:
            for _ in range(MAX_LOOPS):
                if monitor.ascans_paused:
                    await ctx.clock.sleep(ASCAN_PAUSE_POLL_S)
                    continue
                try:
                    with anyio.fail_after(ASCAN_READ_TIMEOUT_S * 2):
                        block = await oct_.read_ascan()
                except (DeviceError, TimeoutError):
                    monitor.count_error("intraocular_oct")
                    await ctx.clock.sleep(0.01)
                    continue
                await ctx.publish(block)
        finally:
            with anyio.CancelScope(shield=True):
                await oct_.close()
    return run


def _robot_driver(robot: Any, monitor: Monitor):
    async def poll(ctx: Any) -> None:
        period_ns = round(1e9 / JOINT_POLL_HZ)
        t_ns = ctx.now_ns()
        for _ in range(MAX_LOOPS):
            try:
                with anyio.fail_after(COMMAND_TIMEOUT_S):
                    state = await robot.read_state()
                await ctx.publish(state)
            except (DeviceError, TimeoutError):
                monitor.count_error("robot.read")
            if monitor.truth_monitor is not None:  # evaluation only; reads the world
                monitor.truth_monitor.sample_to(ctx.now_ns())
            t_ns += period_ns
            await ctx.clock.sleep_until(max(t_ns, ctx.now_ns()))

    async def commands(ctx: Any) -> None:
        for _ in range(MAX_LOOPS):
            cmd = await ctx.receive()
            if cmd.source == "supervisor:retract":
                await _retract(robot, cmd, monitor)
                continue
            try:
                with anyio.fail_after(COMMAND_TIMEOUT_S):
                    await robot.command(cmd)
            except (DeviceError, TimeoutError):
                monitor.count_error("robot.command")

    async def run(ctx: Any) -> None:
        await robot.open()
        try:
            async with anyio.create_task_group() as tg:
                tg.start_soon(poll, ctx)
                tg.start_soon(commands, ctx)
        finally:
            with anyio.CancelScope(shield=True):
                if monitor.faulted:
                    await _halt(robot, monitor)
                await robot.close()
    return run


async def _retract(robot: Any, cmd: JointCommand, monitor: Monitor) -> None:
    """Back out along the shaft; never interrupted by cancellation."""
    with anyio.CancelScope(shield=True):
        try:
            with anyio.fail_after(RETRACT_TIMEOUT_S):
                await robot.command(cmd)
        except (DeviceError, TimeoutError):
            monitor.count_error("robot.retract")
            await _halt(robot, monitor)


async def _halt(robot: Any, monitor: Monitor) -> None:
    with anyio.CancelScope(shield=True):
        try:
            with anyio.fail_after(RETRACT_TIMEOUT_S):
                await robot.halt()
        except (DeviceError, TimeoutError):
            monitor.count_error("robot.halt")


def _switch_driver(switch: Any, monitor: Monitor):
    async def run(ctx: Any) -> None:
        await switch.open()
        try:
            with anyio.fail_after(COMMAND_TIMEOUT_S):
                channel = await switch.query_channel()
            await ctx.publish(SwitchState(stamp_ns=ctx.now_ns(), channel=channel))
            for _ in range(MAX_LOOPS):
                cmd = await ctx.receive()
                try:
                    with anyio.fail_after(COMMAND_TIMEOUT_S):
                        echo = await switch.set_channel(cmd.channel)
                except (DeviceError, TimeoutError):
                    monitor.count_error("switch")  # no echo: the supervisor's deadline
                    continue
                await ctx.publish(SwitchState(stamp_ns=ctx.now_ns(), channel=echo))
        finally:
            with anyio.CancelScope(shield=True):
                await switch.close()
    return run


def _volume_driver(toct: Any, monitor: Monitor):
    async def run(ctx: Any) -> None:
        await toct.open()
        try:
            for _ in range(MAX_LOOPS):
                req = await ctx.receive()
                try:
                    z = req.z_actuator_m
                    if z is not None and z != getattr(toct, "z_actuator_m", None):
                        with anyio.fail_after(Z_MOVE_TIMEOUT_S):
                            await toct.move_z_actuator(z)
                    with anyio.fail_after(VOLUME_TIMEOUT_S):
                        vol = await toct.acquire_volume()
                except (DeviceError, TimeoutError):
                    monitor.count_error("transpupillary_oct")
                    continue
                # The request id rides in seq so the fit that asked for it finds it.
                await ctx.publish(msgspec.structs.replace(vol, seq=req.request_id))
        finally:
            with anyio.CancelScope(shield=True):
                await toct.close()
    return run


def _iop_driver(iop: Any, monitor: Monitor):
    async def run(ctx: Any) -> None:
        await iop.open()
        period_ns = round(1e9 / IOP_POLL_HZ)
        t_ns = ctx.now_ns()
        try:
            for _ in range(MAX_LOOPS):
                try:
                    with anyio.fail_after(COMMAND_TIMEOUT_S):
                        p = await iop.read_pressure()
                    await ctx.publish(p)
                except (DeviceError, TimeoutError):
                    monitor.count_error("iop")
                t_ns += period_ns
                await ctx.clock.sleep_until(max(t_ns, ctx.now_ns()))
        finally:
            with anyio.CancelScope(shield=True):
                await iop.close()
    return run


def _operator_driver(monitor: Monitor):
    """The simulated operator: presses start; after the pre-op registration
    places the eye (``monitor.place_eye``) and says so."""
    async def run(ctx: Any) -> None:
        await ctx.clock.sleep(0.2)  # once the devices have reported
        await ctx.publish(OperatorCommand(stamp_ns=ctx.now_ns(), command="start"))
        for _ in range(MAX_LOOPS):
            status = await ctx.receive()
            if status.detail == AWAITING_EYE and monitor.place_eye is not None:
                monitor.place_eye()
                monitor.place_eye = None
                await ctx.publish(OperatorCommand(stamp_ns=ctx.now_ns(), command="eye_placed"))
    return run


def _service_operator_driver(monitor: Monitor):
    """The service's operator: publishes what the operator socket sends
    (``monitor.operator_commands``), and places the simulated eye like the
    simulated operator does."""
    async def statuses(ctx: Any) -> None:
        for _ in range(MAX_LOOPS):
            status = await ctx.receive()
            if status.detail == AWAITING_EYE and monitor.place_eye is not None:
                monitor.place_eye()
                monitor.place_eye = None
                await ctx.publish(OperatorCommand(stamp_ns=ctx.now_ns(), command="eye_placed"))

    async def run(ctx: Any) -> None:
        async with anyio.create_task_group() as tg:
            tg.start_soon(statuses, ctx)
            async for command, argument in monitor.operator_commands:
                await ctx.publish(OperatorCommand(stamp_ns=ctx.now_ns(), command=command,
                                                  argument=argument))
            tg.cancel_scope.cancel()  # the service closed the stream: this graph is ending
    return run


FAULT_GRACE_S = 1.0  # after a fault, let the shielded retract play out before stopping


def _monitor_driver(monitor: Monitor):
    async def run(ctx: Any) -> None:
        cleaning_active = False
        open_loop = False
        for _ in range(MAX_LOOPS):
            topic, msg = await ctx.receive_with_topic()
            if topic == "safety_event":
                monitor.safety_events.append(msg)
                monitor.event_truths.append(monitor.truth_probe() if monitor.truth_probe
                                            else None)
                if monitor.truth_monitor is not None:
                    monitor.truth_monitor.on_safety_event(msg.stamp_ns, msg.level, msg.reason)
                if msg.level == "fault" and not monitor.faulted:
                    monitor.faulted = True
                    monitor.fault_reason = f"{msg.reason}: {msg.detail}"
                    await ctx.clock.sleep(FAULT_GRACE_S)
                    monitor.request_stop()
            elif topic == "step_report":
                monitor.step_reports.append(msg)
            elif topic == "procedure_status":
                monitor.status = msg
                if monitor.truth_monitor is not None:
                    monitor.truth_monitor.on_step(msg.stamp_ns, msg.step)
                cleaning_active = msg.step == "cleaning" and msg.distance_guarded
                scanning = msg.step == "equatorial_scan" and msg.distance_guarded
                spans = monitor.scan_spans
                if scanning and (not spans or spans[-1][1] >= 0):
                    spans.append([msg.stamp_ns, -1])
                elif not scanning and spans and spans[-1][1] < 0:
                    spans[-1][1] = msg.stamp_ns
                open_loop = msg.detail == OPEN_LOOP
                if msg.phase in ("done", "aborted"):
                    monitor.request_stop()
            elif topic == "distance" and cleaning_active and math.isfinite(msg.distance_m):
                sample = (msg.stamp_ns, msg.seq, msg.distance_m)
                (monitor.open_loop_distances if open_loop else monitor.cleaning_distances
                 ).append(sample)
            if monitor.on_update is not None:
                monitor.on_update(topic, msg)
    return run


# ------------------------------------------------------------------ the graph as a table


def graph_table(description: dict[str, Any]) -> str:
    """The wired graph (``Graph.describe()``) as the Markdown table of docs/architecture.md
    (a test holds the document to it): one row per topic, its message type, producer
    and subscribers with their overflow policy; drivers are marked ``*``."""
    drivers = description["drivers"]
    consumers: dict[str, list[str]] = {}
    for kind, table in (("", description["actors"]), ("*", drivers)):
        for name, spec in table.items():
            for topic, policy in spec["inputs"].items():
                consumers.setdefault(topic, []).append(f"{name}{kind} ({policy})")
    rows = ["| topic | type | producer | subscribers (overflow policy) |", "|---|---|---|---|"]
    for topic, spec in description["topics"].items():
        kind = spec["schema"].split("/")[0].rpartition(".")[2]
        producer = spec["producer"]
        if producer in description["timers"]:
            producer = f"timer ({1e9 / description['timers'][producer]['period_ns']:g} Hz)"
        elif producer in drivers:
            producer += "*"
        rows.append(f"| `{topic}` | {kind} | {producer} | "
                    f"{', '.join(sorted(consumers.get(topic, []))) or '-'} |")
    rows += ["", "| actor | inbox capacity | supervision |", "|---|---|---|"]
    for name, spec in description["actors"].items():
        sup = spec["supervision"]
        how = sup["policy"]
        if how == "restart":
            how = (f"restart ({sup['max_restarts']}x, {sup['backoff_initial_s']:g}.."
                   f"{sup['backoff_max_s']:g} s backoff)")
        rows.append(f"| {name} | {spec['capacity']} | {how} |")
    return "\n".join(rows) + "\n"


def wired_graph_description() -> dict[str, Any]:
    """``describe()`` of the batch run's graph on the built-in scenario (docs, tests)."""
    from capsule_actors.drivers.sim.scenario import load_scenario
    from capsule_actors.drivers.sim.world import SimWorld

    scenario = load_scenario(None)
    return build_graph(scenario, SimWorld.from_scenario(scenario, lambda: 0),
                       RunOptions(seed=scenario.seed), Monitor()).describe()


if __name__ == "__main__":  # python -m capsule_actors.wiring: the table for the docs
    print(graph_table(wired_graph_description()), end="")
