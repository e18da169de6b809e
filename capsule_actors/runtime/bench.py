"""Runtime benchmark: recorded 5-actor chain vs the same chain on bare anyio streams.

Figures (measured on wall-clock time, asyncio loop; never asserted in tests):

- throughput of ``feed -> a1 -> ... -> a5 -> end`` with recording on (every
  hop and every consumption recorded), and of the same five handlers wired
  with ``anyio.create_memory_object_stream`` and no recording; their ratio;
  also the runtime chain with recording off, to separate the cost of the
  recorder from the difference between the runtime's inboxes and anyio streams;
- end-to-end latency (feed publish to sink receipt) at a paced 1 kHz input
  with recording on (and, for reference, bare);
- loss on the blocking channels (must be zero);
- with a live view (``live``: a factory of a context manager that yields a
  :data:`~capsule_actors.runtime.kernel.Tap`), the 1 kHz latency with the tap
  on and off, in interleaved pairs within the same run.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import anyio
import numpy as np

from capsule_actors.messages import Message
from capsule_actors.runtime.clock import WallClock, run_wall
from capsule_actors.runtime.graph import Graph
from capsule_actors.runtime.kernel import SinkContext, SourceContext, Tap, run_graph

CHAIN_LENGTH = 5
CHAIN_CAPACITY = 64  # per inbox / stream buffer; same for both chains
THROUGHPUT_MESSAGES = 20_000
LATENCY_RATE_HZ = 1000.0
LATENCY_MESSAGES = 2000  # 2 s at 1 kHz
DRAIN_TIMEOUT_S = 120.0


class Hop(Message, frozen=True):
    """A benchmark message: ``origin_ns`` is when the feed published it."""

    schema_id: ClassVar[str] = "capsule_actors.runtime.bench.Hop"

    seq: int
    origin_ns: int
    value: float


class Passthrough:
    """A chain stage: re-stamps and increments; the cheapest realistic handler."""

    accepts = (Hop,)

    def __init__(self, out_topic: str) -> None:
        self.out_topic = out_topic

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        assert isinstance(msg, Hop)
        return ((self.out_topic, Hop(stamp_ns=now_ns, seq=msg.seq, origin_ns=msg.origin_ns,
                                     value=msg.value + 1.0)),)


def make_passthrough(out_topic: str) -> Passthrough:
    return Passthrough(out_topic)


@dataclass
class _Probe:
    expected: int
    received: int = 0
    first_ns: int = 0
    last_ns: int = 0
    latencies_ns: list[int] | None = None


def _chain_graph(probe: _Probe, done: anyio.Event, rate_hz: float | None) -> Graph:
    graph = Graph(name="bench-chain", seed=0)
    clock = WallClock()

    async def feed(ctx: SourceContext) -> None:
        period_ns = round(1e9 / rate_hz) if rate_hz else 0
        start_ns = ctx.now_ns()
        for seq in range(probe.expected):
            if period_ns:
                await ctx.clock.sleep_until(start_ns + seq * period_ns)
            now_ns = ctx.now_ns()
            if seq == 0:
                probe.first_ns = now_ns
            await ctx.publish(Hop(stamp_ns=now_ns, seq=seq, origin_ns=now_ns, value=0.0))
        await anyio.sleep_forever()

    async def end(ctx: SinkContext) -> None:
        async for msg in ctx:
            assert isinstance(msg, Hop)
            now_ns = clock.now_ns()
            if probe.latencies_ns is not None:
                probe.latencies_ns.append(now_ns - msg.origin_ns)
            probe.received += 1
            if probe.received == probe.expected:
                probe.last_ns = now_ns
                done.set()

    graph.source("feed", topic="h0", msg_type=Hop, run=feed)
    for i in range(1, CHAIN_LENGTH + 1):
        graph.actor(f"a{i}", make_passthrough, capacity=CHAIN_CAPACITY,
                    inputs={f"h{i - 1}": "block"}, outputs={f"h{i}": Hop},
                    config={"out_topic": f"h{i}"})
    graph.sink("end", topic=f"h{CHAIN_LENGTH}", capacity=CHAIN_CAPACITY, policy="block", run=end)
    return graph


async def _recorded_chain(n: int, rate_hz: float | None, path: Path | None,
                          latencies: bool, tap: Tap | None = None) -> dict[str, Any]:
    probe = _Probe(expected=n, latencies_ns=[] if latencies else None)
    done = anyio.Event()
    graph = _chain_graph(probe, done, rate_hz)
    with anyio.fail_after(DRAIN_TIMEOUT_S):
        # Throughput: lossless recorder ("block") so the whole log is kept and
        # its cost is counted. Latency: the live default ("drop"), drops reported.
        result = await run_graph(graph, duration_s=None, record=path, stop=done,
                                 recorder_full_policy="drop" if latencies else "block", tap=tap)
    stats = result.recorder
    return {"probe": probe, "drops": sum(result.drops.values()),
            "recorded_messages": stats.messages if stats else 0,
            "recorder_dropped_messages": stats.dropped_messages if stats else 0,
            "file_bytes": path.stat().st_size if path else 0}


async def _bare_chain(n: int, rate_hz: float | None, latencies: bool) -> _Probe:
    probe = _Probe(expected=n, latencies_ns=[] if latencies else None)
    clock = WallClock()
    streams = [anyio.create_memory_object_stream[Message](CHAIN_CAPACITY)
               for _ in range(CHAIN_LENGTH + 1)]

    async def feed() -> None:
        tx = streams[0][0]
        period_ns = round(1e9 / rate_hz) if rate_hz else 0
        start_ns = clock.now_ns()
        for seq in range(n):
            if period_ns:
                await clock.sleep_until(start_ns + seq * period_ns)
            now_ns = clock.now_ns()
            if seq == 0:
                probe.first_ns = now_ns
            await tx.send(Hop(stamp_ns=now_ns, seq=seq, origin_ns=now_ns, value=0.0))

    async def stage(i: int) -> None:
        actor = make_passthrough(f"h{i}")
        rx, tx = streams[i - 1][1], streams[i][0]
        async for msg in rx:
            for _topic, out in actor.handle(msg, clock.now_ns()):
                await tx.send(out)

    async def end() -> None:
        async for msg in streams[CHAIN_LENGTH][1]:
            assert isinstance(msg, Hop)
            now_ns = clock.now_ns()
            if probe.latencies_ns is not None:
                probe.latencies_ns.append(now_ns - msg.origin_ns)
            probe.received += 1
            if probe.received == n:
                probe.last_ns = now_ns
                tg.cancel_scope.cancel()

    with anyio.fail_after(DRAIN_TIMEOUT_S):
        async with anyio.create_task_group() as tg:
            tg.start_soon(end)
            for i in range(1, CHAIN_LENGTH + 1):
                tg.start_soon(stage, i)
            tg.start_soon(feed)
    return probe


def _rate(probe: _Probe) -> float:
    return probe.expected / ((probe.last_ns - probe.first_ns) / 1e9)


def _latency_us(samples_ns: list[int]) -> dict[str, float]:
    arr = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return {"p50_us": float(np.percentile(arr, 50)), "p99_us": float(np.percentile(arr, 99)),
            "max_us": float(arr.max())}


@dataclass
class RuntimeBench:
    """All figures of one ``bench runtime`` run."""

    chain_length: int
    messages: int
    repeats: int
    bare_msgs_per_s: list[float]
    unrecorded_msgs_per_s: list[float]
    recorded_msgs_per_s: list[float]
    bare_median_msgs_per_s: float
    unrecorded_median_msgs_per_s: float
    recorded_median_msgs_per_s: float
    ratio: float
    ratio_vs_unrecorded: float
    recorded_messages_per_run: int
    recorder_dropped_messages: int
    recording_bytes: int
    channel_drops: int
    lost_messages: int
    latency_rate_hz: float
    latency_messages: int
    latency_recorded: dict[str, float]
    latency_bare: dict[str, float]
    latency_recorder_dropped_messages: int
    wall_s: float
    # With a live view: medians over the interleaved off/on pairs (recording on in both).
    live_pairs: int = 0
    latency_live_off: dict[str, float] | None = None
    latency_live_on: dict[str, float] | None = None
    live_p99_ratio: float | None = None
    live_p99_on_us: list[float] | None = None
    live_p99_off_us: list[float] | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


LiveFactory = Callable[[], AbstractContextManager[Tap]]


def _median_latency(runs: list[dict[str, float]]) -> dict[str, float]:
    return {k: statistics.median(r[k] for r in runs) for k in runs[0]}


async def _live_pairs(pairs: int, latency_messages: int, tmp: Path, live: LiveFactory,
                      setup: Callable[[], AbstractContextManager[Any]] | None = None
                      ) -> dict[str, Any]:
    """1 kHz latency with the live tap off and on, alternating, ``pairs`` times
    (all of them inside ``setup``, e.g. the wall-clock interpreter tuning)."""
    with setup() if setup is not None else nullcontext():
        return await _pairs(pairs, latency_messages, tmp, live)


async def _pairs(pairs: int, latency_messages: int, tmp: Path, live: LiveFactory
                 ) -> dict[str, Any]:
    off: list[dict[str, float]] = []
    on: list[dict[str, float]] = []
    for i in range(pairs):
        plain = await _recorded_chain(latency_messages, LATENCY_RATE_HZ,
                                      tmp / f"live-off{i}.mcap", True)
        assert plain["probe"].latencies_ns is not None
        off.append(_latency_us(plain["probe"].latencies_ns))
        with live() as tap:
            tapped = await _recorded_chain(latency_messages, LATENCY_RATE_HZ,
                                           tmp / f"live-on{i}.mcap", True, tap)
        assert tapped["probe"].latencies_ns is not None
        on.append(_latency_us(tapped["probe"].latencies_ns))
    off_med, on_med = _median_latency(off), _median_latency(on)
    return {"live_pairs": pairs, "latency_live_off": off_med, "latency_live_on": on_med,
            "live_p99_ratio": on_med["p99_us"] / off_med["p99_us"],
            "live_p99_on_us": [r["p99_us"] for r in on],
            "live_p99_off_us": [r["p99_us"] for r in off]}


async def _bench(messages: int, repeats: int, latency_messages: int,
                 live: LiveFactory | None = None, live_pairs: int = 5,
                 live_setup: Callable[[], AbstractContextManager[Any]] | None = None
                 ) -> RuntimeBench:
    started = time.perf_counter()  # the benchmark's own duration, not a run's clock
    bare: list[float] = []
    unrecorded: list[float] = []
    recorded: list[float] = []
    lost = drops = rec_dropped = 0
    info: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="capsule-bench-") as tmp:
        for i in range(repeats):
            bare_probe = await _bare_chain(messages, None, False)
            bare.append(_rate(bare_probe))
            plain = await _recorded_chain(messages, None, None, False)
            unrecorded.append(_rate(plain["probe"]))
            lost += messages - plain["probe"].received
            info = await _recorded_chain(messages, None, Path(tmp) / f"tp{i}.mcap", False)
            recorded.append(_rate(info["probe"]))
            lost += (messages - info["probe"].received) + (messages - bare_probe.received)
            drops += info["drops"]
            rec_dropped += info["recorder_dropped_messages"]
        lat = await _recorded_chain(latency_messages, LATENCY_RATE_HZ, Path(tmp) / "lat.mcap",
                                    True)
        lat_bare = await _bare_chain(latency_messages, LATENCY_RATE_HZ, True)
        live_figures = ({} if live is None else await _live_pairs(
            live_pairs, latency_messages, Path(tmp), live, live_setup))
    bare_med = statistics.median(bare)
    rec_med = statistics.median(recorded)
    assert lat["probe"].latencies_ns is not None
    assert lat_bare.latencies_ns is not None
    return RuntimeBench(
        chain_length=CHAIN_LENGTH, messages=messages, repeats=repeats,
        bare_msgs_per_s=bare, unrecorded_msgs_per_s=unrecorded, recorded_msgs_per_s=recorded,
        bare_median_msgs_per_s=bare_med,
        unrecorded_median_msgs_per_s=statistics.median(unrecorded),
        recorded_median_msgs_per_s=rec_med,
        ratio=rec_med / bare_med,
        ratio_vs_unrecorded=rec_med / statistics.median(unrecorded),
        recorded_messages_per_run=info["recorded_messages"],
        recorder_dropped_messages=rec_dropped, recording_bytes=info["file_bytes"],
        channel_drops=drops + lat["drops"],
        lost_messages=lost + (latency_messages - lat["probe"].received),
        latency_rate_hz=LATENCY_RATE_HZ, latency_messages=latency_messages,
        latency_recorded=_latency_us(lat["probe"].latencies_ns),
        latency_bare=_latency_us(lat_bare.latencies_ns),
        latency_recorder_dropped_messages=lat["recorder_dropped_messages"],
        wall_s=time.perf_counter() - started, **live_figures)


def run_runtime_bench(messages: int = THROUGHPUT_MESSAGES, repeats: int = 3,
                      latency_messages: int = LATENCY_MESSAGES,
                      live: LiveFactory | None = None, live_pairs: int = 5,
                      live_setup: Callable[[], AbstractContextManager[Any]] | None = None
                      ) -> RuntimeBench:
    """Run the whole benchmark on a standard asyncio loop (wall clock)."""
    assert messages > 0 and repeats > 0 and latency_messages > 0 and live_pairs > 0
    return run_wall(_bench, messages, repeats, latency_messages, live, live_pairs, live_setup)
