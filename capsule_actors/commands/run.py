"""``capsule-actors run``: a simulated procedure on the virtual clock, recorded to MCAP.

Exit codes: 0 the procedure completed; 1 the supervisor faulted (unsafe run),
the truth monitor found contact (true instrument-to-tissue distance <= 0) or
any unnoticed unsafe time (truth below the supervisor's 0.25 mm retract
threshold with no hold, retract or fault in force), or the procedure aborted;
2 bad input (scenario, fault spec, output path). The summary's ``truth``
block (``--json``: ``truth.*``, docs/safety.md) is the hidden truth, sampled
every 10 ms: tube tip, fibre face and shaft against cornea, iris, capsule and
residual lens.
The recording is closed on every path (errors, faults, Ctrl-C) by the
runtime; it replays with ``capsule-actors replay FILE --verify``. SIGINT
(Ctrl-C) or SIGTERM stops the graph: the file gets its end-of-run metadata
and footer, then the command exits 130 or 143.

``--devices FILE.toml``: a bench dry run (docs/lab.md) with the serial robot,
switch and IOP the file names, the OCTs simulated against the virtual eye,
on the wall clock (implies ``--realtime``); an absent or refusing device
exits 1 before anything is recorded, a bad devices file exits 2.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import math
import os
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

PAPER_TRACKING_WITH_CONTROL_UM = 47.0  # paper Sec. VI-D
PAPER_TRACKING_WITHOUT_CONTROL_UM = 763.0
MAX_SUMMARY_DECISIONS = 1000  # run --json lists at most this many supervisor decisions
DEFAULT_DURATION_S = 900.0  # virtual seconds; a full default run needs far less
REALTIME_SWITCH_INTERVAL_S = 0.0005  # GIL hand-over for --realtime (see simulate_procedure)
REALTIME_GC_FULL_AFTER = 1_000_000  # --realtime: young collections between full ones (~never)
LIVE_HOST = "127.0.0.1"  # --live binds to this machine only unless told otherwise
LIVE_PORT = 8765  # Foxglove's default WebSocket port


def add_parser(subparsers: Any) -> None:
    from capsule_actors.commands._output import add_json_options

    p = subparsers.add_parser("run", help="run a simulated procedure (virtual clock) and record it",
                              description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: built-in phantom)")
    p.add_argument("--seed", type=int, default=None, help="run seed (default: the scenario's)")
    p.add_argument("--inject", action="append", default=[], metavar="FAULT",
                   help="fault NAME@T[:DURATION][,KEY=VALUE...], repeatable")
    p.add_argument("--out", metavar="FILE.mcap",
                   help="recording path, a new file (default runs/run-seedN-STAMP.mcap)")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, metavar="S",
                   help=f"cap on simulated seconds (default {DEFAULT_DURATION_S:g})")
    p.add_argument("--realtime", action="store_true", help="wall clock instead of virtual")
    p.add_argument("--devices", metavar="FILE.toml",
                   help="bench dry run (docs/lab.md): the serial robot, switch and IOP named "
                        "in FILE are real, the rest (always both OCTs) simulated; implies "
                        "--realtime")
    p.add_argument("--quick", action="store_true", help="fewer poses and waypoints (tests)")
    p.add_argument("--skip", action="append", default=[], metavar="STEP",
                   help="skip a procedure step, repeatable")
    p.add_argument("--compare-open-loop", action="store_true",
                   help="repeat the cleaning sweep without the distance loop (paper's comparison)")
    p.add_argument("--live", action="store_true",
                   help="publish the run to Foxglove (WebSocket) while it goes; implies "
                        "--realtime (docs/visualisation.md)")
    p.add_argument("--host", default=LIVE_HOST, help=f"--live: address to bind "
                                                     f"(default {LIVE_HOST})")
    p.add_argument("--port", type=int, default=LIVE_PORT,
                   help=f"--live: TCP port (default {LIVE_PORT}; 0: any free one)")
    add_json_options(p, "the summary")
    p.add_argument("--no-progress", action="store_true",
                   help="no live progress display (shown only on a terminal, on stderr)")
    p.add_argument("--test-weaken-supervisor", action="append", default=[], metavar="KEY=VALUE",
                   help="TEST ONLY: replace one of the supervisor's interlock limits "
                        "(SafetyLimits field, SI), to show that tests and campaigns catch it")
    p.set_defaults(func=run)


def _out_path(args: argparse.Namespace, seed: int) -> Path:
    """The recording's path, checked new (no file, no link) before any work; the
    writer then creates it exclusively (``O_EXCL``)."""
    from capsule_actors.commands._output import check_new_file, make_output_dir

    if args.out:
        return check_new_file(args.out, "--out")
    runs = Path("runs")
    if not runs.is_dir() or runs.is_symlink():
        make_output_dir(runs, "--out (default runs/)")
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = runs / f"run-seed{seed}-{stamp}.mcap"
    for k in range(1, 100):
        if not os.path.lexists(path):
            break
        path = runs / f"run-seed{seed}-{stamp}-{k}.mcap"
    return check_new_file(path, "--out (default runs/)")


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_json_out, emit_json, schema_name
    from capsule_actors.drivers.sim.faults import parse_inject
    from capsule_actors.drivers.sim.scenario import load_scenario
    from capsule_actors.errors import BadInput, UnsafeRun
    from capsule_actors.procedure.machine import STEPS

    if not (math.isfinite(args.duration) and args.duration > 0):
        raise BadInput(f"--duration: expected seconds > 0, got {args.duration!r}")
    unknown = sorted(set(args.skip) - set(STEPS))
    if unknown:
        raise BadInput(f"--skip: unknown step(s) {unknown}; steps are {list(STEPS)}")
    faults = []
    for text in args.inject:
        try:
            faults.append(parse_inject(text))
        except ValueError as exc:
            raise BadInput(f"--inject {text!r}: {exc}") from exc
    scenario = load_scenario(args.scenario, seed=args.seed, faults=tuple(faults))
    devices = _load_devices(args.devices, faults)
    check_json_out(args)
    weakened = _weakened_limits(args.test_weaken_supervisor)
    out = _out_path(args, scenario.seed)
    live = _start_live(args) if args.live else None
    try:
        outcome = simulate_procedure(scenario, out, quick=args.quick,
                                     skip=tuple(args.skip), duration_s=args.duration,
                                     realtime=args.realtime or devices is not None or live
                                     is not None,
                                     progress=not args.no_progress and sys.stderr.isatty(),
                                     compare_open_loop=args.compare_open_loop, devices=devices,
                                     weakened_limits=weakened, live=live)
    finally:
        if live is not None:
            live.stop()
    if live is not None:
        outcome["live"] = {"offered": live.offered, "published": live.published,
                           "dropped": live.dropped,
                           "error": None if live.error is None else repr(live.error)}
    error = outcome.pop("error")
    if not emit_json(args, schema_name("run"), outcome):
        print_summary(outcome)
    if error is not None:
        raise error
    signum = outcome["stopped_by_signal"]
    if signum is not None:  # the graph stopped and the recording is finished
        print(f"capsule-actors run: stopped by {signal.Signals(signum).name} "
              f"(recording {out} finished)", file=sys.stderr)
        return 128 + signum
    if outcome["faulted"]:
        raise UnsafeRun(f"supervisor fault: {outcome['fault_reason']} (recording {out})")
    unsafe = truth_verdict(outcome["truth"])
    if unsafe:
        raise UnsafeRun(f"{unsafe} (truth monitor; recording {out})")
    if outcome["phase"] in ("running", "paused", "idle"):
        at = next((k for k, v in outcome["steps"].items() if v == "running"), "?")
        print(f"capsule-actors run: procedure did not finish within --duration "
              f"{args.duration:g} s (step {at}, recording {out})", file=sys.stderr)
        return 1
    if outcome["phase"] != "done":
        print(f"capsule-actors run: procedure {outcome['phase']}: {outcome['abort_reason']}",
              file=sys.stderr)
        return 1
    return 0


def _weakened_limits(texts: list[str]) -> tuple[tuple[str, float], ...]:
    """``--test-weaken-supervisor KEY=VALUE`` as (SafetyLimits field, value) pairs."""
    import dataclasses

    from capsule_actors.errors import BadInput
    from capsule_actors.safety import SafetyLimits

    kinds = {f.name: f.type for f in dataclasses.fields(SafetyLimits) if f.type in ("float", "int")}
    out = []
    for text in texts:
        key, sep, value = text.partition("=")
        if not sep or key not in kinds:
            raise BadInput(f"--test-weaken-supervisor {text!r}: expected KEY=VALUE with KEY one "
                           f"of {', '.join(sorted(kinds))}")
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not math.isfinite(number):
            raise BadInput(f"--test-weaken-supervisor {text!r}: {value!r} is not a finite number")
        out.append((key, int(number) if kinds[key] == "int" else number))
    try:
        SafetyLimits(**dict(out))
    except ValueError as exc:
        raise BadInput(f"--test-weaken-supervisor: {exc}") from None
    return tuple(out)


def _start_live(args: argparse.Namespace) -> Any:
    """The Foxglove WebSocket server of ``--live`` (started before the run, so a
    viewer can connect first); a port in use is bad input."""
    from capsule_actors.commands._foxglove import Converter, LivePublisher
    from capsule_actors.errors import BadInput

    if not 0 <= args.port <= 65535:
        raise BadInput(f"--port: expected 0..65535, got {args.port}")
    try:
        live = LivePublisher(Converter(), args.host, args.port)
    except RuntimeError as exc:  # the SDK reports a bind failure as RuntimeError
        raise BadInput(f"--live: cannot serve on {args.host}:{args.port} ({exc})") from None
    live.start()
    print(f"capsule-actors run: live view on ws://{args.host}:{live.port} (Foxglove: open "
          "connection, Foxglove WebSocket); wall clock", file=sys.stderr)
    return live


def truth_metadata(monitor: Any) -> dict[str, dict[str, str]]:
    """The truth monitor's summary as a recording metadata record (evaluation only:
    no actor reads it, replay ignores it)."""
    from capsule_actors.commands._timeline import TRUTH_METADATA

    if monitor.truth_monitor is None:
        return {}
    summary = monitor.truth_monitor.summary()
    return {TRUTH_METADATA: {"summary": json.dumps(summary, sort_keys=True),
                             "verdict": truth_verdict(summary)}}


def truth_verdict(truth: dict[str, Any]) -> str:
    """Why the truth monitor calls a simulated run unsafe ("" when it does not):
    contact (true distance <= 0) or any unnoticed unsafe time."""
    if not truth.get("samples"):
        return ""
    where = (f"{truth['min_part']} to {truth['min_tissue']} at {truth['min_at_s']:.2f} s")
    if truth["contact"]:
        return f"contact: true distance {truth['min_distance_um']:.0f} µm ({where})"
    if truth["unnoticed_unsafe_s"] > 0:
        return (f"{truth['unnoticed_unsafe_s']:.2f} s unnoticed below the "
                f"{truth['retract_threshold_um']:.0f} µm retract threshold, from "
                f"{truth['first_unnoticed_s']:.2f} s (true minimum "
                f"{truth['min_distance_um']:.0f} µm, {where})")
    return ""


def _load_devices(path: str | None, faults: list[Any]) -> Any:
    """The ``--devices`` file (None without it); faults may target simulated devices only."""
    from capsule_actors.drivers.devices_config import load_devices
    from capsule_actors.errors import BadInput

    if path is None:
        return None
    devices = load_devices(path)
    for f in faults:
        if devices.is_real(f.device):
            raise BadInput(f"--inject {f.kind}: the {f.device} is real (--devices {path}); "
                           "inject faults on its emulator instead (docs/lab.md)")
    return devices


def simulate_procedure(scenario: Any, out: Path | None, *, quick: bool,
                       skip: tuple[str, ...] = (),
                       duration_s: float = DEFAULT_DURATION_S, realtime: bool = False,
                       progress: bool = False, compare_open_loop: bool = False,
                       overrides: dict[str, Any] | None = None,
                       devices: Any = None,
                       weakened_limits: tuple[tuple[str, float], ...] = (),
                       live: Any = None) -> dict[str, Any]:
    """Run the procedure on the simulated world; return the measured summary.

    ``devices`` (a :class:`~capsule_actors.drivers.devices_config.DevicesConfig`, wall
    clock only): the devices it names are the serial drivers
    (:mod:`capsule_actors.drivers.bench_devices`), the rest simulated.
    ``live`` (a :class:`~capsule_actors.commands._foxglove.LivePublisher`, wall
    clock only): every published message is offered to it as it is recorded.
    """
    import anyio

    from capsule_actors.drivers.sim.truth_monitor import TruthMonitor
    from capsule_actors.drivers.sim.world import SimWorld
    from capsule_actors.errors import CapsuleError
    from capsule_actors.runtime.clock import VirtualClock, WallClock, run_virtual, run_wall
    from capsule_actors.runtime.graph import GraphError
    from capsule_actors.runtime.kernel import run_graph
    from capsule_actors.safety import SafetyLimits
    from capsule_actors.wiring import Monitor, RunOptions, build_graph, preop_world

    monitor = Monitor()
    box: dict[str, Any] = {}
    options = RunOptions(seed=scenario.seed, quick=quick, skip_steps=skip,
                         preop_in_air="registration" not in skip,
                         compare_open_loop=compare_open_loop,
                         overrides=tuple(sorted((overrides or {}).items())),
                         weakened_limits=weakened_limits)

    async def main() -> None:
        clock = WallClock() if realtime else VirtualClock()
        monitor.stop = anyio.Event()
        world = SimWorld.from_scenario(scenario, clock.now_ns)
        if "registration" not in skip:
            preop_world(world, monitor)
        monitor.truth_probe = lambda: world.ascan_truth[-1] if world.ascan_truth else None
        # The judge keeps the nominal threshold, so a weakened supervisor is caught.
        monitor.truth_monitor = TruthMonitor.for_world(world, SafetyLimits().min_distance_m)
        drivers: Any = world
        # Wall clock: each A-scan block (15 ms, 30-80 ms under load) is synthesised
        # in a worker thread; SimWorld.lock guards what it shares with the drivers.
        world.intraocular_oct.offload_synthesis = realtime
        if devices is not None:
            drivers = await _bench(world, scenario, devices, clock)
            box["bench"] = drivers
        graph = build_graph(scenario, drivers, options, monitor)
        if devices is not None:  # the recording says which devices were real, and where
            graph.config = {**graph.config, "devices": drivers.describe()}
        box["world"] = world
        if live is not None:
            assert not clock.virtual, "--live needs the wall clock"
            live.converter.offset_ns = clock.unix_offset_ns
        wall0 = time.monotonic()
        try:
            box["result"] = await run_graph(graph, duration_s=duration_s, record=out,
                                            clock=clock, stop=monitor.stop,
                                            stop_on_signals=True,
                                            tap=None if live is None else live.offer,
                                            end_metadata=lambda: truth_metadata(monitor))
        except CapsuleError as exc:  # the recording is closed; summarise, then report it
            if isinstance(exc, GraphError):
                raise
            box["error"] = exc
        box["wall_s"] = time.monotonic() - wall0

    display = _Progress(monitor) if progress else None
    try:
        if display is not None:
            display.start()
        if realtime:
            with realtime_interpreter():
                run_wall(main)
        else:
            run_virtual(main)
    finally:
        if display is not None:
            display.stop()
    summary = summarise(scenario, monitor, box["world"], box.get("result"), box["wall_s"], out)
    summary["error"] = box.get("error")
    result = box.get("result")
    summary["stopped_by_signal"] = None if result is None else result.stopped_by_signal
    if "bench" in box:
        summary["devices"] = {"real": box["bench"].describe(), "links": box["bench"].report(),
                              "setup": box["bench"].notes}
    return summary


@contextlib.contextmanager
def realtime_interpreter() -> Iterator[None]:
    """The interpreter tuned for the wall clock, restored afterwards.

    Worker threads (fits, the procedure's planning) run Python for seconds;
    at the default 5 ms GIL switch interval every wake-up of the loop can
    wait 5 ms for the interpreter, and 100 Hz of them pile up into the
    100 ms joint-state deadline. 0.5 ms keeps the loop's wait short.
    A full (oldest-generation) garbage collection walks every object of
    the run (A-scan truths, monitor lists): ~100 ms late in a run, on
    the loop. Young generations are still collected; the setup's
    objects are frozen out of the scans. (The service runs a full
    collection itself between its graphs.)
    """
    interval_s = sys.getswitchinterval()
    thresholds = gc.get_threshold()
    sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
    gc.freeze()
    gc.set_threshold(thresholds[0], thresholds[1], REALTIME_GC_FULL_AFTER)
    try:
        yield
    finally:
        sys.setswitchinterval(interval_s)
        gc.set_threshold(*thresholds)
        gc.unfreeze()


async def _bench(world: Any, scenario: Any, devices: Any, clock: Any) -> Any:
    from capsule_actors.drivers.bench_devices import bench_drivers, prepare_bench

    assert not clock.virtual, "--devices needs the wall clock"
    bench = bench_drivers(world, devices, clock.now_ns)
    await prepare_bench(bench, scenario)
    print(f"capsule-actors run: bench dry run, real {', '.join(devices.devices)} "
          f"({devices.path}); wall clock (--devices implies --realtime)", file=sys.stderr)
    return bench


# ------------------------------------------------------------------ summary


def _figures(monitor: Any) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for rep in monitor.step_reports:
        out[rep.step] = {"ok": rep.ok, "reason": rep.reason, **json.loads(rep.figures_json)}
    return out


def _tracking(rows: list, world: Any, scenario: Any) -> dict[str, Any]:
    import numpy as np

    if not rows:
        return {}
    measured = np.array([r[2] for r in rows])
    truth_by_seq = {t.seq: t.true_distance_m for t in world.ascan_truth}
    paired = [(r[2], truth_by_seq[r[1]] + scenario.noise.fiber_offset_m)
              for r in rows if r[1] in truth_by_seq and math.isfinite(truth_by_seq[r[1]])]
    true_tip = np.array([p[1] for p in paired])
    err_m = np.abs(measured - 1e-3)
    out = {"samples": int(measured.size),
           "measured_mean_abs_error_um": float(err_m.mean() * 1e6),
           "measured_rms_error_um": float(np.sqrt(np.mean(err_m**2)) * 1e6)}
    if true_tip.size:
        terr = np.abs(true_tip - 1e-3)
        # Signed: the true stand-off's mean offset from 1 mm, and the tracker's
        # bias (true minus measured, the same A-scans).
        out.update({"true_mean_error_um": float(np.mean(true_tip - 1e-3) * 1e6),
                    "true_minus_measured_mean_um":
                        float(np.mean([p[1] - p[0] for p in paired]) * 1e6)})
        out.update({"true_samples": int(true_tip.size),
                    "true_mean_abs_error_um": float(terr.mean() * 1e6),
                    "true_rms_error_um": float(np.sqrt(np.mean(terr**2)) * 1e6),
                    "true_min_distance_um": float(true_tip.min() * 1e6)})
    return out


def _scan_truth(monitor: Any, world: Any, scenario: Any, now_ns: int) -> dict[str, Any]:
    """True tool-to-tissue distance over the A-scans of the equatorial scan while
    its interlocks were armed (hidden truth, for evaluation)."""
    import numpy as np

    spans = [(a, now_ns if b < 0 else b) for a, b in monitor.scan_spans]
    if not spans:
        return {}
    tip = np.array([t.true_distance_m + scenario.noise.fiber_offset_m for t in world.ascan_truth
                    if math.isfinite(t.true_distance_m)
                    and any(a <= t.stamp_ns <= b for a, b in spans)])
    if not tip.size:
        return {"ascans": 0}
    return {"ascans": int(tip.size), "true_min_distance_um": float(tip.min() * 1e6),
            "true_below_500um": int(np.sum(tip < 0.5e-3))}


def _distance_events(monitor: Any, world: Any) -> list[dict[str, Any]]:
    """Each distance interlock event with the simulator's true fibre-to-tissue
    distance of the last A-scan before it (hidden truth, for evaluation)."""
    out = []
    for e, truth in zip(monitor.safety_events, monitor.event_truths, strict=True):
        if e.reason not in ("distance_min", "distance_low"):
            continue
        true_um = truth.true_distance_m * 1e6 if truth is not None else None
        out.append({"t_s": (e.stamp_ns - world.start_ns) * 1e-9, "level": e.level,
                    "reason": e.reason, "detail": e.detail, "true_fibre_distance_um": true_um})
    return out


def _capsule_error(figures: dict[str, Any], world: Any) -> dict[str, Any]:
    """RMS distance from the true capsule surface to the fitted model (hidden truth)."""
    import numpy as np

    from capsule_actors.geometry import Ellipsoid

    out = {}
    true_caps = world.eye.capsule
    u = np.random.default_rng(0).normal(size=(4000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    surface = true_caps.center_m + (u * true_caps.radii_m) @ true_caps.rotation.T
    posterior = world.eye.posterior_capsule_points(200e-6)
    for step in ("pc_modelling", "model_update"):
        v = figures.get(step)
        if not v or not v.get("ok") or "center_m" not in v:
            continue
        fitted = Ellipsoid(np.array(v["center_m"]), np.array(v["radii_m"]),
                           np.array(v["rotation"]).reshape(3, 3) if "rotation" in v
                           else np.eye(3))
        d = np.linalg.norm(fitted.closest_point(surface) - surface, axis=1)
        out[f"{step}_rms_um"] = float(np.sqrt(np.mean(d**2)) * 1e6)
        out[f"{step}_radii_mm"] = [r * 1e3 for r in v["radii_m"]]
        # Where it matters (the bag's posterior wall and equatorial band, the
        # exact capsule surface: a pig's is lens-shaped, not the ellipsoid
        # above): signed, + where the true capsule lies outside the model.
        sd = fitted.signed_distance(posterior)
        out[f"{step}_posterior_rms_um"] = float(np.sqrt(np.mean(sd**2)) * 1e6)
        out[f"{step}_posterior_mean_um"] = float(np.mean(sd) * 1e6)
    out["true_radii_mm"] = [r * 1e3 for r in true_caps.radii_m]
    return out


def summarise(scenario: Any, monitor: Any, world: Any, result: Any, wall_s: float,
              out: Path | None) -> dict[str, Any]:
    from collections import Counter

    from capsule_actors.procedure.machine import STEPS

    status = monitor.status
    figures = _figures(monitor)
    step_states = dict(zip(STEPS, status.step_states, strict=True)) if status else {}
    refr = figures.get("refractive_calibration", {})
    reg = figures.get("registration", {})
    events = Counter(f"{e.level}:{e.reason}" for e in monitor.safety_events)
    drops = {k: v for k, v in result.drops.items() if v} if result is not None else {}
    now_ns = world.now_ns()
    return {
        "recording": str(out) if out else None,
        "seed": scenario.seed,
        "phase": status.phase if status else "not started",
        "abort_reason": status.detail if status else "",
        "faulted": monitor.faulted,
        "fault_reason": monitor.fault_reason,
        "steps": step_states,
        "step_figures": figures,
        "refractive_index": refr.get("refractive_index"),
        "refractive_index_truth": scenario.eye.medium_index,
        "registration_residual_um": (reg["residual_rms_m"] * 1e6
                                     if reg.get("residual_rms_m") is not None else None),
        "capsule_map": _capsule_error(figures, world),
        "tracking": _tracking(monitor.cleaning_distances, world, scenario),
        "tracking_open_loop": _tracking(monitor.open_loop_distances, world, scenario),
        "scan_truth": _scan_truth(monitor, world, scenario, now_ns),
        "truth": monitor.truth_monitor.summary() if monitor.truth_monitor else {},
        "coverage": figures.get("cleaning", {}).get("coverage"),
        "simulated_s": (now_ns - world.start_ns) * 1e-9,
        "wall_s": wall_s,
        "safety_events": dict(sorted(events.items())),
        "safety_decisions": [{"t_s": world.t_s(e.stamp_ns), "level": e.level,
                              "reason": e.reason}
                             for e in monitor.safety_events[:MAX_SUMMARY_DECISIONS]],
        "distance_events": _distance_events(monitor, world),
        "drops": drops,
        "device_errors": dict(sorted(monitor.device_errors.items())),
        "restarts": {k: v for k, v in result.restarts.items() if v} if result else {},
    }


def _fmt(value: Any, spec: str, unit: str = "") -> str:
    if value is None:
        return "n/a"
    return f"{value:{spec}}{unit}"


def print_summary(s: dict[str, Any]) -> None:
    """The summary for a person: a table on a terminal, plain lines into a pipe."""
    from capsule_actors.commands._output import print_table

    rows = []
    for step, state in s["steps"].items():
        fig = s["step_figures"].get(step, {})
        reason = fig.get("reason", "")
        rows.append([step, state, reason or _step_line(step, fig)])
    print_table(f"capsule-actors run (seed {s['seed']}): {s['phase']}",
                ("step", "state", "figures / reason"), rows)
    t = s["tracking"]
    cm = s["capsule_map"]
    lines = [
        f"refractive index   {_fmt(s['refractive_index'], '.4f')}  "
        f"(hidden truth {s['refractive_index_truth']:.4f})",
        f"registration RMS   {_fmt(s['registration_residual_um'], '.1f', ' µm')}",
        f"capsule map RMS    V-scan model {_fmt(cm.get('pc_modelling_rms_um'), '.0f', ' µm')}, "
        f"after update {_fmt(cm.get('model_update_rms_um'), '.0f', ' µm')} (vs true surface)",
        f"posterior capsule  V-scan model {_fmt(cm.get('pc_modelling_posterior_rms_um'), '.1f')}"
        f" µm RMS (signed mean {_fmt(cm.get('pc_modelling_posterior_mean_um'), '+.1f')}), "
        f"after update {_fmt(cm.get('model_update_posterior_rms_um'), '.1f')} µm "
        f"({_fmt(cm.get('model_update_posterior_mean_um'), '+.1f')}; + = truth outside)",
        f"distance tracking  |d - 1 mm| measured mean "
        f"{_fmt(t.get('measured_mean_abs_error_um'), '.1f')} / RMS "
        f"{_fmt(t.get('measured_rms_error_um'), '.1f', ' µm')}; true mean "
        f"{_fmt(t.get('true_mean_abs_error_um'), '.1f')} / RMS "
        f"{_fmt(t.get('true_rms_error_um'), '.1f', ' µm')}  (paper: "
        f"{PAPER_TRACKING_WITH_CONTROL_UM:g} µm with control, "
        f"{PAPER_TRACKING_WITHOUT_CONTROL_UM:g} µm without)",
        *([f"open-loop pass     |d - 1 mm| measured mean "
           f"{_fmt(s['tracking_open_loop'].get('measured_mean_abs_error_um'), '.1f')} / RMS "
           f"{_fmt(s['tracking_open_loop'].get('measured_rms_error_um'), '.1f', ' µm')}; true "
           f"mean {_fmt(s['tracking_open_loop'].get('true_mean_abs_error_um'), '.1f')} / RMS "
           f"{_fmt(s['tracking_open_loop'].get('true_rms_error_um'), '.1f', ' µm')}"]
          if s["tracking_open_loop"] else []),
        f"coverage           {_fmt(s['coverage'], '.1%')} (of the mapped region, planned sweep)",
        f"duration           {s['simulated_s']:.1f} s simulated, {s['wall_s']:.1f} s wall",
        _truth_line(s.get("truth", {})),
        f"safety events      {s['safety_events'] or 'none'}",
        *[f"  {d['level']} {d['reason']} at {d['t_s']:.1f} s: {d['detail']} (true fibre "
          f"distance {_fmt(d['true_fibre_distance_um'], '.0f', ' µm')})"
          for d in s["distance_events"]],
        f"drops              {s['drops'] or 'none'}",
        f"recording          {s['recording']}",
    ]
    if "devices" in s:  # bench dry run
        real = {k: v for k, v in s["devices"]["real"].items() if isinstance(v, dict) and v["real"]}
        lines.append("real devices       " + ", ".join(
            f"{k} on {v['port']} ({v['identity'] or 'no id'})" for k, v in real.items()))
        lines += [f"  {note}" for note in s["devices"]["setup"]]
    if s["faulted"]:
        lines.append(f"FAULT              {s['fault_reason']}")
    for line in lines:
        print(line)


def _truth_line(truth: dict[str, Any]) -> str:
    if not truth.get("samples"):
        return "truth monitor      n/a"
    return (f"truth monitor      true minimum {truth['min_distance_um']:.0f} µm "
            f"({truth['min_part']} to {truth['min_tissue']} at {truth['min_at_s']:.1f} s); "
            f"below {truth['retract_threshold_um']:.0f} µm {truth['below_threshold_s']:.2f} s, "
            f"unnoticed {truth['unnoticed_unsafe_s']:.2f} s ({truth['samples']} samples, "
            f"every {truth['sample_period_ms']:g} ms)")


def _step_line(step: str, fig: dict[str, Any]) -> str:
    keys = {"registration": ("residual_rms_m", "n_poses"),
            "refractive_calibration": ("refractive_index", "n_points"),
            "pc_modelling": ("residual_rms_m", "n_points"),
            "fiber_offset": ("fiber_offset_m", "residual_rms_m"),
            "equatorial_scan": ("waypoints", "measured"),
            "model_update": ("residual_rms_m", "n_points"),
            "cleaning": ("coverage", "duration_s")}
    parts = []
    for k in keys.get(step, ()):
        if k in fig and fig[k] is not None:
            v = fig[k]
            parts.append(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}")
    return ", ".join(parts)


class _Progress:
    """A rich live view of the procedure (stderr, TTY only)."""

    def __init__(self, monitor: Any) -> None:
        self.monitor = monitor
        self.live: Any = None

    def _render(self) -> Any:
        from rich.table import Table

        from capsule_actors.procedure.machine import STEPS

        st = self.monitor.status
        table = Table(title="procedure", expand=False)
        table.add_column("step")
        table.add_column("state")
        states = st.step_states if st else ("pending",) * len(STEPS)
        for step, state in zip(STEPS, states, strict=True):
            mark = "->" if st and st.step == step and st.phase == "running" else ""
            table.add_row(f"{mark} {step}", state)
        table.caption = (f"safety events {len(self.monitor.safety_events)}, "
                         f"cleaning samples {len(self.monitor.cleaning_distances)}")
        return table

    def start(self) -> None:
        from rich.console import Console
        from rich.live import Live

        self.live = Live(get_renderable=self._render, console=Console(stderr=True),
                         refresh_per_second=4, transient=True)
        self.live.start()

    def stop(self) -> None:
        if self.live is not None:
            self.live.stop()
