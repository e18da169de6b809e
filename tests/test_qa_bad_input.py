"""Bad input through the CLI: one line on stderr, exit 2 (or 1), no traceback, nothing lost.

Each case runs ``capsule_actors.cli.main`` in-process (an uncaught exception
fails the test, which is the "no traceback" check) and asserts the exit code
and that stderr is exactly one line. Files the program must not touch are
compared byte for byte afterwards. Only fast paths are exercised: every case
fails during validation, before any simulation runs.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import anyio
import pytest
import serial
from capsule_actors.drivers.protocols import to_wire
from capsule_actors.drivers.serial_switch import SerialSwitch

from capsule_actors.cli import main
from capsule_actors.errors import DeviceDisconnected
from capsule_actors.runtime.demo import build_demo_graph
from capsule_actors.runtime.graph import GraphError
from capsule_actors.runtime.kernel import MAX_RUN_DURATION_S, simulate
from capsule_actors.runtime.reading import read_recording, write_recording

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "recordings" / "demo.mcap"
PHANTOM = ROOT / "capsule_actors" / "data" / "phantom.toml"


@pytest.fixture
def qa_files(tmp_path: Path) -> Path:
    """A directory of bad inputs, named by what they are."""
    golden = GOLDEN.read_bytes()
    (tmp_path / "empty").write_bytes(b"")
    (tmp_path / "random.bin").write_bytes(bytes(range(256)) * 16)
    (tmp_path / "trunc.mcap").write_bytes(golden[: len(golden) // 2])
    (tmp_path / "magic_only.mcap").write_bytes(golden[:9])
    (tmp_path / "valid.mcap").write_bytes(golden)
    shutil.copy(PHANTOM, tmp_path / "valid.toml")
    (tmp_path / "trunc.toml").write_bytes(PHANTOM.read_bytes()[:1500])
    (tmp_path / "adir").mkdir()
    os.mkfifo(tmp_path / "fifo")
    texts = {
        "nonutf8.toml": b'[eye]\nkind = "phantom\xff\xfe"\n',
        "binary.toml": b"\x00\x01\x02",
        "wrongtype.toml": b'seed = "abc"\n',
        "seedbool.toml": b"seed = true\n",
        "nan.toml": b"[eye]\ncapsule_thickness_mm = nan\n",
        "inf.toml": b"[eye]\ncapsule_thickness_mm = inf\n",
        "overflow.toml": b"[eye]\ncapsule_thickness_mm = 1e400\n",
        "hugeseed.toml": b"seed = 99999999999999999999999\n",
        "negseed.toml": b"seed = -1\n",
        "negfault.toml": b'[[faults]]\nkind = "ascan_dropout"\nat_s = -1\n',
        "negduration.toml": b'[[faults]]\nkind = "ascan_dropout"\nat_s = 1\nduration_s = -2\n',
        "unknownkey.toml": b"bogus = 1\n",
        "shortvec.toml": b"[eye]\neye_position_mm = [1, 2]\n",
        "eyeint.toml": b"eye = 3\n",
        # Over the 1 MiB bound: comment lines only, so it would otherwise parse.
        "huge.toml": b"#" * (1024 * 1024 + 10),
    }
    for name, data in texts.items():
        (tmp_path / name).write_bytes(data)
    return tmp_path


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse
        code = exc.code if isinstance(exc.code, int) else 2
    return code, capsys.readouterr().err


def _assert_one_line(code: int, err: str, expected_code: int) -> None:
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "error" in lines[0], err
    assert code == expected_code, err


RECORDING_COMMANDS = [["info"], ["info", "--json"], ["replay", "--verify"], ["replay"]]
BAD_RECORDINGS = ["empty", "random.bin", "trunc.mcap", "magic_only.mcap", "valid.toml",
                  "adir", "missing.mcap", "fifo"]


@pytest.mark.parametrize("command", RECORDING_COMMANDS, ids=" ".join)
@pytest.mark.parametrize("name", BAD_RECORDINGS)
def test_bad_recording(command: list[str], name: str, qa_files: Path,
                       capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _cli([*command, str(qa_files / name)], capsys)
    _assert_one_line(code, err, 2)


@pytest.mark.parametrize("name", ["empty", "random.bin", "magic_only.mcap", "valid.toml",
                                  "adir", "missing.mcap", "fifo"])
def test_recover_bad_input_writes_nothing(name: str, qa_files: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = qa_files / "out.mcap"
    code, err = _cli(["recover", str(qa_files / name), "-o", str(out)], capsys)
    _assert_one_line(code, err, 2)
    assert not out.exists()
    assert not (qa_files / "out.mcap.partial").exists()


@pytest.mark.parametrize("target", ["valid.toml", "valid.mcap", "adir", "fifo", "empty"])
def test_recover_never_overwrites(target: str, qa_files: Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    path = qa_files / target
    before = path.read_bytes() if path.is_file() else None
    code, err = _cli(["recover", str(qa_files / "trunc.mcap"), "-o", str(path)], capsys)
    _assert_one_line(code, err, 2)
    assert "exists" in err
    if before is not None:
        assert path.read_bytes() == before


@pytest.mark.parametrize("output", ["nodir/x.mcap", "adir/sub/x.mcap"])
def test_recover_unwritable_output(output: str, qa_files: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _cli(["recover", str(qa_files / "trunc.mcap"), "-o", str(qa_files / output)],
                     capsys)
    _assert_one_line(code, err, 2)
    assert "cannot write" in err


@pytest.mark.parametrize("speed", ["0", "-1", "nan", "inf", "-inf", "abc", ""])
def test_replay_bad_speed(speed: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _cli(["replay", "--verify", str(GOLDEN), "--speed", speed], capsys)
    _assert_one_line(code, err, 2)


BAD_SCENARIOS = ["random.bin", "valid.mcap", "trunc.toml", "adir", "missing.toml",
                 "fifo", "nonutf8.toml", "binary.toml", "wrongtype.toml", "seedbool.toml",
                 "nan.toml", "inf.toml", "overflow.toml", "hugeseed.toml", "negseed.toml",
                 "negfault.toml", "negduration.toml", "unknownkey.toml", "shortvec.toml",
                 "eyeint.toml", "huge.toml"]


@pytest.mark.parametrize("action", [["check"], ["show"], ["show", "--json"]], ids=" ".join)
@pytest.mark.parametrize("name", BAD_SCENARIOS)
def test_bad_scenario(action: list[str], name: str, qa_files: Path,
                      capsys: pytest.CaptureFixture[str]) -> None:
    # (An empty file is a valid overlay, all defaults: not bad input, so not here.)
    code, err = _cli(["scenario", *action, str(qa_files / name)], capsys)
    _assert_one_line(code, err, 2)


BAD_INJECT = ["bogus", "ascan_dropout", "ascan_dropout@", "ascan_dropout@x", "@1",
              "ascan_dropout@-1", "ascan_dropout@nan", "ascan_dropout@inf", "ascan_dropout@1e300",
              "ascan_dropout@1:-1", "ascan_dropout@1:0", "ascan_dropout@1:nan",
              "ascan_dropout@1:0.5,foo=1", "ascan_dropout@1:0.5,=", "ascan_dropout@1:0.5,",
              "second_tissue@3:2,offset_mm=nan", "second_tissue@3:2,offset_mm=1e999",
              "second_tissue@3:2,offset_mm=abc", "motor_stall@4:1,joint=theta9",
              "latency_spike@1,device=robot,delay_ms=-300", "latency_spike@1,device=nope"]


@pytest.mark.parametrize("spec", BAD_INJECT)
def test_bad_inject(spec: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _cli(["scenario", "check", "--inject", spec], capsys)
    _assert_one_line(code, err, 2)


@pytest.mark.parametrize("seed", ["-1", "99999999999999999999999", "abc", "1.5"])
def test_bad_seed(seed: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _cli(["scenario", "check", "--seed", seed], capsys)
    _assert_one_line(code, err, 2)


@pytest.mark.parametrize("argv", [
    ["bogus"], ["recover", "x.mcap"], ["info"], ["replay", "a", "b"], ["scenario"],
    ["device", "switch", "--port", "p", "set", "abc"], ["device", "robot", "--port", "p", "move"],
    ["device", "emulate", "toaster"], ["bench", "runtime", "--messages", "x"],
], ids=" ".join)
def test_argument_errors_are_one_line(argv: list[str],
                                      capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _cli(argv, capsys)
    _assert_one_line(code, err, 2)
    assert "usage:" not in err


@pytest.mark.parametrize("options", [
    ["--baud", "0"], ["--baud", "-1"], ["--baud", "99999999999999"],
    ["--timeout", "0"], ["--timeout", "-1"], ["--timeout", "nan"], ["--timeout", "inf"],
], ids=" ".join)
def test_device_bad_link_options(options: list[str], qa_files: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _cli(["device", "switch", "--port", str(qa_files / "missing"), *options,
                      "query"], capsys)
    _assert_one_line(code, err, 2)


@pytest.mark.parametrize("port", ["missing", "adir", "valid.toml", "fifo"])
def test_device_bad_port(port: str, qa_files: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _cli(["device", "switch", "--port", str(qa_files / port), "query"], capsys)
    _assert_one_line(code, err, 1)


@pytest.mark.parametrize("link", ["valid.toml", "adir", "fifo", "nodir/x"])
def test_emulate_never_replaces_a_file(link: str, qa_files: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    path = qa_files / link
    before = path.read_bytes() if path.is_file() else None
    code, err = _cli(["device", "emulate", "switch", "--link", str(path)], capsys)
    _assert_one_line(code, err, 2)
    assert "--link" in err
    if before is not None:
        assert path.read_bytes() == before
    assert path.is_dir() == (link == "adir")
    assert not path.is_symlink()


def test_emulate_bad_seed(capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _cli(["device", "emulate", "switch", "--seed", "-1"], capsys)
    _assert_one_line(code, err, 2)


@pytest.mark.parametrize("options", [
    ["--messages", "0"], ["--messages", "-1"], ["--messages", "99999999999999"],
    ["--repeats", "0"], ["--repeats", "1000000"],
], ids=" ".join)
def test_bench_runtime_bounds(options: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _cli(["bench", "runtime", *options], capsys)
    _assert_one_line(code, err, 2)


@pytest.mark.parametrize("value_rad", [1e308, -1e308, 1e300, 1001.0])
def test_to_wire_refuses_values_that_overflow(value_rad: float) -> None:
    # 1e308 * 1e6 is inf: round() used to raise OverflowError (a traceback in `device robot move`).
    with pytest.raises(ValueError, match="exceeds the wire range"):
        to_wire(value_rad, 1e6, "theta1_rad")


def test_to_wire_keeps_the_edge_of_the_range() -> None:
    assert to_wire(999.999999, 1e6, "theta1_rad") == 999_999_999
    assert to_wire(-999.999999, 1e6, "theta1_rad") == -999_999_999


@pytest.mark.parametrize("exc", [OverflowError("signed integer is greater than maximum"),
                                 ValueError("Invalid baud rate"),
                                 serial.SerialException("could not open port x")])
def test_serial_open_translates_library_errors(exc: Exception) -> None:
    def factory(**_: object) -> serial.Serial:
        raise exc

    switch = SerialSwitch("x", lambda: 0)
    switch._link._serial_factory = factory  # the one seam for the port

    async def main_() -> None:
        await switch.open()

    with pytest.raises(DeviceDisconnected):
        anyio.run(main_)


@pytest.mark.parametrize("duration_s", [math.nan, math.inf, 1e308, -1.0, 0.0,
                                        MAX_RUN_DURATION_S * 1.01])
def test_run_duration_out_of_range_is_a_graph_error(duration_s: float, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    with pytest.raises(GraphError, match="duration_s"):
        simulate(build_demo_graph(), duration_s=duration_s, record=out)
    assert not out.exists()


def _tampered(tmp_path: Path, actor: str, factory: str | None, config: object) -> Path:
    """The golden recording with one actor's recorded factory/config replaced."""
    rec = read_recording(GOLDEN)
    meta = rec.metadata["capsule_actors.run"]
    graph = json.loads(meta["graph"])
    if factory is not None:
        graph["actors"][actor]["factory"] = factory
    graph["actors"][actor]["config"] = config
    meta["graph"] = json.dumps(graph)
    path = tmp_path / "tampered.mcap"
    with open(path, "xb") as out:
        write_recording(rec, out)
    return path


@pytest.mark.parametrize(("factory", "config"), [
    ("os:system", {"command": "touch {marker}"}),
    ("subprocess:Popen", {"args": "touch {marker}", "shell": True}),
    ("subprocess:call", {"args": "touch {marker}", "shell": True}),
    # module attributes of trusted modules: the old check passed these on the prefix
    ("capsule_actors.runtime.kernel:subprocess.run", {"args": ["touch", "{marker}"]}),
    ("capsule_actors.runtime.recorder:subprocess.Popen", {"args": ["touch", "{marker}"]}),
    ("capsule_actors.runtime.recorder:os.system", {"command": "touch {marker}"}),
    ("capsule_actors.runtime.graph:importlib.import_module", {"name": "antigravity"}),
    ("capsule_actors.runtime.codec:importlib.import_module", {"name": "this"}),
    # classes and functions of the project that are not actor factories
    ("capsule_actors.runtime.recorder:Recorder", {"path": "{marker}"}),
    ("capsule_actors.runtime._writer:main", {"argv": ["{marker}"]}),
    ("capsule_actors.runtime._writer:McapChunkWriter", {"stream": None}),
    ("capsule_actors.runtime.reading:recover_recording", {"src": "x", "dst": "{marker}"}),
    ("pathlib:Path.touch", {"self": "{marker}"}),
    ("antigravity:geohash", {}),  # not imported: a recording never makes us import a module
    ("capsule_actors.actors.tracker:Tracker.__init__", {}),
    ("capsule_actors.actors.tracker:Tracker ", {}),
])
@pytest.mark.parametrize("verify", [False, True])
def test_replay_refuses_untrusted_factories(factory: str, config: dict[str, object],
                                            verify: bool, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    # A recording is data: `replay` once called subprocess.run(args=...) from it.
    import sys

    marker = tmp_path / "ran"
    config = {k: (v.format(marker=marker) if isinstance(v, str)
                  else [x.format(marker=marker) for x in v] if isinstance(v, list) else v)
              for k, v in config.items()}
    path = _tampered(tmp_path, "accumulator", factory, config)
    before = set(sys.modules)
    code, err = _cli(["replay", *(["--verify"] if verify else []), str(path)], capsys)
    _assert_one_line(code, err, 2)
    assert "not trusted" in err
    assert repr(factory) in err  # the line names the factory
    assert not marker.exists()
    named = {factory.partition(":")[0], "antigravity", "this"}
    assert not {m for m in named - before if m in sys.modules}  # nothing the file named


@pytest.mark.parametrize("config", [{"bogus": 1}, [1, 2], "x"])
def test_replay_config_that_does_not_fit_the_factory(config: object, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    path = _tampered(tmp_path, "accumulator", None, config)
    code, err = _cli(["replay", "--verify", str(path)], capsys)
    _assert_one_line(code, err, 2)
    assert "config" in err


def test_replay_still_trusts_the_projects_factories(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    path = _tampered(tmp_path, "accumulator", None, {})
    assert _cli(["replay", "--verify", str(path)], capsys)[0] == 0


@pytest.mark.parametrize("config", [{"gain": "2.0"}, {"gain": [1]}, {"fail_at_seq": 1.5},
                                    {"gain": 1.0, "shell": True}])
def test_replay_checks_configs_against_the_typed_signature(
        config: object, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _tampered(tmp_path, "scaler", None, config)
    code, err = _cli(["replay", str(path)], capsys)
    _assert_one_line(code, err, 2)
    assert "typed config" in err
