"""Offline random-torque recordings of a sim scene, without the daemon: for the training benchmark and tests.

The same pieces as RECORD mode, in one thread on a lockstep clock: the sim camera and motor bus (through
the driver registry, like the daemon), model.perception, the RECORD policy (daemon.recorder.RandomTorque)
and model.dataset.DatasetWriter, at ``daemon.rate_hz`` (30 Hz). Each cycle k: sleep until k / rate, read
the camera and the motors, perceive, draw the next random torque, write it, record what the bus applied.
The result is a recording ``model.dataset.open_dataset`` reads like one made by ``dnctl record``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class RecordingRun:
    path: str
    scene: str
    frames: int
    seconds: float


def record_sim(path: str | Path, scene: str, frames: int, seed: int = 0, progress: bool = True,
               overrides: tuple[str, ...] = ()) -> RecordingRun:
    """Record ``frames`` cycles of random torque on ``scene`` into the new directory ``path``.

    seed: of the world and of the random torque. overrides: extra ``section.key=value`` config overrides.
    """
    from tqdm import tqdm

    from daemon.config import load_config
    from daemon.recorder import RandomTorque, record_limits, recording_metadata
    from drivers import registry
    from drivers.clock import LockstepClock
    from model.dataset import DatasetWriter, FrameRecord, RecordLayout
    from model.perception import Perception

    config = load_config(None, [f"sim.scene={scene}", "sim.clock=lockstep", f"sim.seed={seed}",
                                f"record.seed={seed}", *overrides])
    clock = LockstepClock()
    context = registry.BackendContext(config, clock)
    camera = registry.create_camera(config.camera, context)
    bus = registry.create_motor_bus(config.motors, context)
    tau_max, dtau_max = record_limits(config, bus.tau_max, scene)
    policy = RandomTorque(tau_max, dtau_max, seed=config.record.seed)
    perception = Perception(config.perception, use_depth=camera.has_depth)
    metadata = recording_metadata(config, source=scene, tau_max=[float(v) for v in tau_max],
                                  dtau_max=float(dtau_max), generator="bench.sim_recording")
    period = 1.0 / config.daemon.rate_hz
    writer = None
    started = time.monotonic()
    camera.connect()
    bus.connect()
    bus.activate()
    try:
        for k in tqdm(range(frames), desc=f"record {scene}", unit="frame", disable=not progress,
                      dynamic_ncols=True):
            clock.sleep_until(k * period)
            percept = perception.process(camera.read())
            state = bus.read()
            applied = bus.write(policy.next())
            record = FrameRecord.from_parts(k, percept, state, applied)
            if writer is None:
                writer = DatasetWriter(path, RecordLayout.of(record), metadata).open()
            writer.append(record)
    finally:
        bus.deactivate()
        bus.disconnect()
        camera.disconnect()
        if writer is not None:
            writer.close({"dropped": 0})
    return RecordingRun(path=str(path), scene=scene, frames=frames, seconds=time.monotonic() - started)


def joint_angle_range(path: str | Path) -> tuple[float, float]:
    """(min, max) joint position in rad over a recording (a quick look that the object did move)."""
    from model.dataset import open_dataset
    position = np.asarray(open_dataset(path).position)
    return float(position.min()), float(position.max())
