"""Same seed and config, same messages; the golden file is what the demo produces."""

from __future__ import annotations

from pathlib import Path

from capsule_actors.runtime import simulate
from capsule_actors.runtime.demo import GOLDEN_DURATION_S, build_demo_graph, write_golden
from capsule_actors.runtime.reading import read_recording
from capsule_actors.runtime.records import CHAIN_TOPIC


def _log(path: Path, skip: str = "") -> list[tuple[str, int, int, bytes]]:
    return [(m.topic, m.sequence, m.log_time_ns, m.data) for m in read_recording(path).messages
            if m.topic != skip]


def test_same_seed_gives_byte_identical_message_logs_and_files(tmp_path: Path) -> None:
    for name in ("a.mcap", "b.mcap"):
        simulate(build_demo_graph(seed=11), duration_s=2.0, record=tmp_path / name)
    log_a, log_b = _log(tmp_path / "a.mcap"), _log(tmp_path / "b.mcap")
    assert len(log_a) > 800
    assert log_a == log_b
    # Chunking is driven by virtual time and sizes only, so the files match too.
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_another_seed_gives_other_samples(tmp_path: Path) -> None:
    simulate(build_demo_graph(seed=11), duration_s=0.5, record=tmp_path / "a.mcap")
    simulate(build_demo_graph(seed=12), duration_s=0.5, record=tmp_path / "b.mcap")
    samples_a = [m.data for m in read_recording(tmp_path / "a.mcap").messages
                 if m.topic == "sample"]
    samples_b = [m.data for m in read_recording(tmp_path / "b.mcap").messages
                 if m.topic == "sample"]
    assert len(samples_a) == len(samples_b) == 50
    assert samples_a != samples_b


def test_golden_recording_is_reproduced_by_the_current_code(tmp_path: Path,
                                                            runtime_golden: Path) -> None:
    write_golden(str(tmp_path / "again.mcap"))
    # The _rt/chain checkpoints also chain the run metadata, which names the git
    # revision: compare everything else (same-revision files match byte for byte above).
    assert _log(tmp_path / "again.mcap", skip=CHAIN_TOPIC) == _log(runtime_golden,
                                                                    skip=CHAIN_TOPIC)
    assert GOLDEN_DURATION_S == 5.0
    assert runtime_golden.stat().st_size < 200_000
