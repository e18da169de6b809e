"""The live view's load for ``bench runtime``: the real publisher, a real client.

Each message the chain's last actor publishes (1 kHz) is converted as a joint
state is in a run (forward kinematics, the transform chain, the tool scene,
the joints as JSON: ten times the run's 100 Hz of joint states) by the
:class:`~capsule_actors.commands._foxglove.Converter`, published by the
:class:`~capsule_actors.commands._foxglove.LivePublisher` on 127.0.0.1, and
received by a WebSocket client (``foxglove.sdk.v1``) subscribed to
every channel, in a thread of this process as a viewer on the same machine
would be.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np

from capsule_actors.messages import JointState, Message

BENCH_TOPIC = "h5"  # the chain's last hop (runtime/bench.py)
# foxglove-sdk 0.30 serves this subprotocol (it refuses the older foxglove.websocket.v1).
SUBPROTOCOL = "foxglove.sdk.v1"
CLIENT_TIMEOUT_S = 10.0


class _HopAsJointState:
    """Each hop message converted as a joint state would be (a real workload)."""

    def __init__(self) -> None:
        from capsule_actors.commands._foxglove import Calibration, Converter

        self.inner = Converter(Calibration(oct_from_base=np.eye(4), fiber_offset_m=-3e-4))

    def convert(self, topic: str, log_time_ns: int, msg: Message) -> list[Any]:
        seq = int(getattr(msg, "seq", 0))
        js = JointState(stamp_ns=log_time_ns, theta1_rad=-0.8 + 1e-4 * math.sin(seq),
                        theta2_rad=0.1, d3_m=0.01, theta4_rad=0.0)
        return self.inner.convert("joint_state", log_time_ns, js)


class _Client:
    """Subscribes to every advertised channel and counts the data frames."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.frames = 0
        self.stop = threading.Event()
        self.connected = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="bench-ws-client", daemon=True)

    def _run(self) -> None:
        from websockets.exceptions import ConnectionClosedOK
        from websockets.sync.client import connect

        try:
            with connect(f"ws://127.0.0.1:{self.port}", subprotocols=[SUBPROTOCOL],
                         max_size=None, open_timeout=CLIENT_TIMEOUT_S) as ws:
                self.connected.set()
                next_id = 1
                while not self.stop.is_set():
                    try:
                        frame = ws.recv(timeout=0.1)
                    except TimeoutError:
                        continue
                    if isinstance(frame, bytes):
                        self.frames += 1
                        continue
                    op = json.loads(frame)
                    if op.get("op") == "advertise":
                        subs = [{"id": next_id + i, "channelId": c["id"]}
                                for i, c in enumerate(op["channels"])]
                        next_id += len(subs)
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        except ConnectionClosedOK:  # the server stopped at the end of the run
            pass
        except Exception as exc:  # reported in the bench's figures
            self.error = exc
        finally:
            self.connected.set()


class LiveLoad:
    """A factory of live taps for :func:`capsule_actors.runtime.bench.run_runtime_bench`;
    keeps the totals over every run it served."""

    def __init__(self) -> None:
        self.published = 0
        self.dropped = 0
        self.client_frames = 0
        self.errors: list[str] = []

    @contextlib.contextmanager
    def __call__(self) -> Iterator[Any]:
        from capsule_actors.commands._foxglove import LivePublisher

        live = LivePublisher(_HopAsJointState(), "127.0.0.1", 0, name="capsule-actors bench",
                             topics=(BENCH_TOPIC,))
        live.start()
        client = _Client(live.port)
        client.thread.start()
        client.connected.wait(CLIENT_TIMEOUT_S)
        try:
            yield live.offer
        finally:
            live.stop()
            client.stop.set()
            client.thread.join(CLIENT_TIMEOUT_S)
            self.published += live.published
            self.dropped += live.dropped
            self.client_frames += client.frames
            for err in (live.error, client.error):
                if err is not None:
                    self.errors.append(repr(err))
