"""The ``_rt/drops`` and ``_rt/supervision`` channels number their records 0, 1, 2, ...

MCAP's ``sequence`` is the per-channel counter a reader uses to see gaps
(docs/runtime.md: "MCAP sequence = the topic's counter from 0"). Before the
fix every supervision record had sequence 0 and the drops channel reused each
edge's own drop count, so two dropping edges wrote the same numbers.
"""

from __future__ import annotations

from pathlib import Path

from capsule_actors.runtime import Graph, restart, simulate
from capsule_actors.runtime.demo import Sample, Scaled
from capsule_actors.runtime.reading import read_recording
from tests.test_runtime_supervision import make_flaky, ticking_source


def _sequences(path: Path, topic: str) -> list[int]:
    return [m.sequence for m in read_recording(path).messages if m.topic == topic]


def test_supervision_records_are_numbered(tmp_path: Path) -> None:
    graph = Graph(name="flaky")
    graph.source("src", topic="in", msg_type=Sample, run=ticking_source)
    graph.actor("flaky", make_flaky, capacity=64, inputs={"in": "block"},
                outputs={"out": Scaled}, config={"bad": [3, 10, 20]},
                supervision=restart(max_restarts=5, backoff_initial_s=0.01))
    simulate(graph, duration_s=0.5, record=tmp_path / "r.mcap")
    assert _sequences(tmp_path / "r.mcap", "_rt/supervision") == [0, 1, 2]


class _Slow:
    """Consumes nothing useful; its inbox of 1 overflows at once (drop policies)."""

    accepts = (Sample,)

    def handle(self, msg, now_ns):  # type: ignore[no-untyped-def]
        return ()


def make_slow() -> _Slow:
    return _Slow()


async def _burst(ctx) -> None:  # type: ignore[no-untyped-def]
    for seq in range(4):  # same instant: the subscribers cannot run in between
        await ctx.publish(Sample(stamp_ns=ctx.now_ns(), seq=seq, value_m=0.0))


def test_drop_records_are_numbered_across_edges(tmp_path: Path) -> None:
    graph = Graph(name="drops")
    graph.source("src", topic="in", msg_type=Sample, run=_burst)
    graph.actor("a", make_slow, capacity=1, inputs={"in": "drop_newest"}, outputs={})
    graph.actor("b", make_slow, capacity=1, inputs={"in": "drop_newest"}, outputs={})
    result = simulate(graph, duration_s=0.1, record=tmp_path / "r.mcap")
    total = sum(result.drops.values())
    assert result.drops["in->a"] >= 2
    assert result.drops["in->b"] >= 2
    assert _sequences(tmp_path / "r.mcap", "_rt/drops") == list(range(total))
