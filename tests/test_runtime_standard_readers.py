"""Standard MCAP readers open every recording and decode every message.

The TypeScript ``McapIndexedReader`` (Foxglove) refuses a chunk index without
message indexes; here the ``mcap`` library's indexed reading finds every
chunk's MessageIndex records, each entry points at a message of its channel,
and every message on a ``msgpack`` channel decodes with a stock MessagePack
decoder. Recordings written before these changes still open, replay and verify.
"""

from __future__ import annotations

import io
from collections import Counter
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, MessageIndex
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk

from capsule_actors.cli import main
from capsule_actors.messages import Volume
from capsule_actors.runtime import simulate
from capsule_actors.runtime._writer import PACKED_MESSAGE_ENCODING, unpack_payload
from capsule_actors.runtime.codec import decode, encode
from capsule_actors.runtime.demo import build_demo_graph
from capsule_actors.runtime.reading import read_recording
from capsule_actors.runtime.recorder import Recorder

OLD_RECORDING = Path(__file__).parent / "data" / "demo-before-chain.mcap"


@pytest.fixture(scope="module")
def fresh(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("readers") / "fresh.mcap"
    simulate(build_demo_graph(seed=3, fail_at_seq=20), duration_s=1.0, record=path)
    return path


@pytest.fixture(scope="module")
def with_volumes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two V-scan-like volumes (64 % zeros: packed) and a small message."""
    path = tmp_path_factory.mktemp("readers") / "volumes.mcap"
    rng = np.random.default_rng(0)
    rec = Recorder(path)
    channel = rec.add_channel("volume", Volume)
    for i in range(2):
        n = 40 * 40 * 256
        voxels = np.where(rng.random(n) < 0.64, 0, rng.integers(1, 60, n)).astype(np.uint8)
        vol = Volume(stamp_ns=i, seq=i, shape=(40, 40, 256), voxel_size_m=(5e-5, 5e-5, 9e-6),
                     origin_m=(0.0, 0.0, 0.0), z_actuator_m=0.0, voxels=voxels.tobytes())
        rec.write(channel, i * 1000, i, encode(vol))
        rec.flush()
    rec.close()
    return path


def _message_index_entries(f, offset: int, length: int) -> list[MessageIndex]:
    f.seek(offset)
    reader = StreamReader(ReadDataStream(f), skip_magic=True)
    out: list[MessageIndex] = []
    consumed = 0
    for record in reader.records:
        assert isinstance(record, MessageIndex), type(record)
        out.append(record)
        consumed = f.tell() - offset
        if consumed >= length:
            break
    assert consumed == length
    return out


@pytest.mark.parametrize("which", ["fresh", "with_volumes"])
def test_every_chunk_has_message_indexes_pointing_at_its_messages(
        which: str, request: pytest.FixtureRequest) -> None:
    path: Path = request.getfixturevalue(which)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.chunk_indexes
    with open(path, "rb") as f:
        for chunk_index in summary.chunk_indexes:
            assert chunk_index.message_index_offsets, "a chunk without message indexes"
            f.seek(chunk_index.chunk_start_offset + 1 + 8)
            chunk = Chunk.read(ReadDataStream(f))
            counts = Counter(r.channel_id for r in breakup_chunk(chunk)
                             if isinstance(r, McapMessage))
            indexes = _message_index_entries(f, min(chunk_index.message_index_offsets.values()),
                                             chunk_index.message_index_length)
            assert [ix.channel_id for ix in indexes] == sorted(counts)
            by_offset = _records_by_offset(chunk)
            for ix in indexes:
                assert len(ix.records) == counts[ix.channel_id]
                times = [t for t, _ in ix.records]
                assert times == sorted(times)
                for log_time, offset in ix.records:
                    record = by_offset[offset]
                    assert (record.channel_id, record.log_time) == (ix.channel_id, log_time)
    with open(path, "rb") as f:  # indexed reading (through the chunk indexes) sees every message
        total = sum(1 for _ in make_reader(f).iter_messages(log_time_order=True))
    assert summary.statistics is not None
    assert total == summary.statistics.message_count


def _records_by_offset(chunk: Chunk) -> dict[int, McapMessage]:
    import zstandard

    data = zstandard.ZstdDecompressor().decompress(chunk.data,
                                                   max_output_size=chunk.uncompressed_size)
    out: dict[int, McapMessage] = {}
    at = 0
    while at < len(data):
        length = int.from_bytes(data[at + 1:at + 9], "little")
        if data[at] == 0x05:
            stream = ReadDataStream(io.BytesIO(data[at + 9:at + 9 + length]))
            out[at] = McapMessage.read(stream, length)
        at += 9 + length
    return out


@pytest.mark.parametrize("which", ["fresh", "with_volumes"])
def test_every_message_on_a_msgpack_channel_decodes_with_a_stock_decoder(
        which: str, request: pytest.FixtureRequest) -> None:
    path: Path = request.getfixturevalue(which)
    decoded = 0
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "msgpack":
                assert isinstance(msgspec.msgpack.decode(message.data), dict)
                decoded += 1
            else:  # the packed volume channel says so, and the documented decoder reads it
                assert channel.message_encoding == PACKED_MESSAGE_ENCODING
                vol = decode(Volume, unpack_payload(message.data))
                assert isinstance(vol, Volume) and len(vol.voxels) == 40 * 40 * 256
    assert decoded > 0


def test_a_recording_from_before_the_chain_still_opens_replays_and_verifies(
        capsys: pytest.CaptureFixture[str]) -> None:
    rec = read_recording(OLD_RECORDING)
    assert len(rec.messages) == 2147
    assert main(["info", str(OLD_RECORDING)]) == 0
    capsys.readouterr()
    assert main(["replay", "--verify", str(OLD_RECORDING)]) == 0
    out = capsys.readouterr().out
    assert "no hash chain" in out
    assert "548 outputs identical" in out


def test_info_reads_the_summary_and_falls_back_to_a_scan(
        fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mcap.writer import Writer

    from capsule_actors.commands.info import _scanned, summarize

    from_summary = summarize(str(fresh))
    assert from_summary["source"] == "summary section"
    scanned = _scanned(str(fresh))
    assert {**from_summary, "source": ""} == {**scanned, "source": ""}
    rec = read_recording(fresh)
    bare = tmp_path / "no-summary.mcap"
    with open(bare, "wb") as out:  # a valid MCAP whose summary has no statistics
        writer = Writer(out, use_statistics=False, repeat_channels=False, repeat_schemas=False,
                        index_types=__import__("mcap.writer").writer.IndexType.NONE)
        writer.start()
        sid = writer.register_schema("s", "jsonschema", b"{}")
        cid = writer.register_channel("/x", "msgpack", sid)
        for m in rec.messages[:10]:
            writer.add_message(cid, m.log_time_ns, m.data, m.log_time_ns)
        writer.finish()
    assert main(["info", str(bare)]) == 0
    out = capsys.readouterr().out
    assert "10 messages" in out and "read from the scan" in out
