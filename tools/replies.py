"""The replies of the daemon's commands besides `status` (docs/protocol.md, Commands), typed, as a client reads
them; `status` has its own module (tools.status_reply.StatusReply).

Each reply is a frozen dataclass whose ``from_wire(result)`` takes the reply's ``result`` map;
tools.client's typed methods (``Client.load_model(path)`` and the rest) return them. As for StatusReply,
keys it does not know are ignored (a newer daemon may send more); a key added to the protocol after its
first version may be missing (an older daemon), and its field then holds None (``load_model``'s ``method``
and ``beats_copy``, ``capture_background``'s ``kept``). A key of the first version that is missing, a result
that is not a map, or a mode outside the four is a ReplyError naming the command and the key.

Like tools.status_reply this imports no numpy, drivers or recorder: `dnctl stop` starts fast.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Optional

from daemon.loop_values import Mode
from daemon.status import ModelInfo
from drivers.errors import DnctlError


class ReplyError(DnctlError):
    """A command's reply without a key every daemon sends, not a map, or with a mode outside the four
    (tools.status_reply.StatusReplyError is this for `status`). Values are taken as sent."""


class _Reply:
    """One command's result map, read key by key: a missing key or an unknown mode is a ReplyError that
    names the command and the key."""

    def __init__(self, cmd: str, result: Any):
        if not isinstance(result, Mapping):
            raise ReplyError(f"the daemon's {cmd} reply gives its result as {type(result).__name__}, not a map")
        self.cmd, self.result = cmd, result

    def __getitem__(self, key: str) -> Any:
        try:
            return self.result[key]
        except KeyError:
            raise ReplyError(f"the daemon's {self.cmd} reply has no {key!r}") from None

    def get(self, key: str) -> Any:
        """A key added since the protocol's first version: None from a daemon before it."""
        return self.result.get(key)

    def mode(self, key: str) -> Mode:
        value = self[key]
        try:
            return Mode(value)
        except ValueError:
            raise ReplyError(f"the daemon's {self.cmd} reply gives an unknown mode {value!r} "
                             f"as {key!r}") from None


@dataclass(frozen=True)
class SetTargetReply:
    """`set_target`: pixels, the object pixels of the stored target; control, whether control runs toward
    it (False: only stored, in RECORD or FAULT or without a model); mode, the daemon's Mode after it."""

    pixels: int
    control: bool
    mode: Mode

    @classmethod
    def from_wire(cls, result: Mapping[str, Any]) -> "SetTargetReply":
        reply = _Reply("set_target", result)
        return cls(pixels=reply["pixels"], control=reply["control"], mode=reply.mode("mode"))


@dataclass(frozen=True)
class ControlReply:
    """`control`: mode, the daemon's Mode after it (CONTROL)."""

    mode: Mode

    @classmethod
    def from_wire(cls, result: Mapping[str, Any]) -> "ControlReply":
        return cls(mode=_Reply("control", result).mode("mode"))


@dataclass(frozen=True)
class CaptureTargetReply:
    """`capture_target`: png, the current S x S binary image as a 0/255 grey PNG (a `set_target`
    argument); frame_number, the camera frame it was made from."""

    png: bytes
    frame_number: int

    @classmethod
    def from_wire(cls, result: Mapping[str, Any]) -> "CaptureTargetReply":
        reply = _Reply("capture_target", result)
        return cls(png=reply["png"], frame_number=reply["frame_number"])


@dataclass(frozen=True)
class CaptureBackgroundReply:
    """`capture_background`: frame_number, the frame that became the background; kept, the file it is kept
    in for the next start (``<daemon.state_dir>/background.png``), None where it could not be written (the
    background is in use all the same) or from a daemon before ``kept``."""

    frame_number: int
    kept: Optional[str] = None

    @classmethod
    def from_wire(cls, result: Mapping[str, Any]) -> "CaptureBackgroundReply":
        reply = _Reply("capture_background", result)
        return cls(frame_number=reply["frame_number"], kept=reply.get("kept"))


@dataclass(frozen=True)
class RecordReply:
    """`record`: path, the dataset the recording writes; frames, the number it will hold (read it from
    here: ``max(1, round(minutes * 60 * rate_hz))``)."""

    path: str
    frames: int

    @classmethod
    def from_wire(cls, result: Mapping[str, Any]) -> "RecordReply":
        reply = _Reply("record", result)
        return cls(path=reply["path"], frames=reply["frames"])


@dataclass(frozen=True)
class StopReply:
    """`stop`: mode, the daemon's Mode after it; stopped, the Mode before (a retried stop: IDLE)."""

    mode: Mode
    stopped: Mode

    @classmethod
    def from_wire(cls, result: Mapping[str, Any]) -> "StopReply":
        reply = _Reply("stop", result)
        return cls(mode=reply.mode("mode"), stopped=reply.mode("stopped"))


@dataclass(frozen=True)
class LoadModelReply:
    """`load_model`: model, the loaded model as `status` reports it (daemon.status.ModelInfo; its ``method``
    the initialiser it plans with, None from a daemon before ``method``; ``weights_sha256`` None from a daemon
    before it); perception_matches, the model was trained with the daemon's perception settings; beats_copy,
    its held-out chamfer is below copying the current image's (None for a model without held-out figures, or
    from a daemon before ``beats_copy``); warnings, what the daemon says about the model while it is loaded
    (empty from a daemon before them)."""

    model: ModelInfo
    perception_matches: bool
    beats_copy: Optional[bool] = None
    warnings: tuple[str, ...] = ()

    @classmethod
    def from_wire(cls, result: Mapping[str, Any]) -> "LoadModelReply":
        reply = _Reply("load_model", result)
        model = ModelInfo(path=reply["path"], horizon=reply["horizon"], num_actuators=reply["num_actuators"],
                          channels=reply["channels"], image_size=reply["image_size"], method=reply.get("method"),
                          weights_sha256=reply.get("weights_sha256"), reverse=reply.get("reverse") or (),
                          zero_offset_rad=reply.get("zero_offset_rad") or ())
        return cls(model=model, perception_matches=reply["perception_matches"], beats_copy=reply.get("beats_copy"),
                   warnings=tuple(str(w) for w in reply.get("warnings") or ()))


@dataclass(frozen=True)
class ResetFaultReply:
    """`reset_fault`: mode, the daemon's Mode after it: IDLE, or FAULT when a device still fails (the new
    reason is `status`'s ``fault``)."""

    mode: Mode

    @classmethod
    def from_wire(cls, result: Mapping[str, Any]) -> "ResetFaultReply":
        return cls(mode=_Reply("reset_fault", result).mode("mode"))
