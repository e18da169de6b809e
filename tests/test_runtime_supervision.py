"""Supervision: restart with bounded backoff, then escalation to SystemFault."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path

import pytest

from capsule_actors.errors import SystemFault
from capsule_actors.messages import Message
from capsule_actors.runtime import Graph, SupervisionEvent, restart, simulate
from capsule_actors.runtime.codec import decode
from capsule_actors.runtime.demo import Sample, Scaled
from capsule_actors.runtime.graph import ESCALATE, Supervision
from capsule_actors.runtime.reading import read_recording
from capsule_actors.runtime.records import Consumed

PERIOD_NS = 10_000_000


class Flaky:
    """Raises on every sample whose seq is in ``bad``; state counts handled samples."""

    accepts = (Sample,)

    def __init__(self, bad: list[int]) -> None:
        self.bad = set(bad)
        self.handled = 0

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        assert isinstance(msg, Sample)
        if msg.seq in self.bad:
            raise ValueError(f"bad sample {msg.seq}")
        self.handled += 1
        return [("out", Scaled(stamp_ns=now_ns, seq=self.handled, value_m=msg.value_m))]


def make_flaky(bad: list[int]) -> Flaky:
    return Flaky(bad)


async def ticking_source(ctx) -> None:  # type: ignore[no-untyped-def]
    seq = 0
    while True:
        await ctx.clock.sleep_until((seq + 1) * PERIOD_NS)
        await ctx.publish(Sample(stamp_ns=ctx.now_ns(), seq=seq, value_m=0.0))
        seq += 1


def _graph(bad: list[int], supervision: Supervision) -> Graph:
    graph = Graph(name="flaky")
    graph.source("src", topic="in", msg_type=Sample, run=ticking_source)
    graph.actor("flaky", make_flaky, capacity=64, inputs={"in": "block"},
                outputs={"out": Scaled}, config={"bad": bad}, supervision=supervision)
    return graph


def _events(path: Path) -> tuple[list[SupervisionEvent], list[Consumed]]:
    rec = read_recording(path)
    events = [decode(SupervisionEvent, m.data) for m in rec.messages
              if m.topic == "_rt/supervision"]
    consumed = [decode(Consumed, m.data) for m in rec.messages
                if m.topic == "_rt/consumed/flaky"]
    return events, consumed  # type: ignore[return-value]


def test_backoff_doubles_and_is_capped() -> None:
    sup = restart(max_restarts=5, backoff_initial_s=0.01, backoff_max_s=0.03)
    assert [sup.backoff_s(n) for n in range(1, 6)] == [0.01, 0.02, 0.03, 0.03, 0.03]


def test_restart_waits_backoff_then_continues_with_a_fresh_instance(tmp_path: Path) -> None:
    sup = restart(max_restarts=2, backoff_initial_s=0.05, backoff_max_s=1.0)
    result = simulate(_graph([3, 40], sup), duration_s=1.0, record=tmp_path / "r.mcap")
    events, consumed = _events(tmp_path / "r.mcap")
    assert [(e.action, e.consumed_seq, e.attempt, e.backoff_s) for e in events] == [
        ("restart", 3, 1, 0.05), ("restart", 40, 2, 0.1)]
    assert "ValueError: bad sample 3" in events[0].error
    assert result.restarts == {"flaky": 2}
    # Sample 3 failed at 40 ms; nothing is consumed during the 50 ms backoff, then
    # the queued samples 4..8 are taken at 90 ms, in order, by the new instance.
    after = [c for c in consumed if c.seq > 3][:6]
    assert [c.stamp_ns for c in after] == [90_000_000] * 5 + [100_000_000]
    assert [c.topic_seq for c in after] == [4, 5, 6, 7, 8, 9]
    rec = read_recording(tmp_path / "r.mcap")
    outs = [decode(Scaled, m.data) for m in rec.messages if m.topic == "out"]
    assert [o.seq for o in outs[:5]] == [1, 2, 3, 1, 2]  # fresh state after the restart


def test_failure_after_max_restarts_escalates_to_system_fault(tmp_path: Path) -> None:
    sup = restart(max_restarts=1, backoff_initial_s=0.01, backoff_max_s=0.01)
    with pytest.raises(SystemFault, match="'flaky' failed at consumption 5 after 1 restart"):
        simulate(_graph([2, 5], sup), duration_s=1.0, record=tmp_path / "r.mcap")
    events, _ = _events(tmp_path / "r.mcap")
    assert [(e.action, e.consumed_seq) for e in events] == [("restart", 2), ("escalate", 5)]


def test_escalate_policy_faults_on_first_failure(tmp_path: Path) -> None:
    with pytest.raises(SystemFault, match="consumption 0 after 0 restart"):
        simulate(_graph([0], ESCALATE), duration_s=1.0)


def test_undeclared_output_topic_is_an_actor_failure() -> None:
    graph = _graph([], ESCALATE)
    graph.actors["flaky"] = replace(graph.actors["flaky"], outputs={"other": Scaled})
    with pytest.raises(SystemFault, match="undeclared topic 'out'"):
        simulate(graph, duration_s=0.1)
