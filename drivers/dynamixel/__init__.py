"""Dynamixel XM430 motors in current control, on dynamixel-sdk (Protocol 2.0).

Modules: ``control_table`` (addresses, sizes, the state block layout), ``units`` (device units <-> SI,
the torque model), ``faults`` (readable hardware errors and SDK results), ``sdk`` (the lazy SDK import and
the latency-matched port handler), ``bus`` (the MotorBus backend), ``diagnostics`` (scan, reboot),
``protocol`` + ``emulator`` + ``plant`` (an XM430 bus emulator on a pty, for tests and benchmarks).
The SDK is imported only when a bus connects; importing this package needs nothing beyond numpy.
"""
from __future__ import annotations


def create_motor_bus(config, context):
    """Registry factory (``motors.type = "dynamixel"``): an unconnected DynamixelMotorBus on the daemon clock."""
    from drivers.dynamixel.bus import DynamixelMotorBus

    return DynamixelMotorBus(config, clock=context.clock.now)
