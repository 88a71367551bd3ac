"""The sim's Camera and MotorBus: the driver contracts over one shared SimWorld.

Both factories take the world from ``context.shared("sim.world", ...)``, so the camera and the motors of
one daemon see the same physics on the same clock. Reading or writing a device first advances the world
to ``clock.now()``.

The camera delivers frames at ``camera.fps``: frame k is captured at world start + k / fps; a read returns
the newest frame (rendered on first request, the same object until the next capture time).

The motor bus converts torque to Goal Current with the configured calibration (``motors.torque_constant``
and ``torque_offset``, default the model's stall ratio and 0) and quantises it to 2.69 mA units, never
beyond +-tau_max; readings come back quantised like an XM430 (``SimWorld.read_sensors``). The scene defines
the actuators: ``motors.ids`` is not used by the sim (it has no bus addresses), but a ``motors.model``
other than the scene's is refused.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from drivers.base import Camera, Lifecycle, MotorBus
from drivers.config import CameraConfig, MotorsConfig
from drivers.dynamixel.units import torque_model_for
from drivers.errors import ConfigError
from drivers.types import AppliedCommand, CameraFrame, JointState
from sim_backend.scenes import make_world
from sim_backend.world import SimWorld

WORLD_KEY = "sim.world"
# A camera read this close (s) after a capture time sees that capture (float tolerance of lockstep time).
_FRAME_EPS = 1e-6


def shared_world(context) -> SimWorld:
    """The one world of this context (made from ``context.config.sim`` on first use)."""
    config = context.config
    return context.shared(WORLD_KEY, lambda: make_world(config.sim, context.clock,
                                                        current_limit_a=config.motors.current_limit_a))


class SimCamera(Camera):
    """config: width, height, fps, depth (a scene that uses depth always delivers it)."""

    def __init__(self, config: CameraConfig, world: SimWorld, clock):
        super().__init__()
        self._config = config
        self._world = world
        self._clock = clock
        self._frame: CameraFrame | None = None
        self._start = 0.0

    @property
    def has_depth(self) -> bool:
        return self._config.depth or self._world.uses_depth

    @property
    def resolution(self) -> tuple[int, int]:
        return self._config.width, self._config.height

    def empty_scene(self) -> CameraFrame:
        """The world rendered without its object: what capture-background takes in the simulation, where
        nobody can lift the object out of view."""
        self._require(Lifecycle.PASSIVE, Lifecycle.ACTIVE, action="render the empty scene")
        empty = self._world.render_empty(self.resolution, self.has_depth)
        latest = self._frame
        return empty if latest is None else dataclasses.replace(empty, frame_number=latest.frame_number,
                                                                timestamp=latest.timestamp)

    def _connect(self) -> None:
        self._frame = None
        self._start = self._world.time
        self._world.renderer(self.resolution, self.has_depth)  # the background bank, outside any cycle

    def _disconnect(self) -> None:
        self._frame = None

    def _read(self) -> CameraFrame:
        fps = self._config.fps
        index = math.floor((self._clock.now() - self._start) * fps + _FRAME_EPS)
        if self._frame is None or index != self._frame.frame_number:
            capture = self._start + index / fps
            self._world.advance_to(capture)
            self._frame = self._world.render(self.resolution, self.has_depth, frame_number=index,
                                             timestamp=capture)
        return self._frame


class SimMotorBus(MotorBus):
    """config: model (must be the scene's or ""), tau_max (0: the model's), current_limit_a (applied when the
    world is made), torque_constant, torque_offset."""

    def __init__(self, config: MotorsConfig, world: SimWorld, clock):
        super().__init__()
        for model in world.actuator_models:
            if config.model and config.model != model:
                raise ConfigError("motors.model", f"scene {world.scene_name} uses {model}, not {config.model} "
                                  "(leave it empty for the sim)")
        self._config = config
        self._world = world
        self._clock = clock
        # The hardware bus's torque <-> current model: the same rounding, limits and checks.
        self._model = torque_model_for(config, world.actuator_models)

    @property
    def num_actuators(self) -> int:
        return self._world.num_actuators

    @property
    def tau_max(self) -> np.ndarray:
        return self._model.tau_max.copy()

    @property
    def actuator_models(self) -> tuple[str, ...]:
        return self._world.actuator_models

    def _connect(self) -> None:
        self._world.advance_to(self._clock.now())
        self._world.set_torque_enabled(False)

    def _activate(self) -> None:
        self._world.advance_to(self._clock.now())
        self._world.apply_current(np.zeros(self.num_actuators, np.int32))
        self._world.set_torque_enabled(True)

    def _deactivate(self) -> None:
        self._world.advance_to(self._clock.now())
        self._world.set_torque_enabled(False)

    def _disconnect(self) -> None:
        self._world.set_torque_enabled(False)

    def _read(self) -> JointState:
        now = self._clock.now()
        self._world.advance_to(now)
        reading = self._world.read_sensors()
        return JointState(reading.position, reading.velocity, self._model.torque(reading.current_raw),
                          reading.current_raw, now)

    def _write(self, torque: np.ndarray) -> AppliedCommand:
        now = self._clock.now()
        self._world.advance_to(now)  # the previous command holds up to now
        units = self._world.apply_current(self._model.command(torque).astype(np.int32))
        return AppliedCommand(self._model.torque(units), units, now)


def create_camera(config: CameraConfig, context) -> SimCamera:
    return SimCamera(config, shared_world(context), context.clock)


def create_motor_bus(config: MotorsConfig, context) -> SimMotorBus:
    return SimMotorBus(config, shared_world(context), context.clock)
