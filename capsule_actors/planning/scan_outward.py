"""Equatorial scan that maps outward and keeps its own stand-off (pure, planner side).

The capsule model the scan is planned on is fitted to what the transpupillary
OCT saw: on a lens-shaped bag (the pig) only a cap within ~2.4 mm of the
posterior pole, and the single ellipsoid extrapolates badly beyond it (up to
~1 mm too large at the periphery, measured; docs/measurements.md). A scan
that reaches the periphery with no measurement nearby comes within ~0.4 mm
of tissue. So:

* **Order** (:func:`outward_keys`, :func:`outward_bands`,
  :func:`outward_order`): the waypoints are visited in bands of increasing
  lateral distance (perpendicular to the pupil axis) of their planned target
  from the footprint of the measured V-scan cloud; inside each band a short
  open path (:func:`capsule_actors.planning.tour.solve_local`) from where the
  previous band ended. Deterministic (no wall-clock solver).
* **Correction** (:func:`predict_offset`, :func:`corrected_pose`,
  :class:`OutwardScan`): before each waypoint the model's error along the
  beam there (measured minus modelled distance to the tissue in front) is
  predicted from the waypoints already visited within a radius in aim space
  (median of the nearest; a linear trend in the band key extrapolates one
  band out, used only when it says the tissue is nearer), and ``d3`` (the
  insertion along the shaft: the stand-off changes one for one with it) is
  moved by that prediction less its uncertainty, so the expected stand-off
  is again the planned one. Insertions deeper than the plan are capped; a
  pose that cannot withdraw enough within the joint limits is skipped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from capsule_actors.geometry import fiber_face
from capsule_actors.kinematics import JointLimits
from capsule_actors.planning.tour import JOINT_WEIGHTS, Tour, joint_costs, path_cost, solve_local

# Neighbours in aim space: the grid is alpha apart, so 2 alpha takes in the
# 8-neighbourhood (diagonals at 1.41 alpha) and the ring one band in.
NEIGHBOUR_RADIUS_ALPHA = 2.0
NEIGHBOURS = 6
# Never insert deeper than the plan by more than this, whatever the prediction.
MAX_DEEPER_M = 0.2e-3
# The extrapolated trend may not move the prediction by more than this from
# the neighbours' median (a slope fitted to a few noisy offsets).
MAX_EXTRAPOLATION_M = 0.5e-3
# The uncertainty withdrawn on top of the prediction is capped here (a noisy
# neighbourhood should not push the tissue out of the tracker's window).
MAX_UNCERTAINTY_M = 0.25e-3
# The model is not planned on where the tissue is predicted (or probed) more
# than this nearer than the model: there the true incidence is unknown too
# (pig: 1-4 mm off at the rounded equator, where withdrawing along the beam
# barely moves the tip away from the wall). Offline on the procedure's pig
# model with the simulator's truth: 0.6 mm kept every pose and transit >= 0.80
# mm from tissue (217 of 374 waypoints); 0.8 mm visited 258, but 4 probes of
# waypoints then skipped came within 0.07 mm; 1.0 mm within -0.3 mm.
MAX_MODEL_ERROR_M = 0.6e-3
# A prediction is trusted without a probe only from >= 3 neighbours within
# the radius and when it says the model is off by no more than this.
PROBE_ABOVE_M = 0.3e-3
# A probe stops this much further back than the corrected pose (at least),
# or by the predicted error itself if that is larger (the error doubled).
PROBE_WITHDRAW_M = 0.5e-3
# Margin kept after a probe (the A-scan median's noise and the tissue's
# pulsation between the probe and the measurement, ~30 um on the pig).
PROBE_MARGIN_M = 50e-6
_MAD_TO_SIGMA = 1.4826


def outward_keys(targets_m: ArrayLike, cloud_m: ArrayLike | None, pupil_center_m: ArrayLike,
                 pupil_axis: ArrayLike) -> NDArray[np.float64]:
    """Lateral distance (m) of each planned target from the measured cloud's footprint.

    Targets and cloud are projected on the plane perpendicular to the pupil
    axis; the key is the distance to the nearest projected cloud point (0 on
    the part of the capsule the V-scan saw, growing outward). Without a cloud
    it is the distance from the pupil axis.
    """
    from scipy.spatial import cKDTree

    t = np.asarray(targets_m, dtype=np.float64)
    c0 = np.asarray(pupil_center_m, dtype=np.float64)
    ax = np.asarray(pupil_axis, dtype=np.float64)
    if t.ndim != 2 or t.shape[1] != 3 or c0.shape != (3,) or ax.shape != (3,):
        raise ValueError(f"targets_m (n, 3), pupil (3,), (3,) expected; got {t.shape}")
    n = np.linalg.norm(ax)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError("pupil_axis: expected a non-zero vector")
    ax = ax / n

    def lateral(p: NDArray[np.float64]) -> NDArray[np.float64]:
        rel = p - c0
        return rel - (rel @ ax)[:, None] * ax

    lt = lateral(t)
    if cloud_m is None or len(np.asarray(cloud_m)) == 0:
        return np.asarray(np.linalg.norm(lt, axis=1), dtype=np.float64)
    c = np.asarray(cloud_m, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"cloud_m: expected (k, 3), got {c.shape}")
    c = c[np.all(np.isfinite(c), axis=1)]
    if len(c) == 0:
        return np.asarray(np.linalg.norm(lt, axis=1), dtype=np.float64)
    dist, _ = cKDTree(lateral(c)).query(lt)
    return np.asarray(dist, dtype=np.float64)


def default_band_width_m(targets_m: ArrayLike) -> float:
    """Median nearest-neighbour spacing of the targets: one waypoint per band radially."""
    from scipy.spatial import cKDTree

    t = np.asarray(targets_m, dtype=np.float64)
    if len(t) < 2:
        return 1.0e-3
    dist, _ = cKDTree(t).query(t, k=2)
    return float(max(np.median(dist[:, 1]), 1e-6))


def outward_bands(keys_m: ArrayLike, band_width_m: float) -> NDArray[np.int64]:
    """Band index per waypoint: ``floor(key / width)`` (0 = the region the V-scan saw)."""
    k = np.asarray(keys_m, dtype=np.float64)
    if not (np.isfinite(band_width_m) and band_width_m > 0):
        raise ValueError(f"band_width_m: expected > 0, got {band_width_m}")
    if k.ndim != 1 or not np.all(np.isfinite(k)) or np.any(k < 0):
        raise ValueError("keys_m: expected finite non-negative (n,)")
    return np.floor(k / band_width_m + 1e-9).astype(np.int64)


def outward_order(start_q: ArrayLike, q: ArrayLike, bands: ArrayLike,
                  weights: ArrayLike = JOINT_WEIGHTS) -> Tour:
    """Visit band 0, then 1, ...; within a band the reproducible local tour
    from the last pose of the band before. ``cost`` is the whole path's."""
    qa = np.asarray(q, dtype=np.float64)
    b = np.asarray(bands, dtype=np.int64)
    if qa.ndim != 2 or b.shape != (qa.shape[0],):
        raise ValueError(f"q (n, 4) and bands (n,) expected; got {qa.shape}, {b.shape}")
    prev = np.asarray(start_q, dtype=np.float64)
    order: list[int] = []
    n_bands = 0
    for band in np.unique(b):
        idx = np.flatnonzero(b == band)
        n_bands += 1
        if idx.size == 1:
            sub = np.array([0])
        else:
            sub = solve_local(joint_costs(prev, qa[idx], weights), qa[idx]).order
        order.extend(int(i) for i in idx[sub])
        prev = qa[order[-1]]
    o = np.asarray(order, dtype=np.int64)
    cost = path_cost(joint_costs(start_q, qa, weights), o + 1) if o.size else 0.0
    return Tour(o, float(cost), f"outward:{n_bands}bands+local")


@dataclass(frozen=True)
class OffsetPrediction:
    """Predicted model error along the beam at one waypoint and the d3 change.

    ``offset_m``: predicted measured-minus-modelled distance to the tissue in
    front (negative: the tissue is nearer than the model; NaN: nothing
    measured yet). ``correction_m``: the change of ``d3`` (+ deeper) that
    brings the expected stand-off back to the plan's, after the uncertainty
    ``uncertainty_m`` is withdrawn. ``neighbours``: visited waypoints used;
    ``near``: they lay within the radius (else only a withdrawal is applied).
    """

    offset_m: float
    correction_m: float
    uncertainty_m: float = 0.0
    neighbours: int = 0
    near: bool = False
    extrapolated: bool = False


def predict_offset(aims_rad: ArrayLike, keys_m: ArrayLike, offsets_m: ArrayLike,
                   aim_rad: ArrayLike, key_m: float, radius_rad: float,
                   band_width_m: float = float("inf"),
                   neighbours: int = NEIGHBOURS, max_deeper_m: float = MAX_DEEPER_M,
                   max_extrapolation_m: float = MAX_EXTRAPOLATION_M,
                   max_uncertainty_m: float = MAX_UNCERTAINTY_M,
                   trend_margin: float = 0.0, relative_margin: float = 0.0) -> OffsetPrediction:
    """The model's error at ``aim_rad`` from the offsets measured at visited aims.

    Parameters
    ----------
    aims_rad : (k, 2) float
        ``(theta1, theta2)`` of the visited waypoints.
    keys_m : (k,) float
        Their band keys (:func:`outward_keys`).
    offsets_m : (k,) float
        Measured minus modelled distance along the beam there (NaN: nothing found).
    aim_rad, key_m
        The waypoint to predict.
    radius_rad : float
        Neighbourhood radius in aim space.
    band_width_m : float
        Width of a band in the key: the trend is fitted only to neighbours
        whose keys span at least half of it, and evaluated at most one band
        beyond the outermost of them.

    The prediction is the median of the ``neighbours`` nearest offsets within
    the radius; with 3 or more whose keys span half a band, a straight line
    in the key extrapolates to ``key_m`` (at most one band out) and replaces
    the median when it is lower (the tissue nearer: withdraw more), by at
    most ``max_extrapolation_m``. The
    correction is the prediction less its uncertainty (robust spread of the
    neighbours, capped at ``max_uncertainty_m``), never deeper than
    ``max_deeper_m``. Without a neighbour within the radius the nearest ones
    are used for a withdrawal only (correction <= 0); with nothing visited,
    no correction (the model, which the V-scan measured there).
    """
    a = np.asarray(aims_rad, dtype=np.float64).reshape(-1, 2)
    k = np.asarray(keys_m, dtype=np.float64).reshape(-1)
    o = np.asarray(offsets_m, dtype=np.float64).reshape(-1)
    if not (a.shape[0] == k.shape[0] == o.shape[0]):
        raise ValueError(f"aims_rad, keys_m, offsets_m: lengths {a.shape[0]}, {k.shape[0]}, "
                         f"{o.shape[0]} differ")
    if not (np.isfinite(radius_rad) and radius_rad > 0) or neighbours < 1:
        raise ValueError("radius_rad must be > 0 and neighbours >= 1")
    ok = np.isfinite(o) & np.all(np.isfinite(a), axis=1) & np.isfinite(k)
    a, k, o = a[ok], k[ok], o[ok]
    if o.size == 0:
        return OffsetPrediction(float("nan"), 0.0)
    d = np.linalg.norm(a - np.asarray(aim_rad, dtype=np.float64).reshape(1, 2), axis=1)
    by = np.argsort(d, kind="stable")[:neighbours]
    near = bool(d[by[0]] <= radius_rad)
    if near:
        by = by[d[by] <= radius_rad]
    on, kn = o[by], k[by]
    med = float(np.median(on))
    if on.size >= 3:
        spread = _MAD_TO_SIGMA * float(np.median(np.abs(on - med)))
    else:
        spread = float(np.max(np.abs(on - med)))
    spread = min(spread, max_uncertainty_m)
    pred, extrapolated = med, False
    span = float(np.ptp(kn))
    if near and on.size >= 3 and span > 1e-9 and span >= 0.5 * band_width_m:
        km = float(np.mean(kn))
        slope = float(np.sum((kn - km) * (on - np.mean(on))) / np.sum((kn - km) ** 2))
        at = min(float(key_m), float(np.max(kn)) + band_width_m)
        trend = float(np.mean(on)) + slope * (at - km)
        trend = max(trend, med - max_extrapolation_m)
        if trend < med:
            pred, extrapolated = trend, True
    margin = spread + trend_margin * (med - pred) + relative_margin * max(-pred, 0.0)
    corr = min(pred - margin, max_deeper_m)
    if not near:
        corr = min(corr, 0.0)
    return OffsetPrediction(pred, float(corr), float(spread), int(on.size), near, extrapolated)


def corrected_pose(q: ArrayLike, correction_m: float, limits: JointLimits
                   ) -> NDArray[np.float64] | None:
    """``q`` with ``d3`` moved by ``correction_m`` (+ deeper), or None when the
    withdrawal would leave the joint limits (the pose cannot keep its
    stand-off). A deeper move past the upper limit stops at it (less deep)."""
    out = np.array(q, dtype=np.float64)
    d3 = float(out[2]) + float(correction_m)
    if d3 < float(limits.lower[2]):
        return None
    out[2] = min(d3, float(limits.upper[2]))
    return out


@dataclass
class OutwardScan:
    """The per-waypoint stand-off correction of a scan in visiting order.

    ``q`` (n, 4) planned poses and ``keys_m`` (n,) band keys, both in
    visiting order; ``radius_rad`` the neighbourhood in aim space,
    ``band_width_m`` the bands' width (:func:`predict_offset`). Call
    :meth:`pose` before moving to waypoint ``i`` and :meth:`record` with the
    offset measured there (NaN when nothing was found; not calling it for a
    skipped pose is fine). Deterministic: same inputs, same poses.
    """

    q: NDArray[np.float64]
    keys_m: NDArray[np.float64]
    radius_rad: float
    band_width_m: float = float("inf")
    limits: JointLimits = field(default_factory=JointLimits)
    max_deeper_m: float = MAX_DEEPER_M
    max_extrapolation_m: float = MAX_EXTRAPOLATION_M
    trend_margin: float = 0.0
    relative_margin: float = 0.0
    max_offset_m: float = MAX_MODEL_ERROR_M
    probe: bool = True
    predictions: list[OffsetPrediction | None] = field(default_factory=list)
    measured_m: list[float] = field(default_factory=list)
    _aims: list[NDArray[np.float64]] = field(default_factory=list)
    _keys: list[float] = field(default_factory=list)
    _order: list[int] = field(default_factory=list)
    probed: list[float] = field(default_factory=list)
    skipped_model: int = 0
    _offsets: list[float] = field(default_factory=list)  # measured, skipped probes' too

    def __post_init__(self) -> None:
        self.q = np.asarray(self.q, dtype=np.float64)
        self.keys_m = np.asarray(self.keys_m, dtype=np.float64)
        if self.q.ndim != 2 or self.q.shape[1] != 4 or self.keys_m.shape != (len(self.q),):
            raise ValueError(f"q (n, 4), keys_m (n,) expected; got {self.q.shape}, "
                             f"{self.keys_m.shape}")
        self.predictions = [None] * len(self.q)
        self.measured_m = [float("nan")] * len(self.q)
        self.probed = [float("nan")] * len(self.q)

    def pose(self, i: int) -> NDArray[np.float64] | None:
        """The corrected pose of waypoint ``i`` (None: skip it)."""
        p = predict_offset(np.array(self._aims).reshape(-1, 2), np.array(self._keys),
                           np.array(self._offsets),
                           self.q[i, :2], float(self.keys_m[i]), self.radius_rad,
                           self.band_width_m, max_deeper_m=self.max_deeper_m,
                           max_extrapolation_m=self.max_extrapolation_m,
                           trend_margin=self.trend_margin, relative_margin=self.relative_margin)
        self.predictions[i] = p
        if p.offset_m < -self.max_offset_m:
            self.skipped_model += 1
            return None  # the model is too far off here to plan a stand-off on it
        corr = p.correction_m
        if self.probing(i):
            corr = min(corr, 0.0) - self.probe_withdrawal_m(i)
        return corrected_pose(self.q[i], corr, self.limits)

    def probing(self, i: int) -> bool:
        """Whether waypoint ``i`` is first approached withdrawn and measured (a
        probe), because its prediction is not trusted: fewer than 3 neighbours
        within the radius, or a predicted error over ``PROBE_ABOVE_M``."""
        p = self.predictions[i]
        if not self.probe or p is None or not np.isfinite(p.offset_m):
            return False
        return not p.near or p.neighbours < 3 or -p.offset_m > PROBE_ABOVE_M

    def probe_withdrawal_m(self, i: int) -> float:
        """How much further back than the corrected pose the probe stops."""
        p = self.predictions[i]
        off = 0.0 if p is None or not np.isfinite(p.offset_m) else max(-p.offset_m, 0.0)
        return max(PROBE_WITHDRAW_M, off)

    def refine(self, i: int, probe_offset_m: float) -> NDArray[np.float64] | None:
        """The pose of waypoint ``i`` from the offset measured at its probe (same aim,
        measured minus modelled along the beam; NaN: nothing found there -> the
        prediction's pose). None: the model is off by more than ``max_offset_m``."""
        self.probed[i] = float(probe_offset_m)
        p = self.predictions[i]
        if not np.isfinite(probe_offset_m):
            return None if p is None else corrected_pose(self.q[i], min(p.correction_m, 0.0),
                                                        self.limits)
        if probe_offset_m < -self.max_offset_m:
            # Not visited, but what the probe saw tells the waypoints further out.
            self.skipped_model += 1
            self._aims.append(self.q[i, :2].copy())
            self._keys.append(float(self.keys_m[i]))
            self._offsets.append(float(probe_offset_m))
            return None
        corr = min(float(probe_offset_m) - PROBE_MARGIN_M, self.max_deeper_m)
        return corrected_pose(self.q[i], corr, self.limits)

    def record(self, i: int, offset_m: float) -> None:
        self.measured_m[i] = float(offset_m)
        self._aims.append(self.q[i, :2].copy())
        self._keys.append(float(self.keys_m[i]))
        self._offsets.append(float(offset_m))
        self._order.append(i)

    def figures(self) -> dict[str, float | int | None]:
        """How the correction worked over the visited waypoints (SI)."""
        meas = np.array([self.measured_m[i] for i in self._order])
        pred = np.array([np.nan if self.predictions[i] is None else self.predictions[i].offset_m
                         for i in self._order])
        corr = np.array([0.0 if self.predictions[i] is None
                         else self.predictions[i].correction_m for i in self._order])
        seen = set(self._order)
        skipped = sum(1 for i, p in enumerate(self.predictions) if p is not None and i not in seen)

        def rms(x: NDArray[np.float64]) -> float | None:
            x = x[np.isfinite(x)]
            return float(np.sqrt(np.mean(x ** 2))) if x.size else None

        both = np.isfinite(meas) & np.isfinite(pred)
        return {
            "offset_rms_m": rms(meas),  # the plan's own stand-off error (uncorrected)
            "offset_min_m": float(np.nanmin(meas)) if np.any(np.isfinite(meas)) else None,
            "predicted": int(both.sum()),
            "prediction_residual_rms_m": rms(meas[both] - pred[both]),
            "error_rms_m": rms(meas - corr),  # what remained after the correction
            "max_correction_m": float(np.max(np.abs(corr))) if corr.size else 0.0,
            "max_withdrawal_m": float(max(0.0, -np.min(corr))) if corr.size else 0.0,
            "max_deeper_m": float(max(0.0, np.max(corr))) if corr.size else 0.0,
            "skipped_limits": int(skipped - self.skipped_model),
            "skipped_model_error": int(self.skipped_model),
            "probed": int(np.sum(np.isfinite(np.array(self.probed)))),
        }


def model_offsets_m(model: Any, tips_m: ArrayLike, axes: ArrayLike, fiber_offset_m: float,
                    fiber_distances_m: ArrayLike) -> NDArray[np.float64]:
    """Measured minus modelled fibre distance along each beam (NaN: the beam misses the model).

    ``tips_m``, ``axes`` (n, 3): tooltip and tool axis in the model's frame
    (the FK of the measured pose); the fibre face is ``fiber_offset_m``
    along the axis from the tip (Eq. tissueEst); ``fiber_distances_m`` (n,)
    what the tracker measured from it; ``model`` an
    :class:`~capsule_actors.geometry.Ellipsoid` (``ray_intersect``).
    """
    tips = np.asarray(tips_m, dtype=np.float64).reshape(-1, 3)
    ax = np.asarray(axes, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(fiber_distances_m, dtype=np.float64).reshape(-1)
    _, t = model.ray_intersect(fiber_face(tips, ax, fiber_offset_m), ax)
    return np.asarray(d - np.asarray(t, dtype=np.float64), dtype=np.float64)


# Hops longer than this many grid steps in aim space (after skipped
# waypoints, between bands) go withdrawn: the straight joint line between
# two poses 6-20 deg apart at the pig's periphery passed within 0.3 mm of
# the wall (offline, the procedure's pig model and the simulator's truth).
LONG_HOP_ALPHA = 1.5
TRANSIT_WITHDRAW_M = 1.0e-3


def transit_poses(q_from: ArrayLike, q_to: ArrayLike, alpha_rad: float, limits: JointLimits,
                  withdraw_m: float = TRANSIT_WITHDRAW_M) -> list[NDArray[np.float64]]:
    """Intermediate poses of a hop: none for a short one (at most
    ``LONG_HOP_ALPHA`` grid steps in aim space); else back along the shaft to
    ``withdraw_m`` short of the shallower of the two poses, across at that
    depth, and (the caller's move) in to ``q_to``."""
    a = np.asarray(q_from, dtype=np.float64)
    b = np.asarray(q_to, dtype=np.float64)
    if float(np.linalg.norm(b[:2] - a[:2])) <= LONG_HOP_ALPHA * alpha_rad:
        return []
    d3 = max(min(float(a[2]), float(b[2])) - withdraw_m, float(limits.lower[2]))
    back, across = a.copy(), b.copy()
    back[2] = d3
    across[2] = d3
    return [back, across]
