"""Crash loss is bounded by clock time, V-scans included (SIGKILL of the process group).

A subprocess runs a graph on the virtual clock: 1 kHz small messages and a
full-size V-scan (201 x 201 x 1024 voxels, 41.4 MB, speckle like the
simulator's) at 0.5 s. A driver writes the clock to a file, then SIGKILLs
the whole process group (run and writer: a power loss for both) at a chosen
instant after the V-scan, while the writer is still on it. After ``recover``
the last recorded log time is within CRASH_LOSS_BOUND_S of the clock at the
kill, and everything recorded before that is there.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from capsule_actors.runtime.reading import read_recording, recover_recording
from capsule_actors.runtime.recorder import CRASH_LOSS_BOUND_S

VSCAN_AT_NS = 500_000_000
RUN_TIMEOUT_S = 300.0  # a loaded 2-core machine; a run takes a few seconds

_SCRIPT = """
import os, signal, sys
import numpy as np
from capsule_actors.messages import Volume
from capsule_actors.runtime import Graph, simulate
from capsule_actors.runtime.demo import Sample

out, clock_file = sys.argv[1], sys.argv[2]
vscan_at_ns, kill_at_ns = int(sys.argv[3]), int(sys.argv[4])

async def small(ctx):
    for seq in range(10**6):
        await ctx.clock.sleep_until((seq + 1) * 1_000_000)
        await ctx.publish(Sample(stamp_ns=ctx.now_ns(), seq=seq, value_m=0.0))

async def vscan(ctx):
    rng = np.random.default_rng(1)
    n = 201 * 201 * 1024
    voxels = np.where(rng.random(n) < 0.64, 0, rng.integers(1, 60, n)).astype(np.uint8)
    await ctx.clock.sleep_until(vscan_at_ns)
    await ctx.publish(Volume(stamp_ns=ctx.now_ns(), seq=0, shape=(201, 201, 1024),
                             voxel_size_m=(5e-5, 5e-5, 9.18e-6), origin_m=(0.0, 0.0, 0.0),
                             z_actuator_m=0.0, voxels=voxels.tobytes()))

async def killer(ctx):
    await ctx.clock.sleep_until(kill_at_ns)
    with open(clock_file, "w") as f:
        f.write(str(ctx.now_ns()))
        f.flush()
        os.fsync(f.fileno())
    os.killpg(os.getpgid(0), signal.SIGKILL)

g = Graph(name="crash")
g.source("small", topic="sample", msg_type=Sample, run=small)
g.source("vscan", topic="volume", msg_type=Volume, run=vscan)
g.source("killer", topic="never", msg_type=Sample, run=killer)
simulate(g, duration_s=10.0, record=out)
"""


@pytest.mark.parametrize("after_vscan_s", [0.0, 0.03, 0.07, 0.12, 0.4])
def test_sigkill_during_a_vscan_loses_at_most_the_bound(after_vscan_s: float,
                                                        tmp_path: Path) -> None:
    out, clock_file = tmp_path / "run.mcap", tmp_path / "clock"
    kill_at_ns = VSCAN_AT_NS + round(after_vscan_s * 1e9)
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT, str(out), str(clock_file), str(VSCAN_AT_NS),
         str(kill_at_ns)], start_new_session=True, timeout=RUN_TIMEOUT_S,
        stderr=subprocess.PIPE)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    killed_at_ns = int(clock_file.read_text())
    assert killed_at_ns == kill_at_ns
    recover_recording(out, tmp_path / "salvaged.mcap")
    rec = read_recording(tmp_path / "salvaged.mcap")
    last_ns = max(m.log_time_ns for m in rec.messages)
    assert killed_at_ns - last_ns <= CRASH_LOSS_BOUND_S * 1e9, (killed_at_ns, last_ns)
    samples = [m for m in rec.messages if m.topic == "sample"]
    assert [m.sequence for m in samples] == list(range(len(samples)))  # no hole
    volumes = [m for m in rec.messages if m.topic == "volume"]
    if killed_at_ns - VSCAN_AT_NS > CRASH_LOSS_BOUND_S * 1e9:
        assert len(volumes) == 1  # older than the bound: on disk
        assert len(volumes[0].data) > 41_000_000
    assert os.path.getsize(out) > 0
