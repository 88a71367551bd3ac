"""Bad input never harms the loop: against the real daemon in real time (30 Hz on the sim rod), every bad
request gets an error reply (or, oversize, a dropped connection), leaves the state as it was, and never
reaches the control thread: the loop's mailbox, the only way a request makes the control thread do anything,
gets no post for it (status loop_commands unchanged), while the loop goes on cycling, healthy. Two requests
are refused by the loop itself (its mode check: control without a model, reset_fault outside FAULT) and
post exactly once. Whether deadlines were missed meanwhile is not asserted: on a shared machine that
depends on the machine's load, not on our input. Also: telemetry really flows at 30 Hz, and a camera-sized
target is decoded on the command thread (in-process, threads recorded)."""
from __future__ import annotations

import math
import random
import socket
import time
import zlib

import cv2
import msgpack
import numpy as np
import pytest
import zmq

from test_daemon_support import DaemonProcess, png_bytes, wait_until

MAX_BYTES = 64 * 1024
STATE_KEYS = ("mode", "fault", "target", "model", "recording", "has_background")


@pytest.fixture(scope="module")
def daemon():
    # SCHED_FIFO where permitted (a warning elsewhere): other work on this shared machine must not be
    # mistaken for a deadline our input caused.
    process = DaemonProcess(clock="realtime", sections={"daemon": {"max_message_bytes": MAX_BYTES,
                                                                   "sched_fifo_priority": 10}}).start()
    yield process
    process.cleanup()


@pytest.fixture(scope="module")
def endpoint(daemon):
    return f"ipc://{daemon.runtime}/command.sock"


def send_raw(endpoint: str, data, timeout_s: float = 3.0):
    """One raw request on a fresh REQ socket: the decoded reply map, or None when none came. ``data``:
    bytes, or a list of frames sent as one multipart message."""
    context = zmq.Context.instance()
    req = context.socket(zmq.REQ)
    req.setsockopt(zmq.LINGER, 0)
    req.connect(endpoint)
    try:
        req.send_multipart(data if isinstance(data, list) else [data])
        if not req.poll(int(timeout_s * 1000)):
            return None
        return msgpack.unpackb(req.recv(), raw=False)
    finally:
        req.close(linger=0)


def packed(**message) -> bytes:
    return msgpack.packb({"v": 1, **message}, use_bin_type=True)


def png(image) -> bytes:
    return png_bytes(np.asarray(image, np.uint8))


def snapshot(daemon) -> dict:
    return daemon.status()


def assert_never_reaches_the_loop(daemon, request, changes: tuple = (), posts: int = 0) -> None:
    """Runs ``request()`` (which checks its replies), then asserts that it handed the control loop exactly
    ``posts`` commands (0: it never reached the control thread), that the state is unchanged but for the
    keys in ``changes``, and that the loop still cycles and is healthy (polled: a loaded machine may hold
    the loop for a while; that is not what is checked here). ``status`` itself posts nothing."""
    before = snapshot(daemon)
    request()
    after = snapshot(daemon)
    assert after["loop_commands"] - before["loop_commands"] == posts, "handed to the control thread"
    kept = [k for k in STATE_KEYS if k not in changes]
    assert {k: after[k] for k in kept} == {k: before[k] for k in kept}

    def cycling():
        now = snapshot(daemon)
        return now["cycle"] > after["cycle"] and now["healthy"]

    assert wait_until(cycling, 30), "the loop stopped cycling"


def claiming(data: bytes, side: int) -> bytes:
    """A PNG whose header (CRC recomputed: a valid file) says side x side: small, but it would decode huge."""
    header = data[12:16] + side.to_bytes(4, "big") * 2 + data[24:29]
    return data[:12] + header + zlib.crc32(header).to_bytes(4, "big") + data[33:]


GRADIENT = np.tile(np.arange(64, dtype=np.uint8) * 4, (64, 1))
CASES = {
    "garbage bytes": (random.Random(1).randbytes(512), "bad_message"),
    "invalid msgpack": (b"\xc1\xc1\xc1", "bad_message"),
    "truncated msgpack": (packed(cmd="status")[:-2], "bad_message"),
    "not a map": (msgpack.packb([1, "status"]), "bad_message"),
    "deeply nested": (b"\x91" * 50_000, "bad_message"),
    "extension type": (msgpack.packb({"v": 1, "cmd": msgpack.ExtType(1, b"x")}), "bad_message"),
    "timestamp extension": (msgpack.packb({"v": 1, "cmd": "record", "args": {"minutes": msgpack.Timestamp(6)}}),
                            "bad_message"),
    "version a float": (msgpack.packb({"v": 1.0, "cmd": "status"}), "unsupported_version"),
    "unknown top-level key": (packed(cmd="status", sudo=True), "bad_message"),
    "no version": (msgpack.packb({"cmd": "status"}), "unsupported_version"),
    "future version": (msgpack.packb({"v": 99, "cmd": "status"}), "unsupported_version"),
    "cmd not a string": (packed(cmd=7), "bad_message"),
    "unknown command": (packed(cmd="self_destruct"), "unknown_command"),
    "test hook when disabled": (packed(cmd="debug_stall", args={"seconds": 5}), "unknown_command"),
    "args not a map": (packed(cmd="record", args=[1]), "invalid_argument"),
    "unknown argument": (packed(cmd="stop", args={"now": True}), "invalid_argument"),
    "minutes missing": (packed(cmd="record", args={}), "invalid_argument"),
    "minutes a string": (packed(cmd="record", args={"minutes": "six"}), "invalid_argument"),
    "minutes a bool": (packed(cmd="record", args={"minutes": True}), "invalid_argument"),
    "minutes NaN": (packed(cmd="record", args={"minutes": math.nan}), "invalid_argument"),
    "minutes negative": (packed(cmd="record", args={"minutes": -6.0}), "invalid_argument"),
    "minutes zero": (packed(cmd="record", args={"minutes": 0}), "invalid_argument"),
    "minutes infinite": (packed(cmd="record", args={"minutes": math.inf}), "invalid_argument"),
    "minutes huge": (packed(cmd="record", args={"minutes": 1e12}), "invalid_argument"),
    "out_dir relative": (packed(cmd="record", args={"minutes": 1, "out_dir": "data"}), "invalid_argument"),
    "out_dir not a string": (packed(cmd="record", args={"minutes": 1, "out_dir": b"/x"}), "invalid_argument"),
    "png not bytes": (packed(cmd="set_target", args={"png": "a picture"}), "invalid_argument"),
    "png empty": (packed(cmd="set_target", args={"png": b""}), "invalid_argument"),
    "not a PNG": (packed(cmd="set_target", args={"png": b"GIF89a" + random.Random(2).randbytes(200)}), "invalid_argument"),
    "truncated PNG": (packed(cmd="set_target", args={"png": png(np.eye(64) * 255)[:60]}), "invalid_argument"),
    "wrong-shaped PNG": (packed(cmd="set_target", args={"png": png(np.zeros((20, 30)))}), "invalid_argument"),
    "PNG claiming 20000x20000": (packed(cmd="set_target", args={"png": claiming(png(np.zeros((480, 640))), 20000)}),
                                 "invalid_argument"),
    "64x64 not binary": (packed(cmd="set_target", args={"png": png(GRADIENT)}), "invalid_argument"),
    "64x64 empty mask": (packed(cmd="set_target", args={"png": png(np.zeros((64, 64)))}), "invalid_argument"),
    "64x64 in colour": (packed(cmd="set_target", args={"png": png(np.dstack([np.eye(64) * 255,
                                                                             np.zeros((64, 64)),
                                                                             np.zeros((64, 64))]))}),
                        "invalid_argument"),
    "model path relative": (packed(cmd="load_model", args={"path": "model.pt"}), "invalid_argument"),
    "model missing": (packed(cmd="load_model", args={"path": "/nonexistent/model.pt"}), "model_error"),
    "model is a directory": (packed(cmd="load_model", args={"path": "/tmp"}), "model_error"),
    "control without model": (packed(cmd="control"), "no_model"),
    "reset_fault outside FAULT": (packed(cmd="reset_fault"), "bad_state"),
}
# Refused by the loop's own mode check, on the control thread: they reach it (one post each), change nothing.
REFUSED_BY_THE_LOOP = frozenset({"control without model", "reset_fault outside FAULT"})


@pytest.mark.parametrize("name", list(CASES))
def test_bad_request_gets_an_error_and_never_reaches_the_control_thread(daemon, endpoint, name):
    data, code = CASES[name]

    def request():
        reply = send_raw(endpoint, data)
        assert reply is not None, "every request that arrives is answered"
        assert reply["v"] == 1 and reply["ok"] is False
        assert reply["error"]["code"] == code, reply["error"]
        assert isinstance(reply["error"]["message"], str) and reply["error"]["message"]

    assert_never_reaches_the_loop(daemon, request, posts=int(name in REFUSED_BY_THE_LOOP))


def test_garbage_model_file_is_refused(daemon, endpoint, tmp_path):
    path = tmp_path / "garbage.pt"
    path.write_bytes(random.Random(3).randbytes(4096))

    def request():
        reply = send_raw(endpoint, packed(cmd="load_model", args={"path": str(path)}), timeout_s=30)
        assert reply["error"]["code"] == "model_error"

    assert_never_reaches_the_loop(daemon, request)


def test_an_over_long_model_path_is_a_model_error_that_quotes_it_short(daemon, endpoint):
    def request():
        reply = send_raw(endpoint, packed(cmd="load_model", args={"path": "/" + "a" * 4095}))
        assert reply["error"]["code"] == "model_error", reply["error"]
        assert reply["error"]["message"].endswith("... (4096 characters) cannot be read: File name too long")
        assert len(reply["error"]["message"]) < 300

    assert_never_reaches_the_loop(daemon, request)


def test_unwritable_output_directory_is_an_io_error(daemon, endpoint, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")

    def request():
        reply = send_raw(endpoint, packed(cmd="record", args={"minutes": 1, "out_dir": str(blocker / "sub")}))
        assert reply["error"]["code"] == "io_error" and "a-file" in reply["error"]["message"]

    assert_never_reaches_the_loop(daemon, request)


def test_oversize_message_disconnects_without_reply(daemon, endpoint):
    big = packed(cmd="set_target", args={"png": b"\x89PNG" + b"\0" * (MAX_BYTES * 2)})

    def request():
        assert send_raw(endpoint, big, timeout_s=1.5) is None
        assert send_raw(endpoint, packed(cmd="status"))["ok"]  # the next client is served as usual

    assert_never_reaches_the_loop(daemon, request)


def test_dnctl_refuses_an_oversize_request_itself_instead_of_waiting_for_a_reply(daemon, tmp_path):
    path = tmp_path / "big.png"
    path.write_bytes(b"\x89PNG" + b"\0" * (MAX_BYTES * 2))
    before = snapshot(daemon)
    result = daemon.dnctl("set-target", str(path))
    assert result.returncode == 2, result.stderr
    assert "the request is 128 KiB, over daemon.max_message_bytes (64 KiB): the daemon would drop it" in result.stderr
    assert snapshot(daemon)["target"] == before["target"]


def test_a_request_of_several_frames_is_a_bad_message_and_the_server_goes_on(daemon, endpoint):
    # A REP socket left holding the later frames could not send again: the command thread would die.
    def request():
        reply = send_raw(endpoint, [packed(cmd="status"), b"more"])
        assert reply["ok"] is False and reply["error"]["code"] == "bad_message" and "2" in reply["error"]["message"]
        assert send_raw(endpoint, packed(cmd="status"))["ok"]

    assert_never_reaches_the_loop(daemon, request)


def zmtp1_frame(body: bytes, more: bool) -> bytes:
    """One old-style (ZMTP 1.0) frame: length (flags byte included), flags (bit 0: more), body."""
    return bytes([len(body) + 1, 1 if more else 0]) + body


# Raw bytes that libzmq parses as ZMTP 1.0 unless told to refuse it: an identity frame (flagged "more"), a
# two-frame message with no envelope delimiter, then a zero length (a protocol error). Before the command
# socket refused old ZMTP (daemon.endpoints.refuse_old_zmtp), this left the REP socket mid-envelope and the
# next client's reply was lost, every time; random 1 KiB payloads did it 12 times in 600.
OLD_ZMTP_ENVELOPE_BREAKER = (zmtp1_frame(b"abc", True) + zmtp1_frame(b"defgh", True) + zmtp1_frame(b"ijklm", False)
                             + b"\0")
RAW_PAYLOADS = {
    "old ZMTP envelope breaker": OLD_ZMTP_ENVELOPE_BREAKER,
    "random bytes": random.Random(4).randbytes(1024),  # seeded: a failure repeats
    "0xff + zeros": b"\xff" * 10 + b"\x00" * 100,
    "HTTP": b"GET / HTTP/1.1\r\n\r\n",
}


@pytest.mark.parametrize("payload", RAW_PAYLOADS.values(), ids=RAW_PAYLOADS.keys())
def test_raw_bytes_on_the_socket_file_are_shrugged_off(daemon, endpoint, payload):
    def request():
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as raw:
            raw.connect(str(daemon.runtime / "command.sock"))
            raw.sendall(payload)
            time.sleep(0.05)
        reply = send_raw(endpoint, packed(cmd="status"))  # the next client is answered at once, no retry
        assert reply is not None and reply["ok"]

    assert_never_reaches_the_loop(daemon, request)


def test_a_burst_of_bad_requests_never_reaches_the_control_thread(daemon, endpoint):
    def request():
        for data, code in list(CASES.values()) * 3:
            assert send_raw(endpoint, data)["error"]["code"] == code

    assert_never_reaches_the_loop(daemon, request, posts=3 * len(REFUSED_BY_THE_LOOP))


def test_camera_sized_targets_are_stored_with_one_loop_post_each(daemon, endpoint):
    """Five valid 640x480 targets against the real daemon: each is stored, and each reaches the loop as one
    post (the decoded mask). Which thread decodes it is shown in-process by
    test_a_camera_sized_target_is_decoded_on_the_command_thread."""
    frame = np.full((480, 640, 3), 10, np.uint8)
    cv2.rectangle(frame, (300, 100), (340, 400), (230, 230, 230), -1)

    def request():
        for _ in range(5):
            reply = send_raw(endpoint, packed(cmd="set_target", args={"png": png_bytes(frame)}))
            assert reply["ok"] and reply["result"]["pixels"] > 20 and reply["result"]["control"] is False

    assert_never_reaches_the_loop(daemon, request, changes=("target",), posts=5)
    after = snapshot(daemon)
    assert after["target"] and after["mode"] == "IDLE"


def test_a_camera_sized_target_is_decoded_on_the_command_thread(monkeypatch):
    """In-process, the threads recorded: the handler decodes and perceives a camera-sized PNG
    (target_from_png) on the thread that handles the request; the control thread (here this test's thread,
    stepping the loop) runs only the one posted action, which sets the finished S x S mask."""
    import threading
    from types import SimpleNamespace

    import model.perception as perception_module
    from daemon.assembly import build_loop
    from daemon.commands import Commands
    from daemon.config import load_config

    config = load_config(None, ["camera.type=fake", "motors.type=fake"])
    loop = build_loop(config)
    commands = Commands(loop, config, recordings=None, control_factory=None)
    decoded_on, set_on = [], []
    decode = perception_module.target_from_png

    def recorded_decode(*args, **kwargs):
        decoded_on.append(threading.current_thread())
        return decode(*args, **kwargs)

    monkeypatch.setattr(perception_module, "target_from_png", recorded_decode)
    set_target = loop.set_target
    loop.set_target = lambda mask: set_on.append((threading.current_thread(), mask.shape)) or set_target(mask)
    width, height = loop.camera.resolution
    frame = np.full((height, width, 3), 10, np.uint8)
    cv2.rectangle(frame, (width // 2 - 20, height // 4), (width // 2 + 20, 3 * height // 4), (230, 230, 230), -1)
    replies = []
    request = SimpleNamespace(png=png_bytes(frame))
    handler = threading.Thread(target=lambda: replies.append(commands.set_target(request)), name="commands")
    with loop:
        loop.run(cycles=2)
        handler.start()
        while handler.is_alive():  # this thread is the control thread: it takes the post at a cycle start
            loop.step()
        handler.join()
    assert replies and replies[0]["pixels"] > 20 and replies[0]["control"] is False
    size = config.perception.size
    assert decoded_on == [handler] and set_on == [(threading.current_thread(), (size, size))]
    assert loop.mailbox.posted == 1


def test_telemetry_flows_at_30_hz_in_real_time(daemon):
    """Cycle records stamped with their deadlines on the daemon's clock (CLOCK_MONOTONIC in real time, the
    same clock as time.monotonic here): on the 1/30 s grid, none lost, a slot skipped only where the loop
    counted an overrun, each cycle begun after this test subscribed and received after it began, on this
    clock (a virtual clock's stamps would be hours away). No timing threshold beyond that: the machine is
    shared."""
    received = []
    before = time.monotonic()  # a message published to this subscription was published after it
    with daemon.telemetry(topics=(b"cycle",)) as telemetry:
        assert telemetry.receive(5.0) is not None  # subscribed; every cycle after it began after it was sent
        give_up = time.monotonic() + 60  # a count, not a rate: a loaded machine skips slots, no failure here
        while len(received) < 40 and time.monotonic() < give_up:
            item = telemetry.receive(1.0)
            if item is not None:
                received.append((time.monotonic(), item[1]))
    arrival = np.array([r for r, _ in received])
    messages = [m for _, m in received]
    assert len(messages) == 40
    indices = np.array([m["index"] for m in messages])
    times = np.array([m["time"] for m in messages])
    assert np.all(np.diff(indices) == 1), "telemetry lost"
    slots = np.diff(times) * 30
    assert np.allclose(slots, np.rint(slots), atol=1e-4) and np.all(np.rint(slots) >= 1), "off the 30 Hz grid"
    skipped = int(np.sum(np.rint(slots) - 1))
    assert skipped == messages[-1]["overruns"] - messages[0]["overruns"], "a skipped slot the loop did not count"
    began = times + np.array([m["timing"]["lateness"] for m in messages]) / 1e3  # daemon clock at the start
    assert np.all(times <= began) and np.all(began <= arrival), "received before its cycle began"
    assert np.all(before < began), f"not on this clock: cycles began {np.min(began - before):.3g} s from it"
    assert all(m["mode"] == "IDLE" for m in messages)



def zmtp3_subscriber_greeting() -> bytes:
    """A ZMTP 3.0 peer's greeting and READY command, NULL mechanism, socket type SUB (RFC 23)."""
    greeting = b"\xff" + b"\0" * 8 + b"\x7f" + bytes([3, 0]) + b"NULL".ljust(20, b"\0") + b"\0" + b"\0" * 31
    ready = b"\x05READY" + b"\x0bSocket-Type" + (3).to_bytes(4, "big") + b"SUB"
    return greeting + bytes([0x04, len(ready)]) + ready


def test_an_oversize_subscription_is_refused(daemon):
    """libzmq processes subscriptions inside the control thread's publish: before the publisher limited
    what a subscriber may send, a 10 MB subscription held a cycle for 3 s (missed deadlines) and a larger
    one grew the daemon without bound. The causal fact: the daemon hangs up on the subscriber (MAXMSGSIZE)
    instead of taking the subscription in. Sent by hand (a libzmq SUB socket keeps its own subscriptions in
    a trie one node per byte, which a prefix this long overflows)."""
    subscription = b"\x01cycle" + b"x" * 2_000_000
    frame = bytes([0x02]) + len(subscription).to_bytes(8, "big") + subscription  # a long message frame

    def request():
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as raw:
            raw.settimeout(5.0)
            raw.connect(str(daemon.runtime / "telemetry.sock"))
            raw.sendall(zmtp3_subscriber_greeting())
            try:
                raw.sendall(frame)
                while raw.recv(65536):  # the daemon's greeting and READY, then it hangs up
                    pass
            except ConnectionError:
                pass  # hung up before all of it was sent
            except socket.timeout:
                pytest.fail("the daemon kept a subscriber that sent a 2 MB subscription")
        with daemon.telemetry(topics=(b"cycle",)) as telemetry:
            assert telemetry.receive(5.0) is not None  # an ordinary subscriber is served as before

    assert_never_reaches_the_loop(daemon, request)


def test_each_log_line_names_its_level_and_logger_once(daemon):
    log = daemon.log()
    assert " INFO dnctl.daemon: serving: commands " in log
    assert f"recordings and the background under {daemon.state}" in log  # state_dir may be relative: say which
    assert "INFO:dnctl" not in log  # QueueHandler's default format baked into the message
