"""The wiring: one :class:`Graph` declares actors, topics, timers and drivers.

A topic has exactly one producer (an actor output, a driver output or a
timer) and one message type. Subscribers (actors and drivers) each declare, per topic, the
overflow policy of the edge into their single bounded inbox. :meth:`Graph.validate`
checks the structure; :func:`~capsule_actors.runtime.kernel.run_graph` also
instantiates each actor and checks the types it ``accepts``. Any problem
raises :class:`GraphError` before anything runs.
"""

from __future__ import annotations

import functools
import importlib
import json
import operator
import types
from collections.abc import Awaitable, Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol

from capsule_actors.errors import ScenarioError
from capsule_actors.messages import Message
from capsule_actors.runtime.codec import schema_name
from capsule_actors.runtime.records import RUNTIME_TOPIC_PREFIX, Drop, Tick

if TYPE_CHECKING:
    from capsule_actors.runtime.kernel import DriverContext

Policy = Literal["block", "drop_oldest", "drop_newest", "fault"]
POLICIES: tuple[str, ...] = ("block", "drop_oldest", "drop_newest", "fault")
MAX_CAPACITY = 65_536  # an inbox deeper than this is a design error, not a buffer
MAX_RESTARTS_LIMIT = 100
DROPPING_POLICIES: tuple[str, ...] = ("drop_oldest", "drop_newest", "fault")
# Producer name of the overflow topic: the kernel itself (the reserved prefix
# means no actor, driver or timer can claim it).
OVERFLOW_PRODUCER = RUNTIME_TOPIC_PREFIX + "kernel"
# What a subscriber of the overflow topic may declare for when even the room
# reserved for overflow events is full: end the run, or count the lost event.
OVERFLOW_SUBSCRIBER_POLICIES: tuple[str, ...] = ("fault", "drop_newest")


class GraphError(ScenarioError):
    """The wiring is invalid; the run refuses to start (CLI exit 2)."""


class Actor(Protocol):
    """What the runtime calls. State lives in the object; no I/O, no clock reads.

    ``accepts`` lists the message types the handler takes; ``handle`` returns
    the (topic, message) pairs to publish, in order. It must be a pure function
    of the actor's state, the message and ``now_ns``.
    """

    accepts: tuple[type[Message], ...]

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]: ...


DriverFn = Callable[["DriverContext"], Awaitable[None]]


@dataclass(frozen=True)
class Supervision:
    """Per-actor failure policy.

    ``restart``: after the n-th failure (n <= ``max_restarts``) wait
    ``min(backoff_initial_s * 2**(n-1), backoff_max_s)`` and continue with a
    fresh instance from the factory; the next failure escalates.
    ``escalate``: the first failure raises :class:`~capsule_actors.errors.SystemFault`.
    """

    policy: Literal["restart", "escalate"] = "escalate"
    max_restarts: int = 3
    backoff_initial_s: float = 0.01
    backoff_max_s: float = 1.0

    def backoff_s(self, restart_number: int) -> float:
        assert restart_number >= 1, restart_number
        return min(self.backoff_initial_s * 2 ** (restart_number - 1), self.backoff_max_s)


ESCALATE = Supervision()


def restart(max_restarts: int = 3, backoff_initial_s: float = 0.01,
            backoff_max_s: float = 1.0) -> Supervision:
    """Shorthand for a restart-with-bounded-backoff :class:`Supervision`."""
    return Supervision("restart", max_restarts, backoff_initial_s, backoff_max_s)


@dataclass(frozen=True)
class ActorSpec:
    name: str
    factory: str  # "module:qualname" of a callable(**config) -> Actor
    config: Mapping[str, Any]
    capacity: int | None
    inputs: Mapping[str, str]  # topic -> overflow policy
    outputs: Mapping[str, type[Message]]  # topic -> type
    supervision: Supervision
    offload: bool = False  # live runs: the handler runs in a worker thread


@dataclass(frozen=True)
class TimerSpec:
    topic: str
    period_ns: int
    phase_ns: int


@dataclass(frozen=True)
class DriverSpec:
    """An I/O edge task: publishes ``outputs``, consumes ``inputs`` through one inbox."""

    name: str
    run: DriverFn
    outputs: Mapping[str, type[Message]]
    inputs: Mapping[str, str]  # topic -> overflow policy
    capacity: int | None


@dataclass(frozen=True)
class OverflowSpec:
    """Drops delivered as :class:`~capsule_actors.runtime.records.Drop` messages on ``topic``.

    A drop on an edge is published when its policy is in ``policies`` and,
    if ``edges`` is given, its ``"topic->subscriber"`` key is in ``edges``.
    """

    topic: str
    policies: tuple[str, ...]
    edges: tuple[str, ...] | None

    def selects(self, edge_key: str, policy: str) -> bool:
        return policy in self.policies and (self.edges is None or edge_key in self.edges)


@dataclass
class Graph:
    """The whole system's wiring, declared in one place.

    ``seed`` drives every source's ``numpy.random.Generator``; ``config`` is
    recorded verbatim in the run metadata (must be JSON-serialisable).
    """

    name: str
    seed: int = 0
    config: Mapping[str, Any] = field(default_factory=dict)
    actors: dict[str, ActorSpec] = field(default_factory=dict)
    timers: dict[str, TimerSpec] = field(default_factory=dict)
    drivers: dict[str, DriverSpec] = field(default_factory=dict)
    overflow: OverflowSpec | None = None

    def actor(self, name: str, factory: Callable[..., Actor] | str, *,
              capacity: int | None = None, inputs: Mapping[str, str],
              outputs: Mapping[str, type[Message]] | None = None,
              config: Mapping[str, Any] | None = None,
              supervision: Supervision = ESCALATE, offload: bool = False) -> None:
        """Declare an actor built by ``factory(**config)`` (a module-level callable).

        ``offload``: on the wall clock its handler runs in a worker thread
        (CPU-heavy fits), one message at a time as always; on the virtual clock
        inline (:mod:`capsule_actors.runtime.offload`). Outputs do not depend on it.
        """
        self._claim(name)
        self.actors[name] = ActorSpec(name, factory_ref(factory), dict(config or {}), capacity,
                                      dict(inputs), dict(outputs or {}), supervision,
                                      bool(offload))

    def driver(self, name: str, run: DriverFn, *,
               outputs: Mapping[str, type[Message]] | None = None,
               inputs: Mapping[str, str] | None = None, capacity: int | None = None) -> None:
        """Declare a driver: ``await run(ctx)`` may publish ``outputs`` and receive ``inputs``.

        A driver with inputs needs an inbox ``capacity``. Drivers are not
        replayed: what they publish is recorded input.
        """
        self._claim(name)
        self.drivers[name] = DriverSpec(name, run, dict(outputs or {}), dict(inputs or {}),
                                        capacity)

    def source(self, name: str, *, topic: str, msg_type: type[Message], run: DriverFn) -> None:
        """A driver with one output: ``await run(ctx)`` publishes ``msg_type`` on ``topic``."""
        self.driver(name, run, outputs={topic: msg_type})

    def timer(self, topic: str, *, period_s: float, phase_s: float = 0.0) -> None:
        """Declare a timer publishing :class:`Tick` on ``topic`` every ``period_s``."""
        self._claim(topic)
        period_ns = round(period_s * 1e9)
        phase_ns = round(phase_s * 1e9)
        if period_ns <= 0 or phase_ns < 0:
            raise GraphError(f"timer {topic!r}: period must be > 0 and phase >= 0")
        self.timers[topic] = TimerSpec(topic, period_ns, phase_ns)

    def overflow_topic(self, topic: str, *, policies: Iterable[str] = DROPPING_POLICIES,
                       edges: Iterable[str] | None = None) -> None:
        """Publish every selected drop as a :class:`Drop` message on ``topic``.

        The kernel is the topic's producer. Subscribers (actors or drivers)
        name ``topic`` in their inputs like any other; its events get room
        reserved beyond the inbox capacity (``OVERFLOW_RESERVE`` per inbox), so
        an actor whose own inbox is full still hears of its drops. Their edge
        policy (``"fault"`` or ``"drop_newest"``) says what happens when even
        that room is full. A ``fault``-policy drop delivered to at least one
        subscriber does not end the run (the subscriber reacts); one nobody
        hears of still raises ``ChannelOverflow``. Drops of overflow events
        are never published again. ``edges`` limits delivery to those
        ``"topic->subscriber"`` edges (checked at validation); at most one
        overflow topic per graph.
        """
        self._claim(topic)
        if self.overflow is not None:
            raise GraphError(f"overflow topic {topic!r}: the graph already has "
                             f"{self.overflow.topic!r}")
        chosen = tuple(policies)
        if not chosen or any(p not in DROPPING_POLICIES for p in chosen):
            raise GraphError(f"overflow topic {topic!r}: policies {chosen!r} must be a non-empty "
                             f"subset of {DROPPING_POLICIES}")
        self.overflow = OverflowSpec(topic, chosen, None if edges is None else tuple(edges))

    def sink(self, name: str, *, topic: str, capacity: int | None = None,
             policy: str = "block", run: DriverFn) -> None:
        """A driver with one input: ``await run(ctx)`` consumes ``topic`` via ``ctx.receive()``."""
        self.driver(name, run, inputs={topic: policy}, capacity=capacity)

    def _claim(self, name: str) -> None:
        if not name or name.startswith(RUNTIME_TOPIC_PREFIX):
            raise GraphError(f"name {name!r} is empty or uses the reserved prefix")
        if (name in self.actors or name in self.drivers or name in self.timers
                or (self.overflow is not None and name == self.overflow.topic)):
            raise GraphError(f"name {name!r} declared twice")

    # ------------------------------------------------------------- validation

    def topic_types(self) -> dict[str, tuple[type[Message], str]]:
        """topic -> (message type, producer name); raises on a second producer."""
        topics: dict[str, tuple[type[Message], str]] = {}

        def add(topic: str, msg_type: type[Message], producer: str) -> None:
            if topic.startswith(RUNTIME_TOPIC_PREFIX):
                raise GraphError(f"{producer}: topic {topic!r} uses the reserved prefix")
            if topic in topics:
                raise GraphError(f"topic {topic!r} has two producers: "
                                 f"{topics[topic][1]!r} and {producer!r}")
            if not (isinstance(msg_type, type) and issubclass(msg_type, Message)):
                raise GraphError(f"{producer}: topic {topic!r} type {msg_type!r} is not a Message")
            topics[topic] = (msg_type, producer)

        for timer in self.timers.values():
            add(timer.topic, Tick, timer.topic)
        if self.overflow is not None:
            add(self.overflow.topic, Drop, OVERFLOW_PRODUCER)
        for drv in self.drivers.values():
            for topic, msg_type in drv.outputs.items():
                add(topic, msg_type, drv.name)
        for spec in self.actors.values():
            for topic, msg_type in spec.outputs.items():
                add(topic, msg_type, spec.name)
        return topics

    def validate(self) -> None:
        """Check capacities, policies, topics and factories; raise :class:`GraphError`."""
        topics = self.topic_types()
        for spec in self.actors.values():
            _check_capacity(spec.name, spec.capacity)
            if not spec.inputs:
                raise GraphError(f"actor {spec.name!r} has no inputs")
            for topic, policy in spec.inputs.items():
                _check_edge(spec.name, topic, policy, topics)
            _check_supervision(spec.name, spec.supervision)
            resolve_factory(spec.factory)
            try:
                json.dumps(spec.config, sort_keys=True)
            except TypeError as exc:
                raise GraphError(f"actor {spec.name!r}: config is not JSON: {exc}") from exc
        for drv in self.drivers.values():
            if not drv.inputs and not drv.outputs:
                raise GraphError(f"driver {drv.name!r} has neither inputs nor outputs")
            if drv.inputs:
                _check_capacity(drv.name, drv.capacity)
            for topic, policy in drv.inputs.items():
                _check_edge(drv.name, topic, policy, topics)
        try:
            json.dumps(self.config, sort_keys=True)
        except TypeError as exc:
            raise GraphError(f"graph config is not JSON: {exc}") from exc
        self._validate_overflow()

    def _validate_overflow(self) -> None:
        spec = self.overflow
        if spec is None:
            return
        edges: dict[str, str] = {}
        for name, inputs in [*((a.name, a.inputs) for a in self.actors.values()),
                             *((d.name, d.inputs) for d in self.drivers.values())]:
            for topic, policy in inputs.items():
                if topic == spec.topic:
                    if policy not in OVERFLOW_SUBSCRIBER_POLICIES:
                        raise GraphError(f"{name!r}: overflow topic {topic!r} needs policy "
                                         f"{' or '.join(OVERFLOW_SUBSCRIBER_POLICIES)} "
                                         f"(no waiting inside a drop), got {policy!r}")
                else:
                    edges[f"{topic}->{name}"] = policy
        for key in spec.edges or ():
            if key not in edges:
                raise GraphError(f"overflow topic {spec.topic!r}: no edge {key!r}")
            if edges[key] not in spec.policies:
                raise GraphError(f"overflow topic {spec.topic!r}: edge {key!r} has policy "
                                 f"{edges[key]!r}, not one of {spec.policies}")

    def check_accepts(self, name: str, actor: Actor) -> None:
        """Refuse an actor instance whose ``accepts`` misses one of its input types."""
        accepts = getattr(actor, "accepts", None)
        if not isinstance(accepts, tuple) or not accepts:
            raise GraphError(f"actor {name!r}: 'accepts' must be a non-empty tuple of types")
        if not callable(getattr(actor, "handle", None)):
            raise GraphError(f"actor {name!r}: no handle(msg, now_ns) method")
        topics = self.topic_types()
        for topic in self.actors[name].inputs:
            msg_type = topics[topic][0]
            if not issubclass(msg_type, accepts):
                raise GraphError(f"actor {name!r}: input {topic!r} carries {msg_type.__name__}, "
                                 f"but it accepts {[t.__name__ for t in accepts]}")

    def describe(self) -> dict[str, Any]:
        """JSON-able description, recorded in every run's metadata; replay reads it."""
        topics = self.topic_types()
        return {
            "name": self.name,
            "seed": self.seed,
            "config": self.config,
            "topics": {t: {"schema": schema_name(m), "producer": p}
                       for t, (m, p) in sorted(topics.items())},
            "actors": {a.name: {"factory": a.factory, "config": a.config,
                                "capacity": a.capacity, "inputs": dict(a.inputs),
                                "outputs": sorted(a.outputs),
                                "supervision": vars(a.supervision)}
                       for a in self.actors.values()},
            "drivers": {d.name: {"outputs": sorted(d.outputs), "inputs": dict(d.inputs),
                                 "capacity": d.capacity} for d in self.drivers.values()},
            "timers": {t.topic: {"period_ns": t.period_ns, "phase_ns": t.phase_ns}
                       for t in self.timers.values()},
            **({} if self.overflow is None else {"overflow": {
                "topic": self.overflow.topic, "policies": list(self.overflow.policies),
                "edges": None if self.overflow.edges is None else list(self.overflow.edges)}}),
        }


def factory_ref(factory: Callable[..., Actor] | str) -> str:
    """``"module:qualname"`` of a module-level factory, checked to resolve back to it."""
    if isinstance(factory, str):
        resolve_factory(factory)
        return factory
    ref = f"{factory.__module__}:{factory.__qualname__}"
    if "<" in ref or resolve_factory(ref) is not factory:
        raise GraphError(f"factory {ref} is not an importable module-level callable "
                         "(replay must rebuild the actor from its name)")
    return ref


def resolve_factory(ref: str) -> Callable[..., Actor]:
    """Import ``"module:qualname"``; raise :class:`GraphError` if it does not resolve."""
    module_name, sep, qualname = ref.partition(":")
    if not sep or not module_name or not qualname:
        raise GraphError(f"factory {ref!r} is not 'module:qualname'")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as exc:
        raise GraphError(f"factory {ref!r}: cannot import {module_name!r}: {exc}") from exc
    for part in qualname.split("."):
        obj = getattr(obj, part, None)
    if not callable(obj):
        raise GraphError(f"factory {ref!r} does not name a callable")
    return obj


# The project's actor factories, the only ones a recording may name. Replay looks a
# recorded "module:qualname" up in this table and nowhere else: it imports these fixed
# modules (never a name read from a file) and takes one attribute of each.
PROJECT_FACTORIES: tuple[str, ...] = (
    "capsule_actors.actors.acquisition:Acquisition",
    "capsule_actors.actors.tracker:Tracker",
    "capsule_actors.actors.smoother:Smoother",
    "capsule_actors.actors.controller:Controller",
    "capsule_actors.actors.supervisor:Supervisor",
    "capsule_actors.actors.procedure:Procedure",
    "capsule_actors.actors.calibrator:Calibrator",
    "capsule_actors.actors.modeler:Modeler",
    "capsule_actors.actors.planner:Planner",
    "capsule_actors.runtime.demo:make_scaler",
    "capsule_actors.runtime.demo:make_accumulator",
    "capsule_actors.runtime.bench:make_passthrough",
)


@dataclass(frozen=True)
class RecordableFactory:
    """A factory replay may call, with the typed config its signature declares."""

    ref: str
    factory: Callable[..., Actor]
    config_type: type  # msgspec Struct built from the signature (unknown keys refused)

    def validated_config(self, config: Any) -> dict[str, Any]:
        """``config`` checked against the factory's typed parameters; GraphError if not."""
        import msgspec

        if config is None:
            config = {}
        if not isinstance(config, dict):
            raise GraphError(f"factory {self.ref!r}: recorded config is not an object")
        try:
            msgspec.convert(config, self.config_type, strict=True)
        except msgspec.ValidationError as exc:
            raise GraphError(f"factory {self.ref!r}: recorded config does not fit its "
                             f"typed config: {exc}") from exc
        return dict(config)


def recordable_factory(factory: Callable[..., Actor]) -> RecordableFactory:
    """The table entry of ``factory`` (a module-level function or actor class)."""
    import inspect
    import typing

    import msgspec

    ref = factory_ref(factory)
    is_actor_class = (isinstance(factory, type) and hasattr(factory, "handle")
                      and hasattr(factory, "accepts"))
    if not (is_actor_class or isinstance(factory, types.FunctionType)):
        raise GraphError(f"factory {ref!r} is neither a Python function nor an actor class")
    target = factory.__init__ if isinstance(factory, type) else factory  # type: ignore[misc]
    hints = typing.get_type_hints(target)
    fields: list[Any] = []
    for name, param in inspect.signature(factory).parameters.items():
        if param.kind not in (param.POSITIONAL_OR_KEYWORD, param.KEYWORD_ONLY):
            raise GraphError(f"factory {ref!r}: parameter {name!r} is not a plain keyword")
        kind = _json_type(hints.get(name, Any))
        fields.append((name, kind) if param.default is param.empty
                      else (name, kind, param.default))
    config_type = msgspec.defstruct(f"{factory.__qualname__}Config", fields,
                                    forbid_unknown_fields=True)
    return RecordableFactory(ref, factory, config_type)


def _json_type(kind: Any) -> Any:
    """A parameter type as JSON gives it: tuples arrive as lists."""
    import typing

    origin = typing.get_origin(kind)
    if origin is tuple:
        args = typing.get_args(kind)
        return list[args[0]] if len(args) == 2 and args[1] is Ellipsis else list[Any]
    if origin in (types.UnionType, typing.Union):
        members = list(dict.fromkeys(_json_type(a) for a in typing.get_args(kind)))
        return functools.reduce(operator.or_, members)
    return kind


@functools.cache
def project_factories() -> dict[str, RecordableFactory]:
    """:data:`PROJECT_FACTORIES` resolved: recorded name -> factory and typed config."""
    table: dict[str, RecordableFactory] = {}
    for ref in PROJECT_FACTORIES:
        module_name, _, attribute = ref.partition(":")
        assert "." not in attribute, ref  # one attribute, no walk
        factory = getattr(importlib.import_module(module_name), attribute)
        entry = recordable_factory(factory)
        assert entry.ref == ref, (entry.ref, ref)
        table[ref] = entry
    return table


def resolve_recorded_factory(ref: str, extra: Iterable[Callable[..., Actor]] = ()
                             ) -> RecordableFactory:
    """The factory a recording names, looked up in the project's table (or ``extra``).

    A recording is data: its graph may name any ``module:qualname``, and calling
    ``subprocess:run`` with the recorded config would run a command. Nothing
    named by the file is imported, walked or called: ``ref`` is a key into
    :func:`project_factories` plus the ``extra`` factories the calling program
    passes itself (e.g. a test module's actors).

    Raises
    ------
    GraphError
        ``ref`` is not in the table (a bad file: exit 2).
    """
    entry = project_factories().get(ref)
    if entry is None:
        extras = {e.ref: e for e in map(recordable_factory, extra)}
        entry = extras.get(ref)
    if entry is None:
        raise GraphError(f"factory {ref[:200]!r} is not one of the project's actor factories "
                         "(not trusted: replay calls only those)")
    return entry


def _check_capacity(name: str, capacity: int | None) -> None:
    if capacity is None:
        raise GraphError(f"{name!r}: inbox capacity is required")
    if not isinstance(capacity, int) or not 1 <= capacity <= MAX_CAPACITY:
        raise GraphError(f"{name!r}: capacity {capacity!r} not an int in 1..{MAX_CAPACITY}")


def _check_edge(name: str, topic: str, policy: str,
                topics: Mapping[str, tuple[type[Message], str]]) -> None:
    if topic not in topics:
        raise GraphError(f"{name!r}: input topic {topic!r} has no producer")
    if policy not in POLICIES:
        raise GraphError(f"{name!r}: policy {policy!r} for {topic!r} not one of {POLICIES}")


def _check_supervision(name: str, sup: Supervision) -> None:
    if sup.policy not in ("restart", "escalate"):
        raise GraphError(f"actor {name!r}: supervision policy {sup.policy!r}")
    if not 0 <= sup.max_restarts <= MAX_RESTARTS_LIMIT:
        raise GraphError(f"actor {name!r}: max_restarts {sup.max_restarts} out of range")
    if not 0 < sup.backoff_initial_s <= sup.backoff_max_s:
        raise GraphError(f"actor {name!r}: need 0 < backoff_initial_s <= backoff_max_s")
