"""The runtime kernel: inboxes, overflow policies, supervision, recording.

:func:`run_graph` validates a :class:`~capsule_actors.runtime.graph.Graph`,
builds every actor from its factory, and runs actors, timers, drivers
and the recorder's flusher as tasks of one task group until ``duration_s`` of
clock time has passed (or a fault). Each actor task takes one message at a
time from its bounded inbox, records a
:class:`~capsule_actors.runtime.records.Consumed` record, calls the synchronous
handler and publishes what it returned. Every published message is recorded
once on its topic's channel (MCAP ``sequence`` = the topic's counter).
"""

from __future__ import annotations

import json
import signal
import subprocess
import zlib
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import anyio
import numpy as np

from capsule_actors import __version__
from capsule_actors.errors import CapsuleError, ChannelOverflow, SystemFault
from capsule_actors.messages import Message
from capsule_actors.runtime.clock import Clock, VirtualClock, WallClock, run_virtual, run_wall
from capsule_actors.runtime.codec import bulk_field, encode
from capsule_actors.runtime.graph import Actor, Graph, GraphError, OverflowSpec, resolve_factory
from capsule_actors.runtime.offload import run_heavy
from capsule_actors.runtime.recorder import (
    FLUSH_INTERVAL_S,
    WRITER_NICE_LIVE,
    Recorder,
    RecorderStats,
)
from capsule_actors.runtime.records import (
    CONSUMED_TOPIC_PREFIX,
    DROP_TOPIC,
    SUPERVISION_TOPIC,
    Consumed,
    Drop,
    SupervisionEvent,
    Tick,
)

RUN_METADATA = "capsule_actors.run"
RUN_END_METADATA = "capsule_actors.run_end"
MAX_OUTPUTS_PER_MESSAGE = 1024  # a handler returning more is a bug, not a burst
# Room per inbox beyond its capacity, for overflow events only (Graph.overflow_topic):
# an actor whose own inbox overflowed still hears of it. A queued event is superseded
# by the next one of the same edge, so this is room for 16 distinct overflowing edges
# (the capsule wiring selects 8).
OVERFLOW_RESERVE = 16
# A year of clock time: far beyond any procedure, far inside int64 nanoseconds (292 years).
MAX_RUN_DURATION_S = 365 * 86_400.0
# A reader of every published message (topic, log time ns, message): a live view.
Tap = Callable[[str, int, Message], None]
assert MAX_RUN_DURATION_S * 1e9 < 2**63


@dataclass
class RunResult:
    """Counters of one run; ``drops`` is keyed ``"topic->subscriber"``."""

    start_ns: int
    end_ns: int
    published: dict[str, int]
    consumed: dict[str, int]
    drops: dict[str, int]
    restarts: dict[str, int]
    recorder: RecorderStats | None
    stopped_by_signal: int | None = None  # SIGINT/SIGTERM ended the run (stop_on_signals)


class _Inbox:
    """A bounded FIFO with one consumer; waits are plain asyncio futures."""

    __slots__ = ("capacity", "items", "loop", "owner", "putters", "waiter")

    def __init__(self, owner: str, capacity: int) -> None:
        import asyncio

        self.owner = owner
        self.capacity = capacity
        self.items: deque[tuple[_Topic, int, Message]] = deque()
        self.loop = asyncio.get_running_loop()
        self.waiter: Any = None
        self.putters: deque[Any] = deque()

    def put_nowait(self, item: tuple[_Topic, int, Message]) -> None:
        assert len(self.items) < self.capacity
        self._append(item)

    def put_reserved(self, item: tuple[_Topic, int, Message]) -> bool:
        """Queue an overflow event in the room beyond capacity; False when that is full too."""
        if len(self.items) >= self.capacity + OVERFLOW_RESERVE:
            return False
        self._append(item)
        return True

    def _append(self, item: tuple[_Topic, int, Message]) -> None:
        self.items.append(item)
        waiter = self.waiter
        if waiter is not None:
            self.waiter = None
            if not waiter.done():
                waiter.set_result(None)

    async def put(self, item: tuple[_Topic, int, Message]) -> None:
        """Wait for room (block policy), FIFO among blocked producers."""
        while len(self.items) >= self.capacity:
            fut = self.loop.create_future()
            self.putters.append(fut)
            try:
                await fut
            except BaseException:
                if fut in self.putters:
                    self.putters.remove(fut)
                elif fut.done() and not fut.cancelled():
                    self._wake_putter()  # pass on the wake-up we were given
                raise
        self.put_nowait(item)

    def _wake_putter(self) -> None:
        while self.putters:
            putter = self.putters.popleft()
            if not putter.done():
                putter.set_result(None)
                return

    async def get(self) -> tuple[_Topic, int, Message]:
        while not self.items:
            fut = self.loop.create_future()
            self.waiter = fut
            try:
                await fut
            finally:
                self.waiter = None
        item = self.items.popleft()
        if self.putters:
            self._wake_putter()
        return item


@dataclass(eq=False)
class _Edge:
    subscriber: str
    inbox: _Inbox
    policy: str
    dropped: int = 0


@dataclass(eq=False)
class _Topic:
    name: str
    msg_type: type[Message]
    producer: str
    channel_id: int = 0
    seq: int = 0
    edges: list[_Edge] = field(default_factory=list)
    bulk: bool = False  # a type with a large bytes field (codec.BULK_BYTES_FIELDS)


@dataclass(eq=False)
class _ActorState:
    name: str
    instance: Actor
    inbox: _Inbox
    outputs: dict[str, _Topic]
    consumed_channel: int = 0
    consumed: int = 0
    restarts: int = 0


class DriverContext:
    """Handed to a driver: publish its outputs, receive its inputs, read the clock.

    ``rng`` is a ``numpy.random.Generator`` seeded from ``[graph.seed,
    crc32(name)]``: the only randomness a simulated run may use.
    """

    def __init__(self, kernel: _Kernel, name: str, outputs: dict[str, _Topic],
                 inbox: _Inbox | None) -> None:
        self.name = name
        self.clock: Clock = kernel.clock
        self.rng = np.random.default_rng([kernel.graph.seed, zlib.crc32(name.encode())])
        self._kernel = kernel
        self._outputs = outputs
        self._inbox = inbox
        # The single output topic, if there is exactly one (sources).
        self.topic = next(iter(outputs)) if len(outputs) == 1 else None

    def now_ns(self) -> int:
        return self.clock.now_ns()

    async def publish(self, msg: Message, topic: str | None = None) -> None:
        """Record and deliver ``msg`` on ``topic`` (default: the only output); may wait."""
        name = topic if topic is not None else self.topic
        target = self._outputs.get(name) if name is not None else None
        if target is None:
            raise TypeError(f"driver {self.name!r}: {name!r} is not one of its outputs "
                            f"{sorted(self._outputs)}")
        if type(msg) is not target.msg_type:
            raise TypeError(f"driver {self.name!r}: {type(msg).__name__} on {target.name!r} "
                            f"which carries {target.msg_type.__name__}")
        data = None
        if target.bulk and not self.clock.virtual and self._kernel.recorder is not None:
            data = await run_heavy(encode, msg, virtual=False)  # ~30 ms for a V-scan
        await self._kernel.publish(target, msg, data)

    async def receive_with_topic(self) -> tuple[str, Message]:
        """The next message of any input, with its topic, in arrival order."""
        inbox = self._inbox
        if inbox is None:
            raise TypeError(f"driver {self.name!r} has no inputs")
        if inbox.items:
            topic, _seq, msg = inbox.items.popleft()
            if inbox.putters:
                inbox._wake_putter()
            return topic.name, msg
        topic, _seq, msg = await inbox.get()
        return topic.name, msg

    async def receive(self) -> Message:
        """The next message of any input, in arrival order."""
        return (await self.receive_with_topic())[1]

    def __aiter__(self) -> DriverContext:
        return self

    async def __anext__(self) -> Message:
        return await self.receive()


# A source and a sink are drivers with one output / one input.
SourceContext = DriverContext
SinkContext = DriverContext


class _Kernel:
    def __init__(self, graph: Graph, clock: Clock, recorder: Recorder | None,
                 tap: Tap | None = None) -> None:
        self.graph = graph
        self.clock = clock
        self.recorder = recorder
        self.tap = tap
        self.topics: dict[str, _Topic] = {}
        self.actors: dict[str, _ActorState] = {}
        self.driver_inboxes: dict[str, _Inbox] = {}
        self.drop_channel = 0
        self.supervision_channel = 0
        # MCAP sequence of the next record on each shared _rt channel (one counter per
        # channel, like a topic's: a reader sees gaps; per-edge counts would repeat).
        self.drop_records = 0
        self.supervision_records = 0
        self.start_ns = clock.now_ns()
        self.overflow: OverflowSpec | None = graph.overflow
        self.overflow_topic: _Topic | None = None

    # ------------------------------------------------------------- building

    def build(self) -> None:
        graph = self.graph
        graph.validate()
        for topic, (msg_type, producer) in sorted(graph.topic_types().items()):
            self.topics[topic] = _Topic(topic, msg_type, producer,
                                        bulk=bulk_field(msg_type) is not None)
        for spec in graph.actors.values():
            instance = resolve_factory(spec.factory)(**spec.config)
            graph.check_accepts(spec.name, instance)
            assert spec.capacity is not None
            inbox = _Inbox(spec.name, spec.capacity)
            outputs = {t: self.topics[t] for t in spec.outputs}
            self.actors[spec.name] = _ActorState(spec.name, instance, inbox, outputs)
            for topic, policy in spec.inputs.items():
                self.topics[topic].edges.append(_Edge(spec.name, inbox, policy))
        for drv in graph.drivers.values():
            if not drv.inputs:
                continue
            assert drv.capacity is not None
            inbox = _Inbox(drv.name, drv.capacity)
            self.driver_inboxes[drv.name] = inbox
            for topic, policy in drv.inputs.items():
                self.topics[topic].edges.append(_Edge(drv.name, inbox, policy))
        if self.overflow is not None:
            self.overflow_topic = self.topics[self.overflow.topic]

    def attach_recorder(self, rec: Recorder) -> None:
        """Record from now on: run metadata, then one channel per topic and runtime record."""
        self.recorder = rec
        rec.add_metadata(RUN_METADATA, run_metadata(self.graph, self.clock, self.start_ns))
        for topic in self.topics.values():
            topic.channel_id = rec.add_channel(topic.name, topic.msg_type,
                                               {"producer": topic.producer})
        for state in self.actors.values():
            state.consumed_channel = rec.add_channel(CONSUMED_TOPIC_PREFIX + state.name,
                                                     Consumed, {"actor": state.name})
        self.drop_channel = rec.add_channel(DROP_TOPIC, Drop)
        self.supervision_channel = rec.add_channel(SUPERVISION_TOPIC, SupervisionEvent)

    # ------------------------------------------------------------- data path

    async def publish(self, topic: _Topic, msg: Message, data: bytes | None = None) -> None:
        await self.deliver(topic, self.stamp(topic, msg, data), msg)

    def stamp(self, topic: _Topic, msg: Message, data: bytes | None = None) -> int:
        """Give ``msg`` its topic sequence number and record it (``data``: already
        encoded); return the number."""
        seq = topic.seq
        topic.seq = seq + 1
        rec = self.recorder
        tap = self.tap
        if rec is not None or tap is not None:
            now_ns = self.clock.now_ns()
            if rec is not None:
                rec.write(topic.channel_id, now_ns, seq, encode(msg) if data is None else data)
            if tap is not None:
                tap(topic.name, now_ns, msg)
        return seq

    async def deliver(self, topic: _Topic, seq: int, msg: Message) -> None:
        """Put ``msg`` in every subscriber's inbox under each edge's overflow policy."""
        for edge in topic.edges:
            inbox = edge.inbox
            if len(inbox.items) < inbox.capacity:
                inbox.put_nowait((topic, seq, msg))
            elif edge.policy == "block":
                await inbox.put((topic, seq, msg))
            else:
                self._overflow(edge, topic, seq, msg)

    def _overflow(self, edge: _Edge, topic: _Topic, seq: int, msg: Message) -> None:
        lost_seq = seq
        if edge.policy == "drop_oldest":
            # Oldest queued message of the same topic; never one of another
            # (possibly blocking) topic. None queued: the new one is dropped.
            for i, queued in enumerate(edge.inbox.items):
                if queued[0] is topic:
                    lost_seq = queued[1]
                    del edge.inbox.items[i]
                    # One out, one in: the count stays (it may exceed the capacity
                    # by queued overflow events, so not put_nowait's check).
                    edge.inbox._append((topic, seq, msg))
                    break
        drop = self._record_drop(edge, topic, lost_seq)
        heard = self._publish_overflow(edge, topic, drop)
        if edge.policy == "fault" and not heard:
            raise ChannelOverflow(
                f"topic {topic.name!r} -> {edge.subscriber!r}: inbox full "
                f"(capacity {edge.inbox.capacity}) under fault policy at t={drop.stamp_ns} ns")

    def _record_drop(self, edge: _Edge, topic: _Topic, lost_seq: int) -> Drop:
        edge.dropped += 1
        now_ns = self.clock.now_ns()
        drop = Drop(stamp_ns=now_ns, topic=topic.name, topic_seq=lost_seq,
                    subscriber=edge.subscriber, policy=edge.policy, dropped_total=edge.dropped)
        if self.recorder is not None:
            self.recorder.write(self.drop_channel, now_ns, self.drop_records, encode(drop))
            self.drop_records += 1
        return drop

    def _publish_overflow(self, edge: _Edge, topic: _Topic, drop: Drop) -> bool:
        """Publish ``drop`` on the overflow topic if the wiring selects it; True if heard.

        Synchronous (called inside a delivery): each subscriber gets it in the
        room reserved beyond its capacity. Where even that is full, the
        subscriber's own policy for the overflow topic applies: the lost event
        is recorded on ``_rt/drops`` (never published again) and ``fault``
        ends the run.
        """
        out = self.overflow_topic
        spec = self.overflow
        if out is None or spec is None or topic is out:
            return False
        if not spec.selects(f"{topic.name}->{edge.subscriber}", edge.policy):
            return False
        seq = self.stamp(out, drop)
        heard = False
        for sub in out.edges:
            if self._supersede(sub, out, seq, drop) or sub.inbox.put_reserved((out, seq, drop)):
                heard = True
                continue
            lost = self._record_drop(sub, out, seq)
            if sub.policy == "fault":
                raise ChannelOverflow(
                    f"overflow topic {out.name!r} -> {sub.subscriber!r}: inbox and its reserve "
                    f"full at t={lost.stamp_ns} ns (event for {topic.name!r} -> "
                    f"{edge.subscriber!r})")
        return heard

    def _supersede(self, sub: _Edge, out: _Topic, seq: int, drop: Drop) -> bool:
        """Replace a still-queued event of the same edge by ``drop`` (its newer count).

        So a burst of drops on one edge takes one reserved slot per subscriber,
        not one per drop; the superseded event is recorded as dropped.
        """
        items = sub.inbox.items
        for i, (topic, old_seq, old) in enumerate(items):
            if (topic is out and isinstance(old, Drop) and old.topic == drop.topic
                    and old.subscriber == drop.subscriber):
                items[i] = (out, seq, drop)
                lost = Drop(stamp_ns=drop.stamp_ns, topic=out.name, topic_seq=old_seq,
                            subscriber=sub.subscriber, policy="drop_oldest",
                            dropped_total=sub.dropped + 1)
                sub.dropped += 1
                if self.recorder is not None:
                    self.recorder.write(self.drop_channel, drop.stamp_ns, self.drop_records,
                                        encode(lost))
                    self.drop_records += 1
                return True
        return False

    async def run_actor(self, state: _ActorState) -> None:
        inbox = state.inbox
        clock = self.clock
        rec = self.recorder
        offload = self.graph.actors[state.name].offload and not clock.virtual
        while True:
            if inbox.items:  # fast path: no await, no checkpoint (bounded by capacity)
                topic, topic_seq, msg = inbox.items.popleft()
                if inbox.putters:
                    inbox._wake_putter()
            else:
                topic, topic_seq, msg = await inbox.get()
            now_ns = clock.now_ns()
            cseq = state.consumed
            state.consumed = cseq + 1
            if rec is not None:
                rec.write(state.consumed_channel, now_ns, cseq, encode(
                    Consumed(stamp_ns=now_ns, seq=cseq, topic=topic.name, topic_seq=topic_seq)))
            try:
                if offload:  # live only: a worker thread; same outputs, the loop keeps running
                    # Shielded: a consumption already recorded must get its outputs
                    # recorded too, or a run stopped meanwhile does not replay.
                    with anyio.CancelScope(shield=True):
                        outputs = await run_heavy(collect_outputs, state.name, state.instance,
                                                  state.outputs, msg, now_ns, virtual=False)
                else:
                    outputs = collect_outputs(state.name, state.instance, state.outputs, msg,
                                              now_ns)
            except Exception as exc:  # the handler failed: supervision decides
                await self._supervise(state, exc, cseq)
                continue
            # Record every output before any delivery can wait, so a run stopped
            # mid-delivery still has each consumption's outputs complete.
            stamped = [(t, self.stamp(t, m), m) for t, m in outputs]
            for out_topic, out_seq, out_msg in stamped:
                await self.deliver(out_topic, out_seq, out_msg)

    async def _supervise(self, state: _ActorState, exc: Exception, cseq: int) -> None:
        spec = self.graph.actors[state.name]
        sup = spec.supervision
        now_ns = self.clock.now_ns()
        error = f"{type(exc).__name__}: {exc}"
        if sup.policy == "restart" and state.restarts < sup.max_restarts:
            attempt = state.restarts + 1
            backoff_s = sup.backoff_s(attempt)
            self._record_supervision(state.name, "restart", cseq, attempt, backoff_s, error, now_ns)
            await self.clock.sleep(backoff_s)
            state.instance = resolve_factory(spec.factory)(**spec.config)
            state.restarts = attempt
            return
        self._record_supervision(state.name, "escalate", cseq, state.restarts + 1, 0.0, error,
                                 now_ns)
        raise SystemFault(f"actor {state.name!r} failed at consumption {cseq} "
                          f"after {state.restarts} restart(s): {error}") from exc

    def _record_supervision(self, actor: str, action: str, cseq: int, attempt: int,
                            backoff_s: float, error: str, now_ns: int) -> None:
        if self.recorder is None:
            return
        event = SupervisionEvent(stamp_ns=now_ns, actor=actor, action=action, consumed_seq=cseq,
                                 attempt=attempt, backoff_s=backoff_s, error=error)
        self.recorder.write(self.supervision_channel, now_ns, self.supervision_records,
                            encode(event))
        self.supervision_records += 1

    async def run_timer(self, topic: _Topic, period_ns: int, phase_ns: int) -> None:
        k = 0
        while True:
            t_ns = self.start_ns + phase_ns + k * period_ns
            await self.clock.sleep_until(t_ns)
            await self.publish(topic, Tick(stamp_ns=t_ns, seq=k, period_ns=period_ns))
            k += 1

    async def run_driver(self, name: str) -> None:
        spec = self.graph.drivers[name]
        outputs = {t: self.topics[t] for t in spec.outputs}
        ctx = DriverContext(self, name, outputs, self.driver_inboxes.get(name))
        await _escalating(name, spec.run(ctx))

    def result(self, recorder_stats: RecorderStats | None) -> RunResult:
        drops = {f"{t.name}->{e.subscriber}": e.dropped
                 for t in self.topics.values() for e in t.edges}
        return RunResult(
            start_ns=self.start_ns, end_ns=self.clock.now_ns(),
            published={t.name: t.seq for t in self.topics.values()},
            consumed={a.name: a.consumed for a in self.actors.values()},
            drops=drops, restarts={a.name: a.restarts for a in self.actors.values()},
            recorder=recorder_stats)


async def _escalating(name: str, coro: Any) -> None:
    """Drivers have no restart policy: a raising source or sink is a system fault."""
    try:
        await coro
    except CapsuleError:
        raise
    except Exception as exc:
        raise SystemFault(f"driver {name!r} failed: {type(exc).__name__}: {exc}") from exc


def collect_outputs(name: str, actor: Actor, outputs: dict[str, _Topic], msg: Message,
                    now_ns: int) -> list[tuple[_Topic, Message]]:
    """Run the handler and check every output's topic and exact type.

    Returns ``(outputs[topic], message)`` pairs; raises ``TypeError`` on an
    undeclared topic or a wrong type (an actor bug, handled by supervision).
    """
    result: list[tuple[_Topic, Message]] = []
    for topic_name, out in actor.handle(msg, now_ns) or ():
        topic = outputs.get(topic_name)
        if topic is None:
            raise TypeError(f"actor {name!r} published on undeclared topic {topic_name!r}")
        if type(out) is not topic.msg_type:
            raise TypeError(f"actor {name!r}: {type(out).__name__} on {topic_name!r}, "
                            f"expected {topic.msg_type.__name__}")
        result.append((topic, out))
        if len(result) > MAX_OUTPUTS_PER_MESSAGE:
            raise TypeError(f"actor {name!r} returned more than {MAX_OUTPUTS_PER_MESSAGE} outputs")
    return result


def git_revision() -> str:
    """The checkout's ``git rev-parse HEAD``, or "" when unknown (not a checkout, no git)."""
    root = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""
    return rev


def run_metadata(graph: Graph, clock: Clock, start_ns: int) -> dict[str, str]:
    """The ``capsule_actors.run`` metadata record: everything replay needs.

    A wall-clock run adds ``unix_offset_ns`` (Unix time minus its clock's), so a
    viewer can show log times as dates; a virtual run has none (its bytes stay
    a function of the seed).
    """
    meta = {
        "graph": json.dumps(graph.describe(), sort_keys=True),
        "seed": str(graph.seed),
        "config": json.dumps(graph.config, sort_keys=True),
        "package_version": __version__,
        "git_revision": git_revision(),
        "clock": "virtual" if clock.virtual else "wall",
        "start_ns": str(start_ns),
    }
    offset = getattr(clock, "unix_offset_ns", None)
    if not clock.virtual and offset is not None:
        meta["unix_offset_ns"] = str(offset)
    return meta


async def run_graph(graph: Graph, *, duration_s: float | None, record: str | Path | None = None,
                    clock: Clock | None = None, recorder_full_policy: str | None = None,
                    flush_interval_s: float = FLUSH_INTERVAL_S,
                    stop: anyio.Event | None = None,
                    stop_on_signals: bool = False, tap: Tap | None = None,
                    end_metadata: Callable[[], dict[str, dict[str, str]]] | None = None
                    ) -> RunResult:
    """Run ``graph`` for ``duration_s`` of clock time (None: until ``stop`` is set or cancelled).

    ``stop_on_signals`` (main thread only): SIGINT or SIGTERM stops the graph
    like ``stop``; the recording gets its end-of-run metadata and footer, and
    ``RunResult.stopped_by_signal`` names the signal (the CLI exits 128 + it).

    Must run under the asyncio backend (use :func:`simulate` / :func:`run_live`).
    With ``record`` (a path that must not exist) every message goes to MCAP.
    Raises :class:`GraphError` before starting on a bad graph,
    :class:`~capsule_actors.errors.SystemFault` when supervision escalates, and
    :class:`~capsule_actors.errors.ChannelOverflow` on a fault-policy overflow;
    the recording is finished in every case. ``tap`` (topic, log time, message)
    is called on the loop for every published message, after it is recorded
    (a live view); it must return at once and never raise. ``end_metadata``
    (called once, before the file is closed) returns further metadata
    records, name -> string map: what the caller evaluated (never replayed).
    """
    if clock is None:
        clock = VirtualClock() if _on_virtual_loop() else WallClock()
    if duration_s is not None and not 0 < duration_s <= MAX_RUN_DURATION_S:  # NaN fails too
        raise GraphError(f"duration_s must be in (0, {MAX_RUN_DURATION_S:g}] s, "
                         f"got {duration_s}")
    kernel = _Kernel(graph, clock, None, tap)
    kernel.build()  # a bad graph fails here, before any file is created
    signals: list[int] | None = [] if stop_on_signals else None
    recorder = None
    if record is not None:
        policy = recorder_full_policy or ("block" if clock.virtual else "drop")
        recorder = Recorder(record, full_policy=policy, flush_interval_s=flush_interval_s,
                            writer_nice=0 if clock.virtual else WRITER_NICE_LIVE)
    try:
        if recorder is not None:
            kernel.attach_recorder(recorder)
        await _run_tasks(kernel, duration_s, stop, signals)
    finally:
        stats = None
        if recorder is not None:
            result = kernel.result(None)
            recorder.add_metadata(RUN_END_METADATA, {
                "end_ns": str(clock.now_ns()), "published": json.dumps(result.published),
                "drops": json.dumps(result.drops), "restarts": json.dumps(result.restarts),
                "recorder_dropped_messages": str(recorder.stats.dropped_messages),
                **({"stopped_by_signal": signal.Signals(signals[0]).name} if signals else {})})
            for name, data in (end_metadata() if end_metadata is not None else {}).items():
                recorder.add_metadata(name, data)
            stats = recorder.close()
    result = kernel.result(stats)
    result.stopped_by_signal = signals[0] if signals else None
    return result


async def _run_tasks(kernel: _Kernel, duration_s: float | None, stop: anyio.Event | None,
                     signals: list[int] | None) -> None:
    try:
        async with anyio.create_task_group() as tg:
            for state in kernel.actors.values():
                tg.start_soon(kernel.run_actor, state, name=f"actor:{state.name}")
            # Fixed start order (it fixes same-instant ordering): actors, drivers
            # with inputs, timers, drivers with outputs only; declaration order within.
            drivers = kernel.graph.drivers.values()
            for drv in drivers:
                if drv.inputs:
                    tg.start_soon(kernel.run_driver, drv.name, name=f"driver:{drv.name}")
            for spec in kernel.graph.timers.values():
                tg.start_soon(kernel.run_timer, kernel.topics[spec.topic], spec.period_ns,
                              spec.phase_ns, name=f"timer:{spec.topic}")
            for drv in drivers:
                if not drv.inputs:
                    tg.start_soon(kernel.run_driver, drv.name, name=f"driver:{drv.name}")
            if kernel.recorder is not None:
                tg.start_soon(kernel.recorder.run_flusher, kernel.clock, name="recorder")
                if not kernel.clock.virtual:  # virtual: the writer is waited for ("block")
                    tg.start_soon(kernel.recorder.run_drainer, name="recorder-drain")
            if stop is not None:
                tg.start_soon(_stop_on, stop, tg.cancel_scope, name="stop")
            if signals is not None:
                await tg.start(_stop_on_signals, signals, tg.cancel_scope, name="signals")
            if duration_s is not None:
                await kernel.clock.sleep_until(kernel.start_ns + round(duration_s * 1e9))
                tg.cancel_scope.cancel()
    except BaseExceptionGroup as group:
        error = _first_capsule_error(group)
        if error is None:
            raise
        raise error from group


async def _stop_on(stop: anyio.Event, scope: anyio.CancelScope) -> None:
    await stop.wait()
    scope.cancel()


async def _stop_on_signals(seen: list[int], scope: anyio.CancelScope, *,
                           task_status: Any = anyio.TASK_STATUS_IGNORED) -> None:
    """Cancel ``scope`` on the first SIGINT/SIGTERM; note it in ``seen``."""
    with anyio.open_signal_receiver(signal.SIGINT, signal.SIGTERM) as received:
        task_status.started()
        async for signum in received:
            seen.append(int(signum))
            scope.cancel()
            return


def _first_capsule_error(group: BaseExceptionGroup) -> CapsuleError | None:
    for exc in _leaves(group):
        if isinstance(exc, CapsuleError):
            return exc
    return None


def _leaves(exc: BaseException) -> Iterator[BaseException]:
    if isinstance(exc, BaseExceptionGroup):
        for inner in exc.exceptions:
            yield from _leaves(inner)
    else:
        yield exc


def _on_virtual_loop() -> bool:
    import asyncio

    from capsule_actors.runtime.clock import VirtualEventLoop

    return isinstance(asyncio.get_running_loop(), VirtualEventLoop)


def simulate(graph: Graph, *, duration_s: float, record: str | Path | None = None,
             start_ns: int = 0, **kwargs: Any) -> RunResult:
    """Run ``graph`` on a fresh virtual-time loop (deterministic for a given seed)."""
    async def main() -> RunResult:
        return await run_graph(graph, duration_s=duration_s, record=record, **kwargs)

    return run_virtual(main, start_ns=start_ns)


def run_live(graph: Graph, *, duration_s: float | None, record: str | Path | None = None,
             **kwargs: Any) -> RunResult:
    """Run ``graph`` on wall-clock time (standard asyncio loop)."""
    async def main() -> RunResult:
        return await run_graph(graph, duration_s=duration_s, record=record, **kwargs)

    return run_wall(main)
