"""replay --verify on the golden file, divergence after one flipped byte, bad files."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from capsule_actors.cli import main
from capsule_actors.runtime.reading import RecordedMessage, read_recording, write_recording
from capsule_actors.runtime.replay import replay_recording


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _rewrite(src: Path, dst: Path, topic: str, index: int,
             field: bytes | None = None) -> RecordedMessage:
    """Copy ``src`` to a valid MCAP ``dst`` with one byte of one message flipped.

    The flipped byte is the last one (part of ``stamp_ns``, encoded last), or
    with ``field`` a middle byte of that float64 field's value.
    """
    rec = read_recording(src)
    on_topic = [i for i, m in enumerate(rec.messages) if m.topic == topic]
    pos = on_topic[index]
    old = rec.messages[pos]
    data = bytearray(old.data)
    offset = -1 if field is None else old.data.index(field) + len(field) + 1 + 4
    data[offset] ^= 0x01
    flipped = bytes(data)
    rec.messages[pos] = dataclasses.replace(old, data=flipped)
    with open(dst, "wb") as out:
        write_recording(rec, out)
    return old


def test_golden_recording_verifies(capsys: pytest.CaptureFixture[str],
                                   runtime_golden: Path) -> None:
    code, out, err = _cli(capsys, "replay", str(runtime_golden), "--verify")
    assert (code, err) == (0, "")
    assert "hash chains intact: all" in out
    assert "549 outputs identical" in out
    assert "1 restarts re-enacted" in out


@pytest.mark.parametrize(("topic", "index"), [("summary", -1), ("summary", 7), ("scaled", 200)])
def test_one_flipped_output_byte_fails_naming_channel_seq_and_time(
        capsys: pytest.CaptureFixture[str], runtime_golden: Path, tmp_path: Path,
        topic: str, index: int) -> None:
    bad = tmp_path / "flipped.mcap"
    old = _rewrite(runtime_golden, bad, topic, index)
    code, _out, err = _cli(capsys, "replay", str(bad), "--verify")
    assert code == 1
    assert err.count("\n") == 1
    named = f"channel {topic!r} sequence {old.sequence} at log time {old.log_time_ns} ns"
    assert named in err
    assert "hash chain" in err  # the edit is caught before replay runs
    # Replay alone (no chain check) diverges at the same output.
    divergence = replay_recording(read_recording(bad)).divergence
    assert divergence is not None
    assert named in divergence.describe() and "bytes differ" in divergence.describe()


def test_flipped_source_input_diverges_downstream(capsys: pytest.CaptureFixture[str],
                                                  runtime_golden: Path, tmp_path: Path) -> None:
    """Changing a recorded input changes what the scaler must output: caught too."""
    bad = tmp_path / "input.mcap"
    old = _rewrite(runtime_golden, bad, "sample", 10, field=b"value_m")
    code, _out, err = _cli(capsys, "replay", str(bad), "--verify")
    assert code == 1
    assert "channel 'sample' sequence 10" in err  # the edited input itself is named
    assert old.sequence == 10
    divergence = replay_recording(read_recording(bad)).divergence
    assert divergence is not None
    assert "channel 'scaled' sequence 10" in divergence.describe()


def test_speed_paces_replay_in_recorded_time(runtime_golden: Path) -> None:
    from capsule_actors.runtime.replay import verify_recording

    now = [0.0]
    waits: list[float] = []

    def sleep(delay_s: float) -> None:
        waits.append(delay_s)
        now[0] += delay_s

    report = verify_recording(runtime_golden, speed=10.0, sleep=sleep,
                              monotonic=lambda: now[0])
    assert report.ok
    # 5 s recorded at 10x: the fake clock ends at ~0.5 s (last consumption at 5 s).
    assert now[0] == pytest.approx(0.5, abs=0.011)


def test_info_lists_channels_counts_drops_and_metadata(capsys: pytest.CaptureFixture[str],
                                                       runtime_golden: Path) -> None:
    code, out, _ = _cli(capsys, "info", str(runtime_golden), "--json")
    assert code == 0
    info = json.loads(out)
    counts = {c["topic"]: c["messages"] for c in info["channels"]}
    assert counts["sample"] == 500
    assert counts["_rt/supervision"] == 1
    assert info["messages"] == sum(counts.values())
    assert info["duration_s"] == 5.0
    assert info["drops_total"] == 0
    run = info["metadata"]["capsule_actors.run"]
    assert run["seed"] == "7"
    assert run["package_version"] == "0.1.0"
    assert json.loads(run["graph"])["name"] == "demo"
    code, out, _ = _cli(capsys, "info", str(runtime_golden))
    assert code == 0
    assert "capsule_actors.runtime.demo.Sample/v1" in out


def _damaged(kind: str, golden: Path, tmp_path: Path) -> Path:
    data = golden.read_bytes()
    path = tmp_path / f"{kind}.mcap"
    if kind == "truncated":
        path.write_bytes(data[: len(data) * 2 // 3])
    elif kind == "corrupt":
        # Flip a byte in the middle of the data section: inside a compressed chunk.
        middle = len(data) // 2
        path.write_bytes(data[:middle] + bytes([data[middle] ^ 0xFF]) + data[middle + 1:])
    elif kind == "not-mcap":
        path.write_text("hello, I am not an MCAP file\n")
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "missing":
        pass
    return path


@pytest.mark.parametrize("kind", ["truncated", "corrupt", "not-mcap", "empty", "missing"])
@pytest.mark.parametrize("command", ["info", "replay", "recover"])
def test_bad_files_give_one_line_and_exit_2(capsys: pytest.CaptureFixture[str],
                                            runtime_golden: Path, tmp_path: Path,
                                            kind: str, command: str) -> None:
    path = _damaged(kind, runtime_golden, tmp_path)
    argv = [command, str(path)]
    if command == "recover":
        argv += ["-o", str(tmp_path / "out.mcap")]
    elif command == "replay":
        argv.append("--verify")
    code, _out, err = _cli(capsys, *argv)
    if command == "recover" and kind in ("truncated", "corrupt"):
        assert code == 0  # salvageable: recover is for exactly these
        return
    if command == "info" and kind == "corrupt":
        # info answers from the summary section and reads no chunk; replay checks them
        assert code == 0
        assert "read from the summary section" in _out
        return
    assert code == 2
    assert err.count("\n") == 1
    assert err.startswith(f"capsule-actors {command}: error: ")
    assert "Traceback" not in err


@pytest.mark.parametrize("fraction", [0.4, 0.9])
def test_a_recovered_recording_still_verifies(capsys: pytest.CaptureFixture[str],
                                              runtime_golden: Path, tmp_path: Path,
                                              fraction: float) -> None:
    data = runtime_golden.read_bytes()
    (tmp_path / "torn.mcap").write_bytes(data[: int(len(data) * fraction)])
    code, out, _ = _cli(capsys, "recover", str(tmp_path / "torn.mcap"),
                        "-o", str(tmp_path / "ok.mcap"))
    assert code == 0
    assert "recovered" in out
    code, out, err = _cli(capsys, "replay", str(tmp_path / "ok.mcap"), "--verify")
    assert (code, err) == (0, "")
    assert "verified" in out


def test_a_live_wall_clock_recording_replays_exactly(tmp_path: Path) -> None:
    """The same graph on the wall clock: timing differs, replay still matches byte for byte."""
    from capsule_actors.runtime import run_live, verify_recording
    from capsule_actors.runtime.demo import build_demo_graph

    result = run_live(build_demo_graph(), duration_s=0.3, record=tmp_path / "live.mcap")
    assert result.recorder is not None
    assert result.recorder.dropped_messages == 0
    rec = read_recording(tmp_path / "live.mcap")
    assert rec.metadata["capsule_actors.run"]["clock"] == "wall"
    report = verify_recording(tmp_path / "live.mcap")
    assert report.consumed["scaler"] == result.consumed["scaler"] > 0


def test_a_valid_mcap_that_is_not_ours_is_refused_with_exit_2(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as out:
        writer = Writer(out)
        writer.start()
        schema = writer.register_schema("x", "jsonschema", b"{}")
        channel = writer.register_channel("/x", "json", schema)
        writer.add_message(channel, 1, b"{}", 1)
        writer.finish()
    code, _out, err = _cli(capsys, "replay", str(path), "--verify")
    assert code == 2
    assert "not a capsule-actors recording" in err
    assert _cli(capsys, "info", str(path))[0] == 0  # info reads any valid MCAP


def test_every_channel_is_self_describing(runtime_golden: Path) -> None:
    rec = read_recording(runtime_golden)
    for channel in rec.channels.values():
        schema = rec.schemas[channel.schema_id]
        assert channel.message_encoding == "msgpack"
        assert schema.encoding == "jsonschema"
        assert schema.name.endswith("/v1")
        assert "$defs" in json.loads(schema.data)


def test_a_refused_graph_creates_no_recording(tmp_path: Path) -> None:
    from capsule_actors.runtime import Graph, GraphError, simulate
    from capsule_actors.runtime.demo import Sample, make_scaler, sample_source

    graph = Graph(name="bad")
    graph.source("s", topic="sample", msg_type=Sample, run=sample_source)
    graph.actor("scaler", make_scaler, inputs={"sample": "block"})  # no capacity
    with pytest.raises(GraphError):
        simulate(graph, duration_s=1.0, record=tmp_path / "never.mcap")
    assert not (tmp_path / "never.mcap").exists()
