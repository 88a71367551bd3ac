"""`dnctl check` of a Dynamixel bus before it is opened: the U2D2's port is there and ours to open, its FTDI
latency timer is 1 ms, and the udev rule that keeps it so is installed."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

from drivers.preflight import Finding, Level

UDEV_RULE = Path("/etc/udev/rules.d/99-dnctl-ftdi.rules")


def port_checks(motors) -> Iterator[Finding]:
    """motors: the [motors] section (drivers.config.MotorsConfig)."""
    from drivers.dynamixel.sdk import latency_warning, usb_latency_timer_ms

    unset = [name for name in ("position_min_rad", "position_max_rad") if not getattr(motors, name)]
    if unset:  # the XM430 itself enforces none in current control (said first: the port checks may stop early)
        yield Finding(Level.WARN, "limits", f"motors.{' and motors.'.join(unset)} not set: in current control "
                                            "nothing keeps a joint from swinging round into a cable, a stop or "
                                            "the camera; set the range each joint may move in (docs/hardware.md, "
                                            "Position limits)")
    port = motors.port
    if not os.path.exists(port):
        yield Finding(Level.FAIL, "port", f"{port} does not exist: is the U2D2 plugged in (ls /dev/serial/by-id)? "
                                          "/dev/u2d2 is the udev rule's name for it (docs/hardware.md)")
        return
    real = os.path.realpath(port)
    named = port if real == port else f"{port} -> {real}"
    if not os.access(port, os.R_OK | os.W_OK):
        yield Finding(Level.FAIL, "port", f"{named}: no read/write access for this user: the service's user needs "
                                          "the dialout group (docs/install.md); by hand: sudo usermod -aG "
                                          "dialout $USER, then log in again")
        return
    yield Finding(Level.OK, "port", f"{named}: readable and writable")
    timer = usb_latency_timer_ms(port)
    if timer is None:
        yield Finding(Level.OK, "latency", f"{named} has no FTDI latency timer (not a USB FTDI adapter)")
    elif timer > 1:
        yield Finding(Level.WARN, "latency", latency_warning(port, timer))
    else:
        yield Finding(Level.OK, "latency", f"USB latency timer {timer} ms")
    if not UDEV_RULE.exists():
        yield Finding(Level.WARN, "udev", f"{UDEV_RULE} is not installed: the latency timer and the /dev/u2d2 name "
                                          "are lost at the next replug (docs/install.md)")
