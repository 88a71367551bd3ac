"""RECORD mode: its random-torque policy made from the config (drivers.excitation.RandomTorque), and the recorder
that writes frames off the control thread.

Recorder: the control thread calls ``submit(record)`` (never blocks: a full queue drops the record, counts
it and returns False); a writer thread appends records to a recording (model.recording_writer), fsyncing
about once a second. ``stop()`` drains the queue, closes the recording (closed.json) and returns a
RecordingSummary, so a SIGTERM that ends with stop() loses nothing; a kill -9 loses only the records still
queued (the queue holds at most ``record.queue_frames``; in steady state the writer keeps it near empty).
"""
from __future__ import annotations

import importlib.metadata
import logging
import platform
import queue
import secrets
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from daemon.config import RecordConfig, to_table
from drivers.config import CURRENT_UNIT_A, MODEL_TORQUE_CONSTANT
from drivers.dynamixel.units import per_actuator
from drivers.errors import DnctlError, LifecycleError
from drivers.excitation import RandomTorque
from model.recording_format import CloseSummary, DatasetError, FrameRecord, RecordLayout
from model.recording_metadata import RecordingMetadata
from model.recording_writer import DatasetWriter, require_new_recording_dir

log = logging.getLogger("dnctl.recorder")

# stop() gives a hung writer (a stalled disk) this long. Under the unit's TimeoutStopSec=30: a stop by
# systemd still writes the summary (the error names the hung writer) before its SIGKILL would come.
STOP_TIMEOUT_S = 20.0
# A queue still full this long after it filled means the writer is stuck (a stalled disk): the recording ends
# then, instead of driving the robot on while every frame is dropped. It fills only after queue_frames of
# lag (8.5 s at the default), so a slow fsync never trips it.
WRITER_STALL_S = 2.0

VERSIONED_PACKAGES = ("dnctl", "numpy", "opencv-python-headless", "pymunk", "torch", "pyzmq", "msgpack",
                      "dynamixel-sdk", "pyrealsense2")


def record_limits(config, tau_max_motors) -> tuple[np.ndarray, float]:
    """The RECORD limits: (tau_max (M,), dtau_max) Nm from ``config.record``, else the motors' tau_max
    (0.2 Nm for W350 scenes, 0.3 Nm for cloth's W210) and 0.1 Nm/frame."""
    motors = np.asarray(tau_max_motors, np.float64).reshape(-1)
    tau = np.full_like(motors, config.record.tau_max) if config.record.tau_max > 0 else motors
    return np.minimum(tau, motors), float(config.record.dtau_max)


def torque_resolution(motors, actuator_models) -> np.ndarray:
    """(M,) Nm per Goal Current unit (2.69 mA x torque constant) of the motors in ``motors`` (MotorsConfig):
    the grid RandomTorque draws on when ``record.quantise`` is set."""
    models = tuple(actuator_models)
    if motors.torque_constant:
        k = per_actuator(motors.torque_constant, len(models), 0.0, "motors.torque_constant")
    else:  # per model, so that a mixed set gets each its own (the bus refuses mixed models, a recorder need not)
        k = np.array([MODEL_TORQUE_CONSTANT[model] for model in models])
    return k * CURRENT_UNIT_A


def make_random_torque(config, tau_max_motors, actuator_models) -> RandomTorque:
    """The RECORD policy of ``config`` for motors with ``tau_max_motors`` (M,) Nm and ``actuator_models``:
    limits from record_limits(), seed ``record.seed`` (a fresh one from the OS where it is negative: its
    ``seed`` says which), on the current grid when ``record.quantise``."""
    tau, dtau = record_limits(config, tau_max_motors)
    resolution = torque_resolution(config.motors, actuator_models) if config.record.quantise else 0.0
    seed = config.record.seed if config.record.seed >= 0 else secrets.randbits(31)
    return RandomTorque(tau, dtau, seed=seed, resolution=resolution)


def software_versions() -> dict:
    """Installed versions of Python and the packages that shape a recording (absent ones are skipped)."""
    versions = {"python": sys.version.split()[0]}
    for name in VERSIONED_PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return versions


def describe_recording(config, source: str, **fields) -> RecordingMetadata:
    """The self-description of a recording made under ``config``: source (scene name, "fake" or
    "hardware"), the whole config, its perception settings and rate, the software versions and the host;
    ``fields``: the other RecordingMetadata fields (the RECORD limits, seed, devices...)."""
    return RecordingMetadata(source=source, config=to_table(config), perception=config.perception,
                             rate_hz=float(config.daemon.rate_hz), versions=software_versions(),
                             host=platform.node(), **fields)


@dataclass(frozen=True)
class RecorderStatus:
    """Live counters. submitted: accepted into the queue; written: on disk; dropped: not written (refused
    by submit: queue full or writer failed; or accepted and discarded after the writer failed); queued:
    waiting; error: the writer's failure, "" while healthy."""

    submitted: int
    written: int
    dropped: int
    queued: int
    error: str


@dataclass(frozen=True)
class RecordingSummary:
    """What stop() returns. frames: records written; dropped: records not written (refused by submit(), or
    accepted and discarded after a writer failure);
    duration_s: first to last frame timestamp; gaps: jumps in frame_index among written records."""

    path: str
    frames: int
    dropped: int
    duration_s: float
    gaps: int
    error: str


_STOP = object()


class Recorder:
    """Writes FrameRecords to a new recording at ``path`` on its own thread.

    metadata: what the recording says about itself (describe_recording()). background: optional (S, S) uint8
    background frame.
    The recording's files are created with the first record (its layout comes from the record's shapes).
    """

    def __init__(self, path, metadata: RecordingMetadata, config: RecordConfig,
                 background: Optional[np.ndarray] = None):
        self.path = Path(path)
        self.metadata = metadata
        self.config = config
        self.background = background
        self._queue: queue.Queue = queue.Queue(maxsize=config.queue_frames)
        self._thread: Optional[threading.Thread] = None
        self._layout: Optional[RecordLayout] = None
        self._submitted = 0
        self._dropped = 0      # refused by submit(): counted on the caller's thread only
        self._discarded = 0    # accepted, then thrown away after a writer failure: the writer thread only
        self._written = 0
        self._gaps = 0
        self._first_time: Optional[float] = None
        self._last_time: Optional[float] = None
        self._error = ""
        self._stopped = False
        self._summary: Optional[RecordingSummary] = None
        self._full_since: Optional[float] = None  # when submit() first found the queue full, this stretch

    def start(self) -> "Recorder":
        """Check the path and start the writer thread. Raises DatasetError if ``path`` is not new."""
        if self._thread is not None:
            raise LifecycleError("Recorder.start: already started")
        require_new_recording_dir(self.path)  # here too: the writer opens on its own thread, too late to refuse
        self._thread = threading.Thread(target=self._run, name="dnctl-recorder", daemon=True)
        self._thread.start()
        return self

    def submit(self, record: FrameRecord) -> bool:
        """Queue ``record`` for writing. Never blocks. False: dropped (queue full, writer failed, bad shape or
        stopped), and counted."""
        if self._error or self._stopped or self._thread is None:
            self._dropped += 1
            return False
        if self._layout is None:
            self._layout = RecordLayout.of(record)
        try:
            self._layout.check(record)
            self._queue.put_nowait(record)
        except (queue.Full, DatasetError) as error:
            if isinstance(error, DatasetError):
                self._error = str(error)
            else:
                self._note_full()
            self._dropped += 1
            return False
        self._full_since = None
        self._submitted += 1
        return True

    def _note_full(self) -> None:
        """A record refused by a full queue: past WRITER_STALL_S of it, the writer counts as failed."""
        now = time.monotonic()
        if self._full_since is None:
            self._full_since = now
        elif now - self._full_since > WRITER_STALL_S:
            self._error = (f"the writer took no record for {now - self._full_since:.1f} s with its queue of "
                           f"{self._queue.maxsize} frames full (a stalled disk?): what was written stays readable")

    def failure(self) -> str:
        """"" while the writer is healthy, else why it stopped writing (the loop then ends the recording)."""
        return self._error

    def status(self) -> RecorderStatus:
        return RecorderStatus(self._submitted, self._written, self.dropped, self._queue.qsize(), self._error)

    @property
    def dropped(self) -> int:
        """Records not written: refused by submit() plus those discarded after a writer failure."""
        return self._dropped + self._discarded

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> RecordingSummary:
        """Write everything queued, close the recording and return its summary. Idempotent."""
        if self._summary is not None:
            return self._summary
        self._stopped = True
        if self._thread is not None:
            started = time.monotonic()
            try:  # the queue may be full: wait (bounded) for the writer to take records
                self._queue.put(_STOP, timeout=timeout_s)
            except queue.Full:
                pass  # a hung writer: reported below, stop() must not hang with it
            self._thread.join(max(0.0, timeout_s - (time.monotonic() - started)))
            if self._thread.is_alive():
                self._error = self._error or f"the writer did not finish within {timeout_s} s"
        duration = (self._last_time - self._first_time) if self._first_time is not None else 0.0
        self._summary = RecordingSummary(path=str(self.path), frames=self._written, dropped=self.dropped,
                                         duration_s=round(duration, 4), gaps=self._gaps, error=self._error)
        return self._summary

    # --- the writer thread ----------------------------------------------------------------------------
    def _run(self) -> None:
        writer: Optional[DatasetWriter] = None
        last_index: Optional[int] = None
        in_hand = False  # a record taken from the queue and not yet written
        try:
            while True:
                try:
                    item = self._queue.get(timeout=self.config.fsync_s)
                except queue.Empty:
                    if self._stopped:  # stop() could not queue _STOP (a full queue, a writer that hung)
                        break
                    if writer is not None:
                        writer.sync()  # idle: make what is written durable on schedule
                    continue
                if item is _STOP:
                    break
                in_hand = True
                if writer is None:
                    writer = DatasetWriter(self.path, self._layout, self.metadata, self.background,
                                           fsync_s=self.config.fsync_s).open()
                writer.append(item, dropped=self.dropped)
                self._written += 1
                in_hand = False
                if last_index is not None and item.frame_index != last_index + 1:
                    self._gaps += 1
                last_index = item.frame_index
                if self._first_time is None:
                    self._first_time = item.timestamp
                self._last_time = item.timestamp
                writer.sync_if_due()  # after the record is counted: a failed fsync does not unwrite it
        except Exception as error:  # any failure ends the recording and says why; it never dies silently
            self._error = str(error) if isinstance(error, (DnctlError, OSError)) else \
                f"{type(error).__name__}: {error}"
            self._discarded += int(in_hand)
            self._drain()
        finally:
            if writer is not None:
                try:
                    writer.close(CloseSummary(dropped=self.dropped, gaps=self._gaps, error=self._error,
                                              submitted=self._submitted))
                except OSError as error:  # after an error of its own too: say that closed.json is missing
                    log.error("recording %s: closing it failed (%s); closed.json is missing, the frames written "
                              "stay readable", self.path, error)
                    self._error = self._error or f"closing {self.path}: {error}"

    def _drain(self) -> None:
        """After a writer failure: count what is still queued as discarded, until stop() (its _STOP, or its
        flag once the queue is empty)."""
        while True:
            try:
                item = self._queue.get(timeout=self.config.fsync_s)
            except queue.Empty:
                if self._stopped:
                    return
                continue
            if item is _STOP:
                return
            self._discarded += 1
