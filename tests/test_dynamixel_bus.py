"""DynamixelMotorBus over the XM430 emulator, through the real dynamixel_sdk: set-up, exact units, one sync
read + one sync write per cycle, the bus watchdog, tolerated and fatal communication faults, hardware
errors, reboot, and the shipped contract checker."""
import logging
import math
import sys
import termios
import threading
import time

import numpy as np
import pytest
import serial

from drivers.base import Lifecycle
from drivers.checker import check_motor_bus
from drivers.clock import RealClock
from drivers.config import MotorsConfig
from drivers.dynamixel import control_table as ct
from drivers.dynamixel import bus as bus_module
from drivers.dynamixel import sdk as dxl_sdk
from drivers.dynamixel.bus import DynamixelMotorBus
from drivers.dynamixel.emulator import EmulatorSettings, Fault, Xm430Emulator
from drivers.dynamixel.faults import HardwareError
from drivers.dynamixel.units import CURRENT_UNIT_A, POSITION_UNIT_RAD, VELOCITY_UNIT_RAD_S
from drivers.errors import (ConfigError, DeviceConnectionError, DeviceError, LifecycleError, MissingExtraError,
                            MotorFault)
from drivers.registry import BackendContext, create_motor_bus
from test_daemon_support import wait_until

W350_KT = 4.1 / 2.3
# A Bus Watchdog the tests' own pauses never reach: this test thread sleeps and the emulator process can be
# descheduled on the shared machine, so a 100 ms one (the default) fed from here could trip with nothing
# wrong. 500 ms = 25 units of 20 ms. Where the watchdog plays no part, 0 (off).
WATCHDOG_MS = 500
WATCHDOG_UNITS = WATCHDOG_MS // ct.BUS_WATCHDOG_UNIT_MS
TRIP_TIMEOUT_S = 10.0  # how long a test waits for a watchdog that must trip (generous: polled)


def tripped(emulator, ids=(1, 2)) -> bool:
    """Whether every motor in ``ids`` has its Bus Watchdog tripped and delivers no current. The emulator
    judges its watchdogs only on an idle tick, so a snapshot can be behind: poll this, never sleep-then-look."""
    return all(s.watchdog_tripped and s.delivered_current == 0 for s in map(emulator.snapshot, ids))


@pytest.fixture
def emulator():
    with Xm430Emulator(EmulatorSettings(ids=(1, 2))) as running:
        yield running


def config_for(emulator, **changes) -> MotorsConfig:
    # The SDK's 16 ms latency term (a 34 ms packet timeout) and 5 tolerated errors: the emulator process can
    # be descheduled for tens of ms on the shared 2-core machine, which must not fake a silent motor.
    values = dict(type="dynamixel", port=emulator.port, ids=(1, 2), model="XM430-W350", latency_timer_ms=16,
                  max_consecutive_errors=5)
    values.update(changes)
    return MotorsConfig(**values)


def make_bus(emulator, **changes) -> DynamixelMotorBus:
    return DynamixelMotorBus(config_for(emulator, **changes), clock=time.monotonic)


class PortTrouble:
    """Wraps the port handlers the bus creates (the real SDK PortHandler on the emulator's pty).
    ``short_sync_writes``: that many SYNC WRITE packets write nothing (the SDK then returns COMM_TX_FAIL).
    ``lost_sync_writes``: that many SYNC WRITE packets go out whole but never arrive (corrupted on the line).
    ``lost_goal_writes``: that many single WRITEs of Goal Current never reach the motors (no status reply).
    ``lost_watchdog_arming``: likewise for single WRITEs of a non-zero Bus Watchdog (arming it; 0 gets through).
    ``unplugged``: the serial port fails as pyserial's does once the U2D2 is pulled out: reads and writes
    raise SerialException (an OSError), the input flush at the start of each transaction termios.error;
    ``port_calls_until_unplugged``: unplug after that many more calls."""

    def __init__(self, monkeypatch):
        self.short_sync_writes = 0
        self.lost_sync_writes = 0
        self.lost_goal_writes = 0
        self.lost_watchdog_arming = 0
        self.unplugged = False
        self.port_calls_until_unplugged = None
        real = bus_module.make_port_handler

        def make(sdk, port_name, latency_timer_ms, exclusive=True):
            handler = real(sdk, port_name, latency_timer_ms, exclusive)
            write, read, clear = handler.writePort, handler.readPort, handler.clearPort

            def write_port(packet):
                self._port_call()
                if self.short_sync_writes and packet[7] == 0x83:  # the instruction byte: SYNC WRITE
                    self.short_sync_writes -= 1
                    return 0
                if self.lost_sync_writes and packet[7] == 0x83:
                    self.lost_sync_writes -= 1
                    return len(packet)  # "sent", never arrives
                is_write = packet[7] == 0x03  # WRITE: the address follows the instruction byte, then the data
                address = packet[8] | packet[9] << 8 if is_write else None
                if self.lost_goal_writes and address == ct.GOAL_CURRENT.address:
                    self.lost_goal_writes -= 1
                    return len(packet)  # "sent", never arrives
                if self.lost_watchdog_arming and address == ct.BUS_WATCHDOG.address and packet[10]:
                    self.lost_watchdog_arming -= 1
                    return len(packet)
                return write(packet)

            def read_port(length):
                self._port_call()
                return read(length)

            def clear_port():
                if not self._unplug_due():
                    return clear()
                tty = handler.ser
                tty.reset_input_buffer = hung_up_flush  # what tcflush does on the tty of a removed adapter
                try:
                    return clear()
                finally:
                    del tty.reset_input_buffer

            handler.writePort, handler.readPort, handler.clearPort = write_port, read_port, clear_port
            return handler

        monkeypatch.setattr(bus_module, "make_port_handler", make)

    def _unplug_due(self) -> bool:
        """Counts one port call; whether the adapter is unplugged for it."""
        if self.port_calls_until_unplugged is not None:
            self.port_calls_until_unplugged -= 1
            if self.port_calls_until_unplugged < 0:
                self.unplugged, self.port_calls_until_unplugged = True, None
        return self.unplugged

    def _port_call(self):
        if self._unplug_due():
            raise serial.SerialException("write failed: [Errno 5] Input/output error")


def hung_up_flush():
    raise termios.error(5, "Input/output error")


@pytest.fixture
def port_trouble(monkeypatch):
    return PortTrouble(monkeypatch)


def test_connect_configures_every_motor_for_current_control(emulator):
    with make_bus(emulator, current_limit_a=1.0) as bus:
        assert [info.model for info in bus.motor_info] == ["XM430-W350"] * 2
        for motor_id in (1, 2):
            snapshot = emulator.snapshot(motor_id)
            assert snapshot.operating_mode == ct.OPERATING_MODE_CURRENT
            assert snapshot.return_delay_time == 0
            # the motor's own limit is tau_max's current (0.2 Nm: 41 units), not the far larger 1 A
            assert snapshot.current_limit == int(0.2 / (W350_KT * CURRENT_UNIT_A)) == 41
            assert not snapshot.torque_enabled and snapshot.bus_watchdog == 0
            assert snapshot.indirect_addresses[:ct.STATE_LAYOUT.length] == ct.STATE_LAYOUT.indirect_addresses()
        assert bus.health.latency_timer_ms == 16


def test_the_hardware_current_limit_is_the_smaller_of_tau_max_and_current_limit_a(emulator):
    with make_bus(emulator, current_limit_a=0.05, torque_offset=(0.01,)) as bus:
        assert [emulator.snapshot(i).current_limit for i in (1, 2)] == [18] * 2  # 18 x 2.69 mA = 48.4 mA <= 50 mA
    with make_bus(emulator, tau_max=0.1, torque_offset=(0.01,)) as bus:
        low, high = bus.torque_model.command_range
        # the offset makes the range lopsided: the limit covers its larger side, -(0.1 + 0.01) Nm
        assert list(low) == [int(-0.11 / (W350_KT * CURRENT_UNIT_A))] * 2 and high[0] < -low[0]
        assert [emulator.snapshot(i).current_limit for i in (1, 2)] == [-int(low[0])] * 2


def test_an_unusual_torque_constant_is_warned_about_once_per_start(emulator, caplog):
    # The bus has its torque model from motors.model at construction; connecting to motors of that model
    # keeps it, so the warning is not said a second time.
    with caplog.at_level(logging.WARNING, logger="dnctl"):
        with make_bus(emulator, torque_constant=(0.9,)):
            pass
    warned = [r for r in caplog.records if "torque_constant far from" in r.getMessage()]
    assert len(warned) == 1 and "actuator 0: 0.9 Nm/A" in warned[0].getMessage()


def test_every_reply_answers_its_own_instruction_on_a_reconnect(emulator):
    # A motor already at Status Return Level 2 answers the level write too; that reply must not be taken for
    # the answer to a later read during set-up (which would put every read after it one reply behind).
    with make_bus(emulator):  # the first set-up writes what differs from the factory values
        pass
    for _ in range(3):  # then every read during set-up sees the table as it is
        bus = make_bus(emulator)
        seen = []
        read = bus._read_item
        bus._read_item = lambda motor_id, item: seen.append((motor_id, item, read(motor_id, item))) or seen[-1][2]
        with bus:
            for motor_id, item, value in seen:
                if item is not ct.FIRMWARE_VERSION:
                    table = int.from_bytes(emulator.read_table(motor_id, item.address, item.size), "little",
                                           signed=item.signed)
                    assert value == table, f"motor {motor_id} {item.name}"
        assert {item for _, item, _ in seen} >= {ct.OPERATING_MODE, ct.CURRENT_LIMIT, ct.SHUTDOWN}


def test_a_setting_that_does_not_take_is_refused_at_connect(emulator):
    # Operating Mode written and confirmed, yet still position control when read back: the bus must not
    # go on to drive currents into a motor that is not in current control.
    sdk = dxl_sdk.import_sdk()
    port = sdk.PortHandler(emulator.port)
    assert port.openPort() and port.setBaudRate(1_000_000)
    try:
        packet = sdk.PacketHandler(2.0)
        packet.write1ByteTxRx(port, 2, ct.TORQUE_ENABLE.address, 0)
        packet.write1ByteTxRx(port, 2, ct.OPERATING_MODE.address, 3)  # position control
    finally:
        port.closePort()
    bus = make_bus(emulator)
    write = bus._write_item
    bus._write_item = lambda motor_id, item, value: None if item is ct.OPERATING_MODE else write(motor_id, item, value)
    with pytest.raises(DeviceConnectionError, match=r"motor \d: Operating Mode reads 3 after writing 0"):
        bus.connect()
    with make_bus(emulator):  # a write that takes: set up as before
        assert emulator.snapshot(2).operating_mode == ct.OPERATING_MODE_CURRENT


@pytest.mark.parametrize("level", [0, 1])
def test_a_motor_left_at_a_low_status_return_level_is_set_up(emulator, level):
    # Status Return Level is RAM: another tool can leave it at 0 (a motor then answers pings only) or 1 (no
    # write is confirmed) until a power cycle. The bus must raise it before its first read.
    sdk = dxl_sdk.import_sdk()
    port = sdk.PortHandler(emulator.port)
    assert port.openPort() and port.setBaudRate(1_000_000)
    try:
        sdk.PacketHandler(2.0).write1ByteTxOnly(port, 2, ct.STATUS_RETURN_LEVEL.address, level)
    finally:
        port.closePort()
    assert emulator.read_table(2, ct.STATUS_RETURN_LEVEL.address, 1)[0] == level
    with make_bus(emulator) as bus:
        assert [info.firmware for info in bus.motor_info] == [
            emulator.read_table(i, ct.FIRMWARE_VERSION.address, 1)[0] for i in (1, 2)]
        assert emulator.read_table(2, ct.STATUS_RETURN_LEVEL.address, 1)[0] == 2
        assert emulator.snapshot(2).operating_mode == ct.OPERATING_MODE_CURRENT


def test_connect_restores_the_shutdown_bits_that_cut_torque(emulator):
    with make_bus(emulator) as bus:
        bus._write_item(1, ct.SHUTDOWN, 0b000001)  # someone left only Input Voltage set
    with make_bus(emulator):
        assert emulator.read_table(1, ct.SHUTDOWN.address, 1)[0] == 0b110101  # theirs kept, the defaults back
        assert emulator.read_table(2, ct.SHUTDOWN.address, 1)[0] == ct.SHUTDOWN.default


def test_connect_clears_torque_on_by_goal_update_and_keeps_the_direction(emulator):
    # Drive Mode bit 3 (set with the Wizard, firmware v45+): a goal write with torque off turns torque on.
    # dnctl holds torque off outside ACTIVE, so that must not happen behind it; bit 0 (reverse) is the user's.
    mode = ct.DRIVE_MODE_TORQUE_ON_BY_GOAL | ct.DRIVE_MODE_REVERSE
    with make_bus(emulator) as bus:
        bus._write_item(1, ct.DRIVE_MODE, mode)
        bus._write_item(1, ct.GOAL_CURRENT, 0)
        assert emulator.snapshot(1).torque_enabled  # the emulator obeys the bit, as the motor does
        bus._write_item(1, ct.TORQUE_ENABLE, 0)
    with make_bus(emulator) as bus:
        assert emulator.read_table(1, ct.DRIVE_MODE.address, 1)[0] == ct.DRIVE_MODE_REVERSE
        assert "motor 1 Drive Mode 9 -> 1" in bus.settings_changed()
        bus._write_item(1, ct.GOAL_CURRENT, 0)
        assert not emulator.snapshot(1).torque_enabled
        bus._write_item(1, ct.DRIVE_MODE, mode)
        emulator.set_hardware_error(1, HardwareError.OVERLOAD)  # after a shutdown error only REBOOT restores it
        bus._write_item(1, ct.GOAL_CURRENT, 0)
        assert not emulator.snapshot(1).torque_enabled


def test_the_configured_direction_is_set_at_connect_and_left_alone_without_one(emulator):
    with make_bus(emulator) as bus:
        bus._write_item(2, ct.DRIVE_MODE, ct.DRIVE_MODE_REVERSE)  # set with the Wizard
    with make_bus(emulator) as bus:  # reverse = (): as found, and the bus says what it found
        assert [emulator.read_table(i, ct.DRIVE_MODE.address, 1)[0] for i in (1, 2)] == [0, 1]
        assert bus.reverse == (False, True)
    with make_bus(emulator, reverse=(True, False)) as bus:
        assert [emulator.read_table(i, ct.DRIVE_MODE.address, 1)[0] for i in (1, 2)] == [1, 0]
        assert {"motor 1 Drive Mode 0 -> 1", "motor 2 Drive Mode 1 -> 0"} <= set(bus.settings_changed())
        assert bus.reverse == (True, False)
    with make_bus(emulator, reverse=(False,)) as bus:  # one for all
        assert [emulator.read_table(i, ct.DRIVE_MODE.address, 1)[0] for i in (1, 2)] == [0, 0]
        assert bus.reverse == (False, False)


def test_the_direction_is_known_only_once_connected(emulator):
    with pytest.raises(DeviceError, match="connect first"):
        make_bus(emulator).reverse
    with pytest.raises(DeviceError, match="Homing Offsets are read at connect"):
        make_bus(emulator).zero_offset_rad
    with pytest.raises(ConfigError, match="reverse"):
        config_for(emulator, reverse=(True, False, True))


def test_firmware_without_a_bus_watchdog_is_refused_unless_the_watchdog_is_off():
    # before v38 an XM430 has no Bus Watchdog: a killed daemon would leave it holding its last goal
    with Xm430Emulator(EmulatorSettings(ids=(1, 2), firmware=37)) as old:
        with pytest.raises(DeviceConnectionError, match="motor 1: firmware v37 has no Bus Watchdog"):
            make_bus(old, watchdog_ms=WATCHDOG_MS).connect()
        with make_bus(old, watchdog_ms=0) as bus:  # said to be off: taken (with a warning)
            assert [info.firmware for info in bus.motor_info] == [37, 37]


def test_model_is_read_from_the_motors_and_checked(emulator):
    with make_bus(emulator, model="") as bus:
        assert bus.actuator_models == ("XM430-W350", "XM430-W350")
        assert np.allclose(bus.tau_max, 0.2)
    with pytest.raises(DeviceConnectionError, match="ID 1 is XM430-W350"):
        make_bus(emulator, model="XM430-W210").connect()
    with pytest.raises(DeviceConnectionError, match="motor 3 does not answer a ping"):
        make_bus(emulator, ids=(1, 3)).connect()


def test_values_and_units_are_exact_both_ways(emulator):
    emulator.pin_present(1, position=-123_456, velocity=-77, current=-41)
    emulator.pin_present(2, position=2_000_000_000, velocity=1023, current=1193)
    emulator.set_environment(2, voltage_raw=118, temperature_raw=47)
    with make_bus(emulator, torque_offset=(0.01,)) as bus:
        state = bus.read()
        assert state.position.tolist() == [-123_456 * POSITION_UNIT_RAD, 2_000_000_000 * POSITION_UNIT_RAD]
        assert state.velocity.tolist() == [-77 * VELOCITY_UNIT_RAD_S, 1023 * VELOCITY_UNIT_RAD_S]
        assert state.current_raw.tolist() == [-41, 1193]
        assert state.torque.tolist() == pytest.approx([W350_KT * -41 * CURRENT_UNIT_A + 0.01,
                                                       W350_KT * 1193 * CURRENT_UNIT_A + 0.01], abs=1e-15)
        assert bus.health.voltage_v[1] == pytest.approx(11.8) and bus.health.temperature_c[1] == 47
        bus.activate()
        low, high = bus.torque_model.command_range
        assert (low[0], high[0]) == (-43, 39)  # +-0.2 Nm around the 0.01 Nm offset, 5 mNm per unit
        for raw in (low[0], -17, -1, 0, 1, 20, high[0]):
            applied = bus.write(bus.torque_model.torque(np.array([raw, raw])))
            assert applied.current_raw.tolist() == [raw, raw]
            assert (emulator.snapshot(1).goal_current, emulator.snapshot(2).goal_current) == (raw, raw)


def test_health_read_from_another_thread_is_one_read_whole(emulator, monkeypatch):
    # `status` reads the health on the command thread while the loop decodes a read. Seen in the middle of
    # decoding the second motor, it must still be the previous read's, not motor 1 new and motor 2 old.
    with make_bus(emulator) as bus:
        bus.read()
        before = bus.health
        for motor_id in (1, 2):
            emulator.set_environment(motor_id, voltage_raw=115, temperature_raw=51)
        seen = []
        decode = bus_module.temperature_to_celsius

        def decode_and_look(raw):
            seen.append(bus.health)
            return decode(raw)

        monkeypatch.setattr(bus_module, "temperature_to_celsius", decode_and_look)
        bus.read()
        assert len(seen) == 2 and seen[1] == before
        assert bus.health.voltage_v == pytest.approx((11.5, 11.5)) and bus.health.temperature_c == (51, 51)
        assert bus.health.transactions == before.transactions + 1


def test_two_motor_cycle_is_one_sync_read_and_one_sync_write(emulator, monkeypatch):
    # Every reply comes in this test, so a long packet timeout costs nothing, and a reply that the emulator
    # process was descheduled for (tens of ms on a loaded machine, past the 34 ms one) is not a lost one:
    # an error counted below is the bus's or the emulator's, never the machine's load.
    real = bus_module.make_port_handler
    monkeypatch.setattr(bus_module, "make_port_handler",  # a 2 s packet timeout (setPacketTimeout)
                        lambda sdk, port, latency_ms, exclusive=True: real(sdk, port, 1000.0, exclusive))
    with make_bus(emulator, watchdog_ms=0) as bus:  # the pause below must not trip a watchdog
        bus.activate()
        before = [emulator.snapshot(i).instructions_seen for i in (1, 2)]
        cycles = 30
        for _ in range(cycles):
            bus.read()
            applied = bus.write([0.15, -0.15])
        after = [emulator.snapshot(i).instructions_seen for i in (1, 2)]
        assert [b - a for a, b in zip(before, after)] == [2 * cycles] * 2  # each motor saw 2 packets a cycle
        assert applied.torque.tolist() == pytest.approx([0.15, -0.15], abs=W350_KT * CURRENT_UNIT_A / 2)
        # The plant runs on the emulator's clock: 30 back-to-back cycles can take only a few ms on a fast
        # machine (0.096 rad/s seen), so the torque is held (no watchdog to cut it) until it has moved.
        moved = []
        assert wait_until(lambda: moved.append(bus.read()) or (moved[-1].velocity[0] > 0.1
                                                                and moved[-1].velocity[1] < -0.1), 10)
        # Every read answered by both motors, from connect on: a fault the tolerance would hide (a reply lost
        # or taken for corrupt now and then) still fails here.
        assert bus.health.total_errors == (0, 0)


def test_watchdog_trips_when_commands_stop(emulator):
    with make_bus(emulator, watchdog_ms=WATCHDOG_MS) as bus:
        bus.activate()
        assert emulator.snapshot(1).bus_watchdog == WATCHDOG_UNITS
        for _ in range(10):  # a healthy 30 Hz loop keeps it fed
            bus.read()
            bus.write([0.1, 0.1])
            time.sleep(1 / 30)
        assert not emulator.snapshot(1).watchdog_tripped
        assert emulator.snapshot(1).delivered_current > 0 and emulator.snapshot(2).delivered_current > 0
        # the daemon "dies": nothing more is sent, and both motors stop by themselves
        assert wait_until(lambda: tripped(emulator), TRIP_TIMEOUT_S)
        with pytest.raises(MotorFault, match="bus watchdog expired") as fault:
            bus.read()
        assert fault.value.motor_id == 1
        with pytest.raises(MotorFault):
            bus.write([0.1, 0.1])  # refused while faulted
        bus.deactivate()
        # Torque off leaves the watchdog alone: on a motor that missed the torque off it is the only stop.
        assert all(emulator.snapshot(i).watchdog_tripped for i in (1, 2))
        bus.activate()  # a watchdog trip needs no reboot: activation clears it and re-arms
        assert not emulator.snapshot(1).watchdog_tripped and emulator.snapshot(1).torque_enabled


def test_a_motor_that_resets_with_torque_on_is_a_fault(emulator):
    # A dip in a motor's supply resets it: RAM back at defaults (torque off, watchdog disarmed), EEPROM kept.
    # Silent for 0.2 s (the emulator's reboot_s) it is within the read tolerance; once it answers again it
    # must not pass for a motor that takes the goals written to it.
    with make_bus(emulator, watchdog_ms=WATCHDOG_MS) as bus:  # motor 2's must not trip while motor 1 is silent
        bus.activate()
        bus.read()
        bus.write([0.15, 0.15])
        with bus._lock:  # the reset, made by the REBOOT instruction, which restores RAM as a power-on does
            bus._packet.reboot(bus._port, 1)
        reset = rf"Torque Enable 0 \(1 set\), Bus Watchdog 0 \({WATCHDOG_UNITS} set\)"
        with pytest.raises(MotorFault, match=reset) as fault:
            for _ in range(60):
                time.sleep(1 / 30)
                bus.read()
                bus.write([0.15, 0.15])
        assert fault.value.motor_id == 1 and "reset" in str(fault.value)
        assert not emulator.snapshot(2).torque_enabled  # every fault turns torque off everywhere
        bus.deactivate()
        bus.activate()  # set up again: torque on and the watchdog armed
        assert emulator.snapshot(1).torque_enabled and emulator.snapshot(1).bus_watchdog == WATCHDOG_UNITS
        bus.read()


def test_torque_turned_on_behind_the_bus_while_passive_is_a_fault_that_turns_it_off(emulator):
    # In IDLE dnctl holds torque off; a motor that reads Torque Enable 1 then was switched on by something
    # else (another program, a second interface on the bus) and would take its goals unwatched.
    with make_bus(emulator) as bus:
        bus.read()  # passive, torque off: no fault
        with bus._lock:  # the foreign write
            bus._write_item(2, ct.TORQUE_ENABLE, 1)
        assert emulator.snapshot(2).torque_enabled
        with pytest.raises(MotorFault, match="torque is on while dnctl holds it off") as fault:
            bus.read()
        assert fault.value.motor_id == 2 and not emulator.snapshot(2).torque_enabled
        bus.activate()  # dnctl's own torque on is not foreign
        bus.read()
        bus.deactivate()
        bus.read()


def test_a_connect_that_fails_half_way_still_turns_torque_off(emulator):
    # A motor may hold torque from before (another tool; a run killed with watchdog_ms = 0 and no stop hook).
    # The daemon that then fails to connect (motor 2's cable out) sits in FAULT: motor 1 must not go on.
    old = make_bus(emulator, watchdog_ms=0)
    old.connect()
    old.activate()
    old.write([0.15, 0.15])
    old._port.closePort()  # the process dies without a torque off
    assert emulator.snapshot(1).torque_enabled and emulator.snapshot(1).delivered_current > 0
    emulator.inject(2, Fault("no_reply"))
    with pytest.raises(DeviceConnectionError):
        make_bus(emulator, watchdog_ms=0).connect()
    assert not emulator.snapshot(1).torque_enabled and emulator.snapshot(1).delivered_current == 0


def test_a_silent_motor_becomes_a_fault_naming_it_after_the_tolerance(emulator):
    # a 100 ms latency term (a 202 ms packet timeout): motor 1 stays live even when the emulator process is
    # descheduled for tens of ms on a loaded machine; the pauses must not trip a watchdog
    with make_bus(emulator, max_consecutive_errors=3, watchdog_ms=0, latency_timer_ms=100) as bus:
        bus.activate()
        assert not bus.read().held
        bus.write([0.1, 0.1])
        time.sleep(0.1)
        good = bus.read()
        assert abs(good.velocity[1]) > 0.05  # on its way: where it is when silent is not where it was
        emulator.inject(2, Fault("no_reply"))
        for k in range(2):  # tolerated: motor 2 holds its last values, motor 1 stays live
            time.sleep(0.05)
            state = bus.read()
            assert bus.health.stale == (False, True) and bus.health.consecutive_errors[1] == k + 1
            assert state.velocity[1] == good.velocity[1] and state.position[0] != good.position[0]
            # its joint moved on: the held position is where the last velocity took it since that reply
            moved = good.velocity[1] * (state.timestamp - good.timestamp)
            assert state.position[1] == pytest.approx(good.position[1] + moved, abs=1e-12)
            assert state.held and state.held_joints == (1,)  # motor 2: so RECORD does not record it as measured
        with pytest.raises(MotorFault, match="no valid reply in 3 consecutive reads") as fault:
            bus.read()
        assert fault.value.motor_id == 2 and "timeout" in fault.value.reason
        assert not emulator.snapshot(1).torque_enabled  # torque off attempted on the others: done
        assert not emulator.snapshot(2).torque_enabled  # it obeys writes, only its replies are lost
        assert emulator.snapshot(1).goal_current == 0


def test_corrupt_and_late_replies_within_the_tolerance_are_survived(emulator):
    # a 100 ms latency term (a 202 ms packet timeout), so that only the injected late reply is late on a loaded
    # machine; a 1 s watchdog: this test pauses the "loop" for 0.4 s
    with make_bus(emulator, watchdog_ms=1000, latency_timer_ms=100) as bus:
        bus.activate()
        emulator.inject(1, Fault("corrupt_crc", count=2))
        for _ in range(2):
            bus.read()
            assert bus.health.stale[0]
        bus.read()
        assert bus.health.stale == (False, False) and bus.health.total_errors[0] >= 2
        assert "corrupt" in bus.health.last_error[0] or bus.health.total_errors[0] > 2
        emulator.inject(2, Fault("late_reply", count=1, delay_s=0.3))  # past the 202 ms packet timeout
        bus.read()
        assert bus.health.stale[1]
        time.sleep(0.4)
        bus.read()
        assert bus.health.stale == (False, False)
        assert emulator.snapshot(1).torque_enabled


def test_a_write_that_does_not_go_out_returns_the_goal_the_motors_keep(emulator, port_trouble):
    with make_bus(emulator, max_consecutive_errors=3) as bus:
        bus.activate()
        port_trouble.short_sync_writes = 1
        assert bus.write([0.1, -0.1]).current_raw.tolist() == [0, 0]  # still activate()'s goal 0
        sent = bus.write([0.1, -0.1])
        assert sent.current_raw.tolist() != [0, 0]
        port_trouble.short_sync_writes = 2
        for _ in range(2):
            kept = bus.write([-0.15, 0.15])
            assert kept.current_raw.tolist() == sent.current_raw.tolist() and kept.timestamp == sent.timestamp
            assert emulator.snapshot(1).goal_current == sent.current_raw[0]  # the motor did keep it
        newer = bus.write([-0.15, 0.15])  # a success resets the count of failures in a row
        assert newer.current_raw[0] < 0 and emulator.snapshot(1).goal_current == newer.current_raw[0]
        port_trouble.short_sync_writes = 3
        for _ in range(2):
            assert bus.write([0.05, 0.05]).current_raw.tolist() == newer.current_raw.tolist()
        with pytest.raises(DeviceConnectionError, match="sync write failed 3 times in a row"):
            bus.write([0.05, 0.05])
        assert bus.fault is not None and not emulator.snapshot(1).torque_enabled


def test_goal_writes_lost_on_the_line_are_counted_and_a_fault_after_the_tolerance(emulator, port_trouble):
    # A sync write has no reply: one corrupted on the line leaves the motors on their previous goal while the
    # bus believes it sent the new one. Only reading Goal Current back shows it.
    with make_bus(emulator, max_consecutive_errors=3) as bus:
        bus.activate()
        bus.write([0.1, -0.1])
        bus.read()
        assert bus.health.lost_goal_writes == (0, 0)
        port_trouble.lost_sync_writes = 2
        for k, torque in enumerate(([-0.1, 0.1], [0.05, 0.05])):  # tolerated: counted, torque stays on
            sent = bus.write(torque)
            bus.read()
            assert bus.health.lost_goal_writes == (k + 1, k + 1)
            assert emulator.snapshot(1).goal_current != sent.current_raw[0]
        bus.write([-0.05, -0.05])  # one that arrives resets the count in a row, not the total
        bus.read()
        assert bus.health.lost_goal_writes == (2, 2) and emulator.snapshot(1).torque_enabled
        port_trouble.lost_sync_writes = 3
        for torque in ([0.1, 0.1], [-0.1, -0.1]):
            bus.write(torque)
            bus.read()
        bus.write([0.15, 0.15])
        with pytest.raises(MotorFault, match="holds Goal Current .* at 3 reads in a row: its goal writes are "
                                             "lost") as fault:
            bus.read()
        assert fault.value.motor_id == 1
        assert not emulator.snapshot(1).torque_enabled and not emulator.snapshot(2).torque_enabled


def test_the_goal_check_runs_only_with_torque_on_and_starts_afresh_at_each_activate(emulator, port_trouble):
    with make_bus(emulator, max_consecutive_errors=3) as bus:
        bus.activate()
        bus.write([0.1, 0.1])
        bus.read()
        port_trouble.lost_sync_writes = 2
        for torque in ([-0.1, -0.1], [0.05, 0.05]):
            bus.write(torque)
            bus.read()
        assert bus.health.lost_goal_writes == (2, 2)
        bus.deactivate()  # goal 0, torque off: what the bus sent last is no longer what the motors hold
        for _ in range(5):
            bus.read()
        assert bus.health.lost_goal_writes == (2, 2) and bus.health.goal_checks == (3, 3)
        bus.activate()  # a new count in a row: one more miss is no fault
        port_trouble.lost_sync_writes = 1
        bus.write([0.1, 0.1])
        bus.read()
        assert bus.health.lost_goal_writes == (3, 3) and emulator.snapshot(1).torque_enabled


def test_a_goal_written_behind_the_bus_is_a_fault(emulator):
    # Another program (or a second interface on the bus) writing goals: the motor obeys it, not dnctl.
    with make_bus(emulator, max_consecutive_errors=2) as bus:
        bus.activate()
        sent = bus.write([0.1, 0.1])
        bus.read()
        with bus._lock:
            bus._write_item(2, ct.GOAL_CURRENT, -int(sent.current_raw[1]))
        bus.read()
        assert bus.health.lost_goal_writes == (0, 1)
        with pytest.raises(MotorFault, match=f"holds Goal Current {-int(sent.current_raw[1])}, not the "
                                             f"{int(sent.current_raw[1])} dnctl sent") as fault:
            bus.read()
        assert fault.value.motor_id == 2 and not emulator.snapshot(2).torque_enabled


def test_activate_refuses_when_the_zero_goal_is_not_confirmed(emulator, port_trouble):
    with make_bus(emulator) as bus:
        port_trouble.lost_goal_writes = bus_module.ATTEMPTS  # every try for motor 1
        with pytest.raises(DeviceConnectionError, match="motor 1: write Goal Current = 0"):
            bus.activate()
        assert bus.lifecycle is Lifecycle.PASSIVE
        assert not any(emulator.snapshot(i).torque_enabled for i in (1, 2))
        bus.activate()
        assert emulator.snapshot(1).torque_enabled


def test_an_activate_that_fails_after_torque_on_turns_torque_off_again(emulator, port_trouble):
    # Torque is on on both motors when arming their watchdogs fails: activate() raises and the bus stays
    # PASSIVE, so nothing would ever turn that torque off (and no watchdog is armed to stop them).
    with make_bus(emulator, watchdog_ms=WATCHDOG_MS) as bus:
        port_trouble.lost_watchdog_arming = bus_module.ATTEMPTS  # every try for motor 1
        with pytest.raises(DeviceConnectionError, match=f"motor 1: write Bus Watchdog = {WATCHDOG_UNITS}"):
            bus.activate()
        assert bus.lifecycle is Lifecycle.PASSIVE
        assert not any(emulator.snapshot(i).torque_enabled for i in (1, 2))
        bus.activate()
        assert all(emulator.snapshot(i).bus_watchdog == WATCHDOG_UNITS for i in (1, 2))


def test_a_failed_activate_whose_torque_off_is_not_confirmed_says_so(emulator, port_trouble, caplog):
    # The bus stays PASSIVE after a failed activate, so no later deactivate tries again: a motor that did not
    # confirm the torque off must be named now.
    with make_bus(emulator, watchdog_ms=WATCHDOG_MS) as bus:
        port_trouble.lost_watchdog_arming = bus_module.ATTEMPTS
        torque_off_all = bus._torque_off_all

        def motor_2_unconfirmed():
            torque_off_all()
            return [2]

        bus._torque_off_all = motor_2_unconfirmed
        with caplog.at_level(logging.ERROR, logger=bus_module.log.name), pytest.raises(DeviceConnectionError):
            bus.activate()
        assert bus.lifecycle is Lifecycle.PASSIVE
        assert [r.levelno for r in caplog.records if "after the failed activate" in r.getMessage()] == [logging.ERROR]
        assert any("torque off was not confirmed by motor(s) 2: cut the motor power" in r.getMessage()
                   for r in caplog.records)
        caplog.clear()  # failed before any torque-on write (the zero goal not confirmed): news, not an alarm
        port_trouble.lost_goal_writes = bus_module.ATTEMPTS
        with caplog.at_level(logging.WARNING, logger=bus_module.log.name), pytest.raises(DeviceConnectionError):
            bus.activate()
        assert [r.levelno for r in caplog.records if "after the failed activate" in r.getMessage()] == [
            logging.WARNING]
        del bus._torque_off_all


def test_torque_comes_on_only_once_the_zero_goal_is_in_place(emulator):
    # A run killed with watchdog_ms = 0 leaves its goal in the motors' RAM; the next connect turns torque off
    # but leaves the goal. Torque on before goal 0 would drive that goal until the zero arrived.
    killed = make_bus(emulator, watchdog_ms=0)
    killed.connect()
    killed.activate()
    killed.write([0.15, 0.15])
    killed._close_port()
    with make_bus(emulator, watchdog_ms=0) as bus:
        assert emulator.snapshot(1).goal_current > 0 and not emulator.snapshot(1).torque_enabled
        driven = []  # what each motor drives the moment its torque comes on
        write_item = bus._write_item

        def watch(motor_id, item, value):
            write_item(motor_id, item, value)
            if item is ct.TORQUE_ENABLE and value == 1:
                driven.append((emulator.snapshot(motor_id).goal_current, emulator.snapshot(motor_id).delivered_current))

        bus._write_item = watch
        bus.activate()
        assert driven == [(0, 0), (0, 0)]


def test_activate_refuses_a_motor_that_keeps_its_old_goal_while_torque_is_off():
    # The goal 0 written before torque on is read back: a firmware that acknowledged it but kept a killed
    # run's goal would otherwise drive that goal from torque on until the first goal write.
    with Xm430Emulator(EmulatorSettings(ids=(1, 2), goal_needs_torque=True)) as emulator:
        killed = make_bus(emulator, watchdog_ms=0)
        killed.connect()
        killed.activate()
        killed.write([0.0, 0.15])  # motor 2 is left holding a goal
        killed._close_port()
        with make_bus(emulator, watchdog_ms=0) as bus:
            held = emulator.snapshot(2).goal_current
            assert held > 0
            with pytest.raises(MotorFault, match=f"motor 2: the motor holds Goal Current {held} after dnctl wrote 0 "
                                                 "with torque off, so torque on would apply that goal: torque "
                                                 "stays off"):
                bus.activate()
            assert bus.lifecycle is Lifecycle.PASSIVE
            assert not any(emulator.snapshot(i).torque_enabled for i in (1, 2))


def test_torque_comes_on_with_a_zero_goal_after_a_killed_run(emulator, port_trouble):
    killed = make_bus(emulator, watchdog_ms=WATCHDOG_MS)
    killed.connect()
    killed.activate()
    killed.write([0.15, 0.15])
    killed._close_port()  # the process dies: no torque off; the motors keep its goal in RAM
    assert wait_until(lambda: tripped(emulator), TRIP_TIMEOUT_S)
    assert emulator.snapshot(1).goal_current > 0 and emulator.snapshot(1).torque_enabled
    port_trouble.short_sync_writes = 10  # even with every sync write of the new run lost
    with make_bus(emulator, watchdog_ms=WATCHDOG_MS) as bus:
        bus.activate()
        for motor_id in (1, 2):
            snapshot = emulator.snapshot(motor_id)
            assert snapshot.torque_enabled and not snapshot.watchdog_tripped
            assert snapshot.bus_watchdog == WATCHDOG_UNITS
            assert snapshot.goal_current == 0 and snapshot.delivered_current == 0


def test_an_unplugged_adapter_is_a_bus_fault_and_disconnect_still_closes_the_port(emulator, port_trouble):
    with make_bus(emulator, watchdog_ms=WATCHDOG_MS) as bus:
        bus.activate()
        bus.read()
        bus.write([0.1, 0.1])
        port_trouble.unplugged = True
        with pytest.raises(DeviceConnectionError, match="serial port error during read") as fault:
            bus.read()
        assert bus.fault is fault.value
        assert "torque off NOT confirmed by motor(s) 1, 2" in str(fault.value)  # tried on both, said so
        with pytest.raises(DeviceConnectionError):
            bus.write([0.1, 0.1])  # refused: the fault is remembered
        with pytest.raises(DeviceError, match="torque off not confirmed"):
            bus.deactivate()  # a DeviceError the loop handles, never a bare OSError
        with pytest.raises(DeviceConnectionError, match="serial port error during read"):
            bus.read()  # the same fault, not an error of a closed port
        # The device node was let go at the fault, before any disconnect: held open, a replugged U2D2 could
        # not get its old /dev/ttyUSBn back. Here the port opens again at once (it is opened exclusively).
        port_trouble.unplugged = False
        other = dxl_sdk.make_port_handler(dxl_sdk.import_sdk(), emulator.port, 16)
        assert other.openPort()
        other.closePort()
        bus.disconnect()
        assert bus.lifecycle is Lifecycle.DISCONNECTED
    # What stops them: their own bus watchdog (the torque off never reached them: torque is still enabled).
    assert wait_until(lambda: tripped(emulator), TRIP_TIMEOUT_S)
    assert emulator.snapshot(1).torque_enabled and emulator.snapshot(2).torque_enabled
    port_trouble.unplugged = False
    with make_bus(emulator) as bus:  # the port was closed: it opens again (exclusively)
        bus.read()


# Port calls before the adapter goes: a sync read flushes (0), writes (1), then reads replies (2); a sync
# write flushes (0) and writes (1). Each is where pyserial can raise.
@pytest.mark.parametrize("operation, calls", [("read", 0), ("read", 1), ("read", 2), ("Goal Current write", 0),
                                              ("Goal Current write", 1)])
def test_a_serial_error_anywhere_in_a_transaction_is_a_bus_fault(emulator, port_trouble, operation, calls):
    with make_bus(emulator) as bus:
        bus.activate()
        port_trouble.port_calls_until_unplugged = calls
        with pytest.raises(DeviceConnectionError, match=f"serial port error during {operation}"):
            bus.read() if operation == "read" else bus.write([0.1, 0.1])
        assert isinstance(bus.fault, DeviceConnectionError)
        port_trouble.unplugged = False  # the fake adapter works again: the torque off goes out (not left busy)
        bus.deactivate()
    assert not emulator.snapshot(1).torque_enabled and not emulator.snapshot(2).torque_enabled


def test_torque_off_tries_every_motor_when_the_port_raises_for_one(emulator, port_trouble):
    with make_bus(emulator) as bus:
        bus.activate()
        original = bus._packet.write1ByteTxRx

        def refuse_motor_1(port, motor_id, address, value):  # as if the adapter failed on that one packet
            if motor_id == 1:
                port.is_using = True
                raise serial.SerialException("write failed: [Errno 5] Input/output error")
            return original(port, motor_id, address, value)

        bus._packet.write1ByteTxRx = refuse_motor_1
        assert bus_module.torque_off_confirmed(bus._packet, bus._port, (1, 2)) == [1]
        assert not emulator.snapshot(2).torque_enabled  # reached after motor 1 raised
        bus._packet.write1ByteTxRx = original
        assert bus_module.torque_off_confirmed(bus._packet, bus._port, (1, 2)) == []  # the port is not left busy


def test_the_torque_off_broadcast_reaches_a_motor_it_does_not_name(emulator):
    # The stop hook is given motors.ids: a motor on the bus that is not among them (a list that is out of date)
    # must stop too. The broadcast to every motor does that; the confirmed writes go to the named ones only.
    with make_bus(emulator, watchdog_ms=0) as bus:
        bus.activate()
        bus.write([0.1, 0.1])
        assert emulator.snapshot(2).torque_enabled
        assert bus_module.torque_off_confirmed(bus._packet, bus._port, (1,)) == []
        assert not emulator.snapshot(1).torque_enabled and not emulator.snapshot(2).torque_enabled


def test_a_torque_off_refused_in_its_status_packet_is_not_confirmed_but_the_alert_bit_alone_is(emulator):
    with make_bus(emulator) as bus:
        bus.activate()
        original = bus._packet.write1ByteTxRx
        status = {1: 0x07, 2: 0x80}  # motor 1: "access error" (write refused); motor 2: only the alert bit

        def answer(port, motor_id, address, value):
            result, _ = original(port, motor_id, address, value)
            return result, status[motor_id]

        bus._packet.write1ByteTxRx = answer
        try:
            assert bus_module.torque_off_confirmed(bus._packet, bus._port, (1, 2)) == [1]
        finally:
            bus._packet.write1ByteTxRx = original


def test_a_hardware_error_bit_becomes_a_readable_fault_until_reboot(emulator):
    with make_bus(emulator) as bus:
        bus.activate()
        bus.read()
        emulator.set_hardware_error(2, HardwareError.OVERLOAD | HardwareError.OVERHEATING)
        with pytest.raises(MotorFault) as fault:
            bus.read()
        assert fault.value.motor_id == 2
        assert "overload" in fault.value.reason and "overheating" in fault.value.reason
        assert "dnctl motors reboot" in fault.value.reason
        assert not emulator.snapshot(1).torque_enabled
        bus.deactivate()
        with pytest.raises(MotorFault, match="overload"):
            bus.activate()
        bus.reboot([2])
        assert emulator.snapshot(2).reboots == 1 and emulator.snapshot(2).hardware_error == 0
        assert emulator.snapshot(2).operating_mode == ct.OPERATING_MODE_CURRENT  # set up again
        bus.activate()
        bus.read()
        bus.write([0.05, 0.05])
        assert emulator.snapshot(2).torque_enabled


def test_a_motor_whose_bus_watchdog_is_disarmed_with_torque_on_is_a_fault(emulator):
    # Another program writes Bus Watchdog 0 while torque stays on: a daemon that died now would leave the
    # motor driving its last goal. The read after it must see the watchdog is no longer what activate armed.
    with make_bus(emulator, watchdog_ms=WATCHDOG_MS) as bus:
        bus.activate()
        bus.read()
        bus.write([0.1, 0.1])
        with bus._lock:
            bus._write_item(2, ct.BUS_WATCHDOG, 0)
        assert emulator.snapshot(2).torque_enabled and emulator.snapshot(2).bus_watchdog == 0
        disarmed = rf"Torque Enable 1 \(1 set\), Bus Watchdog 0 \({WATCHDOG_UNITS} set\)"
        with pytest.raises(MotorFault, match=disarmed) as fault:
            bus.read()
        assert fault.value.motor_id == 2
        assert not emulator.snapshot(1).torque_enabled and not emulator.snapshot(2).torque_enabled


def test_a_supply_outside_the_voltage_limits_is_a_fault_after_consecutive_reads(emulator):
    # The factory Shutdown mask leaves input voltage out: the emulated motor keeps its torque and reports no
    # hardware error. dnctl's own check against Min/Max Voltage Limit (9.5-16.0 V).
    with make_bus(emulator, max_consecutive_errors=3) as bus:
        emulator.set_environment(2, voltage_raw=80)
        for _ in range(4):  # torque off (`dnctl motors read`): shown, nothing to stop
            assert bus.read() is not None and bus.health.voltage_v[1] == pytest.approx(8.0)
        emulator.set_environment(2, voltage_raw=120)
        bus.read()
        bus.activate()
        bus.write([0.05, 0.05])
        emulator.set_environment(2, voltage_raw=80)
        bus.read()
        emulator.set_environment(2, voltage_raw=120)
        bus.read()  # a one-read dip is not a failing supply: the count starts again
        emulator.set_environment(2, voltage_raw=80)
        bus.read()
        bus.read()
        assert emulator.snapshot(2).torque_enabled and emulator.snapshot(2).hardware_error == 0
        with pytest.raises(MotorFault) as fault:
            bus.read()
        assert fault.value.motor_id == 2
        assert "input voltage 8.0 V outside the motor's limits 9.5-16.0 V" in fault.value.reason
        assert not emulator.snapshot(1).torque_enabled and not emulator.snapshot(2).torque_enabled


def test_clear_latched_faults_reboots_exactly_the_motors_with_a_hardware_error(emulator):
    reboots = lambda: [emulator.snapshot(i).reboots for i in (1, 2)]  # noqa: E731
    with make_bus(emulator) as bus:
        bus.clear_latched_faults()
        assert reboots() == [0, 0]  # nothing latched: nothing rebooted
        bus.activate()
        bus.read()
        emulator.set_hardware_error(2, HardwareError.OVERLOAD, cause_persists=True)
        with pytest.raises(MotorFault, match="dnctl reset-fault"):
            bus.read()
        with pytest.raises(LifecycleError):
            bus.clear_latched_faults()  # only with torque off
        bus.deactivate()
        with pytest.raises(MotorFault, match="overload") as fault:
            bus.clear_latched_faults()  # rebooted, and the error is back: the cause persists
        assert fault.value.motor_id == 2 and reboots() == [0, 1]
        # said as such, not as "reboot it", which was just done
        assert "again right after the reboot: its cause is still there" in str(fault.value)
        assert "motors reboot" not in str(fault.value)
        with pytest.raises(MotorFault, match="overload"):
            bus.activate()
        emulator.set_hardware_error(2, HardwareError.OVERLOAD)  # cause fixed; still latched until a reboot
        bus.clear_latched_faults()
        assert reboots() == [0, 2] and emulator.snapshot(2).hardware_error == 0
        assert emulator.snapshot(2).operating_mode == ct.OPERATING_MODE_CURRENT  # set up again
        bus.activate()
        bus.read()
        bus.write([0.05, 0.05])
        assert emulator.snapshot(2).torque_enabled and emulator.snapshot(2).goal_current > 0


def test_a_motor_with_a_latched_error_can_still_be_connected_to_and_rebooted(emulator, caplog):
    emulator.set_hardware_error(1, HardwareError.INPUT_VOLTAGE)
    bus = make_bus(emulator)
    with caplog.at_level(logging.WARNING, logger="dnctl.dynamixel"):
        bus.connect()
    assert "input voltage" in caplog.text
    with pytest.raises(MotorFault, match="input voltage"):
        bus.read()
    bus.reboot()
    bus.read()
    bus.disconnect()


def test_disconnect_turns_torque_off(emulator):
    bus = make_bus(emulator)
    bus.connect()
    bus.activate()
    bus.write([0.1, 0.1])
    assert emulator.snapshot(1).torque_enabled
    bus.disconnect()
    assert not emulator.snapshot(1).torque_enabled and not emulator.snapshot(2).torque_enabled


def test_disconnect_tries_the_torque_off_again_on_a_motor_that_missed_it(emulator):
    # deactivate()'s torque off does not reach motor 1 (the port fails on its packets, the broadcast's too):
    # the caller hears of it, and the disconnect that follows tries again before closing the port.
    with make_bus(emulator, watchdog_ms=0) as bus:
        bus.activate()
        bus.write([0.1, 0.1])
        only, confirmed = bus._packet.write1ByteTxOnly, bus._packet.write1ByteTxRx

        def refusing(write):
            def send(port, motor_id, address, value):
                if motor_id in (1, 0xFE):  # motor 1, and the broadcast
                    port.is_using = True
                    raise serial.SerialException("write failed: [Errno 5] Input/output error")
                return write(port, motor_id, address, value)
            return send

        bus._packet.write1ByteTxOnly, bus._packet.write1ByteTxRx = refusing(only), refusing(confirmed)
        with pytest.raises(DeviceError, match=r"torque off not confirmed by motor\(s\) 1:"):
            bus.deactivate()
        assert emulator.snapshot(1).torque_enabled and not emulator.snapshot(2).torque_enabled
        bus._packet.write1ByteTxOnly, bus._packet.write1ByteTxRx = only, confirmed
        bus.disconnect()
        assert not emulator.snapshot(1).torque_enabled


def test_one_caller_at_a_time_even_from_two_threads(emulator):
    with make_bus(emulator) as bus:
        errors = []

        def hammer():
            try:
                for _ in range(40):
                    bus.read()
            except Exception as error:  # any COMM_PORT_BUSY would surface as a fault here
                errors.append(error)

        threads = [threading.Thread(target=hammer) for _ in range(2)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert errors == []


def test_latency_timer_warning_names_the_fix(emulator, monkeypatch, caplog):
    monkeypatch.setattr("drivers.dynamixel.bus.usb_latency_timer_ms", lambda port: 16)
    with caplog.at_level(logging.WARNING, logger="dnctl.dynamixel"):
        with make_bus(emulator, latency_timer_ms=1) as bus:
            assert bus.health.latency_timer_ms == 16  # never time out before the OS delivers
    assert "latency timer" in caplog.text and "latency_timer" in caplog.text
    assert "99-dnctl-ftdi.rules" in caplog.text and "echo 1 | sudo tee" in caplog.text


def test_a_latency_timer_below_the_configured_one_is_not_reported(emulator, monkeypatch, caplog):
    monkeypatch.setattr("drivers.dynamixel.bus.usb_latency_timer_ms", lambda port: 1)
    with caplog.at_level(logging.WARNING, logger="dnctl.dynamixel"):
        with make_bus(emulator, latency_timer_ms=16) as bus:
            assert bus.health.latency_timer_ms == 16 and bus.warnings() == ()
    assert "latency timer" not in caplog.text


def test_the_port_is_held_exclusively(emulator):
    with make_bus(emulator):
        with pytest.raises(DeviceConnectionError, match="cannot open"):
            make_bus(emulator).connect()


def test_contract_checker_over_the_registry_factory(emulator):
    context = BackendContext(config=None, clock=RealClock())
    check_motor_bus(lambda: create_motor_bus(config_for(emulator), context))
    with pytest.raises(ConfigError, match="motors.model"):
        create_motor_bus(config_for(emulator, model=""), context)


def test_a_missing_sdk_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "dynamixel_sdk", None)
    with pytest.raises(MissingExtraError, match=r"dnctl\[dynamixel\]"):
        dxl_sdk.import_sdk()
    bus = DynamixelMotorBus(MotorsConfig(type="dynamixel", model="XM430-W350"), clock=time.monotonic)
    with pytest.raises(MissingExtraError):
        bus.connect()


@pytest.mark.hardware
def test_contract_checker_over_real_motors():
    """DNCTL_HARDWARE=1 DNCTL_DXL_PORT=/dev/ttyUSB0 DNCTL_DXL_IDS=1,2 [DNCTL_DXL_MODEL=XM430-W210]: torque goes
    on briefly at +-tau_max, so mount nothing that can hit anything."""
    import os

    ids = tuple(int(i) for i in os.environ.get("DNCTL_DXL_IDS", "1").split(","))
    config = MotorsConfig(type="dynamixel", port=os.environ.get("DNCTL_DXL_PORT", "/dev/ttyUSB0"), ids=ids,
                          model=os.environ.get("DNCTL_DXL_MODEL", "XM430-W350"))
    check_motor_bus(lambda: DynamixelMotorBus(config, clock=time.monotonic))


def test_the_motors_zeros_are_their_homing_offsets_read_at_connect_and_follow_a_write(emulator):
    # a recording and a model keep them (drivers.base.MotorBus.zero_offset_rad): re-zeroing shifts positions
    with make_bus(emulator) as bus:
        assert bus.zero_offset_rad == pytest.approx((-math.pi, -math.pi))  # the rig's -2048 counts
        bus.set_homing_offset(2, -1024)
        assert bus.zero_offset_rad == pytest.approx((-math.pi, -math.pi / 2))
    with make_bus(emulator) as bus:  # a new connect reads what the motor now holds
        assert bus.zero_offset_rad == pytest.approx((-math.pi, -math.pi / 2))
