"""Wiring validation: a bad graph refuses to start with a clear error."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from capsule_actors.messages import Distance
from capsule_actors.runtime import Graph, GraphError, simulate
from capsule_actors.runtime.demo import (
    Sample,
    Scaled,
    Summary,
    build_demo_graph,
    make_accumulator,
    make_scaler,
    sample_source,
    summary_sink,
)


def _base() -> Graph:
    graph = Graph(name="t")
    graph.source("sampler", topic="sample", msg_type=Sample, run=sample_source)
    return graph


def _missing_capacity(g: Graph) -> None:
    g.actor("scaler", make_scaler, inputs={"sample": "block"}, outputs={"scaled": Scaled})


def _type_mismatch(g: Graph) -> None:
    g.actor("acc", make_accumulator, capacity=4, inputs={"sample": "block"},
            outputs={"summary": Summary})


def _unknown_topic(g: Graph) -> None:
    g.actor("scaler", make_scaler, capacity=4, inputs={"nope": "block"},
            outputs={"scaled": Scaled})


def _bad_policy(g: Graph) -> None:
    g.actor("scaler", make_scaler, capacity=4, inputs={"sample": "drop_random"},
            outputs={"scaled": Scaled})


def _two_producers(g: Graph) -> None:
    g.actor("scaler", make_scaler, capacity=4, inputs={"sample": "block"},
            outputs={"sample": Sample})


def _sink_capacity(g: Graph) -> None:
    g.sink("robot", topic="sample", run=summary_sink)


def _zero_capacity(g: Graph) -> None:
    g.actor("scaler", make_scaler, capacity=0, inputs={"sample": "block"},
            outputs={"scaled": Scaled})


def _non_json_config(g: Graph) -> None:
    g.actor("scaler", make_scaler, capacity=4, inputs={"sample": "block"},
            outputs={"scaled": Scaled}, config={"gain": object()})


@pytest.mark.parametrize(("wire", "message"), [
    (_missing_capacity, "capacity is required"),
    (_type_mismatch, "carries Sample, but it accepts"),
    (_unknown_topic, "'nope' has no producer"),
    (_bad_policy, "policy 'drop_random'"),
    (_two_producers, "two producers"),
    (_sink_capacity, "capacity is required"),
    (_zero_capacity, "capacity 0"),
    (_non_json_config, "not JSON"),
])
def test_bad_wiring_refuses_to_start(wire: Callable[[Graph], None], message: str) -> None:
    graph = _base()
    wire(graph)
    with pytest.raises(GraphError, match=message):
        simulate(graph, duration_s=0.1)


def test_closures_and_duplicate_names_are_refused_when_declared() -> None:
    graph = _base()
    with pytest.raises(GraphError, match="not an importable module-level callable"):
        graph.actor("x", lambda: None, capacity=1, inputs={"sample": "block"})
    with pytest.raises(GraphError, match="declared twice"):
        graph.timer("sampler", period_s=0.1)
    with pytest.raises(GraphError, match="reserved prefix"):
        graph.timer("_rt/mine", period_s=0.1)


def test_source_publishing_the_wrong_type_is_a_system_fault() -> None:
    from capsule_actors.errors import SystemFault

    async def wrong(ctx) -> None:  # type: ignore[no-untyped-def]
        await ctx.publish(Distance(stamp_ns=0, seq=0, distance_m=0.0, found=False,
                                   window_m=0.0))

    graph = Graph(name="t")
    graph.source("bad", topic="sample", msg_type=Sample, run=wrong)
    with pytest.raises(SystemFault, match="Distance on 'sample'"):
        simulate(graph, duration_s=0.1)


def test_demo_graph_is_valid_and_described() -> None:
    graph = build_demo_graph()
    graph.validate()
    desc = graph.describe()
    assert desc["actors"]["scaler"]["factory"] == "capsule_actors.runtime.demo:make_scaler"
    assert desc["topics"]["tick"] == {"schema": "capsule_actors.runtime.records.Tick/v1",
                                      "producer": "tick"}
