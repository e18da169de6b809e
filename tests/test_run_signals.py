"""Ctrl-C (SIGINT to the whole process group) and SIGTERM end a ``run`` cleanly.

The writer process ignores both (it is started with them blocked), the main
process stops the graph, and the recording gets its end-of-run metadata and
footer: ``info`` reads it and ``replay --verify`` proves it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from capsule_actors.runtime import read_recording, verify_recording

GROWN_BYTES = 300_000  # well into the run: several chunks written
WAIT_LIMIT_S = 240.0  # a loaded 2-core machine; the file usually grows in ~10 s
POLL_S = 0.2


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "capsule_actors.cli", *args]


@pytest.mark.parametrize(("signum", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_to_the_process_group_finishes_the_recording(
        signum: int, code: int, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    proc = subprocess.Popen(
        _cli("run", "--quick", "--no-progress", "--skip", "registration", "--seed", "3",
             "--out", str(out)),
        start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        for _ in range(int(WAIT_LIMIT_S / POLL_S)):
            if (out.exists() and out.stat().st_size > GROWN_BYTES) or proc.poll() is not None:
                break
            time.sleep(POLL_S)
        assert proc.poll() is None, "the run ended before the signal"
        os.killpg(proc.pid, signum)  # like Ctrl-C in a terminal: the writer gets it too
        _out, err = proc.communicate(timeout=WAIT_LIMIT_S)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == code, err.decode()
    assert b"Traceback" not in err
    assert f"stopped by {signal.Signals(signum).name}".encode() in err
    rec = read_recording(out)  # footer present, CRCs good
    end = rec.metadata["capsule_actors.run_end"]
    assert end["stopped_by_signal"] == signal.Signals(signum).name
    info = subprocess.run(_cli("info", str(out)), capture_output=True, timeout=WAIT_LIMIT_S)
    assert info.returncode == 0, info.stderr.decode()
    assert verify_recording(out).ok
