"""The typed methods of tools.client (TypedCommands) and the replies they return (tools.replies): each command
is sent through ``call`` with the documented arguments, its result map as docs/protocol.md gives it is typed,
keys a newer daemon adds are ignored, those added since the first version may be missing, and a reply without
a key of the first version names the command and the key."""
from __future__ import annotations

import dataclasses

import pytest

from daemon.loop_values import Mode
from daemon.status import ModelInfo
from tests.test_status_reply import AnswersStatus
from tools.replies import (CaptureBackgroundReply, CaptureTargetReply, ControlReply, LoadModelReply, RecordReply,
                           ReplyError, ResetFaultReply, SetTargetReply, StopReply)
from tools.status_reply import StatusReplyError

PNG = b"\x89PNG\r\n\x1a\n" + b"\0" * 16

# Each command's result map as docs/protocol.md (Commands) documents it, every key.
WIRE = {
    "set_target": {"pixels": 412, "control": True, "mode": "CONTROL"},
    "control": {"mode": "CONTROL"},
    "capture_target": {"png": PNG, "frame_number": 1234},
    "capture_background": {"frame_number": 1235, "kept": "/var/lib/dnctl/background.png"},
    "record": {"path": "/data/rod-20270101-120000", "frames": 10800},
    "stop": {"mode": "IDLE", "stopped": "RECORD"},
    "load_model": {"path": "/m/rod_T5.pt", "horizon": 5, "num_actuators": 1, "channels": 3, "image_size": 64,
                   "method": "mixed", "weights_sha256": "ab" * 32, "reverse": [False], "zero_offset_rad": [0.0],
                   "perception_matches": True, "beats_copy": False, "warnings": ["the motors' zeros ..."]},
    "reset_fault": {"mode": "IDLE"},
    "debug_stall": {},
}

# The keys added to the protocol since its first version: a daemon from before one sends none.
LATER = {"capture_background": {"kept"},
         "load_model": {"method", "weights_sha256", "reverse", "zero_offset_rad", "beats_copy", "warnings"}}


class Scripted(AnswersStatus):
    """A fake client: answers each command the map ``replies`` gives it and keeps what was sent."""

    def __init__(self, **replies):
        self.replies = {**WIRE, **replies}
        self.sent = []

    def call(self, cmd, **args):
        self.sent.append((cmd, args))
        return self.replies[cmd]


def test_set_target_sends_the_png_and_types_the_reply():
    client = Scripted()
    reply = client.set_target(PNG)
    assert client.sent == [("set_target", {"png": PNG})]
    assert reply == SetTargetReply(pixels=412, control=True, mode=Mode.CONTROL)
    stored = Scripted(set_target={"pixels": 10, "control": False, "mode": "RECORD"}).set_target(PNG)
    assert stored.control is False and stored.mode is Mode.RECORD


def test_control_and_reset_fault_give_the_mode():
    client = Scripted()
    assert client.control() == ControlReply(Mode.CONTROL)
    assert client.reset_fault() == ResetFaultReply(Mode.IDLE)
    assert Scripted(reset_fault={"mode": "FAULT"}).reset_fault().mode is Mode.FAULT
    assert client.sent == [("control", {}), ("reset_fault", {})]


def test_capture_target_gives_the_png_and_frame():
    client = Scripted()
    assert client.capture_target() == CaptureTargetReply(png=PNG, frame_number=1234)
    assert client.sent == [("capture_target", {})]


def test_capture_background_gives_the_frame_and_the_kept_file():
    client = Scripted()
    assert client.capture_background() == CaptureBackgroundReply(1235, "/var/lib/dnctl/background.png")
    not_kept = Scripted(capture_background={"frame_number": 7, "kept": None}).capture_background()
    assert not_kept == CaptureBackgroundReply(7, None)
    assert client.sent == [("capture_background", {})]


def test_record_sends_minutes_and_out_dir_and_gives_path_and_frames():
    client = Scripted()
    assert client.record(6.0, out_dir="/data") == RecordReply("/data/rod-20270101-120000", 10800)
    client.record(0.5)
    assert client.sent == [("record", {"minutes": 6.0, "out_dir": "/data"}),
                           ("record", {"minutes": 0.5, "out_dir": ""})]


def test_stop_gives_the_mode_after_and_before():
    reply = Scripted().stop()
    assert reply == StopReply(mode=Mode.IDLE, stopped=Mode.RECORD)
    assert Scripted(stop={"mode": "IDLE", "stopped": "IDLE"}).stop().stopped is Mode.IDLE  # a retried stop


def test_load_model_gives_the_model_info_and_sends_method_only_when_given():
    client = Scripted()
    reply = client.load_model("/m/rod_T5.pt", method="mixed")
    model = ModelInfo(path="/m/rod_T5.pt", horizon=5, num_actuators=1, channels=3, image_size=64, method="mixed",
                      weights_sha256="ab" * 32, reverse=(False,), zero_offset_rad=(0.0,))
    assert reply == LoadModelReply(model=model, perception_matches=True, beats_copy=False,
                                   warnings=("the motors' zeros ...",))
    client.load_model("/m/rod_T5.pt")
    client.load_model("/m/rod_T5.pt", method="")
    assert client.sent == [("load_model", {"path": "/m/rod_T5.pt", "method": "mixed"}),
                           ("load_model", {"path": "/m/rod_T5.pt"}), ("load_model", {"path": "/m/rod_T5.pt"})]
    untrained = Scripted(load_model={**WIRE["load_model"], "beats_copy": None}).load_model("/m/rod_T5.pt")
    assert untrained.beats_copy is None  # a model without held-out figures


def test_debug_stall_sends_seconds_and_returns_nothing():
    client = Scripted()
    assert client.debug_stall(1.5) is None
    assert client.sent == [("debug_stall", {"seconds": 1.5})]


TYPED = {
    "set_target": lambda c: c.set_target(PNG), "control": lambda c: c.control(),
    "capture_target": lambda c: c.capture_target(), "capture_background": lambda c: c.capture_background(),
    "record": lambda c: c.record(1.0), "stop": lambda c: c.stop(), "load_model": lambda c: c.load_model("/m.pt"),
    "reset_fault": lambda c: c.reset_fault(),
}


def test_every_command_of_the_protocol_has_a_typed_method():
    from daemon import protocol
    from tools.client import Client, TypedCommands

    commands = set(protocol.COMMANDS) | set(protocol.TEST_COMMANDS)
    assert commands == set(WIRE) | {"status"}
    assert all(callable(getattr(TypedCommands, name)) for name in commands)
    assert issubclass(Client, TypedCommands)


@pytest.mark.parametrize("cmd", sorted(TYPED))
def test_keys_a_newer_daemon_adds_are_ignored(cmd):
    assert TYPED[cmd](Scripted(**{cmd: {**WIRE[cmd], "new_figure": 1.5}})) == TYPED[cmd](Scripted())


@pytest.mark.parametrize("cmd, key", sorted((cmd, key) for cmd, keys in LATER.items() for key in keys))
def test_a_key_added_since_the_first_version_may_be_missing(cmd, key):
    reply = TYPED[cmd](Scripted(**{cmd: {k: v for k, v in WIRE[cmd].items() if k != key}}))
    in_model = key in ("method", "weights_sha256", "reverse", "zero_offset_rad")
    value = getattr(reply.model, key) if in_model else getattr(reply, key)
    # no directions, zeros or warnings said, as a model of an older dnctl
    assert value == (() if key in ("reverse", "zero_offset_rad", "warnings") else None)


FIRST_VERSION = sorted((cmd, key) for cmd in TYPED for key in WIRE[cmd] if key not in LATER.get(cmd, ()))


@pytest.mark.parametrize("cmd, key", FIRST_VERSION)
def test_a_reply_without_a_key_every_daemon_sends_names_the_command_and_the_key(cmd, key):
    client = Scripted(**{cmd: {k: v for k, v in WIRE[cmd].items() if k != key}})
    with pytest.raises(ReplyError, match=f"the daemon's {cmd} reply has no '{key}'"):
        TYPED[cmd](client)


@pytest.mark.parametrize("cmd, key", [("set_target", "mode"), ("control", "mode"), ("stop", "mode"),
                                      ("stop", "stopped"), ("reset_fault", "mode")])
def test_an_unknown_mode_names_the_command_and_the_key(cmd, key):
    with pytest.raises(ReplyError, match=f"the daemon's {cmd} reply gives an unknown mode 'PAUSED' as '{key}'"):
        TYPED[cmd](Scripted(**{cmd: {**WIRE[cmd], key: "PAUSED"}}))


def test_a_result_that_is_not_a_map_names_the_command():
    with pytest.raises(ReplyError, match="the daemon's record reply gives its result as list, not a map"):
        Scripted(record=["/data", 10]).record(1.0)


def test_the_maps_hold_every_key_the_replies_read():
    def wire_keys(kind: type) -> set:  # load_model's model is ModelInfo's keys, at the top of the map
        names = {field.name for field in dataclasses.fields(kind)}
        if "model" in names:
            names = names - {"model"} | {field.name for field in dataclasses.fields(ModelInfo)}
        return names

    kinds = {"set_target": SetTargetReply, "control": ControlReply, "capture_target": CaptureTargetReply,
             "capture_background": CaptureBackgroundReply, "record": RecordReply, "stop": StopReply,
             "load_model": LoadModelReply, "reset_fault": ResetFaultReply}
    assert {cmd: set(WIRE[cmd]) for cmd in kinds} == {cmd: wire_keys(kind) for cmd, kind in kinds.items()}


def test_a_status_reply_error_is_a_reply_error_and_refusals_still_raise_command_failed():
    from tools.client import CommandFailed

    assert issubclass(StatusReplyError, ReplyError)

    class Refusing(AnswersStatus):
        def call(self, cmd, **args):
            raise CommandFailed("no_model", "control needs a model: load_model first")

    with pytest.raises(CommandFailed, match=r"\[no_model\]"):
        Refusing().control()
