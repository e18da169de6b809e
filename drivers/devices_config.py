"""The devices file of a bench dry run (``capsule-actors run --devices FILE.toml``).

It names the serial port of each real device; a device it does not name stays
simulated. Every key is documented in ``docs/lab.md``; the shipped example is
``capsule_actors/data/bench.toml``::

    [robot]                  # RCM arm + XYZ stage controller (docs/protocols.md)
    port = "/dev/serial/by-id/usb-CAPSULE_RCM4-if00"
    baud = 115200            # optional; default the driver's (robot 115200,
    timeout_s = 0.25         #   switch 9600, iop 19200); timeout: the driver's 0.25 s
    move_to_start = false    # robot only: drive to the scenario's start pose first
    [switch]
    port = "/dev/ttyUSB1"
    [iop]
    port = "/dev/ttyUSB2"
    set_target = false       # iop only: set the controller's target to the scenario's

Only reading and validating happen here (no serial I/O): a bad file is one
:class:`~capsule_actors.errors.BadInput` line naming the file, the table and
the key.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capsule_actors.drivers.tomlfile import read_toml_file

from capsule_actors.errors import BadInput

REAL_DEVICES = ("robot", "switch", "iop")  # the devices a serial driver exists for
SIMULATED_ONLY = ("intraocular_oct", "transpupillary_oct")  # no vendor SDK here
MAX_DEVICES_FILE_BYTES = 64 * 1024  # a few lines; anything bigger is not a devices file
MAX_DEVICES_DEPTH = 2  # the file's table, then [robot] / [switch] / [iop] of scalars
MAX_PORT_CHARS = 4096  # PATH_MAX on Linux
MAX_BAUD = 10_000_000  # as `capsule-actors device --baud`: no bench UART goes past 4 Mbaud
MAX_TIMEOUT_S = 10.0  # a reply deadline beyond this would blind the supervisor's 100 ms checks
COMMON_KEYS = ("port", "baud", "timeout_s")
EXTRA_KEYS: dict[str, tuple[str, ...]] = {
    "robot": ("move_to_start",),
    "switch": (),
    "iop": ("set_target",),
}
assert set(EXTRA_KEYS) == set(REAL_DEVICES)


@dataclass(frozen=True)
class DevicePort:
    """One real device: its port and line settings (None: the driver's default)."""

    device: str
    port: str
    baud: int | None = None
    timeout_s: float | None = None
    move_to_start: bool = False  # robot
    set_target: bool = False  # iop


@dataclass(frozen=True)
class DevicesConfig:
    """What a devices file says: the real devices by name (the rest are simulated)."""

    path: str
    devices: dict[str, DevicePort]

    def is_real(self, device: str) -> bool:
        return device in self.devices

    def describe(self) -> dict[str, Any]:
        """JSON for the recording's metadata: every device, real or simulated."""
        out: dict[str, Any] = {}
        for name in (*REAL_DEVICES, *SIMULATED_ONLY):
            d = self.devices.get(name)
            out[name] = ({"real": True, "port": d.port, "baud": d.baud, "timeout_s": d.timeout_s}
                         if d is not None else {"real": False})
        return out


def load_devices(path: str | Path) -> DevicesConfig:
    """Read and validate a devices file; :class:`BadInput` (one line) on any problem."""
    p = Path(path)
    data = _read_toml(p)
    try:
        devices = _devices_from_dict(data)
    except BadInput as exc:
        raise BadInput(f"--devices {p}: {exc}") from None
    return DevicesConfig(path=str(p), devices=devices)


def _read_toml(p: Path) -> dict[str, Any]:
    return read_toml_file(p, where=f"--devices {p}", max_bytes=MAX_DEVICES_FILE_BYTES,
                          max_depth=MAX_DEVICES_DEPTH,
                          kind="a devices file")


def _devices_from_dict(data: dict[str, Any]) -> dict[str, DevicePort]:
    for name in data:
        if name in SIMULATED_ONLY:
            raise BadInput(f"[{name}]: there is no hardware driver for the {name} (no vendor "
                           "SDK); it always runs simulated, so leave it out")
        if name not in REAL_DEVICES:
            raise BadInput(f"unknown table or key {name!r}; expected tables "
                           f"{', '.join(f'[{d}]' for d in REAL_DEVICES)}")
    if not data:
        raise BadInput(f"names no device; expected at least one of "
                       f"{', '.join(f'[{d}]' for d in REAL_DEVICES)}")
    devices = {name: _device(name, data[name]) for name in REAL_DEVICES if name in data}
    seen: dict[str, str] = {}
    for d in devices.values():
        real = os.path.realpath(d.port)
        if real in seen:
            raise BadInput(f"[{d.device}] port: {d.port!r} is also the port of [{seen[real]}]")
        seen[real] = d.device
    return devices


def _device(name: str, table: Any) -> DevicePort:
    if not isinstance(table, dict):
        raise BadInput(f"{name}: expected a table [{name}] with a port, got "
                       f"{type(table).__name__} {table!r}")
    allowed = (*COMMON_KEYS, *EXTRA_KEYS[name])
    for key in table:
        if key not in allowed:
            raise BadInput(f"[{name}] {key}: unknown key; [{name}] takes {', '.join(allowed)}")
    if "port" not in table:
        raise BadInput(f"[{name}] port: missing (the serial device path)")
    return DevicePort(
        device=name, port=_port(name, table["port"]),
        baud=_baud(name, table["baud"]) if "baud" in table else None,
        timeout_s=_timeout(name, table["timeout_s"]) if "timeout_s" in table else None,
        move_to_start=_flag(name, "move_to_start", table.get("move_to_start", False)),
        set_target=_flag(name, "set_target", table.get("set_target", False)))


def _port(name: str, value: Any) -> str:
    if not isinstance(value, str):
        raise BadInput(f"[{name}] port: expected a string (a device path), got "
                       f"{type(value).__name__} {value!r}")
    if not value.strip() or "\x00" in value or len(value) > MAX_PORT_CHARS:
        raise BadInput(f"[{name}] port: expected a device path, got {value[:80]!r}")
    return value


def _baud(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise BadInput(f"[{name}] baud: expected an integer line rate, got "
                       f"{type(value).__name__} {value!r}")
    if not 0 < value <= MAX_BAUD:
        raise BadInput(f"[{name}] baud: {value} outside 1..{MAX_BAUD}")
    return value


def _timeout(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise BadInput(f"[{name}] timeout_s: expected seconds (a number), got "
                       f"{type(value).__name__} {value!r}")
    if not (math.isfinite(value) and 0 < value <= MAX_TIMEOUT_S):
        raise BadInput(f"[{name}] timeout_s: {value!r} outside (0, {MAX_TIMEOUT_S:g}] s")
    return float(value)


def _flag(name: str, key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise BadInput(f"[{name}] {key}: expected true or false, got "
                       f"{type(value).__name__} {value!r}")
    return value
