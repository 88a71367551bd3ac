"""RECORD as the loop runs it: a RecordSession (one recording: its policy, its writer and its counts) and
the wiring that makes one around daemon.recorder's Recorder and drivers.excitation's RandomTorque (the
dataset side is the perception owner's; this module only connects it to the loop).

``RecordingFactory.create(minutes, out_dir)`` runs on the command thread: it makes the dataset directory
name, starts the Recorder (file I/O, never on the control thread) and returns the session the loop then
runs. Frames: ``daemon.protocol.recording_frames`` (``max(1, round(minutes * 60 * rate_hz))``).
The loop hands each RECORD cycle to ``RecordSession.take`` and, once it ends, closes it with
``RecordSession.close`` off the control thread.
"""
from __future__ import annotations

import errno
import logging
import os
import shutil
import threading
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Optional, Protocol

from daemon.policy import Policy, RandomTorquePolicy
from daemon.protocol import recording_frames
from daemon.recorder import Recorder, RecordingSummary, describe_recording, make_random_torque
from daemon.sandbox import private_tmp_refusal, read_only_refusal
from daemon.status import RecordingResult, RecordingStatus  # what status reports of a recording
from model.recording_format import FrameRecord, RecordLayout, recording_bytes

log = logging.getLogger("dnctl.recording")


class FrameWriter(Protocol):
    """What RECORD hands frames to (daemon.recorder.Recorder has this shape): ``submit`` never blocks and
    returns False when the frame was dropped; ``failure()`` is "" while the writer is healthy, else why it
    stopped writing (disk full, I/O error); ``stop()`` flushes, closes and returns its RecordingSummary."""

    def submit(self, record) -> bool: ...

    def failure(self) -> str: ...

    def stop(self) -> RecordingSummary: ...


def _nothing() -> None:
    pass


class RecordSession:
    """One recording: the random-torque policy, the writer, how many frames, and how a frame is made.

    make_record(frame_index, percept, state, applied: AppliedCommand) -> what ``writer.submit`` takes;
    frame_index is the schedule slot since the recording started, so a skipped slot shows as a gap.
    before_submit: called before every submit; with a virtual clock it waits (real time) until the writer
    has room, so a lockstep recording drops nothing; under a real clock it is None, a no-op (a full queue
    then drops the frame and counts it).
    """

    def __init__(self, path: str, total_frames: int, policy: Policy, writer: FrameWriter,
                 make_record: Callable, progress_every: int, before_submit: Optional[Callable[[], None]] = None):
        self.path = path
        self.total = int(total_frames)
        self.policy = policy
        self.writer = writer
        self.make_record = make_record
        self.progress_every = max(1, int(progress_every))
        self.before_submit = before_submit or _nothing  # set up once: no test per frame
        self.frames = 0
        self.dropped = 0
        self.held = 0  # of the dropped: cycles whose motor state was held (a lost reply) or frame repeated
        self.start_time = 0.0
        self.last_frame_number: Optional[int] = None  # of the last record handed to the writer

    def status(self, closing: bool = False) -> RecordingStatus:
        return RecordingStatus(self.path, self.frames, self.total, self.dropped, closing)

    @property
    def done(self) -> bool:
        return self.frames >= self.total

    @property
    def progress_due(self) -> bool:
        """A record_progress event is due (about once a second, and at the end)."""
        return self.frames % self.progress_every == 0 or self.done

    def take(self, slot: int, percept, state, applied) -> str:
        """One RECORD cycle (control thread): hand its frame to the writer as schedule slot ``slot``, or count
        it dropped. A repeated motor state, or a frame this recording already has, is not data: it leaves a
        gap (training splits segments there). Returns "" or, when the writer has failed, why (its
        ``failure()``): the recording must end, and this cycle does not count."""
        if state.held or percept.frame_number == self.last_frame_number:
            self.held += 1
            self.dropped += 1
        else:
            self.last_frame_number = percept.frame_number
            record = self.make_record(slot, percept, state, applied)
            self.before_submit()
            if not self.writer.submit(record):
                self.dropped += 1
                failure = self.writer.failure()  # asked on a drop only: drops are rare
                if failure:
                    return failure
        self.frames += 1
        return ""

    def close(self, complete: bool) -> tuple[RecordingResult, RecordingSummary]:
        """Stop the writer (flush, fsync, closed.json: never on the control thread) and return the result and
        the writer's summary. What is on disk is as the writer counts it (after a writer failure it discards
        what it had accepted); a writer that fails to close leaves the session's own counts."""
        try:
            summary = self.writer.stop()
        except Exception as error:
            log.exception("closing the dataset %s failed", self.path)
            # the writer's own drops only: the held cycles are added to the result's below, as always
            summary = RecordingSummary(path=str(self.path), frames=self.frames - self.dropped,
                                       dropped=self.dropped - self.held, duration_s=0.0, gaps=0,
                                       error=f"{type(error).__name__}: {error}")
        # Complete: it ran to its end and the writer wrote everything it was given (a writer that failed on
        # the frames still queued when the last one was handed over has an error).
        result = RecordingResult(path=self.path, frames=int(summary.frames),
                                 dropped=int(summary.dropped) + self.held, complete=complete and not summary.error)
        return result, summary


def _not_writable(directory: Path) -> PermissionError:
    """The daemon may run as another user than the client's (systemd's ``dnctl``), and under systemd sees
    most of the file system read-only: say which, and how to give it the directory."""
    import grp
    import pwd

    read_only = read_only_refusal(directory)
    if read_only:
        return PermissionError(errno.EROFS, read_only, str(directory))
    try:
        user = pwd.getpwuid(os.geteuid()).pw_name
        group = grp.getgrgid(os.getegid()).gr_name
    except KeyError:
        user, group = str(os.geteuid()), str(os.getegid())
    return PermissionError(errno.EACCES, f"not writable by the daemon, which runs as user {user}: give it to "
                                         f"the daemon's group (`chgrp {group} {directory} && chmod g+rwxs "
                                         f"{directory}`), or leave out the directory for the daemon's own",
                           str(directory))


def _check_room(directory: Path, frames: int, layout: RecordLayout, minutes: float) -> None:
    """Refuse a recording the disk has no room for now: it would fill the disk and end short, where a
    shorter one would be whole. (Room that goes while it records ends it cleanly: daemon.recorder.)"""
    need = recording_bytes(layout, frames)
    free = shutil.disk_usage(directory).free
    if free < need:
        raise OSError(errno.ENOSPC, f"{free / 1e9:.2f} GB free in {directory}, and {minutes:g} minutes take "
                                    f"{need / 1e9:.2f} GB ({frames} frames of {layout.record_bytes} bytes): "
                                    "record fewer minutes or make room")


# status keeps this many closed recordings (recent_recordings): a client that lost its events finds its own
# there even after others have ended since.
RECENT_RECORDINGS = 8


class RecordingLedger:
    """The recordings that have ended, for status: those whose datasets are still being closed, the one that
    ended last once closed (``last``), and the last RECENT_RECORDINGS closed, the last closed first
    (``recent``). The control thread ends recordings, finisher threads close them, the command thread
    reads status: each change happens under one lock and replaces what it changes whole, so a reader
    without the lock sees before or after, never between. A recording is listed as closed before it stops
    being listed as closing."""

    def __init__(self):
        self._lock = threading.Lock()
        self._closing: tuple[tuple[int, RecordSession], ...] = ()  # (end order, session), oldest first
        self._ended = 0
        self._last_order = 0  # the end order of ``last``: an older one closing later does not replace it
        self.last: Optional[RecordingResult] = None
        self.recent: tuple[RecordingResult, ...] = ()

    def ended(self, session: RecordSession) -> int:
        """``session`` has ended and is being closed; returns its end order (for ``closed``)."""
        with self._lock:
            self._ended += 1
            self._closing = self._closing + ((self._ended, session),)
            return self._ended

    def closed(self, order: int, session: RecordSession, result: RecordingResult) -> None:
        """``session``'s dataset is closed, with ``result``: ``last`` unless one that ended after it (a
        higher ``order``) closed first."""
        with self._lock:
            if order > self._last_order:
                self.last, self._last_order = result, order
            self.recent = (result,) + self.recent[:RECENT_RECORDINGS - 1]
            self._closing = tuple(entry for entry in self._closing if entry[1] is not session)

    def closing(self) -> Optional[RecordSession]:
        """The newest recording still being closed, or None."""
        closing = self._closing
        return closing[-1][1] if closing else None


# How long a lockstep recording waits for room in the writer queue before it counts a drop.
LOCKSTEP_WAIT_S = 10.0


def dataset_path(out_dir: Path, source: str) -> Path:
    """``out_dir/<source>-<UTC time>`` (with -2, -3, ... when taken): a new name, never an existing one."""
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    path = out_dir / f"{source}-{stamp}"
    suffix = 2
    while path.exists():
        path = out_dir / f"{source}-{stamp}-{suffix}"
        suffix += 1
    return path


class RecordingFactory:
    """config: the daemon's Config. loop: the ControlLoop whose devices the recording uses."""

    def __init__(self, config, loop, source: str):
        self._config = config
        self._loop = loop
        self._source = source
        self._lockstep = loop.clock.is_virtual

    @property
    def default_dir(self) -> Path:
        return Path(self._config.daemon.state_dir).absolute() / "recordings"

    def frames_for(self, minutes: float) -> int:
        return recording_frames(minutes, self._config.daemon.rate_hz)

    def create(self, minutes: float, out_dir: str) -> RecordSession:
        directory = (Path(out_dir) if out_dir else self.default_dir).absolute()
        refusal = private_tmp_refusal(directory)
        if refusal:
            raise PermissionError(errno.EACCES, refusal)
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            if error.errno in (errno.EEXIST, errno.ENOTDIR):  # mkdir says only "File exists": say what is wrong
                blocker = next(p for p in (directory, *directory.parents) if p.exists())
                if not blocker.is_dir():
                    raise NotADirectoryError(errno.ENOTDIR, "it is a file, not a directory" if blocker == directory
                                             else f"{blocker} is a file, not a directory", str(blocker)) from None
            if error.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
                raise
            # Name the directory that refused: the nearest one that exists.
            refused = next(parent for parent in directory.parents if parent.exists())
            raise _not_writable(refused) from None
        if not os.access(directory, os.W_OK | os.X_OK):
            raise _not_writable(directory)
        frames = self.frames_for(minutes)
        loop = self._loop
        _check_room(directory, frames, RecordLayout(loop.motors.num_actuators, self._config.perception.size,
                                                    loop.perception.use_depth), minutes)
        path = dataset_path(directory, self._source)
        source = make_random_torque(self._config, loop.motors.tau_max, loop.motors.actuator_models)
        metadata = describe_recording(
            self._config, self._source, frames_planned=frames, minutes=float(minutes),
            tau_max=tuple(source.tau_max.tolist()), dtau_max=tuple(source.dtau_max.tolist()),
            torque_resolution=tuple(source.resolution.tolist()),
            seed=source.seed, actuator_models=tuple(loop.motors.actuator_models),
            motors_tau_max=tuple(loop.motors.tau_max.tolist()), motors_reverse=tuple(loop.motors.reverse),
            motors_zero_offset_rad=tuple(loop.motors.zero_offset_rad),
            camera=self._config.camera.type,
            camera_has_depth=bool(loop.camera.has_depth), clock=loop.clock.name,
            background_captured=bool(loop.perception.has_background))
        recorder = Recorder(path, metadata, self._config.record, background=loop.perception.background)
        recorder.start()
        before_submit = _waiter(recorder, self._config.record.queue_frames) if self._lockstep else None
        return RecordSession(str(path), frames, RandomTorquePolicy(source), recorder, FrameRecord.from_parts,
                             progress_every=round(self._config.daemon.rate_hz), before_submit=before_submit)


def _waiter(recorder: Recorder, capacity: int):
    """Lockstep only: block (real time; virtual time stands still) while the writer queue is full."""
    def wait() -> None:
        deadline = time.monotonic() + LOCKSTEP_WAIT_S
        while recorder.status().queued >= capacity and time.monotonic() < deadline:
            time.sleep(0.001)
    return wait
