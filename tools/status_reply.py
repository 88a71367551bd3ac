"""The daemon's `status` reply as a client reads it (docs/protocol.md, `status`): typed, decoded once.

``StatusReply.from_wire(result)`` turns the reply's result map into frozen values; tools.client's
``Client.status()`` returns one. Keys it does not know are ignored (a newer daemon may send more); those
added to the protocol after its first version may be missing (an older daemon), and their fields then
hold what that daemon's silence means: None where nothing was reported (``image_size``,
``repeated_frames``, ``loop_commands``, ``steal_s``, ``diagnostics``), none (``recent_recordings``,
``warnings``: empty), a model without ``method`` or ``weights_sha256`` (None) and a recording
not ``closing``. A key of the first version
that is missing, or a mode outside the four, is a StatusReplyError. ``dnctl status --json`` prints the map as
sent, not this.

The nested maps are the daemon's own values where the wire is exactly them: daemon.status.ModelInfo
(``model``), RecordingStatus (``recording``) and RecordingResult (``last_recording``, ``recent_recordings``);
``joint`` is a JointReading here. ``diagnostics`` stays the map it is on the wire: each backend's own figures.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, Optional

from daemon.loop_values import Mode
from daemon.status import ModelInfo, RecordingResult, RecordingStatus
from tools.replies import ReplyError


class StatusReplyError(ReplyError):
    """A `status` reply without a key every daemon sends, or with a value of another kind (the ReplyError of
    `status`: tools.replies types the other commands' replies)."""


@dataclass(frozen=True)
class JointReading:
    """The joint state the loop read last, one value per actuator (M = ``num_actuators``): position rad,
    velocity rad/s, torque Nm (estimated from the motor current)."""

    position: tuple[float, ...]
    velocity: tuple[float, ...]
    torque: tuple[float, ...]


@dataclass(frozen=True)
class StatusReply:
    """One `status` reply.

    mode: the daemon's Mode; fault: why it is in FAULT (None outside it). cycle: cycles run; time: s on
    the daemon clock; clock: "realtime" or "lockstep". rate_hz: configured; measured_hz: cycles per real
    second over the last window. overruns: deadline slots skipped since start; repeated_frames: cycles
    that found the camera frame of the cycle before; loop_commands: commands handed to the control loop
    since start. lateness_ms_p99, cycle_ms_p99: ms, last window. steal_s: s of CPU time the hypervisor gave
    to other guests since the loop opened (0 on bare metal). healthy: a cycle finished within
    ``daemon.watchdog_stall_s`` (or a reset_fault is reopening the devices).
    num_actuators: M; tau_max: (M,) Nm; actuator_models: M names. camera, motors: backend types; scene: the
    simulated scene (None off the simulation). image_size: S, the side of the binary images. has_background,
    has_target (``target`` on the wire): captured, stored. model: the loaded model or None. recording: the
    recording running, else the newest one still closing, or None. last_recording: the recording that ended
    last once its dataset is closed, or None; recent_recordings: the last few closed
    (daemon.recording.RECENT_RECORDINGS), the last closed first. joint: the last joint reading (None in
    FAULT). diagnostics: ``camera`` and ``motors``, each its backend's own figures as a map, or None where
    it has none. warnings: what needs a look, as of the daemon's last check. source: what the frames come
    from, as a recording's metadata says it (the sim scene, "fake" or "hardware"); perception: the daemon's
    ``[perception]`` settings as a map; max_message_bytes: its daemon.max_message_bytes (each None from a
    daemon before them). protocol: 1; version: dnctl's; pid: the daemon's.
    """

    mode: Mode
    fault: Optional[str]
    cycle: int
    time: float
    clock: str
    rate_hz: float
    measured_hz: float
    overruns: int
    lateness_ms_p99: float
    cycle_ms_p99: float
    healthy: bool
    num_actuators: int
    tau_max: tuple[float, ...]
    actuator_models: tuple[str, ...]
    camera: str
    motors: str
    scene: Optional[str]
    has_background: bool
    has_target: bool
    model: Optional[ModelInfo]
    recording: Optional[RecordingStatus]
    last_recording: Optional[RecordingResult]
    joint: Optional[JointReading]
    protocol: int
    version: str
    pid: int
    # added to the protocol since its first version: a daemon from before one sends none
    image_size: Optional[int] = None
    repeated_frames: Optional[int] = None
    loop_commands: Optional[int] = None
    steal_s: Optional[float] = None
    recent_recordings: tuple[RecordingResult, ...] = ()
    diagnostics: Optional[Mapping[str, Any]] = None
    warnings: tuple[str, ...] = ()
    source: Optional[str] = None
    perception: Optional[Mapping[str, Any]] = None
    max_message_bytes: Optional[int] = None

    @classmethod
    def from_wire(cls, result: Mapping[str, Any]) -> "StatusReply":
        """The reply's ``result`` map, typed (see the module's docstring for unknown and missing keys)."""
        try:
            return cls(
                mode=_mode(result["mode"]), fault=result["fault"], cycle=result["cycle"], time=result["time"],
                clock=result["clock"], rate_hz=result["rate_hz"], measured_hz=result["measured_hz"],
                overruns=result["overruns"], lateness_ms_p99=result["lateness_ms_p99"],
                cycle_ms_p99=result["cycle_ms_p99"], healthy=result["healthy"],
                num_actuators=result["num_actuators"], tau_max=tuple(result["tau_max"]),
                actuator_models=tuple(result["actuator_models"]), camera=result["camera"],
                motors=result["motors"], scene=result["scene"], has_background=result["has_background"],
                has_target=result["target"], model=_nested(ModelInfo, result["model"], "model"),
                recording=_nested(RecordingStatus, result["recording"], "recording"),
                last_recording=_nested(RecordingResult, result["last_recording"], "last_recording"),
                joint=_joint(result["joint"]), protocol=result["protocol"], version=result["version"],
                pid=result["pid"],
                image_size=result.get("image_size"), repeated_frames=result.get("repeated_frames"),
                loop_commands=result.get("loop_commands"), steal_s=result.get("steal_s"),
                recent_recordings=tuple(_nested(RecordingResult, entry, "recent_recordings")
                                        for entry in result.get("recent_recordings", ())),
                diagnostics=result.get("diagnostics"), warnings=tuple(result.get("warnings", ())),
                source=result.get("source"), perception=result.get("perception"),
                max_message_bytes=result.get("max_message_bytes"))
        except KeyError as missing:
            raise StatusReplyError(f"the daemon's status reply has no {missing}") from None


def _mode(value) -> Mode:
    try:
        return Mode(value)
    except ValueError:
        raise StatusReplyError(f"the daemon's status reply gives an unknown mode {value!r}") from None


def _joint(value: Optional[Mapping[str, Any]]) -> Optional[JointReading]:
    if value is None:
        return None
    return JointReading(**{name: tuple(values) for name, values in _known(JointReading, value, "joint").items()})


def _nested(kind: type, value: Optional[Mapping[str, Any]], key: str) -> Any:
    """``value`` (a map or nil) as a ``kind``, from the keys it has fields for."""
    return None if value is None else kind(**_known(kind, value, key))


def _known(kind: type, wire: Mapping[str, Any], key: str) -> dict:
    """The entries of the map ``wire`` (at ``key`` in the reply) that the dataclass ``kind`` has fields
    for; StatusReplyError naming the first field without a default that ``wire`` lacks."""
    if not isinstance(wire, Mapping):
        raise StatusReplyError(f"the daemon's status reply gives {key} as {type(wire).__name__}, not a map")
    fields = dataclasses.fields(kind)
    for field in fields:
        if field.name not in wire and field.default is dataclasses.MISSING:
            raise StatusReplyError(f"the daemon's status reply has no {key + '.' + field.name!r}")
    return {field.name: wire[field.name] for field in fields if field.name in wire}
