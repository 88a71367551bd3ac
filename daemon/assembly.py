"""Building a ControlLoop from the config: clock, devices (drivers.registry), perception, safety filter.

``build_loop(config)`` is what the daemon, `dnctl eval` and the demo call, so all three run the same
loop on the same devices; the caller passes sinks (telemetry, evaluation) and, if it wants, its clock.
Nothing here does I/O: ``loop.open()`` connects the devices. A process that runs the loop in real time
should first apply daemon.hygiene (torch threads, single-threaded OpenCV) as daemon/service.py does.
"""
from __future__ import annotations

from typing import Callable, Optional, Sequence

from daemon.loop import ControlLoop
from daemon.loop_values import CycleRecord, Event
from daemon.safety import PositionLimits, SafetyFilter
from drivers import registry
from drivers.clock import Clock, LockstepClock, RealClock
from drivers.errors import ConfigError, DeviceError

SIMULATED_TYPES = frozenset({"sim", "fake"})


def make_clock(config) -> Clock:
    """RealClock unless ``sim.clock = "lockstep"``; then LockstepClock, or ConfigError if a device is real
    hardware (hardware runs in real time)."""
    if config.sim.clock != "lockstep":
        return RealClock()
    real = [f"{section}.type = {kind!r}" for section, kind in
            (("camera", config.camera.type), ("motors", config.motors.type)) if kind not in SIMULATED_TYPES]
    if real:
        raise ConfigError("sim.clock", f"lockstep time needs simulated devices, but {real[0]} is hardware")
    return LockstepClock()


def source_name(config) -> str:
    """What the frames come from: the sim scene's name, "fake" (the in-memory devices), or "hardware"
    (recordings and metadata)."""
    if config.camera.type == "sim" and config.motors.type == "sim":
        return config.sim.scene
    return "fake" if {config.camera.type, config.motors.type} <= SIMULATED_TYPES else "hardware"


def build_loop(config, clock: Optional[Clock] = None, sinks: Sequence[Callable[[CycleRecord], None]] = (),
               event_sinks: Sequence[Callable[[Event], None]] = ()) -> ControlLoop:
    from model.perception import Perception, chamfer

    clock = clock or make_clock(config)
    context = registry.BackendContext(config, clock)
    camera = registry.create_camera(config.camera, context)
    motors = registry.create_motor_bus(config.motors, context)
    period = 1.0 / config.daemon.rate_hz
    # Consecutive frames perceived are one loop period apart, or one camera period where the camera is the
    # slower: flow over a longer interval than that means frames were missed (Perception scales it back).
    frame_period = max(period, 1.0 / config.camera.fps)
    perception = Perception(config.perception, use_depth=camera.has_depth, frame_period_s=frame_period)
    safety = SafetyFilter(motors.tau_max, config.daemon.torque_rate_limit, config.daemon.stale_command_s,
                          PositionLimits.from_config(config.motors, motors.num_actuators))
    return ControlLoop(clock=clock, camera=camera, motors=motors, perception=perception, safety=safety,
                       period=period, chamfer=chamfer,
                       max_frame_age_s=config.camera.max_frame_age_s, sinks=sinks, event_sinks=event_sinks)


def hardware_spec(loop: ControlLoop, config):
    """model.loading.HardwareSpec of the loop's devices (what a model must have been trained for)."""
    from model.loading import HardwareSpec

    try:
        reverse, zeros = tuple(loop.motors.reverse), tuple(loop.motors.zero_offset_rad)
    except DeviceError:  # not connected (a daemon that started in FAULT): start_control checks them then
        reverse, zeros = (), ()
    return HardwareSpec(num_actuators=loop.motors.num_actuators, channels=4 if loop.camera.has_depth else 3,
                        tau_max=tuple(float(v) for v in loop.motors.tau_max), image_size=config.perception.size,
                        source=source_name(config), rate_hz=config.daemon.rate_hz, reverse=reverse,
                        zero_offset_rad=zeros)
