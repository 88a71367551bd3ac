"""TelemetryPublisher never stops the loop: a full queue is a drop, any other failure is counted and logged."""
import logging

import msgpack
import zmq

from daemon.records import ModeChanged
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


def test_a_full_queue_is_a_drop_not_a_failure():
    class Full:
        def send_multipart(self, parts, flags=0):
            raise zmq.Again()

    publisher = publisher_on(Full())
    publisher.event(ModeChanged("idle", "record", "record"))
    assert publisher.dropped == 1 and publisher.failed == 0
