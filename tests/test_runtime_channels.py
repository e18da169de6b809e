"""Overflow policies: counts, which messages survive, recorded drops, fault."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import pytest

from capsule_actors.errors import ChannelOverflow
from capsule_actors.messages import Message
from capsule_actors.runtime import Drop, Graph, SourceContext, simulate
from capsule_actors.runtime.codec import decode
from capsule_actors.runtime.demo import Sample, Scaled
from capsule_actors.runtime.reading import read_recording

BURST = 20
CAPACITY = 4


class Recorder:
    """Test actor: keeps the sequence numbers it consumed (shared list via config-free state)."""

    accepts = (Sample,)

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        assert isinstance(msg, Sample)
        return [("seen", Scaled(stamp_ns=now_ns, seq=msg.seq, value_m=msg.value_m))]


def make_recorder() -> Recorder:
    return Recorder()


async def burst_source(ctx: SourceContext) -> None:
    """Publishes BURST samples back to back at t = 1 ms; only 'block' can make it wait."""
    await ctx.clock.sleep_until(1_000_000)
    for seq in range(BURST):
        await ctx.publish(Sample(stamp_ns=ctx.now_ns(), seq=seq, value_m=float(seq)))


def _graph(policy: str) -> Graph:
    graph = Graph(name=f"burst-{policy}")
    graph.source("burst", topic="sample", msg_type=Sample, run=burst_source)
    graph.actor("taker", make_recorder, capacity=CAPACITY, inputs={"sample": policy},
                outputs={"seen": Scaled})
    return graph


def _seen_and_drops(path: Path) -> tuple[list[int], list[Drop]]:
    rec = read_recording(path)
    seen = [decode(Scaled, m.data).seq for m in rec.messages if m.topic == "seen"]
    drops = [decode(Drop, m.data) for m in rec.messages if m.topic == "_rt/drops"]
    return seen, drops  # type: ignore[return-value]


def test_block_loses_nothing(tmp_path: Path) -> None:
    result = simulate(_graph("block"), duration_s=1.0, record=tmp_path / "r.mcap")
    seen, drops = _seen_and_drops(tmp_path / "r.mcap")
    assert seen == list(range(BURST))
    assert drops == []
    assert result.drops == {"sample->taker": 0}


def test_drop_newest_keeps_the_first_capacity_messages(tmp_path: Path) -> None:
    result = simulate(_graph("drop_newest"), duration_s=1.0, record=tmp_path / "r.mcap")
    seen, drops = _seen_and_drops(tmp_path / "r.mcap")
    assert seen == list(range(CAPACITY))
    assert result.drops == {"sample->taker": BURST - CAPACITY}
    assert [d.topic_seq for d in drops] == list(range(CAPACITY, BURST))
    assert [d.dropped_total for d in drops] == list(range(1, BURST - CAPACITY + 1))
    assert {(d.policy, d.subscriber) for d in drops} == {("drop_newest", "taker")}


def test_drop_oldest_keeps_the_latest_capacity_messages(tmp_path: Path) -> None:
    result = simulate(_graph("drop_oldest"), duration_s=1.0, record=tmp_path / "r.mcap")
    seen, drops = _seen_and_drops(tmp_path / "r.mcap")
    assert seen == list(range(BURST - CAPACITY, BURST))
    assert result.drops == {"sample->taker": BURST - CAPACITY}
    assert [d.topic_seq for d in drops] == list(range(BURST - CAPACITY))


def test_fault_policy_raises_channel_overflow_and_records_it(tmp_path: Path) -> None:
    with pytest.raises(ChannelOverflow, match="'sample' -> 'taker'"):
        simulate(_graph("fault"), duration_s=1.0, record=tmp_path / "r.mcap")
    seen, drops = _seen_and_drops(tmp_path / "r.mcap")  # the file is finished even so
    # Only the messages that fitted can have been handled before the fault stopped the run.
    assert seen == list(range(len(seen)))
    assert len(seen) <= CAPACITY
    assert [(d.topic_seq, d.policy) for d in drops] == [(CAPACITY, "fault")]
