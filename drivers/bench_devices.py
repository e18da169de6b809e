"""Bench dry run: the serial robot, switch and IOP named in a devices file, the
two OCTs simulated against the virtual eye (``capsule-actors run --devices``).

There is no OCT hardware driver (no vendor SDK), so both OCTs stay
:class:`~capsule_actors.drivers.sim.world.SimWorld` views. For them to see
the tool where the real (or emulated) robot is, the world follows the
measured joints (:meth:`SimWorld.follow_measured_joints`): every
:class:`~capsule_actors.messages.JointState` the serial robot returns is given
to the world before the graph sees it, and every channel the serial switch
echoes is recorded in the world, which gates the simulated OCT paths. The
serial drivers do all device I/O; nothing here talks to a port directly::

    bench = bench_drivers(world, devices, clock.now_ns)    # a drivers/base.py bundle
    await prepare_bench(bench, scenario)                    # before the graph runs
    build_graph(scenario, bench, options, monitor)

:func:`prepare_bench` opens each real device once (identification), checks the
robot stands at the scenario's start pose (or drives it there when the devices
file says ``move_to_start = true``), sets the IOP target when asked
(``set_target = true``) and closes them again; the graph's driver tasks then
reopen them. See ``docs/lab.md``.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import anyio
import numpy as np
from capsule_actors.drivers.devices_config import DevicePort, DevicesConfig
from capsule_actors.drivers.serial_iop import IOP_BAUD, IOP_TIMEOUT_S, SerialIOP
from capsule_actors.drivers.serial_robot import ROBOT_BAUD, ROBOT_TIMEOUT_S, SerialRobot
from capsule_actors.drivers.serial_switch import SWITCH_BAUD, SWITCH_TIMEOUT_S, SerialSwitch
from capsule_actors.drivers.sim.world import SimWorld

from capsule_actors.errors import BadInput, DeviceError, DeviceTimeout
from capsule_actors.messages import JointCommand, JointState, Pressure

DEFAULTS: dict[str, tuple[int, float]] = {  # (baud, timeout_s) of each serial driver
    "robot": (ROBOT_BAUD, ROBOT_TIMEOUT_S),
    "switch": (SWITCH_BAUD, SWITCH_TIMEOUT_S),
    "iop": (IOP_BAUD, IOP_TIMEOUT_S),
}
# The robot counts as at the start pose within 1 mrad (10 um at a 10 mm lever) and
# 20 um: far below what the procedure's first moves correct, far above the 1 urad /
# 1 um encoder quantum and a settled servo.
START_TOLERANCE_RAD = 1e-3
START_TOLERANCE_M = 20e-6
START_POLL_S = 0.05
START_MOVE_TIMEOUT_S = 30.0  # 85 deg at the 30 deg/s limit is 3 s; 25 mm of stage at 2 mm/s 13 s
START_MAX_POLLS = round(START_MOVE_TIMEOUT_S / START_POLL_S)
assert START_MAX_POLLS * START_POLL_S >= START_MOVE_TIMEOUT_S


class _BenchDevice:
    """A serial driver that also tells the simulated world what it saw."""

    def __init__(self, serial: Any, world: SimWorld) -> None:
        self.serial = serial
        self.name = serial.name
        self._world = world

    @property
    def stats(self) -> Any:
        return self.serial.stats

    async def open(self) -> None:
        await self.serial.open()

    async def close(self) -> None:
        await self.serial.close()


class BenchRobot(_BenchDevice):
    """RobotDriver: a :class:`SerialRobot` whose joint states also place the simulated tool."""

    serial: SerialRobot

    async def open(self) -> None:
        """Open the port, then read once so the world knows the pose before any A-scan."""
        await self.serial.open()
        try:
            await self.read_state()
        except BaseException:
            await self.serial.close()
            raise

    async def read_state(self) -> JointState:
        state = await self.serial.read_state()
        self._world.observe_joint_state(state)
        return state

    async def command(self, setpoint: JointCommand) -> None:
        await self.serial.command(setpoint)

    async def move_stage(self, x_m: float, y_m: float, z_m: float) -> None:
        await self.serial.move_stage(x_m, y_m, z_m)

    async def halt(self) -> None:
        await self.serial.halt()


class BenchSwitch(_BenchDevice):
    """OpticalSwitchDriver: a :class:`SerialSwitch` whose echoes gate the simulated OCTs.

    The mirror moves somewhere between the request and the echo, so the world
    takes the whole interval as switching (neither OCT path delivers then). A
    set that times out leaves the world on the last echoed channel; the
    supervisor faults on the missing echo (``switch_echo_timeout_s``).
    """

    serial: SerialSwitch

    def _observe(self, t0_ns: int, channel: int) -> None:
        w = self._world
        if channel != w.switch_channel:
            w.record_switch(t0_ns, max(t0_ns, int(w.now_ns())), channel)
            w.switch_channel = channel

    async def set_channel(self, channel: int) -> int:
        t0_ns = int(self._world.now_ns())
        echo = await self.serial.set_channel(channel)
        self._observe(t0_ns, echo)
        return echo

    async def query_channel(self) -> int:
        t0_ns = int(self._world.now_ns())
        channel = await self.serial.query_channel()
        self._observe(t0_ns, channel)
        return channel


@dataclass
class BenchDrivers:
    """The driver bundle :func:`capsule_actors.wiring.build_graph` takes (drivers/base.py)."""

    robot: Any
    intraocular_oct: Any
    transpupillary_oct: Any
    switch: Any
    iop: Any
    devices: DevicesConfig
    identities: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)  # what prepare_bench did, for the summary

    def serial(self, device: str) -> Any:
        """The serial driver of ``device`` (None when it is simulated)."""
        d = getattr(self, device)
        return getattr(d, "serial", d) if self.devices.is_real(device) else None

    def describe(self) -> dict[str, Any]:
        """Recording metadata: which devices were real, their ports and line settings."""
        out = self.devices.describe()
        for name in self.devices.devices:
            baud, timeout_s = _line(self.devices.devices[name])
            out[name].update(baud=baud, timeout_s=timeout_s,
                             identity=self.identities.get(name, ""))
        out["devices_file"] = self.devices.path
        out["setup"] = list(self.notes)  # what prepare_bench did before the recording began
        return out

    def report(self) -> dict[str, Any]:
        """After the run: each real device's link counters."""
        out: dict[str, Any] = {}
        for name, d in self.devices.devices.items():
            s = self.serial(name).stats
            out[name] = {"port": d.port, "opens": s.opens, "disconnects": s.disconnects,
                         "reconnect_attempts": s.reconnect_attempts,
                         "bytes_written": s.bytes_written, "bytes_read": s.bytes_read,
                         "discarded_bytes": s.discarded_bytes, "stale_frames": s.stale_frames,
                         "last_error": s.last_error}
        return out


def _line(d: DevicePort) -> tuple[int, float]:
    baud, timeout_s = DEFAULTS[d.device]
    return (d.baud if d.baud is not None else baud,
            d.timeout_s if d.timeout_s is not None else timeout_s)


def bench_drivers(world: SimWorld, devices: DevicesConfig,
                  now_ns: Callable[[], int]) -> BenchDrivers:
    """The world's simulated drivers, with the devices file's real ones in their place."""
    robot: Any = world.robot
    switch: Any = world.switch
    iop: Any = world.iop
    if devices.is_real("robot"):
        baud, timeout_s = _line(devices.devices["robot"])
        world.follow_measured_joints()
        robot = BenchRobot(SerialRobot(devices.devices["robot"].port, now_ns, baud=baud,
                                       timeout_s=timeout_s), world)
    if devices.is_real("switch"):
        baud, timeout_s = _line(devices.devices["switch"])
        switch = BenchSwitch(SerialSwitch(devices.devices["switch"].port, now_ns, baud=baud,
                                          timeout_s=timeout_s), world)
    if devices.is_real("iop"):
        baud, timeout_s = _line(devices.devices["iop"])
        iop = SerialIOP(devices.devices["iop"].port, now_ns, baud=baud, timeout_s=timeout_s)
    # The A-scan synthesis must not hold the event loop on the wall clock (see
    # SimIntraocularOCT.offload_synthesis). Only while the world follows the real
    # robot: then nothing on the loop steps the world's models, which the worker
    # thread reads from snapshots; with the simulated robot the thread would step the
    # arm model concurrently with the joint polls, so it stays inline.
    world.intraocular_oct.offload_synthesis = world.follows_measured_joints
    return BenchDrivers(robot=robot, intraocular_oct=world.intraocular_oct,
                        transpupillary_oct=world.transpupillary_oct, switch=switch, iop=iop,
                        devices=devices)


# ------------------------------------------------------------------ before the run


async def prepare_bench(bench: BenchDrivers, scenario: Any) -> None:
    """Identify every real device and bring it to the scenario's starting state.

    Raises ``DeviceError`` (exit 1) for a device that is absent, silent or
    refuses, :class:`BadInput` (exit 2) for a robot away from the start pose
    without ``move_to_start``. Each device is closed again on every path.
    """
    if bench.devices.is_real("robot"):
        await _prepare_robot(bench, scenario)
    if bench.devices.is_real("switch"):
        sw = bench.switch.serial
        await sw.open()
        try:
            bench.notes.append(f"switch on channel {await bench.switch.query_channel()}")
        finally:
            await sw.close()
        bench.identities["switch"] = "no identify command (Agiltron-style)"
    if bench.devices.is_real("iop"):
        await _prepare_iop(bench, scenario)


async def _prepare_robot(bench: BenchDrivers, scenario: Any) -> None:
    robot: BenchRobot = bench.robot
    cfg = bench.devices.devices["robot"]
    await robot.open()
    try:
        bench.identities["robot"] = robot.serial.identity
        q0 = np.asarray(scenario.robot.initial_joints, dtype=np.float64)
        stage0 = np.asarray(scenario.robot.stage_m, dtype=np.float64)
        state = await robot.read_state()
        if _at_start(state, q0, stage0):
            bench.notes.append("robot at the scenario's start pose")
            return
        if not cfg.move_to_start:
            raise BadInput(f"robot on {cfg.port} is at {_pose_text(state)}, not the scenario's "
                           f"start pose {_start_text(q0, stage0)}; move it there (capsule-actors "
                           f"device robot --port {cfg.port} {_move_args(q0, stage0)}) or set "
                           "move_to_start = true in [robot] of the devices file")
        await _move_to_start(robot, q0, stage0)
        bench.notes.append(f"robot driven to the start pose {_start_text(q0, stage0)}")
    finally:
        await robot.close()


def _axes(state: JointState) -> np.ndarray:
    return np.array([state.theta1_rad, state.theta2_rad, state.d3_m, state.theta4_rad,
                     state.stage_x_m, state.stage_y_m, state.stage_z_m])


def _at_start(state: JointState, q0: np.ndarray, stage0: np.ndarray) -> bool:
    err = np.abs(_axes(state) - np.concatenate([q0, stage0]))
    linear = np.array([False, False, True, False, True, True, True])
    return bool(np.all(err[~linear] <= START_TOLERANCE_RAD)
                and np.all(err[linear] <= START_TOLERANCE_M))


def _move_args(q: np.ndarray, stage: np.ndarray) -> str:
    """The ``device robot`` arguments that reach ``q`` and ``stage`` (deg, mm)."""
    deg = [math.degrees(float(q[i])) for i in (0, 1, 3)]
    return (f"move {deg[0]:.6g} {deg[1]:.6g} {q[2] * 1e3:.6g} {deg[2]:.6g}; ... stage "
            f"{stage[0] * 1e3:.6g} {stage[1] * 1e3:.6g} {stage[2] * 1e3:.6g}")


def _pose_text(state: JointState) -> str:
    a = _axes(state)
    return _start_text(a[:4], a[4:])


def _start_text(q: np.ndarray, stage: np.ndarray) -> str:
    return (f"(theta1 {math.degrees(q[0]):.3f} deg, theta2 {math.degrees(q[1]):.3f} deg, "
            f"d3 {q[2] * 1e3:.3f} mm, theta4 {math.degrees(q[3]):.3f} deg, stage "
            f"{stage[0] * 1e3:.3f} {stage[1] * 1e3:.3f} {stage[2] * 1e3:.3f} mm)")


async def _move_to_start(robot: BenchRobot, q0: np.ndarray, stage0: np.ndarray) -> None:
    """Joint-space move to the start pose (stage first), then wait until it settles.

    This is the operator's pre-run positioning, before the supervisor runs:
    a dry run only (no eye in front of the tool), as the devices file says.
    The arm is halted if the move fails, faults or does not settle in time.
    """
    try:
        await robot.move_stage(float(stage0[0]), float(stage0[1]), float(stage0[2]))
        await robot.command(JointCommand(
            stamp_ns=0, theta1_rad=float(q0[0]), theta2_rad=float(q0[1]), d3_m=float(q0[2]),
            theta4_rad=float(q0[3]), source="bench:move_to_start"))
        state = await robot.read_state()
        for _ in range(START_MAX_POLLS):
            await anyio.sleep(START_POLL_S)
            state = await robot.read_state()
            if state.fault:
                raise DeviceError(f"robot: fault {state.fault} while moving to the start pose")
            if _at_start(state, q0, stage0):
                return
        raise DeviceTimeout(f"robot: not at the start pose {_start_text(q0, stage0)} "
                            f"{START_MOVE_TIMEOUT_S:g} s after the move (now "
                            f"{_pose_text(state)})")
    except BaseException:
        # The original error is what the operator needs; a halt that fails too
        # (the port is gone) adds nothing to it.
        with anyio.CancelScope(shield=True), contextlib.suppress(DeviceError):
            await robot.halt()
        raise


async def _prepare_iop(bench: BenchDrivers, scenario: Any) -> None:
    from capsule_actors.safety import PA_PER_MMHG

    iop: SerialIOP = bench.iop
    cfg = bench.devices.devices["iop"]
    await iop.open()
    try:
        bench.identities["iop"] = iop.identity
        if cfg.set_target:
            await iop.set_target(scenario.iop.target_pa)
            bench.notes.append(f"iop target set to {scenario.iop.target_pa / PA_PER_MMHG:.1f} "
                               "mmHg (the scenario's)")
        reading: Pressure = await iop.read_pressure()
        bench.notes.append(f"iop reads {reading.iop_pa / PA_PER_MMHG:.1f} mmHg")
    finally:
        await iop.close()
