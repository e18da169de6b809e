"""A small demonstration graph (until the real actors exist) and its parts.

``source -> scaler -> accumulator -> sink`` with a 10 Hz timer into the
accumulator. The golden recording in ``recordings/`` comes from
:func:`build_demo_graph`; tests and ``docs/runtime.md`` use it too.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import ClassVar

from capsule_actors.messages import Message
from capsule_actors.runtime.graph import Graph, restart
from capsule_actors.runtime.kernel import SinkContext, SourceContext
from capsule_actors.runtime.records import Tick

SAMPLE_RATE_HZ = 100.0
SUMMARY_PERIOD_S = 0.1  # 10 Hz, like the distance control loop
SCALER_CAPACITY = 8  # 100 Hz x 80 ms worst stall of the scaler
ACCUMULATOR_CAPACITY = 16  # 10 samples per tick + ticks + slack
SINK_CAPACITY = 4


class Sample(Message, frozen=True):
    """A simulated measurement (a stand-in for an A-scan-derived distance)."""

    schema_id: ClassVar[str] = "capsule_actors.runtime.demo.Sample"

    seq: int
    value_m: float


class Scaled(Message, frozen=True):
    schema_id: ClassVar[str] = "capsule_actors.runtime.demo.Scaled"

    seq: int
    value_m: float


class Summary(Message, frozen=True):
    """Mean of the samples since the previous tick."""

    schema_id: ClassVar[str] = "capsule_actors.runtime.demo.Summary"

    tick_seq: int
    count: int
    mean_m: float


class Scaler:
    """Multiplies each sample by ``gain``; fails on purpose at ``fail_at_seq`` (tests).

    Inputs: Sample. Outputs: ``scaled`` (Scaled). State: none but the config.
    """

    accepts = (Sample,)

    def __init__(self, gain: float = 1.0, fail_at_seq: int = -1) -> None:
        self.gain = gain
        self.fail_at_seq = fail_at_seq

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        assert isinstance(msg, Sample)
        if msg.seq == self.fail_at_seq:
            raise RuntimeError(f"scaler told to fail at sample {msg.seq}")
        return [("scaled", Scaled(stamp_ns=now_ns, seq=msg.seq, value_m=msg.value_m * self.gain))]


class Accumulator:
    """Averages Scaled values; on each Tick publishes a Summary and resets.

    Inputs: Scaled, Tick. Outputs: ``summary`` (Summary). State: running sum, count.
    """

    accepts = (Scaled, Tick)

    def __init__(self) -> None:
        self.total_m = 0.0
        self.count = 0

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        if isinstance(msg, Scaled):
            self.total_m += msg.value_m
            self.count += 1
            return ()
        assert isinstance(msg, Tick)
        mean_m = self.total_m / self.count if self.count else 0.0
        out = Summary(stamp_ns=now_ns, tick_seq=msg.seq, count=self.count, mean_m=mean_m)
        self.total_m = 0.0
        self.count = 0
        return [("summary", out)]


def make_scaler(gain: float = 1.0, fail_at_seq: int = -1) -> Scaler:
    return Scaler(gain=gain, fail_at_seq=fail_at_seq)


def make_accumulator() -> Accumulator:
    return Accumulator()


async def sample_source(ctx: SourceContext) -> None:
    """100 Hz samples: 2 mm plus 10 µm Gaussian noise from the source's seeded rng."""
    period_ns = round(1e9 / SAMPLE_RATE_HZ)
    t_ns = ctx.now_ns()
    seq = 0
    while True:
        t_ns += period_ns
        await ctx.clock.sleep_until(t_ns)
        value_m = 2e-3 + 10e-6 * float(ctx.rng.standard_normal())
        await ctx.publish(Sample(stamp_ns=t_ns, seq=seq, value_m=value_m))
        seq += 1


async def summary_sink(ctx: SinkContext) -> None:
    """Consumes summaries (a stand-in for the robot); keeps nothing."""
    async for _msg in ctx:
        pass


def build_demo_graph(seed: int = 7, gain: float = 1000.0, fail_at_seq: int = -1) -> Graph:
    """The demo wiring: source, two actors, a timer and a sink."""
    graph = Graph(name="demo", seed=seed, config={"gain": gain})
    graph.source("sampler", topic="sample", msg_type=Sample, run=sample_source)
    graph.timer("tick", period_s=SUMMARY_PERIOD_S)
    graph.actor("scaler", make_scaler, capacity=SCALER_CAPACITY,
                inputs={"sample": "drop_oldest"}, outputs={"scaled": Scaled},
                config={"gain": gain, "fail_at_seq": fail_at_seq},
                supervision=restart(max_restarts=2, backoff_initial_s=0.05, backoff_max_s=0.2))
    graph.actor("accumulator", make_accumulator, capacity=ACCUMULATOR_CAPACITY,
                inputs={"scaled": "block", "tick": "block"}, outputs={"summary": Summary})
    graph.sink("robot", topic="summary", capacity=SINK_CAPACITY, policy="block", run=summary_sink)
    return graph


GOLDEN_DURATION_S = 5.0
GOLDEN_FAIL_AT_SEQ = 123  # the scaler fails once, so the golden file holds a restart


def write_golden(path: str) -> None:
    """Write the golden recording: 5 s of the demo graph, seed 7, one scaler restart."""
    from capsule_actors.runtime.kernel import simulate

    simulate(build_demo_graph(fail_at_seq=GOLDEN_FAIL_AT_SEQ), duration_s=GOLDEN_DURATION_S,
             record=path)
