"""The service process: devices held open, graphs run one after another.

One process, one wall clock, one set of :class:`~.health.DeviceLink`. Time
is cut into *segments*, each one run of the whole graph
(:func:`capsule_actors.wiring.build_graph`) recorded to its own MCAP file,
so each file replays on its own:

- an **idle** segment (``idle-*.mcap``) while no procedure runs: the
  procedure actor waits and the supervisor's interlocks watch the powered
  robot and the eye; rotated every ``idle_rotate_s`` or ``idle_rotate_bytes``
  and after a ``reset`` (a fresh supervisor);
- a **procedure** segment (``procedure-NNN-*.mcap``) from ``start`` until the
  procedure has ended and the tool has been retracted.

Operator commands arrive on the socket's threads (:mod:`.server`), are
decided by the pure :mod:`.lifecycle` machine on the event loop, and enter
the running graph as ``operator`` messages (recorded; replayed), which the
procedure and the supervisor act on. The service never commands the robot
itself.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import gc
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import anyio

from capsule_actors.errors import CapsuleError
from capsule_actors.service.health import DEVICE_NAMES, DeviceLink, Links
from capsule_actors.service.lifecycle import (
    IN_PROCEDURE,
    Event,
    Kind,
    Lifecycle,
    State,
    apply,
)
from capsule_actors.service.protocol import DeviceHealth, Reply, Request, Status
from capsule_actors.service.server import (
    COMMAND_TIMEOUT_S,
    SOCKET_NAME,
    EventLog,
    OperatorServer,
)

HEALTH_PERIOD_S = 0.25  # status refresh and link checks: 4 Hz is an operator's pace
STALE_DEVICE_S = 1.0  # a polled device silent this long is not healthy (reset refused)
RETRACT_SETTLE_S = 1.0  # after the procedure ends: the shielded retract plays out
IDLE_ROTATE_S = 3600.0
IDLE_ROTATE_BYTES = 256 << 20
MIN_FREE_BYTES = 1 << 30  # a full procedure recording is ~230 MB (docs/runtime.md)
HOLD_FREE_FRACTION = 0.25  # a running procedure is held below a quarter of that
OPERATOR_QUEUE = 16  # operator commands waiting for the graph's operator driver
MAX_PENDING_OPERATOR = 16
MAX_SEGMENTS = 1 << 30
RECORDINGS_LISTED = 100  # closed files named in status (serve.log has every one)
MAX_LOOPS = 1 << 40
EXIT_FORCED = 1
DEVICE_POLL_NAMES = ("robot", "iop")  # polled continuously: their silence means trouble


@dataclass(frozen=True)
class ServeConfig:
    runs_dir: Path
    min_free_bytes: int = MIN_FREE_BYTES
    idle_rotate_s: float = IDLE_ROTATE_S
    idle_rotate_bytes: int = IDLE_ROTATE_BYTES
    clock_rate: float = 1.0  # simulated devices only: clock seconds per real second


def storage_problem(runs_dir: Path, min_free_bytes: int) -> str:
    """Why a procedure cannot be recorded in ``runs_dir`` now ("" if it can)."""
    try:
        probe = runs_dir / f".write-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        return f"runs directory {runs_dir} is not writable ({exc.strerror})"
    free = shutil.disk_usage(runs_dir).free
    if free < min_free_bytes:
        return (f"disk nearly full: {free / 2**20:.0f} MiB free in {runs_dir}, a procedure "
                f"needs {min_free_bytes / 2**20:.0f} MiB")
    return ""


def free_bytes(runs_dir: Path) -> int:
    return shutil.disk_usage(runs_dir).free


class Service:
    """See the module docstring. ``scenario`` is loaded; ``devices`` is a
    :class:`~capsule_actors.drivers.devices_config.DevicesConfig` or None."""

    def __init__(self, scenario: Any, devices: Any, config: ServeConfig) -> None:
        self.scenario = scenario
        self.devices = devices
        self.config = config
        self.runs_dir = Path(config.runs_dir)
        self.events = EventLog()
        self.lc = Lifecycle()
        self.phase = ""
        self.safety = ""
        self.recording = ""
        self.recordings: collections.deque[str] = collections.deque(maxlen=RECORDINGS_LISTED)
        self.links: Links | None = None
        self.world: Any = None
        self.clock: Any = None
        self.loop: Any = None
        self._snapshot_lock = threading.Lock()
        self._snapshot: Status | None = None
        self._snapshot_at = time.monotonic()
        self._segment_stop: anyio.Event | None = None
        self._operator: Any = None  # the running graph's operator stream
        self._pending_ops: list[tuple[str, str]] = []
        self._pending_start: Request | None = None
        self._retract_sent = False
        self._winding_down = False
        self._disk_held = False
        self._reconnecting: set[str] = set()
        self._tg: Any = None
        self._graph_tg: Any = None
        self._in_procedure_graph = False
        self._signals = 0
        self._n_segments = 0
        self.server: OperatorServer | None = None
        self._bench: Any = None

    # ================================================== entry

    def run(self) -> int:
        """Serve until shutdown; 0 after a clean shutdown."""
        # Import every step's algorithms now: a first import inside a graph holds
        # the interpreter for seconds while the supervisor's deadlines run.
        import capsule_actors.actors.calibrator
        import capsule_actors.actors.modeler
        import capsule_actors.actors.procedure  # noqa: F401
        from capsule_actors.commands.run import realtime_interpreter
        from capsule_actors.runtime.clock import run_wall

        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            with realtime_interpreter():
                run_wall(self._main)
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
        return 0

    def _on_signal(self, signum: int, frame: Any) -> None:
        """First signal: shut down safely. Second: exit now (within 2 s: at once)."""
        self._signals += 1
        name = signal.Signals(signum).name
        if self._signals >= 2 or self.loop is None:
            os.write(2, f"capsule-actors serve: {name} again: forced exit; a recording still "
                        f"open may lack its footer (capsule-actors recover)\n".encode())
            os._exit(EXIT_FORCED)
        self.loop.call_soon_threadsafe(self._command_on_loop,
                                       Request(command="shutdown", reason=name), None)

    async def _main(self) -> None:
        import asyncio

        from capsule_actors.drivers.sim.world import SimWorld
        from capsule_actors.runtime.clock import ScaledWallClock, WallClock

        self.loop = asyncio.get_running_loop()
        rate = self.config.clock_rate
        self.clock = WallClock() if rate == 1.0 else ScaledWallClock(rate)
        self.world = SimWorld.from_scenario(self.scenario, self.clock.now_ns)
        drivers = await self._drivers()
        self.links = Links({n: DeviceLink(n, getattr(drivers, n), self.clock.now_ns)
                            for n in DEVICE_NAMES})
        for link in self.links.by_name.values():
            link.on_change = self._on_link_change
        self._refresh()
        self.server = OperatorServer(self.runs_dir / SOCKET_NAME, self.status, self.submit,
                                     self.events)
        self.server.start()
        self.events.add("service", f"serving on {self.server.path} (pid {os.getpid()})")
        try:
            async with anyio.create_task_group() as tg:
                self._tg = tg
                tg.start_soon(self._health)
                await self._connect()
                await self._segments()
                tg.cancel_scope.cancel()
        finally:
            with anyio.CancelScope(shield=True):
                for link in self.links.by_name.values():
                    await link.disconnect()
            self.events.add("service", "shut down: every recording closed")
            self._refresh()
            self.server.stop()

    async def _drivers(self) -> Any:
        self.world.intraocular_oct.offload_synthesis = True  # off the loop (wiring.py)
        if self.devices is None:
            return self.world
        from capsule_actors.drivers.bench_devices import bench_drivers, prepare_bench

        bench = bench_drivers(self.world, self.devices, self.clock.now_ns)
        await prepare_bench(bench, self.scenario)
        self._bench = bench
        return bench

    async def _connect(self) -> None:
        assert self.links is not None
        self._decide(Event(Kind.CONNECT))
        for name, link in self.links.by_name.items():
            try:
                await link.connect()
            except (CapsuleError, TimeoutError) as exc:
                link.errors += 1
                link.detail = f"open failed: {exc}"
                self.events.add("device", f"{name}: open failed: {exc}")
        if self.links.healthy():
            await self._catch_up()
            self._decide(Event(Kind.HEALTHY))

    async def _catch_up(self) -> None:
        """One robot read before each graph: the simulated arm steps its 1 kHz inner
        loop up to now on a read, seconds of work after the start-up."""
        assert self.links is not None
        with contextlib.suppress(CapsuleError, TimeoutError):
            await self.links.robot.read_state()

    # ================================================== operator commands

    def submit(self, req: Request) -> Reply:
        """Socket thread: run ``req`` on the loop and wait for its reply."""
        loop = self.loop
        if loop is None or loop.is_closed():
            return Reply(ok=False, command=req.command, error="the service is not running")
        fut: concurrent.futures.Future[Reply] = concurrent.futures.Future()
        loop.call_soon_threadsafe(self._command_on_loop, req, fut)
        return fut.result(timeout=COMMAND_TIMEOUT_S)

    def _command_on_loop(self, req: Request, fut: concurrent.futures.Future[Reply] | None
                         ) -> None:
        reply = self._command(req)
        if fut is not None and not fut.done():
            fut.set_result(reply)

    def _command(self, req: Request) -> Reply:
        if req.command == "inject":
            return self._inject(req)
        kind = Kind(req.command)
        refusal = self._precheck(kind, req)
        if refusal:
            self.events.add("operator", f"{req.command} refused: {refusal}")
            return Reply(ok=False, command=req.command, error=refusal, status=self._refresh())
        cause_clear = kind is Kind.RESET and not self._fault_cause()
        d = self._decide(Event(kind, detail=req.reason, cause_clear=cause_clear))
        if not d.accepted:
            why = d.reason if kind is not Kind.RESET or cause_clear else \
                f"reset: the cause has not cleared ({self._fault_cause()})"
            self.events.add("operator", f"{req.command} refused: {why}")
            return Reply(ok=False, command=req.command, error=why, status=self._refresh())
        self.events.add("operator", f"{req.command} accepted"
                        + (f" ({req.reason})" if req.reason else ""))
        self._act(kind, req)
        return Reply(ok=True, command=req.command, detail=d.reason, status=self._refresh())

    def _inject(self, req: Request) -> Reply:
        """Fault injection into the simulated world, starting now (not an operator
        command: the devices misbehave, the graph sees only what they deliver)."""
        from capsule_actors.drivers.sim.faults import parse_inject

        name, _, rest = req.fault.partition(",")
        kind, _, duration = name.partition(":")
        text = f"{kind}@{self.world.t_s():.3f}" + (f":{duration}" if duration else "") + \
            (f",{rest}" if rest else "")
        try:
            spec = parse_inject(text)
            if self.devices is not None and self.devices.is_real(spec.device):
                raise ValueError(f"the {spec.device} is real (--devices): inject on its "
                                 "emulator instead")
            self.world.inject(spec)
        except (ValueError, CapsuleError) as exc:
            self.events.add("operator", f"inject {req.fault!r} refused: {exc}")
            return Reply(ok=False, command="inject", error=f"inject {req.fault!r}: {exc}")
        detail = f"{spec.kind} on {spec.device} for {spec.duration_s:g} s from t={spec.at_s:.1f} s"
        self.events.add("inject", detail)
        return Reply(ok=True, command="inject", detail=detail, status=self._refresh())

    def _precheck(self, kind: Kind, req: Request) -> str:
        from capsule_actors.procedure.machine import STEPS

        if kind is Kind.START:
            unknown = sorted(set(req.skip) - set(STEPS))
            if unknown:
                return f"start: unknown step(s) {unknown}; steps are {list(STEPS)}"
            if self.lc.state is State.READY:
                return storage_problem(self.runs_dir, self.config.min_free_bytes)
        if kind is Kind.RESUME and self._disk_held:
            low = self._disk_low()
            if low:
                return f"resume: {low}"
        return ""

    def _act(self, kind: Kind, req: Request) -> None:
        if kind is Kind.START:
            self._pending_start = req
            self._stop_segment()
        elif kind in (Kind.HOLD, Kind.RESUME):
            self._to_graph(kind.value, req.reason)
            if kind is Kind.RESUME:
                self._disk_held = False
        elif kind in (Kind.RETRACT, Kind.ABORT):
            self._to_graph(kind.value, req.reason)
            self._retract_sent = True
        elif kind is Kind.RESET:
            self._stop_segment()  # a fresh supervisor in a new idle segment
        elif kind is Kind.SHUTDOWN:
            if self._in_procedure_graph and self.lc.state is State.RETRACTING:
                if not self._retract_sent:
                    self._to_graph("retract", f"shutdown ({req.reason or 'operator'})")
                    self._retract_sent = True
            else:
                if self._pending_start is not None:  # accepted but not begun: never begin
                    self._pending_start = None
                    self._pending_ops = []
                    self._decide(Event(Kind.PROCEDURE_ENDED, "never started"))
                self._stop_segment()

    def _to_graph(self, command: str, argument: str) -> None:
        """Hand an operator command to the running graph's operator driver."""
        if self._operator is None:
            if len(self._pending_ops) < MAX_PENDING_OPERATOR:
                self._pending_ops.append((command, argument))
            return
        try:
            self._operator.send_nowait((command, argument))
        except anyio.WouldBlock:
            self.events.add("error", f"operator queue full: {command} not delivered")

    def _decide(self, ev: Event) -> Any:
        before = self.lc
        d = apply(self.lc, ev)
        if d.accepted and d.lifecycle != before:
            self.lc = d.lifecycle
            if d.lifecycle.state != before.state:
                step = f" ({self.lc.step})" if self.lc.step else ""
                self.events.add("lifecycle", f"{before.state.value} -> {self.lc.state.value}"
                                f"{step}: {d.reason}")
            self._refresh()
        return d

    def _fault(self, reason: str) -> None:
        self._decide(Event(Kind.FAULT, reason))
        if self._in_procedure_graph and not self._retract_sent:
            self._to_graph("abort", f"fault: {reason}")  # the procedure ends, the tool backs out
            self._retract_sent = True

    def _fault_cause(self) -> str:
        """What still stands in the way of a reset ("" when the cause has cleared)."""
        assert self.links is not None
        down = self.links.down()
        if down:
            return f"device(s) down: {', '.join(down)}"
        for name in DEVICE_POLL_NAMES:
            age = self.links.by_name[name].health_age_s()
            if age is None or age > STALE_DEVICE_S:
                return f"{name} silent for {age if age is not None else float('inf'):.1f} s"
        return ""

    # ================================================== segments

    def _stop_segment(self) -> None:
        if self._segment_stop is not None:
            self._segment_stop.set()

    async def _segments(self) -> None:
        for _ in range(MAX_SEGMENTS):
            if self.lc.state is State.SHUTDOWN:
                return
            gc.collect()  # no graph runs: the full collection the wall clock defers
            if self._pending_start is not None:
                req, self._pending_start = self._pending_start, None
                await self._procedure(req)
            else:
                await self._idle()

    def _new_path(self, prefix: str) -> Path:
        self._n_segments += 1
        stamp = time.strftime("%Y%m%d-%H%M%S")
        for k in range(100):
            path = self.runs_dir / f"{prefix}-{stamp}{f'-{k}' if k else ''}.mcap"
            if not path.exists():
                return path
        raise CapsuleError(f"{self.runs_dir}: 100 recordings named {prefix}-{stamp}")

    async def _idle(self) -> None:
        from capsule_actors.wiring import Monitor, RunOptions

        problem = storage_problem(self.runs_dir, 0)
        if problem:  # nothing can be recorded: wait (status says why), try again
            self.safety = f"not recording: {problem}"
            await self.clock.sleep(1.0)
            return
        monitor = Monitor()
        monitor.ascans_paused = True  # no probe work between procedures
        options = RunOptions(seed=self.scenario.seed, preop_in_air=False,
                             operator_to_supervisor=True)
        await self._segment(self._new_path("idle"), options, monitor, procedure=False)

    async def _procedure(self, req: Request) -> None:
        from capsule_actors.wiring import Monitor, RunOptions, preop_world

        skip = tuple(req.skip)
        preop = "registration" not in skip
        monitor = Monitor()
        if preop:
            preop_world(self.world, monitor)
        options = RunOptions(seed=self.scenario.seed, quick=req.quick, skip_steps=skip,
                             preop_in_air=preop, operator_to_supervisor=True)
        self._pending_ops.insert(0, ("start", req.reason))
        n = self.lc.procedures
        try:
            await self._segment(self._new_path(f"procedure-{n:03d}"), options, monitor,
                                procedure=True)
        finally:
            self.world.restore_eye()  # the simulated eye back in place for the next one
        self._decide(Event(Kind.PROCEDURE_ENDED, self.phase or "ended"))

    async def _segment(self, path: Path, options: Any, monitor: Any, *, procedure: bool) -> None:
        from capsule_actors.runtime.graph import GraphError
        from capsule_actors.runtime.kernel import run_graph
        from capsule_actors.wiring import build_graph

        stop = anyio.Event()
        self._segment_stop = stop
        if self.lc.state is State.SHUTDOWN or (not procedure and self._pending_start):
            return
        send, receive = anyio.create_memory_object_stream[tuple[str, str]](OPERATOR_QUEUE)
        monitor.operator_commands = receive
        monitor.on_update = lambda topic, msg: self._on_graph(topic, msg, procedure, stop)
        graph = build_graph(self.scenario, self.links, options, monitor)
        graph.config = {**graph.config, "service": {"segment": path.name,
                                                    "clock_rate": self.config.clock_rate}}
        if self.devices is not None:
            graph.config["devices"] = self._bench.describe()  # which were real, and where
        await self._catch_up()
        self._retract_sent = False
        self._winding_down = False
        self._in_procedure_graph = procedure
        self.phase = "" if procedure else self.phase
        self.recording = str(path)
        self.events.add("recording", f"writing {path}")
        self._refresh()
        result = None
        async with anyio.create_task_group() as tg:
            self._graph_tg = tg
            self._operator = send
            for op in self._pending_ops:
                send.send_nowait(op)
            self._pending_ops = []
            tg.start_soon(self._watch, path, stop, procedure)
            try:
                result = await run_graph(graph, duration_s=None, record=path, clock=self.clock,
                                         stop=stop)
            except GraphError:
                raise  # a bug in the service's graph: never silent
            except CapsuleError as exc:  # the recording is closed; the run is over
                self._fault(f"{type(exc).__name__}: {exc}")
            finally:
                self._operator = None
                self._graph_tg = None
                self._in_procedure_graph = False
                send.close()
                tg.cancel_scope.cancel()
        self.recordings.append(str(path))
        self.recording = ""
        lost = result.recorder.dropped_messages if result and result.recorder else 0
        self.events.add("recording", f"closed {path}" + (f"; {lost} messages NOT recorded "
                                                         "(writer too slow or failed)"
                                                         if lost else ""))
        self._refresh()

    async def _watch(self, path: Path, stop: anyio.Event, procedure: bool) -> None:
        """Idle: rotate by time and size. Procedure: hold it when the disk fills."""
        t0 = self.clock.now_ns()
        for _ in range(MAX_LOOPS):
            await self.clock.sleep(HEALTH_PERIOD_S * 4)
            if stop.is_set():
                return
            if not procedure:
                age_s = (self.clock.now_ns() - t0) * 1e-9
                size = path.stat().st_size if path.exists() else 0
                if age_s >= self.config.idle_rotate_s or size >= self.config.idle_rotate_bytes:
                    self.events.add("recording", f"rotating the idle recording ({age_s:.0f} s, "
                                    f"{size / 2**20:.1f} MiB)")
                    stop.set()
                    return
                continue
            low = self._disk_low()
            if low and not self._disk_held and self.lc.state is State.RUNNING:
                self._disk_held = True
                self.events.add("storage", f"holding the procedure: {low}")
                self._command(Request(command="hold", reason=f"storage: {low}"))

    def _disk_low(self) -> str:
        floor = int(self.config.min_free_bytes * HOLD_FREE_FRACTION)
        try:
            free = free_bytes(self.runs_dir)
        except OSError as exc:
            return f"runs directory unreadable ({exc.strerror})"
        if free < floor:
            return f"disk nearly full ({free / 2**20:.0f} MiB free, hold below " \
                   f"{floor / 2**20:.0f} MiB)"
        if not os.access(self.runs_dir, os.W_OK):
            return f"runs directory {self.runs_dir} no longer writable"
        return ""

    # ================================================== what the graph says

    def _on_graph(self, topic: str, msg: Any, procedure: bool, stop: anyio.Event) -> None:
        """The monitor driver's hook: runs on the loop for each message it sees."""
        if topic == "safety_event":
            self.safety = f"{msg.level} {msg.reason}: {msg.detail}"
            self.events.add("safety", self.safety)
            if msg.level == "fault":
                self._fault(f"supervisor: {msg.reason}: {msg.detail}")
                if not procedure:
                    self._refresh()
        elif topic == "step_report":
            self.events.add("step", f"{msg.step} {'done' if msg.ok else 'failed'}"
                            + (f": {msg.reason}" if msg.reason else ""))
        elif topic == "procedure_status" and procedure:
            self._on_status(msg, stop)

    def _on_status(self, msg: Any, stop: anyio.Event) -> None:
        if msg.phase != self.phase:
            self.events.add("procedure", f"{msg.phase}" + (f" ({msg.detail})" if msg.detail
                                                           else ""))
            self.phase = msg.phase
        if msg.step and msg.step != self.lc.step and msg.phase == "running":
            self._decide(Event(Kind.STEP, msg.step))
        if msg.phase in ("done", "aborted") and not self._winding_down:
            self._winding_down = True
            assert self._graph_tg is not None
            self._graph_tg.start_soon(self._wind_down, stop)

    async def _wind_down(self, stop: anyio.Event) -> None:
        """The procedure ended: the tool out along the shaft, then the file closes."""
        if not self._retract_sent:
            self._to_graph("retract", f"procedure {self.phase}")
            self._retract_sent = True
            if self.lc.state in (State.RUNNING, State.HELD):
                self._decide(Event(Kind.RETRACT, f"procedure {self.phase}"))
        await self.clock.sleep(RETRACT_SETTLE_S)
        stop.set()

    # ================================================== devices

    def _on_link_change(self, link: DeviceLink) -> None:
        self.events.add("device", f"{link.link_name}: {link.detail}")
        if not link.connected and self.lc.state is not State.SHUTDOWN:
            self._decide(Event(Kind.DEVICE_LOST, link.link_name))
        self._refresh()

    async def _health(self) -> None:
        assert self.links is not None
        for _ in range(MAX_LOOPS):
            await self.clock.sleep(HEALTH_PERIOD_S)
            for name, link in self.links.by_name.items():
                if not link.connected and name not in self._reconnecting \
                        and self.lc.state is not State.SHUTDOWN:
                    self._reconnecting.add(name)
                    self._tg.start_soon(self._reconnect, link)
            if self.lc.state is State.CONNECTING and self.links.healthy():
                self._decide(Event(Kind.HEALTHY))
            self._refresh()

    async def _reconnect(self, link: DeviceLink) -> None:
        try:
            self.events.add("device", f"{link.link_name}: reconnecting")
            if not await link.reconnect(self.clock.sleep):
                self._fault(f"{link.link_name}: no reconnect after {link.errors} errors")
        finally:
            self._reconnecting.discard(link.link_name)

    # ================================================== status

    def status(self) -> Status:
        """Socket thread: the latest snapshot, with its age (a stuck loop shows)."""
        with self._snapshot_lock:
            snap, at = self._snapshot, self._snapshot_at
        assert snap is not None
        import msgspec

        return msgspec.structs.replace(snap, snapshot_age_s=round(time.monotonic() - at, 3))

    def _refresh(self) -> Status:
        devices = {}
        if self.links is not None:
            for name, link in self.links.by_name.items():
                age = link.health_age_s()
                devices[name] = DeviceHealth(
                    connected=link.connected,
                    last_message_age_s=None if age is None else round(age, 3),
                    reconnects=link.reconnects, errors=link.errors, detail=link.detail)
        snap = Status(state=self.lc.state.value, step=self.lc.step, reason=self.lc.reason,
                      fault_reason=self.lc.fault_reason,
                      procedure_phase=self.phase if self.lc.state in IN_PROCEDURE else "",
                      recording=self.recording, recordings=tuple(self.recordings),
                      procedures=self.lc.procedures, safety=self.safety, devices=devices,
                      pid=os.getpid())
        with self._snapshot_lock:
            self._snapshot = snap
            self._snapshot_at = time.monotonic()
        return snap


def log_to(runs_dir: Path) -> Callable[[], None]:
    """Service events to stderr and ``runs_dir/serve.log``; returns the undo."""
    import logging

    logger = logging.getLogger("capsule_actors.service")
    fmt = logging.Formatter("%(asctime)s %(levelname)s %(message)s")
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr),
                                       logging.FileHandler(runs_dir / "serve.log")]
    for h in handlers:
        h.setFormatter(fmt)
        logger.addHandler(h)
    logger.setLevel(logging.INFO)
    logger.propagate = False

    def undo() -> None:
        for h in handlers:
            logger.removeHandler(h)
            with contextlib.suppress(OSError):
                h.close()
    return undo
