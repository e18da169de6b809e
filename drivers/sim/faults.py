"""Fault kinds, fault specifications and schedules (pure; no I/O, no clock).

A fault is a window ``[at_s, at_s + duration_s)`` of simulated time during
which one simulated device misbehaves in a named way. Faults come from the
scenario's ``[[faults]]`` tables or from the command line
(``--inject NAME@T[:DURATION][,KEY=VALUE...]``, e.g. ``ascan_dropout@2.5:0.5``
or ``second_tissue@3:2,offset_mm=-0.4``). Parameters are given in file units
(mm, ms, mmHg, ...) and converted to SI here; :attr:`FaultSpec.params` holds
SI values under SI names.

Randomness a fault needs (garbage samples, NaN positions) is drawn by the
device from its own seeded fault stream, so a schedule is deterministic given
the scenario seed.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

from capsule_actors.errors import BadInput, ScenarioError

DEVICES: tuple[str, ...] = ("robot", "intraocular_oct", "transpupillary_oct", "switch", "iop")
ROBOT_JOINTS: tuple[str, ...] = ("theta1", "theta2", "d3", "theta4")
MAX_FAULTS = 256  # a schedule longer than this is a mistake, not a test plan
MAX_FAULT_TIME_S = 86_400.0  # one day of simulated time

ParamValue = float | str


@dataclass(frozen=True)
class FaultParam:
    """One parameter of a fault kind.

    ``name`` is the file/CLI name (with its unit suffix), ``si_name`` the SI
    name stored in :attr:`FaultSpec.params`, ``scale`` converts file units to
    SI (``si = value * scale``). ``choices`` makes it a string parameter.
    """

    name: str
    si_name: str
    default: float | str
    lo: float = -math.inf
    hi: float = math.inf
    scale: float = 1.0
    choices: tuple[str, ...] = ()
    help: str = ""


@dataclass(frozen=True)
class FaultKind:
    """A kind of fault: which device it affects and what it does."""

    name: str
    device: str  # a member of DEVICES, or "" when a ``device`` parameter chooses
    default_duration_s: float
    help: str
    params: tuple[FaultParam, ...] = ()

    def param(self, name: str) -> FaultParam:
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(name)


_DEVICE_PARAM = FaultParam("device", "device", "intraocular_oct", choices=DEVICES,
                           help="which simulated device is affected")
_JOINT_PARAM = FaultParam("joint", "joint", "d3", choices=ROBOT_JOINTS,
                          help="which arm joint is affected")

FAULT_KINDS: dict[str, FaultKind] = {k.name: k for k in (
    FaultKind("ascan_dropout", "intraocular_oct", 0.5,
              "no A-scan blocks are delivered; read_ascan waits past the window"),
    FaultKind("ascan_garbage", "intraocular_oct", 0.5,
              "a fraction of the samples is replaced by uniform noise over the A-scan's range",
              (FaultParam("fraction", "fraction", 1.0, 0.0, 1.0,
                          help="share of samples replaced"),)),
    FaultKind("ascan_nan", "intraocular_oct", 0.5,
              "a fraction of the samples is NaN (a corrupted transfer)",
              (FaultParam("fraction", "fraction", 0.1, 0.0, 1.0,
                          help="share of samples set to NaN"),)),
    FaultKind("ascan_saturation", "intraocular_oct", 0.5,
              "detector saturation: samples amplified by `gain` and clipped at the clean "
              "A-scan's peak value (flat-topped edge, raised floor)",
              (FaultParam("gain", "gain", 10.0, 1.0, 1e4, help="amplification before clipping"),)),
    FaultKind("second_tissue", "intraocular_oct", 2.0,
              "a second reflecting surface appears offset from the true capsule distance "
              "(enters the tracker's search window)",
              (FaultParam("offset_mm", "offset_m", -0.4, -5.0, 5.0, 1e-3,
                          help="physical offset from the capsule along the fibre axis"),
               FaultParam("reflectivity", "reflectivity", 1.0, 0.0, 100.0,
                          help="peak amplitude relative to the capsule's peak"))),
    FaultKind("latency_spike", "", 1.0,
              "every reply / data item of the device is delayed",
              (_DEVICE_PARAM,
               FaultParam("delay_ms", "delay_s", 200.0, 0.0, 60_000.0, 1e-3,
                          help="extra delay per call"))),
    FaultKind("serial_disconnect", "", 1.0,
              "the device's link is down: every call raises DeviceDisconnected",
              (_DEVICE_PARAM,)),
    FaultKind("encoder_freeze", "robot", 1.0,
              "encoder readings freeze at their last value while the arm keeps moving"),
    FaultKind("motor_stall", "robot", 1.0,
              "one joint's motor produces no drive: the joint stops, following error grows",
              (_JOINT_PARAM,)),
    FaultKind("following_error", "robot", 1.0,
              "one joint's drive is weakened (amplifier fault): sluggish tracking, "
              "large following error",
              (_JOINT_PARAM,
               FaultParam("drive_factor", "drive_factor", 0.05, 0.0, 1.0,
                          help="remaining share of the drive's output"))),
    FaultKind("switch_no_echo", "switch", 1.0,
              "the optical switch neither moves nor echoes; set_channel times out"),
    FaultKind("iop_excursion", "iop", 2.0,
              "the pressure is pushed away from target (occluded line / leak), "
              "following the controller's first-order response",
              (FaultParam("delta_mmhg", "delta_pa", 15.0, -60.0, 60.0, 133.322387415,
                          help="pressure offset while active"),)),
)}


@dataclass(frozen=True)
class FaultSpec:
    """One scheduled fault. ``params`` are SI ``(si_name, value)`` pairs, sorted."""

    kind: str
    at_s: float
    duration_s: float
    params: tuple[tuple[str, ParamValue], ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"kind: unknown fault kind {self.kind!r}")
        if not (math.isfinite(self.at_s) and 0.0 <= self.at_s <= MAX_FAULT_TIME_S):
            raise ValueError(f"at_s: {self.at_s} outside 0..{MAX_FAULT_TIME_S:g}")
        if not (self.duration_s > 0.0):
            raise ValueError(f"duration_s: {self.duration_s} must be > 0")

    @property
    def end_s(self) -> float:
        return self.at_s + self.duration_s

    @property
    def device(self) -> str:
        """The device this fault affects."""
        kind = FAULT_KINDS[self.kind]
        return kind.device or str(self.get("device"))

    def get(self, si_name: str) -> ParamValue:
        """A parameter value (SI) by its SI name."""
        for name, value in self.params:
            if name == si_name:
                return value
        raise KeyError(f"fault {self.kind} has no parameter {si_name!r}")

    def active_at(self, t_s: float) -> bool:
        return self.at_s <= t_s < self.end_s

    def overlaps(self, t0_s: float, t1_s: float) -> bool:
        """True if the fault window intersects ``[t0_s, t1_s)``."""
        return self.at_s < t1_s and t0_s < self.end_s

    def to_dict(self) -> dict[str, Any]:
        """File-unit form (the ``[[faults]]`` table that produces this spec)."""
        kind = FAULT_KINDS[self.kind]
        out: dict[str, Any] = {"kind": self.kind, "at_s": self.at_s,
                               "duration_s": self.duration_s}
        for p in kind.params:
            value = self.get(p.si_name)
            out[p.name] = value if p.choices else _pretty(float(value) / p.scale, float(value),
                                                          p.scale)
        return out

    def to_inject(self) -> str:
        """The ``--inject`` text for this spec."""
        d = self.to_dict()
        text = f"{self.kind}@{d['at_s']:g}:{d['duration_s']:g}"
        extras = [f"{k}={v if isinstance(v, str) else format(v, 'g')}"
                  for k, v in d.items() if k not in ("kind", "at_s", "duration_s")]
        return ",".join([text, *extras])


def _pretty(file_value: float, si_value: float, scale: float) -> float:
    """``file_value`` rounded to 12 significant digits when that still maps back exactly."""
    short = float(f"{file_value:.12g}")
    return short if short * scale == si_value or short == file_value else file_value


def make_fault(table: dict[str, Any], where: str = "faults") -> FaultSpec:
    """Build a :class:`FaultSpec` from a file-unit table, validating every key.

    Raises
    ------
    BadInput
        One line naming ``where`` and the offending key.
    """
    if not isinstance(table, dict):
        raise ScenarioError(f"{where or 'fault'}: expected a table, got {type(table).__name__}")
    kind_name = table.get("kind")
    if not isinstance(kind_name, str):
        raise ScenarioError(f"{_at(where, 'kind')}: missing or not a string")
    kind = FAULT_KINDS.get(kind_name)
    if kind is None:
        raise ScenarioError(f"{_at(where, 'kind')}: unknown fault kind {kind_name!r} "
                            f"(kinds: {', '.join(FAULT_KINDS)}; `capsule-actors faults`)")
    known = {"kind", "at_s", "duration_s", *(p.name for p in kind.params)}
    for key in table:
        if key not in known:
            raise ScenarioError(f"{_at(where, key)}: unknown key for fault {kind_name} "
                                f"(known: {', '.join(sorted(known))})")
    at_s = _number(table, "at_s", where, None, 0.0, MAX_FAULT_TIME_S)
    duration_s = _number(table, "duration_s", where, kind.default_duration_s, 0.0,
                         math.inf, lo_open=True)
    params: list[tuple[str, ParamValue]] = []
    for p in kind.params:
        if p.choices:
            value = table.get(p.name, p.default)
            if value not in p.choices:
                raise ScenarioError(f"{_at(where, p.name)}: {value!r} is not one of "
                                    f"{', '.join(p.choices)}")
            params.append((p.si_name, str(value)))
        else:
            value_f = _number(table, p.name, where, float(p.default), p.lo, p.hi)
            params.append((p.si_name, value_f * p.scale))
    return FaultSpec(kind_name, at_s, duration_s, tuple(sorted(params)))


def _number(table: dict[str, Any], key: str, where: str, default: float | None,
            lo: float, hi: float, lo_open: bool = False) -> float:
    if key not in table:
        if default is None:
            raise ScenarioError(f"{_at(where, key)}: missing")
        return default
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(f"{_at(where, key)}: expected a number, got {value!r}")
    v = float(value)
    below = v <= lo if lo_open else v < lo
    if math.isnan(v) or below or v > hi:
        allowed = f"> {lo:g}" if lo_open and hi == math.inf else f"{lo:g}..{hi:g}"
        raise ScenarioError(f"{_at(where, key)}: {value!r} is out of range ({allowed})")
    return v


def _at(where: str, key: str) -> str:
    """``where.key`` (scenario tables) or just ``key`` (``where`` empty)."""
    return f"{where}.{key}" if where else key


_INJECT_RE = re.compile(
    r"^(?P<kind>[a-z_]+)@(?P<at>[^:,]+)(?::(?P<dur>[^,]+))?(?P<rest>(?:,[^,]+)*)$")


def parse_inject(text: str) -> FaultSpec:
    """Parse ``NAME@T[:DURATION][,KEY=VALUE...]`` (T, DURATION in seconds).

    Examples: ``ascan_dropout@2.5:0.5``, ``motor_stall@4:1,joint=theta1``,
    ``latency_spike@1,device=robot,delay_ms=300``.

    Raises
    ------
    BadInput
        One line saying what is wrong and showing the syntax.
    """
    syntax = "expected NAME@T[:DURATION][,KEY=VALUE...], e.g. ascan_dropout@2.5:0.5"
    m = _INJECT_RE.match(text.strip())
    if m is None:
        raise BadInput(f"--inject {text!r}: {syntax}")
    table: dict[str, Any] = {"kind": m["kind"]}
    try:
        table["at_s"] = float(m["at"])
        if m["dur"] is not None:
            table["duration_s"] = float(m["dur"])
    except ValueError:
        raise BadInput(f"--inject {text!r}: time and duration must be numbers; {syntax}") from None
    for item in filter(None, m["rest"].split(",")):
        key, sep, value = item.partition("=")
        if not sep or not key or not value:
            raise BadInput(f"--inject {text!r}: parameter {item!r} is not KEY=VALUE; {syntax}")
        try:
            table[key] = float(value)
        except ValueError:
            table[key] = value
    try:
        return make_fault(table, where="")
    except ScenarioError as exc:
        raise BadInput(f"--inject {text!r}: {exc}") from None


class FaultSchedule:
    """Which faults are active when, per device.

    Parameters
    ----------
    faults : sequence of FaultSpec
        At most :data:`MAX_FAULTS`.
    """

    def __init__(self, faults: tuple[FaultSpec, ...] | list[FaultSpec] = ()) -> None:
        if len(faults) > MAX_FAULTS:
            raise ValueError(f"faults: {len(faults)} exceeds {MAX_FAULTS}")
        self._faults = tuple(sorted(faults, key=lambda f: (f.at_s, f.kind, f.params)))
        self._by_device: dict[str, tuple[FaultSpec, ...]] = {
            d: tuple(f for f in self._faults if f.device == d) for d in DEVICES}

    @property
    def faults(self) -> tuple[FaultSpec, ...]:
        return self._faults

    def for_device(self, device: str) -> tuple[FaultSpec, ...]:
        if device not in self._by_device:
            raise ValueError(f"device: {device!r} not one of {DEVICES}")
        return self._by_device[device]

    def active(self, device: str, t_s: float) -> tuple[FaultSpec, ...]:
        """Faults of ``device`` active at ``t_s`` (in schedule order)."""
        return tuple(f for f in self.for_device(device) if f.active_at(t_s))

    def active_kind(self, device: str, kind: str, t_s: float) -> FaultSpec | None:
        """The first active fault of ``kind`` on ``device`` at ``t_s``, or None."""
        for f in self.for_device(device):
            if f.kind == kind and f.active_at(t_s):
                return f
        return None

    def overlapping(self, device: str, t0_s: float, t1_s: float) -> tuple[FaultSpec, ...]:
        """Faults of ``device`` whose window intersects ``[t0_s, t1_s)``."""
        return tuple(f for f in self.for_device(device) if f.overlaps(t0_s, t1_s))

    def next_end_after(self, device: str, kind: str, t_s: float) -> float | None:
        """End time of the active ``kind`` window covering ``t_s`` (merging overlaps)."""
        end = None
        changed = True
        while changed:
            changed = False
            probe = t_s if end is None else end
            for f in self.for_device(device):
                if f.kind == kind and f.active_at(probe) and (end is None or f.end_s > end):
                    end = f.end_s
                    changed = True
        return end
