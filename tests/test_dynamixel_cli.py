"""``dnctl motors scan|read|hold|zero|reboot|torque-off`` against the XM430 emulator."""
import json

import pytest

from drivers.dynamixel.emulator import EmulatorSettings, Xm430Emulator
from drivers.dynamixel.faults import HardwareError
from tools.cli import main


@pytest.fixture
def emulator():
    with Xm430Emulator(EmulatorSettings(ids=(3, 7), baudrate=57_600)) as running:
        yield running


def test_scan_finds_ids_models_and_firmware_at_their_baud_rate(emulator, capsys):
    assert main(["motors", "scan", "--port", emulator.port]) == 1  # nothing at 1 Mbps
    assert "no motor answered" in capsys.readouterr().out
    # the port from the config when --port is not given (as for the daemon: motors.port)
    assert main(["motors", "scan", "--set", f"motors.port={emulator.port!r}", "--baud", "57600"]) == 0
    lines = capsys.readouterr().out.splitlines()[1:]
    assert [line.split() for line in lines] == [["3", "57600", "XM430-W350", "1020", "48"],
                                                 ["7", "57600", "XM430-W350", "1020", "48"]]
    # without --baud the configured motors.baudrate is scanned, as read, reboot and torque-off use it
    assert main(["motors", "scan", "--port", emulator.port, "--set", "motors.baudrate=57600"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 3


def test_read_prints_si_states_and_reboot_clears_a_hardware_error(emulator, capsys):
    emulator.pin_present(7, position=1024, velocity=-10, current=5)
    common = ["--set", f"motors.port={emulator.port!r}", "--baud", "57600", "--ids", "3", "7",
              "--set", "motors.latency_timer_ms=16"]
    assert main(["motors", "read", *common, "--count", "2", "--rate", "50", "--json"]) == 0
    captured = capsys.readouterr()
    rows = [json.loads(line) for line in captured.out.splitlines()]
    # what connecting writes into a factory motor is said, EEPROM included (once: the next read finds it set)
    assert "set for dnctl (as at every daemon start): motor 3 Operating Mode 3 -> 0" in captured.err
    assert "set for dnctl (as at every daemon start): motor 7 Current Limit" in captured.err
    assert len(rows) == 4 and [row["id"] for row in rows] == [3, 7, 3, 7]
    assert rows[1]["position_rad"] == pytest.approx(3.14159265 / 2) and rows[1]["velocity_rad_s"] < 0
    assert rows[1]["voltage_v"] == pytest.approx(12.0)
    emulator.set_hardware_error(3, HardwareError.OVERLOAD)
    # a latched error is shown, not a stop: an overheated motor can be watched cooling down (torque stays off)
    assert main(["motors", "read", *common, "--count", "3", "--rate", "50", "--json"]) == 0
    captured = capsys.readouterr()
    assert "set for dnctl" not in captured.err
    rows = [json.loads(line) for line in captured.out.splitlines()]
    errors = [row["hardware_error"] for row in rows if row["id"] == 3]
    assert len(errors) == 3 and all(error.startswith("overload") for error in errors)
    assert {row["hardware_error"] for row in rows if row["id"] == 7} == {""}
    assert not emulator.snapshot(3).torque_enabled
    assert main(["motors", "read", *common, "--count", "1"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert "HARDWARE ERROR: overload" in table[1] and "HARDWARE ERROR" not in table[2]  # motor 3, not 7
    assert main(["motors", "reboot", *common, "--ids", "3"]) == 0
    assert "rebooted motor(s) [3]" in capsys.readouterr().out
    assert emulator.snapshot(3).hardware_error == 0 and emulator.snapshot(3).reboots == 1
    assert main(["motors", "read", *common, "--count", "1"]) == 0


def test_ids_of_a_calibrated_pair_take_their_own_calibration(emulator, capsys):
    # The recovery a hardware-error fault prints (`dnctl motors reboot --ids N`) on the per-motor calibration
    # docs/hardware.md asks for: one motor of two, each calibrated.
    calibrated = ["--set", f"motors.port={emulator.port!r}", "--baud", "57600", "--set", "motors.ids=[3, 7]",
                  "--set", "motors.latency_timer_ms=16", "--set", "motors.torque_constant=[1.71, 1.74]",
                  "--set", "motors.torque_offset=[0.004, 0.003]"]
    emulator.set_hardware_error(7, HardwareError.OVERLOAD)
    assert main(["motors", "reboot", *calibrated, "--ids", "7"]) == 0, capsys.readouterr().err
    assert emulator.snapshot(7).hardware_error == 0 and emulator.snapshot(3).reboots == 0
    emulator.pin_present(7, position=0, velocity=0, current=0)
    assert main(["motors", "read", *calibrated, "--ids", "7", "--count", "1", "--json"]) == 0
    row = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert row["id"] == 7 and row["torque_nm"] == pytest.approx(0.003)  # motor 7's offset, not motor 3's


def test_for_ids_keeps_per_id_calibration_with_its_ids(caplog):
    from drivers.config import MotorsConfig

    pair = MotorsConfig(ids=(3, 7), torque_constant=(1.71, 1.74), torque_offset=(0.01,))
    assert pair.for_ids((7,)).torque_constant == (1.74,) and pair.for_ids((7,)).torque_offset == (0.01,)
    assert pair.for_ids((7, 3)).torque_constant == (1.74, 1.71)
    assert pair.for_ids((7, 9)).torque_constant == ()  # motor 9 has none: the model's defaults for both ...
    assert "motors.torque_constant is given per id and motor(s) [9] are not in motors.ids" in caplog.text  # said


def test_for_ids_keeps_per_id_position_limits_and_gives_an_unknown_motor_the_narrowest(caplog):
    from drivers.config import MotorsConfig

    pair = MotorsConfig(ids=(3, 7), position_min_rad=(-1.0, -2.0), position_max_rad=(2.0, 1.5))
    seven = pair.for_ids((7,))
    assert seven.position_min_rad == (-2.0,) and seven.position_max_rad == (1.5,)
    unknown = pair.for_ids((9,))  # motors hold turns torque on: never no limit where some were set
    assert unknown.position_min_rad == (-1.0,) and unknown.position_max_rad == (1.5,)
    assert "the lowest upper position limit is used for all of [9]" in caplog.text
    one = MotorsConfig(ids=(3, 7), position_max_rad=(2.0,)).for_ids((9,))
    assert one.position_max_rad == (2.0,) and one.position_min_rad == ()


def test_for_ids_keeps_a_per_id_direction_with_its_ids(caplog):
    from drivers.config import MotorsConfig

    pair = MotorsConfig(ids=(3, 7), reverse=(False, True))
    assert pair.for_ids((7,)).reverse == (True,) and pair.for_ids((7, 3)).reverse == (True, False)
    assert pair.for_ids((9,)).reverse == ()  # not known: the motor's own direction, not a guess
    assert "each motor's own direction is left as it is for all of [9]" in caplog.text
    assert MotorsConfig(ids=(3, 7), reverse=(True,)).for_ids((9,)).reverse == (True,)


def test_torque_off_reaches_every_motor_and_reports_the_silent(emulator, capsys):
    from drivers.dynamixel.emulator import Fault
    from drivers.dynamixel.sdk import import_sdk, make_port_handler

    sdk = import_sdk()
    port = make_port_handler(sdk, emulator.port, 16)
    port.openPort()
    port.setBaudRate(57_600)
    packet = sdk.PacketHandler(2.0)
    for motor_id in (3, 7):
        packet.write1ByteTxRx(port, motor_id, 64, 1)
    port.closePort()
    emulator.inject(7, Fault("no_reply"))
    args = ["motors", "torque-off", "--port", emulator.port, "--baud", "57600", "--ids", "3", "7"]
    assert main(args) == 1
    assert "NOT confirmed by [7]" in capsys.readouterr().err
    # 7 obeys the writes, only its replies are lost (the broadcast is tested in test_dynamixel_bus.py)
    assert not emulator.snapshot(3).torque_enabled and not emulator.snapshot(7).torque_enabled


def test_torque_off_retries_a_lost_status_packet_instead_of_raising_a_false_alarm(emulator, capsys):
    from drivers.dynamixel.emulator import Fault
    emulator.inject(7, Fault("no_reply", count=1))  # one lost reply, as on a noisy bus
    args = ["motors", "torque-off", "--port", emulator.port, "--baud", "57600", "--ids", "3", "7"]
    assert main(args) == 0
    assert "confirmed by [3, 7]" in capsys.readouterr().out


def test_the_stop_hook_waits_as_long_as_the_os_latency_timer_holds_replies(monkeypatch):
    # Without the udev rule the adapter holds each reply up to 16 ms: a hook timing out after the configured
    # 1 ms would report a confirmed torque off as failed and tell the user to cut power.
    import drivers.dynamixel as backend
    from drivers.config import MotorsConfig
    from drivers.dynamixel import diagnostics, sdk

    sent = {}
    monkeypatch.setattr(sdk, "usb_latency_timer_ms", lambda port: 16)
    monkeypatch.setattr(diagnostics, "torque_off", lambda port, baud, ids, latency_timer_ms: sent.update(
        latency=latency_timer_ms) or [])
    config = MotorsConfig(type="dynamixel", port="/dev/ttyUSB0", ids=(1,), model="XM430-W350", latency_timer_ms=1)
    assert backend.torque_off(config) == [] and sent["latency"] == 16
    monkeypatch.setattr(sdk, "usb_latency_timer_ms", lambda port: None)  # not an FTDI adapter: the config's
    assert backend.torque_off(config) == [] and sent["latency"] == 1


def test_hold_turns_torque_on_at_the_goal_only_while_it_runs(emulator, capsys):
    # The torque calibration (docs/hardware.md) raises Goal Current a unit at a time: `motors read` turns
    # torque off, so `motors hold` holds one motor at a goal, watched by its Bus Watchdog, then lets go.
    # a 500 ms Bus Watchdog: the emulator, on a loaded 2-core machine, can be descheduled for 100 ms
    common = ["--set", f"motors.port={emulator.port!r}", "--baud", "57600", "--set", "motors.ids=[3, 7]",
              "--set", "motors.latency_timer_ms=16", "--set", "motors.model='XM430-W350'",
              "--set", "motors.watchdog_ms=500"]
    seen = []
    from tools import cmd_hardware
    read = cmd_hardware._print_states

    def watch(bus, args, **kwargs):  # what the motor holds at the end of the hold, before the torque off
        left = read(bus, args, **kwargs)
        seen.append((emulator.snapshot(7).torque_enabled, emulator.snapshot(7).goal_current,
                     emulator.snapshot(7).bus_watchdog, emulator.snapshot(3).torque_enabled))
        return left

    cmd_hardware._print_states = watch
    try:
        assert main(["motors", "hold", *common, "--id", "7", "--units", "12", "--seconds", "0.5", "--json"]) == 0
        assert main(["motors", "hold", *common, "--id", "7", "--units", "500", "--seconds", "0.2", "--json"]) == 0
    finally:
        cmd_hardware._print_states = read
    err = capsys.readouterr().err
    assert seen[0] == (True, 12, 25, False)  # motor 7 alone, armed watchdog (500 ms)
    assert seen[1][1] == 41 and "Goal Current 500 is outside tau_max's" in err  # 0.2 Nm on a W350: 41 units
    assert not emulator.snapshot(7).torque_enabled and "motor 7: torque off" in err
    assert not emulator.snapshot(7).watchdog_tripped  # fed every cycle while it held


def test_hold_says_which_way_the_current_turned_the_joint(emulator, capsys, monkeypatch):
    # dnctl's position limits take positive current to turn the joint the positive way; the e-manual's Drive
    # Mode table names only position as inverted by bit 0 on the X430, so a hold shows which way it is
    from drivers.dynamixel.bus import DynamixelMotorBus
    goals = []
    write = DynamixelMotorBus.write
    turn_to, interrupt_after = [], []  # where the joint is after the 3rd goal (counts); Ctrl-C after that goal

    def turning(bus, torque):
        goals.append(torque)
        if len(goals) == 3 and turn_to:
            emulator.pin_present(7, position=turn_to[0], velocity=0, current=0)
        applied = write(bus, torque)
        if len(goals) in interrupt_after:
            raise KeyboardInterrupt
        return applied

    monkeypatch.setattr(DynamixelMotorBus, "write", turning)
    # a 500 ms Bus Watchdog: the emulator, on a loaded 2-core machine, can be descheduled for 100 ms
    common = ["--set", f"motors.port={emulator.port!r}", "--baud", "57600", "--set", "motors.ids=[3, 7]",
              "--set", "motors.latency_timer_ms=16", "--set", "motors.model='XM430-W350'",
              "--set", "motors.watchdog_ms=500", "--id", "7",
              "--seconds", "0.3", "--json"]
    against = "warning: motor 7 turned +0.307 rad under Goal Current -12, against the current: a load heavier"
    for units, turned, reverse, said in (
            (12, 200, "false", "motor 7 turned +0.307 rad under Goal Current +12: positive current turns it the "
                               "positive way"),
            (-12, 200, "false", against + " than the torque carried it (a motor in its own direction turns with "
                                          "the current)"),
            (-12, 200, "true", against + " than the torque carried it, or its firmware reverses the position and "
                                         "not the current (Drive Mode bit 0 is set). Hold it unloaded: if it still "
                                         "turns against the current, give motor 7 false in motors.reverse"),
            (12, 10, "false", "motor 7 turned +0.015 rad: too little to tell")):
        goals.clear()
        turn_to[:] = [turned]
        emulator.pin_present(7, position=0, velocity=0, current=0)
        assert main(["motors", "hold", *common, "--set", f"motors.reverse=[{reverse}]", "--units", str(units)]) == 0
        assert said in capsys.readouterr().err
    # Ctrl-C ends the hold (torque off) and it still says what it saw
    goals.clear()
    turn_to[:] = [200]
    interrupt_after.append(4)
    emulator.pin_present(7, position=0, velocity=0, current=0)
    assert main(["motors", "hold", *common, "--units", "12", "--seconds", "5"]) == 130
    err = capsys.readouterr().err
    assert "motor 7: torque off" in err and "motor 7 turned +0.307 rad under Goal Current +12" in err
    assert len(goals) == 4 and not emulator.snapshot(7).torque_enabled


def test_hold_lets_go_of_a_motor_outside_its_position_limits(emulator, capsys, monkeypatch):
    # In current control the XM430 enforces no position limit: the hold checks dnctl's own before each goal.
    from drivers.dynamixel.bus import DynamixelMotorBus
    goals = []
    write = DynamixelMotorBus.write
    swing_out_after = []  # goals after which the motor is moved past its limit

    def counted(bus, torque):
        goals.append(torque)
        if len(goals) in swing_out_after:
            emulator.pin_present(7, position=1024, velocity=0, current=0)
        return write(bus, torque)

    monkeypatch.setattr(DynamixelMotorBus, "write", counted)
    # a 500 ms Bus Watchdog: the emulator, on a loaded 2-core machine, can be descheduled for 100 ms
    common = ["--set", f"motors.port={emulator.port!r}", "--baud", "57600", "--set", "motors.ids=[3, 7]",
              "--set", "motors.latency_timer_ms=16", "--set", "motors.model='XM430-W350'",
              "--set", "motors.watchdog_ms=500",
              "--set", "motors.position_max_rad=[1.0, 0.5]", "--id", "7", "--units", "12"]
    emulator.pin_present(7, position=1024, velocity=0, current=0)  # 1.571 rad: past motor 7's 0.5 rad
    assert main(["motors", "hold", *common, "--seconds", "0.5", "--json"]) == 1
    err = capsys.readouterr().err
    assert "motor 7 is at +1.571 rad, outside its position limits [-inf, +0.500] rad" in err
    assert goals == [] and not emulator.snapshot(7).torque_enabled  # no goal was ever written
    emulator.pin_present(7, position=200, velocity=0, current=0)  # 0.307 rad: inside, so it holds
    assert main(["motors", "hold", *common, "--seconds", "0.2", "--json"]) == 0
    assert len(goals) == 6 and not emulator.snapshot(7).torque_enabled
    # carried out while it holds: the read after the 3rd goal finds it outside, and no 4th goal is written
    goals.clear()
    emulator.pin_present(7, position=200, velocity=0, current=0)
    swing_out_after.append(3)
    assert main(["motors", "hold", *common, "--seconds", "0.5", "--json"]) == 1
    assert len(goals) == 3 and "motor 7 is at +1.571 rad, outside" in capsys.readouterr().err
    assert not emulator.snapshot(7).torque_enabled


def test_scan_baud_all_tries_every_rate_of_the_control_table(emulator, capsys):
    """--baud all missed 4.5 Mbaud (Baud Rate code 7): SCAN_BAUDRATES listed 7 of the 8 rates by hand, and
    the SDK cannot open a port at 4.5 Mbaud (dnctl's port handler can)."""
    from drivers.dynamixel.control_table import BAUD_RATES
    from drivers.dynamixel.diagnostics import SCAN_BAUDRATES
    assert sorted(SCAN_BAUDRATES) == sorted(BAUD_RATES.values())  # each once
    assert SCAN_BAUDRATES[:2] == (1_000_000, 57_600)  # dnctl's, then the factory default
    with Xm430Emulator(EmulatorSettings(ids=(5,), baudrate=4_500_000)) as fast:
        assert main(["motors", "scan", "--port", fast.port, "--baud", "all"]) == 0
        lines = capsys.readouterr().out.splitlines()[1:]
        assert [line.split()[:3] for line in lines] == [["5", "4500000", "XM430-W350"]]
        # and the bus connects at that rate (motors.baudrate = 4500000)
        assert main(["motors", "read", "--set", f"motors.port={fast.port!r}", "--baud", "4500000", "--ids", "5",
                     "--set", "motors.latency_timer_ms=16", "--count", "1", "--json"]) == 0
        assert [json.loads(line)["id"] for line in capsys.readouterr().out.splitlines()] == [5]
    assert main(["motors", "scan", "--port", emulator.port, "--baud", "4500000"]) == 1  # those are at 57600


@pytest.mark.parametrize("command", ["scan", "read", "hold", "zero", "reboot", "torque-off"])
def test_a_baud_rate_no_xm430_has_is_a_usage_error_naming_the_option(command, capsys):
    extra = {"hold": ["--id", "1", "--units", "0", "--seconds", "1"], "reboot": ["--ids", "1"],
             "zero": ["--id", "1"]}.get(command, [])
    with pytest.raises(SystemExit) as refused:
        main(["motors", command, "--port", "/dev/ttyUSB-absent", "--baud", "38400", *extra])
    assert refused.value.code == 2
    assert "argument --baud: expected a rate an XM430 can be set to" in capsys.readouterr().err


@pytest.fixture
def factory_emulator():
    """Motors as they ship: Homing Offset 0, the joint's rest at the encoder's zero (the count's wrap)."""
    with Xm430Emulator(EmulatorSettings(ids=(3, 7), baudrate=57_600, rest_encoder=0, homing_offset=0)) as running:
        yield running


def test_zero_makes_the_present_pose_read_zero_and_says_where_the_count_wraps(factory_emulator, capsys):
    """Homing Offset: Present Position = encoder + offset, and at power-on the encoder count is within one
    turn; the emulator reports it so. Pose at 2310 counts: offset -2310, wrap at -2310 and +1785 counts."""
    from drivers.dynamixel import control_table as ct
    emulator = factory_emulator
    # a 500 ms Bus Watchdog: the emulator, on a loaded 2-core machine, can be descheduled for 100 ms
    common = ["--set", f"motors.port={emulator.port!r}", "--baud", "57600", "--set", "motors.ids=[3, 7]",
              "--set", "motors.latency_timer_ms=16", "--set", "motors.model='XM430-W350'",
              "--set", "motors.watchdog_ms=500", "--id", "7"]
    emulator.pin_present(7, position=2310, velocity=0, current=0)
    assert main(["motors", "zero", *common]) == 0
    out = capsys.readouterr()
    assert "motor 7: Present Position 2310 counts (+3.543 rad) with Homing Offset 0" in out.out
    assert "Homing Offset -2310 makes this pose read 0 after every power-on; the count then starts between " \
           "-3.543 rad and +2.738 rad from it" in out.out
    assert "not written" in out.out and "warning" not in out.err
    assert emulator.read_table(7, ct.HOMING_OFFSET.address, 4) == bytes(4)  # nothing written
    assert main(["motors", "zero", *common, "--write"]) == 0
    assert "written: it reads 0 counts (+0.000 rad) now" in capsys.readouterr().out
    assert main(["motors", "read", *common[:-2], "--ids", "7", "--count", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["position_rad"] == 0.0  # what the daemon and its limits see
    assert main(["motors", "zero", *common]) == 0  # again: nothing to change
    assert "Present Position 0 counts (+0.000 rad) with Homing Offset -2310" in capsys.readouterr().out


def test_zero_warns_when_the_count_would_wrap_near_the_zero(factory_emulator, capsys):
    emulator = factory_emulator
    # a 500 ms Bus Watchdog: the emulator, on a loaded 2-core machine, can be descheduled for 100 ms
    common = ["--set", f"motors.port={emulator.port!r}", "--baud", "57600", "--set", "motors.ids=[3, 7]",
              "--set", "motors.latency_timer_ms=16", "--set", "motors.model='XM430-W350'",
              "--set", "motors.watchdog_ms=500", "--id", "3"]
    emulator.pin_present(3, position=4000, velocity=0, current=0)  # 95 counts below the wrap
    assert main(["motors", "zero", *common]) == 0
    out = capsys.readouterr()
    assert "Homing Offset -4000" in out.out
    assert "warning: the wrap is only 0.146 rad from this zero: turn the horn" in out.err
    assert main(["motors", "zero", *common, "--write"]) != 0  # not written without --force
    assert "motor 3: not written: this pose is within a quarter turn of where the count wraps" in \
        capsys.readouterr().err
    assert emulator.read_table(3, 20, 4) == bytes(4)
    assert main(["motors", "zero", *common, "--write", "--force"]) == 0
    assert int.from_bytes(emulator.read_table(3, 20, 4), "little", signed=True) == -4000


def test_zero_says_when_the_joint_moved_while_it_was_zeroed(factory_emulator, capsys, monkeypatch):
    emulator = factory_emulator
    # a 500 ms Bus Watchdog: the emulator, on a loaded 2-core machine, can be descheduled for 100 ms
    common = ["--set", f"motors.port={emulator.port!r}", "--baud", "57600", "--set", "motors.ids=[3, 7]",
              "--set", "motors.latency_timer_ms=16", "--set", "motors.model='XM430-W350'",
              "--set", "motors.watchdog_ms=500", "--id", "7"]
    emulator.pin_present(7, position=2310, velocity=0, current=0)
    from drivers.dynamixel.bus import DynamixelMotorBus
    write = DynamixelMotorBus.set_homing_offset

    def write_then_move(bus, motor_id, counts):  # the joint turns 100 counts just after the write
        write(bus, motor_id, counts)
        emulator.pin_present(7, position=2410, velocity=0, current=0)

    monkeypatch.setattr(DynamixelMotorBus, "set_homing_offset", write_then_move)
    assert main(["motors", "zero", *common, "--write"]) == 1
    out = capsys.readouterr()
    assert "written: it reads 100 counts (+0.153 rad) now" in out.out
    assert "the joint moved while it was being zeroed" in out.err


@pytest.mark.parametrize("present, offset, new, wrap, near", [
    (2310, 0, -2310, (-2310, 1785), False),
    (2 * 4096 + 500, 100, -400, (-400, 3695), True),  # two turns on since power-on: the angle within the turn
    (-1000, 0, -3096, (-3096, 999), True),  # a negative count: below the zero, the encoder is at 3096
    (0, -2048, -2048, (-2048, 2047), False),  # zeroed already: unchanged, the wrap half a turn away
])
def test_a_zero_plan_takes_the_pose_s_angle_within_the_turn(present, offset, new, wrap, near):
    from drivers.dynamixel.diagnostics import ZeroPlan
    plan = ZeroPlan.for_pose(1, present, offset)
    assert (plan.new_offset, (plan.wrap_low, plan.wrap_high), plan.near_wrap) == (new, wrap, near)


def test_a_port_in_use_is_said_to_be_maybe_the_daemons_and_a_missing_one_is_not(emulator, capsys):
    import serial

    with serial.Serial(emulator.port, exclusive=True):  # as the daemon's bus holds it (pyserial's flock)
        assert main(["motors", "scan", "--port", emulator.port, "--baud", "57600"]) == 2
    err = capsys.readouterr().err
    assert "Could not exclusively lock port" in err and err.rstrip().endswith("(is a daemon using it?)"), err
    assert main(["motors", "scan", "--port", "/dev/nonexistent", "--baud", "57600"]) == 2
    err = capsys.readouterr().err
    assert "No such file or directory" in err and "daemon" not in err
