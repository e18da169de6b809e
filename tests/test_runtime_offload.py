"""Heavy work off the loop on the wall clock, inline on the virtual one: same results.

No timing is asserted: the tests check where the work ran and that its result
(bytes, advanced generator, handler outputs) does not depend on it.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from pathlib import Path

import anyio
import numpy as np
from capsule_actors.drivers.sim.eye import EyeModel
from capsule_actors.drivers.sim.scenario import load_scenario
from capsule_actors.drivers.sim.transpupillary_oct import _render, _render_off_loop
from capsule_actors.drivers.sim.vscan_model import VScanConfig

from capsule_actors.messages import Message
from capsule_actors.runtime import Graph, SourceContext, run_graph, simulate
from capsule_actors.runtime.clock import run_virtual, run_wall
from capsule_actors.runtime.demo import Sample, Scaled
from capsule_actors.runtime.offload import on_virtual_loop, run_heavy
from capsule_actors.runtime.reading import read_recording
from capsule_actors.runtime.replay import verify_recording

MAIN = threading.main_thread()


def _where() -> str:
    return "main" if threading.current_thread() is MAIN else "worker"


def test_run_heavy_is_inline_on_the_virtual_loop_and_a_thread_on_the_wall_clock() -> None:
    async def probe() -> tuple[bool, str]:
        return on_virtual_loop(), await run_heavy(_where)

    assert run_virtual(probe) == (True, "main")
    assert run_wall(probe) == (False, "worker")


WHERE: list[str] = []  # where each handler call ran (a side record, not an output)


class Doubler:
    """Test actor: a pure output; notes the thread it ran on aside."""

    accepts = (Sample,)

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        assert isinstance(msg, Sample)
        WHERE.append(_where())
        return [("out", Scaled(stamp_ns=msg.stamp_ns, seq=msg.seq, value_m=2 * msg.value_m))]


def make_doubler() -> Doubler:
    return Doubler()


async def few(ctx: SourceContext) -> None:
    for seq in range(5):
        await ctx.publish(Sample(stamp_ns=seq, seq=seq, value_m=float(seq)))
        await ctx.clock.sleep(0.001)


def _graph(stop: anyio.Event | None = None) -> Graph:
    g = Graph(name="offload")
    g.source("src", topic="sample", msg_type=Sample, run=few)
    g.actor("a", make_doubler, capacity=8, inputs={"sample": "block"},
            outputs={"out": Scaled}, offload=True)

    async def sink(ctx: SourceContext) -> None:
        for _ in range(5):
            await ctx.receive()
        if stop is not None:
            stop.set()  # live: end the run once all five came out (no wall-clock bound)

    g.sink("end", topic="out", capacity=8, run=sink)
    return g


def _live(path: Path) -> None:
    async def main() -> None:
        stop = anyio.Event()
        await run_graph(_graph(stop), duration_s=None, record=path, stop=stop)

    run_wall(main)


def _values(path: Path) -> list[float]:
    from capsule_actors.runtime.codec import decode

    return [decode(Scaled, m.data).value_m for m in read_recording(path).messages  # type: ignore
            if m.topic == "out"]


def test_offloaded_actor_runs_in_a_thread_live_and_inline_simulated(tmp_path: Path) -> None:
    WHERE.clear()
    simulate(_graph(), duration_s=0.1, record=tmp_path / "v.mcap")
    assert WHERE == ["main"] * 5
    WHERE.clear()
    _live(tmp_path / "w.mcap")
    assert WHERE == ["worker"] * 5
    assert _values(tmp_path / "v.mcap") == _values(tmp_path / "w.mcap") == [0, 2, 4, 6, 8]
    # replay (inline) gives the thread's outputs
    verify_recording(tmp_path / "w.mcap", factories=[make_doubler])


def test_vscan_render_in_a_worker_process_gives_the_inline_bytes() -> None:
    scenario = load_scenario(None)
    eye = EyeModel.from_scenario(scenario)
    cfg = VScanConfig(field_of_view_m=(2e-3, 2e-3), lateral_step_m=200e-6)
    z_m = scenario.transpupillary_oct.z_actuator_m

    async def live() -> tuple:
        return await _render_off_loop(eye, None, cfg, z_m, np.random.default_rng(5))

    inline = _render(eye, None, cfg, z_m, np.random.default_rng(5))
    worker = run_wall(live)
    assert worker[:4] == inline[:4]
    assert len(worker[3]) == cfg.n_x * cfg.n_y * cfg.n_z
    # The generator came back advanced exactly as the inline render left it.
    assert worker[4].bit_generator.state == inline[4].bit_generator.state


def test_no_scratch_file_fails_that_vscan_as_a_device_error(monkeypatch) -> None:
    import tempfile

    import pytest

    from capsule_actors.errors import DeviceError

    def full(*_a: object, **_k: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(tempfile, "mkstemp", full)
    cfg = VScanConfig(field_of_view_m=(1e-3, 1e-3), lateral_step_m=500e-6)

    async def live() -> tuple:
        return await _render_off_loop(None, None, cfg, 0.0, np.random.default_rng(0))

    with pytest.raises(DeviceError, match="no scratch file"):
        run_wall(live)
