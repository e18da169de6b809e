"""The bench runs end to end at a tiny size (figures are printed, never asserted)."""

from __future__ import annotations

import pytest

from capsule_actors.cli import main
from capsule_actors.runtime.bench import CHAIN_LENGTH, run_runtime_bench


def test_bench_runtime_measures_both_chains_without_loss() -> None:
    bench = run_runtime_bench(messages=300, repeats=1, latency_messages=20)
    assert bench.lost_messages == 0
    assert bench.channel_drops == 0
    assert bench.recorder_dropped_messages == 0
    # Every hop is recorded (feed + 5 actor outputs) and every consumption (5 actors).
    assert bench.recorded_messages_per_run == 300 * ((CHAIN_LENGTH + 1) + CHAIN_LENGTH)
    assert bench.bare_median_msgs_per_s > 0
    assert bench.recorded_median_msgs_per_s > 0
    assert bench.latency_recorded["p50_us"] <= bench.latency_recorded["p99_us"] \
        <= bench.latency_recorded["max_us"]


def test_bench_without_target_prints_help_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench"]) == 2
    assert "runtime" in capsys.readouterr().out
