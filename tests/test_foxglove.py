"""Foxglove export and live view, checked with real clients.

One short recorded procedure (``viz_short_run`` in conftest.py: ``run
--quick`` with registration, the V-scan model and the cleaning sweep; no
refractive calibration, fibre offset or scan: quick, and the export must
name the missing fibre offset) is exported;
the file is read back with the ``mcap`` library and every message decoded
with the schema it declares (protobuf through its own descriptor set, JSON
against its JSON Schema). The live server is checked with a ``websockets``
client speaking the SDK's ``foxglove.sdk.v1`` while a wall-clock run goes.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import io
import json
import os
import re
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from capsule_actors.cli import main
from capsule_actors.commands._foxglove import (
    JSON_SCHEMAS,
    VIRTUAL_EPOCH_NS,
    Calibration,
    Converter,
    calibration_of,
    tip_in_oct,
    unix_offset_ns,
)
from capsule_actors.commands._timeline import decoded
from capsule_actors.messages import JointState
from capsule_actors.runtime.reading import read_recording

ROOT = Path(__file__).resolve().parents[1]
TIP_TOLERANCE_M = 50e-6  # issue #13: the exported tool tip within 50 um
EXPECTED_TOPICS = {
    "/tf", "/scene/tool", "/scene/model", "/joints/measured", "/joints/commanded", "/distance",
    "/distance_estimate", "/distance_error", "/setpoint", "/iop", "/procedure", "/log",
    "/vscan/bscan_x", "/vscan/bscan_y", "/ascan/mmode", "/capsule/vscan_points"}


def _main(*argv: str) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(list(argv))
    return code, buf.getvalue()


@pytest.fixture(scope="module")
def short_run(viz_short_run) -> Path:
    return viz_short_run


@pytest.fixture(scope="module")
def exported(short_run, tmp_path_factory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("foxglove-out") / "fox.mcap"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code, _ = _main("export", str(short_run), "--foxglove", "-o", str(out))
    assert code == 0
    return out, err.getvalue()


def _decoder(schema: Any) -> Any:
    if schema.encoding == "protobuf":
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        pool = descriptor_pool.DescriptorPool()
        for fd in fds.file:
            pool.Add(fd)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        return cls.FromString
    assert schema.encoding == "jsonschema", schema.encoding
    props = json.loads(schema.data)["properties"]

    def decode_json(data: bytes) -> dict[str, Any]:
        obj = json.loads(data)
        assert set(obj) <= set(props), (set(obj) - set(props))
        return obj

    return decode_json


def _read(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """Every message of the file, decoded with its channel's schema, by topic."""
    out: dict[str, list[tuple[int, Any]]] = {}
    decoders: dict[int, Any] = {}
    with open(path, "rb") as fh:
        for schema, channel, msg in make_reader(fh).iter_messages(log_time_order=True):
            if schema.id not in decoders:
                decoders[schema.id] = _decoder(schema)
            out.setdefault(channel.topic, []).append((msg.log_time, decoders[schema.id](msg.data)))
    return out


def test_export_decodes_every_message_with_its_declared_schema(exported, short_run):
    path, err = exported
    topics = _read(path)
    assert set(topics) >= EXPECTED_TOPICS, EXPECTED_TOPICS - set(topics)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    names = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
    assert names["/tf"] == "foxglove.FrameTransforms"
    assert names["/vscan/bscan_x"] == "foxglove.RawImage"
    assert names["/capsule/vscan_points"] == "foxglove.PointCloud"
    assert names["/log"] == "foxglove.Log"
    assert names["/distance"] == JSON_SCHEMAS["/distance"]["title"]
    # log times are Unix ns from the documented epoch of virtual-clock runs
    rec = read_recording(short_run)
    first = min(t for msgs in topics.values() for t, _ in msgs)
    assert first == VIRTUAL_EPOCH_NS + min(m.log_time_ns for m in rec.messages
                                           if m.topic == "joint_state")
    # the images are what their headers say
    _, img = topics["/vscan/bscan_x"][0]
    assert img.encoding == "mono8"
    assert len(img.data) == img.width * img.height == img.step * img.height
    _, cloud = topics["/capsule/vscan_points"][-1]
    assert len(cloud.data) % cloud.point_stride == 0 and len(cloud.data) > 1000 * 12
    # the error panel's numbers: tracker minus set-point in um, during the sweep only
    errors = [m["error_um"] for _, m in topics["/distance_error"] if m["error_um"] is not None]
    assert len(errors) > 50
    assert abs(float(np.median(errors))) < 200.0
    # one line on stderr names what the recording lacks, and the rest was exported
    missing = [line for line in err.splitlines() if "not in the recording" in line]
    assert len(missing) == 1
    assert "fibre offset" in missing[0]
    assert "registration" not in missing[0]


def _h(tf: Any) -> np.ndarray:
    h = np.eye(4)
    q = tf.rotation
    h[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    h[:3, 3] = (tf.translation.x, tf.translation.y, tf.translation.z)
    return h


def _exported_tips(topics: dict[str, list[tuple[int, Any]]]) -> tuple[list[int], np.ndarray]:
    times, tips = [], []
    for t, msg in topics["/tf"]:
        by = {(tf.parent_frame_id, tf.child_frame_id): _h(tf) for tf in msg.transforms}
        times.append(t)
        tips.append((by["oct", "base"] @ by["base", "tool_tip"])[:3, 3])
    return times, np.array(tips)


def test_transforms_place_the_tool_tip_where_the_recording_does(exported, short_run):
    times, tips = _exported_tips(_read(exported[0]))
    rec = read_recording(short_run)
    cal = calibration_of(rec)
    assert cal.oct_from_base is not None and cal.links_calibrated
    # 1. the recording's own joint states through the project's kinematics
    cids = {c for c, ch in rec.channels.items() if ch.topic == "joint_state"}
    expected = np.array([tip_in_oct(cal, js)[:3, 3] for _, js in decoded(rec, cids)])
    assert expected.shape == tips.shape
    assert np.max(np.linalg.norm(tips - expected, axis=1)) < TIP_TOLERANCE_M
    # 2. independently: the tool tip the calibrator found in each registration V-scan
    cids = {c for c, ch in rec.channels.items() if ch.topic == "fit_result_calibrator"}
    detections = [(m.log_time_ns, np.array(json.loads(r.values_json)["tip_m"]))
                  for m, r in decoded(rec, cids) if r.kind == "tooltip" and r.ok]
    assert len(detections) >= 3
    for t_ns, tip in detections:
        i = bisect.bisect_right(times, VIRTUAL_EPOCH_NS + t_ns) - 1
        assert np.linalg.norm(tips[i] - tip) < TIP_TOLERANCE_M, (t_ns, tips[i], tip)


def test_fibre_face_sits_at_the_offset_along_the_shaft():
    cal = Calibration(oct_from_base=np.eye(4), fiber_offset_m=-0.3e-3)
    js = JointState(stamp_ns=0, theta1_rad=-0.5, theta2_rad=0.1, d3_m=0.01, theta4_rad=0.0)
    out = Converter(cal).convert("joint_state", 0, js)
    tfs = next(p for topic, _, p in out if topic == "/tf")
    tfs = _decoder(type(tfs).get_schema())(tfs.encode())  # the SDK's objects are opaque
    by = {(tf.parent_frame_id, tf.child_frame_id): tf for tf in tfs.transforms}
    face = by["tool_tip", "fibre_face"].translation
    assert (face.x, face.y, face.z) == (0.0, 0.0, -0.3e-3)


def test_wall_clock_runs_carry_their_unix_offset():
    from capsule_actors.runtime.clock import WallClock

    clock = WallClock()
    meta = {"clock": "wall", "unix_offset_ns": str(clock.unix_offset_ns)}
    assert abs(unix_offset_ns(meta) + clock.now_ns() - __import__("time").time_ns()) < 10**9
    assert unix_offset_ns({"clock": "virtual"}) == VIRTUAL_EPOCH_NS


def test_export_errors_are_one_line(exported, short_run, runtime_golden, tmp_path, capsys):
    path, _ = exported
    cases = [
        ("export", str(short_run), "--foxglove", "-o", str(path)),  # exists: never overwritten
        ("export", str(short_run), "--foxglove"),  # no -o
        ("export", "--foxglove", "-o", str(tmp_path / "x.mcap")),  # no recording
        ("export", str(short_run), "--foxglove", "--topic", "distance", "-o",
         str(tmp_path / "y.mcap")),
        ("export", str(runtime_golden), "--foxglove", "-o", str(tmp_path / "z.mcap")),
        ("export", str(short_run), "--layout", "-o", str(tmp_path / "l.json")),
    ]
    for argv in cases:
        assert main(list(argv)) == 2, argv
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1, (argv, err)
        assert "Traceback" not in err
    assert not (tmp_path / "z.mcap").exists()


def test_layout_names_exported_topics(exported, tmp_path):
    out = tmp_path / "layout.json"
    assert main(["export", "--layout", "-o", str(out)]) == 0
    text = out.read_text()
    layout = json.loads(text)
    assert layout["content"]["type"] == "split"
    panels = re.findall(r'"panelType":"(\w+)"', text)
    assert {"ThreeDee", "Plot", "Image", "Log"} <= set(panels)
    topics = set(_read(exported[0]))
    named = set(re.findall(r'"(/[a-z_/]+)(?:\.[a-z_]+)?"', text))
    assert named and named <= topics, named - topics
    assert main(["export", "--layout", "-o", str(out)]) == 2  # never overwritten


# ------------------------------------------------------------------ live

# Wall seconds of the live run (it stops itself at --duration). At load 18 a
# 15 s run gave only 7 tracker distances (A-scans dropped), so few are asked for.
LIVE_RUN_S = 30
LIVE_DISTANCES = 2
LIVE_DEADLINE_S = 240  # the whole test, on a loaded 2-core machine
# foxglove-sdk 0.30 serves this subprotocol (it refuses the older foxglove.websocket.v1).
SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA_OPCODE = 0x01


async def _watch(port: int, want: int) -> tuple[set[str], list[dict[str, Any]]]:
    """Connect, subscribe to /distance, return the advertised topics and ``want`` messages."""
    import websockets

    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                                  max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        channels: dict[str, int] = {}
        got: list[dict[str, Any]] = []
        async for frame in ws:
            if isinstance(frame, str):
                op = json.loads(frame)
                if op.get("op") == "advertise":
                    new = {c["topic"]: c["id"] for c in op["channels"]}
                    channels.update(new)
                    if "/distance" in new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": 7, "channelId": new["/distance"]}]}))
                continue
            opcode, sub_id, _log_time = struct.unpack_from("<BIQ", frame)
            if opcode == MESSAGE_DATA_OPCODE and sub_id == 7:
                got.append(json.loads(frame[13:]))
                if len(got) >= want:
                    return set(channels), got
    raise AssertionError("the server closed before the distance messages came")


def test_live_server_publishes_distances_while_a_wall_clock_run_goes(tmp_path):
    pytest.importorskip("websockets")
    cmd = [sys.executable, "-m", "capsule_actors.cli", "run", "--realtime", "--quick", "--live",
           "--port", "0", "--skip", "registration", "--no-progress", "--duration",
           str(LIVE_RUN_S), "--out", str(tmp_path / "live.mcap"), "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        port = None
        assert proc.stderr is not None
        for _ in range(50):  # the announcement comes first; bounded read
            line = proc.stderr.readline()
            m = re.search(r"live view on ws://127\.0\.0\.1:(\d+)", line)
            if m:
                port = int(m.group(1))
                break
            if not line:
                break
        assert port is not None, "no live view announced"
        watch = asyncio.wait_for(_watch(port, LIVE_DISTANCES), LIVE_DEADLINE_S / 2)
        topics, got = asyncio.run(watch)
        # A channel is advertised when it first publishes: /log waits for the first
        # supervisor decision or step report, which a fast run may not reach by then.
        assert {"/distance", "/tf", "/joints/measured"} <= topics
        assert all(isinstance(m["distance_um"], float) for m in got)
        out, err = proc.communicate(timeout=LIVE_DEADLINE_S / 2)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    # the run stopped itself at --duration (exit 1: the procedure did not finish)
    assert proc.returncode == 1, err
    summary = json.loads(out)
    assert summary["live"]["published"] > 0
    assert summary["live"]["error"] is None
