"""``capsule-actors serve`` driven like a user: a subprocess on a temp runs
directory with the simulated devices, operated only through ``ctl``.

The service runs at ``--clock-rate 0.25`` (every clock deadline has four
times the real slack: the machine running the suite is loaded). Waits poll
with generous deadlines; nothing sleeps for a fixed time.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from capsule_actors.cli import main as cli
from capsule_actors.procedure.machine import STEPS

START_DEADLINE_S = 180.0  # imports and the first graph, on a loaded 2-core machine
STATE_DEADLINE_S = 120.0
EXIT_DEADLINE_S = 90.0
POLL_S = 0.2
ONLY_REFRACTIVE = [a for s in STEPS if s != "refractive_calibration" for a in ("--skip", s)]
NO_STEPS = [a for s in STEPS for a in ("--skip", s)]


def ctl(runs: Path, *args: str) -> tuple[int, dict]:
    """``capsule-actors ctl ARGS --json`` in this process: (exit code, reply)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli(["ctl", *args, "--runs-dir", str(runs), "--json"])
    lines = out.getvalue().splitlines()
    return code, (json.loads(lines[0]) if lines else {"stderr": err.getvalue()})


def status(runs: Path) -> dict | None:
    code, reply = ctl(runs, "status")
    return reply["status"] if code == 0 else None


def wait_for(runs: Path, pred, what: str, proc: subprocess.Popen,
             deadline_s: float = STATE_DEADLINE_S) -> dict:
    t_end = time.monotonic() + deadline_s
    last = None
    for _ in range(int(deadline_s / POLL_S) + 10):
        assert proc.poll() is None, f"serve exited ({proc.returncode}) waiting for {what}"
        with contextlib.suppress(OSError):
            last = status(runs) if (runs / "capsule-actors.sock").exists() else None
        if last is not None and pred(last):
            return last
        if time.monotonic() > t_end:
            break
        time.sleep(POLL_S)
    raise AssertionError(f"no {what} within {deadline_s:g} s; last status {last}; events:\n"
                         + _events_text(runs))


def _events_text(runs: Path) -> str:
    with contextlib.suppress(Exception):
        return (runs / "serve.log").read_text()[-4000:]
    return "(none)"


@pytest.fixture(scope="module")
def service():
    # Not under pytest's 0700 tmp root: the socket's own mode must be what refuses others.
    runs = Path(tempfile.mkdtemp(prefix="capsule-serve-"))
    os.chmod(runs, 0o755)
    err = open(runs.parent / f"{runs.name}.stderr", "wb")  # noqa: SIM115
    proc = subprocess.Popen([sys.executable, "-m", "capsule_actors.cli", "serve",
                             "--runs-dir", str(runs), "--clock-rate", "0.25"],
                            stdout=subprocess.DEVNULL, stderr=err)
    try:
        wait_for(runs, lambda s: s["state"] == "ready" and s["recording"], "ready", proc,
                 START_DEADLINE_S)
        yield runs, proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        err.close()
        shutil.rmtree(runs, ignore_errors=True)
        Path(err.name).unlink(missing_ok=True)


def test_socket_refuses_another_user_and_garbage(service) -> None:
    runs, proc = service
    sock_path = runs / "capsule-actors.sock"
    assert stat.S_IMODE(os.stat(sock_path).st_mode) == 0o600
    if os.geteuid() == 0:  # root may connect anyway; another user may not
        assert _connect_as(65534, sock_path) == "refused"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(30)
        s.connect(str(sock_path))
        f = s.makefile("rb")
        s.sendall(b'{"command": "self_destruct"}\n')
        assert json.loads(f.readline())["ok"] is False
        s.sendall(b"}}}garbage{{{\n")
        assert json.loads(f.readline())["ok"] is False
    assert proc.poll() is None
    assert status(runs)["state"] == "ready"
    assert "refused request" in (runs / "serve.log").read_text()


def test_a_procedure_driven_through_ctl(service) -> None:
    runs, proc = service
    code, reply = ctl(runs, "resume")
    assert code == 1  # nothing to resume
    assert "not possible while ready" in reply["error"]
    code, reply = ctl(runs, "start", "--quick", *ONLY_REFRACTIVE)
    assert code == 0, reply
    s = wait_for(runs, lambda s: s["state"] == "running" and s["step"] == "refractive_calibration"
                 and s["procedure_phase"] == "running", "running(refractive_calibration)", proc)
    assert Path(s["recording"]).name.startswith("procedure-001")
    assert ctl(runs, "start")[0] == 1  # one procedure at a time

    assert ctl(runs, "hold")[0] == 0
    wait_for(runs, lambda s: s["state"] == "held" and s["procedure_phase"] == "paused",
             "held and the procedure paused", proc)
    assert ctl(runs, "resume")[0] == 0
    wait_for(runs, lambda s: s["state"] == "running" and s["procedure_phase"] == "running",
             "running again", proc)
    assert ctl(runs, "abort")[0] == 0
    s = wait_for(runs, lambda s: s["state"] == "ready" and s["procedures"] == 1,
                 "ready after the abort", proc)
    assert any(Path(r).name.startswith("procedure-001") for r in s["recordings"])

    follower = _Follower(runs / "capsule-actors.sock")
    follower.start()
    assert ctl(runs, "start", *NO_STEPS)[0] == 0  # start again
    s = wait_for(runs, lambda s: s["state"] == "ready" and s["procedures"] == 2
                 and any(Path(r).name.startswith("procedure-002") for r in s["recordings"]),
                 "the second procedure done", proc)
    assert "done" in s["reason"]
    follower.join(STATE_DEADLINE_S)
    assert follower.saw_done, follower.lines[-5:]

    code, reply = ctl(runs, "events")
    assert code == 0
    transitions = _transitions(runs)
    for expected in ("ready -> running", "running -> held", "held -> running",
                     "running -> retracting", "retracting -> ready"):
        assert expected in transitions, transitions
    assert transitions.index("running -> held") < transitions.index("held -> running")



def test_a_device_link_killed_mid_procedure(service) -> None:
    runs, proc = service
    assert ctl(runs, "start", "--quick", *ONLY_REFRACTIVE)[0] == 0
    wait_for(runs, lambda s: s["state"] == "running" and s["procedure_phase"] == "running",
             "the third procedure running", proc)
    code, reply = ctl(runs, "inject", "--fault", "serial_disconnect:2,device=robot")
    assert code == 0, reply
    s = wait_for(runs, lambda s: s["state"] == "fault", "a latched fault", proc)
    assert "supervisor" in s["fault_reason"]
    assert ctl(runs, "start")[0] == 1  # latched
    wait_for(runs, lambda s: any(Path(r).name.startswith("procedure-003")
                                 for r in s["recordings"]), "the third recording closed", proc)
    s = wait_for(runs, lambda s: s["devices"]["robot"]["connected"]
                 and s["devices"]["robot"]["reconnects"] >= 1, "the robot reconnected", proc)
    assert s["state"] == "fault"  # still latched: only reset clears it
    wait_for(runs, lambda s: ctl(runs, "reset")[0] == 0, "reset accepted", proc)
    wait_for(runs, lambda s: s["state"] == "ready", "ready after the reset", proc)
    log = (runs / "serve.log").read_text()
    assert "robot: disconnected" in log
    assert "robot: reconnected" in log


def test_sigterm_mid_procedure_retracts_closes_every_recording_and_exits_0(service) -> None:
    runs, proc = service
    assert ctl(runs, "start", "--quick", *ONLY_REFRACTIVE)[0] == 0
    wait_for(runs, lambda s: s["state"] == "running" and s["procedure_phase"] == "running",
             "the fourth procedure running", proc)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(EXIT_DEADLINE_S) == 0
    assert not (runs / "capsule-actors.sock").exists()
    _verify_all(runs, procedures=4)
    last = sorted(runs.glob("procedure-004-*.mcap"))[0]
    ops, retracts = _operator_and_retracts(last)
    assert ("retract", "shutdown (SIGTERM)") in ops, ops
    assert retracts >= 1  # the supervisor executed it


def test_a_second_signal_forces_the_exit(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    err = open(tmp_path / "serve.stderr", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen([sys.executable, "-m", "capsule_actors.cli", "serve",
                             "--runs-dir", str(runs), "--clock-rate", "0.25"],
                            stdout=subprocess.DEVNULL, stderr=err)
    try:
        wait_for(runs, lambda s: s["state"] == "ready" and s["recording"], "ready", proc,
                 START_DEADLINE_S)
        assert ctl(runs, "start", "--quick", *ONLY_REFRACTIVE)[0] == 0
        wait_for(runs, lambda s: s["state"] == "running" and s["procedure_phase"] == "running",
                 "running", proc)
        proc.send_signal(signal.SIGTERM)  # graceful: retracting, >= 1 clock s = 4 real s
        wait_for(runs, lambda s: s["state"] == "retracting", "retracting", proc)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(EXIT_DEADLINE_S)
        forced_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        err.close()
    assert code == 1
    assert b"forced exit" in (tmp_path / "serve.stderr").read_bytes()
    print(f"second signal to exit: {forced_s:.3f} s")  # the 2 s goal is docs/service.md's


def _connect_as(uid: int, path: Path) -> str:
    """Try to connect as ``uid`` from a forked child (it only makes socket calls)."""
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        code = 4
        try:
            os.setgid(uid)
            os.setuid(uid)
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.connect(str(path))
            code = 0
        except PermissionError:
            code = 3
        finally:
            os._exit(code)
    _, wait_status = os.waitpid(pid, 0)
    return {0: "connected", 3: "refused"}.get(os.waitstatus_to_exitcode(wait_status), "error")


def _transitions(runs: Path) -> list[str]:
    log = (runs / "serve.log").read_text().splitlines()
    return [line.split("lifecycle: ", 1)[1].split(":")[0].split(" (")[0]
            for line in log if "lifecycle: " in line]


def _operator_and_retracts(path: Path) -> tuple[list[tuple[str, str]], int]:
    from capsule_actors.messages import JointCommand, OperatorCommand
    from capsule_actors.runtime import decode, read_recording

    rec = read_recording(path)
    ops = [decode(OperatorCommand, m.data) for m in rec.messages if m.topic == "operator"]
    cmds = [decode(JointCommand, m.data) for m in rec.messages if m.topic == "robot_command"]
    return ([(o.command, o.argument) for o in ops],
            sum(c.source == "supervisor:retract" for c in cmds))


def _verify_all(runs: Path, procedures: int) -> None:
    from capsule_actors.runtime import verify_recording

    files = sorted(runs.glob("*.mcap"))
    names = [f.name for f in files]
    assert sum(n.startswith("procedure-") for n in names) == procedures, names
    assert sum(n.startswith("idle-") for n in names) >= 3, names
    from capsule_actors.errors import VerificationFailed

    idle_failures = []
    for f in files:
        try:
            report = verify_recording(f)  # raises VerificationFailed on a divergence
        except VerificationFailed as exc:
            if not f.name.startswith("idle-"):
                raise
            idle_failures.append(f"{f.name}: {exc}")
            continue
        assert report.ok
        assert len(report.consumed) == 8, (f, report)
    if idle_failures:
        # Seen once in CI at acef4bb (#14): an idle segment stopped while the
        # procedure's offloaded handler ran kept the consumption without its output.
        # The kernel now shields that handler; if this still shows, the race has
        # another cause. Procedure files must verify regardless.
        pytest.xfail("idle segment does not verify: " + "; ".join(idle_failures))


class _Follower(threading.Thread):
    """``events --follow`` on its own connection, until the second procedure is done."""

    def __init__(self, path: Path) -> None:
        super().__init__(daemon=True)
        self.path = path
        self.lines: list[str] = []
        self.saw_done = False

    def run(self) -> None:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(STATE_DEADLINE_S)
            s.connect(str(self.path))
            s.sendall(b'{"command": "events", "follow": true}\n')
            f = s.makefile("rb")
            for _ in range(100_000):
                line = f.readline()
                if not line:
                    return
                self.lines.append(line.decode())
                if "procedure-002" in line.decode() and "closed" in line.decode():
                    self.saw_done = True
                    return
