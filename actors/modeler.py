"""Modeller actor: the capsule model from a V-scan, and its update with
intraocular points (paper Sec. IV Step 2, Sec. V).

Inputs
    ``fit_request_modeler`` (FitRequest) from the procedure; ``volume`` (Volume).
Outputs
    ``fit_result_modeler`` (FitResult).
Kinds
    ``pc_model``: the next ``params.volumes`` (default 1) Volumes whose ``seq``
    is the request id are stitched in depth
    (:func:`capsule_actors.imaging.stitching.stitch_in_depth`: deeper
    windows of a gel-filled eye) and calibrated as the imaging experiments do
    (:func:`capsule_actors.imaging.refraction.spatially_calibrate_vscan`: segmentation
    with the display's edge-bias correction when the Volume carries its scale,
    cornea fit, every chamber piece corrected (Snell + Fermat, lens material
    at its index), the capsule the deepest bowl) with the calibrated medium index
    (``params.medium_index``, ``params.cornea_index``), the pupil estimated from
    the iris (:func:`capsule_actors.imaging.capsule_model.estimate_pupil`) and the
    posterior capsule fitted with an ellipsoid under the pupil prior. Values:
    ``center_m``, ``radii_m``, ``rotation`` (9), ``residual_rms_m``, ``n_points``,
    ``pupil_center_m``, ``pupil_axis``, ``pupil_radius_m``, ``n_volumes``,
    ``capsule_truncated_fraction`` (also on a failure); ``data`` = the
    corrected PC cloud (rows of 3, float64) for the fibre-offset fit.
    ``model_update``: rows of 3 intraocular capsule points (OCT frame) ->
    :func:`capsule_actors.imaging.capsule_model.update_capsule_fit` on the kept fit.
State
    The last capsule fit (so an update reuses its points, weights and prior);
    pending V-scan requests.
Timing budget
    Segmentation + correction + fit of one V-scan: about a second of CPU; the
    virtual clock does not advance meanwhile.
Failure
    Any stage that fails on data answers ``ok=False`` naming the stage.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any

import numpy as np

from capsule_actors.imaging.stitching import stitch_in_depth
from capsule_actors.messages import Message, Volume
from capsule_actors.procedure.machine import FitRequest, FitResult, f8_array, f8_bytes

OUT = "fit_result_modeler"
MAX_PENDING = 16
MAX_VOLUMES = 8  # deeper volumes stitched for one pc_model fit
MIN_MEDIUM_INDEX = 1.0 + 1e-6


def _voxels(vol: Volume) -> np.ndarray:
    return np.frombuffer(vol.voxels, dtype=np.uint8).reshape(vol.shape)


def _ellipsoid_values(fit: Any) -> dict[str, Any]:
    e = fit.ellipsoid
    return {"center_m": e.center_m.tolist(), "radii_m": e.radii_m.tolist(),
            "rotation": e.rotation.ravel().tolist(), "residual_rms_m": float(fit.residual_rms_m),
            "n_points": int(fit.n_points)}


class Modeler:
    accepts = (FitRequest, Volume)

    def __init__(self) -> None:
        self.pending: dict[int, dict[str, Any]] = {}
        self.fit: Any = None

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        if isinstance(msg, Volume):
            if msg.seq not in self.pending:
                return ()
            job = self.pending[msg.seq]
            job["parts"].append(msg)
            if len(job["parts"]) < job["volumes"]:
                return ()
            del self.pending[msg.seq]
            ok, reason, values, cloud = self._pc_model(job["parts"], job["params"])
            return [(OUT, FitResult(stamp_ns=now_ns, request_id=msg.seq, kind="pc_model", ok=ok,
                                    reason=reason, values_json=json.dumps(values), columns=3,
                                    data=f8_bytes(cloud)))]
        assert isinstance(msg, FitRequest)
        if msg.kind == "pc_model":
            if len(self.pending) >= MAX_PENDING:
                return [(OUT, FitResult(stamp_ns=now_ns, request_id=msg.request_id,
                                        kind=msg.kind, ok=False, reason="too many pending"))]
            params = json.loads(msg.params_json)
            volumes = int(params.get("volumes", 1))
            if not 1 <= volumes <= MAX_VOLUMES:
                raise ValueError(f"modeler: volumes: expected 1..{MAX_VOLUMES}, got {volumes}")
            self.pending[msg.request_id] = {"params": params, "volumes": volumes, "parts": []}
            return ()
        if msg.kind != "model_update":
            raise ValueError(f"modeler: unknown fit kind {msg.kind!r}")
        ok, reason, values = self._update(f8_array(msg.data, 3), json.loads(msg.params_json))
        return [(OUT, FitResult(stamp_ns=now_ns, request_id=msg.request_id, kind=msg.kind, ok=ok,
                                reason=reason, values_json=json.dumps(values)))]

    def _pc_model(self, parts: list[Volume], params: dict[str, Any]
                  ) -> tuple[bool, str, dict[str, Any], np.ndarray]:
        from capsule_actors.imaging.capsule_model import (
            CapsulePrior,
            estimate_pupil,
            fit_capsule_ellipsoid,
        )
        from capsule_actors.imaging.oct_display import DisplayScale
        from capsule_actors.imaging.refraction import (
            medium_depth_m,
            spatially_calibrate_vscan,
        )

        empty = np.zeros((0, 3))
        voxels, why = stitch_in_depth([_voxels(v) for v in parts],
                                      [v.voxel_size_m for v in parts], [v.origin_m for v in parts])
        if voxels is None:
            return False, f"stitching: {why}", {}, empty
        first = parts[0]
        display = None
        if None not in (first.display_min_db, first.display_max_db, first.axial_resolution_m):
            display = DisplayScale(first.display_min_db, first.display_max_db,
                                   first.axial_resolution_m)
        # A calibration of air can land a hair under 1 (0.9995 measured); no
        # medium is below vacuum, and the correction needs n > 1 strictly.
        n_medium = max(float(params["medium_index"]), MIN_MEDIUM_INDEX)
        cal = spatially_calibrate_vscan(voxels, first.voxel_size_m, first.origin_m,
                                        float(params["cornea_index"]), n_medium,
                                        display=display)
        trunc = {"n_volumes": len(parts),
                 "capsule_truncated_fraction": float(cal.capsule_truncated_fraction)}
        if not cal.ok:
            return False, cal.reason, trunc, empty
        pc_pts = cal.capsule_points_m
        iris_pts = cal.iris_points_m
        pupil = estimate_pupil(iris_pts, pc_pts) if iris_pts.shape[0] and pc_pts.shape[0] \
            else None
        pupil_source = "iris margin"
        if pupil is None or not pupil.ok:
            return False, f"pupil: {pupil.reason if pupil else 'no iris points'}", trunc, empty
        fit = fit_capsule_ellipsoid(pc_pts, pupil.center_m, pupil.axis, CapsulePrior())
        if not fit.ok:
            return False, f"capsule fit: {fit.reason}", trunc, empty
        self.fit = fit
        values = _ellipsoid_values(fit)
        values.update(trunc)
        depth = medium_depth_m(cal.cornea, pc_pts) if cal.cornea is not None \
            and cal.cornea.ok else float("nan")
        if np.isfinite(depth):  # the fibre offset's uncertainty from the index's
            values["medium_depth_m"] = depth
        values.update({"pupil_center_m": pupil.center_m.tolist(),
                       "pupil_axis": pupil.axis.tolist(),
                       "pupil_radius_m": float(pupil.radius_m), "pupil_source": pupil_source,
                       "n_iris_points": int(iris_pts.shape[0])})
        return True, "", values, pc_pts

    def _update(self, points: np.ndarray, params: dict[str, Any]
                ) -> tuple[bool, str, dict[str, Any]]:
        from capsule_actors.imaging.capsule_model import update_capsule_fit

        if self.fit is None:
            return False, "no capsule fit to update", {}
        fit = update_capsule_fit(self.fit, points, float(params.get("intraocular_weight", 1.0)))
        if not fit.ok:
            return False, f"capsule refit: {fit.reason}", {}
        self.fit = fit
        return True, "", _ellipsoid_values(fit)
