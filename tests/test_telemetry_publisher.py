"""TelemetryPublisher never stops the loop: a full queue is a drop, any other failure is counted and logged."""
import logging

import msgpack
import zmq

from daemon.loop_values import ModeChanged
from daemon.telemetry import TOPIC_EVENT, TelemetryPublisher


def publisher_on(socket) -> TelemetryPublisher:
    return TelemetryPublisher(socket, image_every=1, position=lambda: (7, 0.25))


def test_an_event_goes_out_as_the_protocol_message():
    context = zmq.Context.instance()
    pub, sub = context.socket(zmq.PUB), context.socket(zmq.SUB)
    try:
        pub.bind("inproc://telemetry-test")
        sub.connect("inproc://telemetry-test")
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        publisher = publisher_on(pub)
        for _ in range(50):  # a SUB joins asynchronously: publish until it hears one
            publisher.event(ModeChanged("idle", "control", "target set"))
            if sub.poll(20):
                break
        topic, body = sub.recv_multipart()
        message = msgpack.unpackb(body)
        assert topic == TOPIC_EVENT and message["kind"] == "mode" and message["new"] == "control"
        assert message["index"] == 7 and publisher.failed == 0 and publisher.sent >= 1
    finally:
        pub.close(linger=0)
        sub.close(linger=0)


def test_a_closed_socket_is_counted_and_logged_once_never_raised(caplog):
    socket = zmq.Context.instance().socket(zmq.PUB)
    socket.close()
    publisher = publisher_on(socket)
    with caplog.at_level(logging.ERROR, logger="dnctl.telemetry"):
        for _ in range(3):
            publisher.event(ModeChanged("control", "idle", "stop"))  # would raise ZMQError (not a socket)
    assert publisher.failed == 3 and publisher.sent == 0 and publisher.dropped == 0
    assert len(caplog.records) == 1 and caplog.records[0].exc_info is not None


def test_a_message_that_cannot_be_built_is_counted_never_raised(caplog):
    # Before, a message was built outside the guard: a bug in building one (here the position the events are
    # stamped with) raised on the control thread and ended the daemon.
    class Sent:
        def send_multipart(self, parts, flags=0):
            raise AssertionError("nothing is sent")

    def broken_position():
        raise ValueError("no position")

    publisher = TelemetryPublisher(Sent(), image_every=3, position=broken_position)
    with caplog.at_level(logging.ERROR, logger="dnctl.telemetry"):
        publisher.event(ModeChanged("idle", "control", "target set"))
    assert publisher.failed == 1 and publisher.sent == 0


def test_a_full_queue_is_a_drop_not_a_failure():
    class Full:
        def send_multipart(self, parts, flags=0):
            raise zmq.Again()

    publisher = publisher_on(Full())
    publisher.event(ModeChanged("idle", "record", "record"))
    assert publisher.dropped == 1 and publisher.failed == 0


def test_index_per_topic_is_as_docs_protocol_says():
    # cycle: every cycle's number; image: only multiples of image_every with a frame; event: the cycle's
    # number where it was published, shared by events of one cycle (docs/protocol.md, Telemetry).
    from types import SimpleNamespace

    import numpy as np

    from daemon.loop_values import CycleRecord, CycleTiming, Mode

    class Recording:
        def __init__(self):
            self.sent = []

        def send_multipart(self, parts, flags=0):
            self.sent.append((parts[0].decode(), msgpack.unpackb(parts[1])))

    socket, position = Recording(), [0]
    publisher = TelemetryPublisher(socket, image_every=3, position=lambda: (position[0], 0.0))
    frame = SimpleNamespace(frame_number=1, binary=np.zeros((4, 4), np.uint8))
    for index in range(10):
        position[0] = index
        percept = None if index == 6 else frame  # a cycle without a camera frame (FAULT) sends no image
        publisher.cycle(CycleRecord(index, index / 30, Mode.IDLE, None, percept, np.zeros(1), False, None, None,
                                    None, 0, CycleTiming(0, 0, 0, 0, 0, 0, 0)))
        if index == 4:
            publisher.event(ModeChanged("IDLE", "RECORD", "record"))
            publisher.event(ModeChanged("RECORD", "IDLE", "stop"))
    indexes = {topic: [m["index"] for t, m in socket.sent if t == topic] for topic in ("cycle", "image", "event")}
    assert indexes == {"cycle": list(range(10)), "image": [0, 3, 9], "event": [4, 4]}
    cycles = [m for t, m in socket.sent if t == "cycle"]
    assert cycles[6]["frame_number"] is None and cycles[3]["frame_number"] == 1  # how a lost image is told
