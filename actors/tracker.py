"""Tracker actor: the paper's window-search edge tracker on each A-scan.

Inputs
    ``ascan`` (AScanBlock, validated by acquisition); ``sensor_config``
    (SensorConfig) from the procedure: refractive index, fibre offset,
    optional re-centring of the search window.
Outputs
    ``distance`` (Distance): physical distance ``optical / n + fiber_offset_m``,
    i.e. from the fibre end before the fibre-offset calibration and from the
    metal tooltip after it; ``found`` False when the window search kept its
    previous value; ``stamp_ns`` is the A-scan's acquisition time. On a find
    also ``capsule_distance_m`` / ``lens_led``: the last layer of the
    structure found (:func:`capsule_actors.sensing.layers.layer_edges`; the capsule
    behind residual lens, the lens walked at ``media.LENS_INDEX``), the
    surface the V-scan segmentation takes as the capsule.
State
    :class:`capsule_actors.sensing.tracker.TrackerState`, the tracker config.
Timing budget
    One zero-phase filter + derivative over 1024 samples (~0.2 ms) per A-scan
    at 20 Hz, a second one for the layers on a find.
Failure
    A handler exception is a bug; supervision restarts the actor (fresh
    state, wide window) with backoff, and the stale-A-scan interlock covers
    the gap.
"""

from __future__ import annotations

from collections.abc import Iterable

from capsule_actors.messages import AScanBlock, Distance, Message, f32_array
from capsule_actors.procedure.machine import SensorConfig
from capsule_actors.sensing.layers import layer_edges
from capsule_actors.sensing.tracker import TrackerConfig, TrackerState, filtered, track


class Tracker:
    accepts = (AScanBlock, SensorConfig)

    def __init__(self, initial_distance_m: float = 2.0e-3, gain: float = 4.0) -> None:
        self.config = TrackerConfig(gain=gain)
        self.fiber_offset_m = 0.0
        self.state = self._acquire(initial_distance_m)

    def _acquire(self, distance_m: float, window_m: float = 0.0) -> TrackerState:
        # Default: the widest window; the first A-scans search for the tissue.
        n = self.config.refractive_index
        half = self.config.max_window_half_width_m if window_m <= 0 else window_m * n
        return TrackerState(max(distance_m, 0.0) * n, half)

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        if isinstance(msg, SensorConfig):
            # The window lives on the A-scan's optical axis: a new index changes
            # the reported distance, not where the tissue is in the A-scan.
            self.config = self.config.with_refractive_index(msg.refractive_index)
            self.fiber_offset_m = msg.fiber_offset_m
            if msg.expected_distance_m > 0:
                self.state = self._acquire(msg.expected_distance_m - self.fiber_offset_m,
                                           msg.window_m)
            return ()
        assert isinstance(msg, AScanBlock)
        samples = f32_array(msg.samples)
        # One low-pass for the edge search and the layers (the same filter of the same samples).
        lp = filtered(samples, msg.sample_spacing_m, self.config)
        self.state, res = track(self.state, samples, msg.sample_spacing_m, self.config, lp)
        capsule, led = None, False
        if res.found:
            # The layers of the structure found, as the planner's mapping and the
            # V-scan segmentation read them: behind residual lens material the
            # capsule is its last layer, the lens walked at its index.
            layers = layer_edges(samples, msg.sample_spacing_m, res.optical_distance_m,
                                 self.config, lp)
            if layers is not None:
                led = bool(layers.lens_led)
                capsule = layers.capsule_distance_m(
                    res.optical_distance_m, self.config.refractive_index) + self.fiber_offset_m
        return [("distance", Distance(stamp_ns=msg.stamp_ns, seq=msg.seq,
                                      distance_m=res.distance_m + self.fiber_offset_m,
                                      found=res.found, window_m=self.state.window_half_width_m,
                                      capsule_distance_m=capsule, lens_led=led))]
