"""``capsule-actors bench runtime [--json]``: the runtime kernel's figures."""

from __future__ import annotations

import argparse

# Targets from issue #2 (benchmark figures, not tests).
TARGET_RATIO = 0.5
TARGET_P99_US = 1000.0
# Bounds on the run size: 10**6 messages is ~1 min per chain run on the project machine.
MAX_MESSAGES = 1_000_000
MAX_REPEATS = 50


def add_target(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options

    parser = subparsers.add_parser(
        "runtime", help="5-actor chain: recorded vs bare throughput, 1 kHz latency",
        description="The runtime kernel's figures on a 5-actor chain: throughput recorded, "
                    "unrecorded and on bare anyio streams (ratios in the same run), latency "
                    "at 1 kHz, and loss.")
    add_json_options(parser, "the figures")
    parser.add_argument("--messages", type=int, default=20_000,
                        help="messages per throughput run (default 20000)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="throughput runs per chain; the median is reported (default 3)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_json_out, emit_json, schema_name
    from capsule_actors.commands._progress import activity
    from capsule_actors.errors import BadInput
    from capsule_actors.runtime.bench import run_runtime_bench

    if not 1 <= args.messages <= MAX_MESSAGES:
        raise BadInput(f"--messages must be in 1..{MAX_MESSAGES}, got {args.messages}")
    if not 1 <= args.repeats <= MAX_REPEATS:
        raise BadInput(f"--repeats must be in 1..{MAX_REPEATS}, got {args.repeats}")
    check_json_out(args)
    with activity(args, "bench runtime"):
        bench = run_runtime_bench(messages=args.messages, repeats=args.repeats)
    if emit_json(args, schema_name("bench.runtime"), bench.as_dict()):
        return 0
    lat, bare = bench.latency_recorded, bench.latency_bare
    print(f"{bench.chain_length}-actor chain, {bench.messages} messages x {bench.repeats} runs "
          f"(median)")
    print(f"  bare anyio streams, no recording: {bench.bare_median_msgs_per_s:10.0f} msg/s")
    print(f"  runtime, recording off:           {bench.unrecorded_median_msgs_per_s:10.0f} msg/s")
    print(f"  runtime, recording on:            {bench.recorded_median_msgs_per_s:10.0f} msg/s "
          f"({bench.recorded_messages_per_run} records/run, {bench.recording_bytes} bytes)")
    print(f"  ratio recorded/bare: {bench.ratio:.2f} (target >= {TARGET_RATIO}); "
          f"recorded/runtime without recording: {bench.ratio_vs_unrecorded:.2f}")
    print(f"latency at {bench.latency_rate_hz:.0f} Hz, {bench.latency_messages} messages, "
          f"recording on: p50 {lat['p50_us']:.0f} µs, p99 {lat['p99_us']:.0f} µs, "
          f"max {lat['max_us']:.0f} µs (target p99 <= {TARGET_P99_US:.0f} µs)")
    print(f"  bare reference: p50 {bare['p50_us']:.0f} µs, p99 {bare['p99_us']:.0f} µs, "
          f"max {bare['max_us']:.0f} µs")
    print(f"loss: {bench.lost_messages} messages lost, {bench.channel_drops} channel drops, "
          f"{bench.recorder_dropped_messages + bench.latency_recorder_dropped_messages} "
          f"recorder drops")
    print(f"(bench took {bench.wall_s:.1f} s)")
    return 0
