"""Recorder: chunk flush bound, crash of the run, death of the writer, full buffer, recover."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.records import Message as McapMessage
from mcap.stream_reader import breakup_chunk

from capsule_actors.errors import RecordingError
from capsule_actors.runtime import Recorder, read_recording, recover_recording, simulate
from capsule_actors.runtime.codec import encode
from capsule_actors.runtime.demo import Sample, build_demo_graph

POLL_TIMEOUT_S = 30.0  # generous: only bounds a wait for another process, never asserted
POLL_STEP_S = 0.01


def _poll(condition, what: str) -> None:  # type: ignore[no-untyped-def]
    for _ in range(round(POLL_TIMEOUT_S / POLL_STEP_S)):
        if condition():
            return
        time.sleep(POLL_STEP_S)
    raise AssertionError(f"timed out waiting for {what}")


def _chunks(path: Path) -> list[tuple[int, int, int, int]]:
    """(start offset, end offset, first log time, last log time) of each chunk, from the index."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return [(c.chunk_start_offset, c.chunk_start_offset + c.chunk_length,
             c.message_start_time, c.message_end_time) for c in summary.chunk_indexes]


def test_every_chunk_spans_at_most_the_flush_interval(runtime_golden: Path) -> None:
    chunks = _chunks(runtime_golden)
    assert len(chunks) >= 49  # 5 s / 100 ms
    for _start, _end, first_ns, last_ns in chunks:
        assert last_ns - first_ns <= 100_000_000


@pytest.mark.parametrize("fraction", [0.3, 0.55, 0.8, 0.97])
def test_truncated_recording_recovers_every_complete_chunk(runtime_golden: Path,
                                                           tmp_path: Path,
                                                           fraction: float) -> None:
    data = runtime_golden.read_bytes()
    cut = int(len(data) * fraction)
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[:cut])
    with pytest.raises(RecordingError, match="truncated"):
        read_recording(torn)
    report = recover_recording(torn, tmp_path / "out.mcap")
    original = read_recording(runtime_golden).messages
    kept = read_recording(tmp_path / "out.mcap").messages
    assert kept == original[: len(kept)]
    assert report.kept_messages == len(kept)
    # Exactly the messages of the chunks that lie wholly before the cut survive,
    # so what is lost before the cut is at most one chunk: <= 100 ms of messages.
    with open(runtime_golden, "rb") as f:
        expected = 0
        for start, end, _first, _last in _chunks(runtime_golden):
            if end > cut:
                break
            f.seek(start + 9)
            from mcap.data_stream import ReadDataStream

            chunk = Chunk.read(ReadDataStream(f))
            expected += sum(isinstance(r, McapMessage) for r in breakup_chunk(chunk))
    assert len(kept) == expected
    assert torn.read_bytes() == data[:cut]  # the input is untouched


def test_recover_refuses_to_write_over_its_input_or_any_file(runtime_golden: Path,
                                                             tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    shutil.copy(runtime_golden, src)
    before = src.read_bytes()
    with pytest.raises(RecordingError, match="already exists"):
        recover_recording(src, src)
    other = tmp_path / "other.mcap"
    other.write_bytes(b"keep me")
    with pytest.raises(RecordingError, match="already exists"):
        recover_recording(src, other)
    assert src.read_bytes() == before
    assert other.read_bytes() == b"keep me"
    report = recover_recording(src, tmp_path / "copy.mcap")
    assert report.had_footer
    assert report.kept_messages == len(read_recording(src).messages)


def _samples(path: Path) -> list:
    """The messages on the test's channel (the writer adds its _rt/chain checkpoints)."""
    return [m for m in read_recording(path).messages if m.topic == "sample"]


def test_recorder_never_overwrites(tmp_path: Path) -> None:
    path = tmp_path / "exists.mcap"
    path.write_bytes(b"x")
    with pytest.raises(RecordingError, match="already exists"):
        simulate(build_demo_graph(), duration_s=0.1, record=path)
    assert path.read_bytes() == b"x"


_CRASHING_RUN = """
import os, sys
from capsule_actors.runtime import Recorder
from capsule_actors.runtime.demo import Sample
from capsule_actors.runtime.codec import encode
rec = Recorder(sys.argv[1])
ch = rec.add_channel("sample", Sample)
for i in range(600):
    rec.write(ch, i * 1_000_000, i, encode(Sample(stamp_ns=i, seq=i, value_m=0.0)))
    if i % 100 == 99:
        rec.flush()          # a 100 ms flush tick: chunk closed
rec.flush()                  # 600 messages handed over
for i in range(600, 650):    # written after the last tick, then the run dies
    rec.write(ch, i * 1_000_000, i, encode(Sample(stamp_ns=i, seq=i, value_m=0.0)))
os._exit(3)
"""


def test_a_crashed_run_loses_only_what_followed_the_last_flush(tmp_path: Path) -> None:
    path = tmp_path / "crash.mcap"
    proc = subprocess.run([sys.executable, "-c", _CRASHING_RUN, str(path)], timeout=60)
    assert proc.returncode == 3

    def finished() -> bool:
        try:
            read_recording(path)
        except RecordingError:
            return False
        return True

    _poll(finished, "the orphaned writer to finish the file")  # it saw EOF on its pipe
    seqs = [m.sequence for m in read_recording(path).messages if m.topic == "sample"]
    assert seqs == list(range(600))


def test_killed_writer_leaves_a_recoverable_file(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    rec = Recorder(path)
    channel = rec.add_channel("sample", Sample)
    for i in range(300):
        rec.write(channel, i, i, encode(Sample(stamp_ns=i, seq=i, value_m=1.0)))
    rec.flush()

    def on_disk() -> bool:
        snapshot = tmp_path / f"snap{time.monotonic_ns()}.mcap"
        try:
            shutil.copy(path, snapshot)
            out = tmp_path / (snapshot.name + ".r")
            recover_recording(snapshot, out)
            return len(_samples(out)) == 300
        except (RecordingError, OSError):  # not created yet / nothing salvageable yet
            return False

    _poll(on_disk, "the writer to write the flushed chunk")
    for i in range(300, 400):
        rec.write(channel, i, i, encode(Sample(stamp_ns=i, seq=i, value_m=1.0)))
    rec.kill_writer()
    rec.flush()
    stats = rec.close()
    assert stats.writer_failed
    assert stats.dropped_messages == 100
    report = recover_recording(path, tmp_path / "out.mcap")
    assert len(_samples(tmp_path / "out.mcap")) == 300
    assert not report.had_footer


def test_full_buffer_with_drop_policy_counts_and_never_blocks(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    rec = Recorder(path, full_policy="drop", batch_bytes=16 * 1024,
                   buffer_limit_bytes=64 * 1024)
    channel = rec.add_channel("sample", Sample)
    os.kill(rec.writer_pid, signal.SIGSTOP)  # a stalled disk: the writer takes nothing
    try:
        payload = encode(Sample(stamp_ns=0, seq=0, value_m=1.0))
        total = 200_000  # ~10 MB: far beyond the pipe (<= 1 MiB) plus the 64 KiB buffer
        for i in range(total):
            rec.write(channel, i, i, payload)
        rec.flush()
        assert rec.stats.dropped_messages > 0
        assert rec.stats.dropped_batches > 0
        assert rec.stats.blocked_waits == 0
    finally:
        os.kill(rec.writer_pid, signal.SIGCONT)
    stats = rec.close()
    assert not stats.writer_failed
    kept = _samples(path)
    assert len(kept) == stats.messages == total - stats.dropped_messages
