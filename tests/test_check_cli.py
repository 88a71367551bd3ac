"""`dnctl check`: the set-up checked from the config before the daemon starts (the simulation, the XM430
emulator, a missing camera, a running daemon, storage that cannot be written)."""
from __future__ import annotations

import os

import pytest

from daemon import runtime_lock
from drivers.dynamixel.emulator import EmulatorSettings, Xm430Emulator
from tools.cli import main


@pytest.fixture
def emulator():
    with Xm430Emulator(EmulatorSettings(ids=(1, 2))) as running:
        yield running


def levels(output: str) -> list[tuple[str, str]]:
    """(level, topic) of every line `dnctl check` printed."""
    return [tuple(line.split()[:2]) for line in output.splitlines()]


def dynamixel(port: str, *more: str) -> list[str]:
    # the emulator's 2-motor bus with the fake camera; the SDK's 16 ms latency term and 5 tolerated errors, as
    # the other emulator tests use on this shared machine
    settings = [f"motors.port={port!r}", "motors.type=dynamixel", "motors.ids=[1, 2]", "motors.model=XM430-W350",
                "motors.latency_timer_ms=16", "motors.max_consecutive_errors=5", "camera.type=fake",
                "sim.clock=realtime", *more]
    return [arg for setting in settings for arg in ("--set", setting)]


def test_the_simulated_robot_passes(tmp_path, capsys):
    assert main(["--set", f"daemon.state_dir={str(tmp_path)!r}", "check"]) == 0
    out = capsys.readouterr().out
    assert levels(out) == [("ok", "daemon"), ("ok", "realtime"), ("ok", "motors"), ("ok", "camera"), ("ok", "storage")]
    assert "sim: 1 actuator(s) (XM430-W350, tau_max 0.2 Nm)" in out and "sim: 640x480" in out
    assert "a 6-minute recording takes 0.27 GB" in out  # 10,800 records of one actuator at S = 64


def test_the_emulated_bus_opens_and_is_read_with_torque_off(emulator, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("tools.cmd_check.UDEV_RULE", tmp_path / "absent.rules")
    assert main([*dynamixel(emulator.port), "check"]) == 0  # warnings do not fail the check
    out = capsys.readouterr().out
    assert levels(out) == [("ok", "daemon"), ("ok", "realtime"), ("ok", "port"), ("ok", "latency"), ("warn", "udev"),
                           ("ok", "motors"), ("ok", "camera"), ("ok", "storage")]
    assert "has no FTDI latency timer" in out  # a pty: nothing to set
    assert "dynamixel: 2 actuator(s) (XM430-W350, XM430-W350, tau_max 0.2 0.2 Nm) read" in out
    assert not emulator.snapshot(1).torque_enabled and not emulator.snapshot(2).torque_enabled


def test_a_slow_latency_timer_is_a_warning_with_the_fix(emulator, capsys, monkeypatch):
    monkeypatch.setattr("drivers.dynamixel.sdk.usb_latency_timer_ms", lambda port: 16)
    monkeypatch.setattr("drivers.dynamixel.bus.usb_latency_timer_ms", lambda port: 16)
    assert main([*dynamixel(emulator.port), "check"]) == 0
    out = capsys.readouterr().out
    assert "warn  latency   USB latency timer 16 ms, not 1 ms" in out and "latency_timer  (now)" in out
    assert "warn  motors    the USB latency timer is 16 ms" in out  # the bus's own warning, as status shows it


def test_motors_that_do_not_answer_fail_and_the_rest_is_still_checked(emulator, capsys):
    assert main([*dynamixel(emulator.port, "motors.ids=[1, 5]"), "check"]) == 1
    out = capsys.readouterr().out
    assert "FAIL  motors    dynamixel: cannot open: motor 5 does not answer a ping" in out
    assert ("ok", "camera") in levels(out) and ("ok", "storage") in levels(out)


def test_a_missing_port_and_a_missing_camera_name_the_fix_without_opening_them(capsys):
    assert main([*dynamixel("/dev/ttyUSB-absent", "camera.type=realsense"), "check"]) == 1
    out = capsys.readouterr().out
    assert levels(out)[2:4] == [("FAIL", "port"), ("FAIL", "camera")]  # no second, longer failure to open
    assert "is the U2D2 plugged in" in out and "no RealSense camera found (connected: none)" in out


def test_a_running_daemon_holds_the_devices(tmp_path, capsys):
    fd = runtime_lock.acquire(tmp_path)
    try:
        assert main(["--set", f"daemon.runtime_dir={str(tmp_path)!r}", "check"]) == 1
    finally:
        os.close(fd)
    out = capsys.readouterr().out
    assert levels(out) == [("FAIL", "daemon")] and f"(pid {os.getpid()}) is running" in out


def test_storage_that_cannot_be_written_fails(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    assert main(["--set", f"daemon.state_dir={str(tmp_path / 'file' / 'dnctl')!r}", "check"]) == 1
    out = capsys.readouterr().out
    assert "FAIL  storage" in out and "/file is not a writable directory" in out
