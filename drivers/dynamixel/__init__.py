"""Dynamixel XM430 motors in current control, on dynamixel-sdk (Protocol 2.0).

Modules: ``control_table`` (addresses, sizes, the state block layout), ``units`` (device units <-> SI,
the torque model), ``faults`` (readable hardware errors and SDK results), ``sdk`` (the lazy SDK import and
the latency-matched port handler), ``bus`` (the MotorBus backend), ``health`` (the bus's BusHealth and its
warnings), ``diagnostics`` (scan, reboot, torque off), ``preflight`` (`dnctl check` of the port, its
latency timer and udev rule), ``protocol`` + ``emulator`` + ``plant`` (an XM430 bus emulator on a pty, for
tests and benchmarks).
The SDK is imported only when a bus connects; importing this package needs nothing beyond numpy.
"""
from __future__ import annotations


def create_motor_bus(config, context):
    """Registry factory (``motors.type = "dynamixel"``): an unconnected DynamixelMotorBus on the daemon clock.

    The daemon needs tau_max before it connects (safety filter, RECORD limits), so here ``motors.model``
    must be given; connect() checks it against every motor's model number. (The diagnostics commands
    build the bus directly and read the model from the motors.)
    """
    from drivers.config import require
    from drivers.dynamixel.bus import DynamixelMotorBus

    require(bool(config.model), "motors.model", "required for the dynamixel backend (XM430-W350 or XM430-W210): "
            "tau_max depends on it; connect() checks it against the motors (`dnctl motors scan` shows them)")
    return DynamixelMotorBus(config, clock=context.clock.now)


def torque_off(config) -> list[int]:
    """Registry torque-off hook (`dnctl torque-off`, systemd's ExecStopPost): a broadcast Torque Enable = 0
    first, then a confirmed write per id, with no ping or set-up that one dead motor could stop
    (``diagnostics.torque_off``). Returns the ids that did not confirm. Its replies are awaited as long as
    the bus awaits them: the larger of the configured and the OS's USB latency timer (without the udev
    rule the adapter holds every reply up to 16 ms)."""
    from drivers.dynamixel.diagnostics import torque_off as send
    from drivers.dynamixel.sdk import usb_latency_timer_ms

    latency = max(config.latency_timer_ms, usb_latency_timer_ms(config.port) or 0)
    return send(config.port, config.baudrate, config.ids, latency_timer_ms=latency)
