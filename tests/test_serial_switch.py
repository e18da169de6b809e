"""SerialSwitch against its emulator over a real pty (echo, faults, unplug)."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from capsule_actors.drivers.emulators import GARBAGE_BYTES, Fault, PtyEmulator, SwitchServer
from capsule_actors.drivers.serial_port import ReconnectPolicy
from capsule_actors.drivers.serial_switch import SerialSwitch

from capsule_actors.errors import DeviceDisconnected, DeviceTimeout, FrameError

pytestmark = pytest.mark.anyio

GENEROUS_TIMEOUT_S = 2.0  # the emulator echoes after 5 ms; this only bounds a hung test
SHORT_TIMEOUT_S = 0.3  # used where the test expects the deadline to fire
FAST_RECONNECT = ReconnectPolicy(max_attempts=3, initial_backoff_s=0.01, max_backoff_s=0.04)


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[PtyEmulator]:
    with PtyEmulator(SwitchServer(), link_path=str(tmp_path / "switch0"),
                     rng=np.random.default_rng(3)) as emu:
        yield emu


def _switch(port: str, timeout_s: float = GENEROUS_TIMEOUT_S) -> SerialSwitch:
    return SerialSwitch(port, itertools.count(5).__next__, timeout_s=timeout_s,
                        reconnect=FAST_RECONNECT)


async def test_serial_switch_set_echoes_and_query_agrees(emulator: PtyEmulator) -> None:
    switch = _switch(emulator.port)
    await switch.open()
    try:
        assert await switch.query_channel() == 1
        assert await switch.set_channel(2) == 2
        assert await switch.query_channel() == 2
        state = await switch.query_state()
        assert (state.channel, state.stamp_ns) == (2, 5)
        assert await switch.set_channel(1) == 1
        assert isinstance(emulator.server, SwitchServer)
        assert emulator.server.channel == 1
    finally:
        await switch.close()


async def test_serial_switch_refuses_a_channel_it_does_not_have(emulator: PtyEmulator) -> None:
    switch = _switch(emulator.port)
    await switch.open()
    try:
        with pytest.raises(ValueError, match=r"channel=3 outside 1\.\.2"):
            await switch.set_channel(3)
    finally:
        await switch.close()


async def test_serial_switch_resyncs_after_garbage(emulator: PtyEmulator) -> None:
    switch = _switch(emulator.port)
    await switch.open()
    try:
        emulator.inject(Fault.GARBAGE)
        assert await switch.set_channel(2) == 2
        assert switch.stats.discarded_bytes == GARBAGE_BYTES
    finally:
        await switch.close()


async def test_serial_switch_no_echo_times_out(emulator: PtyEmulator) -> None:
    switch = _switch(emulator.port, timeout_s=SHORT_TIMEOUT_S)
    await switch.open()
    try:
        emulator.inject(Fault.NO_REPLY)
        with pytest.raises(DeviceTimeout, match=r"switch: no reply to set 2 .* within 0\.3 s"):
            await switch.set_channel(2)
        assert await switch.query_channel() == 2  # it did switch; only the echo was lost
    finally:
        await switch.close()


async def test_serial_switch_corrupt_echo_is_a_frame_error(emulator: PtyEmulator) -> None:
    switch = _switch(emulator.port)
    await switch.open()
    try:
        emulator.inject(Fault.CORRUPT)
        with pytest.raises(FrameError, match=r"switch: reply channel 7 outside 1\.\.2"):
            await switch.set_channel(2)
    finally:
        await switch.close()


async def test_serial_switch_unplug_replug(emulator: PtyEmulator) -> None:
    switch = _switch(emulator.port)
    await switch.open()
    try:
        emulator.unplug()
        with pytest.raises(DeviceDisconnected, match="switch: lost"):
            await switch.set_channel(2)
        emulator.replug()
        assert await switch.set_channel(2) == 2
        assert switch.stats.opens == 2
    finally:
        await switch.close()


async def test_serial_switch_open_fails_against_a_silent_port(tmp_path: Path) -> None:
    # A pty with nobody answering: the open-time query must time out, not hang.
    with PtyEmulator(SwitchServer(), link_path=str(tmp_path / "sw")) as emu:
        emu.inject(Fault.NO_REPLY)
        switch = _switch(emu.port, timeout_s=SHORT_TIMEOUT_S)
        with pytest.raises(DeviceTimeout):
            await switch.open()
        await switch.open()  # a failed open left nothing locked or open
        await switch.close()
