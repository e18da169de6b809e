"""``capsule-actors bench serve``: a soak of the service, back-to-back procedures.

Starts ``capsule-actors serve`` as a subprocess on a fresh runs directory
(simulated devices), then for ``--minutes`` runs procedures one after
another through the socket (``start``, wait for ``ready``), sampling the
service process's resident memory (``VmRSS``) and open file descriptors
after each one. Reports per procedure and the growth of the last sample
over the one after the first procedure (target: <= 5 %). Figures are
printed, never asserted. Linux (``/proc``) only.
"""

from __future__ import annotations

import argparse
import itertools
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

TARGET_GROWTH = 0.05
MAX_MINUTES = 24 * 60.0
READY_DEADLINE_S = 300.0
PROCEDURE_DEADLINE_S = 3600.0  # three attempts of a slow step at a low clock rate, and more
POLL_S = 0.5
EXIT_DEADLINE_S = 120.0


def add_target(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options
    from capsule_actors.procedure.machine import STEPS

    p = subparsers.add_parser("serve", help="soak: back-to-back procedures, RSS and file handles",
                              description=__doc__,
                              formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0, help="soak length (default 10)")
    p.add_argument("--clock-rate", type=float, default=1.0, metavar="R",
                   help="serve --clock-rate (default 1)")
    p.add_argument("--step", action="append", default=[], choices=STEPS, metavar="STEP",
                   help="procedure steps to run, repeatable (default: none, every step "
                        "skipped: the service's own cost per procedure)")
    p.add_argument("--quick", action="store_true", help="the quick procedure")
    p.add_argument("--keep", action="store_true", help="keep the runs directory")
    add_json_options(p, "the figures")
    p.set_defaults(func=run)


def _sample(pid: int) -> tuple[int, int]:
    """(resident bytes, open file descriptors) of ``pid``."""
    rss = 0
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            rss = int(line.split()[1]) * 1024
    return rss, len(os.listdir(f"/proc/{pid}/fd"))


def _status(sock: Path) -> Any:
    from capsule_actors.commands.ctl import request
    from capsule_actors.errors import BadInput
    from capsule_actors.service.protocol import Request

    try:
        return request(sock, Request(command="status")).status
    except (BadInput, OSError):
        return None


def _wait(sock: Path, proc: subprocess.Popen, pred: Any, deadline_s: float, what: str) -> Any:
    from capsule_actors.errors import CapsuleError

    t_end = time.monotonic() + deadline_s
    for _ in range(int(deadline_s / POLL_S) + 10):
        if proc.poll() is not None:
            raise CapsuleError(f"serve exited ({proc.returncode}) waiting for {what}")
        s = _status(sock)
        if s is not None and pred(s):
            return s
        if time.monotonic() > t_end:
            break
        time.sleep(POLL_S)
    raise CapsuleError(f"no {what} within {deadline_s:g} s")


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_json_out
    from capsule_actors.errors import BadInput

    if not 0 < args.minutes <= MAX_MINUTES:
        raise BadInput(f"--minutes must be in (0, {MAX_MINUTES:g}], got {args.minutes}")
    if not 0.01 <= args.clock_rate <= 1.0:
        raise BadInput(f"--clock-rate must be in 0.01..1, got {args.clock_rate}")
    check_json_out(args)
    runs = Path(tempfile.mkdtemp(prefix="capsule-bench-serve-"))
    log = open(runs / "serve.stderr", "wb")  # noqa: SIM115 - closed in finally
    proc = subprocess.Popen([sys.executable, "-m", "capsule_actors.cli", "serve", "--runs-dir",
                             str(runs), "--clock-rate", str(args.clock_rate)],
                            stdout=subprocess.DEVNULL, stderr=log)
    try:
        figures = _soak(args, runs, proc)
        _stop(proc)
        figures.update(_segment_gaps(runs, args.clock_rate))
    finally:
        _stop(proc)
        log.close()
        if not args.keep:
            shutil.rmtree(runs, ignore_errors=True)
    figures["exit_code"] = proc.returncode
    _report(figures, args)
    return 0


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(EXIT_DEADLINE_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _segment_gaps(runs: Path, rate: float) -> dict[str, Any]:
    """Real seconds between one segment's end and the next one's start (no graph runs)."""
    from capsule_actors.runtime import read_recording

    spans = []
    for path in runs.glob("*.mcap"):
        rec = read_recording(path)
        end = rec.metadata.get("capsule_actors.run_end", {}).get("end_ns")
        if end is not None:
            spans.append((int(rec.run_metadata()["start_ns"]), int(end)))
    spans.sort()
    gaps = sorted((b[0] - a[1]) / 1e9 / rate for a, b in itertools.pairwise(spans))
    if not gaps:
        return {"segments": len(spans), "segment_gap_median_s": None, "segment_gap_max_s": None}
    return {"segments": len(spans), "segment_gap_median_s": round(gaps[len(gaps) // 2], 3),
            "segment_gap_max_s": round(gaps[-1], 3)}


def _soak(args: argparse.Namespace, runs: Path, proc: subprocess.Popen) -> dict[str, Any]:
    from capsule_actors.commands.ctl import request
    from capsule_actors.errors import CapsuleError
    from capsule_actors.procedure.machine import STEPS
    from capsule_actors.service.protocol import Request
    from capsule_actors.service.server import SOCKET_NAME

    sock = runs / SOCKET_NAME
    _wait(sock, proc, lambda s: s.state == "ready" and s.recording, READY_DEADLINE_S, "ready")
    rss0, fds0 = _sample(proc.pid)
    skip = tuple(s for s in STEPS if s not in args.step)
    rows: list[dict[str, Any]] = []
    faults = 0
    t_end = time.monotonic() + args.minutes * 60.0
    for n in range(1, 10**6):
        if time.monotonic() >= t_end:
            break
        t0 = time.monotonic()
        reply = request(sock, Request(command="start", skip=skip, quick=args.quick,
                                      reason=f"soak {n}"))
        if not reply.ok:  # a fault from the previous one: reset, as an operator would
            faults += 1
            request(sock, Request(command="reset"))
            _wait(sock, proc, lambda s: s.state == "ready", READY_DEADLINE_S, "ready after reset")
            continue
        ended = lambda s, n=n: (s.procedures == n and s.state in ("ready", "fault")  # noqa: E731
                                and s.recording.startswith(str(runs / "idle-")))
        outcome = "ended"
        try:
            s = _wait(sock, proc, ended, min(PROCEDURE_DEADLINE_S, t_end + 60 - time.monotonic()),
                      f"procedure {n} ended")
        except CapsuleError:  # too slow for the soak's time: abort it, count it, go on
            outcome = "aborted by the bench"
            request(sock, Request(command="abort", reason="bench serve: soak time is up"))
            s = _wait(sock, proc, ended, READY_DEADLINE_S, f"procedure {n} aborted")
        rss, fds = _sample(proc.pid)
        rows.append({"procedure": n, "wall_s": round(time.monotonic() - t0, 2),
                     "state": s.state, "outcome": outcome, "phase": s.reason,
                     "rss_mb": round(rss / 2**20, 1), "open_fds": fds})
    return {"minutes": args.minutes,
            "clock_rate": args.clock_rate, "steps": list(args.step), "quick": args.quick,
            "start": {"rss_mb": round(rss0 / 2**20, 1), "open_fds": fds0},
            "procedures": rows, "faults_reset": faults, **_growth(rows)}


def _growth(rows: list[dict[str, Any]]) -> dict[str, Any]:
    if len(rows) < 2:
        return {"rss_growth": None, "fds_growth": None, "target_growth": TARGET_GROWTH}
    first, last = rows[0], rows[-1]
    return {"rss_growth": round(last["rss_mb"] / first["rss_mb"] - 1.0, 4),
            "fds_growth": round(last["open_fds"] / first["open_fds"] - 1.0, 4),
            "rss_growth_per_procedure_mb": round((last["rss_mb"] - first["rss_mb"])
                                                 / (len(rows) - 1), 3),
            "target_growth": TARGET_GROWTH}


def _report(f: dict[str, Any], args: argparse.Namespace) -> None:
    from capsule_actors.commands._output import emit_json, schema_name

    if emit_json(args, schema_name("bench.serve"), f):
        return
    rows = f["procedures"]
    print(f"bench serve: {len(rows)} procedures in {f['minutes']:g} min, clock rate "
          f"{f['clock_rate']:g}, steps {f['steps'] or 'none (all skipped)'}, "
          f"{f['faults_reset']} faults reset; serve exit {f['exit_code']}")
    print(f"at ready: RSS {f['start']['rss_mb']:.1f} MB, {f['start']['open_fds']} fds")
    for r in rows:
        print(f"  #{r['procedure']:<4} {r['wall_s']:7.1f} s  {r['state']:<6} RSS "
              f"{r['rss_mb']:7.1f} MB  fds {r['open_fds']:<3} {r['phase']}"
              + ("" if r["outcome"] == "ended" else f" ({r['outcome']})"))
    if f.get("segment_gap_median_s") is not None:
        print(f"between segments (no graph running): median {f['segment_gap_median_s']:.3f} s, "
              f"max {f['segment_gap_max_s']:.3f} s over {f['segments']} segments")
    if f["rss_growth"] is not None:
        print(f"growth after the first procedure: RSS {f['rss_growth']:+.1%} "
              f"({f['rss_growth_per_procedure_mb']:+.3f} MB/procedure), fds "
              f"{f['fds_growth']:+.1%} (target <= {f['target_growth']:.0%})")
