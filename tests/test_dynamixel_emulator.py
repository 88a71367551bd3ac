"""The XM430 emulator on a pseudo-terminal, driven through the real dynamixel_sdk PortHandler/PacketHandler.

Timed behaviours are checked exactly on explicit times in test_dynamixel_emulator_core; here they are end to
end on the real clock, with margins a loaded machine cannot break: polls with a deadline, no tight sleeps."""
import time

import pytest

from drivers.dynamixel import control_table as ct
from drivers.dynamixel.emulator import EmulatorSettings, Fault, Xm430Emulator
from drivers.dynamixel.faults import HardwareError
from drivers.dynamixel.sdk import import_sdk, make_port_handler

sdk = import_sdk()


def _until(probe, done, timeout_s=5.0, every_s=0.01):
    """``probe()`` until ``done`` holds for its value or ``timeout_s`` passes; the last value (the caller
    asserts on it, so an absent behaviour still fails)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = probe()
        if done(value) or time.monotonic() > deadline:
            return value
        time.sleep(every_s)


def _read_after_reboot(ph, port, motor_id, address):
    """(value, result) of the first read the rebooting motor answers: it is silent for reboot_s."""
    return _until(lambda: ph.read1ByteTxRx(port, motor_id, address), lambda r: r[1] == sdk.COMM_SUCCESS)[:2]


@pytest.fixture
def bus():
    """(emulator, port handler, packet handler) for motors 1 and 2 (W350) at 1 Mbps."""
    with Xm430Emulator(EmulatorSettings(ids=(1, 2))) as emulator:
        # the SDK's 16 ms latency term: a descheduled emulator process must not look like a silent motor
        port = make_port_handler(sdk, emulator.port, latency_timer_ms=16)
        assert port.openPort() and port.setBaudRate(1_000_000)
        try:
            yield emulator, port, sdk.PacketHandler(2.0)
        finally:
            port.closePort()


def test_ping_read_write_and_the_control_table(bus):
    emulator, port, ph = bus
    assert ph.ping(port, 1)[:2] == (1020, sdk.COMM_SUCCESS)
    assert ph.ping(port, 9)[1] == sdk.COMM_RX_TIMEOUT
    assert ph.read1ByteTxRx(port, 1, ct.FIRMWARE_VERSION.address)[0] == 48
    assert ph.read1ByteTxRx(port, 1, ct.RETURN_DELAY_TIME.address)[0] == 250  # factory default
    assert ph.read2ByteTxRx(port, 2, ct.CURRENT_LIMIT.address)[0] == 1193
    assert ph.write1ByteTxRx(port, 1, ct.OPERATING_MODE.address, 0) == (sdk.COMM_SUCCESS, 0)
    assert emulator.snapshot(1).operating_mode == 0 and emulator.snapshot(2).operating_mode == 3
    # a value that needs byte stuffing in the status packet comes back intact
    assert ph.write4ByteTxRx(port, 1, ct.GOAL_POSITION.address, 0x00FDFFFF)[0] == sdk.COMM_SUCCESS
    assert ph.read4ByteTxRx(port, 1, ct.GOAL_POSITION.address)[0] == 0x00FDFFFF
    assert ph.broadcastPing(port) == ({1: [1020, 48], 2: [1020, 48]}, sdk.COMM_SUCCESS)


def test_access_rules(bus):
    emulator, port, ph = bus
    assert ph.write2ByteTxRx(port, 1, ct.PRESENT_CURRENT.address, 5)[1] == 7       # read-only: access error
    assert ph.write1ByteTxRx(port, 1, ct.TORQUE_ENABLE.address, 1) == (sdk.COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 1, ct.OPERATING_MODE.address, 0)[1] == 7        # EEPROM locked, torque on
    assert ph.write2ByteTxRx(port, 1, ct.GOAL_CURRENT.address, 1194)[1] == 6       # beyond Current Limit
    assert ph.write2ByteTxRx(port, 1, ct.GOAL_CURRENT.address, (-50) & 0xFFFF) == (sdk.COMM_SUCCESS, 0)
    assert emulator.snapshot(1).goal_current == -50


def test_two_motor_sync_write_then_sync_read_through_indirect_addresses(bus):
    emulator, port, ph = bus
    block = [ct.PRESENT_CURRENT.address + k for k in range(10)] + [ct.PRESENT_TEMPERATURE.address]
    for motor_id in (1, 2):
        params = [b for address in block for b in (address & 0xFF, address >> 8)]
        assert ph.writeTxRx(port, motor_id, ct.INDIRECT_ADDRESS_1, len(params), params) == (sdk.COMM_SUCCESS, 0)
        assert ph.write1ByteTxRx(port, motor_id, ct.TORQUE_ENABLE.address, 1)[0] == sdk.COMM_SUCCESS
    emulator.pin_present(1, position=-4096, velocity=12)
    emulator.set_environment(2, temperature_raw=51)
    writer = sdk.GroupSyncWrite(port, ph, ct.GOAL_CURRENT.address, 2)
    writer.addParam(1, [40, 0])
    writer.addParam(2, [(-40) & 0xFF, ((-40) & 0xFFFF) >> 8])
    assert writer.txPacket() == sdk.COMM_SUCCESS
    assert (emulator.snapshot(1).goal_current, emulator.snapshot(2).goal_current) == (40, -40)
    reader = sdk.GroupSyncRead(port, ph, ct.INDIRECT_DATA_1, len(block))
    assert reader.addParam(1) and reader.addParam(2)
    assert reader.txRxPacket() == sdk.COMM_SUCCESS
    position = reader.getData(1, ct.INDIRECT_DATA_1 + 6, 4)
    assert position - (1 << 32) == -4096
    assert reader.getData(1, ct.INDIRECT_DATA_1 + 2, 4) == 12
    assert reader.getData(2, ct.INDIRECT_DATA_1 + 10, 1) == 51

    def velocity_of_2():
        assert reader.txRxPacket() == sdk.COMM_SUCCESS
        return reader.getData(2, ct.INDIRECT_DATA_1 + 2, 4)

    # the plant accelerates motor 2 backwards under -40 units: negative velocity, unsigned on the wire
    assert _until(velocity_of_2, lambda v: v >= 1 << 31) >= 1 << 31


def test_bus_watchdog_trips_when_instructions_stop_and_clears_on_zero(bus):
    emulator, port, ph = bus
    ph.write1ByteTxRx(port, 1, ct.TORQUE_ENABLE.address, 1)
    ph.write1ByteTxRx(port, 1, ct.BUS_WATCHDOG.address, 50)  # 1 s: 25 feed intervals
    ph.write2ByteTxRx(port, 1, ct.GOAL_CURRENT.address, 30)
    armed = time.monotonic()
    while time.monotonic() - armed < 1.2:  # fed every ~40 ms for longer than the period: holds
        time.sleep(0.04)
        last_fed = time.monotonic()
        value, result, _ = ph.read1ByteTxRx(port, 1, ct.BUS_WATCHDOG.address)
        assert result != sdk.COMM_SUCCESS or value == 50  # a reply too late for the SDK still fed it
    assert not emulator.snapshot(1).watchdog_tripped  # a trip latches: it never tripped
    snapshot = _until(lambda: emulator.snapshot(1), lambda s: s.watchdog_tripped)  # a snapshot does not feed
    assert time.monotonic() - last_fed > 1.0  # not before its period
    assert snapshot.watchdog_tripped and snapshot.delivered_current == 0 and snapshot.goal_current == 30
    assert ph.read1ByteTxRx(port, 1, ct.BUS_WATCHDOG.address)[0] == 0xFF  # reads -1
    assert ph.write2ByteTxRx(port, 1, ct.GOAL_CURRENT.address, 10)[1] == 4  # data range error while tripped
    assert ph.write1ByteTxRx(port, 1, ct.BUS_WATCHDOG.address, 0) == (sdk.COMM_SUCCESS, 0)
    assert not emulator.snapshot(1).watchdog_tripped


def test_injected_faults(bus):
    emulator, port, ph = bus
    emulator.inject(1, Fault("no_reply", count=2))
    assert [ph.ping(port, 1)[1] for _ in range(3)] == [sdk.COMM_RX_TIMEOUT, sdk.COMM_RX_TIMEOUT, sdk.COMM_SUCCESS]
    emulator.inject(2, Fault("corrupt_crc", count=1))
    assert ph.ping(port, 2)[1] == sdk.COMM_RX_CORRUPT
    assert ph.ping(port, 2)[1] == sdk.COMM_SUCCESS
    emulator.inject(2, Fault("no_reply"))  # until cleared: the handle's clear_faults is what ends it
    assert [ph.ping(port, 2)[1] for _ in range(2)] == [sdk.COMM_RX_TIMEOUT] * 2
    emulator.clear_faults(2)
    assert ph.ping(port, 2)[1] == sdk.COMM_SUCCESS
    emulator.inject(1, Fault("late_reply", count=1, delay_s=0.5))  # far past the 34 ms packet timeout
    assert ph.ping(port, 1)[1] == sdk.COMM_RX_TIMEOUT
    assert _until(port.getBytesAvailable, bool)  # the late packet lands in the input buffer...
    emulator.inject(1, Fault("late_reply", count=1, delay_s=0.002))  # within it (...the next request clears it)
    assert ph.ping(port, 1)[1] == sdk.COMM_SUCCESS
    emulator.set_hardware_error(2, HardwareError.OVERLOAD)
    _, result, error = ph.ping(port, 2)
    assert result == sdk.COMM_SUCCESS and error & 0x80  # the alert bit
    assert emulator.snapshot(2).hardware_error == HardwareError.OVERLOAD
    assert ph.write1ByteTxRx(port, 2, ct.TORQUE_ENABLE.address, 1)[1] & 0x7F == 1  # refused until reboot
    assert ph.reboot(port, 2)[0] == sdk.COMM_SUCCESS
    assert _read_after_reboot(ph, port, 2, ct.HARDWARE_ERROR_STATUS.address) == (0, sdk.COMM_SUCCESS)
    assert emulator.snapshot(2).reboots == 1
    emulator.set_hardware_error(2, HardwareError.INPUT_VOLTAGE, cause_persists=True)  # the supply stays low
    assert ph.reboot(port, 2)[0] == sdk.COMM_SUCCESS
    assert _read_after_reboot(ph, port, 2, ct.HARDWARE_ERROR_STATUS.address) == (HardwareError.INPUT_VOLTAGE,
                                                                                  sdk.COMM_SUCCESS)
    emulator.set_hardware_error(2, HardwareError.INPUT_VOLTAGE)  # fixed, but latched until the next reboot
    assert ph.reboot(port, 2)[0] == sdk.COMM_SUCCESS
    assert _read_after_reboot(ph, port, 2, ct.HARDWARE_ERROR_STATUS.address) == (0, sdk.COMM_SUCCESS)
    assert emulator.snapshot(2).reboots == 3


def test_a_motor_at_another_baud_rate_does_not_answer():
    with Xm430Emulator(EmulatorSettings(ids=(4,), baudrate=57_600)) as emulator:
        port = make_port_handler(sdk, emulator.port, latency_timer_ms=16)
        assert port.openPort() and port.setBaudRate(1_000_000)
        ph = sdk.PacketHandler(2.0)
        assert ph.ping(port, 4)[1] == sdk.COMM_RX_TIMEOUT
        port.setBaudRate(57_600)
        assert ph.ping(port, 4)[:2] == (1020, sdk.COMM_SUCCESS)
        port.closePort()


def test_matched_packet_timeout_leaves_the_sdk_default_alone():
    port = make_port_handler(sdk, "/dev/null", latency_timer_ms=1)
    port.tx_time_per_byte = 0.01  # 1 Mbps
    port.setPacketTimeout(11)
    assert port.packet_timeout == pytest.approx(0.11 + 2 * 1 + 2)
    stock = sdk.PortHandler("/dev/null")
    stock.tx_time_per_byte = 0.01
    stock.setPacketTimeout(11)
    assert stock.packet_timeout == pytest.approx(0.11 + 2 * 16 + 2)
    assert sdk.port_handler.LATENCY_TIMER == 16  # not monkey-patched


def test_the_emulated_motor_swings_the_simulated_rod():
    """The plant is the sim's rod scene: the emulated XM430's current moves the simulated rod, gravity
    brings it back once torque is off."""
    from drivers.dynamixel.plant import PlantSpec

    settings = EmulatorSettings(ids=(1,), plant=PlantSpec("drivers.dynamixel.plant:scene_plant", {"scene": "rod"}))
    with Xm430Emulator(settings) as emulator:
        port = make_port_handler(sdk, emulator.port, latency_timer_ms=16)
        assert port.openPort() and port.setBaudRate(1_000_000)
        ph = sdk.PacketHandler(2.0)
        ph.write1ByteTxRx(port, 1, ct.OPERATING_MODE.address, 0)
        ph.write1ByteTxRx(port, 1, ct.TORQUE_ENABLE.address, 1)
        ph.write2ByteTxRx(port, 1, ct.GOAL_CURRENT.address, 42)  # ~0.2 Nm: lifts the rod, cannot hold it level
        lifted = _until(lambda: emulator.snapshot(1).present_position, lambda q: q > 100)
        assert 100 < lifted < 1024  # up, but below horizontal (1024 counts = 90 degrees)
        ph.write1ByteTxRx(port, 1, ct.TORQUE_ENABLE.address, 0)
        fallen = _until(lambda: emulator.snapshot(1), lambda s: s.present_position < 0)
        assert fallen.present_position < 0 and fallen.present_current == 0  # swings back through where it hung
        port.closePort()
