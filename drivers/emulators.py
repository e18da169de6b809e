"""Device emulators serving the real wire protocols on a pseudo-terminal.

A :class:`PtyEmulator` owns the master side of a pty (``os.openpty`` with the
slave in raw mode) and runs in its own thread, so a driver under test talks to
the slave path exactly as it would to ``/dev/ttyUSB0``. Behind it sits a
device model:

- :class:`RobotModel`: 7 axes (θ1, θ2, d3, θ4, stage x, y, z) moving toward
  their set-points under a rate limit, followed by a first-order servo lag;
  encoders quantise to 1 µrad / 1 µm; set-points outside the joint limits get
  ``ERR 4 LIMIT <axis>``.
- :class:`SwitchModel`: a 1x2 optical switch that echoes after 5 ms.
- :class:`IOPModel`: pressure approaching its target as a first-order lag,
  read with Gaussian noise from a seeded ``numpy.random.Generator``.

Faults for tests (:meth:`PtyEmulator.inject`): garbage bytes before the next
replies, no reply, a corrupted reply (wrong checksum; for the checksum-less
switch an out-of-range channel byte), and :meth:`PtyEmulator.unplug` /
:meth:`PtyEmulator.replug`, which close the pty master and open a new one
behind the same symlink, the way udev re-creates ``/dev/serial/by-id/...``
when a USB adapter comes back.

The emulator stands in for hardware, which keeps its own time: it reads a
monotonic clock (injectable) instead of the run's clock, on purpose.
"""

from __future__ import annotations

import contextlib
import enum
import math
import os
import queue
import select
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from capsule_actors.drivers import protocols as p

from capsule_actors.errors import BadInput, FrameError
from capsule_actors.kinematics import JointLimits

EMULATOR_READ_BYTES = 4_096
EMULATOR_CALL_TIMEOUT_S = 5.0  # a control call (unplug, inject) the thread must finish in
EMULATOR_IDLE_POLL_S = 0.5  # select timeout when nothing is scheduled (stop uses a pipe)
GARBAGE_BYTES = 24  # bytes of noise per GARBAGE fault


class Fault(enum.Enum):
    """Faults the emulator can inject into its next replies."""

    GARBAGE = "garbage"  # noise bytes (no frame start byte) before the reply
    NO_REPLY = "no_reply"  # the request is swallowed
    CORRUPT = "corrupt"  # wrong checksum (robot, iop) / out-of-range channel (switch)


@dataclass(frozen=True)
class Reply:
    """Bytes a device sends, ``delay_s`` after the request arrived."""

    data: bytes
    delay_s: float


class DeviceServer(Protocol):
    """The protocol side of an emulated device."""

    name: str
    frame_start: bytes  # a byte that garbage must never contain

    def new_framer(self) -> p.LineFramer | p.SwitchFramer: ...

    def handle(self, frame: bytes, now_s: float) -> Reply | None: ...

    def corrupt(self, reply: bytes) -> bytes: ...


def _corrupt_line_checksum(reply: bytes) -> bytes:
    """Flip the checksum of a ``...*CK\\n`` line to a different valid-looking value."""
    star = reply.rindex(b"*")
    wrong = int(reply[star + 1:star + 3], 16) ^ 0x5A
    return reply[:star + 1] + f"{wrong:02X}".encode("ascii") + reply[star + 3:]


def _line_checksum_ok(frame: bytes) -> bool:
    body, sep, rest = frame[1:].rstrip(b"\r\n").rpartition(b"*")
    return bool(sep) and rest == f"{p.xor_checksum(body):02X}".encode("ascii")


# ------------------------------------------------------------------- robot model

ROBOT_AXES = ("theta1", "theta2", "d3", "theta4", "x", "y", "z")
ROBOT_LINEAR = np.array([False, False, True, False, True, True, True])
# Joint limits (rad for rotations, m for d3 and the stage), the controller's hard
# travel: θ1 -85..+35°, θ2 ±45° tilt about the RCM, d3 insertion 0..30 mm, θ4
# roll ±180°, stage ±25 mm. They contain the arm's software limits
# (kinematics.JointLimits, checked below), so every pose the procedure plans is
# accepted (its start pose has θ1 = -50°).
ROBOT_LOWER = np.array([math.radians(-85.0), math.radians(-45.0), 0.0, -math.pi,
                        -0.025, -0.025, -0.025])
ROBOT_UPPER = np.array([math.radians(35.0), math.radians(45.0), 0.030, math.pi,
                        0.025, 0.025, 0.025])
_ARM = JointLimits()
# Rate limits: 0.6 rad/s tilt, 10 mm/s insertion, 2 rad/s roll, 5 mm/s stage: above
# the arm's velocity limits x 1.05 (what the supervisor lets through), so the
# emulated axes keep up with every command the system may send.
ROBOT_RATE = np.array([0.6, 0.6, 0.010, 2.0, 0.005, 0.005, 0.005])
ROBOT_SERVO_TAU_S = 0.010  # first-order lag of each axis behind its profile
ROBOT_STEP_S = 0.001  # integration step: tau / 10
ROBOT_MAX_STEPS = 5_000  # 5 s of motion per advance; longer gaps use coarser steps
ROBOT_FOLLOWING_LIMIT_M = 0.5e-3  # d3 lag at 10 mm/s is 0.1 mm: 5x margin
ROBOT_RESOLUTION = 1e-6  # 1 µm (linear) and 1 µrad (rotary) encoders: same SI number
ROBOT_WIRE_PER_SI = np.where(ROBOT_LINEAR, p.NM_PER_M, p.URAD_PER_RAD)
ROBOT_REPLY_DELAY_S = 0.002
ROBOT_IDENTITY = ("CAPSULE", "RCM4-EMU", "1.0")
assert np.all(ROBOT_LOWER < ROBOT_UPPER)
assert np.all(ROBOT_LOWER[:4] <= _ARM.lower)
assert np.all(_ARM.upper <= ROBOT_UPPER[:4])
assert np.all(ROBOT_RATE[:4] >= 1.05 * _ARM.velocity)
assert ROBOT_RATE[2] * ROBOT_SERVO_TAU_S < ROBOT_FOLLOWING_LIMIT_M
assert ROBOT_STEP_S <= ROBOT_SERVO_TAU_S / 10


@dataclass
class RobotModel:
    """The arm and stage: rate-limited profile, servo lag, quantised encoders."""

    setpoint: np.ndarray = field(default_factory=lambda: np.zeros(7))
    profile: np.ndarray = field(default_factory=lambda: np.zeros(7))
    actual: np.ndarray = field(default_factory=lambda: np.zeros(7))
    estop: bool = False
    drive_fault: bool = False

    def advance(self, dt_s: float) -> None:
        """Move ``dt_s`` seconds forward in steps of at most ROBOT_STEP_S (bounded count)."""
        assert dt_s >= 0.0, dt_s
        n_steps = min(ROBOT_MAX_STEPS, max(1, math.ceil(dt_s / ROBOT_STEP_S)))
        h_s = dt_s / n_steps
        lag = 1.0 - math.exp(-h_s / ROBOT_SERVO_TAU_S)
        for _ in range(n_steps):
            step = np.clip(self.setpoint - self.profile, -ROBOT_RATE * h_s, ROBOT_RATE * h_s)
            self.profile = self.profile + step
            self.actual = self.actual + (self.profile - self.actual) * lag

    def _check(self, target: np.ndarray, axes: slice) -> str | None:
        for i in range(7)[axes]:
            if not ROBOT_LOWER[i] <= target[i - axes.start] <= ROBOT_UPPER[i]:
                return ROBOT_AXES[i]
        return None

    def move_joints(self, target: np.ndarray) -> str | None:
        """Set the four joint set-points; returns the first axis out of limits, if any."""
        bad = self._check(target, slice(0, 4))
        if bad is None:
            self.setpoint = np.concatenate([target, self.setpoint[4:]])
        return bad

    def move_stage(self, target: np.ndarray) -> str | None:
        bad = self._check(target, slice(4, 7))
        if bad is None:
            self.setpoint = np.concatenate([self.setpoint[:4], target])
        return bad

    def halt(self) -> None:
        """Stop the profile where it is; the servo settles onto it."""
        self.setpoint = self.profile.copy()

    def encoders(self) -> np.ndarray:
        """Encoder readings in wire units (µrad, nm), quantised to 1 µrad / 1 µm."""
        quantised = np.round(self.actual / ROBOT_RESOLUTION) * ROBOT_RESOLUTION
        return np.round(quantised * ROBOT_WIRE_PER_SI).astype(np.int64)

    def following_error_m(self) -> float:
        """d3 profile minus d3 actual, quantised to the 1 µm encoder."""
        return round((self.profile[2] - self.actual[2]) / 1e-6) * 1e-6

    def flags(self) -> int:
        moving = np.any(np.abs(self.setpoint - self.actual) > ROBOT_RESOLUTION)
        return ((p.ROBOT_FLAG_ESTOP if self.estop else 0)
                | (p.ROBOT_FLAG_DRIVE if self.drive_fault else 0)
                | (p.ROBOT_FLAG_FOLLOWING
                   if abs(self.following_error_m()) > ROBOT_FOLLOWING_LIMIT_M else 0)
                | (p.ROBOT_FLAG_MOVING if moving else 0))


class RobotServer:
    """Serves the robot protocol (``docs/protocols.md``) from a :class:`RobotModel`."""

    name = "robot"
    frame_start = p.ROBOT_REPLY_START + p.ROBOT_REQUEST_START

    def __init__(self, model: RobotModel | None = None) -> None:
        self.model = model or RobotModel()
        self._last_s: float | None = None

    def new_framer(self) -> p.LineFramer:
        return p.LineFramer(p.ROBOT_REQUEST_START)

    def corrupt(self, reply: bytes) -> bytes:
        return _corrupt_line_checksum(reply)

    def handle(self, frame: bytes, now_s: float) -> Reply | None:
        self._last_s = _advance_model(self.model, self._last_s, now_s)
        seq_text = frame[1:].split(b" ", 1)[0]
        seq = int(seq_text) if seq_text.isdigit() and int(seq_text) < p.ROBOT_SEQ_MODULUS else 0
        if not _line_checksum_ok(frame):
            return self._reply(seq, "ERR", (p.ROBOT_ERR_CHECKSUM, "CHECKSUM"))
        try:
            request = p.parse_robot_request(frame)
        except FrameError:
            return self._reply(seq, "ERR", (p.ROBOT_ERR_SYNTAX, "SYNTAX", "FRAME"))
        word, fields = self._dispatch(request)
        return self._reply(request.seq, word, fields)

    @staticmethod
    def _reply(seq: int, word: str, fields: tuple[object, ...]) -> Reply:
        return Reply(p.encode_robot_reply(seq, word, fields), ROBOT_REPLY_DELAY_S)

    def _dispatch(self, request: p.RobotRequest) -> tuple[str, tuple[object, ...]]:
        arity = {"ID?": 0, "STA?": 0, "HLT": 0, "MOV": 4, "STG": 3}
        if request.command not in arity:
            return "ERR", (p.ROBOT_ERR_SYNTAX, "SYNTAX", "UNKNOWN", request.command)
        if len(request.args) != arity[request.command]:
            return "ERR", (p.ROBOT_ERR_SYNTAX, "SYNTAX", "ARGS")
        if request.command == "ID?":
            return "ID", ROBOT_IDENTITY
        if request.command == "STA?":
            return "STA", self._status()
        if request.command == "HLT":
            self.model.halt()
            return "OK", ()
        try:
            counts = np.array([p.parse_wire_int(a, "arg", "robot") for a in request.args])
        except FrameError:
            return "ERR", (p.ROBOT_ERR_RANGE, "RANGE")
        return self._move(request.command, counts)

    def _move(self, command: str, counts: np.ndarray) -> tuple[str, tuple[object, ...]]:
        if self.model.estop:
            return "ERR", (p.ROBOT_ERR_ESTOP, "ESTOP")
        axes = slice(0, 4) if command == "MOV" else slice(4, 7)
        target = counts / ROBOT_WIRE_PER_SI[axes]
        move = self.model.move_joints if command == "MOV" else self.model.move_stage
        bad = move(target)
        if bad is not None:
            return "ERR", (p.ROBOT_ERR_LIMIT, "LIMIT", bad.upper())
        return "OK", ()

    def _status(self) -> tuple[object, ...]:
        counts = self.model.encoders()
        ferr_nm = round(self.model.following_error_m() * p.NM_PER_M)
        return (*(int(c) for c in counts), ferr_nm, f"{self.model.flags():02X}")


# ------------------------------------------------------------------ switch model

SWITCH_LATENCY_S = 0.005  # opto-mechanical switching time before the echo


class SwitchServer:
    """A 1xN Agiltron-style switch: set echoes after the switching latency."""

    name = "switch"
    frame_start = bytes((p.SWITCH_HEADER,))

    def __init__(self, n_channels: int = p.SWITCH_CHANNELS, channel: int = 1) -> None:
        assert 1 <= channel <= n_channels, channel
        self.n_channels = n_channels
        self.channel = channel

    def new_framer(self) -> p.SwitchFramer:
        return p.SwitchFramer()

    def corrupt(self, reply: bytes) -> bytes:
        return reply[:3] + bytes((0x07,))  # a channel this switch does not have

    def handle(self, frame: bytes, now_s: float) -> Reply | None:
        _, cmd, _, channel = frame
        if cmd == p.SWITCH_CMD_QUERY:
            return Reply(bytes((p.SWITCH_HEADER, p.SWITCH_CMD_QUERY, 0, self.channel)), 0.0)
        if not 1 <= channel <= self.n_channels:
            return None  # the device ignores a channel it does not have
        self.channel = channel
        return Reply(frame, SWITCH_LATENCY_S)


# --------------------------------------------------------------------- IOP model

IOP_TAU_S = 2.0  # infusion-line pressure settles as a first-order lag
IOP_NOISE_PA = 3.0  # 1-sigma sensor noise (~0.02 mmHg)
IOP_INITIAL_PA = 2_000.0  # ~15 mmHg, a normal eye
IOP_REPLY_DELAY_S = 0.002
IOP_IDENTITY = ("CAPSULE", "IOP-EMU", "1.0")


@dataclass
class IOPModel:
    """Pressure approaching the target, read with seeded Gaussian noise."""

    rng: np.random.Generator
    pressure_pa: float = IOP_INITIAL_PA
    target_pa: float = IOP_INITIAL_PA
    tau_s: float = IOP_TAU_S
    noise_pa: float = IOP_NOISE_PA

    def advance(self, dt_s: float) -> None:
        """Exact first-order step: p <- target + (p - target) * exp(-dt / tau)."""
        assert dt_s >= 0.0, dt_s
        decay = math.exp(-dt_s / self.tau_s)
        self.pressure_pa = self.target_pa + (self.pressure_pa - self.target_pa) * decay

    def reading_pa(self) -> int:
        return round(self.pressure_pa + self.rng.normal(0.0, self.noise_pa))


def _advance_model(model: RobotModel | IOPModel, last_s: float | None, now_s: float) -> float:
    """Step a device model by the time since the previous frame; returns the new mark."""
    if last_s is not None:
        model.advance(max(0.0, now_s - last_s))
    return now_s


class IOPServer:
    """Serves the IOP protocol from an :class:`IOPModel`."""

    name = "iop"
    frame_start = p.IOP_START

    def __init__(self, model: IOPModel) -> None:
        self.model = model
        self._last_s: float | None = None

    def new_framer(self) -> p.LineFramer:
        return p.LineFramer(p.IOP_START)

    def corrupt(self, reply: bytes) -> bytes:
        return _corrupt_line_checksum(reply)

    def handle(self, frame: bytes, now_s: float) -> Reply | None:
        self._last_s = _advance_model(self.model, self._last_s, now_s)
        if not _line_checksum_ok(frame):
            return self._reply("ERR", (p.IOP_ERR_CHECKSUM, "CHECKSUM"))
        try:
            word, fields = p.parse_iop(frame, "iop request")
        except FrameError:
            return self._reply("ERR", (p.IOP_ERR_SYNTAX, "SYNTAX"))
        if word == "ID?" and not fields:
            return self._reply("ID", IOP_IDENTITY)
        if word == "PRS?" and not fields:
            return self._reply("PRS", (self.model.reading_pa(), round(self.model.target_pa)))
        if word == "TGT" and len(fields) == 1:
            return self._set_target(fields[0])
        return self._reply("ERR", (p.IOP_ERR_SYNTAX, "SYNTAX"))

    def _set_target(self, text: str) -> Reply:
        try:
            target_pa = p.parse_wire_int(text, "target_pa", "iop")
        except FrameError:
            return self._reply("ERR", (p.IOP_ERR_SYNTAX, "SYNTAX"))
        if not 0 <= target_pa <= p.IOP_TARGET_MAX_PA:
            return self._reply("ERR", (p.IOP_ERR_RANGE, "RANGE"))
        self.model.target_pa = float(target_pa)
        return self._reply("TGT", (target_pa,))

    @staticmethod
    def _reply(word: str, fields: tuple[object, ...]) -> Reply:
        return Reply(p.encode_iop(word, fields), IOP_REPLY_DELAY_S)


# -------------------------------------------------------------------- pty server


@dataclass
class EmulatorStats:
    requests: int = 0
    replies: int = 0
    dropped_replies: int = 0  # NO_REPLY faults and writes to a full or closed pty
    unplugs: int = 0


class PtyEmulator:
    """Serve ``server``'s protocol on a pty from a background thread.

    Parameters
    ----------
    server : the device (:class:`RobotServer`, :class:`SwitchServer`, :class:`IOPServer`).
    link_path : if given, a symlink to the pty slave kept there (re-pointed by
        :meth:`replug`); :attr:`port` is then this stable path.
    rng : source of garbage bytes (seeded for reproducible faults).
    clock_s : monotonic seconds (the device's own clock; injectable).
    """

    def __init__(self, server: DeviceServer, *, link_path: str | None = None,
                 rng: np.random.Generator | None = None,
                 clock_s: Callable[[], float] = time.monotonic) -> None:
        self.server = server
        self.stats = EmulatorStats()
        self._link_path = link_path
        self._linked = False  # the symlink at link_path is ours to remove
        self._rng = rng or np.random.default_rng(0)
        self._clock_s = clock_s
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_name = ""
        self._framer = server.new_framer()
        self._pending: list[tuple[float, bytes]] = []
        self._faults: list[Fault] = []
        self._calls: queue.Queue[tuple[Callable[[], object], threading.Event]] = queue.Queue()
        self._wake_r, self._wake_w = os.pipe()
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=f"emulator-{server.name}",
                                        daemon=True)

    @property
    def port(self) -> str:
        """The path a driver opens: the symlink if one was asked for, else the pty slave."""
        return self._link_path or self._slave_name

    # ------------------------------------------------------------ control API

    def start(self) -> str:
        """Create the pty, start serving; returns :attr:`port`."""
        self._plug()
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Stop the thread and release the pty (idempotent)."""
        if self._thread.is_alive():
            self._stopping.set()
            os.write(self._wake_w, b"x")
            self._thread.join(EMULATOR_CALL_TIMEOUT_S)
            assert not self._thread.is_alive(), "emulator thread did not stop"
        self._unplug_now()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> PtyEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def inject(self, fault: Fault, count: int = 1) -> None:
        """Apply ``fault`` to the next ``count`` replies."""
        assert count >= 1, count
        self._call(lambda: self._faults.extend([fault] * count))

    def send_raw(self, data: bytes) -> None:
        """Write ``data`` to the driver now (unsolicited bytes)."""
        self._call(lambda: self._write(data))

    def unplug(self) -> None:
        """Close the pty master (the driver sees EIO / hang-up) and remove the symlink."""
        self._call(self._unplug_now)
        self.stats.unplugs += 1

    def replug(self) -> str:
        """Open a fresh pty (behind the same symlink, if any); returns :attr:`port`."""
        self._call(self._plug)
        return self.port

    def _call(self, fn: Callable[[], object]) -> None:
        if not self._thread.is_alive():
            fn()
            return
        done = threading.Event()
        self._calls.put((fn, done))
        os.write(self._wake_w, b"x")
        if not done.wait(EMULATOR_CALL_TIMEOUT_S):
            raise RuntimeError(f"{self.server.name} emulator did not run a control call")

    # ------------------------------------------------------------ thread side

    def _plug(self) -> None:
        assert self._master is None, "already plugged"
        self._check_link_path()
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._slave_name = os.ttyname(slave)
        self._framer = self.server.new_framer()
        self._pending.clear()
        if self._link_path:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self._link_path)  # a symlink (checked above): ours or a stale one
            try:
                os.symlink(self._slave_name, self._link_path)
            except OSError as exc:
                self._unplug_now()
                raise BadInput(f"--link {self._link_path}: cannot create the symlink: "
                               f"{exc.strerror or exc}") from exc
            self._linked = True

    def _check_link_path(self) -> None:
        """Refuse a link path holding anything but a symlink: never replace a user's file."""
        if self._link_path and os.path.lexists(self._link_path) \
                and not os.path.islink(self._link_path):
            raise BadInput(f"--link {self._link_path}: exists and is not a symlink; "
                           "not replacing it")

    def _unplug_now(self) -> None:
        if self._link_path and self._linked:
            self._linked = False
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self._link_path)
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None
        self._pending.clear()

    def _serve(self) -> None:
        while not self._stopping.is_set():
            now_s = self._clock_s()
            timeout_s = (max(0.0, min(due for due, _ in self._pending) - now_s)
                         if self._pending else EMULATOR_IDLE_POLL_S)
            watch = [self._wake_r] + ([self._master] if self._master is not None else [])
            ready, _, _ = select.select(watch, [], [], timeout_s)
            if self._wake_r in ready:
                os.read(self._wake_r, 64)
                self._run_calls()
            if self._master is not None and self._master in ready:
                self._receive()
            self._flush_due(self._clock_s())

    def _run_calls(self) -> None:
        while True:
            try:
                fn, done = self._calls.get_nowait()
            except queue.Empty:
                return
            fn()
            done.set()

    def _receive(self) -> None:
        assert self._master is not None
        try:
            data = os.read(self._master, EMULATOR_READ_BYTES)
        except BlockingIOError:
            return
        except OSError:
            return  # EIO: no slave open right now (driver closed); keep serving
        now_s = self._clock_s()
        for frame in self._framer.feed(data):
            self.stats.requests += 1
            reply = self.server.handle(frame, now_s)
            if reply is not None:
                self._pending.append((now_s + reply.delay_s, self._apply_fault(reply.data)))

    def _apply_fault(self, data: bytes) -> bytes:
        if not self._faults:
            return data
        fault = self._faults.pop(0)
        if fault is Fault.NO_REPLY:
            return b""
        if fault is Fault.CORRUPT:
            return self.server.corrupt(data)
        return self._garbage() + data

    def _garbage(self) -> bytes:
        """Noise that never contains a frame start byte (so resync is well defined)."""
        allowed = np.array(sorted(set(range(256)) - set(self.server.frame_start)), dtype=np.uint8)
        return self._rng.choice(allowed, size=GARBAGE_BYTES).tobytes()

    def _flush_due(self, now_s: float) -> None:
        due = [item for item in self._pending if item[0] <= now_s]
        self._pending = [item for item in self._pending if item[0] > now_s]
        for _, data in sorted(due, key=lambda item: item[0]):
            if data:
                self._write(data)
                self.stats.replies += 1
            else:
                self.stats.dropped_replies += 1

    def _write(self, data: bytes) -> None:
        if self._master is None:
            self.stats.dropped_replies += 1
            return
        try:
            written = os.write(self._master, data)
        except OSError:
            written = 0  # full (nobody reading) or closed
        if written < len(data):
            self.stats.dropped_replies += 1


def make_emulator(device: str, *, seed: int = 0, link_path: str | None = None) -> PtyEmulator:
    """Build the emulator of ``device`` ("robot", "switch" or "iop") with one seed."""
    rng = np.random.default_rng(seed)
    servers: dict[str, Callable[[], DeviceServer]] = {
        "robot": RobotServer,
        "switch": SwitchServer,
        "iop": lambda: IOPServer(IOPModel(rng=np.random.default_rng(rng.integers(2**63)))),
    }
    if device not in servers:
        raise ValueError(f"device={device!r}: expected one of {', '.join(servers)}")
    return PtyEmulator(servers[device](), link_path=link_path, rng=rng)
