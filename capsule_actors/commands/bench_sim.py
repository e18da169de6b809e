"""``capsule-actors bench sim``: how many times real time a simulated procedure runs.

One simulated procedure (``--quick`` by default, ``--full`` for the default
run) on the virtual clock, recorded to a temporary MCAP, with the CPU time of
each component accounted *exclusively* (a component's time excludes the
components it calls, e.g. the arm's inner loop stepped while an A-scan is
synthesised): the inner loop, A-scan synthesis, V-scan rendering, the
acquisition and tracker actors (A-scan processing), the modeller and
calibrator, the rest (event loop, recorder, other actors). Each figure is
simulated seconds per CPU second of that component; the end-to-end figure
is simulated seconds per CPU second and per wall second of the whole run
(wall time is noise on a shared machine: CPU time is the one-core figure).
Then ``replay --verify`` of that recording, timed the same way, and the
inner loop against its numpy reference (``ArmModel.step_reference``) on the
same moves in the same run: a ratio and a byte-for-byte check.

Targets (issue #16): full procedure >= 20x real time, replay --verify >= 50x,
A-scan processing (acquisition + tracker) >= 200 000 lines/s.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

TARGET_PROCEDURE_X = 20.0
TARGET_REPLAY_X = 50.0
TARGET_ASCAN_LINES_PER_S = 200_000.0
ARM_BENCH_S = 5.0  # simulated seconds of moves for the inner-loop comparison
ARM_CHUNK_STEPS = 5  # the world steps the arm in 5-period chunks (its pose-history grid)

# (component, module, "Class.method" or "function"): timed exclusively while the run
# lasts. render_vscan is looked up in its module at each call, so patching it holds.
COMPONENTS: tuple[tuple[str, str, str], ...] = (
    ("robot inner loop", "capsule_actors.drivers.sim.robot_model", "ArmModel.step"),
    ("A-scan synthesis", "capsule_actors.drivers.sim.intraocular_oct",
     "SimIntraocularOCT._produce"),
    ("V-scan rendering", "capsule_actors.drivers.sim.vscan_model", "render_vscan"),
    ("acquisition actor", "capsule_actors.actors.acquisition", "Acquisition.handle"),
    ("tracker actor", "capsule_actors.actors.tracker", "Tracker.handle"),
    ("modeller actor", "capsule_actors.actors.modeler", "Modeler.handle"),
    ("calibrator actor", "capsule_actors.actors.calibrator", "Calibrator.handle"),
)
ASCAN_PROCESSING = ("acquisition actor", "tracker actor")


def add_target(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options

    parser = subparsers.add_parser(
        "sim", help="simulated procedure and replay: x real time per component",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default=None, help="scenario TOML (default: phantom)")
    parser.add_argument("--seed", type=int, default=3, help="run seed (default 3)")
    parser.add_argument("--full", action="store_true",
                        help="the default (full) procedure instead of --quick")
    add_json_options(parser, "the figures")
    parser.set_defaults(func=run)


class _ExclusiveTimer:
    """CPU time per component, exclusive of nested timed components."""

    def __init__(self) -> None:
        self.cpu_s: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.results: dict[str, int] = {}  # calls that returned something (not None)
        self._stack: list[list[Any]] = []  # [name, start, nested time]

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            frame = [name, time.process_time(), 0.0]
            self._stack.append(frame)
            try:
                result = fn(*args, **kwargs)
                self.results[name] = self.results.get(name, 0) + (result is not None)
                return result
            finally:
                self._stack.pop()
                spent = time.process_time() - frame[1]
                self.cpu_s[name] = self.cpu_s.get(name, 0.0) + spent - frame[2]
                self.calls[name] = self.calls.get(name, 0) + 1
                if self._stack:
                    self._stack[-1][2] += spent
        return timed


@contextmanager
def _timed_components(timer: _ExclusiveTimer) -> Iterator[None]:
    import importlib

    saved = []
    for name, module, attr in COMPONENTS:
        owner: Any = importlib.import_module(module)
        *path, leaf = attr.split(".")
        for part in path:
            owner = getattr(owner, part)
        fn = vars(owner)[leaf]
        saved.append((owner, leaf, fn))
        setattr(owner, leaf, timer.wrap(name, fn))
    try:
        yield
    finally:
        for owner, leaf, fn in saved:
            setattr(owner, leaf, fn)


def _procedure(scenario: Any, out: Path, quick: bool) -> dict[str, Any]:
    from capsule_actors.commands.run import simulate_procedure

    timer = _ExclusiveTimer()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    with _timed_components(timer):
        outcome = simulate_procedure(scenario, out, quick=quick)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    if outcome.get("error") is not None:
        raise outcome["error"]
    return {"simulated_s": float(outcome["simulated_s"]), "cpu_s": cpu, "wall_s": wall,
            "phase": outcome["phase"], "components": timer.cpu_s,
            "blocks": timer.results.get("A-scan synthesis", 0)}


def _replay(path: Path) -> dict[str, float]:
    from capsule_actors.runtime.replay import verify_recording

    cpu0, wall0 = time.process_time(), time.perf_counter()
    verify_recording(path)
    return {"cpu_s": time.process_time() - cpu0, "wall_s": time.perf_counter() - wall0}


def _arm_moves(rate_hz: float) -> list[tuple[int, Any]]:
    """Targets and step counts of the inner-loop comparison: steps, sines, holds."""
    import numpy as np

    rng = np.random.default_rng(0)
    span = np.array([0.05, 0.05, 2e-3, 0.05, 1e-3, 1e-3, 1e-3])
    moves = []
    n_moves = 20
    for _ in range(n_moves):
        moves.append((round(ARM_BENCH_S * rate_hz / n_moves), rng.normal(0, 1, 7) * span))
    return moves


def _arm_compare(scenario: Any) -> dict[str, Any]:
    """The arm's inner loop: the scalar path vs its numpy reference on the same moves."""
    from capsule_actors.drivers.sim.world import SimWorld

    times, states = {}, {}
    for method in ("step", "step_reference"):
        arm = SimWorld.from_scenario(scenario, lambda: 0).arm
        base = arm.position.copy()
        cpu0 = time.process_time()
        for n, offset in _arm_moves(arm.design.rate_hz):
            arm.set_target(base + offset)
            for _ in range(n // ARM_CHUNK_STEPS):
                getattr(arm, method)(ARM_CHUNK_STEPS)
        times[method] = time.process_time() - cpu0
        states[method] = b"".join(getattr(arm, f).tobytes() for f in
                                  ("profile", "position", "velocity", "integral", "_y_filtered"))
    return {"simulated_s": ARM_BENCH_S, "cpu_s": times["step"],
            "reference_cpu_s": times["step_reference"],
            "identical": states["step"] == states["step_reference"]}


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_json_out, emit_json, schema_name
    from capsule_actors.drivers.sim.scenario import load_scenario

    check_json_out(args)
    scenario = load_scenario(args.scenario, seed=args.seed)
    with tempfile.TemporaryDirectory(prefix="bench-sim-") as tmp:
        out = Path(tmp) / "bench.mcap"
        proc = _procedure(scenario, out, quick=not args.full)
        replay = _replay(out)
    arm = _arm_compare(scenario)
    lines = scenario.intraocular_oct.lines_averaged * proc["blocks"]
    figures = _figures(proc, replay, arm, lines, quick=not args.full)
    if not emit_json(args, schema_name("bench.sim"), figures):
        _print(figures)
    return 0


def _figures(proc: dict[str, Any], replay: dict[str, float], arm: dict[str, Any],
             lines: int, quick: bool) -> dict[str, Any]:
    sim_s = proc["simulated_s"]
    comp = dict(proc["components"])
    comp["rest (loop, recorder, other actors)"] = proc["cpu_s"] - sum(comp.values())
    ascan_cpu = sum(comp.get(k, 0.0) for k in ASCAN_PROCESSING)
    return {
        "procedure": "quick" if quick else "full", "phase": proc["phase"],
        "simulated_s": sim_s, "cpu_s": proc["cpu_s"], "wall_s": proc["wall_s"],
        "x_real_time_cpu": sim_s / proc["cpu_s"], "x_real_time_wall": sim_s / proc["wall_s"],
        "components": [{"name": k, "cpu_s": v, "x_real_time": sim_s / v if v > 0 else None}
                       for k, v in comp.items()],
        "replay_cpu_s": replay["cpu_s"], "replay_wall_s": replay["wall_s"],
        "replay_x_real_time_cpu": sim_s / replay["cpu_s"],
        "replay_x_real_time_wall": sim_s / replay["wall_s"],
        "ascan_lines": lines,
        "ascan_processing_lines_per_s": lines / ascan_cpu if ascan_cpu > 0 else None,
        "arm_x_real_time": arm["simulated_s"] / arm["cpu_s"],
        "arm_reference_x_real_time": arm["simulated_s"] / arm["reference_cpu_s"],
        "arm_speedup": arm["reference_cpu_s"] / arm["cpu_s"],
        "arm_identical": arm["identical"],
        "load_average_1min": os.getloadavg()[0],
        "targets": {"procedure_x": TARGET_PROCEDURE_X, "replay_x": TARGET_REPLAY_X,
                    "ascan_lines_per_s": TARGET_ASCAN_LINES_PER_S},
    }


def _print(f: dict[str, Any]) -> None:
    print(f"{f['procedure']} procedure ({f['phase']}): {f['simulated_s']:.1f} s simulated in "
          f"{f['cpu_s']:.1f} s CPU ({f['x_real_time_cpu']:.2f}x real time, target >= "
          f"{TARGET_PROCEDURE_X:g}x), {f['wall_s']:.1f} s wall ({f['x_real_time_wall']:.2f}x; "
          f"load {f['load_average_1min']:.1f} on {os.cpu_count()} cores)")
    for c in f["components"]:
        x = c["x_real_time"]
        print(f"  {c['name']:38s} {c['cpu_s']:7.2f} s CPU  {x:9.1f}x real time" if x else
              f"  {c['name']:38s} {c['cpu_s']:7.2f} s CPU")
    lps = f["ascan_processing_lines_per_s"]
    print(f"A-scan processing (acquisition + tracker): {f['ascan_lines']} lines, "
          f"{lps:,.0f} lines/s (target >= {TARGET_ASCAN_LINES_PER_S:,.0f})" if lps else
          "A-scan processing: no A-scans")
    print(f"replay --verify: {f['replay_cpu_s']:.1f} s CPU ({f['replay_x_real_time_cpu']:.1f}x "
          f"real time, target >= {TARGET_REPLAY_X:g}x), {f['replay_wall_s']:.1f} s wall")
    print(f"inner loop, {ARM_BENCH_S:g} s of moves: {f['arm_x_real_time']:.0f}x real time vs "
          f"numpy reference {f['arm_reference_x_real_time']:.0f}x (x{f['arm_speedup']:.1f}), "
          f"bit-identical: {'yes' if f['arm_identical'] else 'NO'}")
