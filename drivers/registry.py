"""One explicit registry of backends, keyed by the config's ``type``.

Backends are named by import path and loaded only when chosen, so the simulation path never imports a
vendor SDK and no module registers itself as an import side effect. A backend factory takes its config
section and a ``BackendContext`` (shared state for backends that must share one world, like the sim's
camera and motors) and returns an unconnected device. A motor bus backend may also name a torque-off hook:
how to turn torque off with no daemon running (`dnctl torque-off`, systemd's ExecStopPost). Any backend may
name a preflight hook: what `dnctl check` checks before opening it (drivers.preflight).
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Optional

from drivers.errors import ConfigError

if TYPE_CHECKING:  # annotations only: the config checks backend names with this module, without numpy
    from drivers.base import Camera, MotorBus


@dataclass(frozen=True)
class Backend:
    """factory: "module:function", called as factory(section_config, context).
    torque_off (motor buses): "module:function" or "", called as torque_off(section_config) -> the ids that
    did not confirm; for a bus whose connect() could be stopped by one dead motor (a ping, a set-up write).
    "": connecting and disconnecting is the torque off (connect() ends PASSIVE, torque off by contract).
    preflight: "module:function" or "", called as preflight(section_config) -> Iterator[drivers.preflight.
    Finding]: the set-up to check before the device is opened (`dnctl check`); "": nothing beyond opening it."""

    factory: str
    torque_off: str = ""
    preflight: str = ""


CAMERA_BACKENDS: dict[str, Backend] = {
    "sim": Backend("sim_backend.devices:create_camera"),
    "fake": Backend("drivers.fake:create_camera"),
    "realsense": Backend("drivers.realsense:create_camera", preflight="drivers.realsense.preflight:link_checks"),
}
MOTOR_BUS_BACKENDS: dict[str, Backend] = {
    "sim": Backend("sim_backend.devices:create_motor_bus"),
    "fake": Backend("drivers.fake:create_motor_bus"),
    "dynamixel": Backend("drivers.dynamixel:create_motor_bus", torque_off="drivers.dynamixel:torque_off",
                         preflight="drivers.dynamixel.preflight:port_checks"),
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


def _entry(table: dict[str, Backend], kind: str, type_name: str) -> Backend:
    try:
        return table[type_name]
    except KeyError:
        raise ConfigError(f"{kind}.type", f"unknown backend {type_name!r}; known: {sorted(table)}") from None


def check_backend_types(camera_type: str, motors_type: str) -> None:
    """ConfigError naming the key if either backend name is unknown."""
    _entry(CAMERA_BACKENDS, "camera", camera_type)
    _entry(MOTOR_BUS_BACKENDS, "motors", motors_type)


def _load(target: str) -> Callable:
    module_name, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module_name), attribute)


def create_camera(section, context: BackendContext) -> Camera:
    return _load(_entry(CAMERA_BACKENDS, "camera", section.type).factory)(section, context)


def create_motor_bus(section, context: BackendContext) -> MotorBus:
    return _load(_entry(MOTOR_BUS_BACKENDS, "motors", section.type).factory)(section, context)


def motor_bus_torque_off(section) -> Optional[Callable]:
    """The torque-off hook of the ``motors`` backend (see Backend), or None when it has none."""
    target = _entry(MOTOR_BUS_BACKENDS, "motors", section.type).torque_off
    return _load(target) if target else None


def preflight(kind: str, section) -> Optional[Callable]:
    """The preflight hook of the ``kind`` ("camera" or "motors") backend of ``section`` (see Backend), or None."""
    table = {"camera": CAMERA_BACKENDS, "motors": MOTOR_BUS_BACKENDS}[kind]
    target = _entry(table, kind, section.type).preflight
    return _load(target) if target else None
