"""What happened in a recording: its decisions as a timeline, any topic as a table.

Pure functions over a validated :class:`~capsule_actors.runtime.reading.Recording`
(the file is read and checked by ``read_recording``); every payload is decoded
with the type its channel's schema names, so a damaged message is a
:class:`~capsule_actors.errors.DecodeError`, not a guess.

The timeline keeps what a person reviewing a run asks about first: the
procedure's phases and steps with their figures, every supervisor decision,
operator commands, fibre-switch changes, refused or aborted motions, failed
fits, actor restarts and inbox drops. High-rate streams (A-scans, joint
states, ticks) stay out of it; ``table`` exports those.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import msgspec

from capsule_actors.errors import BadInput
from capsule_actors.messages import Message, OperatorCommand, SafetyEvent, SwitchState
from capsule_actors.procedure.machine import FitResult, MotionStatus, ProcedureStatus, StepReport
from capsule_actors.runtime.codec import decode, schema_name, type_from_schema_name
from capsule_actors.runtime.reading import RecordedMessage, Recording
from capsule_actors.runtime.records import Drop, SupervisionEvent

# Types whose messages can make a timeline entry.
TIMELINE_TYPES: tuple[type[Message], ...] = (
    ProcedureStatus, StepReport, SafetyEvent, OperatorCommand, SwitchState, MotionStatus,
    FitResult, SupervisionEvent, Drop,
)
# Kind families of timeline entries (``events --kind``); some carry ``:SUBKIND``
# (``safety:LEVEL``, ``motion:STATE``, ``fit:failed``, ``supervision:ACTION``).
KINDS: tuple[str, ...] = ("phase", "step", "safety", "operator", "switch", "motion", "fit",
                          "supervision", "drop")
# Longest text kept in one entry (figures JSON can be long).
MAX_TEXT_CHARS = 400


@dataclass(frozen=True)
class Event:
    """One timeline entry; ``time_s`` is the log time from the recording's start."""

    time_s: float
    source: str
    kind: str
    text: str

    def as_dict(self) -> dict[str, Any]:
        return {"time_s": self.time_s, "source": self.source, "kind": self.kind,
                "text": self.text}


def start_ns(rec: Recording) -> int:
    """The recorded run's start (metadata), else the first message's log time."""
    meta = rec.metadata.get("capsule_actors.run", {})
    try:
        return int(meta["start_ns"])
    except (KeyError, ValueError):
        return min((m.log_time_ns for m in rec.messages), default=0)


def topics(rec: Recording) -> dict[str, str]:
    """Topic -> schema name, in channel order."""
    return {ch.topic: rec.schemas[ch.schema_id].name
            for _, ch in sorted(rec.channels.items())}


def producer(rec: Recording, channel_id: int) -> str:
    ch = rec.channels[channel_id]
    return ch.metadata.get("producer") or ch.metadata.get("actor") or ch.topic


def decoded(rec: Recording, wanted: set[int]) -> Iterator[tuple[RecordedMessage, Message]]:
    """Messages of channels ``wanted`` in file order, decoded with their schema's type."""
    types = {cid: type_from_schema_name(rec.schemas[rec.channels[cid].schema_id].name)
             for cid in wanted}
    for msg in rec.messages:
        if msg.channel_id in wanted:
            yield msg, decode(types[msg.channel_id], msg.data)


def _short(text: str) -> str:
    text = " ".join(text.split())
    return text if len(text) <= MAX_TEXT_CHARS else text[: MAX_TEXT_CHARS - 3] + "..."


def _figures(figures_json: str) -> str:
    try:
        figures = json.loads(figures_json)
    except ValueError:
        return figures_json
    if not isinstance(figures, dict):
        return figures_json
    parts = []
    for key, value in figures.items():
        if isinstance(value, float):
            parts.append(f"{key}={value:.4g}")
        elif isinstance(value, (int, str, bool)) or value is None:
            parts.append(f"{key}={value}")
    return " ".join(parts)


class _Timeline:
    """Turns decoded messages into entries, keeping the state that de-duplicates them."""

    def __init__(self) -> None:
        self.phase_step: dict[str, tuple[str, str]] = {}
        self.switch: dict[str, int] = {}
        self.drop_edges: dict[tuple[str, str], int] = {}

    def entry(self, source: str, m: Message) -> tuple[str, str] | None:
        if isinstance(m, ProcedureStatus):
            if self.phase_step.get(source) == (m.phase, m.step):
                return None
            self.phase_step[source] = (m.phase, m.step)
            detail = f" ({m.detail})" if m.detail else ""
            return "phase", f"{m.phase} / {m.step or '-'}{detail}"
        if isinstance(m, StepReport):
            outcome = "ok" if m.ok else f"FAILED: {m.reason}"
            figures = _figures(m.figures_json)
            return "step", f"{m.step} {outcome}" + (f" [{figures}]" if figures else "")
        if isinstance(m, SafetyEvent):
            return f"safety:{m.level}", m.reason + (f": {m.detail}" if m.detail else "")
        if isinstance(m, OperatorCommand):
            return "operator", m.command + (f" {m.argument}" if m.argument else "")
        if isinstance(m, SwitchState):
            if self.switch.get(source) == m.channel:
                return None
            self.switch[source] = m.channel
            return "switch", f"fibre channel {m.channel}"
        if isinstance(m, MotionStatus):
            if m.state in ("arrived", "finished"):
                return None
            return f"motion:{m.state}", f"request {m.request_id}" + (
                f": {m.detail}" if m.detail else "")
        if isinstance(m, FitResult):
            return None if m.ok else ("fit:failed", f"{m.kind} request {m.request_id}: {m.reason}")
        if isinstance(m, SupervisionEvent):
            return (f"supervision:{m.action}",
                    f"{m.actor} attempt {m.attempt} (consumption {m.consumed_seq}): {m.error}")
        if isinstance(m, Drop):
            edge = (m.topic, m.subscriber)
            first = edge not in self.drop_edges
            self.drop_edges[edge] = m.dropped_total
            if not first:
                return None
            return "drop", f"{m.topic} -> {m.subscriber} full ({m.policy}); first drop"
        return None


def timeline(rec: Recording) -> list[Event]:
    """The recording's decisions and transitions in log-time order (file order on ties)."""
    names = {schema_name(t) for t in TIMELINE_TYPES}
    wanted = {cid for cid, ch in rec.channels.items() if rec.schemas[ch.schema_id].name in names}
    t0 = start_ns(rec)
    builder = _Timeline()
    out: list[tuple[int, int, Event]] = []
    for order, (msg, m) in enumerate(decoded(rec, wanted)):
        source = producer(rec, msg.channel_id)
        made = builder.entry(source, m)
        if made is not None:
            kind, text = made
            out.append((msg.log_time_ns, order,
                        Event((msg.log_time_ns - t0) / 1e9, source, kind, _short(text))))
    end_time_ns = max((m.log_time_ns for m in rec.messages), default=t0)
    for (topic, subscriber), total in sorted(builder.drop_edges.items()):
        text = f"{topic} -> {subscriber}: {total} dropped in all"
        event = Event((end_time_ns - t0) / 1e9, "runtime", "drop", text)
        out.append((end_time_ns, len(out), event))
    out += _truth_entries(rec, t0, end_time_ns)
    out.sort(key=lambda t: (t[0], t[1]))
    return [e for _, _, e in out]


TRUTH_METADATA = "capsule_actors.truth"  # written by `capsule-actors run` (simulated runs)


def _truth_entries(rec: Recording, t0: int, end_ns: int) -> list[tuple[int, int, Event]]:
    """The truth monitor's findings (simulated runs): its minimum, every unnoticed
    unsafe span, and its verdict at the end. Evaluation, not a decision of the run."""
    meta = rec.metadata.get(TRUTH_METADATA)
    if not meta:
        return []
    try:
        s = json.loads(meta.get("summary", ""))
        world_ns = int(s["world_start_ns"])
    except (ValueError, KeyError, TypeError):
        return [(end_ns, 1 << 62, Event((end_ns - t0) / 1e9, "truth monitor", "truth",
                                        "unreadable truth summary"))]
    if not s.get("samples"):
        return []

    def at(t_s: float, order: int, kind: str, text: str) -> tuple[int, int, Event]:
        ns = world_ns + round(t_s * 1e9)
        return ns, (1 << 62) + order, Event((ns - t0) / 1e9, "truth monitor", kind, text)

    out = [at(s["min_at_s"], 0, "truth:min",
              f"true minimum {s['min_distance_um']:.0f} µm ({s['min_part']} to "
              f"{s['min_tissue']})")]
    for k, span in enumerate(s.get("unnoticed_spans", [])):
        out.append(at(span["start_s"], k + 1, "truth:unnoticed",
                      f"below {s['retract_threshold_um']:.0f} µm with no interlock in force "
                      f"until {span['end_s']:.2f} s (min {span['min_distance_um']:.0f} µm)"))
    verdict = meta.get("verdict") or "safe"
    out.append((end_ns, 1 << 63, Event((end_ns - t0) / 1e9, "truth monitor", "truth:verdict",
                                       f"{verdict}; unnoticed unsafe "
                                       f"{s['unnoticed_unsafe_s']:.2f} s, "
                                       f"{s['samples']} samples every "
                                       f"{s['sample_period_ms']:g} ms")))
    return out


def _cell(value: Any) -> Any:
    """A CSV/JSON cell: scalars as they are, bytes by length, containers as compact JSON."""
    if isinstance(value, bytes):
        return len(value)
    if isinstance(value, (list, tuple, dict)):
        return json.dumps(msgspec.to_builtins(value), separators=(",", ":"))
    return value


def table(rec: Recording, topic: str) -> tuple[list[str], list[list[Any]]]:
    """One topic as columns and rows: ``log_time_s``, ``sequence``, then the message's fields.

    ``bytes`` fields (A-scan samples, voxels) are given by their length, in a
    column named ``<field>_bytes``; nested values as compact JSON.

    Raises
    ------
    BadInput
        ``topic`` is not in the recording (the message lists the topics).
    """
    cids = [cid for cid, ch in rec.channels.items() if ch.topic == topic]
    if not cids:
        known = ", ".join(topics(rec))
        raise BadInput(f"{rec.path}: no topic {topic!r} (topics: {known})")
    msg_type = type_from_schema_name(rec.schemas[rec.channels[cids[0]].schema_id].name)
    fields = list(msg_type.__struct_fields__)
    byte_fields = {f for f, t in zip(fields, _field_types(msg_type), strict=True) if t is bytes}
    columns = ["log_time_s", "sequence"] + [f"{f}_bytes" if f in byte_fields else f
                                             for f in fields]
    t0 = start_ns(rec)
    rows = [[(msg.log_time_ns - t0) / 1e9, msg.sequence]
            + [_cell(getattr(m, f)) for f in fields]
            for msg, m in decoded(rec, set(cids))]
    return columns, rows


def _field_types(msg_type: type[Message]) -> list[Any]:
    info = msgspec.inspect.type_info(msg_type)
    assert isinstance(info, msgspec.inspect.StructType)
    return [bytes if isinstance(f.type, msgspec.inspect.BytesType) else None
            for f in info.fields]
