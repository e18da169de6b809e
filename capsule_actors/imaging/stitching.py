"""Deeper V-scans for a capsule out of the window: when to image deeper, and the stitch in depth.

The posterior capsule of a gel-filled eye lies deeper (optically) than one
9.4 mm window reaches with the cornea in view; the Z actuator then moves the
window down and the volumes are stitched. The procedure's modelling step and
the lab's imaging study follow the same rule and use the same stitcher.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

# At most this many volumes beyond the first.
MAX_EXTRA_VOLUMES = 3
# A posterior capsule whose A-scans run out of the window in more than this
# share of its columns may be another surface (lens material whose capsule
# lies deeper: the pig in gel, docs/imaging.md): one volume deeper is taken.
# A few columns may touch the window's end by speckle.
MAX_TRUNCATED_FRACTION = 0.05


def keeps_attempt(best_ok: bool | None, attempt_ok: bool) -> bool:
    """Whether a deeper attempt replaces the best so far (``None``: none yet): a
    success always, a failure only over a failure; a failed deeper attempt keeps
    the last good fit."""
    return attempt_ok or best_ok is None or not best_ok


def capsule_in_window(truncated_fraction: float) -> bool:
    """Whether a successful fit is final: its capsule stays in the window."""
    return truncated_fraction <= MAX_TRUNCATED_FRACTION


def stitch_in_depth(voxels: Sequence[NDArray[np.uint8]], voxel_size_m: Sequence[Sequence[float]],
                    origin_m: Sequence[Sequence[float]]) -> tuple[NDArray[np.uint8] | None, str]:
    """The volumes stacked in depth on the first's grid and origin, or (None, reason).

    Volume ``k`` is ``voxels[k]`` (nx, ny, nz) with its ``voxel_size_m[k]`` and
    ``origin_m[k]`` (3,). Each deeper volume contributes the voxels below what
    the stack already covers; its offset is rounded to whole axial voxels (the
    Z actuator's 1 um steps leave at most half a voxel of misregistration).
    """
    if not len(voxels) == len(voxel_size_m) == len(origin_m) >= 1:
        raise ValueError(f"voxels, voxel_size_m, origin_m: expected equal lengths >= 1, got "
                         f"{len(voxels)}, {len(voxel_size_m)}, {len(origin_m)}")
    first = voxels[0]
    dz = float(voxel_size_m[0][2])
    stack = [first]
    n_z = first.shape[2]
    for vol, size, origin in zip(voxels[1:], voxel_size_m[1:], origin_m[1:], strict=True):
        if vol.shape[:2] != first.shape[:2] or tuple(size) != tuple(voxel_size_m[0]) \
                or tuple(origin[:2]) != tuple(origin_m[0][:2]):
            return None, "the volumes have different lateral grids"
        start = round((origin_m[0][2] + n_z * dz - origin[2]) / dz)
        if not 0 <= start <= vol.shape[2]:
            return None, f"a deeper volume does not overlap the stack (offset {start} voxels)"
        stack.append(vol[:, :, start:])
        n_z += stack[-1].shape[2]
    return (np.concatenate(stack, axis=2) if len(stack) > 1 else stack[0]), ""
