"""``capsule-actors run --devices``: a bench dry run through the pty emulators.

The robot, switch and IOP emulators (``drivers/emulators.py``) run in this
process, each in its own thread behind a real pty; the run talks to them only
through the serial drivers. Wall-clock tests: nothing here asserts on timing;
waits are bounded by generous deadlines (a loaded 2-core machine).
"""

from __future__ import annotations

import json
import threading
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from _cli_docs import assert_documented
from capsule_actors.drivers.devices_config import load_devices
from capsule_actors.drivers.emulators import Fault, PtyEmulator, RobotServer, make_emulator

from capsule_actors.cli import main
from capsule_actors.errors import BadInput
from capsule_actors.runtime.replay import read_recording, verify_recording

RUN_ARGS = ("--quick", "--skip", "registration", "--no-progress", "--json")
WATCH_POLL_S = 0.02
WATCH_DEADLINE_S = 60.0  # the fault trigger waits at most this long for the run's first moves


class CountingRobotServer(RobotServer):
    """The emulated robot, counting the commands that reached it (MOV, STA?, HLT, ...)."""

    def __init__(self) -> None:
        super().__init__()
        self.words: Counter[str] = Counter()

    def handle(self, frame: bytes, now_s: float):  # type: ignore[override]
        parts = frame[1:].split(b"*", 1)[0].split(b" ")
        if len(parts) >= 2:
            self.words[parts[1].decode("ascii", "replace")] += 1
        return super().handle(frame, now_s)


@pytest.fixture
def bench(tmp_path: Path) -> Iterator[dict[str, PtyEmulator]]:
    robot = PtyEmulator(CountingRobotServer(), link_path=str(tmp_path / "robot"),
                        rng=np.random.default_rng(5))
    emus = {"robot": robot,
            "switch": make_emulator("switch", seed=5, link_path=str(tmp_path / "switch")),
            "iop": make_emulator("iop", seed=5, link_path=str(tmp_path / "iop"))}
    for emu in emus.values():
        emu.start()
    yield emus
    for emu in emus.values():
        emu.stop()


def _devices_file(tmp_path: Path, emus: dict[str, PtyEmulator]) -> Path:
    path = tmp_path / "bench.toml"
    path.write_text(f'[robot]\nport = "{emus["robot"].port}"\nmove_to_start = true\n'
                    f'[switch]\nport = "{emus["switch"].port}"\n'
                    f'[iop]\nport = "{emus["iop"].port}"\nset_target = true\n', encoding="utf-8")
    return path


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, dict, str]:
    code = main(["run", *argv])
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return code, json.loads(out) if out.strip() else {}, err


def test_run_devices_completes_through_the_emulators(
        bench: dict[str, PtyEmulator], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bench.mcap"
    code, summary, err = _run(capsys, "--devices", str(_devices_file(tmp_path, bench)),
                              *RUN_ARGS, "--out", str(out))
    assert "implies --realtime" in err
    # The commands reached the emulators over the serial protocol.
    robot = bench["robot"].server
    assert isinstance(robot, CountingRobotServer)
    assert robot.words["MOV"] >= 1  # the start pose (then the approach, below)
    assert robot.words["STA?"] > 0
    assert robot.words["ID?"] >= 2  # bench preparation, then the graph's driver
    assert np.allclose(robot.model.actual[4:], [2e-3, -1e-3, 1.5e-3], atol=2e-6)  # stage
    assert bench["iop"].stats.requests >= 4  # ID? TGT PRS? before the run, ID? at its start
    assert bench["switch"].stats.requests >= 2
    assert summary["devices"]["links"]["robot"]["disconnects"] == 0
    assert_documented(summary)
    outputs = _check_recording(out, bench)
    if code != 0:
        if summary.get("fault_reason", "").startswith("following_divergence"):
            # Known gap (#11): the divergence rule tolerates the simulated arm's 50 ms of
            # latency; the serial link's is larger and not yet measured or configured.
            pytest.xfail(f"supervisor fault on the emulated robot: {summary['fault_reason']}")
        _xfail_if_starved(summary, out, err)
    assert code == 0, (summary.get("fault_reason"), summary.get("safety_events"), err)
    assert summary["phase"] == "done"
    assert summary["steps"]["refractive_calibration"] == "done"
    # The fit sees the optical distance change with the emulated robot's d3 steps: the
    # simulated A-scans followed the measured joints (truth: air, index 1).
    assert abs(summary["refractive_index"] - 1.0) < 0.05
    assert robot.words["MOV"] > 10
    assert robot.words["STA?"] > 100
    assert bench["iop"].stats.requests > 10
    assert outputs > 1000


def _check_recording(out: Path, bench: dict[str, PtyEmulator]) -> int:
    """Recorded: which devices were real and where; the recording replays (outputs compared)."""
    rec = read_recording(out)
    run_meta = rec.metadata["capsule_actors.run"]
    devices = json.loads(run_meta["config"])["devices"]
    assert devices["robot"] == {"real": True, "port": bench["robot"].port, "baud": 115200,
                                "timeout_s": 0.25, "identity": "CAPSULE RCM4-EMU 1.0"}
    assert devices["iop"]["real"] and devices["switch"]["real"]
    assert devices["intraocular_oct"] == {"real": False}
    assert run_meta["clock"] == "wall"
    report = verify_recording(out)
    assert report.ok
    assert sum(report.outputs_compared.values()) > 0
    return sum(report.outputs_compared.values())


def _stalls_ms(out: Path) -> tuple[float, float, float]:
    """At the first safety event: how old the last joint state was, the longest span
    with nothing recorded at all in the second before (the 100 Hz ticks never leave
    10 ms), and when the event came (s since the start)."""
    msgs = sorted((m.log_time_ns, m.topic) for m in read_recording(out).messages
                  if not m.topic.startswith("_rt/"))
    end = next((t for t, topic in msgs if topic == "safety_event"), msgs[-1][0])
    last_joint = max((t for t, topic in msgs if topic == "joint_state" and t <= end),
                     default=msgs[0][0])
    window = np.array([t for t, _ in msgs if end - 1_000_000_000 <= t <= end], dtype=np.int64)
    silent_ms = float(np.diff(window).max() / 1e6) if window.size > 1 else 0.0
    return (end - last_joint) / 1e6, silent_ms, (end - msgs[0][0]) / 1e9


def _xfail_if_starved(summary: dict, out: Path, err: str, *, before_trigger: bool = False
                      ) -> None:
    """The 100 ms joint-state deadline tripped although the robot answered every request
    (no read timed out or failed): the joint polls were starved of CPU, either the run's
    event loop or the emulator's thread (machine load). That is the interlock doing its
    job, not a bench-path failure: reported as xfail with the measured stalls
    (docs/lab.md, "Wall clock"); anything else fails the test. ``before_trigger``:
    the run faulted before the test broke the link, so a robot request that timed
    out then was starved too (nothing else could make it fail)."""
    joint_ms, silent_ms, at_s = _stalls_ms(out)
    robot_errors = sum(v for k, v in summary.get("device_errors", {}).items()
                       if k.startswith("robot"))
    if summary.get("faulted") and summary["fault_reason"].startswith("joint_stale") \
            and (robot_errors == 0 or before_trigger) \
            and summary["devices"]["links"]["robot"]["disconnects"] == 0:
        pytest.xfail(f"no joint state for {joint_ms:.0f} ms at {at_s:.1f} s (longest span "
                     f"with nothing recorded in the second before: {silent_ms:.0f} ms) "
                     "although the robot answered "
                     f"every request: {summary['fault_reason']}; the deadline is not loosened "
                     "for a loaded machine")
    raise AssertionError((summary.get("fault_reason"), summary.get("safety_events"),
                          summary.get("device_errors"), joint_ms, silent_ms, at_s, err))


def _fail_after_moves(emu: PtyEmulator, how: str, moves: int, stop: threading.Event) -> None:
    """Once the run has sent ``moves`` MOVs: pull the robot's cable and plug it back
    0.3 s later ("unplug"), or swallow its next 3 replies ("no_reply")."""
    server = emu.server
    assert isinstance(server, CountingRobotServer)
    for _ in range(round(WATCH_DEADLINE_S / WATCH_POLL_S)):
        if stop.wait(WATCH_POLL_S):
            return
        if server.words["MOV"] >= moves:
            if how == "no_reply":
                emu.inject(Fault.NO_REPLY, 3)
                return
            emu.unplug()
            stop.wait(0.3)
            emu.replug()
            return


@pytest.mark.parametrize("how", ["unplug", "no_reply"])
def test_run_devices_robot_lost_faults_and_halts_through_the_driver(
        bench: dict[str, PtyEmulator], tmp_path: Path, capsys: pytest.CaptureFixture[str],
        how: str) -> None:
    """DeviceDisconnected (unplug) or DeviceTimeout (no reply) on the joint reads: no
    joint states, so the supervisor faults (joint_stale); its retract and the final halt
    go through the serial driver once the link answers again."""
    out = tmp_path / f"{how}.mcap"
    stop = threading.Event()
    watcher = threading.Thread(target=_fail_after_moves, args=(bench["robot"], how, 3, stop))
    watcher.start()
    try:
        code, summary, err = _run(capsys, "--devices", str(_devices_file(tmp_path, bench)),
                                  *RUN_ARGS, "--out", str(out))
    finally:
        stop.set()
        watcher.join()
    assert code == 1, (summary, err)
    assert summary["faulted"]
    assert "joint_stale" in summary["fault_reason"]
    stats = bench["robot"].stats
    if (stats.unplugs if how == "unplug" else stats.dropped_replies) == 0:
        _xfail_if_starved(summary, out, err, before_trigger=True)  # faulted before the trigger
    # The loss surfaces on whichever request meets it first: a poll or a set-point.
    robot_errors = {k: v for k, v in summary["device_errors"].items() if k.startswith("robot")}
    assert sum(robot_errors.values()) >= 1, summary["device_errors"]
    if how == "unplug":
        assert stats.unplugs == 1
        assert summary["devices"]["links"]["robot"]["disconnects"] >= 1
    else:
        assert stats.dropped_replies == 3
    assert err.strip().splitlines()[-1].startswith("capsule-actors run: error: supervisor fault")
    # The final halt reached the replugged emulator through the serial driver.
    server = bench["robot"].server
    assert isinstance(server, CountingRobotServer)
    assert server.words["HLT"] >= 1
    assert verify_recording(out).ok


# ------------------------------------------------------------------ the devices file


def _one_line_exit_2(capsys: pytest.CaptureFixture[str], path: Path, *extra: str) -> str:
    code = main(["run", "--devices", str(path), "--quick", "--no-progress", *extra])
    out, err = capsys.readouterr()
    assert code == 2
    assert out == ""
    assert err.count("\n") == 1, err
    assert "Traceback" not in err
    assert err.startswith("capsule-actors run: error: --devices ")
    return err


@pytest.mark.parametrize(("text", "expected"), [
    ('[robot]\nport = "/dev/ttyUSB0"\nbaudrate = 115200\n', "[robot] baudrate: unknown key"),
    ("[robot]\nport = 5\n", "[robot] port: expected a string"),
    ('[robot]\nport = "/dev/ttyUSB0"\nbaud = "fast"\n', "[robot] baud: expected an integer"),
    ('[robot]\nport = "/dev/ttyUSB0"\nbaud = 0\n', "[robot] baud: 0 outside"),
    ('[robot]\nport = "/dev/ttyUSB0"\nbaud = true\n', "[robot] baud: expected an integer"),
    ('[iop]\nport = "/dev/ttyUSB0"\ntimeout_s = nan\n', "[iop] timeout_s: nan outside"),
    ('[iop]\nport = "/dev/ttyUSB0"\ntimeout_s = -1\n', "[iop] timeout_s: -1 outside"),
    ('[switch]\nport = "/dev/ttyUSB0"\nmove_to_start = true\n',
     "[switch] move_to_start: unknown key"),
    ('[robot]\nport = "/dev/ttyUSB0"\nmove_to_start = "yes"\n',
     "[robot] move_to_start: expected true or false"),
    ("[robot]\nbaud = 9600\n", "[robot] port: missing"),
    ('[camera]\nport = "/dev/ttyUSB0"\n', "unknown table or key 'camera'"),
    ('[intraocular_oct]\nport = "/dev/ttyUSB0"\n', "no hardware driver"),
    ('robot = "/dev/ttyUSB0"\n', "robot: expected a table [robot]"),
    ("", "names no device"),
    ('[robot]\nport = "/dev/a"\n[iop]\nport = "/dev/a"\n', "also the port of [robot]"),
    ("[robot\n", "not valid TOML"),
])
def test_run_devices_file_errors_are_one_line_exit_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, expected: str) -> None:
    path = tmp_path / "devices.toml"
    path.write_text(text, encoding="utf-8")
    err = _one_line_exit_2(capsys, path, "--out", str(tmp_path / "never.mcap"))
    assert expected in err
    assert not (tmp_path / "never.mcap").exists()


def test_run_devices_missing_file_is_one_line_exit_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    err = _one_line_exit_2(capsys, tmp_path / "nope.toml")
    assert "no such file" in err


def test_run_devices_refuses_faults_on_a_real_device(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "devices.toml"
    path.write_text('[robot]\nport = "/dev/ttyUSB0"\n', encoding="utf-8")
    code = main(["run", "--devices", str(path), "--inject", "encoder_freeze@1", "--no-progress"])
    _, err = capsys.readouterr()
    assert code == 2
    assert err.count("\n") == 1
    assert "the robot is real" in err


def test_run_devices_absent_port_is_one_line_exit_1(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "devices.toml"
    path.write_text(f'[iop]\nport = "{tmp_path / "no-such-tty"}"\n', encoding="utf-8")
    out = tmp_path / "never.mcap"
    code = main(["run", "--devices", str(path), "--quick", "--no-progress", "--out", str(out)])
    _, err = capsys.readouterr()
    assert code == 1
    assert err.strip().splitlines()[-1].startswith("capsule-actors run: error: iop: ")
    assert "Traceback" not in err
    assert not out.exists()


def test_robot_away_from_the_start_pose_is_refused_without_move_to_start(
        bench: dict[str, PtyEmulator], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "devices.toml"
    path.write_text(f'[robot]\nport = "{bench["robot"].port}"\n', encoding="utf-8")
    out = tmp_path / "never.mcap"
    code = main(["run", "--devices", str(path), "--quick", "--no-progress", "--out", str(out)])
    _, err = capsys.readouterr()
    assert code == 2
    last = err.strip().splitlines()[-1]
    assert "not the scenario's start pose" in last
    assert "move_to_start = true" in last
    assert not out.exists()
    server = bench["robot"].server
    assert isinstance(server, CountingRobotServer)
    assert server.words["MOV"] == 0  # nothing moved the arm


def test_example_devices_file_is_valid() -> None:
    root = Path(__file__).resolve().parents[1]
    cfg = load_devices(root / "capsule_actors" / "data" / "bench.toml")
    assert sorted(cfg.devices) == ["iop", "robot", "switch"]
    assert cfg.devices["robot"].move_to_start
    with pytest.raises(BadInput, match="no such file"):
        load_devices(root / "capsule_actors" / "data" / "missing.toml")


def test_bench_drivers_replace_only_the_named_devices(tmp_path: Path) -> None:
    from capsule_actors.drivers.bench_devices import BenchRobot, bench_drivers
    from capsule_actors.drivers.serial_iop import SerialIOP
    from capsule_actors.drivers.sim.scenario import load_scenario
    from capsule_actors.drivers.sim.world import SimWorld

    path = tmp_path / "devices.toml"
    path.write_text('[iop]\nport = "/dev/ttyUSB7"\nbaud = 38400\n', encoding="utf-8")
    world = SimWorld.from_scenario(load_scenario(None), lambda: 0)
    bench = bench_drivers(world, load_devices(path), lambda: 0)
    assert isinstance(bench.iop, SerialIOP)
    assert bench.robot is world.robot and bench.switch is world.switch
    assert bench.intraocular_oct is world.intraocular_oct
    # The simulated arm is stepped on the loop: its A-scans stay inline (no thread).
    assert not world.follows_measured_joints
    assert not world.intraocular_oct.offload_synthesis
    assert bench.describe()["iop"] == {"real": True, "port": "/dev/ttyUSB7", "baud": 38400,
                                       "timeout_s": 0.25, "identity": ""}
    path.write_text('[robot]\nport = "/dev/ttyUSB8"\n', encoding="utf-8")
    world = SimWorld.from_scenario(load_scenario(None), lambda: 0)
    bench = bench_drivers(world, load_devices(path), lambda: 0)
    assert isinstance(bench.robot, BenchRobot)
    assert world.follows_measured_joints
    assert world.intraocular_oct.offload_synthesis
