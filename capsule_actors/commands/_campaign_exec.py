"""Campaign execution: the spec file, the Dask tasks, one row per case.

The worker task :func:`run_case` runs one case as ``capsule-actors run`` in a
subprocess (isolation: a case that crashes or hangs cannot take the worker
with it) and returns its row; only the client process writes the results
file, one complete line per row.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from capsule_actors.errors import BadInput
from capsule_actors.lab.campaign import (
    BUILTIN_SCENARIOS,
    MAX_FAULTS,
    MAX_RUNS,
    CampaignSpec,
    Case,
    make_case,
    run_argv,
)

SPEC_SCHEMA = "capsule-actors.campaign-spec/1"
ROW_SCHEMA = "capsule-actors.campaign-row/1"
TASK_RETRIES = 2  # a worker killed mid-case: Dask runs the task again
VERIFY_TIMEOUT_S = 900.0
MAX_SPEC_BYTES = 4 * 1024 * 1024
# Supervisor decisions that put the tool in a safe state (hold, retract, fault).
SAFE_LEVELS = ("warn", "retract", "fault")
CLI = (sys.executable, "-m", "capsule_actors.cli")


def spec_from_args(args: Any) -> dict[str, Any]:
    """The campaign spec (JSON-able, user scenario tables embedded) from the command line."""
    from capsule_actors.drivers.sim.faults import FAULT_KINDS

    if not 1 <= args.runs <= MAX_RUNS:
        raise BadInput(f"--runs: expected 1..{MAX_RUNS}, got {args.runs}")
    if not 0 <= args.max_faults <= MAX_FAULTS:
        raise BadInput(f"--max-faults: expected 0..{MAX_FAULTS}, got {args.max_faults}")
    if args.faults == "random":
        kinds = list(FAULT_KINDS)
    else:
        kinds = [k for k in args.faults.split(",") if k]
        unknown = sorted(set(kinds) - set(FAULT_KINDS))
        if unknown or not kinds:
            raise BadInput(f"--faults: unknown kind(s) {unknown or args.faults!r}; "
                           f"valid: random or any of {', '.join(FAULT_KINDS)}")
    names = args.scenario or list(BUILTIN_SCENARIOS)
    tables = {n: _user_table(n) for n in names if n not in BUILTIN_SCENARIOS}
    for text in args.test_weaken_supervisor:
        if "=" not in text:
            raise BadInput(f"--test-weaken-supervisor {text!r}: expected KEY=VALUE")
    return {"schema": SPEC_SCHEMA, "seed": args.seed, "scenarios": names,
            "quick": not args.full, "fault_kinds": kinds, "max_faults": args.max_faults,
            "weaken": list(args.test_weaken_supervisor), "skip": list(args.skip),
            "duration_s": args.duration, "user_tables": tables}


def _user_table(path: str) -> dict[str, Any]:
    """The scenario file resolved (every key, defaults filled in), so that a case moves every
    documented value, not only those the file names."""
    from capsule_actors.drivers.sim.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(path)
    except ScenarioError as exc:
        raise BadInput(f"--scenario: {exc}") from None
    return scenario.to_dict()


def new_campaign_dir(out: Path, spec: dict[str, Any], spec_file: str) -> None:
    """Create DIR with its spec; an existing campaign is never overwritten (use --resume)."""
    if out.is_symlink():
        raise BadInput(f"--out {out}: is a symbolic link")
    if out.exists() and any(out.iterdir()):
        raise BadInput(f"--out {out}: not empty (continue a campaign with --resume)")
    if not out.parent.is_dir():
        raise BadInput(f"--out {out}: directory {out.parent} does not exist")
    for sub in ("", "cases", "recordings"):
        (out / sub).mkdir(exist_ok=True)
    fd = os.open(out / spec_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        json.dump(spec, fh, indent=1, sort_keys=True)


def load_spec(path: Path, expect: dict[str, Any] | None = None) -> dict[str, Any]:
    """The spec file of a campaign; with ``expect``, it must describe the same campaign."""
    try:
        if path.stat().st_size > MAX_SPEC_BYTES:
            raise BadInput(f"{path}: larger than {MAX_SPEC_BYTES} bytes")
        spec = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BadInput(f"{path.parent}: not a campaign directory (no {path.name})") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BadInput(f"{path}: unreadable campaign spec ({exc})") from None
    if not isinstance(spec, dict) or spec.get("schema") != SPEC_SCHEMA:
        raise BadInput(f"{path}: not a {SPEC_SCHEMA} file")
    if expect is not None:
        diff = sorted(k for k in expect if k != "user_tables" and expect[k] != spec.get(k))
        if diff:
            raise BadInput(f"--resume: {', '.join(diff)} differ from the campaign in {path.parent}")
    case_of(spec, 0)  # validates the spec's fields
    return spec


def campaign_spec(spec: dict[str, Any]) -> CampaignSpec:
    try:
        return CampaignSpec(seed=int(spec["seed"]), scenarios=tuple(spec["scenarios"]),
                            quick=bool(spec["quick"]), fault_kinds=tuple(spec["fault_kinds"]),
                            max_faults=int(spec["max_faults"]), weaken=tuple(spec["weaken"]),
                            skip=tuple(spec["skip"]), duration_s=spec["duration_s"])
    except (KeyError, TypeError, ValueError) as exc:
        raise BadInput(f"campaign spec: {exc}") from None


def case_of(spec: dict[str, Any], index: int) -> Case:
    try:
        return make_case(campaign_spec(spec), index, spec.get("user_tables") or {})
    except ValueError as exc:
        raise BadInput(f"case {index}: {exc}") from None


def write_case_scenario(out: Path, case: Case) -> Path:
    """DIR/cases/case-NNNNNN.toml (rewritten atomically: a case's file is derived, not data)."""
    from capsule_actors.drivers.sim.scenario import dict_to_toml

    path = out / "cases" / f"case-{case.index:06d}.toml"
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(dict_to_toml(case.scenario_table), encoding="utf-8")
    os.replace(tmp, path)
    return path


def case_argv(spec: dict[str, Any], case: Case, scenario_path: Path, out: Path) -> list[str]:
    rec = out / "recordings" / f"case-{case.index:06d}.mcap"
    return run_argv(case, str(scenario_path), str(rec), campaign_spec(spec))


def finished_indices(results: Path) -> set[int]:
    """Indices with a complete row; a torn last line (the client was killed) is cut off."""
    if not results.exists():
        return set()
    data = results.read_bytes()
    end = data.rfind(b"\n") + 1
    if end < len(data):
        with open(results, "r+b") as fh:
            fh.truncate(end)
    done: set[int] = set()
    for line in data[:end].splitlines():
        try:
            done.add(int(json.loads(line)["index"]))
        except (ValueError, KeyError, TypeError):
            raise BadInput(f"{results}: a row is not a campaign row") from None
    return done


@contextlib.contextmanager
def dask_client(scheduler: str | None, workers: int | None) -> Iterator[Any]:
    """A Dask client on ``scheduler``, or on a LocalCluster of ``workers`` processes."""
    from distributed import Client, LocalCluster

    if scheduler:
        with Client(scheduler) as client:
            yield client
        return
    n = workers or os.cpu_count() or 1
    if n < 1:
        raise BadInput(f"--workers: expected >= 1, got {n}")
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                      dashboard_address="127.0.0.1:0") as cluster, Client(cluster) as client:
        print(f"capsule-actors campaign: Dask LocalCluster, {n} workers, dashboard "
              f"{client.dashboard_link}", file=sys.stderr)
        yield client


def execute(client: Any, spec: dict[str, Any], out: Path, todo: list[int], *, results: Path,
            keep_every: int, timeout_s: float, progress: bool) -> None:
    """Submit every case of ``todo``; append each row to ``results`` as it finishes."""
    from distributed import as_completed

    futures = [client.submit(run_case, spec, i, str(out), keep_every, timeout_s,
                             key=f"case-{spec['seed']}-{i}", retries=TASK_RETRIES, pure=False)
               for i in todo]
    with open(results, "a", encoding="utf-8") as fh, _progress(progress, len(todo)) as advance:
        for future in as_completed(futures):
            row = future.result()
            fh.write(json.dumps(row, sort_keys=True) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
            advance()


@contextlib.contextmanager
def _progress(enabled: bool, total: int) -> Iterator[Any]:
    if not enabled:
        yield lambda: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    with Progress("cases", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  transient=True) as bar:
        task = bar.add_task("cases", total=total)
        yield lambda: bar.advance(task)


# ----------------------------------------------------------------- the worker task


def run_case(spec: dict[str, Any], index: int, out_dir: str, keep_every: int,
             timeout_s: float) -> dict[str, Any]:
    """Run case ``index`` in a subprocess and return its row (runs on a Dask worker)."""
    out = Path(out_dir)
    case = case_of(spec, index)
    scenario_path = write_case_scenario(out, case)
    argv = case_argv(spec, case, scenario_path, out)
    rec = Path(argv[argv.index("--out") + 1])
    rec.unlink(missing_ok=True)  # a retried task: the killed attempt's partial file
    t0 = time.monotonic()
    try:
        proc = subprocess.run([*CLI, *argv], capture_output=True, text=True, timeout=timeout_s,
                              stdin=subprocess.DEVNULL, check=False)
        code, stdout, stderr = proc.returncode, proc.stdout, proc.stderr
    except subprocess.TimeoutExpired as exc:
        code, stdout, stderr = -1, "", f"timed out after {exc.timeout:g} s"
    wall_s = time.monotonic() - t0
    row = evaluate(case, code, stdout, stderr)
    row.update({"wall_s": wall_s, "command": " ".join(["capsule-actors", *argv])})
    _keep_or_drop(row, rec, keep=_failed(row) or index % keep_every == 0)
    return row


def evaluate(case: Case, code: int, stdout: str, stderr: str) -> dict[str, Any]:
    """A row from a run's exit code and ``run --json`` summary (pure)."""
    row: dict[str, Any] = {"schema": ROW_SCHEMA, "index": case.index, "case": case.describe(),
                           "exit_code": code}
    try:
        summary = json.loads(stdout) if stdout.strip() else {}
    except json.JSONDecodeError:
        summary = {}
    if not isinstance(summary, dict) or not summary:
        row["error"] = (stderr.strip().splitlines() or ["no summary"])[-1][:500]
        summary = {}
    truth = summary.get("truth") or {}
    row.update({
        "phase": summary.get("phase"),
        "steps": summary.get("steps", {}),
        "faulted": summary.get("faulted"),
        "fault_reason": summary.get("fault_reason"),
        "abort_reason": summary.get("abort_reason"),
        "true_min_distance_um": _true_min_um(summary),
        "unnoticed_unsafe_s": truth.get("unnoticed_unsafe_s"),
        "safety_events": summary.get("safety_events", {}),
        "simulated_s": summary.get("simulated_s"),
        "reactions": reactions(case, summary.get("safety_decisions") or []),
    })
    m = row["true_min_distance_um"]
    row["contact"] = m is not None and m <= 0.0
    return row


def _true_min_um(summary: dict[str, Any]) -> float | None:
    """The run's true minimum tool-to-tissue distance (truth monitor; older summaries:
    the smallest of the cleaning and scan figures)."""
    truth = summary.get("truth") or {}
    if truth.get("min_distance_um") is not None:
        return float(truth["min_distance_um"])
    found = [v for v in ((summary.get("tracking") or {}).get("true_min_distance_um"),
                         (summary.get("scan_truth") or {}).get("true_min_distance_um"))
             if isinstance(v, int | float) and math.isfinite(v)]
    return min(found) if found else None


def reactions(case: Case, decisions: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """For each fault: the first supervisor decision that made the tool safe, and how soon."""
    out = []
    for text in case.faults:
        kind, _, rest = text.partition("@")
        at_s = float(rest.split(":")[0])
        first = next((d for d in decisions
                      if d.get("level") in SAFE_LEVELS and float(d.get("t_s", -1)) >= at_s), None)
        out.append({"fault": kind, "at_s": at_s,
                    "level": first["level"] if first else None,
                    "reason": first["reason"] if first else None,
                    "time_to_safe_s": float(first["t_s"]) - at_s if first else None})
    return out


def _failed(row: dict[str, Any]) -> bool:
    return bool(row["exit_code"] != 0 or row["contact"] or (row["unnoticed_unsafe_s"] or 0) > 0)


def _keep_or_drop(row: dict[str, Any], rec: Path, *, keep: bool) -> None:
    if not rec.exists():
        row.update({"recording": None, "recording_sha256": None, "verify_exit": None})
        return
    row["recording_sha256"] = _sha256(rec)
    if not keep:
        rec.unlink()
        row.update({"recording": None, "verify_exit": None})
        return
    row["recording"] = str(rec)
    try:
        proc = subprocess.run([*CLI, "replay", str(rec), "--verify"],
                              capture_output=True, text=True, timeout=VERIFY_TIMEOUT_S,
                              stdin=subprocess.DEVNULL, check=False)
        row["verify_exit"] = proc.returncode
    except subprocess.TimeoutExpired:
        row["verify_exit"] = -1


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
