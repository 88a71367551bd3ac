"""What the control loop reports: the loaded model (ModelInfo), the recording running or closing
(RecordingStatus) and those that ended (RecordingResult), and the snapshot `status` is made from (LoopStatus,
read from any thread; daemon.commands.status_result turns it into the wire map). Light to import (no
recorder, dataset or driver modules): the client decodes its `status` replies into these
(tools.status_reply)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

from daemon.loop_values import Mode


@dataclass(frozen=True)
class ModelInfo:
    """The loaded model as `status` reports it: file, T, M, input channels, image side, the planner's
    initialiser (None where the caller does not name one: a policy without a planner, `dnctl eval`), and
    weights_sha256, a digest of its weights (model.loading.module_weights_sha256: the same trained weights
    in any file; None where not known: a daemon before it, `dnctl eval`). reverse: the motors' directions
    its recordings were made with (model.loading.ModelMetadata.reverse; empty: not said); control is refused
    while the motors turn otherwise. zero_offset_rad: the motors' zeros its recordings were made with (rad;
    ModelMetadata.zero_offset_rad; empty: not said); control is refused while they lie elsewhere."""

    path: str
    horizon: int
    num_actuators: int
    channels: int
    image_size: int
    method: Optional[str] = None
    weights_sha256: Optional[str] = None
    reverse: tuple[bool, ...] = ()
    zero_offset_rad: tuple[float, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "reverse", tuple(bool(r) for r in self.reverse))  # a list on the wire
        object.__setattr__(self, "zero_offset_rad", tuple(float(v) for v in self.zero_offset_rad))


@dataclass(frozen=True)
class RecordingStatus:
    """The recording in progress: frames handed to the writer so far of ``total``; ``dropped`` of them.
    ``closing``: it has ended and its dataset is being closed (``last_recording`` follows)."""

    path: str
    frames: int
    total: int
    dropped: int
    closing: bool = False


@dataclass(frozen=True)
class RecordingResult:
    """A finished recording: ``frames`` written to disk, ``dropped`` not written (the writer's drops plus
    the cycles whose motor state was only held, a lost reply, or whose camera frame repeated);
    ``complete``: it reached its frame count (not stopped or faulted) and the writer wrote everything it
    was given without an error."""

    path: str
    frames: int
    dropped: int
    complete: bool


@dataclass(frozen=True)
class LoopStatus:
    """A snapshot for `status` (read from any thread). Times: loop clock s; rates Hz; figures ms."""

    mode: Mode
    fault: Optional[str]
    cycle: int
    time: float
    overruns: int
    repeated_frames: int
    commands: int  # actions handed to the control thread through its Mailbox since the loop was made
    measured_hz: float
    lateness_ms_p99: float
    cycle_ms_p99: float
    steal_s: float  # hypervisor steal since the loop opened, all CPUs (0 on bare metal)
    has_background: bool
    has_target: bool
    model: Optional[ModelInfo]
    recording: Optional[RecordingStatus]
    last_recording: Optional[RecordingResult]
    recent_recordings: tuple[RecordingResult, ...]  # the last closed first, up to recording.RECENT_RECORDINGS
    state: Any
    camera_diagnostics: Any = None  # the backends' own health figures (Device.diagnostics), or None
    motors_diagnostics: Any = None
    warnings: tuple[str, ...] = ()  # the devices' warnings at the last check (daemon.health, once a second)
