"""experiments.spatial_calibration images deeper while the capsule runs out of the window."""

from __future__ import annotations

import numpy as np
import pytest

from capsule_actors.imaging.refraction import SpatialCalibration
from capsule_actors.lab import experiments


def _cal(ok: bool, truncated: float, tag: float) -> SpatialCalibration:
    pts = np.full((1, 3), tag)
    return SpatialCalibration(ok, "" if ok else "no capsule", None, pts, pts, np.zeros((0, 3)),
                              truncated)


@pytest.mark.parametrize(("script", "n_extra_expected"), [
    # the capsule found with one extra volume runs out of it: one more, then clean
    ([(False, 0.0), (True, 0.95), (True, 0.0)], 2),
    # clean at once: no deeper volume
    ([(True, 0.01)], 0),
    # still truncated at the deepest allowed: the last ok result is used
    ([(True, 0.9), (True, 0.8), (False, 0.0), (True, 0.7)], 3),
])
def test_deeper_volumes_while_truncated(monkeypatch: pytest.MonkeyPatch, script,
                                        n_extra_expected: int) -> None:
    calls: list[int] = []

    def fake_stitched(world, setup, n_extra, rng):
        calls.append(n_extra)
        return np.zeros((2, 2, 2), dtype=np.uint8), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), None

    results = iter(script)

    def fake_calibrate(*args, **kwargs):
        ok, trunc = next(results)
        return _cal(ok, trunc, float(len(calls)))

    monkeypatch.setattr(experiments, "_stitched_vscan", fake_stitched)
    monkeypatch.setattr(experiments, "spatially_calibrate_vscan", fake_calibrate)
    monkeypatch.setattr(experiments, "estimate_pupil", lambda *a: None)

    class _Truth:
        def errors(self, pts):
            from capsule_actors.lab.localization import localization_errors
            return localization_errors(pts, truth_points_m=pts)

    class _Setup:
        cornea_index = 1.45

    out = experiments.spatial_calibration(None, _Setup(), 1.0, _Truth(),
                                          np.random.default_rng(0))
    assert calls == list(range(len(script)))
    assert out["n_extra_volumes"] == n_extra_expected
    assert out["pc_points_m"][0, 0] == n_extra_expected + 1  # the kept attempt's points
