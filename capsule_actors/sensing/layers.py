"""The layers of the structure an A-scan found: the capsule behind residual lens.

Where residual lens material lines the bag, the tracker follows the lens
front; the capsule is the last layer of the same structure. The tracker
actor reports it per A-scan (``Distance.capsule_distance_m``), the lab's
mapping study uses the same rule, and so does the V-scan segmentation
("last layer of a structure").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from capsule_actors.media import LENS_INDEX
from capsule_actors.sensing import ascan
from capsule_actors.sensing.tracker import TrackerConfig

# Layers of one structure along an A-scan (residual lens material lining the
# capsule): samples of the low-passed signal below the tracker's threshold
# for fewer than _BRIDGE_SAMPLES do not end it (speckle dips); it is at most
# _MAX_STRUCTURE_M long (optical). A thin bright layer at its end (the
# posterior capsule behind the lens) is looked for in its last _TAIL_M and
# counts when its peak exceeds _TAIL_RATIO x the median and the maximum of
# the structure's first _TAIL_M (an opaque layer, the phantom's capsule, is
# brightest at its front and decays). Measured on the pig A-scans: lens
# ~30-45, capsule peak ~100-250, noise floor 1 (so 2x leaves room for the
# lens speckle after the 40 um low-pass). Same rule as the V-scan
# segmentation's "last layer of a structure".
_BRIDGE_SAMPLES = 3
_MAX_STRUCTURE_M = 2.0e-3
_TAIL_M = 75e-6
_TAIL_RATIO = 2.0


def capsule_resolved(found: ArrayLike, lens_led: ArrayLike) -> NDArray[np.bool_]:
    """Which finds are capsule distances, given which were led by lens material.

    When most finds show lens material in front of the capsule, the lens lines
    the bag, so a find without it is a lens front whose capsule was not
    resolved (a long oblique path through the layer): not a capsule distance.
    Otherwise (no residual lens, or only a few fragments) every find is one.
    """
    f = np.asarray(found, dtype=bool)
    led = f & np.asarray(lens_led, dtype=bool)
    return led if 2 * int(led.sum()) > int(f.sum()) else f.copy()


@dataclass(frozen=True)
class LayerEdges:
    """Edges of the structure an A-scan found (optical distances from the fibre face, m).

    ``front_m`` its first rising edge (what the tracker follows); ``last_m``
    the rising edge of its last layer (the capsule behind lens material;
    equal to ``front_m`` when the structure has one layer); ``lens_led``
    whether a weaker layer leads into it.
    """

    front_m: float
    last_m: float
    lens_led: bool

    def capsule_distance_m(self, hint_optical_m: float, medium_index: float) -> float:
        """Physical distance to the capsule for the tracker find at ``hint_optical_m``:
        the medium walked at ``medium_index``, a leading lens layer at
        :data:`~capsule_actors.media.LENS_INDEX`."""
        d = hint_optical_m / medium_index
        if self.lens_led:
            d += max(self.last_m - hint_optical_m, 0.0) / LENS_INDEX
        return d


def layer_edges(samples: ArrayLike, sample_spacing_m: float, optical_hint_m: float,
                config: TrackerConfig,
                low_passed: NDArray[np.float64] | None = None) -> LayerEdges | None:
    """The structure at ``optical_hint_m`` (a tracker find) and its front and last layer.

    The structure is the run of the low-passed A-scan above the tracker's
    threshold that contains (or starts just after) the hint. ``None`` when
    there is none. ``low_passed``: the tracker's filtered A-scan
    (:func:`capsule_actors.sensing.tracker.filtered`) when the caller has it.
    """
    raw = ascan.as_ascan(samples)
    dz = float(sample_spacing_m)
    lp = (ascan.low_pass(raw, dz, config.cutoff_length_m, config.filter_order)
          if low_passed is None else low_passed)
    if lp.shape != raw.shape:
        raise ValueError(f"low_passed: expected shape {raw.shape}, got {lp.shape}")
    thr = ascan.noise_floor(raw, config.tail_fraction) * config.gain
    above = lp > thr
    n = raw.size
    k = int(np.clip(round(optical_hint_m / dz), 0, n - 1))
    if not above[k]:
        nxt = np.flatnonzero(above[k:k + _BRIDGE_SAMPLES + 4])
        if nxt.size == 0:
            return None
        k += int(nxt[0])
    lo = k
    while lo > 0:  # back to the structure's front (across short dips)
        prev = above[max(0, lo - 1 - _BRIDGE_SAMPLES):lo]
        if not prev.any():
            break
        lo = max(0, lo - 1 - _BRIDGE_SAMPLES) + int(np.flatnonzero(prev)[0])
    cap = lo + round(_MAX_STRUCTURE_M / dz)
    hi = k
    while hi < min(n - 1, cap):
        ahead = above[hi + 1:hi + 2 + _BRIDGE_SAMPLES]
        if not ahead.any():
            break
        hi = hi + 1 + int(np.flatnonzero(ahead)[-1])
    g = ascan.slope(lp, dz)
    e = max(1, round(config.edge_half_width_m / dz))

    def edge_before(i: int) -> float:
        a, b = max(0, i - e), min(n, i + 1)
        j = a + int(np.argmax(g[a:b]))
        if not 0 < j < n - 1:
            return j * dz
        den = g[j - 1] - 2.0 * g[j] + g[j + 1]
        off = float(np.clip(0.5 * (g[j - 1] - g[j + 1]) / den, -0.5, 0.5)) if den < 0 else 0.0
        return (j + off) * dz

    front = edge_before(min(n - 1, lo + e // 2))
    t = max(2, round(_TAIL_M / dz))
    if hi - lo + 1 < 2 * t:
        return LayerEdges(front, front, False)
    head = lp[lo:lo + t]
    tail_peak = lo + (hi - t + 1 - lo) + int(np.argmax(lp[hi - t + 1:hi + 1]))
    if lp[tail_peak] > _TAIL_RATIO * float(np.median(head)) and lp[tail_peak] > float(head.max()):
        return LayerEdges(front, edge_before(tail_peak), True)
    return LayerEdges(front, front, False)
