"""One explicit registry of backends, keyed by the config's ``type``.

Backends are named by import path and loaded only when chosen, so the simulation path never imports a
vendor SDK and no module registers itself as an import side effect. A backend factory takes its config
section and a ``BackendContext`` (shared state for backends that must share one world, like the sim's
camera and motors) and returns an unconnected device.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Callable

from drivers.base import Camera, MotorBus
from drivers.errors import ConfigError

# type -> "module:factory". The factory is called as factory(section_config, context).
CAMERA_BACKENDS: dict[str, str] = {
    "sim": "sim_backend.devices:create_camera",
    "fake": "drivers.fake:create_camera",
    "realsense": "drivers.realsense:create_camera",
}
MOTOR_BUS_BACKENDS: dict[str, str] = {
    "sim": "sim_backend.devices:create_motor_bus",
    "fake": "drivers.fake:create_motor_bus",
    "dynamixel": "drivers.dynamixel:create_motor_bus",
}


@dataclass
class BackendContext:
    """What backends created for one daemon share: the whole config, the clock, and shared objects.

    ``shared(key, make)`` returns the object stored under ``key``, creating it with ``make()`` once
    (the sim's camera and motors use it to live in the same world).
    """

    config: Any
    clock: Any  # drivers.clock.Clock: the time every device of this daemon stamps with
    _shared: dict[str, Any] = field(default_factory=dict)

    def shared(self, key: str, make: Callable[[], Any]) -> Any:
        if key not in self._shared:
            self._shared[key] = make()
        return self._shared[key]


def _load(table: dict[str, str], kind: str, type_name: str) -> Callable:
    try:
        target = table[type_name]
    except KeyError:
        raise ConfigError(f"{kind}.type", f"unknown backend {type_name!r}; known: {sorted(table)}") from None
    module_name, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module_name), attribute)


def create_camera(section, context: BackendContext) -> Camera:
    return _load(CAMERA_BACKENDS, "camera", section.type)(section, context)


def create_motor_bus(section, context: BackendContext) -> MotorBus:
    return _load(MOTOR_BUS_BACKENDS, "motors", section.type)(section, context)
