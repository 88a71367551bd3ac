"""The wire format without sockets: every request is validated field by field; errors are data."""
from __future__ import annotations

import math

import msgpack
import pytest

from daemon import protocol
from daemon.protocol import COMMANDS, ErrorCode, ProtocolError, Reply, decode_reply, decode_request


def request(**message) -> bytes:
    return msgpack.packb({"v": 1, **message}, use_bin_type=True)


def refused(data: bytes) -> ProtocolError:
    with pytest.raises(ProtocolError) as caught:
        decode_request(data, COMMANDS)
    return caught.value


def test_a_valid_request_decodes_to_its_dataclass():
    decoded = decode_request(request(cmd="record", args={"minutes": 2, "out_dir": "/data"}, id=7), COMMANDS)
    assert decoded.cmd == "record" and decoded.id == 7
    assert decoded.args == protocol.RecordArgs(minutes=2.0, out_dir="/data")
    assert decode_request(request(cmd="status"), COMMANDS).args == protocol.NoArgs()


@pytest.mark.parametrize("data", [b"", b"\xc1", b"\x93\x01", b"garbage \x00\xff bytes", b"\x91" * 100_000,
                                  msgpack.packb([1, 2]), msgpack.packb("status"), msgpack.packb(None),
                                  msgpack.packb(msgpack.ExtType(3, b"x")),
                                  msgpack.packb({"v": 1, "cmd": "record", "args": {"minutes": msgpack.Timestamp(6)}}),
                                  msgpack.packb({"v": 1, "cmd": "status", "args": {"x": [[msgpack.Timestamp(0)]]}}),
                                  msgpack.packb({"v": 1, "cmd": "status"}) + b"trailing",
                                  request(cmd="status", extra=1), request(cmd=5), request(),
                                  request(cmd="status", id=[1]), request(cmd="status", id="x" * 65),
                                  msgpack.packb({b"v": 1, b"cmd": b"status"}, use_bin_type=True)])
def test_malformed_messages_are_bad_message(data):
    assert refused(data).code == ErrorCode.BAD_MESSAGE


@pytest.mark.parametrize("data, reason", [
    (msgpack.packb({1: 2}), "a map key that is not a str"),
    (b"", "empty or cut short"), (msgpack.packb({"v": 1, "cmd": "status"})[:-2], "empty or cut short"),
    (msgpack.packb(1) + msgpack.packb(2), "bytes after the first object"),
    (b"\xc1", "a byte that starts no msgpack type"),
    (b"\xa2\xff\xfe", "a str that is not UTF-8"),
])
def test_an_undecodable_message_says_why_in_words(data, reason):
    message = refused(data).message
    assert message.startswith("not a msgpack message: ") and reason in message


@pytest.mark.parametrize("version", [0, 2, "1", None, True, 1.5, 1.0])
def test_other_versions_are_refused(version):
    data = msgpack.packb({"v": version, "cmd": "status"})
    assert refused(data).code == ErrorCode.UNSUPPORTED_VERSION


@pytest.mark.parametrize("message, code", [
    ({"v": 2, "cmd": "status", "id": 5}, ErrorCode.UNSUPPORTED_VERSION),
    ({"cmd": "status", "id": 5}, ErrorCode.UNSUPPORTED_VERSION),
    ({"v": 1, "cmd": "status", "id": 5, "sudo": True}, ErrorCode.BAD_MESSAGE),
    ({"v": 1, "cmd": "launch_missiles", "id": 5}, ErrorCode.UNKNOWN_COMMAND),
    ({"v": 1, "cmd": "record", "args": {"minutes": "5"}, "id": 5}, ErrorCode.INVALID_ARGUMENT),
])
def test_a_valid_id_is_echoed_whatever_else_is_wrong(message, code):
    error = refused(msgpack.packb(message))
    assert error.code == code and error.id == 5


@pytest.mark.parametrize("message, code", [
    ({"v": 2, "cmd": "status", "id": 9}, ErrorCode.UNSUPPORTED_VERSION),
    ({"cmd": "status", "id": 9}, ErrorCode.UNSUPPORTED_VERSION),
    ({"v": 1, "cmd": "status", "id": 9, "sudo": True}, ErrorCode.BAD_MESSAGE),
    ({"v": 1, "cmd": "status", "id": 9, "args": {"t": msgpack.Timestamp(0)}}, ErrorCode.BAD_MESSAGE),
    ({"v": 1, "cmd": "status", "id": 9, "args": {"t": [msgpack.ExtType(3, b"x")]}}, ErrorCode.BAD_MESSAGE),
    ({"v": 1, "cmd": "record", "id": 9, "args": {"minutes": "5"}}, ErrorCode.INVALID_ARGUMENT),
])
def test_envelope_errors_echo_the_known_command_and_the_id(message, code):
    # The doc's rule: cmd is echoed when it names a known command, id whenever it is valid, whatever else
    # (the version, an unknown key, an extension value) was wrong.
    error = refused(msgpack.packb(message))
    assert (error.code, error.cmd, error.id) == (code, message["cmd"], 9)


def test_an_invalid_id_is_not_echoed_but_the_known_command_is():
    error = refused(msgpack.packb({"v": 1, "cmd": "status", "id": 1.5}))
    assert (error.code, error.cmd, error.id) == (ErrorCode.BAD_MESSAGE, "status", None)
    assert refused(msgpack.packb({"v": 1, "cmd": "nosuch", "id": 3})).cmd is None
    missing = refused(msgpack.packb({"v": 1, "id": 4}))
    assert missing.code == ErrorCode.BAD_MESSAGE and "cmd is missing" in missing.message
    wrong = refused(msgpack.packb({"v": 1, "cmd": 7, "id": 4}))
    assert wrong.code == ErrorCode.BAD_MESSAGE and "cmd must be a string, got int" in wrong.message


def test_unknown_commands_are_named():
    error = refused(request(cmd="launch_missiles"))
    assert error.code == ErrorCode.UNKNOWN_COMMAND and "launch_missiles" in error.message
    assert refused(request(cmd="x" * 5000)).code == ErrorCode.UNKNOWN_COMMAND
    assert refused(request(cmd="debug_stall", args={"seconds": 1})).code == ErrorCode.UNKNOWN_COMMAND


LONG = "k" * 5000


@pytest.mark.parametrize("message, code", [
    ({"cmd": "status", LONG: 1}, ErrorCode.BAD_MESSAGE),  # an unknown top-level key
    ({"cmd": LONG}, ErrorCode.UNKNOWN_COMMAND),
    ({"cmd": "stop", "args": {LONG: 1}}, ErrorCode.INVALID_ARGUMENT),  # an unknown argument
    ({"cmd": "record", "args": {"minutes": 1, "out_dir": LONG[:4000]}}, ErrorCode.INVALID_ARGUMENT),  # relative
    ({"cmd": "status", "v": LONG}, ErrorCode.UNSUPPORTED_VERSION),
])
def test_a_long_name_or_value_is_quoted_cut_in_the_refusal(message, code):
    error = refused(request(**message))
    assert error.code == code
    assert "k" * 39 in error.message and "k" * 201 not in error.message and "... (" in error.message
    assert len(error.message) < 400, error.message


@pytest.mark.parametrize("cmd,args,field", [
    ("record", {}, "minutes"),
    ("record", {"minutes": "5"}, "minutes"),
    ("record", {"minutes": True}, "minutes"),
    ("record", {"minutes": None}, "minutes"),
    ("record", {"minutes": math.nan}, "minutes"),
    ("record", {"minutes": math.inf}, "minutes"),
    ("record", {"minutes": -1.0}, "minutes"),
    ("record", {"minutes": 0}, "minutes"),
    ("record", {"minutes": 1e9}, "minutes"),
    ("record", {"minutes": 1, "out_dir": "relative/dir"}, "out_dir"),
    ("record", {"minutes": 1, "out_dir": 5}, "out_dir"),
    ("record", {"minutes": 1, "out_dir": "/a\x00b"}, "out_dir"),
    ("record", {"minutes": 1, "out_dir": "/" + "a" * 5000}, "out_dir"),
    ("record", {"minutes": 1, "colour": "red"}, "colour"),
    ("set_target", {}, "png"),
    ("set_target", {"png": "not bytes"}, "png"),
    ("set_target", {"png": b""}, "png"),
    ("set_target", {"png": [1, 2, 3]}, "png"),
    ("load_model", {"path": "model.pt"}, "path"),
    ("load_model", {"path": ""}, "path"),
    ("load_model", {"path": 3}, "path"),
    ("load_model", {"path": "/m.pt", "method": "greedy"}, "method"),
    ("load_model", {"path": "/m.pt", "method": 1}, "method"),
    ("status", {"verbose": True}, "verbose"),
    ("stop", [], "args"),
    ("stop", "now", "args"),
])
def test_bad_arguments_are_invalid_argument_naming_the_field(cmd, args, field):
    error = refused(request(cmd=cmd, args=args))
    assert error.code == ErrorCode.INVALID_ARGUMENT
    assert error.message.startswith(field), error.message


def test_stall_hook_arguments_are_checked_when_enabled():
    commands = {**COMMANDS, **protocol.TEST_COMMANDS}
    assert decode_request(request(cmd="debug_stall", args={"seconds": 0.5}), commands).args.seconds == 0.5
    for seconds in (0, -1, 31, math.nan):
        with pytest.raises(ProtocolError):
            decode_request(request(cmd="debug_stall", args={"seconds": seconds}), commands)


def test_replies_round_trip_with_version():
    ok = Reply.success(protocol.Request("status", protocol.NoArgs(), id=3), {"mode": "IDLE"})
    wire = msgpack.unpackb(protocol.pack(ok.to_wire()))
    assert wire == {"v": 1, "ok": True, "cmd": "status", "id": 3, "result": {"mode": "IDLE"}}
    failure = Reply.failure(ErrorCode.BAD_STATE, "busy recording", cmd="record")
    wire = msgpack.unpackb(protocol.pack(failure.to_wire()))
    assert wire["v"] == 1 and wire["ok"] is False
    assert wire["error"] == {"code": "bad_state", "message": "busy recording"}
    back = decode_reply(protocol.pack(failure.to_wire()))
    assert not back.ok and back.error.code == "bad_state"


def test_client_refuses_a_reply_of_another_version():
    with pytest.raises(ProtocolError) as caught:
        decode_reply(msgpack.packb({"v": 2, "ok": True, "result": {}}))
    assert caught.value.code == ErrorCode.UNSUPPORTED_VERSION


def test_every_command_has_an_argument_dataclass():
    import dataclasses
    for name, kind in {**COMMANDS, **protocol.TEST_COMMANDS}.items():
        assert dataclasses.is_dataclass(kind) and kind.__dataclass_params__.frozen, name


def test_nil_arguments_are_absent():
    assert decode_request(request(cmd="status", args=None), COMMANDS).args == protocol.NoArgs()
    decoded = decode_request(request(cmd="record", args={"minutes": 1, "out_dir": None}), COMMANDS)
    assert decoded.args == protocol.RecordArgs(minutes=1.0)
    assert refused(request(cmd="status", args={"nosuch": None})).code == ErrorCode.INVALID_ARGUMENT


@pytest.mark.parametrize("request_id", [0, 7, "", "abc"])
def test_a_valid_id_is_echoed_by_every_refusal(request_id):
    from daemon.server import CommandServer

    def failing(args):
        raise ProtocolError(ErrorCode.BAD_STATE, "not now")

    server = CommandServer(None, {name: failing for name in COMMANDS}, COMMANDS, ())
    for message in (dict(cmd="launch_missiles"), dict(cmd=5), dict(cmd="record", args={"minutes": "x"}),
                    dict(cmd="status")):
        reply = msgpack.unpackb(server.handle(request(id=request_id, **message)))
        assert reply["ok"] is False and reply["id"] == request_id, (message, reply)


def test_a_copy_of_a_request_that_ran_gets_its_reply_without_running_again():
    # A client retries on silence with the same retry_key; the first copy may still be queued and run.
    from daemon.server import CommandServer

    runs = []

    def start(args):
        runs.append(args)
        return {"path": f"/rec/{len(runs)}"}

    server = CommandServer(None, {name: start for name in COMMANDS}, COMMANDS, ())
    copy = request(cmd="record", args={"minutes": 1.0}, id=1, retry_key="k" * 32)
    first = msgpack.unpackb(server.handle(copy))
    second = msgpack.unpackb(server.handle(request(cmd="record", args={"minutes": 1.0}, id=2, retry_key="k" * 32)))
    assert len(runs) == 1
    assert first["result"] == second["result"] == {"path": "/rec/1"} and second["id"] == 2
    msgpack.unpackb(server.handle(request(cmd="record", args={"minutes": 1.0}, retry_key="m" * 32)))
    msgpack.unpackb(server.handle(request(cmd="record", args={"minutes": 1.0})))  # no key: runs every time
    assert len(runs) == 3
    # the key reused for another request: refused, not answered with the earlier request's result
    reused = msgpack.unpackb(server.handle(request(cmd="record", args={"minutes": 0.5}, id=3, retry_key="k" * 32)))
    assert reused["ok"] is False and reused["error"]["code"] == "invalid_argument" and reused["id"] == 3
    assert "other arguments" in reused["error"]["message"] and len(runs) == 3
    other = msgpack.unpackb(server.handle(request(cmd="stop", retry_key="k" * 32)))  # and for another command
    assert other["error"]["code"] == "invalid_argument"
    assert "earlier record request, not a stop" in other["error"]["message"]
    assert "other arguments" not in other["error"]["message"]
    assert len(runs) == 3


def test_a_refused_request_is_decided_again_when_retried():
    from daemon.server import CommandServer

    answers = [ProtocolError(ErrorCode.BUSY, "the control loop did not take the command within 2 s"), {"mode": "IDLE"}]

    def stop(args):
        answer = answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return answer

    server = CommandServer(None, {name: stop for name in COMMANDS}, COMMANDS, ())
    copy = request(cmd="stop", retry_key="r" * 16)
    assert msgpack.unpackb(server.handle(copy))["error"]["code"] == "busy"
    assert msgpack.unpackb(server.handle(copy))["result"] == {"mode": "IDLE"} and not answers


@pytest.mark.parametrize("key", ["short", "x" * 65, 12345678901234567, b"k" * 32])
def test_a_retry_key_that_is_not_a_string_of_16_to_64_characters_is_refused(key):
    error = refused(request(cmd="status", id=3, retry_key=key))
    assert error.code == ErrorCode.BAD_MESSAGE and "retry_key must be a string of 16 to 64" in error.message
    assert error.id == 3


def test_status_large_replies_and_another_command_under_the_same_key_are_not_answered_from_the_cache():
    from daemon.server import RETRY_REPLY_MAX_BYTES, CommandServer

    runs = []

    def handler(args):
        runs.append(args)
        return {"png": b"\0" * (RETRY_REPLY_MAX_BYTES + 1)} if len(runs) == 3 else {"n": len(runs)}

    server = CommandServer(None, {name: handler for name in COMMANDS}, COMMANDS, ())
    status = request(cmd="status", retry_key="s" * 16)
    server.handle(status)
    server.handle(status)  # status changes nothing: not kept, so pollers cannot push the others out
    assert len(runs) == 2
    big = request(cmd="capture_target", retry_key="b" * 16)
    server.handle(big)
    server.handle(big)  # over RETRY_REPLY_MAX_BYTES: not kept, runs again
    assert len(runs) == 4
    server.handle(request(cmd="stop", retry_key="c" * 16))
    reply = msgpack.unpackb(server.handle(request(cmd="control", retry_key="c" * 16)))
    # the key of a stop does not answer a control: the reuse is refused and nothing runs
    assert len(runs) == 5 and reply["error"]["code"] == "invalid_argument"


def test_a_reply_nested_too_deeply_says_so():  # replies and telemetry are decoded without the value budget
    with pytest.raises(ProtocolError, match="nested too deeply"):
        protocol.unpack(b"\x91" * 100_000)


def test_a_request_of_millions_of_tiny_values_is_refused_undecoded(monkeypatch):
    # 4 MB of one-byte empty arrays: msgpack would build 4 million objects holding the interpreter lock
    # (over a second, the control thread stopped). It is refused from its type bytes alone.
    decoded = []
    monkeypatch.setattr(protocol, "_decode", lambda data: decoded.append(data))
    for payload in ([[]] * 4_000_000, {"a": [[[0] * 15] * 15] * 15}):
        error = refused(request(v=1, cmd="status", args={"x": payload}))
        assert error.code == ErrorCode.BAD_MESSAGE and "more than 256 msgpack values" in str(error)
    assert not decoded


@pytest.mark.parametrize("value", [
    0, -1, 127, -33, 2 ** 40, -2 ** 40, 1.5, None, True, "é" * 40, "s" * 300, "t" * 70_000, b"b" * 300,
    b"b" * 70_000, [1, [2, [3, []]]], {"a": {"b": [None] * 20}}, list(range(16)), {str(i): i for i in range(16)},
    msgpack.ExtType(5, b"a"), msgpack.ExtType(5, b"ab"), msgpack.ExtType(5, b"abcd"), msgpack.ExtType(5, b"a" * 8),
    msgpack.ExtType(5, b"a" * 16), msgpack.ExtType(5, b"a" * 300), msgpack.ExtType(5, b"a" * 70_000)])
def test_the_value_count_matches_the_decoded_message(value):
    def values(item) -> int:
        if isinstance(item, dict):
            return 1 + sum(values(k) + values(v) for k, v in item.items())
        if isinstance(item, list):
            return 1 + sum(values(v) for v in item)
        return 1

    data = msgpack.packb({"v": 1, "args": {"x": value, "y": 2}}, use_bin_type=True)
    assert protocol.count_values(data, 10 ** 6) == values({"v": 1, "args": {"x": value, "y": 2}})
    assert protocol.count_values(data[:-1], 10 ** 6) <= values({"v": 1, "args": {"x": value, "y": 2}})


def test_a_net_the_planner_cannot_take_is_a_model_error_not_a_bug():
    # load_model builds the planning copy; an older export it cannot fold is the user's file, not an internal error
    from daemon.commands import error_codes
    from daemon.server import CommandServer
    from model.planning_net import PlanningNetError

    def load(args):
        raise PlanningNetError("not a DynamicsNet, cannot prepare it for planning: train it again")

    server = CommandServer(None, {name: load for name in COMMANDS}, COMMANDS, error_codes())
    reply = msgpack.unpackb(server.handle(request(cmd="load_model", args={"path": "/m.pt"})))
    assert reply["ok"] is False and reply["error"]["code"] == "model_error", reply
    assert "train it again" in reply["error"]["message"]
