"""``capsule-actors serve``: the long-running service, operated like a lab instrument.

Holds the devices open (simulated on the wall clock by default; the serial
robot, switch and IOP a ``--devices`` file names), watches their health,
and runs procedures on operator command, each recorded to its own MCAP file
in ``--runs-dir`` (plus ``idle-*.mcap`` between procedures). Operate it with
``capsule-actors ctl COMMAND`` on the socket ``RUNS_DIR/capsule-actors.sock``
(owner-only). SIGTERM / SIGINT: retract if a procedure runs, close every
recording, exit 0; a second signal exits at once (exit 1). docs/service.md.

Exit codes: 0 after a clean shutdown; 1 devices refused to prepare (bench)
or a forced exit; 2 bad input (scenario, devices file, runs directory,
another service on that directory).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

DEFAULT_RUNS_DIR = "runs"


def add_parser(subparsers: Any) -> None:
    from capsule_actors.service.service import IDLE_ROTATE_BYTES, IDLE_ROTATE_S, MIN_FREE_BYTES

    p = subparsers.add_parser("serve", help="run the long-running service (operate with ctl)",
                              description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: built-in phantom)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: the scenario's)")
    p.add_argument("--devices", metavar="FILE.toml",
                   help="the serial robot, switch and IOP named in FILE are real, the rest "
                        "simulated (docs/lab.md)")
    p.add_argument("--runs-dir", default=DEFAULT_RUNS_DIR, metavar="DIR",
                   help=f"recordings, the socket and serve.log (default {DEFAULT_RUNS_DIR}/)")
    p.add_argument("--min-free-mb", type=float, default=MIN_FREE_BYTES / 2**20, metavar="MB",
                   help="refuse to start a procedure with less free disk; a running one is "
                        "held below a quarter of it (default %(default).0f)")
    p.add_argument("--idle-rotate-s", type=float, default=IDLE_ROTATE_S, metavar="S",
                   help="start a new idle recording after S seconds (default %(default).0f)")
    p.add_argument("--idle-rotate-mb", type=float, default=IDLE_ROTATE_BYTES / 2**20,
                   metavar="MB", help="... or once it reaches MB (default %(default).0f)")
    p.add_argument("--clock-rate", type=float, default=1.0, metavar="R",
                   help="simulated devices only: clock seconds per real second (default 1; "
                        "0.25 gives every deadline 4x the slack on a loaded machine)")
    p.set_defaults(func=run)


def _positive(name: str, value: float) -> float:
    from capsule_actors.errors import BadInput

    if not (math.isfinite(value) and value > 0):
        raise BadInput(f"{name}: expected a number > 0, got {value!r}")
    return value


def run(args: argparse.Namespace) -> int:
    from capsule_actors.drivers.devices_config import load_devices
    from capsule_actors.drivers.sim.scenario import load_scenario
    from capsule_actors.errors import BadInput
    from capsule_actors.service.service import ServeConfig, Service, log_to

    runs_dir = Path(args.runs_dir)
    if runs_dir.exists() and not runs_dir.is_dir():
        raise BadInput(f"--runs-dir {runs_dir}: not a directory")
    if not runs_dir.exists():
        if not runs_dir.parent.is_dir():
            raise BadInput(f"--runs-dir {runs_dir}: parent directory does not exist")
        runs_dir.mkdir()
    if not (0.01 <= args.clock_rate <= 1.0):
        raise BadInput(f"--clock-rate: expected 0.01..1, got {args.clock_rate!r}")
    if args.devices and args.clock_rate != 1.0:
        raise BadInput("--clock-rate: real devices (--devices) run at rate 1")
    config = ServeConfig(
        runs_dir=runs_dir,
        min_free_bytes=int(_positive("--min-free-mb", args.min_free_mb) * 2**20),
        idle_rotate_s=_positive("--idle-rotate-s", args.idle_rotate_s),
        idle_rotate_bytes=int(_positive("--idle-rotate-mb", args.idle_rotate_mb) * 2**20),
        clock_rate=args.clock_rate)
    scenario = load_scenario(args.scenario, seed=args.seed)
    devices = load_devices(args.devices) if args.devices else None
    undo = log_to(runs_dir)
    try:
        return Service(scenario, devices, config).run()
    finally:
        undo()
