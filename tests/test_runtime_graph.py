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


class Echo:
    """Answers each Sample with a Scaled of the same seq (stands in for a controller)."""

    accepts = (Sample,)

    def handle(self, msg, now_ns):  # type: ignore[no-untyped-def]
        return [("cmd", Scaled(stamp_ns=now_ns, seq=msg.seq, value_m=msg.value_m))]


def make_echo() -> Echo:
    return Echo()


def test_a_driver_with_inputs_and_outputs_closes_a_loop(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A simulated device: publishes state on two topics, consumes commands, one inbox."""
    got: list[tuple[str, int]] = []

    async def device(ctx) -> None:  # type: ignore[no-untyped-def]
        for seq in range(3):
            await ctx.clock.sleep_until((seq + 1) * 1_000_000)
            await ctx.publish(Sample(stamp_ns=ctx.now_ns(), seq=seq, value_m=0.0), topic="state")
            await ctx.publish(Summary(stamp_ns=ctx.now_ns(), tick_seq=seq, count=0, mean_m=0.0),
                              topic="status")
            topic, cmd = await ctx.receive_with_topic()
            got.append((topic, cmd.seq))
        with pytest.raises(TypeError, match="not one of its outputs"):
            await ctx.publish(Sample(stamp_ns=0, seq=0, value_m=0.0), topic="cmd")

    graph = Graph(name="loop")
    graph.driver("device", device, outputs={"state": Sample, "status": Summary},
                 inputs={"cmd": "block"}, capacity=2)
    graph.actor("echo", make_echo, capacity=2, inputs={"state": "block"},
                outputs={"cmd": Scaled})
    result = simulate(graph, duration_s=0.1, record=tmp_path / "loop.mcap")
    assert got == [("cmd", 0), ("cmd", 1), ("cmd", 2)]
    assert result.published == {"cmd": 3, "state": 3, "status": 3}
    from capsule_actors.runtime import verify_recording

    assert verify_recording(tmp_path / "loop.mcap", factories=[make_echo]).consumed == {"echo": 3}


def test_driver_wiring_is_validated() -> None:
    async def nothing(ctx) -> None:  # type: ignore[no-untyped-def]
        return None

    graph = _base()
    graph.driver("idle", nothing)
    with pytest.raises(GraphError, match="neither inputs nor outputs"):
        graph.validate()
    graph = _base()
    graph.driver("robot", nothing, inputs={"sample": "block"})
    with pytest.raises(GraphError, match="'robot': inbox capacity is required"):
        graph.validate()


def test_the_project_factory_table_resolves_with_typed_configs() -> None:
    from capsule_actors.runtime.graph import PROJECT_FACTORIES, project_factories

    table = project_factories()
    assert sorted(table) == sorted(PROJECT_FACTORIES)
    supervisor = table["capsule_actors.actors.supervisor:Supervisor"]
    assert supervisor.validated_config({"hold_on_drop_topics": ["ascan"]})
    with pytest.raises(GraphError, match="typed config"):
        supervisor.validated_config({"hold_on_drop_topics": "ascan"})
