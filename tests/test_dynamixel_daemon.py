"""The daemon's control loop on the Dynamixel backend (real dynamixel-sdk, XM430 emulator on a pty) with a fake
camera, on the real clock: bus failures become FAULT with torque off, and reset_fault brings the loop back."""
import logging

import numpy as np
import pytest

from daemon.loop import ControlLoop
from daemon.policy import ConstantPolicy
from daemon.loop_values import Mode
from daemon.safety import SafetyFilter
from drivers.base import Lifecycle
from drivers.clock import RealClock
from drivers.config import CameraConfig
from drivers.dynamixel.bus import DynamixelMotorBus
from drivers.dynamixel.emulator import EmulatorSettings, Xm430Emulator
from drivers.dynamixel.faults import HardwareError
from drivers.fake import FakeCamera
from test_daemon_loop import INFO, TARGET, Recorder, StubPerception, stub_chamfer
from test_daemon_support import wait_until
from test_dynamixel_bus import TRIP_TIMEOUT_S, WATCHDOG_MS, PortTrouble, config_for, tripped


@pytest.fixture
def emulator():
    with Xm430Emulator(EmulatorSettings(ids=(1, 2))) as running:
        yield running


def make_loop(emulator):
    clock = RealClock()
    # a 100 ms Bus Watchdog could trip between two cycles of a loop descheduled on the shared machine
    motors = DynamixelMotorBus(config_for(emulator, watchdog_ms=WATCHDOG_MS), clock=clock.now)
    sink = Recorder()
    loop = ControlLoop(clock=clock, camera=FakeCamera(CameraConfig(type="fake"), clock=clock.now), motors=motors,
                       perception=StubPerception(), safety=SafetyFilter(motors.tau_max, 0.0, 0.5), period=1 / 30,
                       chamfer=stub_chamfer, max_frame_age_s=0.2, sinks=[sink.cycle], event_sinks=[sink.event])
    return loop, motors, sink


def start_control(loop) -> None:
    loop.load_policy(ConstantPolicy([0.05, 0.05]), INFO)
    assert loop.set_target(TARGET)  # IDLE with a model: control starts, torque on


def test_an_unplugged_adapter_faults_the_loop_which_keeps_running_and_resets_once_it_is_back(
        emulator, monkeypatch, caplog):
    trouble = PortTrouble(monkeypatch)
    loop, motors, sink = make_loop(emulator)
    with loop, caplog.at_level(logging.ERROR):
        loop.run(cycles=2)
        start_control(loop)
        loop.run(cycles=3)
        assert emulator.snapshot(1).torque_enabled and emulator.snapshot(1).delivered_current > 0
        trouble.unplugged = True
        loop.run(cycles=5)  # the fault cycle and four more: the loop keeps running
        assert loop.mode is Mode.FAULT and motors.lifecycle is Lifecycle.PASSIVE
        assert "DeviceConnectionError" in loop.status().fault and "serial port error" in loop.status().fault
        assert [e.error for e in sink.events if e.kind == "fault"][0] == "DeviceConnectionError"
        assert [r.mode for r in sink.cycles[-4:]] == [Mode.FAULT] * 4
        assert "unexpected error" not in caplog.text
        # what stops motors the daemon can no longer reach: their Bus Watchdog (polled: it trips once the
        # emulator judges it, WATCHDOG_MS after the last packet)
        assert wait_until(lambda: tripped(emulator), TRIP_TIMEOUT_S)
        assert loop.reset_fault() is Mode.FAULT  # still unplugged: the old port closed, a new one fails to open
        assert "serial port error" in loop.status().fault
        trouble.unplugged = False
        assert loop.reset_fault() is Mode.IDLE
        assert not emulator.snapshot(1).torque_enabled and not emulator.snapshot(2).torque_enabled
        loop.run(cycles=3)
        assert loop.mode is Mode.IDLE and loop.status().fault is None
        start_control(loop)
        loop.run(cycles=3)
        assert loop.mode is Mode.CONTROL and emulator.snapshot(2).torque_enabled
    assert not emulator.snapshot(1).torque_enabled and np.all(sink.cycles[-1].torque != 0)


def test_a_bus_that_cannot_be_opened_starts_the_loop_in_fault_until_reset_fault_finds_it(emulator, monkeypatch):
    trouble = PortTrouble(monkeypatch)
    trouble.unplugged = True
    loop, motors, sink = make_loop(emulator)
    with loop:  # open() does not raise: a service keeps serving with a loose cable
        assert loop.mode is Mode.FAULT and motors.lifecycle is Lifecycle.DISCONNECTED
        assert "at start-up" in loop.status().fault and "serial port error" in loop.status().fault
        assert [e.error for e in sink.events if e.kind == "fault"] == ["DeviceConnectionError"]
        loop.run(cycles=3)
        assert [r.mode for r in sink.cycles[-3:]] == [Mode.FAULT] * 3
        trouble.unplugged = False
        assert loop.reset_fault() is Mode.IDLE and loop.status().fault is None
        start_control(loop)
        loop.run(cycles=3)
        assert loop.mode is Mode.CONTROL and emulator.snapshot(1).torque_enabled
    assert not emulator.snapshot(1).torque_enabled


def test_reset_fault_reboots_a_motor_with_a_latched_hardware_error_and_keeps_fault_while_it_persists(emulator):
    loop, motors, sink = make_loop(emulator)
    with loop:
        loop.run(cycles=2)
        start_control(loop)
        loop.run(cycles=2)
        emulator.set_hardware_error(2, HardwareError.OVERLOAD, cause_persists=True)
        loop.run(cycles=2)
        assert loop.mode is Mode.FAULT and "motor 2: hardware error: overload" in loop.status().fault
        assert "`dnctl reset-fault`" in loop.status().fault  # what to do while the daemon holds the port
        assert loop.reset_fault() is Mode.FAULT  # rebooted, and the overload is back
        assert "MotorFault: motor 2: hardware error: overload" in loop.status().fault
        assert [emulator.snapshot(i).reboots for i in (1, 2)] == [0, 1]
        emulator.set_hardware_error(2, HardwareError.OVERLOAD)  # the cause fixed, the error still latched
        assert loop.reset_fault() is Mode.IDLE
        assert [emulator.snapshot(i).reboots for i in (1, 2)] == [0, 2]
        assert emulator.snapshot(2).hardware_error == 0 and not emulator.snapshot(2).torque_enabled
        loop.run(cycles=2)
        start_control(loop)  # the activation that faulted again before, with the error still latched
        loop.run(cycles=3)
        assert loop.mode is Mode.CONTROL and emulator.snapshot(2).torque_enabled
    assert [e.kind for e in sink.events].count("fault") == 2  # the overload, then the failed reset


def test_status_carries_the_bus_health_and_dnctl_status_shows_it(emulator, monkeypatch):
    from daemon.commands import status_result
    from tools.cmd_daemon import _diagnostics_lines
    monkeypatch.setattr("drivers.dynamixel.bus.usb_latency_timer_ms", lambda port: 16)  # the stock FTDI timer
    # a 2 s packet timeout: every reply comes here, and one the emulator was descheduled for (past the 34 ms
    # one on a loaded machine) must not count as lost in the figures checked below
    from drivers.dynamixel import bus as bus_module
    real = bus_module.make_port_handler
    monkeypatch.setattr(bus_module, "make_port_handler",
                        lambda sdk, port, latency_ms, exclusive=True: real(sdk, port, 1000.0, exclusive))
    loop, _, sink = make_loop(emulator)
    with loop:
        loop.run(cycles=3)
        health = loop.status().motors_diagnostics
        assert health.transactions >= 3 and health.total_errors == (0, 0) and health.stale == (False, False)
        assert all(v > 0 for v in health.voltage_v) and len(health.temperature_c) == 2
        diagnostics = status_result(loop.status(), {})["diagnostics"]
        assert diagnostics["camera"] is None and diagnostics["motors"]["transactions"] >= 3
        (line,) = _diagnostics_lines(diagnostics)
        assert line.startswith("motor bus 0 lost replies in ") and " sync reads, " in line and " V, " in line
        # a warning in status, and a health event from the loop's first check
        (warning,) = status_result(loop.status(), {})["warnings"]
        assert warning.startswith(f"the USB latency timer of {emulator.port} is 16 ms, not 1 ms")
        assert "udevadm" in warning
        assert [e.warnings for e in sink.events if e.kind == "health"] == [[warning]]
        assert diagnostics["motors"]["temperature_limit_c"] == (80.0, 80.0)  # the factory limit, read at connect


def test_a_port_without_a_usb_latency_timer_gets_no_latency_warning(emulator):
    # the emulator's pty has no FTDI timer: config_for's 16 ms is the packet timeout's, nothing to fix
    loop, _, sink = make_loop(emulator)
    with loop:
        loop.run(cycles=3)
        assert loop.status().warnings == () and not [e for e in sink.events if e.kind == "health"]
