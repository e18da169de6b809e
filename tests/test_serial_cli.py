"""``capsule-actors device ...`` against emulators over real ptys."""

from __future__ import annotations

import os
import re
import select
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from capsule_actors.drivers.emulators import Fault, PtyEmulator, make_emulator

from capsule_actors.cli import main

SUBPROCESS_DEADLINE_S = 30.0  # interpreter start-up on a loaded 2-core machine


@pytest.fixture(params=["robot", "switch", "iop"])
def any_emulator(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[PtyEmulator]:
    with make_emulator(request.param, seed=4, link_path=str(tmp_path / "dev0")) as emu:
        yield emu


@pytest.fixture
def emulators(tmp_path: Path) -> Iterator[dict[str, PtyEmulator]]:
    emus = {name: make_emulator(name, seed=4, link_path=str(tmp_path / name))
            for name in ("robot", "switch", "iop")}
    for emu in emus.values():
        emu.start()
    yield emus
    for emu in emus.values():
        emu.stop()


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(["device", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(err: str) -> str:
    assert err.endswith("\n")
    assert err.count("\n") == 1, err
    assert "Traceback" not in err
    assert err.startswith("capsule-actors device: error: ")
    return err


def test_serial_cli_switch_set_and_query(emulators: dict[str, PtyEmulator],
                                         capsys: pytest.CaptureFixture[str]) -> None:
    port = emulators["switch"].port
    assert _run(capsys, "switch", "--port", port, "set", "2") == (0, "channel 2\n", "")
    assert _run(capsys, "switch", "--port", port, "--baud", "9600", "query") == (
        0, "channel 2\n", "")


def test_serial_cli_robot_move_state_stage_halt(emulators: dict[str, PtyEmulator],
                                                capsys: pytest.CaptureFixture[str]) -> None:
    port = emulators["robot"].port
    code, out, _ = _run(capsys, "robot", "--port", port, "state")
    assert code == 0
    assert out.startswith("theta1 0.00000 deg  theta2 0.00000 deg  d3 0.000 mm")
    assert out.rstrip().endswith("fault none")
    assert _run(capsys, "robot", "--port", port, "move", "1", "-2", "3.5", "4")[:2] == (
        0, "move accepted\n")
    assert _run(capsys, "robot", "--port", port, "stage", "1", "0", "0")[:2] == (
        0, "stage move accepted\n")
    assert _run(capsys, "robot", "--port", port, "halt")[:2] == (0, "halted\n")


def test_serial_cli_robot_move_reaches_the_device_in_si(emulators: dict[str, PtyEmulator],
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    port = emulators["robot"].port
    assert _run(capsys, "robot", "--port", port, "move", "1", "-2", "3.5", "4")[0] == 0
    setpoint = emulators["robot"].server.model.setpoint
    expected = [np.radians(1.0), np.radians(-2.0), 3.5e-3, np.radians(4.0)]
    assert np.allclose(setpoint[:4], expected, rtol=0, atol=0.5e-6)  # 1 µrad / 1 nm wire


def test_serial_cli_robot_limit_is_one_line_exit_1(emulators: dict[str, PtyEmulator],
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(capsys, "robot", "--port", emulators["robot"].port,
                          "move", "0", "50", "0", "0")
    assert (code, out) == (1, "")
    assert "ERR 4 LIMIT THETA2" in _one_line_error(err)


def test_serial_cli_iop_read_and_set(emulators: dict[str, PtyEmulator],
                                     capsys: pytest.CaptureFixture[str]) -> None:
    port = emulators["iop"].port
    code, out, _ = _run(capsys, "iop", "--port", port, "read")
    assert code == 0
    match = re.fullmatch(r"iop (\d+\.\d\d) mmHg \((\d+) Pa\)\n", out)
    assert match, out
    # 2000 Pa = 15.00 mmHg; noise sigma 3 Pa = 0.02 mmHg, so 0.15 mmHg is > 6 sigma.
    assert abs(float(match[1]) - 15.0) < 0.15
    assert abs(float(match[1]) * 133.322387415 - int(match[2])) < 1.0
    assert _run(capsys, "iop", "--port", port, "set", "20") == (
        0, "target 20.00 mmHg (2666 Pa)\n", "")
    assert emulators["iop"].server.model.target_pa == 2666.0


def test_serial_cli_malformed_reply_is_exit_2(any_emulator: PtyEmulator,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    device = any_emulator.server.name
    action = {"robot": "state", "switch": "query", "iop": "read"}[device]
    any_emulator.inject(Fault.CORRUPT)
    code, out, err = _run(capsys, device, "--port", any_emulator.port, action)
    assert (code, out) == (2, "")
    expected = "outside 1..2" if device == "switch" else "checksum mismatch"
    assert expected in _one_line_error(err)


def test_serial_cli_timeout_is_exit_1(any_emulator: PtyEmulator,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    device = any_emulator.server.name
    action = {"robot": "state", "switch": "query", "iop": "read"}[device]
    any_emulator.inject(Fault.NO_REPLY)
    code, out, err = _run(capsys, device, "--port", any_emulator.port, "--timeout", "0.3",
                          action)
    assert (code, out) == (1, "")
    assert "no reply" in _one_line_error(err)


def test_serial_cli_bad_port_and_bad_arguments(emulators: dict[str, PtyEmulator],
                                               tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(capsys, "switch", "--port", str(tmp_path / "absent"), "query")
    assert code == 1
    assert "could not open port" in _one_line_error(err)
    code, _, err = _run(capsys, "switch", "--port", emulators["switch"].port, "set", "5")
    assert code == 2
    assert "channel=5 outside 1..2" in _one_line_error(err)
    code, _, err = _run(capsys, "iop", "--port", emulators["iop"].port, "set", "200")
    assert code == 2
    assert "outside 0..10000 Pa" in _one_line_error(err)
    code, _, err = _run(capsys, "iop", "--port", emulators["iop"].port, "--timeout", "-1",
                        "read")
    assert code == 2
    assert "--timeout" in _one_line_error(err)
    code, _, err = _run(capsys, "iop", "--port", emulators["iop"].port, "--baud", "0", "read")
    assert code == 2
    assert "--baud" in _one_line_error(err)


def _capsule_actors_command() -> list[str]:
    script = Path(sys.executable).with_name("capsule-actors")
    return [str(script)] if script.exists() else [sys.executable, "-m", "capsule_actors.cli"]


def test_serial_cli_emulate_prints_port_and_serves(capsys: pytest.CaptureFixture[str]) -> None:
    proc = subprocess.Popen([*_capsule_actors_command(), "device", "emulate", "switch",
                             "--seed", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], SUBPROCESS_DEADLINE_S)
        assert ready, "emulator printed no port"
        port = proc.stdout.readline().strip()
        assert os.path.exists(port)
        assert _run(capsys, "switch", "--port", port, "set", "2") == (0, "channel 2\n", "")
        assert _run(capsys, "switch", "--port", port, "query") == (0, "channel 2\n", "")
    finally:
        proc.terminate()
        _, stderr = proc.communicate(timeout=SUBPROCESS_DEADLINE_S)
    assert proc.returncode == 0, stderr
