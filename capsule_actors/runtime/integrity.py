"""Tamper evidence: check every channel's hash chain against the recorded checkpoints.

The writer chains each channel's messages (``_writer.chain_step``, rooted in the
channel's Channel and Schema records by ``_writer.channel_root``), and the
metadata records (``_writer.metadata_step``); every chunk ends with a
:class:`~capsule_actors.runtime.records.ChainCheckpoint` on ``_rt/chain``, and
the ``capsule_actors.chain_end`` metadata record holds every head. This module
recomputes the chains from the file and names the first message that does not
match. What that proves, and what it cannot, is in docs/runtime.md ("What a
recording proves").
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass

from capsule_actors.errors import DecodeError, VerificationFailed
from capsule_actors.runtime._writer import (
    CHAIN_END_METADATA,
    CHAIN_TOPIC,
    CHAIN_VERSION,
    DIGEST_BYTES,
    chain_step,
    channel_root,
    metadata_root,
    metadata_step,
)
from capsule_actors.runtime.codec import decode
from capsule_actors.runtime.reading import RECOVERED_METADATA, RecordedMessage, Recording
from capsule_actors.runtime.records import ChainCheckpoint

# Metadata records outside the metadata chain: the end record itself, and the note
# `recover` adds to a salvaged file.
UNCHAINED_METADATA = (CHAIN_END_METADATA, RECOVERED_METADATA)


@dataclass(frozen=True)
class ChainReport:
    """How much of a recording its hash chains cover."""

    has_chain: bool
    messages: int
    covered: int  # messages a checkpoint or the end record vouches for
    covered_to_ns: int  # every message up to this log time is covered
    complete: bool  # the end record matched: every message and metadata record covered

    def describe(self) -> str:
        if not self.has_chain:
            return ("no hash chain (recorded before tamper evidence): inputs and "
                    "unconsumed messages are not verified")
        if self.complete:
            return f"hash chains intact: all {self.messages} messages and the metadata covered"
        return (f"hash chains intact up to log time {self.covered_to_ns} ns: {self.covered} of "
                f"{self.messages} messages covered; no end record (crashed or salvaged run), "
                f"the {self.messages - self.covered} after the last checkpoint are not covered")


class _Tampered(VerificationFailed):
    pass


def _fail(msg: RecordedMessage | None, what: str) -> _Tampered:
    if msg is None:
        return _Tampered(f"not what was recorded: {what}")
    return _Tampered(f"not what was recorded: channel {msg.topic!r} sequence {msg.sequence} at "
                     f"log time {msg.log_time_ns} ns: {what}")


def check_chain(rec: Recording) -> ChainReport:
    """Recompute every chain of ``rec`` and compare with its checkpoints and end record.

    Raises
    ------
    VerificationFailed
        A message, channel, schema or metadata record was edited, dropped,
        inserted or reordered; the message names the channel, sequence and log
        time of the first message that does not match.
    """
    chain_ids = [cid for cid, ch in rec.channels.items() if ch.topic == CHAIN_TOPIC]
    if not chain_ids:
        return ChainReport(False, len(rec.messages), 0, 0, False)
    by_channel: dict[int, list[RecordedMessage]] = defaultdict(list)
    for msg in rec.messages:
        by_channel[msg.channel_id].append(msg)
    _check_order(by_channel)
    values = {cid: _chain_values(rec, cid, by_channel[cid]) for cid in rec.channels}
    meta_values = _metadata_values(rec)
    covered, covered_to_ns = _check_checkpoints(rec, chain_ids[0], by_channel, values,
                                                meta_values)
    end = rec.metadata.get(CHAIN_END_METADATA)
    if end is None:
        if RECOVERED_METADATA not in rec.metadata:
            raise _fail(None, f"the end record {CHAIN_END_METADATA!r} is missing from a "
                              "finished file")
        return ChainReport(True, len(rec.messages), sum(covered.values()), covered_to_ns, False)
    _check_end(rec, end, by_channel, values, meta_values)
    return ChainReport(True, len(rec.messages), len(rec.messages),
                       max((m.log_time_ns for m in rec.messages), default=0), True)


def _check_order(by_channel: dict[int, list[RecordedMessage]]) -> None:
    """Each channel numbers its messages 0, 1, 2, ... in non-decreasing log time."""
    for msgs in by_channel.values():
        last_ns = -1
        for i, msg in enumerate(msgs):
            if msg.sequence != i:
                raise _fail(msg, f"found at position {i} of its channel: a message before it "
                                 "was dropped or inserted, or messages were reordered")
            if msg.log_time_ns < last_ns:
                raise _fail(msg, "log time goes back: messages were reordered or edited")
            last_ns = msg.log_time_ns


def _chain_values(rec: Recording, cid: int, msgs: list[RecordedMessage]) -> list[bytes]:
    """[h_0, h_1, ...]: the channel's root, then its chain after each message."""
    channel = rec.channels[cid]
    head = channel_root(channel, rec.schemas[channel.schema_id])
    out = [head]
    for msg in msgs:
        head = chain_step(head, msg.sequence, msg.log_time_ns, msg.publish_time_ns, msg.data)
        out.append(head)
    return out


def _metadata_values(rec: Recording) -> list[bytes]:
    head = metadata_root()
    out = [head]
    for name, data in rec.metadata_records:
        if name not in UNCHAINED_METADATA:
            head = metadata_step(head, name, data)
            out.append(head)
    return out


def _check_checkpoints(rec: Recording, chain_id: int,
                       by_channel: dict[int, list[RecordedMessage]],
                       values: dict[int, list[bytes]], meta_values: list[bytes]
                       ) -> tuple[dict[int, int], int]:
    """Compare each checkpoint's links; return messages covered per channel and up to when."""
    ids = {ch.topic: cid for cid, ch in rec.channels.items()}
    covered: dict[int, int] = dict.fromkeys(rec.channels, 0)
    covered_to_ns = 0
    for point_msg in by_channel[chain_id]:
        try:
            point = decode(ChainCheckpoint, point_msg.data)
        except DecodeError as exc:
            raise _fail(point_msg, f"checkpoint does not decode: {exc}") from exc
        assert isinstance(point, ChainCheckpoint)
        for link in point.links:
            cid = ids.get(link.topic)
            if cid is None:
                raise _fail(point_msg, f"checkpoint names channel {link.topic!r}, which the "
                                       "file does not have")
            _check_link(point_msg, link.first, link.digests, covered[cid], by_channel[cid],
                        values[cid], link.topic)
            covered[cid] = link.first + len(link.digests) // DIGEST_BYTES
        count = point.metadata_count
        if count >= len(meta_values) or meta_values[count] != point.metadata_head:
            raise _fail(point_msg, f"the first {count} metadata records are not the recorded "
                                   "ones (edited, dropped, inserted or reordered)")
        covered_to_ns = point_msg.log_time_ns
    return covered, covered_to_ns


def _check_link(point_msg: RecordedMessage, first: int, digests: bytes, covered: int,
                msgs: list[RecordedMessage], values: list[bytes], topic: str) -> None:
    if first != covered:
        raise _fail(point_msg, f"checkpoint for {topic!r} starts at message {first}, the "
                               f"previous one ended at {covered}: a checkpoint was dropped")
    n = len(digests) // DIGEST_BYTES
    for j in range(n):
        index = first + j
        if index >= len(msgs):
            raise _fail(msgs[-1] if msgs else point_msg,
                        f"channel {topic!r} ends at {len(msgs)} messages, its checkpoint "
                        f"covers {index + 1}: messages were dropped")
        want = digests[j * DIGEST_BYTES:(j + 1) * DIGEST_BYTES]
        if values[index + 1][:DIGEST_BYTES] != want:
            raise _fail(msgs[index], "its hash chain does not match the checkpoint: this "
                                     "message (or its channel or schema record) was edited")


def _check_end(rec: Recording, end: dict[str, str],
               by_channel: dict[int, list[RecordedMessage]],
               values: dict[int, list[bytes]], meta_values: list[bytes]) -> None:
    """Every channel's count and head, and the metadata chain's, as the end record says."""
    if end.get("version") != CHAIN_VERSION:
        raise _fail(None, f"end record version {end.get('version')!r}, expected "
                          f"{CHAIN_VERSION!r}")
    try:
        heads = json.loads(end["channels"])
        meta_count, meta_head = json.loads(end["metadata"])
    except (KeyError, ValueError, TypeError) as exc:
        raise _fail(None, f"end record does not parse: {exc}") from exc
    topics = {ch.topic: cid for cid, ch in rec.channels.items()}
    if not isinstance(heads, dict) or set(heads) != set(topics):
        raise _fail(None, "the end record's channels are not the file's (a channel was "
                          "added or removed)")
    for topic, cid in topics.items():
        count, head = heads[topic]
        msgs = by_channel[cid]
        if count != len(msgs):
            last = msgs[-1] if msgs else None
            raise _fail(last, f"channel {topic!r} has {len(msgs)} messages, the end record "
                              f"says {count}: messages were dropped or added at its end")
        if values[cid][-1].hex() != head:
            raise _fail(msgs[-1] if msgs else None,
                        f"channel {topic!r}: the chain head does not match the end record")
    if meta_count != len(meta_values) - 1 or meta_values[-1].hex() != meta_head:
        raise _fail(None, "the metadata records are not the recorded ones")
