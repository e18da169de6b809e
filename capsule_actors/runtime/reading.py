"""Validated reading of recordings, and salvage of a recording whose writer died.

Every failure of the file itself (not MCAP, truncated, CRC mismatch, torn
record, unknown channel) becomes :class:`~capsule_actors.errors.RecordingError`
with a one-line message, never a library traceback.
"""

from __future__ import annotations

import json
import os
import stat
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, DataEnd, Footer, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from capsule_actors.errors import RecordingError
from capsule_actors.runtime._writer import (
    PACKING_KEY,
    PACKING_NONZERO,
    PackingError,
    unpack_payload,
)

# A single record larger than this is corruption (our chunks are <= ~4 MiB).
RECORD_SIZE_LIMIT_BYTES = 256 * 1024 * 1024
RECOVERED_METADATA = "capsule_actors.recovered"
# What a damaged file can make the mcap library raise while parsing.
_PARSE_ERRORS = (McapError, struct.error, ValueError, zstandard.ZstdError, KeyError,
                 UnicodeDecodeError, IndexError, MemoryError, OverflowError)


@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    channel_id: int
    sequence: int
    log_time_ns: int
    data: bytes
    publish_time_ns: int = 0


@dataclass
class Recording:
    """Everything in a recording, in file order."""

    path: Path
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[RecordedMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    metadata_records: list[tuple[str, dict[str, str]]] = field(default_factory=list)  # in order
    has_footer: bool = False

    def schema_of(self, topic: str) -> str:
        for channel in self.channels.values():
            if channel.topic == topic:
                return self.schemas[channel.schema_id].name
        raise RecordingError(f"{self.path}: no channel {topic!r}")

    def run_metadata(self) -> dict[str, str]:
        meta = self.metadata.get("capsule_actors.run")
        if meta is None or "graph" not in meta:
            raise RecordingError(f"{self.path}: not a capsule-actors recording "
                                 "(no capsule_actors.run metadata)")
        return meta

    def graph(self) -> dict[str, Any]:
        try:
            graph = json.loads(self.run_metadata()["graph"])
        except json.JSONDecodeError as exc:
            raise RecordingError(f"{self.path}: run metadata 'graph' is not JSON: {exc}") from exc
        if not isinstance(graph, dict):
            raise RecordingError(f"{self.path}: run metadata 'graph' is not an object")
        return graph


def _open(path: str | Path) -> Any:
    """Open a regular file for reading; a FIFO or device would block or never end."""
    try:
        # O_NONBLOCK so opening a FIFO does not wait for a writer; cleared below.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open: {exc.strerror or exc}") from exc
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise RecordingError(f"{path}: not a regular file")
    os.set_blocking(fd, True)
    return os.fdopen(fd, "rb")


def _records(stream: Any) -> Iterator[Any]:
    reader = StreamReader(stream, validate_crcs=True, record_size_limit=RECORD_SIZE_LIMIT_BYTES)
    yield from reader.records


class _Collector:
    """Applies records to a :class:`Recording`, checking references."""

    def __init__(self, rec: Recording) -> None:
        self.rec = rec
        self.in_summary = False  # after DataEnd: summary records repeat the data section's

    def _unpacked(self, channel: Channel, record: McapMessage) -> bytes:
        """The message's original bytes on a channel the writer packs (V-scans)."""
        packing = channel.metadata[PACKING_KEY]
        if packing.partition(":")[0] != PACKING_NONZERO:
            raise RecordingError(f"{self.rec.path}: channel {channel.topic!r}: unknown packing "
                                 f"{packing!r} (a newer capsule-actors wrote it)")
        try:
            return unpack_payload(record.data)
        except PackingError as exc:
            raise RecordingError(f"{self.rec.path}: channel {channel.topic!r} sequence "
                                 f"{record.sequence}: {exc}") from exc

    def _summary_copy(self, record: Schema | Channel) -> None:
        """A summary Schema/Channel must equal the data section's (which replay uses)."""
        rec = self.rec
        table: dict[int, Any] = rec.schemas if isinstance(record, Schema) else rec.channels
        kind = type(record).__name__
        known = table.get(record.id)
        if known is None:
            raise RecordingError(f"{self.rec.path}: summary {kind} record {record.id} is not in "
                                 "the data section")
        if known != record:
            raise RecordingError(f"{self.rec.path}: summary {kind} record {record.id} differs "
                                 "from the data section's (a damaged or edited file)")

    def add(self, record: Any) -> None:
        rec = self.rec
        if isinstance(record, DataEnd):
            self.in_summary = True
        elif self.in_summary and isinstance(record, Schema | Channel):
            self._summary_copy(record)
        elif isinstance(record, Schema):
            if rec.schemas.get(record.id, record) != record:
                raise RecordingError(f"{rec.path}: schema {record.id} recorded twice, differently")
            rec.schemas[record.id] = record
        elif isinstance(record, Channel):
            if record.schema_id not in rec.schemas:
                raise RecordingError(f"{rec.path}: channel {record.topic!r} names unknown "
                                     f"schema {record.schema_id}")
            if rec.channels.get(record.id, record) != record:
                raise RecordingError(f"{rec.path}: channel {record.id} recorded twice, "
                                     "differently")
            rec.channels[record.id] = record
        elif isinstance(record, McapMessage):
            channel = rec.channels.get(record.channel_id)
            if channel is None:
                raise RecordingError(f"{rec.path}: message on unknown channel {record.channel_id}")
            data = record.data
            if PACKING_KEY in channel.metadata:
                data = self._unpacked(channel, record)
            rec.messages.append(RecordedMessage(channel.topic, record.channel_id,
                                                record.sequence, record.log_time, data,
                                                record.publish_time))
        elif isinstance(record, Metadata):
            data = dict(record.metadata)  # one object: an edit through either view shows
            rec.metadata[record.name] = data
            rec.metadata_records.append((record.name, data))
        elif isinstance(record, Footer):
            rec.has_footer = True


def read_recording(path: str | Path) -> Recording:
    """Read and validate a complete recording (CRCs checked, footer required).

    Raises
    ------
    RecordingError
        Not MCAP, truncated (no footer), a CRC mismatch or a torn record.
    """
    rec = Recording(Path(path))
    collector = _Collector(rec)
    with _open(path) as stream:
        try:
            for record in _records(stream):
                collector.add(record)
        except EndOfFile as exc:
            raise RecordingError(f"{path}: truncated (no footer); the writer may have died: "
                                 "try 'capsule-actors recover'") from exc
        except _PARSE_ERRORS as exc:
            raise RecordingError(f"{path}: corrupt or not MCAP: {_one_line(exc)}") from exc
        if not rec.has_footer:
            raise RecordingError(f"{path}: truncated (no footer)")
        check_summary_crc(stream, path)
    return rec


_FOOTER_TAIL = struct.Struct("<BQQQI8s")  # opcode, length, summary start, offsets, crc, magic


def check_summary_crc(stream: Any, path: str | Path) -> None:
    """The footer's summary CRC against the summary bytes (the mcap library skips it)."""
    stream.seek(0, os.SEEK_END)
    size = stream.tell()
    if size < _FOOTER_TAIL.size:
        raise RecordingError(f"{path}: truncated (no footer)")
    stream.seek(size - _FOOTER_TAIL.size)
    _op, _len, summary_start, _offsets, crc, _magic = _FOOTER_TAIL.unpack(
        stream.read(_FOOTER_TAIL.size))
    if crc == 0 or summary_start == 0:
        return  # the writer computed none (allowed by the format)
    crc_end = size - _FOOTER_TAIL.size + 1 + 8 + 8 + 8  # the CRC covers up to its own field
    if not 0 < summary_start < crc_end:
        raise RecordingError(f"{path}: footer summary offset {summary_start} is outside the file")
    stream.seek(summary_start)
    actual = zlib.crc32(stream.read(crc_end - summary_start))
    if actual != crc:
        raise RecordingError(f"{path}: summary CRC mismatch (footer {crc:#010x}, summary bytes "
                             f"{actual:#010x}): a damaged or edited summary section")


def summary_info(path: str | Path) -> dict[str, Any] | None:
    """What ``capsule-actors info`` shows, from the summary section; None if there is none.

    Reads the footer, the summary (its CRC checked) and the metadata records
    it indexes; of the data, only chunks that hold ``_rt/drops`` messages
    (found through the message indexes, or every chunk of an older file
    without them, and only when the statistics count any drop).
    """
    from mcap.reader import SeekingReader

    from capsule_actors.runtime.codec import decode
    from capsule_actors.runtime.records import DROP_TOPIC, SUPERVISION_TOPIC, Drop

    with _open(path) as stream:
        try:
            reader = SeekingReader(stream, validate_crcs=True)
            summary = reader.get_summary()
        except (*_PARSE_ERRORS, OSError, EndOfFile):
            return None  # no readable footer: the scan says what is wrong
        if summary is None or summary.statistics is None:
            return None
        check_summary_crc(stream, path)
        try:
            stats = summary.statistics
            counts = stats.channel_message_counts
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            by_topic = {ch.topic: cid for cid, ch in summary.channels.items()}
            drops: dict[str, int] = {}
            if counts.get(by_topic.get(DROP_TOPIC, -1), 0):
                for _s, _c, message in reader.iter_messages(topics=[DROP_TOPIC]):
                    drop = decode(Drop, message.data)
                    assert isinstance(drop, Drop)
                    key = f"{drop.topic}->{drop.subscriber} ({drop.policy})"
                    drops[key] = drops.get(key, 0) + 1
        except _PARSE_ERRORS as exc:
            raise RecordingError(f"{path}: corrupt or not MCAP: {_one_line(exc)}") from exc
    start, end = stats.message_start_time, stats.message_end_time
    schemas = summary.schemas
    return {
        "file": str(path),
        "source": "summary section",
        "messages": stats.message_count,
        "start_ns": start, "end_ns": end, "duration_s": (end - start) / 1e9,
        "channels": [{"id": cid, "topic": ch.topic,
                      "schema": schemas[ch.schema_id].name if ch.schema_id in schemas else "",
                      "message_encoding": ch.message_encoding,
                      "metadata": dict(ch.metadata), "messages": counts.get(cid, 0)}
                     for cid, ch in sorted(summary.channels.items())],
        "schemas": [{"id": sid, "name": s.name, "encoding": s.encoding, "bytes": len(s.data)}
                    for sid, s in sorted(schemas.items())],
        "drops": drops, "drops_total": sum(drops.values()),
        "supervision_events": counts.get(by_topic.get(SUPERVISION_TOPIC, -1), 0),
        "metadata": metadata,
    }


@dataclass(frozen=True)
class RecoverReport:
    kept_messages: int
    had_footer: bool
    stopped_because: str


def recover_recording(src: str | Path, dst: str | Path) -> RecoverReport:
    """Copy every intact record of ``src`` into a new, finished MCAP file ``dst``.

    Reading stops at the first torn or CRC-failing record (a torn last chunk is
    dropped whole). ``dst`` must not exist and must not be ``src``.
    """
    src_path, dst_path = Path(src), Path(dst)
    if dst_path.exists():
        raise RecordingError(f"{dst}: already exists; recover never overwrites a file")
    if src_path.resolve() == dst_path.resolve():
        raise RecordingError(f"{dst}: is the input; recover never writes over its input")
    rec = Recording(src_path)
    collector = _Collector(rec)
    stopped = "complete"
    with _open(src) as stream:
        try:
            for record in _records(stream):
                collector.add(record)
        except EndOfFile:
            stopped = "end of data (no footer)"
        except _PARSE_ERRORS as exc:
            stopped = f"damaged record: {_one_line(exc)}"
            if not rec.schemas and not rec.channels:
                raise RecordingError(f"{src}: corrupt or not MCAP: {_one_line(exc)}") from exc
    if not rec.schemas and not rec.channels and not rec.messages:
        raise RecordingError(f"{src}: nothing recoverable ({stopped})")
    _write_recovered(rec, dst_path, stopped)
    return RecoverReport(len(rec.messages), rec.has_footer, stopped)


def _write_recovered(rec: Recording, dst: Path, stopped: str) -> None:
    tmp = dst.with_name(dst.name + ".partial")
    try:
        with open(tmp, "xb") as out:
            write_recording(rec, out, extra_metadata={RECOVERED_METADATA: {
                "source": rec.path.name, "kept_messages": str(len(rec.messages)),
                "stopped_because": stopped}})
        if dst.exists():
            raise RecordingError(f"{dst}: appeared while recovering; not overwriting")
        os.link(tmp, dst)  # fails rather than replace an existing file
    except FileExistsError as exc:
        raise RecordingError(f"{exc.filename}: already exists; not overwriting") from exc
    except OSError as exc:  # no such directory, no permission, disk full, ...
        raise RecordingError(f"{dst}: cannot write: {exc.strerror or exc}") from exc
    finally:
        if tmp.exists():
            tmp.unlink()


def write_recording(rec: Recording, out: Any,
                    extra_metadata: dict[str, dict[str, str]] | None = None) -> None:
    """Write ``rec`` as a new finished MCAP (zstd chunks, CRCs) to the open stream ``out``."""
    writer = Writer(out, compression=CompressionType.ZSTD, enable_data_crcs=True)
    writer.start(profile="", library="capsule-actors recover")
    schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data)
                  for sid, s in sorted(rec.schemas.items())}
    channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding,
                                                schema_ids[c.schema_id], dict(c.metadata))
                   for cid, c in sorted(rec.channels.items())}
    for name, data in rec.metadata_records or rec.metadata.items():
        writer.add_metadata(name, data)
    for name, data in (extra_metadata or {}).items():
        writer.add_metadata(name, data)
    for msg in rec.messages:
        writer.add_message(channel_ids[msg.channel_id], msg.log_time_ns, msg.data,
                           msg.publish_time_ns, msg.sequence)
    writer.finish()


def _one_line(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return " ".join(text.split())[:200]
