"""Telemetry: CycleRecords and Events as msgpack on a ZeroMQ PUB socket (docs/protocol.md, Telemetry).

Publishing never blocks the loop: PUB drops at the high-water mark instead of waiting for a slow
subscriber, and every send is NOBLOCK (a refused send is counted in ``dropped``). Nor does it ever stop
the loop: a message that cannot be encoded or sent (a closed socket, a value msgpack refuses) is counted
in ``failed`` and logged, the first time with its traceback, and the robot goes on. Used only from the
control thread while the loop runs (ZeroMQ sockets are not thread-safe), then from the main thread.
"""
from __future__ import annotations

import logging
from typing import Callable, Optional

import numpy as np

from daemon.protocol import PROTOCOL_VERSION, TOPIC_CYCLE, TOPIC_EVENT, TOPIC_IMAGE, pack
from daemon.loop_values import CycleRecord, Event

FAILURE_LOG_EVERY = 1000  # after the first failure (logged with its traceback), one line per this many more

log = logging.getLogger("dnctl.telemetry")


def float_list(array) -> Optional[list]:
    """(N,) array -> list of Python floats (msgpack float64); None stays None."""
    return None if array is None else [float(v) for v in array]


def _ms(seconds: float) -> float:
    return seconds * 1e3


def cycle_message(record: CycleRecord) -> dict:
    state, output, timing = record.state, record.output, record.timing
    return {
        "v": PROTOCOL_VERSION, "type": "cycle", "index": record.index, "time": record.time,
        "mode": record.mode.value,
        "frame_number": None if record.percept is None else int(record.percept.frame_number),
        "position": None if state is None else float_list(state.position),
        "velocity": None if state is None else float_list(state.velocity),
        "joint_torque": None if state is None else float_list(state.torque),
        "torque": float_list(record.torque), "torque_on": record.torque_on,
        "loss_before": None if output is None else output.loss_before,
        "loss_after": None if output is None else output.loss_after,
        "initialiser": None if output is None else output.initialiser,
        "plan_ms": None if output is None else output.plan_ms,
        "chamfer": record.chamfer, "overruns": record.overruns,
        "timing": {"lateness": _ms(timing.lateness), "read": _ms(timing.read),
                   "perception": _ms(timing.perception), "plan": _ms(timing.plan),
                   "write": _ms(timing.write), "total": _ms(timing.total), "cpu": _ms(timing.cpu)},
    }


def _grey_bytes(mask) -> Optional[bytes]:
    """(S, S) {0, 1} mask -> 0/255 bytes; None stays None."""
    return None if mask is None else (np.asarray(mask, np.uint8) * np.uint8(255)).tobytes()


def image_message(record: CycleRecord) -> Optional[dict]:
    """None when the cycle has no image (FAULT)."""
    percept = record.percept
    if percept is None:
        return None
    predicted = None if record.output is None else record.output.predicted
    height, width = percept.binary.shape
    return {
        "v": PROTOCOL_VERSION, "type": "image", "index": record.index, "time": record.time,
        "height": int(height), "width": int(width),
        "current": _grey_bytes(percept.binary), "target": _grey_bytes(record.target),
        "predicted": None if predicted is None else
        np.clip(np.asarray(predicted, np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8).tobytes(),
    }


def event_message(event: Event, index: int, time: float) -> dict:
    return {"v": PROTOCOL_VERSION, "type": "event", "kind": event.kind, "index": index, "time": time,
            **event.fields()}


class TelemetryPublisher:
    """Sinks for the loop: ``cycle(record)`` every cycle (images every ``image_every``), ``event(event)``.

    socket: a bound zmq PUB socket (SNDHWM and LINGER set by whoever made it). ``position()`` gives the
    (cycle index, clock time) stamped on events.
    """

    def __init__(self, socket, image_every: int, position: Callable[[], tuple[int, float]]):
        import zmq

        self._socket = socket
        self._image_every = int(image_every)
        self._position = position
        self._flags = zmq.NOBLOCK
        self._again = zmq.Again
        self.sent = 0
        self.dropped = 0
        self.failed = 0

    def _send(self, topic: bytes, build: Callable[[], Optional[dict]]) -> None:
        """Build (None: nothing to send) and publish one message; building is inside the guard too."""
        try:
            message = build()
            if message is None:
                return
            self._socket.send_multipart((topic, pack(message)), flags=self._flags)
            self.sent += 1
        except self._again:
            self.dropped += 1
        except Exception:  # telemetry is for watching: it must never be what stops the robot
            self.failed += 1
            if self.failed == 1:
                log.exception("telemetry: cannot publish a %s message (counted in failed; control goes on)",
                              topic.decode())
            elif self.failed % FAILURE_LOG_EVERY == 0:
                log.error("telemetry: %d messages could not be published", self.failed)

    def cycle(self, record: CycleRecord) -> None:
        self._send(TOPIC_CYCLE, lambda: cycle_message(record))
        if record.index % self._image_every == 0:
            self._send(TOPIC_IMAGE, lambda: image_message(record))

    def event(self, event: Event) -> None:
        self._send(TOPIC_EVENT, lambda: event_message(event, *self._position()))
