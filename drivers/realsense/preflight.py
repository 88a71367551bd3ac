"""`dnctl check` of a RealSense camera before it is opened: it is there (by serial) and on a USB 3 link (at
USB 2 a D435 drops and refuses streams)."""
from __future__ import annotations

from typing import Iterator

from drivers.preflight import Finding, Level, described


def link_checks(camera) -> Iterator[Finding]:
    """camera: the [camera] section (drivers.config.CameraConfig)."""
    from drivers.realsense.source import list_devices

    try:
        devices = list_devices()
    except Exception as error:  # pyrealsense2 missing (its pip extra) or its library failing
        yield Finding(Level.FAIL, "camera", f"cannot list RealSense cameras: {described(error)}")
        return
    wanted = [d for d in devices if not camera.serial or d.serial == camera.serial]
    if not wanted:
        found = ", ".join(d.serial for d in devices) or "none"
        serial = f" with serial {camera.serial}" if camera.serial else ""
        yield Finding(Level.FAIL, "camera", f"no RealSense camera{serial} found (connected: {found}): check the "
                                            "USB 3 cable and port, and camera.serial")
        return
    device = wanted[0]
    link = f"{device.name} {device.serial}, firmware {device.firmware}, USB {device.usb_type or '?'}"
    if not device.usb_type.startswith("3"):
        yield Finding(Level.WARN, "camera", f"{link}: not a USB 3 link; use a USB 3 port and cable (at USB 2 a "
                                            "D435 drops and refuses streams)")
    else:
        yield Finding(Level.OK, "camera", link)
