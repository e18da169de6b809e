"""Simulated RCM arm + XYZ stage (RobotDriver) on the world's inner-loop model.

Joint set-points go to the motor PID model (:mod:`capsule_actors.drivers.sim.robot_model`)
of the true arm; readings are the quantised encoders. As on the real
controller (``docs/protocols.md``), ``following_error_m`` is the d3 axis's
profile-minus-actual error (signed) and ``fault`` names ``FOLLOWING`` when any
axis's following error, expressed at the tooltip, exceeds
``robot.following_error_limit_um``. Commands outside the joint limits or the
stage travel are refused with :class:`DeviceRejected`, like ``ERR 4 LIMIT``.

Faults: ``encoder_freeze`` (readings stop updating), ``motor_stall`` and
``following_error`` (applied inside the model), ``serial_disconnect`` and
``latency_spike`` (every call).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from capsule_actors.drivers.sim.robot_model import STAGE_TRAVEL_M

from capsule_actors.errors import DeviceRejected
from capsule_actors.messages import JointCommand, JointState

if TYPE_CHECKING:
    from capsule_actors.drivers.sim.world import SimWorld

DEVICE = "robot"
MIN_LEVER_M = 5e-3  # angle errors are reported at the tip, at least 5 mm from the RCM
_JOINTS = ("theta1_rad", "theta2_rad", "d3_m", "theta4_rad")


class SimRobot:
    """RobotDriver over :class:`SimWorld`; create it through the world."""

    name = "sim_robot"

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        self._open = False
        self.commands = 0

    async def open(self) -> None:
        self._world.check_link(DEVICE)
        self._open = True

    async def close(self) -> None:
        self._open = False

    def _check_open(self) -> None:
        assert self._open, "SimRobot: open() first"

    async def read_state(self) -> JointState:
        """Encoder readings now (frozen during ``encoder_freeze``)."""
        self._check_open()
        await self._world.fault_gate(DEVICE)
        w = self._world
        with w.lock:  # the A-scan synthesis may read the arm from a thread (wall clock)
            w.advance_robot()
            if w.frozen_snapshot is not None:
                reading, ferr = w.frozen_snapshot
            else:
                reading, ferr = w.arm.encoder(), w.arm.following_error()
        return JointState(
            stamp_ns=int(w.now_ns()),
            theta1_rad=float(reading[0]), theta2_rad=float(reading[1]),
            d3_m=float(reading[2]), theta4_rad=float(reading[3]),
            stage_x_m=float(reading[4]), stage_y_m=float(reading[5]),
            stage_z_m=float(reading[6]),
            following_error_m=float(ferr[2]),
            fault=self._fault_text(reading, ferr),
        )

    def _fault_text(self, reading: np.ndarray, ferr: np.ndarray) -> str:
        lever = max(float(reading[2]), MIN_LEVER_M)
        at_tip = np.abs(ferr) * np.array([lever, lever, 1.0, 0.0, 1.0, 1.0, 1.0])
        limit = self._world.scenario.robot.following_error_limit_m
        return "FOLLOWING" if bool(np.any(at_tip > limit)) else ""

    async def command(self, setpoint: JointCommand) -> None:
        """New joint target for the inner loop; ``DeviceRejected`` outside the limits."""
        self._check_open()
        q = np.array([setpoint.theta1_rad, setpoint.theta2_rad, setpoint.d3_m,
                      setpoint.theta4_rad])
        w = self._world
        for i, name in enumerate(_JOINTS):
            if not math.isfinite(q[i]):
                raise DeviceRejected(f"sim robot: ERR 3 RANGE {name}={q[i]!r}")
            if not w.limits.lower[i] <= q[i] <= w.limits.upper[i]:
                raise DeviceRejected(f"sim robot: ERR 4 LIMIT {name}={q[i]:.6g} outside "
                                     f"{w.limits.lower[i]:.6g}..{w.limits.upper[i]:.6g}")
        await w.fault_gate(DEVICE)
        with w.lock:
            w.advance_robot()
            w.arm.set_target(q, slice(0, 4))
        self.commands += 1

    async def move_stage(self, x_m: float, y_m: float, z_m: float) -> None:
        """New stage target (the RCM position in {b}); ``DeviceRejected`` outside travel."""
        self._check_open()
        xyz = np.array([x_m, y_m, z_m], dtype=np.float64)
        if not np.all(np.isfinite(xyz)) or np.any(np.abs(xyz) > STAGE_TRAVEL_M):
            raise DeviceRejected(f"sim robot: ERR 4 LIMIT stage {xyz.tolist()} outside "
                                 f"+-{STAGE_TRAVEL_M:g} m")
        w = self._world
        await w.fault_gate(DEVICE)
        with w.lock:
            w.advance_robot()
            w.arm.set_target(xyz, slice(4, 7))

    async def halt(self) -> None:
        """Hold position at once (target and profile := current reading)."""
        self._check_open()
        w = self._world
        await w.fault_gate(DEVICE)
        with w.lock:
            w.advance_robot()
            w.arm.hold()
