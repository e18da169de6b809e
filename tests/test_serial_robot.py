"""SerialRobot against its emulator over a real pty (faults, unplug, limits)."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path

import anyio
import numpy as np
import pytest
from capsule_actors.drivers import protocols as p
from capsule_actors.drivers.emulators import (
    GARBAGE_BYTES,
    Fault,
    PtyEmulator,
    Reply,
    RobotServer,
)
from capsule_actors.drivers.serial_port import ReconnectPolicy
from capsule_actors.drivers.serial_robot import SerialRobot

from capsule_actors.errors import DeviceDisconnected, DeviceRejected, DeviceTimeout, FrameError
from capsule_actors.messages import JointCommand

pytestmark = pytest.mark.anyio

GENEROUS_TIMEOUT_S = 2.0  # the emulator answers in ~2 ms; this only bounds a hung test
SHORT_TIMEOUT_S = 0.3  # used where the test expects the deadline to fire
FAST_RECONNECT = ReconnectPolicy(max_attempts=3, initial_backoff_s=0.01, max_backoff_s=0.04)
POLL_S = 0.02
POLL_LIMIT = 250  # 5 s of polling at most before a test gives up


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[PtyEmulator]:
    with PtyEmulator(RobotServer(), link_path=str(tmp_path / "robot0"),
                     rng=np.random.default_rng(7)) as emu:
        yield emu


def _clock() -> itertools.count[int]:
    return itertools.count(1_000_000_000, 1_000)


def _robot(port: str, timeout_s: float = GENEROUS_TIMEOUT_S) -> SerialRobot:
    return SerialRobot(port, _clock().__next__, timeout_s=timeout_s, reconnect=FAST_RECONNECT)


def _setpoint(**joints: float) -> JointCommand:
    values = {"theta1_rad": 0.0, "theta2_rad": 0.0, "d3_m": 0.0, "theta4_rad": 0.0} | joints
    return JointCommand(stamp_ns=0, **values)


async def test_serial_robot_opens_identifies_and_stamps_from_injected_clock(
        emulator: PtyEmulator) -> None:
    ticks = iter([111, 222])
    robot = SerialRobot(emulator.port, ticks.__next__, timeout_s=GENEROUS_TIMEOUT_S)
    await robot.open()
    try:
        assert robot.identity == "CAPSULE RCM4-EMU 1.0"
        state = await robot.read_state()
        assert state.stamp_ns == 111
        assert (state.theta1_rad, state.d3_m, state.fault) == (0.0, 0.0, "")
    finally:
        await robot.close()


async def test_serial_robot_moves_to_setpoint_quantised_to_encoder(emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port)
    await robot.open()
    try:
        await robot.command(_setpoint(theta1_rad=0.0123456789, d3_m=1.2345678e-3))
        await robot.move_stage(1.0e-3, -0.5e-3, 0.25e-3)
        for _ in range(POLL_LIMIT):
            state = await robot.read_state()
            if state.d3_m == 1.235e-3 and state.stage_x_m == 1.0e-3:  # x is the longest move
                break
            await anyio.sleep(POLL_S)
        # 1 µm / 1 µrad encoders: 1.2345678 mm reads 1.235 mm, 12345.6789 µrad reads 12346 µrad.
        assert state.d3_m == 1.235e-3
        assert state.theta1_rad == 12_346e-6
        assert (state.stage_x_m, state.stage_y_m, state.stage_z_m) == (1.0e-3, -0.5e-3, 0.25e-3)
        assert state.following_error_m == 0.0
    finally:
        await robot.close()


async def test_serial_robot_reports_following_error_while_moving(emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port)
    await robot.open()
    try:
        await robot.command(_setpoint(d3_m=25e-3))  # 2.5 s at 10 mm/s
        await anyio.sleep(0.2)
        state = await robot.read_state()
        # Constant-velocity servo lag = rate x tau = 10 mm/s x 10 ms = 100 µm.
        assert 80e-6 <= state.following_error_m <= 101e-6
        assert 0.0 < state.d3_m < 25e-3
    finally:
        await robot.close()


async def test_serial_robot_halt_stops_short_of_the_setpoint(emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port)
    await robot.open()
    try:
        await robot.command(_setpoint(d3_m=25e-3))
        await robot.halt()
        previous = None
        for _ in range(POLL_LIMIT):
            state = await robot.read_state()
            if previous is not None and state.d3_m == previous.d3_m:
                break
            previous = state
            await anyio.sleep(POLL_S)
        assert state.d3_m == previous.d3_m
        assert state.d3_m < 20e-3
    finally:
        await robot.close()


async def test_serial_robot_joint_limit_is_refused(emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port)
    await robot.open()
    try:
        with pytest.raises(DeviceRejected, match="MOV refused: ERR 4 LIMIT THETA2"):
            await robot.command(_setpoint(theta2_rad=0.80))  # beyond the +-45 deg travel
        with pytest.raises(DeviceRejected, match="STG refused: ERR 4 LIMIT Z"):
            await robot.move_stage(0.0, 0.0, 0.026)
        with pytest.raises(ValueError, match="d3_m"):
            await robot.command(_setpoint(d3_m=float("nan")))
        assert (await robot.read_state()).theta2_rad == 0.0
    finally:
        await robot.close()


async def test_serial_robot_estop_flag_and_refusal(emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port)
    await robot.open()
    try:
        assert isinstance(emulator.server, RobotServer)
        emulator.server.model.estop = True
        assert (await robot.read_state()).fault == "ESTOP"
        with pytest.raises(DeviceRejected, match="ERR 5 ESTOP"):
            await robot.command(_setpoint(d3_m=1e-3))
    finally:
        await robot.close()


async def test_serial_robot_resyncs_after_garbage(emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port)
    await robot.open()
    try:
        emulator.inject(Fault.GARBAGE, count=2)
        await robot.read_state()
        await robot.read_state()
        assert robot.stats.framer_discarded_bytes == 2 * GARBAGE_BYTES
        assert robot.stats.discarded_bytes == 2 * GARBAGE_BYTES
    finally:
        await robot.close()


async def test_serial_robot_wrong_checksum_is_a_frame_error(emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port)
    await robot.open()
    try:
        emulator.inject(Fault.CORRUPT)
        with pytest.raises(FrameError, match="robot: checksum mismatch in '!1 STA"):
            await robot.read_state()
        await robot.read_state()  # the link is still usable
    finally:
        await robot.close()


class _JunkLineServer(RobotServer):
    """Puts a line that starts like a reply but is not one before every reply."""

    def handle(self, frame: bytes, now_s: float) -> Reply | None:
        reply = super().handle(frame, now_s)
        return None if reply is None else Reply(b"!junk\n" + reply.data, reply.delay_s)


async def test_serial_robot_garbage_line_is_a_frame_error(tmp_path: Path) -> None:
    with PtyEmulator(_JunkLineServer(), link_path=str(tmp_path / "robot0")) as emu:
        robot = _robot(emu.port)
        with pytest.raises(FrameError, match=r"robot: frame '!junk\\n' has no '\*' checksum"):
            await robot.open()
        assert not robot._link.is_open  # open() closes again when the handshake fails


async def test_serial_robot_unsolicited_noise_is_discarded_and_counted(
        emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port)
    await robot.open()
    try:
        emulator.send_raw(b"noise\n")  # no start byte: drained or resynced, counted either way
        await robot.read_state()
        assert robot.stats.discarded_bytes == len(b"noise\n")
    finally:
        await robot.close()


async def test_serial_robot_no_reply_times_out(emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port, timeout_s=SHORT_TIMEOUT_S)
    await robot.open()
    try:
        emulator.inject(Fault.NO_REPLY)
        with pytest.raises(DeviceTimeout, match=r"robot: no reply to STA\? on .* within 0.3 s"):
            await robot.read_state()
        await robot.read_state()
    finally:
        await robot.close()


class _LateReplyServer(RobotServer):
    """Answers the first STA? with a stale reply (previous seq) before the real one."""

    def handle(self, frame: bytes, now_s: float) -> Reply | None:
        reply = super().handle(frame, now_s)
        request = p.parse_robot_request(frame)
        if reply is None or request.command != "STA?" or getattr(self, "_done", False):
            return reply
        self._done = True
        stale = p.encode_robot_reply((request.seq - 1) % p.ROBOT_SEQ_MODULUS, "OK")
        return Reply(stale + reply.data, reply.delay_s)


async def test_serial_robot_skips_a_late_reply_by_sequence_number(tmp_path: Path) -> None:
    with PtyEmulator(_LateReplyServer(), link_path=str(tmp_path / "robot0")) as emu:
        robot = _robot(emu.port)
        await robot.open()
        try:
            state = await robot.read_state()
            assert state.d3_m == 0.0
            assert robot.stats.stale_frames == 1
        finally:
            await robot.close()


async def test_serial_robot_unplug_then_replug_reconnects(emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port)
    await robot.open()
    try:
        await robot.command(_setpoint(d3_m=1e-3))
        emulator.unplug()
        with pytest.raises(DeviceDisconnected, match="robot: lost"):
            await robot.read_state()
        emulator.replug()
        await robot.read_state()  # reconnects first, then asks
        assert robot.stats.opens == 2
        assert robot.stats.disconnects == 1
        assert 1 <= robot.stats.reconnect_attempts <= FAST_RECONNECT.max_attempts
    finally:
        await robot.close()


async def test_serial_robot_gives_up_at_the_reconnect_cap(emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port)
    await robot.open()
    try:
        emulator.unplug()
        with pytest.raises(DeviceDisconnected):
            await robot.read_state()
        with pytest.raises(DeviceDisconnected, match="still gone after 3 reconnect attempts"):
            await robot.read_state()
        assert robot.stats.reconnect_attempts == 3
    finally:
        await robot.close()


async def test_serial_robot_port_is_opened_exclusively(emulator: PtyEmulator) -> None:
    first, second = _robot(emulator.port), _robot(emulator.port)
    await first.open()
    try:
        with pytest.raises(DeviceDisconnected, match="exclusively lock"):
            await second.open()
        await first.read_state()
    finally:
        await first.close()
    await second.open()  # free again once the first closed
    await second.close()


async def test_serial_robot_missing_port(tmp_path: Path) -> None:
    robot = _robot(str(tmp_path / "absent"))
    with pytest.raises(DeviceDisconnected, match="could not open port"):
        await robot.open()


async def test_serial_robot_concurrent_callers_are_serialised(emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port)
    await robot.open()
    results: list[float] = []

    async def reader() -> None:
        for _ in range(10):
            results.append((await robot.read_state()).d3_m)

    try:
        async with anyio.create_task_group() as tg:
            for _ in range(3):
                tg.start_soon(reader)
        assert len(results) == 30
        assert robot.stats.stale_frames == 0
        assert robot.stats.discarded_bytes == 0
    finally:
        await robot.close()


async def test_serial_robot_read_is_cancellable(emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port, timeout_s=30.0)
    await robot.open()
    try:
        emulator.inject(Fault.NO_REPLY)
        with anyio.move_on_after(0.1) as scope:
            await robot.read_state()
        assert scope.cancelled_caught
        await robot.read_state()  # the late nothing did not wedge the link
    finally:
        await robot.close()


async def test_serial_robot_wait_does_not_block_the_event_loop(emulator: PtyEmulator) -> None:
    robot = _robot(emulator.port, timeout_s=SHORT_TIMEOUT_S)
    await robot.open()
    ticks = 0

    async def ticker() -> None:
        nonlocal ticks
        while True:
            await anyio.sleep(0.01)
            ticks += 1

    try:
        emulator.inject(Fault.NO_REPLY)
        async with anyio.create_task_group() as tg:
            tg.start_soon(ticker)
            with pytest.raises(DeviceTimeout):
                await robot.read_state()
            ticks_during_wait = ticks
            tg.cancel_scope.cancel()
        # ~30 ticks fit in the 0.3 s wait; a read blocking the loop would allow at most 1.
        assert ticks_during_wait >= 5
    finally:
        await robot.close()


def test_serial_drivers_implement_the_base_protocols() -> None:
    from capsule_actors.drivers.base import IOPDriver, OpticalSwitchDriver, RobotDriver
    from capsule_actors.drivers.serial_iop import SerialIOP
    from capsule_actors.drivers.serial_switch import SerialSwitch

    assert isinstance(SerialRobot("/dev/null", int), RobotDriver)
    assert isinstance(SerialSwitch("/dev/null", int), OpticalSwitchDriver)
    assert isinstance(SerialIOP("/dev/null", int), IOPDriver)


def test_serial_reconnect_backoff_is_bounded_and_exponential() -> None:
    delays_s = ReconnectPolicy().delays_s()
    assert delays_s == [0.05, 0.1, 0.2, 0.4, 0.8, 1.0]  # docs/protocols.md: 2.55 s in all
    assert sum(delays_s) == pytest.approx(2.55)


class _TruncatingServer(RobotServer):
    """Sends only the first 10 bytes of its first STA reply (a cable glitch)."""

    def handle(self, frame: bytes, now_s: float) -> Reply | None:
        reply = super().handle(frame, now_s)
        if reply is None or b" STA " not in reply.data or getattr(self, "_done", False):
            return reply
        self._done = True
        return Reply(reply.data[:10], reply.delay_s)


async def test_serial_robot_partial_reply_times_out_then_is_discarded_once(
        tmp_path: Path) -> None:
    with PtyEmulator(_TruncatingServer(), link_path=str(tmp_path / "robot0")) as emu:
        robot = _robot(emu.port, timeout_s=SHORT_TIMEOUT_S)
        await robot.open()
        try:
            with pytest.raises(DeviceTimeout):
                await robot.read_state()
            await robot.read_state()
            assert robot.stats.discarded_bytes == 10  # counted once, not twice
        finally:
            await robot.close()
