"""The recorder's writer process: ``python -P .../runtime/_writer.py OUT.mcap``.

It reads frames from stdin (see :mod:`capsule_actors.runtime.recorder`),
builds zstd-compressed MCAP chunks with CRCs from pre-encoded Message records,
and writes the file. Keeping this in its own process leaves the control loop's
interpreter free (DESIGN.md: a writer thread cost 0.63 of throughput).

A FLUSH frame closes the open chunk and flushes the file, so when the parent
dies only what it had not yet sent is lost; on EOF without FINISH the file is
still finished properly. If this process is killed the file lacks its
summary and footer: ``capsule-actors recover`` salvages every complete chunk.
"""

from __future__ import annotations

import struct
import sys
import zlib
from collections import defaultdict
from typing import BinaryIO

import msgspec
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
FRAME = struct.Struct("<BIQ")  # kind, meta length, data length
K_START, K_SCHEMA, K_CHANNEL, K_METADATA, K_MESSAGES, K_FLUSH, K_FINISH = range(1, 8)
CHUNK_LIMIT_BYTES = 4 * 1024 * 1024  # close a chunk early when this large
MAX_FRAME_BYTES = 256 * 1024 * 1024
ZSTD_LEVEL = 3


class _File:
    """The output file, tracking offset and the data-section CRC."""

    def __init__(self, stream: BinaryIO) -> None:
        self.stream = stream
        self.offset = 0
        self.crc = 0

    def write(self, data: bytes) -> None:
        self.stream.write(data)
        self.crc = zlib.crc32(data, self.crc)
        self.offset += len(data)


class McapChunkWriter:
    """Chunked MCAP writer fed with ready-made Message records (no per-message work)."""

    def __init__(self, stream: BinaryIO) -> None:
        self.out = _File(stream)
        self.compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        self.chunk = bytearray()
        self.chunk_start_ns = 0
        self.chunk_end_ns = 0
        self.chunk_messages = 0
        self.schemas: list[Schema] = []
        self.channels: list[Channel] = []
        self.chunk_indexes: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.counts: dict[int, int] = defaultdict(int)
        self.message_count = 0
        self.start_ns = 0
        self.end_ns = 0

    def start(self, library: str) -> None:
        self.out.write(MAGIC)
        self._record(Header(profile="", library=library))

    def _record(self, record: object) -> None:
        builder = RecordBuilder()
        record.write(builder)  # type: ignore[attr-defined]
        self.out.write(builder.end())

    def add_schema(self, schema: Schema) -> None:
        self.schemas.append(schema)
        self._record(schema)

    def add_channel(self, channel: Channel) -> None:
        self.channels.append(channel)
        self._record(channel)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self.close_chunk()
        offset = self.out.offset
        builder = RecordBuilder()
        Metadata(name=name, metadata=data).write(builder)
        raw = builder.end()
        self.out.write(raw)
        self.metadata_indexes.append(MetadataIndex(offset=offset, length=len(raw), name=name))

    def add_messages(self, meta: dict, records: bytes) -> None:
        if not records:
            return
        if self.chunk_messages == 0:
            self.chunk_start_ns = meta["start"]
        self.chunk_end_ns = max(self.chunk_end_ns, meta["end"])
        self.chunk_messages += meta["n"]
        self.chunk += records
        if self.message_count == 0:
            self.start_ns = meta["start"]
        self.message_count += meta["n"]
        self.end_ns = max(self.end_ns, meta["end"])
        for channel_id, count in meta["counts"].items():
            self.counts[int(channel_id)] += count
        if len(self.chunk) >= CHUNK_LIMIT_BYTES:
            self.close_chunk()

    def close_chunk(self) -> None:
        if self.chunk_messages == 0:
            return
        data = bytes(self.chunk)
        compressed = self.compressor.compress(data)
        chunk = Chunk(compression="zstd", data=compressed,
                      message_start_time=self.chunk_start_ns,
                      message_end_time=self.chunk_end_ns,
                      uncompressed_crc=zlib.crc32(data), uncompressed_size=len(data))
        builder = RecordBuilder()
        chunk.write(builder)
        raw = builder.end()
        self.chunk_indexes.append(ChunkIndex(
            message_start_time=self.chunk_start_ns, message_end_time=self.chunk_end_ns,
            chunk_start_offset=self.out.offset, chunk_length=len(raw),
            message_index_offsets={}, message_index_length=0, compression="zstd",
            compressed_size=len(compressed), uncompressed_size=len(data)))
        self.out.write(raw)
        self.chunk = bytearray()
        self.chunk_messages = 0
        self.chunk_end_ns = 0
        self.out.stream.flush()

    def finish(self) -> None:
        """Close the chunk, write DataEnd, the summary section and the footer."""
        self.close_chunk()
        self._record(DataEnd(data_section_crc=self.out.crc))
        summary_start = self.out.offset
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list) -> None:
            start = summary.count
            for record in records:
                record.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=summary.count - start))

        stats = Statistics(
            message_count=self.message_count, schema_count=len(self.schemas),
            channel_count=len(self.channels), attachment_count=0,
            metadata_count=len(self.metadata_indexes), chunk_count=len(self.chunk_indexes),
            message_start_time=self.start_ns, message_end_time=self.end_ns,
            channel_message_counts=dict(self.counts))
        group(Opcode.SCHEMA, self.schemas)
        group(Opcode.CHANNEL, self.channels)
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self.chunk_indexes)
        group(Opcode.METADATA_INDEX, self.metadata_indexes)
        summary_offset_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        data = summary.end()
        crc = zlib.crc32(data)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start,
                                     summary_offset_start), crc)
        self.out.write(data)
        self._record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                            summary_crc=crc))
        self.out.write(MAGIC)
        self.out.stream.flush()


def _read_exact(stream: BinaryIO, n: int) -> bytes | None:
    data = stream.read(n) if n else b""
    if data is None or len(data) < n:
        return None
    return data


def serve(inp: BinaryIO, out: BinaryIO) -> int:
    """Apply frames from ``inp`` until FINISH or EOF; always finish the file."""
    writer = McapChunkWriter(out)
    decoder = msgspec.msgpack.Decoder()
    started = False
    while True:
        header = _read_exact(inp, FRAME.size)
        if header is None:
            break  # parent gone: finish what we have
        kind, meta_len, data_len = FRAME.unpack(header)
        assert meta_len + data_len <= MAX_FRAME_BYTES, (meta_len, data_len)
        meta_raw = _read_exact(inp, meta_len)
        data = _read_exact(inp, data_len)
        if meta_raw is None or data is None:
            break
        meta = decoder.decode(meta_raw) if meta_len else {}
        if kind == K_START:
            writer.start(meta["library"])
            started = True
        elif kind == K_SCHEMA:
            writer.add_schema(Schema(id=meta["id"], name=meta["name"],
                                     encoding=meta["encoding"], data=data))
        elif kind == K_CHANNEL:
            writer.add_channel(Channel(id=meta["id"], topic=meta["topic"],
                                       message_encoding=meta["message_encoding"],
                                       schema_id=meta["schema_id"], metadata=meta["metadata"]))
        elif kind == K_METADATA:
            writer.add_metadata(meta["name"], meta["data"])
        elif kind == K_MESSAGES:
            writer.add_messages(meta, data)
        elif kind == K_FLUSH:
            writer.close_chunk()
        elif kind == K_FINISH:
            break
        else:
            raise AssertionError(f"unknown frame kind {kind}")
    if started:
        writer.finish()
    return 0


def main(argv: list[str]) -> int:
    assert len(argv) == 1, "usage: python -P _writer.py OUT.mcap"
    with open(argv[0], "xb") as out:
        return serve(sys.stdin.buffer, out)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
