"""Values the loop produces: modes, per-cycle timing and records, and events.

A CycleRecord is handed to every sink (telemetry, `dnctl eval`, tests) once per cycle; events are handed to
every event sink when they happen. All are frozen; arrays inside are the read-only ones of the frame.
No numpy at import: the client tools read Mode and the event kinds from here (`dnctl status` starts fast).
"""
from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Optional

if TYPE_CHECKING:  # the loop's values stay free of the recorder's imports (drivers, model) and numpy
    import numpy as np

    from daemon.recorder import RecordingSummary


class Mode(enum.Enum):
    IDLE = "IDLE"          # torque off; frames read and processed
    RECORD = "RECORD"      # random torque, frames written to a dataset
    CONTROL = "CONTROL"    # the control policy toward the target
    FAULT = "FAULT"        # torque off, devices not used until reset_fault


# What a user in FAULT does next, appended to refusals there.
FAULT_HINT = " (`dnctl status` says why; `dnctl reset-fault` once the cause is fixed)"


def back_to_idle_hint(mode: Mode) -> str:
    """What to do first when a command needs IDLE and the daemon is in ``mode``, for a refusal's end."""
    return FAULT_HINT if mode is Mode.FAULT else " (`dnctl stop` first)"

# The state machine: which mode may follow which, a mode itself included where it may (CONTROL -> CONTROL: a
# new target; FAULT -> FAULT: a fault while faulted); ControlLoop._set_mode refuses any other change
# (docs/protocol.md, "Modes").
TRANSITIONS: dict[Mode, frozenset] = {
    Mode.IDLE: frozenset({Mode.RECORD, Mode.CONTROL, Mode.FAULT}),
    Mode.RECORD: frozenset({Mode.IDLE, Mode.FAULT}),
    Mode.CONTROL: frozenset({Mode.IDLE, Mode.CONTROL, Mode.FAULT}),
    Mode.FAULT: frozenset({Mode.IDLE, Mode.FAULT}),
}


@dataclass(frozen=True)
class CycleTiming:
    """Seconds. lateness: wake-up after the deadline, on the loop clock (0 in lockstep). Work durations
    on the real performance counter: read (camera + motors), perception, plan (the policy), write (safety
    filter + motor write), total (wake-up to the end of the write, commands included). cpu: the control
    thread's CPU time over ``total``; ``total - cpu`` is time it was off the CPU (hypervisor steal, another
    thread holding the GIL or the core), which tells a stalled machine from a slow computation."""

    lateness: float
    read: float
    perception: float
    plan: float
    write: float
    total: float
    cpu: float


@dataclass(frozen=True)
class CycleRecord:
    """One cycle.

    index: cycle number since the loop opened. time: the deadline on the loop clock, s. mode: Mode.
    state: JointState read this cycle (None in FAULT). percept: Percept (None in FAULT).
    torque: (M,) float64 Nm applied (zeros while torque is off). torque_on: whether torque was commanded.
    output: the policy's PolicyOutput (None when no policy ran). chamfer: px to the target (None without
    target or frame). target: (S, S) uint8 target mask or None. overruns: cumulative skipped slots.
    """

    index: int
    time: float
    mode: Mode
    state: Any
    percept: Any
    torque: np.ndarray
    torque_on: bool
    output: Any
    chamfer: Optional[float]
    target: Optional[np.ndarray]
    overruns: int
    timing: CycleTiming


@dataclass(frozen=True)
class Event:
    """Base of all events; ``kind`` is the wire name (docs/protocol.md, telemetry events)."""

    kind: ClassVar[str] = ""

    def fields(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@dataclass(frozen=True)
class ModeChanged(Event):
    kind: ClassVar[str] = "mode"
    old: str
    new: str
    reason: str


@dataclass(frozen=True)
class Faulted(Event):
    kind: ClassVar[str] = "fault"
    reason: str
    error: str


@dataclass(frozen=True)
class RecordProgress(Event):
    kind: ClassVar[str] = "record_progress"
    path: str
    frames: int  # RECORD cycles so far, dropped ones included (record_done's frames: those written)
    total: int
    dropped: int


@dataclass(frozen=True)
class RecordDone(Event):
    kind: ClassVar[str] = "record_done"
    path: str
    frames: int
    total: int
    dropped: int
    complete: bool
    summary: RecordingSummary  # the writer's (daemon.recorder); a map on the wire

    def fields(self) -> dict:
        return {**super().fields(), "summary": dataclasses.asdict(self.summary)}


@dataclass(frozen=True)
class TargetSet(Event):
    kind: ClassVar[str] = "target"
    pixels: int


@dataclass(frozen=True)
class ModelLoaded(Event):
    kind: ClassVar[str] = "model"
    path: str
    horizon: int


@dataclass(frozen=True)
class BackgroundCaptured(Event):
    kind: ClassVar[str] = "background"
    frame_number: int


@dataclass(frozen=True)
class Started(Event):
    """Serving begins. ``mode`` and ``fault`` as in status: a device that failed at start-up is already in
    FAULT, and its own fault event went out before any subscriber could have been connected."""
    kind: ClassVar[str] = "started"
    pid: int
    clock: str
    mode: str
    fault: Optional[str]


@dataclass(frozen=True)
class HealthChanged(Event):
    """The devices' warnings (Device.warnings) changed; ``warnings`` holds all of them now (empty: none)."""
    kind: ClassVar[str] = "health"
    warnings: list


@dataclass(frozen=True)
class Stopping(Event):
    kind: ClassVar[str] = "stopping"
    reason: str


class Heartbeat:
    """Real (monotonic) time of the last finished cycle, for the watchdog and status.healthy.

    ``excuse(until)``: the control thread is busy on purpose until at most ``until`` (reset_fault reopening
    the devices, torque off, can take seconds): the age is 0 until then and counts from ``until`` after it,
    so a reconnect that hangs past its bound still stops the systemd watchdog. The next beat() ends it."""

    def __init__(self):
        self._last: Optional[float] = None  # one float assignment: atomic under the GIL

    def beat(self, now: float) -> None:
        self._last = now

    def excuse(self, until: float) -> None:
        self._last = until  # a beat due then: age() reads it as 0 until that time

    def age(self, now: float) -> float:
        last = self._last
        return float("inf") if last is None else max(0.0, now - last)
