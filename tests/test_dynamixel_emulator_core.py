"""The XM430 emulator's bus logic (``EmulatorCore``) on explicit times: the timed behaviours (Bus Watchdog,
reboot, late replies, the plant) checked exactly, with no pty, no process and no sleeps."""
import pytest

from drivers.dynamixel import control_table as ct
from drivers.dynamixel import protocol as p2
from drivers.dynamixel.emulator import EmulatorCore, EmulatorSettings, Fault
from drivers.dynamixel.faults import HardwareError
from drivers.dynamixel.plant import PlantSpec
from drivers.dynamixel.units import to_signed

RETURN_DELAY_S = 250 * 2e-6  # factory Return Delay Time: 250 x 2 us


def _decode(frame):
    reader = p2.PacketReader()
    reader.feed(frame)
    status = reader.next()
    assert status is not None and status.instruction == p2.INST_STATUS and reader.next() is None
    return status


def _send(core, now, packet_id, instruction, params=b""):
    """[(delay_s, status packet)] for an instruction that went over the wire (encoded, then parsed back)."""
    reader = p2.PacketReader()
    reader.feed(p2.encode(packet_id, instruction, params))
    return [(delay, _decode(frame)) for delay, frame in core.handle(reader.next(), now)]


def _only(replies):
    """The error byte and data of the one intact status packet, or None if the motor did not answer."""
    if not replies:
        return None
    (_, status), = replies
    assert status.crc_ok
    return status.params[0], status.params[1:]


def _ping(core, now, motor_id):
    reply = _only(_send(core, now, motor_id, p2.INST_PING))
    return None if reply is None else reply[0]


def _read(core, now, motor_id, item):
    """(error byte, unsigned value) as the SDK's readNByteTxRx gives them, or None (no reply)."""
    params = item.address.to_bytes(2, "little") + item.size.to_bytes(2, "little")
    reply = _only(_send(core, now, motor_id, p2.INST_READ, params))
    return None if reply is None else (reply[0], int.from_bytes(reply[1], "little"))


def _write(core, now, motor_id, item, value):
    """The status error byte of a write, or None (no reply)."""
    data = (value & ((1 << (8 * item.size)) - 1)).to_bytes(item.size, "little")
    reply = _only(_send(core, now, motor_id, p2.INST_WRITE, item.address.to_bytes(2, "little") + data))
    return None if reply is None else reply[0]


def _reboot(core, now, motor_id):
    reply = _only(_send(core, now, motor_id, p2.INST_REBOOT))
    return None if reply is None else reply[0]


@pytest.fixture
def armed():
    """Motor 1, torque on, Goal Current 30, Bus Watchdog 5 (100 ms) armed at t = 0."""
    core = EmulatorCore(EmulatorSettings(ids=(1,)))
    assert _write(core, 0.0, 1, ct.TORQUE_ENABLE, 1) == 0
    assert _write(core, 0.0, 1, ct.BUS_WATCHDOG, 5) == 0
    assert _write(core, 0.0, 1, ct.GOAL_CURRENT, 30) == 0
    return core


def test_bus_watchdog_holds_while_fed_trips_past_its_period_and_clears_on_zero(armed):
    core, now = armed, 0.0
    for _ in range(20):  # 2 s of feeds 99 ms apart, each after an idle tick: never past the 100 ms
        now += 0.099
        core.tick(now)
        assert _read(core, now, 1, ct.BUS_WATCHDOG) == (0, 5)
    assert core.rpc_snapshot(1, now).delivered_current == 30
    core.tick(now + 0.099)
    assert not core.rpc_snapshot(1, now + 0.099).watchdog_tripped
    now += 0.101  # idle just past the period
    core.tick(now)
    snapshot = core.rpc_snapshot(1, now)
    assert snapshot.watchdog_tripped and snapshot.delivered_current == 0 and snapshot.goal_current == 30
    assert _read(core, now, 1, ct.BUS_WATCHDOG) == (0, 0xFF)  # reads -1
    assert _write(core, now, 1, ct.GOAL_CURRENT, 10) == p2.ERR_DATA_RANGE
    assert _write(core, now, 1, ct.BUS_WATCHDOG, 5) == p2.ERR_DATA_RANGE  # only 0 clears it
    assert core.rpc_snapshot(1, now).rejected_goal_writes == 1
    assert _write(core, now, 1, ct.BUS_WATCHDOG, 0) == 0
    snapshot = core.rpc_snapshot(1, now)
    assert not snapshot.watchdog_tripped and snapshot.bus_watchdog == 0 and snapshot.delivered_current == 30
    assert _write(core, now, 1, ct.GOAL_CURRENT, 10) == 0
    core.tick(now + 10.0)  # 0: disarmed
    assert not core.rpc_snapshot(1, now + 10.0).watchdog_tripped


def test_a_packet_after_a_stall_feeds_the_watchdog_before_any_verdict(armed):
    """Only idle ticks judge the watchdog: an instruction handled after the emulator itself was descheduled
    (no tick since) feeds it, as on a real bus where it arrived in time."""
    core = armed
    assert _read(core, 0.5, 1, ct.BUS_WATCHDOG) == (0, 5)
    core.tick(0.599)  # the period counts from that packet
    assert not core.rpc_snapshot(1, 0.599).watchdog_tripped
    core.tick(0.601)
    assert core.rpc_snapshot(1, 0.601).watchdog_tripped


def test_reboot_silences_the_motor_then_clears_the_error_unless_its_cause_persists():
    core = EmulatorCore(EmulatorSettings(ids=(1, 2), reboot_s=0.2))
    core.rpc_set_hardware_error(2, HardwareError.OVERLOAD)
    assert _ping(core, 1.0, 2) == p2.ERR_ALERT
    assert _write(core, 1.0, 2, ct.TORQUE_ENABLE, 1) == p2.ERR_ALERT | p2.ERR_RESULT_FAIL  # refused until reboot
    assert _reboot(core, 1.0, 2) == p2.ERR_ALERT  # answered, then it restarts
    for now in (1.0, 1.1, 1.199):
        assert _ping(core, now, 2) is None and _read(core, now, 2, ct.HARDWARE_ERROR_STATUS) is None
        assert _write(core, now, 2, ct.LED, 1) is None and _reboot(core, now, 2) is None
        assert _ping(core, now, 1) == 0  # the other motor answers meanwhile
    assert _read(core, 1.2, 2, ct.HARDWARE_ERROR_STATUS) == (0, 0)
    assert _read(core, 1.2, 2, ct.LED) == (0, 0)  # the write while it restarted was not heard
    assert core.rpc_snapshot(2, 1.2).reboots == 1
    assert _write(core, 1.2, 2, ct.TORQUE_ENABLE, 1) == 0

    core.rpc_set_hardware_error(2, HardwareError.INPUT_VOLTAGE, cause_persists=True)  # the supply stays low
    assert _reboot(core, 2.0, 2) == p2.ERR_ALERT
    assert _ping(core, 2.1, 2) is None
    assert _read(core, 2.2, 2, ct.HARDWARE_ERROR_STATUS) == (p2.ERR_ALERT, HardwareError.INPUT_VOLTAGE)
    core.rpc_set_hardware_error(2, HardwareError.INPUT_VOLTAGE)  # fixed, but latched until the next reboot
    assert _read(core, 2.5, 2, ct.HARDWARE_ERROR_STATUS) == (p2.ERR_ALERT, HardwareError.INPUT_VOLTAGE)
    assert _reboot(core, 3.0, 2) == p2.ERR_ALERT
    assert _read(core, 3.2, 2, ct.HARDWARE_ERROR_STATUS) == (0, 0)
    assert core.rpc_snapshot(2, 3.2).reboots == 3


def _present_position(core, now, motor_id):
    error, value = _read(core, now, motor_id, ct.PRESENT_POSITION)
    assert error == 0
    return to_signed(value, 32)


@pytest.mark.parametrize("rest_encoder, homing_offset, angle, after_reboot", [
    (2048, -2048, 4096 + 100, 100),  # a zeroed rig one turn round: the turn is forgotten
    (2048, -2048, -4096 - 100, -100),
    (0, 0, -100, 3996),  # a factory motor resting just below the wrap: a whole turn appears
    (0, 0, 100, 100),
])
def test_the_count_runs_on_across_turns_and_restarts_within_one_turn_after_reboot(rest_encoder, homing_offset,
                                                                                   angle, after_reboot):
    core = EmulatorCore(EmulatorSettings(ids=(1,), rest_encoder=rest_encoder, homing_offset=homing_offset,
                                         reboot_s=0.2))
    assert _present_position(core, 0.0, 1) == rest_encoder + homing_offset  # at rest, at power-on
    core.rpc_pin_present(1, position=angle)
    assert _present_position(core, 1.0, 1) == angle + rest_encoder + homing_offset
    assert _reboot(core, 1.0, 1) == 0
    assert _present_position(core, 1.2, 1) == after_reboot
    assert _present_position(core, 2.0, 1) == after_reboot  # and stays there: the joint did not move
    assert _write(core, 2.0, 1, ct.HOMING_OFFSET, homing_offset + 10) == 0  # takes effect at once
    assert _present_position(core, 2.0, 1) == after_reboot + 10


def test_injected_faults_shape_the_replies():
    core = EmulatorCore(EmulatorSettings(ids=(1,)))
    assert [delay for delay, _ in _send(core, 0.0, 1, p2.INST_PING)] == [pytest.approx(RETURN_DELAY_S)]
    core.rpc_inject(1, Fault("late_reply", count=2, delay_s=0.08))
    delays = [delay for _ in range(3) for delay, _ in _send(core, 0.0, 1, p2.INST_PING)]
    assert delays == pytest.approx([RETURN_DELAY_S + 0.08, RETURN_DELAY_S + 0.08, RETURN_DELAY_S])
    assert _write(core, 0.0, 1, ct.RETURN_DELAY_TIME, 0) == 0
    core.rpc_inject(1, Fault("late_reply", delay_s=0.5))  # until cleared
    assert [delay for _ in range(3) for delay, _ in _send(core, 0.0, 1, p2.INST_PING)] == [0.5] * 3
    core.rpc_clear_faults(1)
    assert [delay for delay, _ in _send(core, 0.0, 1, p2.INST_PING)] == [0.0]
    core.rpc_inject(1, Fault("no_reply", count=2))
    assert [_ping(core, 0.0, 1) for _ in range(3)] == [None, None, 0]
    core.rpc_inject(1, Fault("corrupt_crc", count=1))
    assert [status.crc_ok for _ in range(2) for _, status in _send(core, 0.0, 1, p2.INST_PING)] == [False, True]


def test_the_plant_moves_each_motor_the_way_of_its_goal_current():
    core = EmulatorCore(EmulatorSettings(ids=(1, 2)))
    for motor_id in (1, 2):
        assert _write(core, 0.0, motor_id, ct.TORQUE_ENABLE, 1) == 0
    word = (-40) & 0xFFFF
    body = bytes([1, 40, 0, 2, word & 0xFF, word >> 8])
    assert _send(core, 0.0, p2.BROADCAST_ID, p2.INST_SYNC_WRITE,
                 ct.GOAL_CURRENT.address.to_bytes(2, "little") + (2).to_bytes(2, "little") + body) == []
    assert core.rpc_snapshot(2, 0.0).present_velocity == 0  # no time has passed
    one, two = core.rpc_snapshot(1, 0.05), core.rpc_snapshot(2, 0.05)
    assert (one.delivered_current, two.delivered_current) == (40, -40)
    assert two.present_velocity < 0 and two.present_position < 0 and two.present_current == -40
    assert one.present_velocity > 0 and one.present_position > 0
    assert _read(core, 0.05, 2, ct.PRESENT_VELOCITY)[1] >= 1 << 31  # negative, unsigned on the wire
    assert _write(core, 0.05, 2, ct.TORQUE_ENABLE, 0) == 0
    assert core.rpc_snapshot(2, 0.1).present_current == 0


def test_the_emulated_motor_swings_the_simulated_rod_and_lets_it_fall():
    core = EmulatorCore(EmulatorSettings(ids=(1,), plant=PlantSpec("drivers.dynamixel.plant:scene_plant",
                                                                   {"scene": "rod"})))
    assert _write(core, 0.0, 1, ct.OPERATING_MODE, 0) == 0
    assert _write(core, 0.0, 1, ct.TORQUE_ENABLE, 1) == 0
    assert _write(core, 0.0, 1, ct.GOAL_CURRENT, 42) == 0  # ~0.2 Nm: lifts the rod, cannot hold it level
    positions = [core.rpc_snapshot(1, k * 0.05).present_position for k in range(1, 61)]
    assert 100 < positions[11] and max(positions) < 1024  # up by 0.6 s, never to horizontal (1024 = 90 deg)
    assert min(positions[11:]) > 100  # swings about its lifted balance, does not drop back
    assert _write(core, 3.0, 1, ct.TORQUE_ENABLE, 0) == 0
    falling = [core.rpc_snapshot(1, 3.0 + k * 0.05) for k in range(1, 21)]
    assert min(s.present_position for s in falling) < 0  # swings back through where it hung
    assert all(s.present_current == 0 for s in falling)
