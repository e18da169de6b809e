"""bench sim's accounting (exclusive CPU per component), its inner-loop comparison and
its JSON document against docs/cli.md; the procedure it times is the one `run` runs."""

from __future__ import annotations

import time

from _cli_docs import assert_documented
from capsule_actors.drivers.sim.scenario import load_scenario

from capsule_actors.commands import bench_sim
from capsule_actors.commands._output import json_document, schema_name


def _spin(cpu_s: float) -> None:
    t0 = time.process_time()
    while time.process_time() - t0 < cpu_s:
        pass


def test_nested_components_are_timed_exclusively() -> None:
    timer = bench_sim._ExclusiveTimer()
    inner = timer.wrap("inner", lambda: _spin(0.05))

    def outer_body() -> int:
        _spin(0.02)
        inner()
        return 1

    outer = timer.wrap("outer", outer_body)
    assert outer() == 1
    assert timer.cpu_s["inner"] >= 0.05
    # The outer component's time excludes the inner one it called.
    assert 0.02 <= timer.cpu_s["outer"] < 0.05
    assert timer.calls == {"inner": 1, "outer": 1}
    assert timer.results == {"inner": 0, "outer": 1}  # inner returned None


def test_every_component_patch_is_undone() -> None:
    import importlib

    before = []
    for _name, module, attr in bench_sim.COMPONENTS:
        owner = importlib.import_module(module)
        *path, leaf = attr.split(".")
        for part in path:
            owner = getattr(owner, part)
        before.append((owner, leaf, vars(owner)[leaf]))
    with bench_sim._timed_components(bench_sim._ExclusiveTimer()):
        assert all(vars(o)[leaf] is not fn for o, leaf, fn in before)
    assert all(vars(o)[leaf] is fn for o, leaf, fn in before)


def test_inner_loop_comparison_is_bit_identical_and_the_document_is_documented() -> None:
    arm = bench_sim._arm_compare(load_scenario(None, seed=3))
    assert arm["identical"]
    assert arm["cpu_s"] > 0 and arm["reference_cpu_s"] > 0
    proc = {"simulated_s": 10.0, "cpu_s": 4.0, "wall_s": 5.0, "phase": "done",
            "components": {"robot inner loop": 1.0, "tracker actor": 0.5,
                           "acquisition actor": 0.0}, "blocks": 200}
    figures = bench_sim._figures(proc, {"cpu_s": 2.0, "wall_s": 2.5}, arm, 20_000, quick=True)
    assert figures["x_real_time_cpu"] == 2.5
    assert figures["replay_x_real_time_cpu"] == 5.0
    assert figures["ascan_processing_lines_per_s"] == 40_000.0
    rest = figures["components"][-1]
    assert rest["name"].startswith("rest") and rest["cpu_s"] == 2.5
    assert_documented(json_document(schema_name("bench.sim"), figures))
