"""Minimal in-memory devices: the reference implementation of the contracts, for tests and dry runs.

The fake camera draws a bright square on a dark background that moves with a counter; the fake bus is a
set of frictionless unit-inertia joints integrated on every read. No physics fidelity is intended.
"""
from __future__ import annotations

import time

import numpy as np

from drivers.base import Camera, MotorBus
from drivers.config import CURRENT_UNIT_A, MODEL_TAU_MAX, MODEL_TORQUE_CONSTANT, CameraConfig, MotorsConfig
from drivers.types import AppliedCommand, CameraFrame, JointState

FAKE_TORQUE_CONSTANT = MODEL_TORQUE_CONSTANT["XM430-W350"]  # Nm/A, for the reported current


class FakeCamera(Camera):
    def __init__(self, config: CameraConfig, clock=time.monotonic):
        super().__init__()
        self._config = config
        self._clock = clock
        self._count = 0

    @property
    def has_depth(self) -> bool:
        return self._config.depth

    @property
    def resolution(self) -> tuple[int, int]:
        return self._config.width, self._config.height

    def _connect(self) -> None:
        self._count = 0

    def _disconnect(self) -> None:
        pass

    def _read(self) -> CameraFrame:
        w, h = self.resolution
        color = np.full((h, w, 3), 20, np.uint8)
        x = int((self._count * 7) % w)
        color[h // 2 - 10:h // 2 + 10, max(0, x - 10):x + 10] = 230
        depth = np.full((h, w), 1.0, np.float32) if self.has_depth else None
        self._count += 1
        return CameraFrame(color=color, depth=depth, frame_number=self._count, timestamp=self._clock())


class FakeMotorBus(MotorBus):
    def __init__(self, config: MotorsConfig, clock=time.monotonic):
        super().__init__()
        self._config = config
        self._clock = clock
        m = len(config.ids)
        model = config.model or "XM430-W350"
        self._models = (model,) * m
        self._tau_max = np.full(m, config.tau_max or MODEL_TAU_MAX[model])
        self._position = np.zeros(m)
        self._velocity = np.zeros(m)
        self._torque = np.zeros(m)
        self._last = None
        self.torque_enabled = False

    @property
    def num_actuators(self) -> int:
        return len(self._config.ids)

    @property
    def tau_max(self) -> np.ndarray:
        return self._tau_max.copy()

    @property
    def actuator_models(self) -> tuple[str, ...]:
        return self._models

    def _connect(self) -> None:
        self._last = self._clock()

    def _activate(self) -> None:
        self.torque_enabled = True

    def _deactivate(self) -> None:
        self.torque_enabled = False
        self._torque[:] = 0.0

    def _disconnect(self) -> None:
        self.torque_enabled = False

    def _read(self) -> JointState:
        now = self._clock()
        dt = max(0.0, now - self._last)
        self._last = now
        self._velocity += self._torque * dt
        self._position += self._velocity * dt
        current = np.round(self._torque / FAKE_TORQUE_CONSTANT / CURRENT_UNIT_A).astype(np.int32)
        return JointState(self._position, self._velocity, self._torque, current, now)

    def _write(self, torque: np.ndarray) -> AppliedCommand:
        self._torque = torque.copy()
        current = np.round(torque / FAKE_TORQUE_CONSTANT / CURRENT_UNIT_A).astype(np.int32)
        return AppliedCommand(torque, current, self._clock())


def create_camera(config: CameraConfig, context) -> FakeCamera:
    return FakeCamera(config, clock=context.clock.now)


def create_motor_bus(config: MotorsConfig, context) -> FakeMotorBus:
    return FakeMotorBus(config, clock=context.clock.now)
