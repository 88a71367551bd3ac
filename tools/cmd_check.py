"""``dnctl check``: the set-up checked before the daemon starts, from the same config.

Each check prints one line, ``ok``, ``warn`` or ``FAIL``, with what it found and, where something is wrong,
the fix. The devices are opened as the daemon opens them (one backend context and the daemon's clock; a
Dynamixel bus is set up as at every daemon start, which may write the motors' EEPROM: each write is
listed), read for a second with torque off, and their own warnings (Device.warnings) listed. A running
daemon holds the devices, so then only its status is pointed at. The checks run as the user who runs
them: run them as the service's user to check what the service may do. Checks that only some backends
need (the Dynamixel port, the camera's USB link) are the backends' own preflight hooks (drivers.registry).
Exit status 1 when any check failed, else 0.
"""
from __future__ import annotations

import os
import pwd
import resource
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

from drivers.preflight import Finding, Level, described

READ_S = 1.0  # how long each device is read
RECORDING_MINUTES = 6.0  # the paper's recording: the storage check asks for room for one
SLOW_CAMERA = 0.8  # of camera.fps: fewer new frames per second than this is a warning


@dataclass
class CheckRun:
    """What the checks pass on: the devices' shared backend context, the actuator count once the motors
    opened (the storage check sizes a recording with it), and the warnings already printed (a bus warning
    the port check gave already is not repeated)."""

    context: object
    actuators: int
    said: set[str] = field(default_factory=set)


def register(subparsers, common) -> None:
    parser = subparsers.add_parser("check", parents=[common],
                                   help="check the set-up before starting the daemon: devices, port access, "
                                        "USB latency, storage, real-time limits (the daemon must not run)")
    parser.set_defaults(run=cmd_check)


def cmd_check(args) -> int:
    from tools.cli import load_config_from

    config = load_config_from(args)
    user = pwd.getpwuid(os.geteuid()).pw_name
    print(f"dnctl check as user {user} (the service runs as its own user: `sudo -u dnctl dnctl check --config "
          "/etc/dnctl/dnctl.toml` checks what it may do; sudo drops DNCTL_CONFIG)", flush=True)
    failed = False
    for finding in run_checks(config):
        print(finding.line(), flush=True)
        failed = failed or finding.level is Level.FAIL
    return 1 if failed else 0


def run_checks(config) -> Iterator[Finding]:
    """Every check of ``config``'s set-up, in order; devices only when no daemon holds them."""
    from daemon import runtime_lock
    from daemon.assembly import make_clock
    from drivers import registry
    from drivers.registry import BackendContext

    pid = runtime_lock.holder(Path(config.daemon.runtime_dir))
    if pid == runtime_lock.UNKNOWN:
        yield Finding(Level.WARN, "daemon", f"cannot tell whether a daemon runs with {config.daemon.runtime_dir} "
                                            "(its lock is not readable by this user): run as the daemon's user")
    elif pid is not None:
        yield Finding(Level.FAIL, "daemon", f"a daemon (pid {pid}) is running and holds the devices: `dnctl "
                                            "status` shows their health; stop it (sudo systemctl stop dnctl) "
                                            "to check them here")
        return
    else:
        yield Finding(Level.OK, "daemon", f"none running with {config.daemon.runtime_dir}: the devices are free")
    yield from realtime_check(config.daemon.sched_fifo_priority)
    run = CheckRun(BackendContext(config, make_clock(config)), actuators=len(config.motors.ids) or 1)
    for kind, device_check in (("motors", motors_check), ("camera", camera_check)):
        section = getattr(config, kind)
        backend_checks = registry.preflight(kind, section)
        failed = False
        for finding in backend_checks(section) if backend_checks else ():
            failed = failed or finding.level is Level.FAIL
            run.said.add(finding.text)
            yield finding
        if not failed:  # else opening the device fails for the reason just given
            yield from device_check(config, run)
    yield from storage_check(config, run.actuators)


# -- the devices
def motors_check(config, run: CheckRun) -> Iterator[Finding]:
    from daemon.safety import PositionLimits
    from drivers.config import describe_reverse, describe_zeros
    from drivers.registry import create_motor_bus

    section = config.motors

    def findings(bus) -> Iterator[Finding]:
        run.actuators = bus.num_actuators
        for change in bus.settings_changed():
            yield Finding(Level.OK, "motors", f"set for dnctl (as at every daemon start): {change}")
        reads, lost, position = _read_motors(bus)
        models = ", ".join(bus.actuator_models)
        limits = " ".join(f"{t:g}" for t in bus.tau_max)
        shown = " ".join(f"{v:+.3f}" for v in position)
        yield Finding(Level.OK, "motors", f"{section.type}: {bus.num_actuators} actuator(s) ({models}, tau_max "
                                          f"{limits} Nm) read {reads} times, torque off; position {shown} rad; "
                                          f"reverse {describe_reverse(bus.reverse)}, zeros "
                                          f"{describe_zeros(bus.zero_offset_rad)}")
        if lost:
            yield Finding(Level.WARN, "motors", f"{lost} of {reads} reads lost a reply in {READ_S:g} s: check the "
                                                "cable, the bus termination and the baud rate")
        yield from _position_findings(PositionLimits.from_config(section, bus.num_actuators), position)
        yield from _warnings(bus, "motors", run)

    yield from _with_device(lambda: create_motor_bus(section, run.context), "motors", section.type, findings)


def _position_findings(limits, position) -> Iterator[Finding]:
    """Where the joints are against motors.position_min_rad/max_rad: outside, RECORD and CONTROL withhold
    the outward torque; past the margin too, the daemon refuses them."""
    import numpy as np

    where = limits.beyond_margin(position)
    if where is not None:
        yield Finding(Level.FAIL, "motors", f"RECORD and CONTROL would be refused: {where}. Move it back into "
                                            "the range by hand")
        return
    for k in np.flatnonzero(limits.outside(position)):
        yield Finding(Level.WARN, "motors", f"actuator {k} is at {position[k]:+.3f} rad, outside its position limits "
                                            f"[{limits.low[k]:+.3f}, {limits.high[k]:+.3f}] rad: RECORD and "
                                            "CONTROL send it only torque back into the range")


def camera_check(config, run: CheckRun) -> Iterator[Finding]:
    from drivers.registry import create_camera

    section = config.camera

    def findings(camera) -> Iterator[Finding]:
        rate, size = _read_camera(camera)
        if run.context.clock.is_virtual:  # lockstep simulation: a frame per loop step, none in between
            yield Finding(Level.OK, "camera", f"{section.type}: {size} (lockstep clock: frames come as the loop "
                                              "steps, no rate to check)")
        else:
            level = Level.OK if rate >= SLOW_CAMERA * section.fps else Level.WARN
            yield Finding(level, "camera", f"{section.type}: {size}, {rate:.0f} new frames/s in {READ_S:g} s "
                                           f"(camera.fps {section.fps})")
        yield from _warnings(camera, "camera", run)

    yield from _with_device(lambda: create_camera(section, run.context), "camera", section.type, findings)


# Any exception is a finding in these helpers: a check reports what it met, a vendor SDK's errors too.
def _with_device(create: Callable, topic: str, backend: str,
                 findings: Callable[..., Iterator[Finding]]) -> Iterator[Finding]:
    """Open the device ``create()`` makes, yield ``findings(device)``, close it; a failure at any step is a
    FAIL finding, and a device that opened is always closed."""
    try:
        device = create()
        device.connect()
    except Exception as error:
        yield Finding(Level.FAIL, topic, f"{backend}: cannot open: {described(error)}")
        return
    try:
        yield from findings(device)
    except Exception as error:
        yield Finding(Level.FAIL, topic, f"{backend}: opened, then reading failed: {described(error)}")
    yield from _close(device, topic)


def _close(device, topic: str) -> Iterator[Finding]:
    try:
        device.disconnect()
    except Exception as error:
        yield Finding(Level.FAIL, topic, f"closing it failed: {described(error)}")


def _warnings(device, topic: str, run: CheckRun) -> Iterator[Finding]:
    for warning in device.warnings():
        if warning not in run.said:
            run.said.add(warning)
            yield Finding(Level.WARN, topic, warning)


def _read_motors(bus) -> tuple:
    """(reads, reads with a lost reply, the last positions: (M,) rad) over READ_S at 30 Hz."""
    reads, lost, deadline = 0, 0, time.monotonic() + READ_S
    state = None
    while time.monotonic() < deadline:
        state = bus.read()
        reads += 1
        lost += bool(state.held)
        time.sleep(1 / 30)
    return reads, lost, state.position


def _read_camera(camera) -> tuple[float, str]:
    """(new frames per second over READ_S, the frame's size and streams)."""
    numbers, deadline = set(), time.monotonic() + READ_S
    frame = None
    while time.monotonic() < deadline:
        frame = camera.read()
        numbers.add(frame.frame_number)
        time.sleep(0.005)
    height, width = frame.color.shape[:2]
    return len(numbers) / READ_S, f"{width}x{height}" + (", depth" if frame.depth is not None else "")


# -- the machine
def realtime_check(priority: int) -> Iterator[Finding]:
    if not priority:
        yield Finding(Level.OK, "realtime", "daemon.sched_fifo_priority is 0: the control thread runs at normal "
                                            "priority")
        return
    from daemon.hygiene import sched_fifo_refusal

    refusal = sched_fifo_refusal(priority)
    if refusal is None:
        yield Finding(Level.OK, "realtime", f"SCHED_FIFO {priority} is allowed (tried on a short-lived thread)")
    else:
        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
        reason = refusal.strerror or str(refusal)
        yield Finding(Level.WARN, "realtime", f"SCHED_FIFO {priority} is refused here ({reason}; RLIMIT_RTPRIO "
                                              f"{soft}): the systemd unit grants it (LimitRTPRIO=), so this matters "
                                              "only for `dnctl daemon` run by hand")


def storage_check(config, actuators: int) -> Iterator[Finding]:
    from daemon.protocol import recording_frames
    from model.recording_format import RecordLayout, recording_bytes

    state = Path(config.daemon.state_dir).absolute()
    existing = next(p for p in (state, *state.parents) if p.exists())
    if existing == state and (not state.is_dir() or not os.access(state, os.W_OK | os.X_OK)):
        yield Finding(Level.FAIL, "storage", f"{state} is not a writable directory: recordings and models cannot "
                                             "be written there (daemon.state_dir)")
        return
    layout = RecordLayout(actuators, config.perception.size, config.camera.depth)
    need = recording_bytes(layout, recording_frames(RECORDING_MINUTES, config.daemon.rate_hz))
    free = shutil.disk_usage(existing).free
    sizes = f"{free / 1e9:.1f} GB free; a {RECORDING_MINUTES:g}-minute recording takes {need / 1e9:.2f} GB"
    if existing != state:  # the daemon makes it on first use where it can; the service's StateDirectory= does
        if existing.is_dir() and os.access(existing, os.W_OK | os.X_OK):
            yield Finding(Level.OK, "storage", f"{state} is made on first use; {existing}: {sizes}")
        else:
            yield Finding(Level.WARN, "storage", f"{state} does not exist and this user cannot make it (the "
                                                 f"service's StateDirectory= does); {existing}: {sizes}")
        return
    yield Finding(Level.OK if free > 2 * need else Level.WARN if free > need else Level.FAIL, "storage",
                  f"{state}: {sizes}")
