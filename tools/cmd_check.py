"""``dnctl check``: the set-up checked before the daemon starts, from the same config.

Each check prints one line, ``ok``, ``warn`` or ``FAIL``, with what it found and, where something is wrong,
the fix. The devices are opened as the daemon opens them (torque stays off), read for a second, and their
own warnings (Device.warnings) reported; a running daemon holds them, so then only its status is pointed
at. Checks that only some backends need (the Dynamixel port, the camera's USB link) come from
``BACKEND_CHECKS``. Exit status 1 when any check failed, else 0.
"""
from __future__ import annotations

import os
import resource
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

OK, WARN, FAIL = "ok", "warn", "FAIL"
READ_S = 1.0  # how long each device is read
RECORDING_MINUTES = 6.0  # the paper's recording: the storage check asks for room for one
UDEV_RULE = Path("/etc/udev/rules.d/99-dnctl-ftdi.rules")


@dataclass(frozen=True)
class Finding:
    level: str  # OK, WARN or FAIL
    topic: str
    text: str

    def line(self) -> str:
        return f"{self.level:<5} {self.topic:<9} {self.text}"


def register(subparsers, common) -> None:
    parser = subparsers.add_parser("check", parents=[common],
                                   help="check the set-up before starting the daemon: devices, port access, "
                                        "USB latency, storage, real-time limits (the daemon must not run)")
    parser.set_defaults(run=cmd_check)


def cmd_check(args) -> int:
    from tools.cli import load_config_from

    config = load_config_from(args)
    failed = False
    for finding in run_checks(config):
        print(finding.line(), flush=True)
        failed = failed or finding.level == FAIL
    return 1 if failed else 0


def run_checks(config) -> Iterator[Finding]:
    """Every check of ``config``'s set-up, in order; devices only when no daemon holds them."""
    from daemon import runtime_lock

    pid = runtime_lock.holder(Path(config.daemon.runtime_dir))
    if pid is not None:
        yield Finding(FAIL, "daemon", f"a daemon (pid {pid}) is running and holds the devices: `dnctl status` "
                                      "shows their health; stop it (sudo systemctl stop dnctl) to check them here")
        return
    yield Finding(OK, "daemon", f"none running with {config.daemon.runtime_dir}: the devices are free")
    yield from realtime_check(config.daemon.sched_fifo_priority)
    actuators = len(config.motors.ids) or 1
    for kind in ("motors", "camera"):
        backend_ok = yield from _passing(BACKEND_CHECKS.get((kind, getattr(config, kind).type), _nothing)(config))
        if backend_ok:  # else opening the device fails for the reason just given
            opened = yield from device_check(config, kind)
            actuators = opened or actuators
    yield from storage_check(config, actuators)


def _nothing(config) -> Iterator[Finding]:
    return iter(())


def _passing(findings: Iterator[Finding]):
    """Yield ``findings``; return whether none failed."""
    passed = True
    for finding in findings:
        passed = passed and finding.level != FAIL
        yield finding
    return passed


def device_check(config, kind: str):
    """Open the ``kind`` ("motors" or "camera") device as the daemon would, read it for READ_S, report it
    and its warnings, close it. Returns the actuator count for motors that opened, else None."""
    from drivers.clock import RealClock
    from drivers.registry import BackendContext, create_camera, create_motor_bus

    section = getattr(config, kind)
    create = create_motor_bus if kind == "motors" else create_camera
    context = BackendContext(config, RealClock())
    # Any exception is a finding here: a check reports what it met (a vendor SDK's own error types too)
    try:
        device = create(section, context)
        device.connect()
    except Exception as error:
        yield Finding(FAIL, kind, f"{section.type}: cannot open: {_described(error)}")
        return None
    try:
        summary = _read_motors(device) if kind == "motors" else _read_camera(device, config.daemon.rate_hz)
        yield Finding(OK, kind, f"{section.type}: {summary}")
        for warning in device.warnings():
            yield Finding(WARN, kind, warning)
    except Exception as error:
        yield Finding(FAIL, kind, f"{section.type}: opened, then reading failed: {_described(error)}")
    finally:
        device.disconnect()
    return device.num_actuators if kind == "motors" else None


def _described(error: Exception) -> str:
    """dnctl's own errors say what to do; any other names its type too."""
    from drivers.errors import DnctlError
    return str(error) if isinstance(error, DnctlError) else f"{type(error).__name__}: {error}"


def _read_motors(bus) -> str:
    reads, deadline = 0, time.monotonic() + READ_S
    state = None
    while time.monotonic() < deadline:
        state = bus.read()
        reads += 1
        time.sleep(1 / 30)
    angles = " ".join(f"{v:+.3f}" for v in state.position)
    models = ", ".join(bus.actuator_models)
    return (f"{bus.num_actuators} actuator(s) ({models}, tau_max {' '.join(f'{t:g}' for t in bus.tau_max)} Nm) "
            f"read {reads} times, torque off; position {angles} rad")


def _read_camera(camera, rate_hz: float) -> str:
    numbers, deadline = set(), time.monotonic() + READ_S
    frame = None
    while time.monotonic() < deadline:
        frame = camera.read()
        numbers.add(frame.frame_number)
        time.sleep(0.005)
    height, width = frame.color.shape[:2]
    depth = ", depth" if frame.depth is not None else ""
    return (f"{width}x{height}{depth}, {len(numbers) / READ_S:.0f} new frames/s in {READ_S:g} s "
            f"(the loop runs at {rate_hz:g} Hz)")


def realtime_check(priority: int) -> Iterator[Finding]:
    if not priority:
        yield Finding(OK, "realtime", "daemon.sched_fifo_priority is 0: the control thread runs at normal "
                                      "priority")
        return
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    if os.geteuid() == 0 or soft == resource.RLIM_INFINITY or soft >= priority:
        yield Finding(OK, "realtime", f"SCHED_FIFO {priority} is allowed here")
    else:
        yield Finding(WARN, "realtime", f"SCHED_FIFO {priority} is not allowed in this shell (RLIMIT_RTPRIO "
                                        f"{soft}): the systemd unit grants it (LimitRTPRIO=), so this matters "
                                        "only for `dnctl daemon` run by hand")


def storage_check(config, actuators: int) -> Iterator[Finding]:
    from daemon.protocol import recording_frames
    from model.dataset import RecordLayout

    state = Path(config.daemon.state_dir).absolute()
    existing = next(p for p in (state, *state.parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        yield Finding(FAIL, "storage", f"{state}: {existing} is not a writable directory, so recordings and "
                                       "models cannot be written there (daemon.state_dir)")
        return
    layout = RecordLayout(actuators, config.perception.size, config.camera.depth)
    need = layout.record_bytes * recording_frames(RECORDING_MINUTES, config.daemon.rate_hz)
    free = shutil.disk_usage(existing).free
    text = (f"{state}: {free / 1e9:.1f} GB free; a {RECORDING_MINUTES:g}-minute recording takes "
            f"{need / 1e9:.2f} GB")
    yield Finding(OK if free > 2 * need else WARN if free > need else FAIL, "storage", text)


def dynamixel_port_checks(config) -> Iterator[Finding]:
    """The U2D2's port: there, ours to open, its FTDI latency timer at 1 ms, the udev rule installed."""
    from drivers.dynamixel.sdk import latency_fix, usb_latency_timer_ms

    port = config.motors.port
    if not os.path.exists(port):
        yield Finding(FAIL, "port", f"{port} does not exist: is the U2D2 plugged in (ls /dev/serial/by-id)? "
                                    "/dev/u2d2 is the udev rule's name for it (docs/hardware.md)")
        return
    real = os.path.realpath(port)
    named = port if real == port else f"{port} -> {real}"
    if not os.access(port, os.R_OK | os.W_OK):
        yield Finding(FAIL, "port", f"{named}: no read/write access: add the user to the dialout group "
                                    "(sudo usermod -aG dialout $USER, then log in again)")
        return
    yield Finding(OK, "port", f"{named}: readable and writable")
    timer = usb_latency_timer_ms(port)
    if timer is None:
        yield Finding(OK, "latency", f"{named} has no FTDI latency timer (not a USB FTDI adapter)")
    elif timer > 1:
        yield Finding(WARN, "latency", f"USB latency timer {timer} ms, not 1 ms: every lost reply stalls a read "
                                       f"longer. Fix: {latency_fix(port)}")
    else:
        yield Finding(OK, "latency", f"USB latency timer {timer} ms")
    if not UDEV_RULE.exists():
        yield Finding(WARN, "udev", f"{UDEV_RULE} is not installed: the latency timer and the /dev/u2d2 name "
                                    "are lost at the next replug (docs/install.md)")


def realsense_link_checks(config) -> Iterator[Finding]:
    """The camera is there and on a USB 3 link (at USB 2 a D435 drops and refuses streams)."""
    from drivers.realsense.source import list_devices

    devices = list_devices()
    wanted = [d for d in devices if not config.camera.serial or d.serial == config.camera.serial]
    if not wanted:
        found = ", ".join(d.serial for d in devices) or "none"
        serial = f" with serial {config.camera.serial}" if config.camera.serial else ""
        yield Finding(FAIL, "camera", f"no RealSense camera{serial} found (connected: {found}): check the USB 3 "
                                      "cable and port, and camera.serial")
        return
    device = wanted[0]
    link = f"{device.name} {device.serial}, firmware {device.firmware}, USB {device.usb_type}"
    if device.usb_type.startswith("2"):
        yield Finding(WARN, "camera", f"{link}: a USB 2 link; use a USB 3 port and cable")
    else:
        yield Finding(OK, "camera", link)


BACKEND_CHECKS: dict[tuple[str, str], Callable[..., Iterator[Finding]]] = {
    ("motors", "dynamixel"): dynamixel_port_checks,
    ("camera", "realsense"): realsense_link_checks,
}
