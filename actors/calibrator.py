"""Calibrator actor: tooltip detection, robot-OCT registration, refractive index,
fibre offset (paper Sec. III-A, IV-A, IV-C) as fits on request.

Inputs
    ``fit_request_calibrator`` (FitRequest) from the procedure; ``volume``
    (Volume) from the transpupillary OCT.
Outputs
    ``fit_result_calibrator`` (FitResult).
Kinds
    ``tooltip``: the next Volume whose ``seq`` equals the request id is searched
    for the tool (:func:`capsule_actors.imaging.tooltip.detect_tooltip`); values
    ``tip_m``, ``axis``. ``registration``: rows ``p_o(3) z_o(3) p_b(3) z_b(3)``
    -> :func:`capsule_actors.calibration.registration.register_robot_to_oct`; values
    ``oct_from_base`` (16, row major), ``residual_rms_m``, ``orientation_rms_rad``,
    ``n_poses``. ``refractive_index``: rows ``t_s, d3_m, optical_distance_m``
    (every tracker distance) ->
    :func:`capsule_actors.calibration.refractive_index.fit_refractive_index_motion`;
    rows ``d3_m, optical_distance_m`` (per-step medians, recordings made before)
    -> :func:`capsule_actors.calibration.refractive_index.fit_refractive_index`.
    ``fiber_offset``: rows ``tip(3) axis(3) distance`` (OCT frame) and the
    reference cloud in ``data2`` ->
    :func:`capsule_actors.calibration.fiber_offset.fit_fiber_offset`.
State
    Pending tooltip requests (id -> axis hint); at most 64.
Timing budget
    Tooltip detection on one V-scan: tens of ms to a few s of CPU (virtual time
    does not advance); the motion-aware index fit 0.1-1 s (300-600 samples; the
    REML grid's Kalman filter); the other fits are milliseconds.
Failure
    A fit that fails on data answers ``ok=False`` with its ``reason``; the
    procedure fails the step. A bad request (wrong columns) raises: a bug.
"""

from __future__ import annotations

import json
from collections.abc import Iterable

import numpy as np

from capsule_actors.messages import Message, Volume
from capsule_actors.procedure.machine import FitRequest, FitResult, f8_array

MAX_PENDING = 64
OUT = "fit_result_calibrator"


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


class Calibrator:
    accepts = (FitRequest, Volume)

    def __init__(self) -> None:
        self.pending: dict[int, list[float] | None] = {}

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        if isinstance(msg, Volume):
            if msg.seq not in self.pending:
                return ()
            hint = self.pending.pop(msg.seq)
            return [(OUT, self._tooltip(msg, hint, now_ns))]
        assert isinstance(msg, FitRequest)
        params = json.loads(msg.params_json)
        if msg.kind == "tooltip":
            if len(self.pending) >= MAX_PENDING:
                return [(OUT, FitResult(stamp_ns=now_ns, request_id=msg.request_id,
                                        kind=msg.kind, ok=False, reason="too many pending"))]
            self.pending[msg.request_id] = params.get("axis_hint")
            return ()
        fits = {"registration": self._registration, "refractive_index": self._refractive,
                "fiber_offset": self._fiber}
        if msg.kind not in fits:
            raise ValueError(f"calibrator: unknown fit kind {msg.kind!r}")
        ok, reason, values = fits[msg.kind](msg, params)
        return [(OUT, FitResult(stamp_ns=now_ns, request_id=msg.request_id, kind=msg.kind,
                                ok=ok, reason=reason, values_json=json.dumps(values)))]

    def _tooltip(self, vol: Volume, hint: list[float] | None, now_ns: int) -> FitResult:
        from capsule_actors.imaging.tooltip import detect_tooltip

        voxels = np.frombuffer(vol.voxels, dtype=np.uint8).reshape(vol.shape)
        det = detect_tooltip(voxels, vol.voxel_size_m, vol.origin_m, axis_hint=hint)
        values = {"tip_m": det.tip_m.tolist(), "axis": det.axis.tolist(),
                  "radius_m": _finite(det.radius_m), "n_points": det.n_points} if det.ok else {}
        return FitResult(stamp_ns=now_ns, request_id=vol.seq, kind="tooltip", ok=det.ok,
                         reason=det.reason, values_json=json.dumps(values))

    def _registration(self, msg: FitRequest, params: dict) -> tuple[bool, str, dict]:
        from capsule_actors.calibration.registration import register_robot_to_oct

        rows = f8_array(msg.data, 12)
        reg = register_robot_to_oct(rows[:, 0:3], rows[:, 3:6], rows[:, 6:9], rows[:, 9:12])
        values = {"oct_from_base": reg.oct_from_base.ravel().tolist(),
                  "residual_rms_m": _finite(reg.residual_rms_m),
                  "orientation_rms_rad": _finite(reg.orientation_rms_rad),
                  "n_poses": reg.n_poses} if reg.ok else {}
        return reg.ok, reg.reason, values

    def _refractive(self, msg: FitRequest, params: dict) -> tuple[bool, str, dict]:
        from capsule_actors.calibration.refractive_index import (
            fit_refractive_index,
            fit_refractive_index_motion,
        )

        if msg.columns == 2:  # recordings before the time-stamped rows: per-step medians
            rows = f8_array(msg.data, 2)
            fit = fit_refractive_index(rows[:, 0], rows[:, 1])
            return fit.ok, fit.reason, {
                "refractive_index": _finite(fit.refractive_index),
                "refractive_index_std": _finite(fit.refractive_index_std),
                "residual_rms_m": _finite(fit.residual_rms_m), "n_points": fit.n_points,
                "n_rejected": fit.n_rejected}
        rows = f8_array(msg.data, 3)
        mfit = fit_refractive_index_motion(rows[:, 0], rows[:, 1], rows[:, 2])
        return mfit.ok, mfit.reason, {
            "refractive_index": _finite(mfit.refractive_index),
            "refractive_index_std": _finite(mfit.refractive_index_std),
            "residual_rms_m": _finite(mfit.residual_rms_m), "n_points": mfit.n_points,
            "n_rejected": mfit.n_rejected, "motion_model": mfit.motion_model,
            "motion_amplitude_m": _finite(mfit.motion_amplitude_m),
            "motion_frequency_hz": _finite(mfit.motion_frequency_hz),
            "drift_std_m": _finite(mfit.drift_std_m),
            "drift_time_constant_s": _finite(mfit.drift_time_constant_s),
            "n_jumps": mfit.n_jumps, "largest_jump_m": _finite(mfit.largest_jump_m)}

    def _fiber(self, msg: FitRequest, params: dict) -> tuple[bool, str, dict]:
        from capsule_actors.calibration.fiber_offset import fit_fiber_offset

        rows = f8_array(msg.data, 7)
        cloud = f8_array(msg.data2, 3)
        fit = fit_fiber_offset(rows[:, 0:3], rows[:, 3:6], rows[:, 6], cloud)
        values = {"fiber_offset_m": _finite(fit.fiber_offset_m),
                  "mean_distance_m": _finite(fit.mean_distance_m),
                  "mean_distance_before_m": _finite(fit.mean_distance_before_m),
                  "residual_rms_m": _finite(fit.residual_rms_m), "n_points": fit.n_points,
                  "fiber_offset_std_m": _finite(fit.fiber_offset_std_m),
                  "pose_spread_m": _finite(fit.pose_spread_m)}
        return fit.ok, fit.reason, values
