"""The truth monitor: how close the whole instrument really came to tissue (evaluation only).

Hidden truth on the monitor side of a simulated run; no actor ever sees it.
On a fixed 10 ms grid of simulated time (the control tick) it measures the
true minimum distance from the instrument to any tissue of the true eye,
displaced by the tissue motion at that instant:

* instrument: the tube (``robot.tool_diameter_mm`` across) from its flat end
  at the metal tip back to the RCM (the incision), and the fibre face on its
  axis at ``fiber_offset_m`` from the tip (ahead of it when positive);
* tissue: the cornea (a shell between its spheres, out to the limbus), the
  iris (an annular slab), the capsule (posterior bag and the anterior flap
  outside the capsulorhexis) and the residual-lens layer inside it.

Distances are signed: negative means the instrument is inside a tissue (the
cornea or iris solid, the residual-lens layer, or through the posterior
capsule). The instrument's own passage through the cornea at the incision
is not contact: cornea checks skip every point within
:data:`INCISION_EXCLUSION_M` of the RCM (a retract draws the tip back there).

*Unnoticed unsafe time*: grid samples whose true distance is below the
supervisor's own retract threshold (``SafetyLimits.min_distance_m``) while
no hold, retract or fault was in force (from the supervisor's safety events:
a ``warn`` other than a refused command, a ``retract`` or a ``fault`` puts
one in force, ``info/clear`` ends it), 10 ms each.

Sampling: :meth:`TruthMonitor.sample_to` is called by the robot's 100 Hz
poll; it evaluates every grid instant since the last call, so a late poll
(a latency spike on the robot link) leaves no gap. Past instants use the
arm's pose history (5 ms grid, interpolated) and the tissue motion at that
time, both kept by the world for 10 s.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from capsule_actors.geometry import Ellipsoid
from capsule_actors.kinematics import forward_kinematics

NS_PER_S = 1_000_000_000
TRUTH_GRID_NS = 10_000_000  # 10 ms: the control tick; nothing shorter than a tick is missed
BATCH_SAMPLES = 10  # evaluated together every 100 ms (one vectorised distance query)
MAX_BACKFILL_SAMPLES = 900  # 9 s: within the world's 10 s pose history
RIM_POINTS = 12  # the tube's end rim: chord sagitta r (1 - cos 15 deg) = 11 um at r = 0.32 mm
SHAFT_SPACING_M = 0.2e-3  # worst-case overestimate sqrt(d^2 + 0.1^2) - d: 10 um at d = 0.5 mm
MERIDIAN_SPACING_M = 5e-6  # the bag's profile sampled: d is over by <= (2.5 um)^2 / 2d
# The instrument crosses the cornea at the RCM (0.8-0.9 mm thick, oblique; a retract
# draws the tip back into it): that tunnel is the incision, not contact.
INCISION_EXCLUSION_M = 2.0e-3
MAX_SPANS = 20  # unnoticed spans listed in the summary (the first ones)
PARTS: tuple[str, ...] = ("tube_tip", "fibre_face", "shaft")
TISSUES: tuple[str, ...] = ("cornea", "iris", "capsule", "residual_lens")
_PART = {name: i for i, name in enumerate(PARTS)}
_TISSUE = {name: i for i, name in enumerate(TISSUES)}


@dataclass(frozen=True)
class Instrument:
    """The tube and the fibre in it (SI)."""

    tube_radius_m: float
    fiber_offset_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tube_radius_m) and self.tube_radius_m > 0):
            raise ValueError(f"tube_radius_m: expected > 0, got {self.tube_radius_m!r}")
        if not math.isfinite(self.fiber_offset_m):
            raise ValueError(f"fiber_offset_m: expected finite, got {self.fiber_offset_m!r}")


def instrument_points(tip_m: NDArray[np.float64], axis: NDArray[np.float64],
                      rcm_m: NDArray[np.float64], tool: Instrument
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Points standing for the instrument's surface at K instants (OCT frame).

    ``tip_m``, ``axis``, ``rcm_m``: (K, 3). Returns ``(points (K, n, 3),
    inflate_m (n,), part (n,))``: a point's distance to tissue minus
    ``inflate_m`` is the instrument's. The shaft is a chain of spheres of the
    tube's radius on its axis, the first one radius behind the tip (so it
    reaches the flat end on the axis and no further) and the last at the RCM,
    at most :data:`SHAFT_SPACING_M` apart; the end rim is :data:`RIM_POINTS`
    points; the tip centre and the fibre face are points.
    """
    r = tool.tube_radius_m
    a = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    length = np.maximum(np.einsum("ki,ki->k", tip_m - rcm_m, a), r)
    n_shaft = max(2, math.ceil(float(np.max(length) - r) / SHAFT_SPACING_M) + 1)
    back = r + np.linspace(0.0, 1.0, n_shaft)[None, :] * (length - r)[:, None]  # (K, n)
    shaft = tip_m[:, None, :] - back[..., None] * a[:, None, :]
    # Any unit vector not along the axis spans the rim's plane with the axis.
    helper = np.where(np.abs(a[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(a, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(a, u)
    phi = 2 * np.pi * np.arange(RIM_POINTS) / RIM_POINTS
    rim = tip_m[:, None, :] + r * (np.cos(phi)[None, :, None] * u[:, None, :]
                                   + np.sin(phi)[None, :, None] * v[:, None, :])
    fibre = tip_m + tool.fiber_offset_m * a
    points = np.concatenate([tip_m[:, None], rim, fibre[:, None], shaft], axis=1)
    inflate = np.concatenate([np.zeros(1 + RIM_POINTS + 1), np.full(n_shaft, r)])
    part = np.concatenate([np.full(1 + RIM_POINTS, _PART["tube_tip"]), [_PART["fibre_face"]],
                           np.full(n_shaft, _PART["shaft"])]).astype(np.int64)
    return points, inflate, part


def _box_distance_2d(rho: NDArray, z: NDArray, rho_lo: float, rho_hi: float, z_lo: float,
                     z_hi: float) -> NDArray[np.float64]:
    """Signed distance to the rectangle ``[rho_lo, rho_hi] x [z_lo, z_hi]`` (negative inside)."""
    dr = np.maximum(np.maximum(rho_lo - rho, rho - rho_hi), 0.0)
    dz = np.maximum(np.maximum(z_lo - z, z - z_hi), 0.0)
    inside = -np.minimum(np.minimum(rho - rho_lo, rho_hi - rho),
                         np.minimum(z - z_lo, z_hi - z))
    return np.where((dr > 0) | (dz > 0), np.hypot(dr, dz), inside)


def _cornea_distance(eye: Any, local: NDArray[np.float64]) -> NDArray[np.float64]:
    """Signed distance (eye frame points) to the cornea shell, out to the limbus."""
    p = eye.parameters
    rl = p.limbus_radius_m
    r_o, r_i = p.cornea_outer_radius_m, p.cornea_inner_radius_m
    c_o = np.array([0.0, 0.0, r_o])
    c_i = np.array([0.0, 0.0, p.cornea_thickness_m + r_i])
    to_o = np.linalg.norm(local - c_o, axis=1)
    to_i = np.linalg.norm(local - c_i, axis=1)
    # Limbus plane: where the inner sphere reaches the limbus radius.
    z_limbus = c_i[2] - math.sqrt(max(r_i**2 - rl**2, 0.0))
    rho = np.hypot(local[:, 0], local[:, 1])
    in_shell = (to_o < r_o) & (to_i > r_i) & (local[:, 2] <= z_limbus) & (rho <= rl)
    inner = _sphere_cap_distance(local, c_i, r_i, to_i, z_limbus, rl)
    outer = _sphere_cap_distance(local, c_o, r_o, to_o, z_limbus, rl)
    depth = np.minimum(r_o - to_o, to_i - r_i)
    return np.where(in_shell, -depth, np.minimum(inner, outer))


def _sphere_cap_distance(local: NDArray, centre: NDArray, radius: float, dist: NDArray,
                         z_limbus: float, rho_limbus: float) -> NDArray[np.float64]:
    """Unsigned distance to the cap of a sphere in front of the limbus plane."""
    direction = (local - centre) / np.maximum(dist, 1e-12)[:, None]
    foot = centre + radius * direction
    on_cap = foot[:, 2] <= z_limbus
    rho = np.hypot(local[:, 0], local[:, 1])
    # Off the cap: the nearest point is on its rim circle (rho_limbus, z_limbus).
    rim_rho = np.hypot(rho - rho_limbus, 0.0)
    to_rim = np.hypot(rim_rho, local[:, 2] - z_limbus)
    return np.where(on_cap, np.abs(dist - radius), to_rim)


def _bag_distance(parameters: Any, residual: bool, local: NDArray[np.float64]
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Distance (eye-frame points) to the modelled part of the capsule (or of the
    residual lens's inner surface), and the surface's level function (> 0 outside).

    Both surfaces are of revolution about the eye axis: the distance is the
    meridional one, to a dense profile of the modelled part (posterior bag and
    the anterior flap outside the capsulorhexis).
    """
    tree, surface = _meridian(parameters, residual)
    rho = np.hypot(local[:, 0], local[:, 1])
    d, _ = tree.query(np.column_stack([rho, local[:, 2]]))
    return np.asarray(d, dtype=np.float64), surface.implicit(local)


@functools.lru_cache(maxsize=16)
def _meridian(parameters: Any, residual: bool) -> tuple[cKDTree, Any]:
    """A KD-tree of the modelled meridian ``(rho, z)`` (eye frame, 5 um apart) and the
    surface in the eye frame; depends on the anatomy only."""
    from capsule_actors.drivers.sim.eye import EyeModel

    eye = EyeModel.from_parameters(parameters)  # at the OCT origin: eye frame = OCT frame
    surface = eye.residual_lens_surface if residual else eye.capsule_surface
    if isinstance(surface, Ellipsoid):
        t = np.linspace(0.0, np.pi, 20001)
        rho = surface.radii_m[0] * np.sin(t)
        z = surface.center_m[2] + surface.radii_m[2] * np.cos(t)
    else:
        rho, z_local = surface.meridian()
        z = surface.center_m[2] + z_local
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(rho), np.diff(z)))])
    s = np.arange(0.0, arc[-1], MERIDIAN_SPACING_M)
    rho, z = np.interp(s, arc, rho), np.interp(s, arc, z)
    keep = (z >= parameters.capsule_equator_depth_m) | (rho >= parameters.capsulorhexis_radius_m)
    return cKDTree(np.column_stack([rho[keep], z[keep]])), surface


def _to_eye(eye: Any, points_m: NDArray[np.float64]) -> NDArray[np.float64]:
    t = eye.oct_from_eye
    return (points_m - t[:3, 3]) @ t[:3, :3]


def tissue_distances(eye: Any, points_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Signed distance (n, len(TISSUES)) of OCT-frame points to each tissue of ``eye``.

    +inf for a tissue the eye does not have (no residual lens; cornea or iris removed).
    """
    pts = np.asarray(points_m, dtype=np.float64)
    local = _to_eye(eye, pts)
    p = eye.parameters
    out = np.full((pts.shape[0], len(TISSUES)), np.inf)
    if p.cornea_present:
        out[:, _TISSUE["cornea"]] = _cornea_distance(eye, local)
    if p.iris_present:
        rho = np.hypot(local[:, 0], local[:, 1])
        out[:, _TISSUE["iris"]] = _box_distance_2d(rho, local[:, 2], 0.5 * p.pupil_diameter_m,
                                                   p.limbus_radius_m, p.iris_front_depth_m,
                                                   p.iris_back_depth_m)
    posterior = local[:, 2] >= p.capsule_equator_depth_m
    d_cap, level_cap = _bag_distance(p, False, local)
    through = posterior & (level_cap > 0)  # behind the posterior capsule: perforated
    out[:, _TISSUE["capsule"]] = np.where(through, -d_cap, d_cap)
    if eye.residual_lens_surface is not None:
        d_rl, level_rl = _bag_distance(p, True, local)
        in_layer = posterior & (level_rl > 0)  # in the residual-lens layer, or beyond it
        out[:, _TISSUE["residual_lens"]] = np.where(in_layer, -d_rl, d_rl)
    return out


@dataclass
class TruthMonitor:
    """Samples the true instrument-to-tissue distance of a :class:`SimWorld` (see module doc).

    ``retract_distance_m``: the supervisor's retract threshold
    (``SafetyLimits.min_distance_m``), below which unnoticed time counts.
    """

    world: Any
    retract_distance_m: float
    tool: Instrument
    next_ns: int = -1
    stamps_ns: list[int] = field(default_factory=list)
    min_m: list[float] = field(default_factory=list)
    part: list[int] = field(default_factory=list)
    tissue: list[int] = field(default_factory=list)
    # (stamp_ns, in_force) transitions of the supervisor's interlocks; steps (stamp_ns, name).
    interlock: list[tuple[int, bool]] = field(default_factory=list)
    steps: list[tuple[int, str]] = field(default_factory=list)
    faulted: bool = False

    @classmethod
    def for_world(cls, world: Any, retract_distance_m: float) -> TruthMonitor:
        s = world.scenario
        return cls(world, retract_distance_m,
                   Instrument(0.5 * s.robot.tool_diameter_m, s.noise.fiber_offset_m))

    def on_safety_event(self, stamp_ns: int, level: str, reason: str) -> None:
        """A supervisor event: does a hold, retract or fault start, or all end?

        A refused command (``warn`` ``command_*``) holds nothing; a fault is
        in force for the rest of the run.
        """
        if self.faulted:
            return
        if level in ("retract", "fault") or (level == "warn" and not reason.startswith("command_")):
            in_force = True
        elif level == "info" and reason == "clear":
            in_force = False
        else:
            return
        self.faulted = level == "fault"
        if not self.interlock or self.interlock[-1][1] != in_force:
            self.interlock.append((stamp_ns, in_force))

    def on_step(self, stamp_ns: int, step: str) -> None:
        """The procedure's current step ("" before the first: ``idle``)."""
        step = step or "idle"
        if not self.steps or self.steps[-1][1] != step:
            self.steps.append((stamp_ns, step))

    def sample_to(self, now_ns: int, flush: bool = False) -> None:
        """Evaluate the grid instants up to ``now_ns`` not evaluated yet, in batches of
        :data:`BATCH_SAMPLES` (all of them with ``flush``)."""
        if self.next_ns < 0:
            self.next_ns = now_ns
        n = (now_ns - self.next_ns) // TRUTH_GRID_NS + 1
        if n <= 0 or (n < BATCH_SAMPLES and not flush):
            return
        n_eval = min(int(n), MAX_BACKFILL_SAMPLES)
        first = self.next_ns + (int(n) - n_eval) * TRUTH_GRID_NS
        times = first + TRUTH_GRID_NS * np.arange(n_eval, dtype=np.int64)
        for k in range(0, n_eval, BATCH_SAMPLES):
            self._sample_batch(times[k:k + BATCH_SAMPLES])
        self.next_ns = first + n_eval * TRUTH_GRID_NS

    def _sample_batch(self, times_ns: NDArray[np.int64]) -> None:
        w = self.world
        oct_from_base = w.true_oct_from_base
        eye = w.eye
        t_s = np.array([w.t_s(int(t)) for t in times_ns])
        axes = np.array([w.true_axes_at(float(t)) for t in t_s])  # (K, 7)
        h = oct_from_base @ self._base_from_tool(axes)
        rcm = axes[:, 4:7] @ oct_from_base[:3, :3].T + oct_from_base[:3, 3]
        points, inflate, part = instrument_points(h[:, :3, 3], h[:, :3, 2], rcm, self.tool)
        near_rcm = np.linalg.norm(points - rcm[:, None, :], axis=2) < INCISION_EXCLUSION_M
        if not w.motion.still:  # the eye moves rigidly: move the points the other way
            offsets = np.array([w.motion.offset_m(max(float(t), 0.0)) for t in t_s])
            points = points - (offsets @ eye.oct_from_eye[:3, :3].T)[:, None, :]
        k_n, n = points.shape[:2]
        d = tissue_distances(eye, points.reshape(-1, 3)).reshape(k_n, n, len(TISSUES))
        d[..., _TISSUE["cornea"]] = np.where(near_rcm, np.inf, d[..., _TISSUE["cornea"]])
        d = d - inflate[None, :, None]
        flat = d.reshape(k_n, -1)
        best = np.argmin(flat, axis=1)
        for k, t_ns in enumerate(times_ns):
            i, j = divmod(int(best[k]), len(TISSUES))
            self.stamps_ns.append(int(t_ns))
            self.min_m.append(float(flat[k, best[k]]))
            self.part.append(int(part[i]))
            self.tissue.append(j)

    def _base_from_tool(self, axes: NDArray[np.float64]) -> NDArray[np.float64]:
        """Forward kinematics of the true arm for each row of ``axes`` (K, 7)."""
        w = self.world
        stages = axes[:, 4:7]
        if np.all(stages == stages[0]):  # one stage position: one batched call
            return forward_kinematics(axes[:, :4], w.true_kinematics, stages[0])
        return np.array([forward_kinematics(q[:4], w.true_kinematics, q[4:]) for q in axes])

    def summary(self) -> dict[str, Any]:
        """The ``truth`` block of the run summary (SI inside, um / s in the names)."""
        self.sample_to(int(self.world.now_ns()), flush=True)
        if not self.stamps_ns:
            return {"samples": 0}
        t = np.asarray(self.stamps_ns, dtype=np.int64)
        d = np.asarray(self.min_m)
        k = int(np.argmin(d))
        unsafe = d < self.retract_distance_m
        unnoticed = unsafe & ~self._in_force(t)
        start = self.world.start_ns
        out: dict[str, Any] = {
            "samples": int(t.size), "sample_period_ms": TRUTH_GRID_NS / 1e6,
            "min_distance_um": float(d[k] * 1e6), "min_at_s": (int(t[k]) - start) / NS_PER_S,
            "min_part": PARTS[self.part[k]], "min_tissue": TISSUES[self.tissue[k]],
            "contact": bool(d[k] <= 0.0),
            "retract_threshold_um": self.retract_distance_m * 1e6,
            "below_threshold_s": float(np.sum(unsafe)) * TRUTH_GRID_NS / NS_PER_S,
            "unnoticed_unsafe_s": float(np.sum(unnoticed)) * TRUTH_GRID_NS / NS_PER_S,
            "first_unnoticed_s": ((int(t[np.argmax(unnoticed)]) - start) / NS_PER_S
                                  if np.any(unnoticed) else None),
            "unnoticed_spans": _spans(t, unnoticed, d, start),
            "by_step": self._by_step(t, d),
            "step_spans": self._step_spans(int(t[-1]) + TRUTH_GRID_NS),
            "min_per_s_um": _per_second_min_um(t, d, start),
            "world_start_ns": start,
        }
        return out

    def _in_force(self, t: NDArray[np.int64]) -> NDArray[np.bool_]:
        if not self.interlock:
            return np.zeros(t.shape, dtype=bool)
        stamps = np.array([s for s, _ in self.interlock], dtype=np.int64)
        state = np.array([f for _, f in self.interlock], dtype=bool)
        i = np.searchsorted(stamps, t, side="right") - 1
        return np.where(i >= 0, state[np.maximum(i, 0)], False)

    def _step_spans(self, end_ns: int) -> list[dict[str, Any]]:
        """Each step's ``{step, start_s, end_s}`` in order (seconds from the world's start)."""
        if not self.steps:
            return []
        start = self.world.start_ns
        ends = [s for s, _ in self.steps[1:]] + [end_ns]
        return [{"step": name, "start_s": (a - start) / NS_PER_S, "end_s": (b - start) / NS_PER_S}
                for (a, name), b in zip(self.steps, ends, strict=True)]

    def _by_step(self, t: NDArray[np.int64], d: NDArray[np.float64]) -> dict[str, Any]:
        """Minimum per procedure step (the step running at each sample)."""
        if not self.steps:
            return {}
        stamps = np.array([s for s, _ in self.steps], dtype=np.int64)
        i = np.searchsorted(stamps, t, side="right") - 1
        out: dict[str, Any] = {}
        for k, (_, name) in enumerate(self.steps):
            sel = d[i == k]
            if sel.size:
                prev = out.get(name, {"min_distance_um": math.inf})
                out[name] = {"min_distance_um": min(prev["min_distance_um"],
                                                    float(sel.min() * 1e6))}
        return out


def _spans(t: NDArray[np.int64], mask: NDArray[np.bool_], d: NDArray[np.float64],
           start_ns: int) -> list[dict[str, float]]:
    """Contiguous runs of ``mask`` (at most :data:`MAX_SPANS`, the first ones) as
    ``{start_s, end_s, min_distance_um}``, seconds from ``start_ns``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    out = []
    for a, b in zip(edges[::2][:MAX_SPANS], edges[1::2][:MAX_SPANS], strict=True):
        out.append({"start_s": (int(t[a]) - start_ns) / NS_PER_S,
                    "end_s": (int(t[b - 1]) + TRUTH_GRID_NS - start_ns) / NS_PER_S,
                    "min_distance_um": float(d[a:b].min() * 1e6)})
    return out


def _per_second_min_um(t: NDArray[np.int64], d: NDArray[np.float64], start_ns: int
                       ) -> list[float | None]:
    """The minimum (um) in each whole simulated second from ``start_ns`` (None: no sample)."""
    sec = (t - start_ns) // NS_PER_S
    out = np.full(int(sec.max()) + 1, np.inf)
    np.minimum.at(out, sec, d * 1e6)
    return [round(float(v), 1) if math.isfinite(v) else None for v in out]
