"""Overflow events (Graph.overflow_topic): drops delivered as typed Drop messages.

Kernel level with test actors, then fault injection into the real supervisor: a
joint-state burst overflows its fault-policy inbox; the supervisor hears of it,
retracts along the shaft and faults, the run does not die of ChannelOverflow,
replay --verify reproduces every output and two same-seed runs are identical.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pytest
from capsule_actors.actors.supervisor import DROP_HOLD_NS, Supervisor

from capsule_actors.errors import ChannelOverflow
from capsule_actors.messages import (
    Distance,
    DistanceEstimate,
    JointCommand,
    JointState,
    Message,
    SafetyEvent,
)
from capsule_actors.procedure.machine import ProcedureStatus
from capsule_actors.runtime import Drop, Graph, GraphError, SourceContext, simulate
from capsule_actors.runtime.codec import decode
from capsule_actors.runtime.demo import Sample, Scaled
from capsule_actors.runtime.kernel import OVERFLOW_RESERVE
from capsule_actors.runtime.reading import read_recording
from capsule_actors.runtime.replay import verify_recording

BURST = 20
CAPACITY = 4
MS = 1_000_000


class Taker:
    """Test actor: echoes samples, reports every overflow event it hears of."""

    accepts = (Sample, Drop)

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        if isinstance(msg, Drop):
            return [("heard", Scaled(stamp_ns=now_ns, seq=msg.topic_seq,
                                     value_m=float(msg.dropped_total)))]
        assert isinstance(msg, Sample)
        return [("seen", Scaled(stamp_ns=now_ns, seq=msg.seq, value_m=msg.value_m))]


def make_taker() -> Taker:
    return Taker()


async def burst_source(ctx: SourceContext) -> None:
    """BURST samples back to back at t = 1 ms (no wait: the inbox overflows)."""
    await ctx.clock.sleep_until(MS)
    for seq in range(BURST):
        await ctx.publish(Sample(stamp_ns=ctx.now_ns(), seq=seq, value_m=float(seq)))


def _graph(policy: str, overflow: bool = True, edges: Any = None) -> Graph:
    g = Graph(name=f"overflow-{policy}")
    g.source("burst", topic="sample", msg_type=Sample, run=burst_source)
    if overflow:
        g.overflow_topic("overflow", edges=edges)
    g.actor("taker", make_taker, capacity=CAPACITY,
            inputs={"sample": policy, **({"overflow": "fault"} if overflow else {})},
            outputs={"seen": Scaled, "heard": Scaled})
    return g


def _topic(path: Path, topic: str, msg_type: type[Message]) -> list[Any]:
    return [decode(msg_type, m.data) for m in read_recording(path).messages if m.topic == topic]


def test_fault_policy_drop_is_heard_instead_of_ending_the_run(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    result = simulate(_graph("fault"), duration_s=0.1, record=path)  # no ChannelOverflow
    assert result.drops["sample->taker"] == BURST - CAPACITY
    events = _topic(path, "overflow", Drop)
    assert [(e.topic, e.subscriber, e.policy) for e in events] == \
        [("sample", "taker", "fault")] * (BURST - CAPACITY)
    assert [e.topic_seq for e in events] == list(range(CAPACITY, BURST))
    # The inbox was full: the taker heard of the last drop only (each newer event
    # superseded the queued one of the same edge), after the samples that fitted.
    assert [s.seq for s in _topic(path, "seen", Scaled)] == list(range(CAPACITY))
    heard = _topic(path, "heard", Scaled)
    assert [(h.seq, h.value_m) for h in heard] == [(BURST - 1, BURST - CAPACITY)]
    superseded = [d for d in _topic(path, "_rt/drops", Drop) if d.topic == "overflow"]
    assert len(superseded) == BURST - CAPACITY - 1
    # the taker's consumption of overflow events replays
    verify_recording(path, factories=[make_taker])


async def mixed_source(ctx: SourceContext) -> None:
    """Fill the inbox with latest-value samples, overflow the fault edge, then one more
    latest-value sample: it replaces the oldest while an overflow event sits in the
    reserved room (the inbox holds capacity + 1)."""
    await ctx.clock.sleep_until(MS)
    for seq in range(CAPACITY):
        await ctx.publish(Sample(stamp_ns=ctx.now_ns(), seq=seq, value_m=0.0), topic="latest")
    await ctx.publish(Sample(stamp_ns=ctx.now_ns(), seq=99, value_m=0.0), topic="sample")
    await ctx.publish(Sample(stamp_ns=ctx.now_ns(), seq=CAPACITY, value_m=0.0), topic="latest")


def test_drop_oldest_while_an_overflow_event_is_queued(tmp_path: Path) -> None:
    g = Graph(name="mixed")
    g.driver("src", mixed_source, outputs={"sample": Sample, "latest": Sample})
    g.overflow_topic("overflow")
    g.actor("taker", make_taker, capacity=CAPACITY,
            inputs={"sample": "fault", "latest": "drop_oldest", "overflow": "fault"},
            outputs={"seen": Scaled, "heard": Scaled})
    path = tmp_path / "m.mcap"
    result = simulate(g, duration_s=0.1, record=path)
    assert result.drops == {"sample->taker": 1, "latest->taker": 1, "overflow->taker": 0}
    assert [s.seq for s in _topic(path, "seen", Scaled)] == list(range(1, CAPACITY + 1))
    assert len(_topic(path, "heard", Scaled)) == 2  # both drops heard
    verify_recording(path, factories=[make_taker])


def test_without_an_overflow_topic_fault_still_raises(tmp_path: Path) -> None:
    with pytest.raises(ChannelOverflow, match="'sample' -> 'taker'"):
        simulate(_graph("fault", overflow=False), duration_s=0.1, record=tmp_path / "r.mcap")


def test_only_selected_edges_and_policies_are_published(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    g = Graph(name="selected")
    g.source("burst", topic="sample", msg_type=Sample, run=burst_source)
    g.overflow_topic("overflow", policies=("fault",))
    g.actor("taker", make_taker, capacity=CAPACITY,
            inputs={"sample": "drop_oldest", "overflow": "drop_newest"},
            outputs={"seen": Scaled, "heard": Scaled})
    simulate(g, duration_s=0.1, record=path)
    assert _topic(path, "overflow", Drop) == []  # drop_oldest is not selected
    assert len(_topic(path, "_rt/drops", Drop)) == BURST - CAPACITY
    with pytest.raises(ChannelOverflow):  # an edge outside `edges` is not heard either
        simulate(_graph("fault", edges=()), duration_s=0.1)


def test_overflow_topic_wiring_is_validated() -> None:
    with pytest.raises(GraphError, match="needs policy"):
        g = Graph(name="bad")
        g.source("burst", topic="sample", msg_type=Sample, run=burst_source)
        g.overflow_topic("overflow")
        g.actor("taker", make_taker, capacity=CAPACITY,
                inputs={"sample": "fault", "overflow": "block"}, outputs={"seen": Scaled})
        g.validate()
    with pytest.raises(GraphError, match="no edge"):
        _graph("fault", edges=("sample->nobody",)).validate()
    with pytest.raises(GraphError, match="policy 'block'"):
        _graph("block", edges=("sample->taker",)).validate()
    g = Graph(name="twice")
    g.overflow_topic("overflow")
    with pytest.raises(GraphError, match="already has"):
        g.overflow_topic("overflow2")
    with pytest.raises(GraphError, match="subset"):
        Graph(name="p").overflow_topic("overflow", policies=("block",))
    with pytest.raises(GraphError, match="declared twice"):
        g.timer("overflow", period_s=1.0)


# ------------------------------------------------------------------ the supervisor


def _js(t_ns: int) -> JointState:
    return JointState(stamp_ns=t_ns, theta1_rad=-0.8, theta2_rad=0.1, d3_m=5e-3, theta4_rad=0.0)


SUPERVISOR_CAPACITY = 16
JOINT_BURST = 40  # a device dumping its backlog at once: 24 more than the inbox holds
BURST_AT_NS = 300 * MS


def make_supervisor() -> Supervisor:
    return Supervisor()


async def bursting_robot(ctx: Any) -> None:
    """100 Hz joint states; at 300 ms a backlog of JOINT_BURST arrives at once."""
    t_ns = 0
    for _ in range(100):
        t_ns += 10 * MS
        await ctx.clock.sleep_until(t_ns)
        await ctx.publish(_js(t_ns), topic="joint_state")
        if t_ns == BURST_AT_NS:
            for _ in range(JOINT_BURST):
                await ctx.publish(_js(t_ns), topic="joint_state")


async def robot_sink(ctx: Any) -> None:
    async for _msg in ctx:
        pass


def _supervised_graph(seed: int = 3) -> Graph:
    g = Graph(name="supervisor-overflow", seed=seed)
    g.timer("safety_tick", period_s=0.01, phase_s=0.005)
    g.source("joints", topic="joint_state", msg_type=JointState, run=bursting_robot)
    g.sink("robot", topic="robot_command", capacity=64, run=robot_sink)
    g.sink("monitor", topic="safety_event", capacity=64, run=robot_sink)
    g.overflow_topic("overflow", edges=("joint_state->supervisor",))
    g.actor("supervisor", make_supervisor, capacity=SUPERVISOR_CAPACITY,
            inputs={"joint_state": "fault", "safety_tick": "drop_oldest", "overflow": "fault"},
            outputs={"robot_command": JointCommand, "safety_event": SafetyEvent})
    return g


def test_joint_state_burst_makes_the_supervisor_retract_and_fault(tmp_path: Path) -> None:
    path = tmp_path / "burst.mcap"
    result = simulate(_supervised_graph(), duration_s=1.0, record=path)
    assert result.drops["joint_state->supervisor"] == JOINT_BURST + 1 - SUPERVISOR_CAPACITY
    events = _topic(path, "safety_event", SafetyEvent)
    assert [(e.level, e.reason) for e in events] == [("fault", "channel_overflow")]
    assert events[0].stamp_ns == BURST_AT_NS
    assert "joint_state -> supervisor" in events[0].detail
    commands = _topic(path, "robot_command", JointCommand)
    assert [c.source for c in commands] == ["supervisor:retract"]
    assert commands[0].d3_m == pytest.approx(5e-3 - 2e-3)  # backed out along the shaft
    assert commands[0].stamp_ns == BURST_AT_NS
    report = verify_recording(path, factories=[make_supervisor])
    assert report.consumed["supervisor"] > 0
    assert report.outputs_compared["supervisor"] == 2


def test_same_seed_same_overflow_reaction(tmp_path: Path) -> None:
    runs = []
    for name in ("a.mcap", "b.mcap"):
        simulate(_supervised_graph(), duration_s=1.0, record=tmp_path / name)
        runs.append([(m.topic, m.sequence, m.log_time_ns, m.data)
                     for m in read_recording(tmp_path / name).messages])
    assert runs[0] == runs[1]
    assert any(topic == "overflow" for topic, *_ in runs[0])


def _fresh(sup: Supervisor, t_ns: int) -> list[tuple[str, Message]]:
    """A joint state and a 1 mm distance at ``t_ns``: every other interlock is clear."""
    out = list(sup.handle(Distance(stamp_ns=t_ns, seq=0, distance_m=1e-3, found=True,
                                   window_m=0.5e-3), t_ns))
    out += sup.handle(DistanceEstimate(stamp_ns=t_ns, distance_m=1e-3, velocity_m_s=0.0,
                                       sigma_m=1e-6), t_ns)
    out += sup.handle(_js(t_ns), t_ns)
    return out


def _ascan_drop(t_ns: int, seq: int) -> Drop:
    return Drop(stamp_ns=t_ns, topic="ascan", topic_seq=seq, subscriber="tracker",
                policy="drop_oldest", dropped_total=seq)


def _safety(out: list[tuple[str, Message]]) -> list[tuple[str, str]]:
    return [(m.level, m.reason) for tp, m in out if isinstance(m, SafetyEvent)]


def _run(sup: Supervisor, t0_ns: int, t1_ns: int) -> list[tuple[str, Message]]:
    """Fresh inputs every 10 ms over ``[t0_ns, t1_ns)``."""
    out: list[tuple[str, Message]] = []
    for t_ns in range(t0_ns, t1_ns, 10 * MS):
        out += _fresh(sup, t_ns)
    return out


def test_supervisor_holds_on_an_ascan_drop_only_while_guarded() -> None:
    sup = Supervisor(hold_on_drop_topics=("ascan",))
    t = 10 * MS
    _fresh(sup, t)
    assert _safety(sup.handle(_ascan_drop(t, 1), t)) == []  # not guarded: nothing
    assert _safety(_run(sup, t, t + DROP_HOLD_NS + 20 * MS)) == []
    t += DROP_HOLD_NS + 20 * MS  # that drop is old by the time the guard is armed
    sup.handle(ProcedureStatus(stamp_ns=t, phase="running", step="cleaning",
                               step_states=("running",) * 7, distance_guarded=True), t)
    assert _safety(_fresh(sup, t)) == []
    out = list(sup.handle(_ascan_drop(t, 2), t))
    assert _safety(out) == [("warn", "channel_drop")]
    assert [m.source for tp, m in out if tp == "robot_command"] == ["supervisor:hold"]
    assert _safety(_run(sup, t + 10 * MS, t + DROP_HOLD_NS)) == []  # still holding
    assert _safety(_run(sup, t + DROP_HOLD_NS, t + DROP_HOLD_NS + 20 * MS)) == \
        [("info", "clear")]
    other = Drop(stamp_ns=t, topic="joint_state", topic_seq=1, subscriber="controller",
                 policy="drop_oldest", dropped_total=1)
    assert _safety(sup.handle(other, t + DROP_HOLD_NS + 20 * MS)) == []
    assert sup.drops_seen == 3


def test_the_capsule_wiring_routes_safety_drops_to_the_supervisor() -> None:
    from capsule_actors.drivers.sim.scenario import load_scenario
    from capsule_actors.drivers.sim.world import SimWorld

    from capsule_actors.wiring import OVERFLOW_EDGES, Monitor, RunOptions, build_graph

    scenario = load_scenario(None)
    g = build_graph(scenario, SimWorld.from_scenario(scenario, lambda: 0),
                    RunOptions(seed=1), Monitor())
    assert g.overflow is not None
    assert g.overflow.edges == OVERFLOW_EDGES
    assert len(OVERFLOW_EDGES) <= OVERFLOW_RESERVE
    assert [a for a in g.actors.values() if "overflow" in a.inputs] == [g.actors["supervisor"]]
    for key in OVERFLOW_EDGES:
        topic, sub = key.split("->")
        assert topic in g.actors[sub].inputs
