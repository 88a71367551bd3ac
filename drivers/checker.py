"""The shipped contract checker: run it over any Camera or MotorBus backend (the tests do, for all).

``check_camera(make)`` and ``check_motor_bus(make)`` take a zero-argument factory returning a fresh,
unconnected device, exercise the lifecycle, the value types and the reports (diagnostics, warnings, settings
changed), and raise ContractViolation naming the
first broken rule. They leave the device disconnected.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from drivers.base import Camera, Device, Lifecycle, MotorBus
from drivers.errors import DnctlError, LifecycleError
from drivers.types import AppliedCommand, CameraFrame, JointState


class ContractViolation(DnctlError, AssertionError):
    """A backend broke the driver contract."""


def _check(condition: bool, rule: str) -> None:
    if not condition:
        raise ContractViolation(rule)


def _expect_lifecycle_error(action: Callable[[], object], rule: str) -> None:
    try:
        action()
    except LifecycleError:
        return
    raise ContractViolation(rule)


def _plain(value) -> bool:
    """What `status` can send as it is: None, bool, int, float, str, and tuples or lists of them."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return True
    return isinstance(value, (tuple, list)) and all(_plain(item) for item in value)


def _check_reports(device: Device) -> None:
    """diagnostics(), warnings() and settings_changed(), which the daemon and `dnctl check` rely on."""
    diagnostics = device.diagnostics()
    if diagnostics is not None:
        _check(dataclasses.is_dataclass(diagnostics) and not isinstance(diagnostics, type),
               "diagnostics() is None or a dataclass instance")
        _check(type(diagnostics).__dataclass_params__.frozen, "diagnostics() is frozen (read from any thread)")
        _check(all(_plain(value) for value in dataclasses.asdict(diagnostics).values()),
               "diagnostics() holds plain values only (numbers, strings, tuples of them)")
    for name in ("warnings", "settings_changed"):
        lines = getattr(device, name)()
        _check(isinstance(lines, tuple) and all(isinstance(line, str) and line for line in lines),
               f"{name}() is a tuple of non-empty strings")


def check_camera(make: Callable[[], Camera], frames: int = 3) -> None:
    camera = make()
    _check(isinstance(camera, Camera), "the factory returns a Camera")
    _check(camera.lifecycle is Lifecycle.DISCONNECTED, "a new camera is disconnected (constructors do no I/O)")
    _expect_lifecycle_error(camera.read, "read() before connect() raises LifecycleError")
    camera.connect()
    try:
        width, height = camera.resolution
        last_number, last_time = None, None
        for _ in range(frames):
            frame = camera.read()
            _check(isinstance(frame, CameraFrame), "read() returns a CameraFrame")
            _check(frame.color.shape == (height, width, 3), "color has shape (height, width, 3)")
            _check(frame.color.dtype == np.uint8, "color is uint8")
            _check(not frame.color.flags.writeable, "frame arrays are read-only")
            if camera.has_depth:
                _check(frame.depth is not None and frame.depth.shape == (height, width),
                       "a depth camera returns depth of shape (height, width)")
                _check(bool(np.all(np.isfinite(frame.depth))) and float(frame.depth.min()) >= 0,
                       "depth is finite metres >= 0")
            else:
                _check(frame.depth is None, "a camera without depth returns depth=None")
            _check(frame.received is None or frame.received >= frame.timestamp,
                   "a frame is received (ready to read) no earlier than it is captured")
            if last_number is not None:
                _check(frame.frame_number >= last_number, "frame numbers never decrease")
                _check(frame.timestamp >= last_time, "timestamps never decrease")
            last_number, last_time = frame.frame_number, frame.timestamp
        _check_reports(camera)
        empty = camera.empty_scene()
        _check(empty is None or (isinstance(empty, CameraFrame) and empty.color.shape == (height, width, 3)),
               "empty_scene() is None or a CameraFrame of the camera's resolution")
        camera.activate()
        _check(camera.lifecycle is Lifecycle.ACTIVE, "activate() makes the camera active")
        _check(isinstance(camera.read(), CameraFrame), "an active camera reads")
        camera.deactivate()
        _check(camera.lifecycle is Lifecycle.PASSIVE, "deactivate() returns to passive")
    finally:
        camera.disconnect()
    _check(camera.lifecycle is Lifecycle.DISCONNECTED, "disconnect() ends disconnected")
    _expect_lifecycle_error(camera.read, "read() after disconnect() raises LifecycleError")


def check_motor_bus(make: Callable[[], MotorBus]) -> None:
    bus = make()
    _check(isinstance(bus, MotorBus), "the factory returns a MotorBus")
    _check(bus.lifecycle is Lifecycle.DISCONNECTED, "a new bus is disconnected (constructors do no I/O)")
    m = bus.num_actuators
    _check(m >= 1, "at least one actuator")
    tau_max = np.asarray(bus.tau_max)
    _check(tau_max.shape == (m,) and bool(np.all(tau_max > 0)), "tau_max is (M,) and positive")
    _check(len(bus.actuator_models) == m, "one model name per actuator")
    _expect_lifecycle_error(bus.read, "read() before connect() raises LifecycleError")
    bus.connect()
    try:
        reverse = bus.reverse
        _check(len(reverse) == m and all(isinstance(r, bool) for r in reverse),
               "reverse is one bool per actuator once connected")
        zeros = bus.zero_offset_rad
        _check(len(zeros) == m and all(isinstance(z, float) and np.isfinite(z) for z in zeros),
               "zero_offset_rad is one finite float (rad) per actuator once connected")
        state = bus.read()
        _check(isinstance(state, JointState), "read() returns a JointState")
        _check(state.num_actuators == m, "the state has M actuators")
        _check(bool(np.all(np.isfinite(state.position))) and bool(np.all(np.isfinite(state.velocity))),
               "position and velocity are finite")
        _check(all(0 <= k < m for k in state.held_joints) and (state.held or not state.held_joints),
               "held_joints are actuator indices, and only in a held state")
        _expect_lifecycle_error(lambda: bus.write(np.zeros(m)), "write() while passive raises LifecycleError")
        bus.clear_latched_faults()  # nothing latched on a healthy bus: it must succeed
        bus.activate()
        _expect_lifecycle_error(bus.clear_latched_faults,
                                "clear_latched_faults() while active raises LifecycleError")
        applied = bus.write(np.zeros(m))
        _check(isinstance(applied, AppliedCommand), "write() returns an AppliedCommand")
        _check(bool(np.allclose(applied.torque, 0.0, atol=1e-2)), "zero torque is applied as (about) zero")
        applied = bus.write(tau_max * 10.0)
        _check(bool(np.all(applied.torque <= tau_max + 1e-9)), "an oversize command is clamped to +tau_max")
        _check(bool(np.all(applied.torque > 0)), "a positive command stays positive")
        applied = bus.write(-tau_max * 10.0)
        _check(bool(np.all(applied.torque >= -tau_max - 1e-9)), "an oversize command is clamped to -tau_max")
        for bad in (np.full(m, np.nan), np.zeros(m + 1)):
            try:
                bus.write(bad)
            except ValueError:
                pass
            else:
                raise ContractViolation("write() of a non-finite or wrongly shaped torque raises ValueError")
        later = bus.read()
        _check(later.timestamp >= state.timestamp, "timestamps never decrease")
        _check_reports(bus)
        bus.deactivate()
        _check(bus.lifecycle is Lifecycle.PASSIVE, "deactivate() returns to passive")
        _expect_lifecycle_error(lambda: bus.write(np.zeros(m)), "write() after deactivate() raises LifecycleError")
        _check(isinstance(bus.read(), JointState), "a passive bus still reads")
    finally:
        bus.disconnect()
    _check(bus.lifecycle is Lifecycle.DISCONNECTED, "disconnect() ends disconnected")
