"""What the control loop reports: the loaded model (ModelInfo) and the snapshot `status` is made from
(LoopStatus, read from any thread; daemon.commands.status_result turns it into the wire map)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

from daemon.recording import RecordingResult, RecordingStatus
from daemon.records import Mode


@dataclass(frozen=True)
class ModelInfo:
    """The loaded model as `status` reports it: file, T, M, input channels, image side, and the planner's
    initialiser (None where the caller does not name one: a policy without a planner, `dnctl eval`)."""

    path: str
    horizon: int
    num_actuators: int
    channels: int
    image_size: int
    method: Optional[str] = None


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
