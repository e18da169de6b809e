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

import hashlib
import json
import os
import signal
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
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
# --- packed payloads (see pack_span / unpack_payload) -----------------------------
# A channel whose metadata names PACKING_KEY has payloads whose large bytes field
# (a V-scan's uint8 voxels, 64 % zeros) is stored as a bitmap of its non-zero bytes
# plus those bytes: zstd's Huffman literals cannot code a byte in under 1 bit, this
# gets the zeros down to their entropy (measured: 2.9 instead of 3.6 bits a voxel).
PACKING_KEY = "capsule_actors.packing"
PACKING_NONZERO = "bytes-nonzero-bitmap-v1"
# The message_encoding of such a channel (docs/runtime.md has the decoder): a payload
# starting with PACK_MAGIC is packed, any other is plain MessagePack. Files written
# before this said "msgpack" there.
PACKED_MESSAGE_ENCODING = "x-capsule-nzpack-v1"
# 0xc1 is never used by MessagePack, so a packed payload cannot be a plain message
# (and a plain one, e.g. copied by recover, passes through unpack_payload as is).
PACK_MAGIC = b"\xc1CAPK1"
_PACK_HEADER = struct.Struct("<IQI")  # bytes before the packed span, its length, bytes after
MIN_PACK_BYTES = 64 * 1024  # smaller tails are not worth it
FRAME = struct.Struct("<BIQ")  # kind, meta length, data length
K_START, K_SCHEMA, K_CHANNEL, K_METADATA, K_MESSAGES, K_FLUSH, K_FINISH = range(1, 8)
ACK = struct.Struct("<Q")  # a FLUSH token, written back once its chunk is in the file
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
    """Chunked MCAP writer fed with ready-made Message records.

    Per message it does the work kept off the control loop: the channel's hash
    chain (:func:`chain_step`), the chunk's MessageIndex entry, and packing of
    bulk fields. Every chunk ends with a checkpoint message on
    :data:`CHAIN_TOPIC` (each channel's chain values since the previous one);
    :meth:`finish` writes every head in the :data:`CHAIN_END_METADATA` record.
    """

    def __init__(self, stream: BinaryIO) -> None:
        self.out = _File(stream)
        self.compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        self.chunk = bytearray()
        self.chunk_start_ns = 0
        self.chunk_end_ns = 0
        self.chunk_messages = 0
        self.schemas: dict[int, Schema] = {}
        self.channels: list[Channel] = []
        self.chunk_indexes: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.counts: dict[int, int] = defaultdict(int)
        self.message_count = 0
        self.start_ns = 0
        self.end_ns = 0
        self.heads: dict[int, bytes] = {}
        self.topics: dict[int, str] = {}
        self.links: dict[int, list] = {}  # channel -> [first index, bytearray of digests]
        self.index: dict[int, list[tuple[int, int]]] = defaultdict(list)  # this chunk's
        self.packed: dict[int, str] = {}  # channel id -> bytes field packed
        self.chain_channel = 0
        self.meta_head = metadata_root()
        self.meta_count = 0

    def start(self, library: str) -> None:
        self.out.write(MAGIC)
        self._record(Header(profile="", library=library))

    def _record(self, record: object) -> None:
        builder = RecordBuilder()
        record.write(builder)  # type: ignore[attr-defined]
        self.out.write(builder.end())

    def add_schema(self, schema: Schema) -> None:
        self.schemas[schema.id] = schema
        self._record(schema)

    def add_channel(self, channel: Channel) -> None:
        schema = self.schemas[channel.schema_id]
        self.channels.append(channel)
        self.topics[channel.id] = channel.topic
        self.heads[channel.id] = channel_root(channel, schema)
        if channel.topic == CHAIN_TOPIC:
            self.chain_channel = channel.id
        packing = channel.metadata.get(PACKING_KEY, "")
        if packing.startswith(PACKING_NONZERO + ":"):
            self.packed[channel.id] = packing.partition(":")[2]
        self._record(channel)

    def add_metadata(self, name: str, data: dict[str, str], chained: bool = True) -> None:
        self.close_chunk()
        if chained:
            self.meta_head = metadata_step(self.meta_head, name, data)
            self.meta_count += 1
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
        if self.message_count == 0:
            self.start_ns = meta["start"]
        self.end_ns = max(self.end_ns, meta["end"])
        repack = bool(self.packed) and any(int(c) in self.packed for c in meta["counts"])
        n = self._chain_records(records, repack)
        self.chunk_messages += n
        self.message_count += n
        if len(self.chunk) >= CHUNK_LIMIT_BYTES:
            self.close_chunk()

    def _chain_records(self, records: bytes, repack: bool) -> int:
        """Chain, index (and pack) each record of a batch into the chunk; count them."""
        view = memoryview(records)
        base = len(self.chunk)
        if not repack:
            self.chunk += records
        heads, counts, links, index = self.heads, self.counts, self.links, self.index
        at, n = 0, 0
        while at < len(records):
            _op, length, cid, seq, log_ns, pub_ns = _RECORD_HEADER.unpack_from(records, at)
            end = at + 9 + length
            data = view[at + _RECORD_HEADER.size:end]
            head = chain_step(heads[cid], seq, log_ns, pub_ns, data)
            heads[cid] = head
            link = links.get(cid)
            if link is None:
                link = links[cid] = [counts[cid], bytearray()]
            link[1] += head[:DIGEST_BYTES]
            counts[cid] += 1
            if repack:
                index[cid].append((log_ns, len(self.chunk)))
                field = self.packed.get(cid)
                payload = data if field is None else _pack_message(bytes(data), field)
                self.chunk += _RECORD_HEADER.pack(_op, length - len(data) + len(payload), cid,
                                                  seq, log_ns, pub_ns)
                self.chunk += payload
            else:
                index[cid].append((log_ns, base + at))
            at = end
            n += 1
        assert at == len(records), (at, len(records))
        return n

    def _checkpoint(self) -> None:
        """Append this chunk's checkpoint on the chain channel (chained like any message)."""
        cid = self.chain_channel
        if not cid:
            return  # a stream without the chain channel (old recorder): no checkpoints
        links = [{"topic": self.topics[c], "first": first, "digests": bytes(digests)}
                 for c, (first, digests) in sorted(self.links.items())]
        seq = self.counts[cid]
        # Field order of records.ChainCheckpoint (msgspec puts kw_only base fields last).
        payload = _ENCODER.encode({"seq": seq, "links": links, "metadata_count": self.meta_count,
                                   "metadata_head": self.meta_head,
                                   "stamp_ns": self.chunk_end_ns})
        self.links = {}
        header = _RECORD_HEADER.pack(0x05, _MESSAGE_FIXED + len(payload), cid, seq,
                                     self.chunk_end_ns, self.chunk_end_ns)
        self._chain_records(header + payload, repack=False)
        self.chunk_messages += 1
        self.message_count += 1

    def close_chunk(self) -> None:
        if self.chunk_messages == 0:
            return
        self._checkpoint()
        data = bytes(self.chunk)
        compressed = self.compressor.compress(data)
        chunk = Chunk(compression="zstd", data=compressed,
                      message_start_time=self.chunk_start_ns,
                      message_end_time=self.chunk_end_ns,
                      uncompressed_crc=zlib.crc32(data), uncompressed_size=len(data))
        builder = RecordBuilder()
        chunk.write(builder)
        raw = builder.end()
        chunk_offset = self.out.offset
        self.out.write(raw)
        offsets: dict[int, int] = {}
        index_start = self.out.offset
        for cid, entries in sorted(self.index.items()):
            offsets[cid] = self.out.offset
            self._record(MessageIndex(channel_id=cid, records=sorted(entries)))
        self.chunk_indexes.append(ChunkIndex(
            message_start_time=self.chunk_start_ns, message_end_time=self.chunk_end_ns,
            chunk_start_offset=chunk_offset, chunk_length=len(raw),
            message_index_offsets=offsets, message_index_length=self.out.offset - index_start,
            compression="zstd", compressed_size=len(compressed), uncompressed_size=len(data)))
        self.chunk = bytearray()
        self.index = defaultdict(list)
        self.chunk_messages = 0
        self.chunk_end_ns = 0
        self.out.stream.flush()

    def finish(self) -> None:
        """Close the chunk; write the chain heads, DataEnd, the summary and the footer."""
        self.close_chunk()
        if self.chain_channel:
            heads = {self.topics[c]: [self.counts[c], self.heads[c].hex()]
                     for c in sorted(self.topics)}
            self.add_metadata(CHAIN_END_METADATA, {
                "version": CHAIN_VERSION, "channels": json.dumps(heads, sort_keys=True),
                "metadata": json.dumps([self.meta_count, self.meta_head.hex()])},
                chained=False)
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
            channel_message_counts={c: n for c, n in self.counts.items() if n})
        group(Opcode.SCHEMA, list(self.schemas.values()))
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


# --- the hash chain (see docs/runtime.md, "What a recording proves") ----------------
CHAIN_TOPIC = "_rt/chain"
CHAIN_END_METADATA = "capsule_actors.chain_end"
CHAIN_VERSION = "1"
DIGEST_BYTES = 8  # a checkpoint keeps this much of each message's chain value
_CHAIN_DOMAIN = b"capsule-actors/chain/v1\x00"
_CHAIN_TAIL = struct.Struct("<IQQQ")  # sequence, log time, publish time, payload length
_MESSAGE_FIXED = 2 + 4 + 8 + 8


def _field(data: bytes | str) -> bytes:
    raw = data.encode() if isinstance(data, str) else data
    return struct.pack("<Q", len(raw)) + raw


def channel_root(channel: Channel, schema: Schema) -> bytes:
    """h_0 of a channel: SHA-256 over its Channel record's fields and its Schema's."""
    parts = (channel.topic, channel.message_encoding,
             json.dumps(dict(channel.metadata), sort_keys=True),
             schema.name, schema.encoding, schema.data)
    return hashlib.sha256(_CHAIN_DOMAIN + b"channel" + b"".join(map(_field, parts))).digest()


def chain_step(head: bytes, seq: int, log_ns: int, pub_ns: int, data: bytes | memoryview) -> bytes:
    """h_i = SHA-256(h_{i-1} || sequence || log time || publish time || length || payload)."""
    h = hashlib.sha256(head)
    h.update(_CHAIN_TAIL.pack(seq, log_ns, pub_ns, len(data)))
    h.update(data)
    return h.digest()


def metadata_root() -> bytes:
    return hashlib.sha256(_CHAIN_DOMAIN + b"metadata").digest()


def metadata_step(head: bytes, name: str, data: dict[str, str]) -> bytes:
    """The metadata chain: SHA-256(previous || name || its key/values as sorted JSON)."""
    return hashlib.sha256(head + _field(name)
                          + _field(json.dumps(dict(data), sort_keys=True))).digest()


def pack_span(data: bytes, start: int, length: int) -> bytes | None:
    """``data`` with ``data[start:start + length]`` as (non-zero bitmap, non-zero bytes).

    Returns None when that would not be smaller. Exactly inverted by
    :func:`unpack_payload`.
    """
    import numpy as np

    assert start >= 0 and length >= 0 and start + length <= len(data), (start, length)
    span = np.frombuffer(data, dtype=np.uint8, count=length, offset=start)
    nonzero = span != 0
    values = span[nonzero]
    suffix = data[start + length:]
    packed_len = (len(PACK_MAGIC) + _PACK_HEADER.size + start + len(suffix) + (length + 7) // 8
                  + values.size)
    if packed_len >= len(data):
        return None
    return b"".join((PACK_MAGIC, _PACK_HEADER.pack(start, length, len(suffix)), data[:start],
                     suffix, np.packbits(nonzero).tobytes(), values.tobytes()))


class PackingError(ValueError):
    """A packed payload that does not unpack (a corrupt file)."""


def unpack_payload(data: bytes) -> bytes:
    """The original payload of a :func:`pack_span` result; other payloads unchanged."""
    if not data.startswith(PACK_MAGIC):
        return data
    import numpy as np

    at = len(PACK_MAGIC)
    if len(data) < at + _PACK_HEADER.size:
        raise PackingError("packed payload: truncated header")
    head_len, span_len, suffix_len = _PACK_HEADER.unpack_from(data, at)
    at += _PACK_HEADER.size
    bitmap_len = (span_len + 7) // 8
    if len(data) < at + head_len + suffix_len + bitmap_len:
        raise PackingError(f"packed payload: {len(data)} bytes, its header says more")
    head = data[at:at + head_len]
    suffix = data[at + head_len:at + head_len + suffix_len]
    at += head_len + suffix_len
    bitmap = np.frombuffer(data, dtype=np.uint8, count=bitmap_len, offset=at)
    nonzero = np.unpackbits(bitmap, count=span_len).view(bool)
    values = np.frombuffer(data, dtype=np.uint8, offset=at + bitmap_len)
    count = int(np.count_nonzero(nonzero))
    if values.size != count:
        raise PackingError(f"packed payload: {values.size} values for {count} non-zero bytes")
    span = np.zeros(span_len, dtype=np.uint8)
    span[nonzero] = values
    return b"".join((head, span.tobytes(), suffix))


def bytes_field_span(data: bytes, field: str) -> tuple[int, int] | None:
    """(offset, length) of the bytes value of ``field`` in the MessagePack map ``data``.

    Walks the map's entries as raw spans (no copy of the values); None when
    ``data`` is not a map or ``field`` is not a ``bin`` value in it.
    """
    try:
        entries = _RAW_MAP.decode(data)
    except msgspec.DecodeError:
        return None
    n = len(entries)
    at = 1 if n < 16 else 3 if n < 65536 else 5  # fixmap / map16 / map32 header
    for key, raw in entries.items():
        at += len(_ENCODER.encode(key))
        size = len(raw)
        if key == field:
            kind = data[at] if at < len(data) else -1
            header = {0xC4: 2, 0xC5: 3, 0xC6: 5}.get(kind)
            if header is None or size < header:
                return None
            start, length = at + header, size - header
            if memoryview(data)[at:at + size] != memoryview(raw):
                return None  # the walk went wrong: leave the message as it is
            return start, length
        at += size
    return None


_RAW_MAP = msgspec.msgpack.Decoder(dict[str, msgspec.Raw])
_ENCODER = msgspec.msgpack.Encoder()


def _pack_message(data: bytes, field: str) -> bytes:
    """Pack the bytes ``field`` of ``data`` (a MessagePack map) when that is worth it."""
    if len(data) < MIN_PACK_BYTES:
        return data
    span = bytes_field_span(data, field)
    if span is None or span[1] < MIN_PACK_BYTES:
        return data
    packed = pack_span(data, *span)
    return data if packed is None else packed


_RECORD_HEADER = struct.Struct("<BQHIQQ")  # as the recorder packs each Message record


def pack_records(records: bytes, fields: dict[int, str]) -> bytes:
    """Re-frame a batch of Message records, packing those on the channels in ``fields``."""
    out = bytearray()
    at = 0
    view = memoryview(records)
    while at < len(records):
        opcode, length, channel_id, seq, log_ns, pub_ns = _RECORD_HEADER.unpack_from(records, at)
        start = at + _RECORD_HEADER.size
        end = at + 1 + 8 + length
        field = fields.get(channel_id)
        if field is None:
            out += view[at:end]
        else:
            data = _pack_message(bytes(view[start:end]), field)
            out += _RECORD_HEADER.pack(opcode, length - (end - start) + len(data), channel_id,
                                       seq, log_ns, pub_ns)
            out += data
        at = end
    assert at == len(records), (at, len(records))
    return bytes(out)


def _read_exact(stream: BinaryIO, n: int) -> bytes | None:
    data = stream.read(n) if n else b""
    if data is None or len(data) < n:
        return None
    return data


def serve(inp: BinaryIO, out: BinaryIO, ack_fd: int | None = None) -> int:
    """Apply frames from ``inp`` until FINISH or EOF; always finish the file.

    With ``ack_fd``, each FLUSH's token is written back (8 bytes) once its chunk
    is in the file: the recorder bounds what a crash can lose by those acks.
    """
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
            if ack_fd is not None and meta:
                try:
                    os.write(ack_fd, ACK.pack(meta["token"]))
                except OSError:  # the parent is gone: keep writing, finish the file
                    ack_fd = None
        elif kind == K_FINISH:
            break
        else:
            raise AssertionError(f"unknown frame kind {kind}")
    if started:
        writer.finish()
    return 0


def main(argv: list[str]) -> int:
    usage = "usage: python -P _writer.py OUT.mcap [--nice N] [--ack-fd FD]"
    # The recorder starts us with these blocked; ignoring them too means a stray
    # SIGINT to the process group never tears the file (the parent finishes it).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    assert len(argv) % 2 == 1, usage
    options = dict(zip(argv[1::2], argv[2::2], strict=True))
    assert set(options) <= {"--nice", "--ack-fd"}, usage
    if "--nice" in options:
        os.nice(int(options["--nice"]))  # live runs: the control loop gets the CPU first
    ack_fd = int(options["--ack-fd"]) if "--ack-fd" in options else None
    with open(argv[0], "xb") as out:
        return serve(sys.stdin.buffer, out, ack_fd)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
