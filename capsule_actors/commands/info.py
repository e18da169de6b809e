"""``capsule-actors info FILE [--json]``: what a recording contains."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options

    parser = subparsers.add_parser(
        "info", help="channels, schemas, counts, time span, drops, metadata of a recording",
        description="What a recording contains: its channels (topic, schema, producer, "
                    "message count), schemas, time span, inbox drops, supervision events "
                    "and run metadata.")
    parser.add_argument("file", help="MCAP recording")
    add_json_options(parser, "the info")
    parser.set_defaults(func=run)


def summarize(path: str) -> dict[str, Any]:
    """The info of a recording as a JSON-able dict.

    From the summary section when the file has one (its CRC checked; only the
    chunks holding ``_rt/drops`` messages are read), else from a validated scan
    of the whole file; ``"source"`` says which.
    """
    from capsule_actors.runtime.reading import summary_info

    info = summary_info(path)
    if info is None:
        info = _scanned(path)
    return info


def _scanned(path: str) -> dict[str, Any]:
    from capsule_actors.runtime.codec import decode
    from capsule_actors.runtime.reading import read_recording
    from capsule_actors.runtime.records import DROP_TOPIC, SUPERVISION_TOPIC, Drop

    rec = read_recording(path)
    counts: dict[int, int] = {cid: 0 for cid in rec.channels}
    drops: dict[str, int] = {}
    supervision = 0
    for msg in rec.messages:
        counts[msg.channel_id] += 1
        if msg.topic == DROP_TOPIC:
            drop = decode(Drop, msg.data)
            assert isinstance(drop, Drop)
            key = f"{drop.topic}->{drop.subscriber} ({drop.policy})"
            drops[key] = drops.get(key, 0) + 1
        elif msg.topic == SUPERVISION_TOPIC:
            supervision += 1
    start = min((m.log_time_ns for m in rec.messages), default=0)
    end = max((m.log_time_ns for m in rec.messages), default=0)
    return {
        "file": str(path),
        "source": "scan (the file has no summary section)",
        "messages": len(rec.messages),
        "start_ns": start, "end_ns": end, "duration_s": (end - start) / 1e9,
        "channels": [{"id": cid, "topic": ch.topic,
                      "schema": rec.schemas[ch.schema_id].name,
                      "message_encoding": ch.message_encoding,
                      "metadata": dict(ch.metadata), "messages": counts[cid]}
                     for cid, ch in sorted(rec.channels.items())],
        "schemas": [{"id": sid, "name": s.name, "encoding": s.encoding, "bytes": len(s.data)}
                    for sid, s in sorted(rec.schemas.items())],
        "drops": drops, "drops_total": sum(drops.values()),
        "supervision_events": supervision,
        "metadata": rec.metadata,
    }


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_json_out, emit_json, schema_name
    from capsule_actors.commands._progress import activity

    check_json_out(args)
    with activity(args, f"reading {args.file}"):
        info = summarize(args.file)
    if emit_json(args, schema_name("info"), info):
        return 0
    print(f"{info['file']}: {info['messages']} messages over {info['duration_s']:.3f} s "
          f"({info['start_ns']} .. {info['end_ns']} ns); read from the {info['source']}")
    print("channels:")
    for ch in info["channels"]:
        producer = ch["metadata"].get("producer") or ch["metadata"].get("actor", "")
        print(f"  {ch['id']:>3} {ch['topic']:<28} {ch['messages']:>8}  {ch['schema']}"
              + (f"  [{producer}]" if producer else ""))
    print(f"drops: {info['drops_total']}")
    for edge, n in sorted(info["drops"].items()):
        print(f"  {edge}: {n}")
    print(f"supervision events: {info['supervision_events']}")
    for name, data in info["metadata"].items():
        print(f"metadata {name}:")
        for key, value in sorted(data.items()):
            text = value if len(value) <= 100 else value[:97] + "..."
            print(f"  {key} = {text}")
    return 0
