"""`dnctl check`: the set-up checked from the config before the daemon starts (the simulation, the XM430
emulator, the camera's listing, a running daemon, real-time limits, storage)."""
from __future__ import annotations

import os
from collections import namedtuple

import pytest

from daemon import runtime_lock
from drivers.dynamixel.emulator import EmulatorSettings, Xm430Emulator
from drivers.realsense.source import DeviceInfo
from tools import cmd_check
from tools.cli import main


@pytest.fixture
def emulator():
    with Xm430Emulator(EmulatorSettings(ids=(1, 2))) as running:
        yield running


@pytest.fixture(autouse=True)
def no_udev_rule(tmp_path, monkeypatch):
    monkeypatch.setattr("drivers.dynamixel.preflight.UDEV_RULE", tmp_path / "absent.rules")  # the same on every machine


def check(capsys, *settings: str) -> tuple[int, str]:
    code = main([arg for setting in settings for arg in ("--set", setting)] + ["check"])
    out = capsys.readouterr().out
    assert out.startswith("dnctl check as user ")  # the header names whose permissions were checked
    return code, out


def levels(output: str) -> list[tuple[str, str]]:
    """(level, topic) of every finding `dnctl check` printed."""
    return [tuple(line.split()[:2]) for line in output.splitlines()[1:]]


def dynamixel(port: str, *more: str) -> list[str]:
    # the emulator's 2-motor bus with the fake camera; the SDK's 16 ms latency term and 5 tolerated errors, as
    # the other emulator tests use on this shared machine
    return [f"motors.port={port!r}", "motors.type=dynamixel", "motors.ids=[1, 2]", "motors.model=XM430-W350",
            "motors.latency_timer_ms=16", "motors.max_consecutive_errors=5", "camera.type=fake",
            "sim.clock=realtime", *more]


def test_the_simulated_robot_passes(tmp_path, capsys):
    code, out = check(capsys, f"daemon.state_dir={str(tmp_path)!r}", "sim.clock=realtime")
    assert code == 0
    assert levels(out) == [("ok", "daemon"), ("ok", "realtime"), ("ok", "motors"), ("ok", "camera"), ("ok", "storage")]
    assert "sim: 1 actuator(s) (XM430-W350, tau_max 0.2 Nm)" in out and "sim: 640x480, " in out
    assert "a 6-minute recording takes 0.27 GB" in out  # 10,800 records of one actuator at S = 64


def test_a_lockstep_camera_has_no_rate_to_check_and_a_new_state_dir_is_made_on_first_use(tmp_path, capsys):
    code, out = check(capsys, f"daemon.state_dir={str(tmp_path / 'new' / 'dnctl')!r}", "sim.clock=lockstep")
    assert code == 0 and "no rate to check" in out
    assert f"ok    storage   {tmp_path / 'new' / 'dnctl'} is made on first use; {tmp_path}: " in out


def test_the_emulated_bus_is_set_up_as_the_daemon_does_and_each_write_is_listed(emulator, capsys):
    assert emulator.snapshot(1).operating_mode != 0  # the emulator starts outside current control
    code, out = check(capsys, *dynamixel(emulator.port))
    assert code == 0  # warnings do not fail the check
    assert ("warn", "udev") in levels(out) and "has no FTDI latency timer" in out  # a pty: nothing to set
    assert "ok    motors    set for dnctl (as at every daemon start): motor 1 Operating Mode 3 -> 0" in out
    assert "dynamixel: 2 actuator(s) (XM430-W350, XM430-W350, tau_max 0.2 0.2 Nm) read" in out
    # each motor's direction, as motors.reverse writes it, and its zero: the rig's Homing Offset of -2048 counts
    assert " rad; reverse [false, false], zeros [-3.142, -3.142] rad\n" in out
    assert emulator.snapshot(1).operating_mode == 0 and not emulator.snapshot(1).torque_enabled
    code, again = check(capsys, *dynamixel(emulator.port))
    assert code == 0 and "set for dnctl" not in again  # set up already: nothing written the second time


def test_a_hot_motor_and_a_slow_latency_timer_are_warnings_given_once(emulator, capsys, monkeypatch):
    monkeypatch.setattr("drivers.dynamixel.sdk.usb_latency_timer_ms", lambda port: 16)
    monkeypatch.setattr("drivers.dynamixel.bus.usb_latency_timer_ms", lambda port: 16)
    emulator.set_environment(2, temperature_raw=75)
    code, out = check(capsys, *dynamixel(emulator.port))
    assert code == 0
    assert f"warn  latency   the USB latency timer of {emulator.port} is 16 ms, not 1 ms" in out
    assert out.count("USB latency timer of") == 1  # the bus's own copy of it is not repeated
    assert "warn  motors    motor 2 is within 10 C of its 80 C Temperature Limit" in out


def test_a_joint_outside_its_position_limits_is_a_warning_and_past_the_margin_a_failure(emulator, capsys):
    emulator.pin_present(2, position=700, velocity=0, current=0)  # 1.074 rad
    code, out = check(capsys, *dynamixel(emulator.port, "motors.position_max_rad=[2.0, 1.0]"))
    assert code == 0 and "warn  motors    actuator 1 is at +1.074 rad, outside its position limits [-inf, " \
                         "+1.000] rad: RECORD and CONTROL send it only torque back into the range" in out
    code, out = check(capsys, *dynamixel(emulator.port, "motors.position_max_rad=[0.7]"))
    assert code == 1 and "FAIL  motors    RECORD and CONTROL would be refused: actuator 1 is at +1.074 rad, " \
                         "more than 0.3 rad (motors.position_margin_rad) past its position limit +0.700 rad" in out
    code, out = check(capsys, *dynamixel(emulator.port))
    assert code == 0 and "outside its position limits" not in out  # none configured: nothing to be outside of
    # but on real motors that is itself worth a word: the XM430 enforces none in current control
    assert "warn  limits    motors.position_min_rad and motors.position_max_rad not set: in current control" in out
    code, out = check(capsys, *dynamixel(emulator.port, "motors.position_max_rad=[2.0]"))
    assert "warn  limits    motors.position_min_rad not set" in out
    code, out = check(capsys, *dynamixel(emulator.port, "motors.position_max_rad=[2.0]",
                                         "motors.position_min_rad=[-2]"))
    assert "limits" not in [topic for _, topic in levels(out)]


def test_a_joint_that_a_power_cycle_can_put_a_turn_off_is_a_warning(emulator, capsys):
    """At power-on an XM430 counts within one turn (encoder + Homing Offset). The default emulator is zeroed as
    docs/hardware.md says (rest reads 0, the wrap at -3.142/+3.140 rad); factory motors rest at the wrap."""
    limits = ["motors.position_min_rad=[-2.5]", "motors.position_max_rad=[2.5]"]
    code, out = check(capsys, *dynamixel(emulator.port, *limits))
    assert code == 0 and "power-on" not in out
    code, out = check(capsys, *dynamixel(emulator.port, "motors.position_max_rad=[3.5]"))
    assert "warn  motors    motor 1's position limits [none, +3.500] rad reach outside the turn its count starts " \
           "in, [-3.142, +3.140] rad at power-on (Homing Offset -2048)" in out and out.count("reach outside") == 2
    with Xm430Emulator(EmulatorSettings(ids=(1, 2), rest_encoder=0, homing_offset=0)) as factory:
        code, out = check(capsys, *dynamixel(factory.port))
        assert code == 0 and "warn  motors    motor 1 rests at the wrap of its position count, [+0.000, +6.282] " \
                             "rad at power-on (Homing Offset 0): after a power cycle it may read a turn (6.28 rad) " \
                             "off" in out
        code, out = check(capsys, *dynamixel(factory.port, *limits))
        assert "motor 2's position limits [-2.500, +2.500] rad reach outside the turn its count starts in, " \
               "[+0.000, +6.282] rad" in out and "rests at the wrap" not in out
        code, out = check(capsys, *dynamixel(factory.port, "motors.position_max_rad=[1.0]"))  # open below
        assert out.count("rests at the wrap") == 2 and "reach outside" not in out


def test_motors_that_do_not_answer_fail_and_the_rest_is_still_checked(emulator, capsys):
    code, out = check(capsys, *dynamixel(emulator.port, "motors.ids=[1, 5]"))
    assert code == 1 and "FAIL  motors    dynamixel: cannot open: motor 5 does not answer a ping" in out
    assert ("ok", "camera") in levels(out) and levels(out)[-1][1] == "storage"


def test_a_missing_port_and_camera_name_the_fix_without_trying_to_open_them(capsys, monkeypatch):
    monkeypatch.setattr("drivers.realsense.source.list_devices", lambda: [])
    code, out = check(capsys, *dynamixel("/dev/ttyUSB-absent", "camera.type=realsense"))
    assert code == 1
    # no second, longer failure to open; the missing limits are still said though the port checks stop early
    assert levels(out)[2:5] == [("warn", "limits"), ("FAIL", "port"), ("FAIL", "camera")]
    assert "is the U2D2 plugged in" in out and "no RealSense camera found (connected: none)" in out


def test_a_camera_on_usb_2_is_a_warning_and_a_failing_sdk_a_failure(capsys, monkeypatch):
    usb2 = DeviceInfo("Intel RealSense D435", "123", "5.16.0.1", "2.1")
    monkeypatch.setattr("drivers.realsense.source.list_devices", lambda: [usb2])
    monkeypatch.setattr("drivers.registry.create_camera", lambda section, context: pytest.fail("opened"))
    code, out = check(capsys, "camera.type=realsense", "sim.clock=realtime", "camera.serial='999'")
    assert code == 1 and "no RealSense camera with serial 999 found (connected: 123)" in out

    def broken():
        raise RuntimeError("failed to set power state")

    monkeypatch.setattr("drivers.realsense.source.list_devices", broken)
    code, out = check(capsys, "camera.type=realsense", "sim.clock=realtime")
    assert code == 1 and "FAIL  camera    cannot list RealSense cameras: RuntimeError: failed to set power state" in out
    monkeypatch.setattr("drivers.realsense.source.list_devices", lambda: [usb2])
    monkeypatch.setattr("tools.cmd_check.camera_check", lambda config, run: iter(()))  # nothing to open here
    code, out = check(capsys, "camera.type=realsense", "sim.clock=realtime")
    assert code == 0 and "warn  camera    Intel RealSense D435 123, firmware 5.16.0.1, USB 2.1: not a USB 3 link" in out


def test_a_running_daemon_holds_the_devices_and_an_unreadable_lock_is_said(tmp_path, capsys, monkeypatch):
    fd = runtime_lock.acquire(tmp_path)
    try:
        code, out = check(capsys, f"daemon.runtime_dir={str(tmp_path)!r}")
    finally:
        os.close(fd)
    assert code == 1 and levels(out) == [("FAIL", "daemon")] and f"(pid {os.getpid()}) is running" in out
    monkeypatch.setattr(runtime_lock, "holder", lambda directory: runtime_lock.UNKNOWN)
    code, out = check(capsys, "sim.clock=realtime")
    assert levels(out)[0] == ("warn", "daemon") and "cannot tell whether a daemon runs" in out
    assert ("ok", "motors") in levels(out)  # and the devices are checked


def test_a_refused_sched_fifo_is_a_warning(capsys, monkeypatch):
    def refuse(pid, policy, param):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    code, out = check(capsys, "daemon.sched_fifo_priority=20", "sim.clock=realtime")
    assert code == 0 and "warn  realtime  SCHED_FIFO 20 is refused here (Operation not permitted" in out


Usage = namedtuple("Usage", "total used free")


@pytest.mark.parametrize("free, level", [(10e9, "ok"), (0.4e9, "warn"), (0.1e9, "FAIL")])
def test_storage_needs_room_for_a_recording(free, level, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("shutil.disk_usage", lambda path: Usage(100e9, 100e9 - free, free))
    code, out = check(capsys, f"daemon.state_dir={str(tmp_path)!r}", "sim.clock=lockstep")
    assert levels(out)[-1] == (level, "storage") and code == (1 if level == "FAIL" else 0)


def test_storage_that_is_not_a_directory_fails(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    code, out = check(capsys, f"daemon.state_dir={str(tmp_path / 'file')!r}", "sim.clock=lockstep")
    assert code == 1 and "FAIL  storage" in out and "/file is not a writable directory" in out


def test_a_device_that_fails_once_open_is_a_failure_and_is_closed(capsys, monkeypatch):
    closed = []
    real_close = cmd_check._close

    def failing_read(bus):
        raise RuntimeError("the bus went away")

    monkeypatch.setattr("tools.cmd_check._read_motors", failing_read)
    monkeypatch.setattr("tools.cmd_check._close",
                        lambda device, topic: closed.append(topic) or real_close(device, topic))
    code, out = check(capsys, "sim.clock=realtime")
    assert code == 1 and "FAIL  motors    sim: opened, then reading failed: RuntimeError: the bus went away" in out
    assert closed == ["motors", "camera"] and ("ok", "camera") in levels(out)


def test_check_help_says_what_it_checks(capsys):
    with pytest.raises(SystemExit):
        main(["check", "--help"])
    usage, _, rest = capsys.readouterr().out.partition("\n\n")
    assert usage.startswith("usage: dnctl check") and rest.startswith("check the set-up before starting the daemon")
