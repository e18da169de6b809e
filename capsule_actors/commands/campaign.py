"""``capsule-actors campaign``: Monte-Carlo safety campaigns on Dask.

    capsule-actors campaign --runs N --out DIR [--seed S] [--scenario F ...] [--full]
                            [--faults random|KIND,...] [--max-faults K]
                            [--scheduler ADDR | --workers W] [--resume]
    capsule-actors campaign show DIR INDEX     the exact `run` command of one case
    capsule-actors campaign report DIR         the safety table (markdown + PNG in DIR)

Each case (a perturbed scenario, a run seed, 0..K random faults; drawn from
the campaign seed and its index alone, capsule_actors/lab/campaign.py) is one
Dask task that runs ``capsule-actors run`` in a subprocess and returns one
row; rows are appended to DIR/results.jsonl as they finish (one line each,
written by this process only, so a killed worker never leaves half a row:
Dask retries its task). Recordings are kept for failures and a sample of
successes and re-verified with ``replay --verify`` on the worker.

Exit codes: 0 the campaign ran (``report``: no contact and no unnoticed unsafe
time); 1 ``report`` found a run with contact or unnoticed unsafe time; 2 bad
input. On a real cluster, DIR must be a path every worker can write.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from capsule_actors.commands import _campaign_exec as ex

SPEC_FILE = "campaign.json"
RESULTS_FILE = "results.jsonl"
DEFAULT_SEED = 1
KEEP_SUCCESS_EVERY = 20  # keep (and verify) one successful case's recording in 20


def add_parser(subparsers: Any) -> None:
    p = subparsers.add_parser("campaign", help="randomized faulted procedures on Dask, one table",
                              description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--runs", type=int, metavar="N", help="number of cases (indices 0..N-1)")
    p.add_argument("--out", metavar="DIR", help="campaign directory (spec, results, recordings)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help=f"campaign seed (default {DEFAULT_SEED})")
    p.add_argument("--scenario", action="append", default=[], metavar="F",
                   help="scenario TOML or a built-in name (phantom, pig); repeatable "
                        "(default: phantom and pig)")
    p.add_argument("--full", action="store_true",
                   help="full procedures (default: --quick procedures)")
    p.add_argument("--faults", default="random", metavar="random|KIND,...",
                   help="fault kinds to draw from (default: every kind)")
    p.add_argument("--max-faults", type=int, default=2, metavar="K",
                   help="at most K faults per case (default 2)")
    p.add_argument("--skip", action="append", default=[], metavar="STEP",
                   help="a procedure step every case skips, repeatable (reduced campaigns)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="cap on each run's simulated seconds (default: run's)")
    p.add_argument("--scheduler", metavar="ADDR", help="Dask scheduler address (a cluster)")
    p.add_argument("--workers", type=int, default=None, metavar="W",
                   help="LocalCluster worker processes (default: one per core)")
    p.add_argument("--resume", action="store_true",
                   help="continue the campaign in DIR: skip finished cases")
    p.add_argument("--timeout", type=float, default=1800.0, metavar="S",
                   help="wall-clock cap per case (default 1800 s)")
    p.add_argument("--test-weaken-supervisor", action="append", default=[], metavar="KEY=VALUE",
                   help="TEST ONLY: pass a weakened interlock to every run (shows that the "
                        "campaign finds it)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    sub = p.add_subparsers(dest="campaign_action", metavar="ACTION")
    s = sub.add_parser("show", help="the exact run command of one case",
                       description="Print the `capsule-actors run` command that replays case "
                                   "INDEX by hand (writes its scenario file into DIR/cases/).")
    s.add_argument("dir", metavar="DIR", help="campaign directory")
    s.add_argument("index", type=int, metavar="INDEX", help="case index")
    r = sub.add_parser("report", help="the safety table of a campaign",
                       description="Print the safety table, write DIR/report.md and "
                                   "DIR/min_distance.png; exit 1 on any contact or unnoticed "
                                   "unsafe time.")
    r.add_argument("dir", metavar="DIR", help="campaign directory")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.campaign_action == "show":
        return _show(Path(args.dir), args.index)
    if args.campaign_action == "report":
        from capsule_actors.commands import _campaign_report

        return _campaign_report.report(Path(args.dir), RESULTS_FILE)
    return _run_campaign(args)


def _run_campaign(args: argparse.Namespace) -> int:
    from capsule_actors.errors import BadInput

    if args.runs is None or args.out is None:
        raise BadInput("campaign: --runs N and --out DIR are required (or: show, report)")
    out = Path(args.out)
    spec = ex.spec_from_args(args)
    if args.resume:
        spec = ex.load_spec(out / SPEC_FILE, expect=spec)
    else:
        ex.new_campaign_dir(out, spec, SPEC_FILE)
    done = ex.finished_indices(out / RESULTS_FILE)
    todo = [i for i in range(args.runs) if i not in done]
    print(f"capsule-actors campaign: {len(todo)} of {args.runs} cases to run "
          f"({len(done)} already in {out / RESULTS_FILE})", file=sys.stderr)
    progress = not args.no_progress and sys.stderr.isatty()
    with ex.dask_client(args.scheduler, args.workers) as client:
        ex.execute(client, spec, out, todo, results=out / RESULTS_FILE,
                   keep_every=KEEP_SUCCESS_EVERY, timeout_s=args.timeout, progress=progress)
    return 0


def _show(out: Path, index: int) -> int:
    spec = ex.load_spec(out / SPEC_FILE)
    case = ex.case_of(spec, index)
    scenario_path = ex.write_case_scenario(out, case)
    argv = ex.case_argv(spec, case, scenario_path, out)
    print(json.dumps(case.describe(), sort_keys=True), file=sys.stderr)
    print(" ".join(["capsule-actors", *(_quote(a) for a in argv)]))
    return 0


def _quote(arg: str) -> str:
    import shlex

    return shlex.quote(os.fspath(arg))
