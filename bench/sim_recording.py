"""Offline random-torque recordings of a sim scene, without the daemon: for the training benchmark and tests.

The same pieces as RECORD mode, in one thread on a lockstep clock: the sim camera and motor bus (through
the driver registry, like the daemon), model.perception, the RECORD policy (drivers.excitation.RandomTorque)
and model.recording_writer.DatasetWriter, at ``daemon.rate_hz`` (30 Hz). Each cycle k: sleep until k / rate,
read the camera and the motors, perceive, draw the next random torque, write it, record what the bus applied.
The result is a recording ``model.dataset.open_dataset`` reads like one made by ``dnctl record``.

``torque_probes`` replays the same random torque to chosen states and then holds constant torques, so a
trained model's predicted response to -tau_max, 0, +tau_max can be compared with the simulator's own.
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


class _Rig:
    """One sim stack as RECORD mode wires it: lockstep clock, sim camera and motor bus (through the driver
    registry), perception and the RECORD policy, connected and active."""

    def __init__(self, scene: str, seed: int, overrides: tuple[str, ...] = ()):
        from daemon.config import load_config
        from daemon.recorder import record_limits
        from drivers.excitation import RandomTorque
        from drivers import registry
        from drivers.clock import LockstepClock
        from model.perception import Perception

        self.scene = scene
        self.config = load_config(None, [f"sim.scene={scene}", "sim.clock=lockstep", f"sim.seed={seed}",
                                         f"record.seed={seed}", *overrides])
        self.clock = LockstepClock()
        context = registry.BackendContext(self.config, self.clock)
        self.camera = registry.create_camera(self.config.camera, context)
        self.bus = registry.create_motor_bus(self.config.motors, context)
        self.tau_max, self.dtau_max = record_limits(self.config, self.bus.tau_max)
        self.policy = RandomTorque(self.tau_max, self.dtau_max, seed=self.config.record.seed)
        self.perception = Perception(self.config.perception, use_depth=self.camera.has_depth)
        self.period = 1.0 / self.config.daemon.rate_hz
        self.camera.connect()
        self.bus.connect()
        self.bus.activate()

    def sense(self, k: int):
        """Cycle k's percept and joint state (the clock jumps to k / rate first)."""
        self.clock.sleep_until(k * self.period)
        return self.perception.process(self.camera.read()), self.bus.read()

    def close(self) -> None:
        self.bus.deactivate()
        self.bus.disconnect()
        self.camera.disconnect()


def record_sim(path: str | Path, scene: str, frames: int, seed: int = 0, progress: bool = True,
               overrides: tuple[str, ...] = ()) -> RecordingRun:
    """Record ``frames`` cycles of random torque on ``scene`` into the new directory ``path``.

    seed: of the world and of the random torque. overrides: extra ``section.key=value`` config overrides.
    """
    from tqdm import tqdm

    from daemon.recorder import describe_recording
    from model.recording_format import CloseSummary, FrameRecord, RecordLayout
    from model.recording_writer import DatasetWriter

    rig = _Rig(scene, seed, overrides)
    metadata = describe_recording(rig.config, source=scene, tau_max=tuple(float(v) for v in rig.tau_max),
                                  dtau_max=(float(rig.dtau_max),), motors_reverse=tuple(rig.bus.reverse),
                                  motors_zero_offset_rad=tuple(rig.bus.zero_offset_rad),
                                  generator="bench.sim_recording")
    writer = None
    started = time.monotonic()
    try:
        for k in tqdm(range(frames), desc=f"record {scene}", unit="frame", disable=not progress,
                      dynamic_ncols=True):
            percept, state = rig.sense(k)
            applied = rig.bus.write(rig.policy.next())
            record = FrameRecord.from_parts(k, percept, state, applied)
            if writer is None:
                writer = DatasetWriter(path, RecordLayout.of(record), metadata).open()
            writer.append(record)
            writer.sync_if_due()
    finally:
        rig.close()
        if writer is not None:
            # lockstep: every record is written, none dropped and no gap
            writer.close(CloseSummary(dropped=0, gaps=0, error="", submitted=writer.frames))
    return RecordingRun(path=str(path), scene=scene, frames=frames, seconds=time.monotonic() - started)


@dataclass(frozen=True)
class TorqueProbe:
    """What the simulator itself does from one state under several torque sequences.

    frame: t0, the cycle of the state. image: (C, S, S) network input at t0; joint: (M, 3) position,
    velocity, torque at t0. sequences: (K, T, M) Nm, each held from t0 to t0+T-1 (a constant fraction of
    tau_max). outcomes: (K, S, S) uint8, the binary image at t0+T under each sequence.
    """

    frame: int
    image: np.ndarray
    joint: np.ndarray
    sequences: np.ndarray
    outcomes: np.ndarray


def record_or_reuse(path: str | Path, scene: str, frames: int, seed: int = 0, progress: bool = True) -> str:
    """``record_sim`` into ``path`` unless a finished recording (its closed.json) is already there; a
    directory left by an interrupted run is removed first. Returns what happened, for a log line."""
    path = Path(path)
    if (path / "closed.json").exists():
        return "reused"
    if path.exists():
        import shutil
        shutil.rmtree(path)
    run = record_sim(path, scene, frames, seed=seed, progress=progress)
    return f"recorded in {run.seconds:.0f} s"


def torque_probes(scene: str, seed: int, frames, horizon: int, fractions=(-1.0, 0.0, 1.0)) -> list[TorqueProbe]:
    """For each t0 in ``frames``: random torque (the RECORD policy, ``seed``) up to t0, then each constant
    sequence ``fraction * tau_max`` for ``horizon`` frames, in a fresh lockstep world per sequence (the
    lockstep sim is deterministic, so every replay reaches the same state at t0; checked)."""
    from model.perception import network_input

    probes = []
    for t0 in frames:
        image = joint = None
        outcomes, sequences = [], []
        for fraction in fractions:
            rig = _Rig(scene, seed)
            try:
                for k in range(t0):
                    rig.sense(k)
                    rig.bus.write(rig.policy.next())
                percept, state = rig.sense(t0)
                here = network_input(percept)
                joints = np.stack([state.position, state.velocity, state.torque], axis=-1)
                if image is None:
                    image, joint = here, joints
                elif not (np.array_equal(here, image) and np.array_equal(joints, joint)):
                    raise RuntimeError(f"{scene}: two replays of seed {seed} differ at frame {t0} (the lockstep "
                                       "sim is not deterministic)")
                torque = np.asarray(fraction * rig.tau_max, dtype=np.float64)
                for k in range(t0, t0 + horizon):
                    if k > t0:
                        rig.sense(k)
                    rig.bus.write(torque)
                outcomes.append(rig.sense(t0 + horizon)[0].binary.copy())
                sequences.append(np.broadcast_to(torque, (horizon, torque.shape[0])).copy())
            finally:
                rig.close()
        probes.append(TorqueProbe(frame=t0, image=image, joint=joint, sequences=np.stack(sequences),
                                  outcomes=np.stack(outcomes)))
    return probes
