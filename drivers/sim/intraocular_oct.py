"""Simulated intraocular OCT fibre probe (IntraocularOCTDriver).

The engine averages ``lines_averaged`` lines at ``line_rate_hz`` into one
A-scan block (paper: 100 lines -> ~20 Hz). Blocks tile time from the world's
start; block ``k`` covers ``[k P, (k+1) P)`` with ``P = lines / rate`` and is
delivered at its end. Each block is synthesised by the optics forward model
(:func:`capsule_actors.drivers.sim.ascan_model.synthesize_ascan`) along the true fibre
axis at the block's mid-time (the noise-free profile is averaged over
sub-times when the surface moves during the block: motion blur). Fibre face =
true tooltip + ``fiber_offset_m`` along the tool axis (paper Eq. 4), mapped to
the OCT frame with the *true* kinematics and base pose, looking into the eye
displaced by tissue motion.

A block is only produced while the optical switch sits on channel 1 for the
whole block (none during switching or while the transpupillary OCT has the
engine). A reader that falls behind finds at most :data:`BUFFER_BLOCKS`
blocks waiting (older ones are dropped and counted). ``read_ascan`` raises
:class:`DeviceTimeout` when no block arrives within :data:`READ_TIMEOUT_S`.

Faults: ``ascan_dropout``, ``ascan_garbage``, ``ascan_nan``,
``ascan_saturation``, ``second_tissue``, ``latency_spike``,
``serial_disconnect``. Fault randomness comes from the
``faults.intraocular_oct`` stream.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import anyio
import numpy as np
from capsule_actors.drivers.sim.ascan_model import (
    AScanConfig,
    AScanSynthesis,
    mean_ascan_profile,
    speckle_average,
    synthesize_ascan,
)
from capsule_actors.drivers.sim.eye import EyeModel
from capsule_actors.drivers.sim.faults import FaultSpec
from capsule_actors.drivers.sim.optics import FWHM_PER_SIGMA, layer_profile, rolloff_factor
from capsule_actors.drivers.sim.truth import AScanTruth
from numpy.typing import NDArray

from capsule_actors.errors import DeviceTimeout
from capsule_actors.messages import AScanBlock, f32_bytes

if TYPE_CHECKING:
    from capsule_actors.drivers.sim.world import SimWorld

DEVICE = "intraocular_oct"
CHANNEL = 1
BUFFER_BLOCKS = 8  # engine-side FIFO: 8 blocks = 0.4 s at 20 Hz
READ_TIMEOUT_S = 1.0  # 20 block periods without data: the link is considered dead
MAX_BLOCKS_PER_READ = 100_000  # skipped blocks per read, far beyond any timeout
BLUR_STEP_M = 4e-6  # optical path change per blur sub-sample (~half a 9.4 um sample)
MAX_BLUR_SAMPLES = 12  # 4 um x 12 ~ 50 um per block; faster motion is blurred coarser


class SimIntraocularOCT:
    """IntraocularOCTDriver over :class:`SimWorld`; create it through the world."""

    name = "sim_intraocular_oct"
    # Wall clock only (a bench dry run and `run --realtime` set it): synthesise each
    # block in a worker thread. Inline, one block holds the event loop for 15 ms,
    # 30-80 ms on a loaded 2-core machine (measured), which can starve the 100 Hz joint
    # polls past the supervisor's 100 ms deadline. Never on the virtual clock. What the
    # thread shares with the robot and switch drivers (arm model, pose and switch
    # history, tissue motion) is guarded by SimWorld.lock.
    offload_synthesis = False

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        self.config = AScanConfig.from_scenario(world.scenario)
        self._rng = world.scenario.rng(DEVICE)
        self._fault_rng = world.scenario.rng("faults." + DEVICE)
        cfg = world.scenario.intraocular_oct
        self._period_ns = round(cfg.block_period_s * 1e9)
        self._next_block = 0
        self._seq = 0
        self._open = False
        self.dropped_blocks = 0  # lost to a slow reader (buffer overflow)
        self.missing_blocks = 0  # not produced: switch, dropout
        self.last_mean_intensity: NDArray[np.float64] | None = None  # truth, for tests

    async def open(self) -> None:
        self._world.check_link(DEVICE)
        self._open = True

    async def close(self) -> None:
        self._open = False

    def _block_span(self, k: int) -> tuple[int, int]:
        t0 = self._world.start_ns + k * self._period_ns
        return t0, t0 + self._period_ns

    async def read_ascan(self) -> AScanBlock:
        """Wait for the next averaged A-scan block."""
        assert self._open, "SimIntraocularOCT: open() first"
        w = self._world
        await w.fault_gate(DEVICE)
        now = int(w.now_ns())
        deadline_ns = now + round(READ_TIMEOUT_S * 1e9)
        latest_done = (now - w.start_ns) // self._period_ns - 1
        oldest_kept = latest_done - BUFFER_BLOCKS + 1
        if self._next_block < oldest_kept:
            self.dropped_blocks += oldest_kept - self._next_block
            self._next_block = oldest_kept
        for _ in range(MAX_BLOCKS_PER_READ):
            k = self._next_block
            t0, t1 = self._block_span(k)
            if t1 > deadline_ns:
                await w.sleep_until_ns(deadline_ns)
                raise DeviceTimeout(f"sim intraocular OCT: no A-scan within {READ_TIMEOUT_S:g} s")
            await w.sleep_until_ns(t1)
            self._next_block = k + 1
            w.check_link(DEVICE)
            block = (await anyio.to_thread.run_sync(self._produce, t0, t1)
                     if self.offload_synthesis else self._produce(t0, t1))
            if block is not None:
                return block
            self.missing_blocks += 1
        raise AssertionError("unreachable: the deadline bounds the loop")

    def _produce(self, t0_ns: int, t1_ns: int) -> AScanBlock | None:
        """The block acquired over ``[t0_ns, t1_ns)``, or None if none was produced."""
        w = self._world
        if w.channel_over(t0_ns, t1_ns) != CHANNEL:
            return None
        t0_s, t1_s = w.t_s(t0_ns), w.t_s(t1_ns)
        faults = w.schedule.overlapping(DEVICE, t0_s, t1_s)
        if any(f.kind == "ascan_dropout" for f in faults):
            return None
        t_mid = 0.5 * (t0_s + t1_s)
        origin, direction = w.true_fiber_ray(t_mid)
        eye = w.eye_at(t_mid)
        synth = synthesize_ascan(eye, origin, direction, self.config, self._rng)
        mean = self._mean_over_block(t0_s, t1_s, synth.mean_intensity)
        for f in faults:
            if f.kind == "second_tissue" and math.isfinite(synth.true_optical_distance_m):
                mean = mean + self._second_tissue(f, synth.mean_intensity,
                                                  synth.true_optical_distance_m, eye)
        # Redraw speckle and noise only when motion blur or a fault changed the mean.
        samples = synth.samples if mean is synth.mean_intensity else speckle_average(
            mean, self.config, self._rng)
        self.last_mean_intensity = mean
        samples = self._corrupt(samples, faults)
        seq = self._seq
        self._seq += 1
        w.ascan_truth.append(_truth(seq, t1_ns, t_mid, origin, direction, synth, faults))
        return AScanBlock(stamp_ns=t1_ns, seq=seq, sample_spacing_m=self.config.sample_spacing_m,
                          lines_averaged=self.config.lines_averaged, samples=f32_bytes(samples))

    def _mean_over_block(self, t0_s: float, t1_s: float,
                         mean_mid: NDArray[np.float64]) -> NDArray[np.float64]:
        """Mean intensity averaged over the block's lines (motion blur).

        The block averages ``lines_averaged`` lines over ``[t0_s, t1_s)``. When
        the surface the fibre sees moves by more than :data:`BLUR_STEP_M` of
        optical path in that time (d3 insertion, a sweep, tissue motion), the
        mean profile is averaged over up to :data:`MAX_BLUR_SAMPLES` sub-times;
        otherwise the mid-time profile stands for the whole block.
        """
        w = self._world
        _d0, opt0, kind0 = w.true_surface(t0_s)
        _d1, opt1, kind1 = w.true_surface(t1_s)
        if kind0 != kind1:
            n_sub = MAX_BLUR_SAMPLES
        elif kind0 == "none" or abs(opt1 - opt0) <= BLUR_STEP_M:
            return mean_mid
        else:
            n_sub = min(MAX_BLUR_SAMPLES, math.ceil(abs(opt1 - opt0) / BLUR_STEP_M) + 1)
        total = np.zeros_like(mean_mid)
        for i in range(n_sub):
            t = t0_s + (i + 0.5) / n_sub * (t1_s - t0_s)
            origin, direction = w.true_fiber_ray(t)
            eye = w.eye_at(t)
            trace = eye.trace(origin[None], direction[None], max_events=self.config.max_events)
            total += mean_ascan_profile(eye, trace, self.config)
        return total / n_sub

    def _second_tissue(self, fault: FaultSpec, mean: NDArray[np.float64],
                       optical_distance_m: float, eye: EyeModel) -> NDArray[np.float64]:
        """Mean intensity of a second scattering membrane ``offset_m`` from the capsule."""
        cfg = self.config
        n_medium = eye.medium_index
        edge_m = optical_distance_m + float(fault.get("offset_m")) * n_medium
        z = np.arange(cfg.n_samples, dtype=np.float64) * cfg.sample_spacing_m
        tissue = eye.tissue
        sigma = cfg.axial_resolution_m / FWHM_PER_SIGMA
        profile = layer_profile(z, np.float64(max(edge_m, 0.0)), np.float64(sigma),
                                np.float64(tissue.capsule_decay_length_m),
                                np.float64(tissue.capsule_thickness_m))
        peak = float(np.max(mean)) if mean.size else 0.0
        # Scale so the membrane's peak is `reflectivity` times the capsule's peak.
        shape = profile * rolloff_factor(z, cfg.rolloff_m)
        top = float(np.max(shape))
        return np.zeros_like(mean) if top <= 0 else shape * (float(fault.get("reflectivity"))
                                                             * peak / top)

    def _corrupt(self, samples: NDArray[np.float32],
                 faults: tuple[FaultSpec, ...]) -> NDArray[np.float32]:
        """Apply the post-detection faults (saturation, garbage, NaN), in that order."""
        out = samples.astype(np.float32, copy=True)
        rng = self._fault_rng
        for f in faults:
            if f.kind == "ascan_saturation":
                ceiling = np.float32(np.max(samples))
                out = np.minimum(out * np.float32(f.get("gain")), ceiling)
        for f in faults:
            if f.kind == "ascan_garbage":
                mask = rng.random(out.shape) < float(f.get("fraction"))
                hi = float(np.nanmax(samples)) if np.any(np.isfinite(samples)) else 1.0
                out = np.where(mask, rng.uniform(0.0, hi, out.shape).astype(np.float32), out)
        for f in faults:
            if f.kind == "ascan_nan":
                mask = rng.random(out.shape) < float(f.get("fraction"))
                out = np.where(mask, np.float32(np.nan), out)
        return out


def _truth(seq: int, stamp_ns: int, t_mid: float, origin: NDArray[np.float64],
           direction: NDArray[np.float64], synth: AScanSynthesis,
           faults: tuple[FaultSpec, ...]) -> AScanTruth:
    return AScanTruth(seq=seq, stamp_ns=stamp_ns, t_mid_s=t_mid, fiber_origin_m=origin,
                      fiber_direction=direction, true_distance_m=synth.true_distance_m,
                      true_optical_distance_m=synth.true_optical_distance_m,
                      surface_kind=synth.surface_kind, faults=tuple(f.kind for f in faults))
