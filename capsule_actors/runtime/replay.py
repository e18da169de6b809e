"""Exact replay: re-run every recorded actor on its recorded inbox, compare bytes.

For each actor in the recording's graph metadata: build a fresh instance from
the recorded factory and config, feed it the messages its ``_rt/consumed/<actor>``
records name (bytes looked up by topic and sequence, decoded and validated)
with the recorded ``now_ns``, rebuild it where ``_rt/supervision`` recorded a
restart, and compare every output (topic, then MessagePack bytes) with the
outputs the actor recorded, in order. The divergence with the earliest log
time is reported. A file salvaged by ``recover`` is compared up to its end.
"""

from __future__ import annotations

import heapq
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from capsule_actors.errors import DecodeError, RecordingError, VerificationFailed
from capsule_actors.messages import Message
from capsule_actors.runtime import integrity
from capsule_actors.runtime.codec import decode, encode, type_from_schema_name
from capsule_actors.runtime.graph import Actor, RecordableFactory, resolve_recorded_factory
from capsule_actors.runtime.integrity import ChainReport
from capsule_actors.runtime.kernel import _Topic, collect_outputs
from capsule_actors.runtime.reading import (
    RECOVERED_METADATA,
    RecordedMessage,
    Recording,
    read_recording,
)
from capsule_actors.runtime.records import (
    CONSUMED_TOPIC_PREFIX,
    SUPERVISION_TOPIC,
    Consumed,
    SupervisionEvent,
)


@dataclass(frozen=True)
class Divergence:
    actor: str
    topic: str
    sequence: int
    log_time_ns: int
    consumed_seq: int
    detail: str

    def describe(self) -> str:
        return (f"divergence on channel {self.topic!r} sequence {self.sequence} "
                f"at log time {self.log_time_ns} ns (actor {self.actor!r}, "
                f"consumption {self.consumed_seq}): {self.detail}")


@dataclass
class ReplayReport:
    """Per actor: consumptions replayed, outputs compared, restarts re-enacted."""

    consumed: dict[str, int] = field(default_factory=dict)
    outputs_compared: dict[str, int] = field(default_factory=dict)
    restarts: dict[str, int] = field(default_factory=dict)
    divergence: Divergence | None = None
    chain: ChainReport | None = None  # with check_chain: what the hash chains cover

    @property
    def ok(self) -> bool:
        return self.divergence is None


class _ActorReplay:
    """One actor's replay state; :meth:`step` replays one consumption."""

    def __init__(self, name: str, spec: dict[str, Any], outputs: list[RecordedMessage],
                 failures: dict[int, SupervisionEvent],
                 out_types: dict[str, type[Message]], recovered: bool,
                 factory: RecordableFactory, config: dict[str, Any]) -> None:
        self.recovered = recovered
        self.out_topics = {t: _Topic(t, m, name) for t, m in out_types.items()}
        self.name = name
        self.factory = factory.factory
        self.config = config
        self.instance = self.factory(**self.config)
        self.outputs = outputs
        self.next_output = 0
        self.failures = failures
        self.restarts = 0
        self.consumed = 0
        self.divergence: Divergence | None = None

    def step(self, c: Consumed, msg: Message, log_time_ns: int) -> None:
        assert self.divergence is None
        self.consumed += 1
        try:
            produced = collect_outputs(self.name, self.instance, self.out_topics, msg, c.stamp_ns)
        except Exception as exc:  # an actor failure is data here: compare with the record
            if c.seq in self.failures:
                self.restarts += 1
                self.instance = self.factory(**self.config)
                return
            self._diverge(SUPERVISION_TOPIC, 0, log_time_ns, c.seq,
                          f"handler raised {type(exc).__name__}: {exc}; recording has no failure")
            return
        if c.seq in self.failures:
            self._diverge(SUPERVISION_TOPIC, 0, log_time_ns, c.seq,
                          "recording has a handler failure here; replay did not fail")
            return
        for out_topic, out in produced:
            topic = out_topic.name
            data = encode(out)
            if self.next_output >= len(self.outputs):
                if self.recovered:
                    return  # the salvaged file ends inside this actor's last outputs
                next_seq = 1 + max((m.sequence for m in self.outputs if m.topic == topic),
                                   default=-1)
                self._diverge(topic, next_seq, log_time_ns, c.seq,
                              "replay produced an output the recording does not have "
                              "(log time is the consumption's)")
                return
            want = self.outputs[self.next_output]
            self.next_output += 1
            if want.topic != topic:
                self._diverge(want.topic, want.sequence, want.log_time_ns, c.seq,
                              f"replay published on {topic!r} instead")
                return
            if want.data != data:
                at = next((i for i, (a, b) in enumerate(zip(want.data, data, strict=False))
                           if a != b), min(len(want.data), len(data)))
                self._diverge(want.topic, want.sequence, want.log_time_ns, c.seq,
                              f"bytes differ at offset {at} ({len(want.data)} recorded, "
                              f"{len(data)} replayed)")
                return

    def finish(self) -> None:
        if self.divergence is None and self.next_output < len(self.outputs):
            want = self.outputs[self.next_output]
            self._diverge(want.topic, want.sequence, want.log_time_ns, self.consumed,
                          "recorded output was not produced by replay")

    def _diverge(self, topic: str, seq: int, log_time_ns: int, cseq: int, detail: str) -> None:
        self.divergence = Divergence(self.name, topic, seq, log_time_ns, cseq, detail)


def verify_recording(path: str | Path, *, speed: float | None = None,
                     sleep: Callable[[float], None] = time.sleep,
                     monotonic: Callable[[], float] = time.monotonic,
                     factories: Iterable[Callable[..., Actor]] = ()) -> ReplayReport:
    """Check the hash chains, replay and compare; :class:`VerificationFailed` on the first
    edited input (:func:`~capsule_actors.runtime.integrity.check_chain`) or divergence.

    ``speed`` paces the replay at ``speed`` x recorded time (None: as fast as
    possible). ``factories``: actor factories of the calling program that the
    recording may name besides the project's (:func:`resolve_recorded_factory`).
    Raises :class:`RecordingError`/:class:`DecodeError`/:class:`GraphError` on a bad file.
    """
    if speed is not None and not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed}")
    report = replay_recording(read_recording(path), speed=speed, sleep=sleep,
                              monotonic=monotonic, factories=factories, check_chain=True)
    if report.divergence is not None:
        raise VerificationFailed(report.divergence.describe())
    return report


def replay_recording(rec: Recording, *, speed: float | None = None,
                     sleep: Callable[[float], None] = time.sleep,
                     monotonic: Callable[[], float] = time.monotonic,
                     factories: Iterable[Callable[..., Actor]] = (),
                     check_chain: bool = False) -> ReplayReport:
    """Replay every actor of ``rec``; the report carries the earliest divergence, if any.

    Every recorded factory and config is checked (:func:`_checked_factories`)
    before any message is read or any actor built; then, with ``check_chain``,
    the file's hash chains (raises :class:`VerificationFailed` if they break).
    """
    graph = rec.graph()
    actors_spec = graph.get("actors")
    if not isinstance(actors_spec, dict):
        raise RecordingError(f"{rec.path}: graph metadata has no actors")
    checked = _checked_factories(actors_spec, tuple(factories))
    chain = integrity.check_chain(rec) if check_chain else None
    by_topic = _index_by_topic(rec)
    types = {ch.topic: type_from_schema_name(rec.schemas[ch.schema_id].name)
             for ch in rec.channels.values()}
    recovered = RECOVERED_METADATA in rec.metadata
    replays, queues = _build_replays(rec, actors_spec, types, recovered, checked)
    report = ReplayReport(chain=chain)
    start_wall = monotonic()
    first_ns: int | None = None
    for stamp_ns, _idx, name, c, log_time_ns in _merged(queues):
        actor = replays[name]
        if actor.divergence is not None:
            continue
        if speed is not None:
            first_ns = stamp_ns if first_ns is None else first_ns
            delay_s = (stamp_ns - first_ns) / 1e9 / speed - (monotonic() - start_wall)
            if delay_s > 0:
                sleep(delay_s)
        source = by_topic.get(c.topic, {}).get(c.topic_seq)
        if source is None:
            if recovered:
                continue
            raise RecordingError(f"{rec.path}: actor {name!r} consumed {c.topic!r} #{c.topic_seq}"
                                 " which the recording does not contain")
        actor.step(c, decode(types[c.topic], source.data), log_time_ns)
    for name, actor in replays.items():
        actor.finish()
        report.consumed[name] = actor.consumed
        report.outputs_compared[name] = actor.next_output
        report.restarts[name] = actor.restarts
    found = [a.divergence for a in replays.values() if a.divergence is not None]
    if found:
        report.divergence = min(found, key=lambda d: (d.log_time_ns, d.actor))
    return report


def _checked_factories(actors_spec: dict[str, Any], extra: tuple[Callable[..., Actor], ...]
                       ) -> dict[str, tuple[RecordableFactory, dict[str, Any]]]:
    """Each actor's factory from the table and its config checked against its types."""
    checked: dict[str, tuple[RecordableFactory, dict[str, Any]]] = {}
    for name, spec in actors_spec.items():
        if not isinstance(spec, dict):
            raise RecordingError(f"actor {name!r}: recorded spec is not an object")
        entry = resolve_recorded_factory(str(spec.get("factory", "")), extra)
        checked[name] = (entry, entry.validated_config(spec.get("config")))
    return checked


def _index_by_topic(rec: Recording) -> dict[str, dict[int, RecordedMessage]]:
    by_topic: dict[str, dict[int, RecordedMessage]] = {}
    for msg in rec.messages:
        seqs = by_topic.setdefault(msg.topic, {})
        if msg.sequence in seqs and not msg.topic.startswith("_rt/"):
            raise RecordingError(f"{rec.path}: topic {msg.topic!r} sequence {msg.sequence} twice")
        seqs[msg.sequence] = msg
    return by_topic


def _build_replays(rec: Recording, actors_spec: dict[str, Any],
                   types: dict[str, type[Message]], recovered: bool,
                   checked: dict[str, tuple[RecordableFactory, dict[str, Any]]]
                   ) -> tuple[dict[str, _ActorReplay], dict[str, list[tuple[Consumed, int]]]]:
    producers = {t: str(info.get("producer")) for t, info in rec.graph().get("topics", {}).items()}
    outputs: dict[str, list[RecordedMessage]] = {name: [] for name in actors_spec}
    consumed: dict[str, list[tuple[Consumed, int]]] = {name: [] for name in actors_spec}
    failures: dict[str, dict[int, SupervisionEvent]] = {name: {} for name in actors_spec}
    for msg in rec.messages:
        producer = producers.get(msg.topic)
        if producer in outputs:
            outputs[producer].append(msg)
        elif msg.topic.startswith(CONSUMED_TOPIC_PREFIX):
            name = msg.topic[len(CONSUMED_TOPIC_PREFIX):]
            if name in consumed:
                c = decode(Consumed, msg.data)
                assert isinstance(c, Consumed)
                if c.seq != len(consumed[name]):
                    raise RecordingError(f"{rec.path}: consumption records of {name!r} skip "
                                         f"from {len(consumed[name])} to {c.seq}")
                consumed[name].append((c, msg.log_time_ns))
        elif msg.topic == SUPERVISION_TOPIC:
            event = decode(SupervisionEvent, msg.data)
            assert isinstance(event, SupervisionEvent)
            if event.actor in failures:  # restart or escalate: replay must fail here too
                failures[event.actor][event.consumed_seq] = event
    replays: dict[str, _ActorReplay] = {}
    for name, spec in actors_spec.items():
        out_types = {t: types[t] for t in spec.get("outputs", []) if t in types}
        replays[name] = _ActorReplay(name, spec, outputs[name], failures[name], out_types,
                                     recovered, *checked[name])
    return replays, consumed


def _merged(queues: dict[str, list[tuple[Consumed, int]]]
            ) -> Iterator[tuple[int, int, str, Consumed, int]]:
    """All consumptions in (now_ns, actor order) order; per actor order is kept."""
    streams = [[(c.stamp_ns, i, name, c, log) for c, log in items]
               for i, (name, items) in enumerate(queues.items())]
    return heapq.merge(*streams, key=lambda item: (item[0], item[1]))


__all__ = ["DecodeError", "Divergence", "ReplayReport", "replay_recording", "verify_recording"]
