"""SerialIOP against its emulator over a real pty, and the IOP model itself."""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator
from pathlib import Path

import anyio
import numpy as np
import pytest
from capsule_actors.drivers.emulators import (
    GARBAGE_BYTES,
    IOP_INITIAL_PA,
    Fault,
    IOPModel,
    IOPServer,
    PtyEmulator,
)
from capsule_actors.drivers.serial_iop import SerialIOP
from capsule_actors.drivers.serial_port import ReconnectPolicy

from capsule_actors.errors import DeviceDisconnected, DeviceTimeout, FrameError

pytestmark = pytest.mark.anyio

GENEROUS_TIMEOUT_S = 2.0
SHORT_TIMEOUT_S = 0.3
FAST_RECONNECT = ReconnectPolicy(max_attempts=3, initial_backoff_s=0.01, max_backoff_s=0.04)
FAST_TAU_S = 0.05  # the emulated line settles in ~0.25 s so the test need not wait 10 s
POLL_S = 0.02
POLL_LIMIT = 250


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[PtyEmulator]:
    model = IOPModel(rng=np.random.default_rng(11), tau_s=FAST_TAU_S)
    with PtyEmulator(IOPServer(model), link_path=str(tmp_path / "iop0"),
                     rng=np.random.default_rng(12)) as emu:
        yield emu


def _iop(port: str, timeout_s: float = GENEROUS_TIMEOUT_S) -> SerialIOP:
    return SerialIOP(port, itertools.count(7).__next__, timeout_s=timeout_s,
                     reconnect=FAST_RECONNECT)


def test_serial_iop_model_first_order_step_and_seeded_noise() -> None:
    model = IOPModel(rng=np.random.default_rng(1), pressure_pa=2000.0, target_pa=4000.0)
    model.advance(model.tau_s)
    assert math.isclose(model.pressure_pa, 4000.0 - 2000.0 * math.exp(-1.0), rel_tol=1e-12)
    a = IOPModel(rng=np.random.default_rng(5))
    b = IOPModel(rng=np.random.default_rng(5))
    readings_a = [a.reading_pa() for _ in range(200)]
    assert readings_a == [b.reading_pa() for _ in range(200)]
    # 200 samples of sigma = 3 Pa noise: sample std within 20 % of sigma.
    assert 0.8 * a.noise_pa < np.std(readings_a) < 1.2 * a.noise_pa


async def test_serial_iop_reads_and_tracks_target(emulator: PtyEmulator) -> None:
    iop = _iop(emulator.port)
    await iop.open()
    try:
        assert iop.identity == "CAPSULE IOP-EMU 1.0"
        first = await iop.read_pressure()
        assert first.stamp_ns == 7  # first tick of the injected clock: open() does not stamp
        assert abs(first.iop_pa - IOP_INITIAL_PA) < 20.0  # noise sigma 3 Pa: < 7 sigma
        await iop.set_target(4000.4)  # rounds to 4000 Pa on the wire
        for _ in range(POLL_LIMIT):
            reading = await iop.read_pressure()
            if abs(reading.iop_pa - 4000.0) < 20.0:
                break
            await anyio.sleep(POLL_S)
        assert abs(reading.iop_pa - 4000.0) < 20.0
        assert isinstance(emulator.server, IOPServer)
        assert emulator.server.model.target_pa == 4000.0
    finally:
        await iop.close()


async def test_serial_iop_refuses_target_out_of_range(emulator: PtyEmulator) -> None:
    iop = _iop(emulator.port)
    await iop.open()
    try:
        with pytest.raises(ValueError, match="iop_pa=20000"):
            await iop.set_target(20_000.0)
        with pytest.raises(ValueError, match="iop_pa=nan"):
            await iop.set_target(float("nan"))
    finally:
        await iop.close()


async def test_serial_iop_garbage_corrupt_and_silence(emulator: PtyEmulator) -> None:
    iop = _iop(emulator.port, timeout_s=SHORT_TIMEOUT_S)
    await iop.open()
    try:
        emulator.inject(Fault.GARBAGE)
        await iop.read_pressure()
        assert iop.stats.discarded_bytes == GARBAGE_BYTES
        emulator.inject(Fault.CORRUPT)
        with pytest.raises(FrameError, match=r"iop: checksum mismatch in '\$PRS,"):
            await iop.read_pressure()
        emulator.inject(Fault.NO_REPLY)
        with pytest.raises(DeviceTimeout, match="iop: no reply to TGT"):
            await iop.set_target(3000.0)
        await iop.read_pressure()
    finally:
        await iop.close()


async def test_serial_iop_unplug_and_give_up(emulator: PtyEmulator) -> None:
    iop = _iop(emulator.port)
    await iop.open()
    try:
        emulator.unplug()
        with pytest.raises(DeviceDisconnected, match="iop: lost"):
            await iop.read_pressure()
        with pytest.raises(DeviceDisconnected, match="still gone after 3 reconnect attempts"):
            await iop.read_pressure()
        emulator.replug()
        await iop.read_pressure()  # a later call tries again and succeeds
        assert iop.stats.reconnect_attempts == 3 + 1
    finally:
        await iop.close()
