"""Acquisition actor: validates A-scan blocks and drives the optical switch.

Inputs
    ``ascan_raw`` (AScanBlock) from the intraocular OCT driver, latest-value;
    ``switch_state`` (SwitchState) echoes from the switch driver;
    ``switch_request`` (SwitchRequest) from the procedure.
Outputs
    ``ascan`` (AScanBlock): only blocks that are well formed (finite samples,
    positive spacing, increasing seq) *and* taken while the switch echoed
    channel 1 (the intraocular head); ``switch_command`` (SwitchCommand).
State
    Requested and echoed channel, last accepted seq, rejection counter.
Timing budget
    One ``np.frombuffer`` + ``isfinite`` over 1024 samples per block (~10 µs)
    at 20 Hz.
Failure
    A malformed block is dropped (never forwarded): the tracker sees nothing
    and the supervisor's stale-A-scan deadline holds or retracts the tool.
    The switch echo deadline is the supervisor's (it sees both topics).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from capsule_actors.messages import AScanBlock, Message, SwitchCommand, SwitchState, f32_array
from capsule_actors.procedure.machine import SwitchRequest

INTRAOCULAR = 1
TRANSPUPILLARY = 2
MAX_SAMPLES = 1 << 16  # 64 Ki samples: 16x the largest A-scan we configure


def valid_block(block: AScanBlock, last_seq: int) -> str:
    """"" when ``block`` may be tracked, else why not (pure)."""
    if block.seq <= last_seq:
        return f"seq {block.seq} not after {last_seq}"
    if not (np.isfinite(block.sample_spacing_m) and block.sample_spacing_m > 0):
        return f"sample_spacing_m {block.sample_spacing_m!r}"
    if len(block.samples) % 4 or not 0 < len(block.samples) // 4 <= MAX_SAMPLES:
        return f"{len(block.samples)} bytes is not 1..{MAX_SAMPLES} float32 samples"
    if not np.all(np.isfinite(f32_array(block.samples))):
        return "non-finite samples"
    return ""


class Acquisition:
    accepts = (AScanBlock, SwitchState, SwitchRequest)

    def __init__(self, initial_channel: int = INTRAOCULAR) -> None:
        self.requested = initial_channel
        self.echoed: int | None = None
        self.last_seq = -1
        self.rejected = 0
        self.last_reason = ""

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        if isinstance(msg, SwitchState):
            self.echoed = msg.channel
            return ()
        if isinstance(msg, SwitchRequest):
            if msg.channel not in (INTRAOCULAR, TRANSPUPILLARY):
                raise ValueError(f"switch_request: channel {msg.channel} is not 1 or 2")
            self.requested = msg.channel
            return [("switch_command", SwitchCommand(stamp_ns=now_ns, channel=msg.channel))]
        assert isinstance(msg, AScanBlock)
        if self.echoed != INTRAOCULAR or self.requested != INTRAOCULAR:
            return ()  # the engine is reading the other head (or we do not know yet)
        reason = valid_block(msg, self.last_seq)
        if reason:
            self.rejected += 1
            self.last_reason = reason
            return ()
        self.last_seq = msg.seq
        return [("ascan", msg)]
