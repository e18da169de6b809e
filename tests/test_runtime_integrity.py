"""Tamper evidence: every edited, dropped, inserted or reordered message is named.

A fresh demo recording (with a restart, so ``_rt/supervision`` has a message)
is edited in memory field by field, on every channel, and through the file
and the CLI for a few cases; the summary section's CRC and its copies of the
Schema and Channel records are checked on every read.
"""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import pytest

from capsule_actors.cli import main
from capsule_actors.errors import RecordingError, VerificationFailed
from capsule_actors.runtime import simulate
from capsule_actors.runtime.demo import build_demo_graph
from capsule_actors.runtime.integrity import check_chain
from capsule_actors.runtime.reading import (
    RecordedMessage,
    Recording,
    read_recording,
    recover_recording,
    write_recording,
)

FIELDS = ("data", "sequence", "log_time_ns", "publish_time_ns", "channel_id",
          "drop", "insert", "reorder")


@pytest.fixture(scope="module")
def fresh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("integrity") / "fresh.mcap"
    simulate(build_demo_graph(seed=5, fail_at_seq=40), duration_s=1.0, record=path)
    return path


def _copy(rec: Recording, messages: list[RecordedMessage]) -> Recording:
    return dataclasses.replace(rec, messages=messages)


def _nudged(rec: Recording, index: int, how: str) -> Recording:
    """``rec`` with message ``index`` changed in one way."""
    msgs = list(rec.messages)
    msg = msgs[index]
    if how == "data":
        flipped = bytearray(msg.data)
        flipped[len(flipped) // 2] ^= 0x01
        msgs[index] = dataclasses.replace(msg, data=bytes(flipped))
    elif how in ("sequence", "log_time_ns", "publish_time_ns"):
        msgs[index] = dataclasses.replace(msg, **{how: getattr(msg, how) + 1})
    elif how == "channel_id":
        other = next(cid for cid in sorted(rec.channels) if cid != msg.channel_id)
        msgs[index] = dataclasses.replace(msg, channel_id=other,
                                          topic=rec.channels[other].topic)
    elif how == "drop":
        del msgs[index]
    elif how == "insert":
        msgs.insert(index, msg)
    elif how == "reorder":
        later = next(i for i in range(index + 1, len(msgs))
                     if msgs[i].channel_id == msg.channel_id)
        msgs[index], msgs[later] = msgs[later], msgs[index]
    return _copy(rec, msgs)


def test_a_fresh_recording_is_fully_covered(fresh: Path) -> None:
    report = check_chain(read_recording(fresh))
    assert report.has_chain and report.complete
    assert report.covered == report.messages > 400


def test_every_field_of_one_message_on_every_channel_is_detected(fresh: Path) -> None:
    rec = read_recording(fresh)
    topics = sorted({m.topic for m in rec.messages})
    assert {"_rt/chain", "_rt/supervision", "sample", "tick", "summary",
            "_rt/consumed/scaler"} <= set(topics)
    tried = detected = 0
    for topic in topics:
        on_topic = [i for i, m in enumerate(rec.messages) if m.topic == topic]
        # the middle message; a reorder needs a later one on the channel
        index = on_topic[(len(on_topic) - 1) // 2]
        for how in FIELDS:
            if how == "reorder" and len(on_topic) < 2:
                continue
            tried += 1
            with pytest.raises(VerificationFailed) as caught:
                check_chain(_nudged(rec, index, how))
            text = str(caught.value)
            assert "channel '" in text and "sequence" in text and "log time" in text, text
            detected += 1
    assert detected == tried >= 8 * len(topics) - 2


def test_the_first_edited_message_is_named_exactly(fresh: Path) -> None:
    rec = read_recording(fresh)
    index = next(i for i, m in enumerate(rec.messages) if m.topic == "sample" and m.sequence == 17)
    msg = rec.messages[index]
    with pytest.raises(VerificationFailed,
                       match=rf"channel 'sample' sequence 17 at log time {msg.log_time_ns} ns"):
        check_chain(_nudged(rec, index, "data"))


def test_edited_schema_channel_and_metadata_records_are_detected(fresh: Path) -> None:
    rec = read_recording(fresh)
    cid = next(c for c, ch in rec.channels.items() if ch.topic == "tick")
    channel = rec.channels[cid]
    edits = [
        dataclasses.replace(rec, channels={**rec.channels, cid: dataclasses.replace(
            channel, metadata={"producer": "someone else"})}),
        dataclasses.replace(rec, schemas={**rec.schemas, channel.schema_id: dataclasses.replace(
            rec.schemas[channel.schema_id], data=b"{}")}),
    ]
    meta = [(name, dict(data)) for name, data in rec.metadata_records]
    meta[0][1]["seed"] = "6"
    edits.append(dataclasses.replace(rec, metadata_records=meta))
    for edited in edits:
        with pytest.raises(VerificationFailed, match="not what was recorded"):
            check_chain(edited)


def test_an_edited_file_fails_replay_verify_with_exit_1(fresh: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    rec = read_recording(fresh)
    index = next(i for i, m in enumerate(rec.messages) if m.topic == "tick")
    edited = tmp_path / "edited.mcap"
    with open(edited, "xb") as out:
        write_recording(_nudged(rec, index, "data"), out)
    assert main(["replay", "--verify", str(edited)]) == 1
    err = capsys.readouterr().err
    assert "channel 'tick' sequence 0" in err and len(err.strip().splitlines()) == 1
    assert main(["replay", "--verify", str(fresh)]) == 0
    assert "hash chains intact: all" in capsys.readouterr().out


def _summary_bounds(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    summary_start, offsets_start = struct.unpack_from("<QQ", data, len(data) - 8 - 4 - 16)
    return summary_start, offsets_start


def test_a_bit_flip_in_the_summary_is_refused(fresh: Path, tmp_path: Path) -> None:
    start, end = _summary_bounds(fresh)
    original = fresh.read_bytes()
    # In a MetadataIndex record (nothing else cross-checks it): the CRC tells.
    data = bytearray(original)
    data[data.index(b"capsule_actors.run_end", start, end) + 3] ^= 0x01
    (tmp_path / "index.mcap").write_bytes(data)
    with pytest.raises(RecordingError, match="summary CRC mismatch"):
        read_recording(tmp_path / "index.mcap")
    # In a Channel record, with the CRC zeroed ("not computed"): the copy must match.
    data = bytearray(original)
    data[data.index(b"_rt/consumed/scaler", start, end)] ^= 0x01
    data[-8 - 4:-8] = b"\0\0\0\0"
    (tmp_path / "channel.mcap").write_bytes(data)
    with pytest.raises(RecordingError, match=r"summary Channel record .* differs"):
        read_recording(tmp_path / "channel.mcap")


def test_a_crashed_run_says_how_far_it_is_covered(fresh: Path, tmp_path: Path) -> None:
    data = fresh.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) // 2])
    recover_recording(torn, tmp_path / "salvaged.mcap")
    report = check_chain(read_recording(tmp_path / "salvaged.mcap"))
    assert report.has_chain and not report.complete
    assert 0 < report.covered <= report.messages
    assert "not covered" in report.describe() and "up to log time" in report.describe()


def test_a_finished_file_without_its_end_record_is_refused(fresh: Path) -> None:
    rec = read_recording(fresh)
    meta = [(n, d) for n, d in rec.metadata_records if n != "capsule_actors.chain_end"]
    stripped = dataclasses.replace(rec, metadata_records=meta, metadata=dict(meta))
    with pytest.raises(VerificationFailed, match="end record"):
        check_chain(stripped)
