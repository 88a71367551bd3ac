"""RECORD wiring: turns a `record` command into a RecordSession around daemon.recorder's Recorder and
RandomTorque (the dataset side is the perception owner's; this module only connects it to the loop).

``RecordingFactory.create(minutes, out_dir)`` runs on the command thread: it makes the dataset directory
name, starts the Recorder (file I/O, never on the control thread) and returns the session the loop then
runs. Frames: ``daemon.protocol.recording_frames`` (``max(1, round(minutes * 60 * rate_hz))``).
"""
from __future__ import annotations

import errno
import os
import time
from datetime import datetime, timezone
from pathlib import Path

from daemon.loop import RecordSession
from daemon.policy import Policy, PolicyOutput
from daemon.protocol import recording_frames
from daemon.recorder import RandomTorque, Recorder, describe_recording, make_random_torque
from model.dataset import FrameRecord

# How long a lockstep recording waits for room in the writer queue before it counts a drop.
LOCKSTEP_WAIT_S = 10.0


class RandomTorquePolicy(Policy):
    """RandomTorque as a loop Policy (RECORD's policy)."""

    def __init__(self, source: RandomTorque):
        self._source = source

    def reset(self) -> None:
        self._source.reset()

    def act(self, percept, state) -> PolicyOutput:
        return PolicyOutput(torque=self._source.next())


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
        directory = Path(out_dir) if out_dir else self.default_dir
        directory.mkdir(parents=True, exist_ok=True)
        if not os.access(directory, os.W_OK | os.X_OK):
            raise PermissionError(errno.EACCES, "not writable", str(directory))
        path = dataset_path(directory, self._source)
        frames = self.frames_for(minutes)
        loop = self._loop
        source = make_random_torque(self._config, loop.motors.tau_max, loop.motors.actuator_models)
        metadata = describe_recording(
            self._config, self._source, frames_planned=frames, minutes=float(minutes),
            tau_max=tuple(source.tau_max.tolist()), dtau_max=tuple(source.dtau_max.tolist()),
            torque_resolution=tuple(source.resolution.tolist()),
            seed=source.seed, actuator_models=tuple(loop.motors.actuator_models),
            motors_tau_max=tuple(loop.motors.tau_max.tolist()), camera=self._config.camera.type,
            camera_has_depth=bool(loop.camera.has_depth), clock="lockstep" if self._lockstep else "realtime",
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
