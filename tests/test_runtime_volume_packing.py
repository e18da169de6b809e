"""V-scan payloads are stored packed (non-zero bitmap + non-zero bytes) and read back exact."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np
import pytest

from capsule_actors.errors import RecordingError
from capsule_actors.messages import Volume
from capsule_actors.runtime import _writer
from capsule_actors.runtime._writer import (
    PACK_MAGIC,
    PackingError,
    bytes_field_span,
    pack_records,
    pack_span,
    unpack_payload,
)
from capsule_actors.runtime.codec import bulk_field, decode, encode
from capsule_actors.runtime.reading import read_recording, write_recording
from capsule_actors.runtime.recorder import Recorder

SHAPE = (41, 37, 129)  # not a multiple of 8 voxels: the bitmap's last byte is partial


def _volume(seq: int, rng: np.random.Generator) -> Volume:
    """Noise like the simulator's: 64 % zeros, the rest spread over ~50 levels."""
    n = int(np.prod(SHAPE))
    levels = rng.integers(1, 60, n).astype(np.uint8)
    voxels = np.where(rng.random(n) < 0.64, 0, levels).astype(np.uint8)
    return Volume(stamp_ns=seq, seq=seq, shape=SHAPE, voxel_size_m=(5e-5, 5e-5, 9.18e-6),
                  origin_m=(-5e-3, -5e-3, 0.0), z_actuator_m=0.0, voxels=voxels.tobytes())


@pytest.mark.parametrize("fill", ["noise", "zeros", "no_zeros"])
def test_pack_span_round_trips_exactly(fill: str) -> None:
    rng = np.random.default_rng(0)
    tail = {"noise": np.where(rng.random(100_003) < 0.6, 0, rng.integers(1, 255, 100_003)),
            "zeros": np.zeros(100_003), "no_zeros": rng.integers(1, 255, 100_003)}[fill]
    data = b"head bytes" + tail.astype(np.uint8).tobytes() + b"suffix"
    packed = pack_span(data, 10, 100_003)
    if fill == "no_zeros":
        assert packed is None  # a bitmap would only add
        return
    assert packed is not None
    assert packed.startswith(PACK_MAGIC)
    assert len(packed) < len(data)
    assert unpack_payload(packed) == data


def test_plain_payloads_pass_through_and_damage_is_an_error() -> None:
    vol = encode(_volume(0, np.random.default_rng(1)))
    assert unpack_payload(vol) == vol  # MessagePack never starts with 0xc1
    span = bytes_field_span(vol, "voxels")
    assert span is not None
    assert vol[span[0]:span[0] + span[1]] == decode(Volume, vol).voxels  # type: ignore
    packed = pack_span(vol, *span)
    assert packed is not None
    with pytest.raises(PackingError):
        unpack_payload(packed[:-1])  # a value missing
    with pytest.raises(PackingError):
        unpack_payload(packed[:len(PACK_MAGIC) + 5])


def test_pack_records_packs_only_the_named_channels() -> None:
    rng = np.random.default_rng(2)
    vol = encode(_volume(0, rng))
    header = _writer.struct.Struct("<BQHIQQ")
    records = b"".join(header.pack(5, 22 + len(d), ch, 0, 7, 7) + d
                       for ch, d in ((1, vol), (2, vol), (1, b"\x80")))
    out = pack_records(records, {1: "voxels"})
    assert len(out) < len(records) - len(vol) // 4
    # Walk the re-framed records: channel 2 is untouched, channel 1 restores exactly.
    at, seen = 0, []
    while at < len(out):
        _op, length, ch, _seq, _t, _p = header.unpack_from(out, at)
        payload = out[at + header.size:at + 9 + length]
        seen.append((ch, unpack_payload(payload)))
        at += 9 + length
    assert seen == [(1, vol), (2, vol), (1, b"\x80")]


def test_recorder_packs_volumes_and_reading_restores_the_bytes(tmp_path: Path) -> None:
    assert bulk_field(Volume) == "voxels"
    rng = np.random.default_rng(3)
    vols = [_volume(i, rng) for i in range(3)]
    path = tmp_path / "v.mcap"
    rec = Recorder(path)
    channel = rec.add_channel("volume", Volume)
    for i, v in enumerate(vols):
        rec.write(channel, i, i, encode(v))
    rec.close()
    raw = sum(len(encode(v)) for v in vols)
    recording = read_recording(path)
    assert [m.data for m in recording.messages if m.topic == "volume"] == [encode(v) for v in vols]
    assert recording.channels[channel].message_encoding == "x-capsule-nzpack-v1"
    assert path.stat().st_size < 0.45 * raw  # measured 0.41 (zstd of the plain payloads: 0.49)
    # A copy with plain payloads (as recover writes) on the same channel reads too.
    out = io.BytesIO()
    write_recording(recording, out)
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(out.getvalue())
    assert [m.data for m in read_recording(copy).messages
            if m.topic == "volume"] == [encode(v) for v in vols]


def test_a_damaged_packed_volume_is_a_bad_file(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    vol = encode(_volume(0, rng))
    span = bytes_field_span(vol, "voxels")
    assert span is not None
    assert vol[span[0]:span[0] + span[1]] == decode(Volume, vol).voxels  # type: ignore
    packed = pack_span(vol, *span)
    assert packed is not None
    good = read_recording(_recorded(tmp_path / "a.mcap", vol))
    bad = dataclasses.replace(good, messages=[
        dataclasses.replace(m, data=packed[:-3]) if m.topic == "volume" else m
        for m in good.messages])
    out = io.BytesIO()
    write_recording(bad, out)
    path = tmp_path / "bad.mcap"
    path.write_bytes(out.getvalue())
    with pytest.raises(RecordingError, match="channel 'volume' sequence 0"):
        read_recording(path)


def _recorded(path: Path, data: bytes) -> Path:
    rec = Recorder(path)
    channel = rec.add_channel("volume", Volume)
    rec.write(channel, 0, 0, data)
    rec.close()
    return path
