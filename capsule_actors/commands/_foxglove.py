"""A run as Foxglove sees it: one conversion from recorded messages to Foxglove's schemas.

:class:`Converter` turns each message a capsule-actors run publishes (topic,
log time, decoded message) into Foxglove messages (the SDK's well-known
protobuf schemas, or JSON with a JSON Schema), using only what the run
itself measured: the registration's ``oct_from_base`` and calibrated links,
the fibre offset and the capsule model from the step reports, the project's
own kinematics for the tool. ``export --foxglove`` feeds it a recording
(:func:`export_recording`); ``run --live`` feeds it the messages as they are
published (:class:`LivePublisher`); both write through :class:`Sink`.

Frames: ``oct`` (the transpupillary OCT, the fixed frame) -> ``base`` (robot
base at the RCM, from the registration) -> ``tool_tip`` (forward kinematics
of the measured joints) -> ``fibre_face`` (the fibre offset along the
shaft); ``oct`` -> ``eye`` (the capsule model's centre and axes, after the
update when there is one). Times: Unix nanoseconds. A wall-clock run maps
its monotonic clock with the offset it recorded; a virtual-clock run starts
at :data:`VIRTUAL_EPOCH_NS` (2026-01-01T00:00:00Z) plus its virtual time.
"""

from __future__ import annotations

import collections
import json
import math
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from capsule_actors.geometry import Ellipsoid
from capsule_actors.kinematics import KinematicParams, forward_kinematics
from capsule_actors.messages import (
    AScanBlock,
    Distance,
    DistanceEstimate,
    JointCommand,
    JointState,
    Message,
    Pressure,
    SafetyEvent,
    Volume,
)
from capsule_actors.procedure.machine import (
    FitRequest,
    FitResult,
    MotionRequest,
    MotionStatus,
    ProcedureStatus,
    StepReport,
    f8_array,
)

# Virtual-clock runs are placed on 2026-01-01T00:00:00Z (56 years of 365 days
# plus 14 leap days after 1970): a viewer shows a date, not 1970.
VIRTUAL_EPOCH_NS = 1_767_225_600 * 1_000_000_000
MMHG_PA = 133.322
STATIC_PERIOD_NS = 1_000_000_000  # tool, RCM: re-sent every second so a seek finds them
MODEL_PERIOD_NS = 10_000_000_000  # capsule meshes, paths, clouds: on change and every 10 s
MMODE_COLUMNS = 200  # A-scan M-mode: the last 200 lines (10 s at 20 Hz)
MMODE_EVERY = 20  # ... published every 20 A-scans (1 s at 20 Hz)
MMODE_MAX_ROWS = 512  # depth samples shown (max-pooled down to this)
SHAFT_LENGTH_M = 0.02  # drawn length of the tool shaft behind the tip
MESH_POLAR, MESH_AZIMUTH = 24, 48  # capsule mesh resolution
MAX_PATH_POINTS = 2000  # cleaning path drawn with at most this many points
MAX_CLOUD_POINTS = 200_000
SAFETY_LEVELS = {"info": 0, "warn": 1, "retract": 2, "fault": 3}

# Recorded topics the view uses (the rest, e.g. ticks and raw A-scans, stay out).
TOPICS: tuple[str, ...] = (
    "joint_state", "robot_command", "distance", "distance_estimate", "pressure",
    "safety_event", "procedure_status", "step_report", "motion_request", "motion_status",
    "volume", "ascan", "fit_result_modeler", "fit_request_modeler")

Payload = Any  # a foxglove.messages object, or a JSON-able dict
Out = tuple[str, int, Payload]


def _json_schema(title: str, **props: str) -> dict[str, Any]:
    return {"title": title, "type": "object",
            "properties": {k: {"type": [t, "null"]} for k, t in props.items()}}


# Every JSON topic with its schema (field names carry their unit).
JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "/distance": _json_schema("capsule_actors.Distance", distance_um="number", found="boolean",
                              window_um="number", capsule_distance_um="number",
                              lens_led="boolean"),
    "/distance_estimate": _json_schema("capsule_actors.DistanceEstimate",
                                       distance_um="number", sigma_um="number",
                                       velocity_um_s="number", gated="boolean"),
    "/setpoint": _json_schema("capsule_actors.Setpoint", setpoint_um="number",
                              active="boolean", request_id="integer"),
    "/distance_error": _json_schema("capsule_actors.DistanceError", error_um="number",
                                    estimate_error_um="number", setpoint_um="number"),
    "/joints/measured": _json_schema("capsule_actors.Joints", theta1_deg="number",
                                     theta2_deg="number", d3_mm="number", theta4_deg="number",
                                     following_error_um="number"),
    "/joints/commanded": _json_schema("capsule_actors.Joints", theta1_deg="number",
                                      theta2_deg="number", d3_mm="number",
                                      theta4_deg="number", following_error_um="number"),
    "/iop": _json_schema("capsule_actors.IOP", iop_mmhg="number", iop_pa="number"),
    "/supervisor": _json_schema("capsule_actors.SupervisorState", level="string",
                                level_code="integer", reason="string", detail="string"),
    "/procedure": _json_schema("capsule_actors.ProcedureState", phase="string", step="string",
                               distance_guarded="boolean", eye_in_place="boolean",
                               detail="string"),
}


def _num(value: float | None, scale: float = 1.0) -> float | None:
    """A JSON number (scaled), or None for a missing or non-finite value."""
    if value is None or not math.isfinite(value):
        return None
    return float(value) * scale


# ------------------------------------------------------------------ calibration


@dataclass
class Calibration:
    """What the run measured that places things in the OCT frame (all None: not measured)."""

    oct_from_base: np.ndarray | None = None
    params: KinematicParams = field(default_factory=KinematicParams.nominal)
    links_calibrated: bool = False
    fiber_offset_m: float | None = None
    capsule_before: Ellipsoid | None = None
    capsule_after: Ellipsoid | None = None

    def missing(self) -> list[str]:
        """What is not there, in the words of the step that measures it."""
        out = []
        if self.oct_from_base is None:
            out.append("registration (oct_from_base)")
        elif not self.links_calibrated:
            out.append("calibrated links (nominal used)")
        if self.fiber_offset_m is None:
            out.append("fibre offset")
        if self.capsule_before is None:
            out.append("capsule model")
        return out

    def apply(self, report: StepReport) -> bool:
        """Take the results of a successful step; True if anything changed."""
        if not report.ok:
            return False
        try:
            figures = json.loads(report.figures_json)
        except ValueError:
            return False
        if not isinstance(figures, dict):
            return False
        if report.step == "registration":
            return self._registration(figures)
        if report.step == "fiber_offset" and figures.get("fiber_offset_m") is not None:
            self.fiber_offset_m = float(figures["fiber_offset_m"])
            return True
        if report.step in ("pc_modelling", "model_update"):
            model = _ellipsoid(figures)
            if model is None:
                return False
            if report.step == "pc_modelling":
                self.capsule_before, self.capsule_after = model, None
            else:
                self.capsule_after = model
            return True
        return False

    def _registration(self, figures: dict[str, Any]) -> bool:
        calibrated = figures.get("kinematics") == "calibrated"
        key = "calibrated_oct_from_base" if calibrated else "oct_from_base"
        if figures.get(key) is None:
            return False
        self.oct_from_base = np.asarray(figures[key], dtype=np.float64).reshape(4, 4)
        self.params = KinematicParams.nominal()
        self.links_calibrated = calibrated and figures.get("link_parameters") is not None
        if self.links_calibrated:
            self.params = self.params.with_vector(figures["link_parameters"])
        return True

    @property
    def capsule(self) -> Ellipsoid | None:
        return self.capsule_after if self.capsule_after is not None else self.capsule_before


def _ellipsoid(values: dict[str, Any]) -> Ellipsoid | None:
    try:
        return Ellipsoid(np.asarray(values["center_m"], dtype=np.float64),
                         np.asarray(values["radii_m"], dtype=np.float64),
                         np.asarray(values["rotation"], dtype=np.float64).reshape(3, 3))
    except (KeyError, ValueError, TypeError):
        return None


def tip_in_oct(cal: Calibration, js: JointState) -> np.ndarray:
    """``oct_from_tool`` (4x4) of a joint state: the registration after the kinematics."""
    assert cal.oct_from_base is not None
    return cal.oct_from_base @ base_from_tool(cal, js)


def base_from_tool(cal: Calibration, js: JointState) -> np.ndarray:
    q = (js.theta1_rad, js.theta2_rad, js.d3_m, js.theta4_rad)
    return forward_kinematics(q, cal.params, (js.stage_x_m, js.stage_y_m, js.stage_z_m))


def fibre_face_in_tool(fiber_offset_m: float) -> np.ndarray:
    """The fibre face in the tool frame (tip at the origin, shaft along z): paper Eq. 7
    at zero distance, through the calibration's own function."""
    from capsule_actors.calibration.fiber_offset import tissue_points

    return tissue_points(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), np.zeros(1),
                         fiber_offset_m)[0]


# ------------------------------------------------------------------ builders


def _fg() -> Any:
    import foxglove.messages as fm

    return fm


def _stamp(t_ns: int) -> Any:
    return _fg().Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)


def _quaternion(rotation: np.ndarray) -> Any:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    return _fg().Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def _transform(t_ns: int, parent: str, child: str, h: np.ndarray) -> Any:
    fm = _fg()
    tx, ty, tz = (float(v) for v in h[:3, 3])
    return fm.FrameTransform(timestamp=_stamp(t_ns), parent_frame_id=parent,
                             child_frame_id=child, translation=fm.Vector3(x=tx, y=ty, z=tz),
                             rotation=_quaternion(h[:3, :3]))


def _pose(position: Iterable[float] = (0.0, 0.0, 0.0)) -> Any:
    fm = _fg()
    x, y, z = (float(v) for v in position)
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z),
                   orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _colour(r: float, g: float, b: float, a: float = 1.0) -> Any:
    return _fg().Color(r=r, g=g, b=b, a=a)


def _points3(points: np.ndarray) -> list[Any]:
    fm = _fg()
    return [fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points]


def _line(points: np.ndarray, colour: Any, thickness_m: float) -> Any:
    fm = _fg()
    return fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_pose(),
                            thickness=thickness_m, scale_invariant=False,
                            points=_points3(points), color=colour)


def _entity(t_ns: int, frame: str, ident: str, **primitives: Any) -> Any:
    return _fg().SceneEntity(timestamp=_stamp(t_ns), frame_id=frame, id=ident,
                             frame_locked=True, **primitives)


def ellipsoid_mesh(model: Ellipsoid) -> np.ndarray:
    """Triangles (3k, 3) of the model's surface in its containing frame (the OCT's)."""
    th = np.linspace(0.0, np.pi, MESH_POLAR + 1)
    ph = np.linspace(0.0, 2.0 * np.pi, MESH_AZIMUTH + 1)
    th_grid, ph_grid = np.meshgrid(th, ph, indexing="ij")
    grid = model.surface_point(th_grid, ph_grid)  # (P+1, A+1, 3)
    a, b = grid[:-1, :-1], grid[1:, :-1]
    c, d = grid[1:, 1:], grid[:-1, 1:]
    tris = np.stack([a, b, c, a, c, d], axis=2).reshape(-1, 3)
    return tris


def _mesh_entity(t_ns: int, ident: str, model: Ellipsoid, colour: Any) -> Any:
    fm = _fg()
    tri = fm.TriangleListPrimitive(pose=_pose(), points=_points3(ellipsoid_mesh(model)),
                                   color=colour)
    return _entity(t_ns, "oct", ident, triangles=[tri])


def point_cloud(t_ns: int, frame: str, points: np.ndarray) -> Any:
    """A ``foxglove.PointCloud`` of float32 x, y, z."""
    fm = _fg()
    pts = np.ascontiguousarray(points[:MAX_CLOUD_POINTS], dtype="<f4")
    f32 = fm.PackedElementFieldNumericType.Float32
    fields = [fm.PackedElementField(name=n, offset=4 * i, type=f32)
              for i, n in enumerate("xyz")]
    return fm.PointCloud(timestamp=_stamp(t_ns), frame_id=frame, pose=_pose(),
                         point_stride=12, fields=fields, data=pts.tobytes())


def mono8(t_ns: int, frame: str, image: np.ndarray) -> Any:
    """A ``foxglove.RawImage`` (mono8) of a (rows, columns) uint8 array."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    assert img.ndim == 2, img.shape
    return _fg().RawImage(timestamp=_stamp(t_ns), frame_id=frame, width=int(img.shape[1]),
                          height=int(img.shape[0]), encoding="mono8", step=int(img.shape[1]),
                          data=img.tobytes())


def _log(t_ns: int, level: str, name: str, text: str) -> Any:
    fm = _fg()
    levels = {"info": fm.LogLevel.Info, "warn": fm.LogLevel.Warning,
              "retract": fm.LogLevel.Error, "fault": fm.LogLevel.Fatal,
              "error": fm.LogLevel.Error}
    return fm.Log(timestamp=_stamp(t_ns), level=levels.get(level, fm.LogLevel.Info),
                  message=text, name=name, file="", line=0)


def bscans(vol: Volume) -> tuple[np.ndarray, np.ndarray]:
    """The centre B-scans of a V-scan, depth down: (n_z, n_x) at y = centre, (n_z, n_y) at x."""
    v = np.frombuffer(vol.voxels, dtype=np.uint8).reshape(vol.shape)
    nx, ny, _ = vol.shape
    return v[:, ny // 2, :].T, v[nx // 2, :, :].T


def mmode_image(lines: Iterable[np.ndarray]) -> np.ndarray:
    """A-scans as columns (depth down, max-pooled to ``MMODE_MAX_ROWS``), log-scaled to uint8."""
    cols = [np.asarray(s, dtype=np.float64) for s in lines]
    n = min(c.size for c in cols)
    arr = np.stack([c[:n] for c in cols], axis=1)
    pool = max(1, math.ceil(n / MMODE_MAX_ROWS))
    arr = arr[: (n // pool) * pool].reshape(-1, pool, arr.shape[1]).max(axis=1)
    db = 10.0 * np.log10(np.maximum(np.abs(arr), 1e-12))
    lo, hi = np.percentile(db, 50), db.max()
    if not hi > lo:
        return np.zeros(db.shape, dtype=np.uint8)
    return np.clip((db - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)


# ------------------------------------------------------------------ the converter


class Converter:
    """Recorded messages in, Foxglove messages out (topic, Unix ns, payload).

    ``calibration`` is what is known before the first message (an export
    reads the whole recording's step reports first; a live run starts with
    nothing); step reports met on the way update it. ``unix_offset_ns`` is
    added to every log time.
    """

    def __init__(self, calibration: Calibration | None = None, unix_offset_ns: int = 0) -> None:
        self.cal = calibration if calibration is not None else Calibration()
        self.offset_ns = unix_offset_ns
        self.handlers: dict[str, Callable[[int, Any], list[Out]]] = {
            "joint_state": self._joint_state, "robot_command": self._command,
            "distance": self._distance, "distance_estimate": self._estimate,
            "pressure": self._pressure, "safety_event": self._safety,
            "procedure_status": self._status, "step_report": self._report,
            "motion_request": self._motion_request, "motion_status": self._motion_status,
            "volume": self._volume, "ascan": self._ascan,
            "fit_result_modeler": self._fit_result, "fit_request_modeler": self._fit_request}
        assert set(self.handlers) == set(TOPICS)
        self.step = ""
        self.phase_step: tuple[str, str] = ("", "")
        self.follow: MotionRequest | None = None
        self.js: JointState | None = None
        self.scan_tips_base: list[np.ndarray] = []
        self.scan_dirty = False
        self.path_base: np.ndarray | None = None
        self.clouds: dict[str, np.ndarray] = {}
        self.mmode: collections.deque[np.ndarray] = collections.deque(maxlen=MMODE_COLUMNS)
        self.ascans = 0
        self.next_static_ns: int | None = None
        self.next_model_ns: int | None = None
        self.model_dirty = True

    def convert(self, topic: str, log_time_ns: int, msg: Message) -> list[Out]:
        handler = self.handlers.get(topic)
        if handler is None:
            return []
        return handler(log_time_ns + self.offset_ns, msg)

    # ---------------------------------------------------------- robot

    def _joint_state(self, t: int, js: JointState) -> list[Out]:
        self.js = js
        out: list[Out] = [("/joints/measured", t, _joints(js, js.following_error_m))]
        out.append(("/tf", t, self.transforms(t, js)))
        if self.next_static_ns is None or t >= self.next_static_ns:
            self.next_static_ns = t + STATIC_PERIOD_NS
            out.append(("/scene/tool", t, self._tool_scene(t, js)))
        if self.model_dirty or self.next_model_ns is None or t >= self.next_model_ns:
            out += self._models(t)
        return out

    def transforms(self, t: int, js: JointState) -> Any:
        fm = _fg()
        cal = self.cal
        tfs = [_transform(t, "base", "tool_tip", base_from_tool(cal, js))]
        if cal.oct_from_base is not None:
            tfs.append(_transform(t, "oct", "base", cal.oct_from_base))
        if cal.fiber_offset_m is not None:
            h = np.eye(4)
            h[:3, 3] = fibre_face_in_tool(cal.fiber_offset_m)
            tfs.append(_transform(t, "tool_tip", "fibre_face", h))
        model = cal.capsule
        if model is not None:
            h = np.eye(4)
            h[:3, :3], h[:3, 3] = model.rotation, model.center_m
            tfs.append(_transform(t, "oct", "eye", h))
        return fm.FrameTransforms(transforms=tfs)

    def _tool_scene(self, t: int, js: JointState) -> Any:
        fm = _fg()
        shaft = _line(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -SHAFT_LENGTH_M]]),
                      _colour(0.75, 0.75, 0.8), 3e-4)
        tip = fm.SpherePrimitive(pose=_pose(), size=fm.Vector3(x=4e-4, y=4e-4, z=4e-4),
                                 color=_colour(1.0, 0.6, 0.0))
        # The RCM is the base origin moved by the stage (kinematics module docstring).
        rcm = fm.SpherePrimitive(pose=_pose((js.stage_x_m, js.stage_y_m, js.stage_z_m)),
                                 size=fm.Vector3(x=8e-4, y=8e-4, z=8e-4),
                                 color=_colour(1.0, 0.1, 0.1, 0.8))
        return fm.SceneUpdate(entities=[
            _entity(t, "tool_tip", "tool_shaft", lines=[shaft], spheres=[tip]),
            _entity(t, "base", "rcm", spheres=[rcm])])

    def _models(self, t: int) -> list[Out]:
        """Capsule meshes, scan and cleaning paths, point clouds (on change, every 10 s)."""
        fm = _fg()
        self.model_dirty = False
        self.next_model_ns = t + MODEL_PERIOD_NS
        cal = self.cal
        entities = []
        if cal.capsule_before is not None:
            entities.append(_mesh_entity(t, "capsule_model_before", cal.capsule_before,
                                         _colour(0.3, 0.5, 1.0, 0.25)))
        if cal.capsule_after is not None:
            entities.append(_mesh_entity(t, "capsule_model_after", cal.capsule_after,
                                         _colour(0.2, 0.9, 0.4, 0.35)))
        if len(self.scan_tips_base) >= 2:
            entities.append(_entity(t, "base", "scan_waypoints", lines=[
                _line(np.array(self.scan_tips_base), _colour(1.0, 0.9, 0.2), 5e-5)]))
        if self.path_base is not None:
            entities.append(_entity(t, "base", "cleaning_path", lines=[
                _line(self.path_base, _colour(0.1, 0.9, 0.9), 5e-5)]))
        out: list[Out] = [("/scene/model", t, fm.SceneUpdate(entities=entities))] \
            if entities else []
        out += [(topic, t, point_cloud(t, "oct", pts)) for topic, pts in self.clouds.items()]
        return out

    def _command(self, t: int, cmd: JointCommand) -> list[Out]:
        return [("/joints/commanded", t, _joints(cmd, None))]

    # ---------------------------------------------------------- distance loop

    def _distance(self, t: int, d: Distance) -> list[Out]:
        out: list[Out] = [("/distance", t, {
            "distance_um": _num(d.distance_m, 1e6), "found": bool(d.found),
            "window_um": _num(d.window_m, 1e6),
            "capsule_distance_um": _num(d.capsule_distance_m, 1e6), "lens_led": d.lens_led})]
        if self.follow is not None and d.found:
            sp = self.follow.setpoint_m
            out.append(("/distance_error", t, {"error_um": _num(d.distance_m - sp, 1e6),
                                               "estimate_error_um": None,
                                               "setpoint_um": sp * 1e6}))
        return out

    def _estimate(self, t: int, e: DistanceEstimate) -> list[Out]:
        out: list[Out] = [("/distance_estimate", t, {
            "distance_um": _num(e.distance_m, 1e6), "sigma_um": _num(e.sigma_m, 1e6),
            "velocity_um_s": _num(e.velocity_m_s, 1e6), "gated": e.innovation_gated})]
        if self.follow is not None:
            sp = self.follow.setpoint_m
            out.append(("/distance_error", t, {"error_um": None,
                                               "estimate_error_um": _num(e.distance_m - sp, 1e6),
                                               "setpoint_um": sp * 1e6}))
        return out

    def _motion_request(self, t: int, req: MotionRequest) -> list[Out]:
        out: list[Out] = []
        if req.mode == "follow":
            if req.distance_control:
                self.follow = req
                out.append(("/setpoint", t, {"setpoint_um": req.setpoint_m * 1e6,
                                             "active": True, "request_id": req.request_id}))
            self._cleaning_path(req)
        elif req.mode == "move" and self.step == "equatorial_scan" and self.js is not None:
            js = self.js
            target = JointState(stamp_ns=0, theta1_rad=req.theta1_rad,
                                theta2_rad=req.theta2_rad, d3_m=req.d3_m,
                                theta4_rad=req.theta4_rad, stage_x_m=js.stage_x_m,
                                stage_y_m=js.stage_y_m, stage_z_m=js.stage_z_m)
            self.scan_tips_base.append(base_from_tool(self.cal, target)[:3, 3])
            self.model_dirty = True
        return out

    def _cleaning_path(self, req: MotionRequest) -> None:
        if not req.trajectory or self.js is None:
            return
        rows = f8_array(req.trajectory, 5)
        step = max(1, math.ceil(rows.shape[0] / MAX_PATH_POINTS))
        stage = (self.js.stage_x_m, self.js.stage_y_m, self.js.stage_z_m)
        h = forward_kinematics(rows[::step, 1:5], self.cal.params, stage)
        self.path_base = h[:, :3, 3]
        self.model_dirty = True

    def _motion_status(self, t: int, st: MotionStatus) -> list[Out]:
        f = self.follow
        if f is None or st.request_id != f.request_id or st.state == "arrived":
            return []
        self.follow = None
        return [("/setpoint", t, {"setpoint_um": f.setpoint_m * 1e6, "active": False,
                                  "request_id": f.request_id})]

    # ---------------------------------------------------------- supervisor, procedure

    def _pressure(self, t: int, p: Pressure) -> list[Out]:
        return [("/iop", t, {"iop_mmhg": _num(p.iop_pa, 1.0 / MMHG_PA),
                             "iop_pa": _num(p.iop_pa)})]

    def _safety(self, t: int, e: SafetyEvent) -> list[Out]:
        text = e.reason + (f": {e.detail}" if e.detail else "")
        return [("/supervisor", t, {"level": e.level, "level_code": SAFETY_LEVELS.get(e.level),
                                    "reason": e.reason, "detail": e.detail}),
                ("/log", t, _log(t, e.level, "supervisor", f"{e.level}: {text}"))]

    def _status(self, t: int, s: ProcedureStatus) -> list[Out]:
        self.step = s.step
        if (s.phase, s.step) == self.phase_step:
            return []
        self.phase_step = (s.phase, s.step)
        detail = f" ({s.detail})" if s.detail else ""
        return [("/procedure", t, {"phase": s.phase, "step": s.step,
                                   "distance_guarded": s.distance_guarded,
                                   "eye_in_place": s.eye_in_place, "detail": s.detail}),
                ("/log", t, _log(t, "info", "procedure",
                                 f"{s.phase} / {s.step or '-'}{detail}"))]

    def _report(self, t: int, r: StepReport) -> list[Out]:
        if self.cal.apply(r):
            self.model_dirty = True
        outcome = "ok" if r.ok else f"FAILED: {r.reason}"
        return [("/log", t, _log(t, "info" if r.ok else "error", "step_report",
                                 f"{r.step} {outcome} {r.figures_json}"))]

    # ---------------------------------------------------------- imaging

    def _volume(self, t: int, vol: Volume) -> list[Out]:
        along_x, along_y = bscans(vol)
        return [("/vscan/bscan_x", t, mono8(t, "oct", along_x)),
                ("/vscan/bscan_y", t, mono8(t, "oct", along_y))]

    def _ascan(self, t: int, a: AScanBlock) -> list[Out]:
        self.mmode.append(np.frombuffer(a.samples, dtype="<f4"))
        self.ascans += 1
        if self.ascans % MMODE_EVERY:
            return []
        return [("/ascan/mmode", t, mono8(t, "fibre_face", mmode_image(self.mmode)))]

    def _fit_result(self, t: int, r: FitResult) -> list[Out]:
        if r.kind == "pc_model" and r.ok and r.columns == 3 and r.data:
            self.clouds["/capsule/vscan_points"] = f8_array(r.data, 3)
            self.model_dirty = True
        return []

    def _fit_request(self, t: int, r: FitRequest) -> list[Out]:
        if r.kind == "model_update" and r.columns == 3 and r.data:
            self.clouds["/capsule/intraocular_points"] = f8_array(r.data, 3)
            self.model_dirty = True
        return []


def _joints(m: JointState | JointCommand, following_error_m: float | None) -> dict[str, Any]:
    return {"theta1_deg": math.degrees(m.theta1_rad), "theta2_deg": math.degrees(m.theta2_rad),
            "d3_mm": m.d3_m * 1e3, "theta4_deg": math.degrees(m.theta4_rad),
            "following_error_um": _num(following_error_m, 1e6)}


# ------------------------------------------------------------------ sinks


class Sink:
    """Writes converted messages to a foxglove ``Context`` (an MCAP file, a server, or both)."""

    def __init__(self, context: Any,
                 json_schemas: dict[str, dict[str, Any]] | None = None) -> None:
        self.context = context
        self.json_schemas = JSON_SCHEMAS if json_schemas is None else json_schemas
        self.channels: dict[str, Any] = {}
        self.count = 0

    def log(self, topic: str, log_time_ns: int, payload: Payload) -> None:
        ch = self.channels.get(topic)
        if ch is None:
            ch = self.channels[topic] = self._channel(topic, payload)
        if isinstance(payload, dict):
            ch.log(json.dumps(payload, allow_nan=False).encode(), log_time=log_time_ns)
        else:
            ch.log(payload.encode(), log_time=log_time_ns)
        self.count += 1

    def _channel(self, topic: str, payload: Payload) -> Any:
        import foxglove

        if isinstance(payload, dict):
            return foxglove.Channel(topic, schema=self.json_schemas[topic],
                                    context=self.context)
        return foxglove.Channel(topic, schema=type(payload).get_schema(),
                                message_encoding="protobuf", context=self.context)

    def declare_json_topics(self) -> None:
        """Advertise every JSON topic up front (a live client sees them before data)."""
        import foxglove

        for topic, schema in self.json_schemas.items():
            if topic not in self.channels:
                self.channels[topic] = foxglove.Channel(topic, schema=schema,
                                                        context=self.context)


# ------------------------------------------------------------------ export


@dataclass(frozen=True)
class ExportReport:
    messages_in: int
    messages_out: int
    topics: tuple[str, ...]
    missing: tuple[str, ...]


def unix_offset_ns(run_meta: dict[str, str]) -> int:
    """Recording time -> Unix ns: the wall clock's recorded offset, else the virtual epoch."""
    if run_meta.get("clock") == "wall" and run_meta.get("unix_offset_ns"):
        return int(run_meta["unix_offset_ns"])
    return VIRTUAL_EPOCH_NS


def calibration_of(rec: Any) -> Calibration:
    """Every successful step report of a recording applied in order (the last wins)."""
    from capsule_actors.commands._timeline import decoded

    cal = Calibration()
    cids = {cid for cid, ch in rec.channels.items() if ch.topic == "step_report"}
    for _msg, report in decoded(rec, cids):
        assert isinstance(report, StepReport)
        cal.apply(report)
    return cal


def export_recording(rec: Any, out: Any) -> ExportReport:
    """Convert a recording to a Foxglove MCAP written to ``out`` (a new file's path, or
    a binary file opened for writing and seeking)."""
    import foxglove

    from capsule_actors.commands._timeline import decoded

    meta = rec.metadata.get("capsule_actors.run", {})
    cal = calibration_of(rec)
    missing = tuple(cal.missing())
    conv = Converter(cal, unix_offset_ns(meta))
    topic_of = {cid: ch.topic for cid, ch in rec.channels.items() if ch.topic in TOPICS}
    ctx = foxglove.Context()
    n_in = 0
    with foxglove.open_mcap(out, context=ctx) as _writer:
        sink = Sink(ctx)
        for msg, m in decoded(rec, set(topic_of)):
            n_in += 1
            for topic, t, payload in conv.convert(topic_of[msg.channel_id], msg.log_time_ns, m):
                sink.log(topic, t, payload)
    return ExportReport(n_in, sink.count, tuple(sorted(sink.channels)), missing)


# ------------------------------------------------------------------ live


def warm_up() -> None:
    """Import and run the conversion once before a run starts: a first import in
    the publisher thread (scipy, the SDK's messages) would hold the GIL for
    hundreds of ms under load, and the loop's 100 ms joint-state deadline with it."""
    conv = Converter(Calibration(oct_from_base=np.eye(4), fiber_offset_m=0.0))
    js = JointState(stamp_ns=0, theta1_rad=-0.8, theta2_rad=0.1, d3_m=0.01, theta4_rad=0.0)
    conv.convert("joint_state", 0, js)
    conv.convert("distance", 0, Distance(stamp_ns=0, seq=0, distance_m=1e-3, found=True,
                                         window_m=1e-4))


LIVE_QUEUE = 4096  # ~2 s of the run's ~2 kHz of viewed messages; the oldest go first
LIVE_POLL_S = 0.02  # the publisher thread drains the queue 50 times a second


class LivePublisher:
    """Publishes a running graph's messages to a Foxglove WebSocket server, off the loop.

    :meth:`offer` is the kernel's tap (called on the event loop for every
    published message): a set lookup and a deque append, never a wait; a
    daemon thread converts and logs what was offered. When the thread falls
    behind, the oldest offers are dropped (counted in ``dropped``): the view
    may skip, the control path does not wait for it.
    """

    def __init__(self, converter: Any, host: str, port: int, name: str = "capsule-actors",
                 topics: Iterable[str] = TOPICS,
                 json_schemas: dict[str, dict[str, Any]] | None = None) -> None:
        import foxglove

        self.converter = converter
        self.topics = frozenset(topics)
        self.queue: collections.deque[tuple[str, int, Message]] = collections.deque(
            maxlen=LIVE_QUEUE)
        self.offered = 0
        self.published = 0
        self.context = foxglove.Context()
        self.sink = Sink(self.context, json_schemas)
        self.server = foxglove.start_server(name=name, host=host, port=port,
                                            context=self.context)
        self.stopped = threading.Event()
        self.thread = threading.Thread(target=self._drain_loop, name="foxglove-live",
                                       daemon=True)
        self.error: BaseException | None = None

    @property
    def port(self) -> int:
        return int(self.server.port)

    @property
    def dropped(self) -> int:
        return self.offered - self.published - len(self.queue)

    def start(self) -> None:
        warm_up()
        self.sink.declare_json_topics()
        self.thread.start()

    def offer(self, topic: str, log_time_ns: int, msg: Message) -> None:
        if topic in self.topics:
            self.queue.append((topic, log_time_ns, msg))
            self.offered += 1

    def _drain_loop(self) -> None:
        try:
            while not self.stopped.is_set():
                self._drain()
                self.stopped.wait(LIVE_POLL_S)
            self._drain()
        except Exception as exc:  # reported by stop(); the run goes on without the view
            self.error = exc

    def _drain(self) -> None:
        queue = self.queue
        while queue:
            topic, t, msg = queue.popleft()
            for out_topic, out_t, payload in self.converter.convert(topic, t, msg):
                self.sink.log(out_topic, out_t, payload)
            self.published += 1

    def stop(self) -> None:
        self.stopped.set()
        if self.thread.is_alive():
            self.thread.join(timeout=5.0)
        self.server.stop()
