"""Runtime-internal messages: timer ticks and the records replay relies on.

All derive from :class:`~capsule_actors.messages.Message` and are recorded on
channels whose topics start with ``_rt/``.
"""

from __future__ import annotations

from typing import ClassVar

import msgspec

from capsule_actors.messages import Message

RUNTIME_TOPIC_PREFIX = "_rt/"
CONSUMED_TOPIC_PREFIX = "_rt/consumed/"  # + actor name; one channel per actor
DROP_TOPIC = "_rt/drops"
SUPERVISION_TOPIC = "_rt/supervision"
CHAIN_TOPIC = "_rt/chain"  # hash-chain checkpoints, one per chunk (written by the writer)


class Tick(Message, frozen=True):
    """A timer firing; ``stamp_ns`` is the scheduled time, ``seq`` counts from 0."""

    schema_id: ClassVar[str] = "capsule_actors.runtime.records.Tick"

    seq: int
    period_ns: int


class Consumed(Message, frozen=True):
    """An actor took one message out of its inbox and ran its handler on it.

    ``stamp_ns`` is the ``now_ns`` the handler saw; ``seq`` is the actor's
    consumption counter (from 0); (``topic``, ``topic_seq``) identify the
    message (its MCAP channel topic and sequence).
    """

    schema_id: ClassVar[str] = "capsule_actors.runtime.records.Consumed"

    seq: int
    topic: str
    topic_seq: int


class Drop(Message, frozen=True):
    """A message that did not reach a subscriber's inbox because it was full.

    ``policy`` is the edge's overflow policy; ``dropped_total`` counts drops on
    this (topic, subscriber) edge including this one.
    """

    schema_id: ClassVar[str] = "capsule_actors.runtime.records.Drop"

    topic: str
    topic_seq: int
    subscriber: str
    policy: str
    dropped_total: int


class SupervisionEvent(Message, frozen=True):
    """An actor's handler raised; ``action`` is "restart" or "escalate".

    ``consumed_seq`` is the consumption whose handler raised; ``attempt`` is the
    restart number (1-based) or the failure count on escalation.
    """

    schema_id: ClassVar[str] = "capsule_actors.runtime.records.SupervisionEvent"

    actor: str
    action: str
    consumed_seq: int
    attempt: int
    backoff_s: float
    error: str


class ChainLink(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One channel's part of a :class:`ChainCheckpoint`.

    ``first`` is the channel index (0-based, in file order) of the first message
    this link covers; ``digests`` holds the first 8 bytes of the chain value
    after each covered message, in order (the last is the channel's head, cut
    to 64 bits; the end record has the full heads).
    """

    topic: str
    first: int
    digests: bytes


class ChainCheckpoint(Message, frozen=True):
    """Written by the recorder's writer at the end of every chunk, on ``_rt/chain``.

    ``stamp_ns`` is the chunk's last log time; ``seq`` counts checkpoints from 0;
    ``links`` cover every channel's messages since the previous checkpoint (this
    channel's own previous checkpoint included); ``metadata_count`` and
    ``metadata_head`` state the metadata chain so far. See docs/runtime.md.
    """

    schema_id: ClassVar[str] = "capsule_actors.runtime.records.ChainCheckpoint"

    seq: int
    links: list[ChainLink]
    metadata_count: int
    metadata_head: bytes
