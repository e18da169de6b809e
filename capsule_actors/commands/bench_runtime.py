"""``capsule-actors bench runtime [--json]``: the runtime kernel's figures."""

from __future__ import annotations

import argparse

# Targets from issue #2 (benchmark figures, not tests).
TARGET_RATIO = 0.5
TARGET_P99_US = 1000.0
# Issue #13: the live view keeps the 1 kHz p99 latency within 10 % of off.
TARGET_LIVE_P99_RATIO = 1.10
# Bounds on the run size: 10**6 messages is ~1 min per chain run on the project machine.
MAX_MESSAGES = 1_000_000
MAX_REPEATS = 50


def add_target(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options

    parser = subparsers.add_parser(
        "runtime", help="5-actor chain: recorded vs bare throughput, 1 kHz latency",
        description="The runtime kernel's figures on a 5-actor chain: throughput recorded, "
                    "unrecorded and on bare anyio streams (ratios in the same run), latency "
                    "at 1 kHz, and loss; the live view's cost on that latency (run --live's "
                    "publisher and a subscribed client vs without, same run).")
    add_json_options(parser, "the figures")
    parser.add_argument("--messages", type=int, default=20_000,
                        help="messages per throughput run (default 20000)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="throughput runs per chain; the median is reported (default 3)")
    parser.add_argument("--live-pairs", type=int, default=5,
                        help="off/on pairs of the live-view latency runs (default 5)")
    parser.add_argument("--no-live", action="store_true",
                        help="skip the live-view pairs (1 kHz latency with run --live's "
                             "publisher and a subscribed client, vs without)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_json_out, emit_json, schema_name
    from capsule_actors.commands._progress import activity
    from capsule_actors.commands.run import realtime_interpreter
    from capsule_actors.errors import BadInput
    from capsule_actors.runtime.bench import run_runtime_bench

    if not 1 <= args.messages <= MAX_MESSAGES:
        raise BadInput(f"--messages must be in 1..{MAX_MESSAGES}, got {args.messages}")
    if not 1 <= args.repeats <= MAX_REPEATS:
        raise BadInput(f"--repeats must be in 1..{MAX_REPEATS}, got {args.repeats}")
    if not 1 <= args.live_pairs <= MAX_REPEATS:
        raise BadInput(f"--live-pairs must be in 1..{MAX_REPEATS}, got {args.live_pairs}")
    check_json_out(args)
    load = None
    if not args.no_live:
        from capsule_actors.commands._live_bench import LiveLoad

        load = LiveLoad()
    # The live pairs run as run --live does: with the wall-clock interpreter tuning
    # (0.5 ms GIL switch interval), off and on alike.
    with activity(args, "bench runtime"):
        bench = run_runtime_bench(messages=args.messages, repeats=args.repeats, live=load,
                                  live_pairs=args.live_pairs, live_setup=realtime_interpreter)
    figures = bench.as_dict()
    if load is not None:
        figures.update(live_published=load.published, live_dropped=load.dropped,
                       live_client_frames=load.client_frames, live_errors=load.errors)
    if emit_json(args, schema_name("bench.runtime"), figures):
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
    if load is not None and bench.latency_live_on and bench.latency_live_off:
        on, off = bench.latency_live_on, bench.latency_live_off
        print(f"live view (run --live publisher, 1 kHz conversions, a subscribed client; "
              f"0.5 ms GIL switch interval), {bench.live_pairs} off/on pairs, median: "
              f"p99 off {off['p99_us']:.0f} µs, on {on['p99_us']:.0f} µs, ratio "
              f"{bench.live_p99_ratio:.2f} (target <= {TARGET_LIVE_P99_RATIO:.2f}); p50 off "
              f"{off['p50_us']:.0f} µs, on {on['p50_us']:.0f} µs")
        print(f"  published {load.published}, dropped {load.dropped}, client received "
              f"{load.client_frames} frames" + (f"; errors {load.errors}" if load.errors else ""))
    print(f"(bench took {bench.wall_s:.1f} s)")
    return 0
