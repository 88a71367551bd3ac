"""What moves behind the emulated motors: a plant the emulator advances with the delivered currents.

A plant is a plain object with ``step(t, goal_current, enabled) -> PlantState``: integrate the physics
over (previous t, t] with the (M,) Goal Current units (int, already clamped to Current Limit) and the (M,)
torque-enabled flags held constant, and return the state at ``t`` (seconds since the emulator started).

Both plants here are built from the simulation's XM430 model (``sim_backend.xm430``: torque constant,
back-EMF speed limit, current limit, gear friction, reflected rotor inertia), imported inside the
emulator process only, so ``drivers`` itself never depends on the simulation:
- ``xm430_plant``: each motor on its own rigid inertia (default, cheap);
- ``scene_plant``: a whole simulated scene (the ``rod`` by default), so the emulated motor swings the
  simulated rod and its states move physically.
A ``PlantSpec`` names the factory, so the emulator process can build it.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass(frozen=True)
class PlantState:
    """position (M,) rad, velocity (M,) rad/s, current (M,) int Present Current units."""

    position: np.ndarray
    velocity: np.ndarray
    current: np.ndarray


class Plant(Protocol):
    def step(self, t: float, goal_current: np.ndarray, enabled: np.ndarray) -> PlantState: ...


class Xm430OnInertia:
    """M independent simulated XM430s, each driving ``load_inertia`` kg m^2 (plus its own reflected rotor
    inertia) with semi-implicit Euler substeps of ``substep_s``."""

    def __init__(self, num_actuators: int, model: str, load_inertia: float = 0.002, substep_s: float = 0.001,
                 initial_position: float = 0.0):
        from sim_backend.xm430 import SimulatedXM430, spec_for

        spec = spec_for(model)
        self._motors = [SimulatedXM430(spec) for _ in range(num_actuators)]
        self._inertia = load_inertia + spec.reflected_inertia
        self._substep_s = substep_s
        self._position = np.full(num_actuators, float(initial_position))
        self._velocity = np.zeros(num_actuators)
        self._t = 0.0

    def step(self, t: float, goal_current: np.ndarray, enabled: np.ndarray) -> PlantState:
        for motor, units, on in zip(self._motors, goal_current, enabled):
            if motor.torque_enabled != bool(on):
                motor.set_torque_enabled(bool(on))
            motor.set_goal_current(int(units))
        span = t - self._t
        if span > 0:
            steps = max(1, int(np.ceil(span / self._substep_s)))
            dt = span / steps
            for k, motor in enumerate(self._motors):
                w, q = float(self._velocity[k]), float(self._position[k])
                for _ in range(steps):
                    w += motor.shaft_torque(w) / self._inertia * dt
                    q += w * dt
                self._velocity[k], self._position[k] = w, q
            self._t = t
        current = np.array([motor.present_current_units for motor in self._motors], dtype=np.int64)
        return PlantState(self._position.copy(), self._velocity.copy(), current)


class ScenePlant:
    """A simulated scene (``sim_backend.scenes.make_world``) on a lockstep clock that follows the emulator's
    time: the emulated motors' currents drive the scene's actuators."""

    def __init__(self, num_actuators: int, model: str, scene: str = "rod", seed: int = 0, physics_hz: int = 600):
        from drivers.clock import LockstepClock
        from sim_backend.config import SimConfig
        from sim_backend.scenes import make_world

        self._clock = LockstepClock(0.0)
        self.world = make_world(SimConfig(scene=scene, seed=seed, physics_hz=physics_hz, clock="lockstep"),
                                self._clock)
        if self.world.num_actuators != num_actuators:
            raise ValueError(f"scene {scene!r} has {self.world.num_actuators} actuators, the emulator "
                             f"{num_actuators} motors")
        if any(m != model for m in self.world.actuator_models):
            raise ValueError(f"scene {scene!r} uses {self.world.actuator_models}, the emulator {model}")

    def step(self, t: float, goal_current: np.ndarray, enabled: np.ndarray) -> PlantState:
        world = self.world
        for motor, on in zip(world.motors, enabled):
            if motor.torque_enabled != bool(on):
                motor.set_torque_enabled(bool(on))
        world.apply_current(np.asarray(goal_current, dtype=np.int64))
        self._clock.sleep_until(t)
        world.advance_to(t)
        reading = world.read_sensors()
        return PlantState(reading.position, reading.velocity, reading.current_raw.astype(np.int64))


def xm430_plant(num_actuators: int, model: str, **kwargs) -> Xm430OnInertia:
    return Xm430OnInertia(num_actuators, model, **kwargs)


def scene_plant(num_actuators: int, model: str, **kwargs) -> ScenePlant:
    return ScenePlant(num_actuators, model, **kwargs)


@dataclass(frozen=True)
class PlantSpec:
    """How the emulator process builds its plant: ``factory`` is "module:callable", called as
    ``callable(num_actuators, model, **kwargs)`` inside the emulator process (so it must be importable)."""

    factory: str = "drivers.dynamixel.plant:xm430_plant"
    kwargs: dict[str, Any] = field(default_factory=dict)

    def build(self, num_actuators: int, model: str) -> Plant:
        module, _, name = self.factory.partition(":")
        return getattr(importlib.import_module(module), name)(num_actuators, model, **self.kwargs)
