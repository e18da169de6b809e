"""``capsule-actors device``: bench bring-up of the serial devices and their emulators.

::

    capsule-actors device emulate robot|switch|iop [--seed N] [--link PATH]
    capsule-actors device switch --port P set 2 | query
    capsule-actors device robot  --port P state | move T1_DEG T2_DEG D3_MM T4_DEG
                                          | stage X_MM Y_MM Z_MM | halt
    capsule-actors device iop    --port P read | set MMHG

Degrees, millimetres, micrometres and mmHg exist only here, at the operator's
edge; the drivers take SI. ``emulate`` prints the port path on one line and
serves until interrupted (Ctrl-C or SIGTERM). Errors are one line on stderr:
exit 2 for bad input (bad arguments, a malformed reply), 1 for a device that
timed out, went away or refused the command.
"""

from __future__ import annotations

import argparse
import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from capsule_actors.drivers.serial_iop import SerialIOP
    from capsule_actors.drivers.serial_robot import SerialRobot
    from capsule_actors.drivers.serial_switch import SerialSwitch

DEVICES = ("robot", "switch", "iop")
MOVE_ARGS = (("t1_deg", "joint theta1, degrees"), ("t2_deg", "joint theta2, degrees"),
             ("d3_mm", "insertion d3, mm"), ("t4_deg", "tool roll theta4, degrees"))
EMULATE_POLL_S = 0.5  # how often the foreground emulator checks for SIGTERM
MAX_BAUD = 10_000_000  # no UART on the bench goes past 4 Mbaud; termios overflows near 2**31


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "device", help="talk to a real or emulated serial device (bench bring-up)",
        description="Talk to a real or emulated serial device, or run an emulator on a pty.")
    devices = parser.add_subparsers(dest="device", metavar="DEVICE", required=True)

    emulate = devices.add_parser(
        "emulate", help="serve a device protocol on a pty",
        description="Serve a device's serial protocol on a pty (prints the port path on one "
                    "line) until Ctrl-C or SIGTERM; docs/protocols.md.")
    emulate.add_argument("kind", choices=DEVICES, help="the device to emulate: "
                         + ", ".join(DEVICES))
    emulate.add_argument("--seed", type=int, default=0, help="seed of noise and garbage bytes")
    emulate.add_argument("--link", help="also keep a symlink to the pty at this path (a new "
                         "path: never replaces a file)")

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--port", required=True, help="serial device path")
    common.add_argument("--baud", type=int, help="line rate (default: the device's)")
    common.add_argument("--timeout", type=float, help="reply deadline, s (default: the device's)")

    switch = devices.add_parser("switch", parents=[common], help="optical switch",
                                description="The 1x2 optical switch: select or read the "
                                            "fibre channel.")
    actions = switch.add_subparsers(dest="action", metavar="ACTION", required=True)
    _action(actions, "set", "select a channel").add_argument(
        "channel", type=int, help="1 = intraocular probe, 2 = transpupillary OCT")
    _action(actions, "query", "read the channel")

    robot = devices.add_parser("robot", parents=[common], help="RCM arm + XYZ stage",
                               description="The RCM arm and its XYZ stage: read the state, "
                                           "move, halt.")
    actions = robot.add_subparsers(dest="action", metavar="ACTION", required=True)
    _action(actions, "state", "read encoders, following error, faults")
    move = _action(actions, "move", "joint set-point (degrees, mm)")
    for name, meaning in MOVE_ARGS:
        move.add_argument(name, type=float, metavar=name.upper(), help=meaning)
    stage = _action(actions, "stage", "stage set-point (mm)")
    for name in ("x_mm", "y_mm", "z_mm"):
        stage.add_argument(name, type=float, metavar=name.upper(),
                           help=f"stage {name[0]} in the base frame, mm")
    _action(actions, "halt", "stop all motion")

    iop = devices.add_parser("iop", parents=[common], help="intraocular-pressure controller",
                             description="The intraocular-pressure controller: read the "
                                         "pressure or set its target.")
    actions = iop.add_subparsers(dest="action", metavar="ACTION", required=True)
    _action(actions, "read", "read the pressure")
    _action(actions, "set", "set the target (mmHg)").add_argument(
        "mmhg", type=float, help="target pressure, mmHg")

    parser.set_defaults(func=run)


def _action(actions: argparse._SubParsersAction, name: str, text: str
            ) -> argparse.ArgumentParser:
    """A device action whose ``--help`` says what it does (the same text as its help)."""
    return actions.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".")


def run(args: argparse.Namespace) -> int:
    from capsule_actors.errors import BadInput

    if args.device == "emulate":
        return _emulate(args)
    import anyio

    try:
        line = anyio.run(_talk, args)
    except ValueError as exc:  # an argument the driver refuses (channel 5, NaN, ...)
        raise BadInput(str(exc)) from exc
    print(line)
    return 0


def _emulate(args: argparse.Namespace) -> int:
    import signal
    import threading

    from capsule_actors.drivers.emulators import make_emulator
    from capsule_actors.errors import BadInput

    if args.seed < 0:
        raise BadInput(f"--seed {args.seed} must be >= 0")
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    emulator = make_emulator(args.kind, seed=args.seed, link_path=args.link)
    try:
        print(emulator.start(), flush=True)
        while not stop.wait(EMULATE_POLL_S):
            pass
    except KeyboardInterrupt:
        pass  # Ctrl-C is how a bench emulator is meant to end
    finally:
        emulator.stop()
        signal.signal(signal.SIGTERM, previous)
    return 0


def _driver_options(args: argparse.Namespace) -> dict[str, float | int]:
    options: dict[str, float | int] = {}
    if args.baud is not None:
        if not 0 < args.baud <= MAX_BAUD:
            raise ValueError(f"--baud {args.baud} must be a line rate in 1..{MAX_BAUD}")
        options["baud"] = args.baud
    if args.timeout is not None:
        if not (math.isfinite(args.timeout) and args.timeout > 0):
            raise ValueError(f"--timeout {args.timeout} must be a positive number of seconds")
        options["timeout_s"] = args.timeout
    return options


async def _talk(args: argparse.Namespace) -> str:
    import time

    from capsule_actors.drivers.serial_iop import SerialIOP
    from capsule_actors.drivers.serial_robot import SerialRobot
    from capsule_actors.drivers.serial_switch import SerialSwitch

    drivers: dict[str, type[SerialRobot | SerialSwitch | SerialIOP]] = {
        "robot": SerialRobot, "switch": SerialSwitch, "iop": SerialIOP}
    # The bench tool is its own wiring: its clock is the wall clock.
    driver = drivers[args.device](args.port, time.time_ns, **_driver_options(args))
    await driver.open()
    try:
        if args.device == "switch":
            return await _switch(driver, args)
        if args.device == "robot":
            return await _robot(driver, args)
        return await _iop(driver, args)
    finally:
        await driver.close()


async def _switch(driver: SerialSwitch, args: argparse.Namespace) -> str:
    if args.action == "set":
        return f"channel {await driver.set_channel(args.channel)}"
    return f"channel {await driver.query_channel()}"


async def _robot(driver: SerialRobot, args: argparse.Namespace) -> str:
    from capsule_actors.messages import JointCommand

    if args.action == "move":
        await driver.command(JointCommand(
            stamp_ns=0, theta1_rad=math.radians(args.t1_deg), theta2_rad=math.radians(args.t2_deg),
            d3_m=args.d3_mm * 1e-3, theta4_rad=math.radians(args.t4_deg), source="cli"))
        return "move accepted"
    if args.action == "stage":
        await driver.move_stage(args.x_mm * 1e-3, args.y_mm * 1e-3, args.z_mm * 1e-3)
        return "stage move accepted"
    if args.action == "halt":
        await driver.halt()
        return "halted"
    s = await driver.read_state()
    return (f"theta1 {math.degrees(s.theta1_rad):.5f} deg  theta2 {math.degrees(s.theta2_rad):.5f} "
            f"deg  d3 {s.d3_m * 1e3:.3f} mm  theta4 {math.degrees(s.theta4_rad):.5f} deg  "
            f"stage {s.stage_x_m * 1e3:.3f} {s.stage_y_m * 1e3:.3f} {s.stage_z_m * 1e3:.3f} mm  "
            f"following_error {s.following_error_m * 1e6:.0f} µm  fault {s.fault or 'none'}")


async def _iop(driver: SerialIOP, args: argparse.Namespace) -> str:
    from capsule_actors.safety import PA_PER_MMHG

    if args.action == "set":
        target_pa = args.mmhg * PA_PER_MMHG
        await driver.set_target(target_pa)
        return f"target {args.mmhg:.2f} mmHg ({round(target_pa)} Pa)"
    reading = await driver.read_pressure()
    return f"iop {reading.iop_pa / PA_PER_MMHG:.2f} mmHg ({reading.iop_pa:.0f} Pa)"
