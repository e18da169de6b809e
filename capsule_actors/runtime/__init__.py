"""The runtime kernel: messages codec, clocks, graph, kernel, recorder, replay.

See docs/runtime.md. Import from here; the submodules are the implementation.
"""

from capsule_actors.runtime.clock import (
    Clock,
    ScaledWallClock,
    VirtualClock,
    VirtualDeadlock,
    VirtualEventLoop,
    WallClock,
    run_virtual,
    run_wall,
)
from capsule_actors.runtime.codec import decode, encode, json_schema, schema_name
from capsule_actors.runtime.graph import (
    ESCALATE,
    POLICIES,
    Actor,
    Graph,
    GraphError,
    Supervision,
    restart,
)
from capsule_actors.runtime.kernel import (
    DriverContext,
    RunResult,
    SinkContext,
    SourceContext,
    run_graph,
    run_live,
    simulate,
)
from capsule_actors.runtime.reading import Recording, read_recording, recover_recording
from capsule_actors.runtime.recorder import Recorder, RecorderStats
from capsule_actors.runtime.records import Consumed, Drop, SupervisionEvent, Tick
from capsule_actors.runtime.replay import ReplayReport, replay_recording, verify_recording

__all__ = [
    "ESCALATE",
    "POLICIES",
    "Actor",
    "Clock",
    "Consumed",
    "DriverContext",
    "Drop",
    "Graph",
    "GraphError",
    "Recorder",
    "RecorderStats",
    "Recording",
    "ReplayReport",
    "RunResult",
    "ScaledWallClock",
    "SinkContext",
    "SourceContext",
    "Supervision",
    "SupervisionEvent",
    "Tick",
    "VirtualClock",
    "VirtualDeadlock",
    "VirtualEventLoop",
    "WallClock",
    "decode",
    "encode",
    "json_schema",
    "read_recording",
    "recover_recording",
    "replay_recording",
    "restart",
    "run_graph",
    "run_live",
    "run_virtual",
    "run_wall",
    "schema_name",
    "simulate",
    "verify_recording",
]
