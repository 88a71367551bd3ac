"""DynamixelMotorBus: XM430 motors in current control on dynamixel-sdk, Protocol 2.0.

connect(): open the port (exclusively), check the OS latency timer, ping every configured ID, check its
model and set its Status Return Level to 2 (its reply drained), then per motor: torque off, Operating Mode 0
(current), Drive Mode bit 3 (Torque On by Goal Update) cleared (only activate() turns torque on) and bit 0
(direction) as ``reverse`` says (left as it is when empty), Return Delay Time 0, Current Limit = the largest
current a command may ask for (tau_max's, or ``current_limit_a`` if smaller: the motor itself refuses anything
beyond), Shutdown with at least the factory error bits (overload, electrical shock, overheating: they cut
torque), the indirect addresses of ``STATE_LAYOUT``, Bus Watchdog 0 (cleared); its Min and Max Voltage Limit
are read. EEPROM items are compared first and written only when different (flash wear). One initial sync read.

Each read() is ONE sync read of the indirect data block: hardware error status, current, velocity,
position, input voltage, temperature, the bus watchdog, torque enable and goal current for every motor. Each
write() is ONE sync write of Goal Current and returns what the motors hold: a write that fails to go out counts
as a bus error (``max_consecutive_errors`` in a row are a fault) and returns the previous command, with its own
timestamp. A sync write has no reply, so each read compares the Goal Current a motor holds with the one last
sent: ``max_consecutive_errors`` reads in a row with another (writes that went out but were lost on the line)
are a fault (``health.lost_goal_writes`` counts them all).
activate(): torque off and Bus Watchdog 0 confirmed (clears a trip), goal 0 confirmed and read back (not a
killed run's goal still in RAM: a motor that kept another is a MotorFault, torque staying off), torque on, Bus
Watchdog armed at ``watchdog_ms`` (a dead daemon stops the motors within that time). deactivate()/disconnect():
goal 0, torque off; the watchdog is left as it is (on a motor that missed the torque off it is the last stop).

Faults. A motor whose reply is missing or corrupt keeps its last good values (``health.stale``), its
position advanced at its last velocity (the joint went on moving: the safety filter's position limits
look at it), until
``max_consecutive_errors`` failed reads in a row, then MotorFault names it. A hardware error bit, or a
tripped bus watchdog, or (with torque on) a motor whose Torque Enable or Bus Watchdog no longer reads
what activate() wrote (it reset: RAM back at its defaults), is a MotorFault at once; an input voltage
outside the motor's limits is one after ``max_consecutive_errors`` reads in a row with torque on (the
factory Shutdown mask lets the motor run on).
A serial port error (pyserial raises OSError once the U2D2 is unplugged) is a DeviceConnectionError at
once. On every fault torque off is attempted on all motors (one broadcast write, then a confirmed write to
each; a motor the port raises for does not stop the others), and writes are refused until activate() again
(which needs the fault cleared for hardware errors: ``clear_latched_faults()`` reboots exactly the motors
that report one, ``reboot()`` the ones named).
disconnect() never raises a serial error: it closes the port whatever the torque off achieved.

Threading: one caller at a time. Every bus transaction holds ``self._lock``, so a second thread waits
instead of corrupting the SDK's shared packet state (the SDK has no lock of its own and answers a
concurrent caller with COMM_PORT_BUSY); the daemon's control thread is the only caller in practice, and
other processes are kept off the port by the exclusive open.
"""
from __future__ import annotations

import contextlib
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from drivers.base import Lifecycle, MotorBus
from drivers.config import MotorsConfig
from drivers.dynamixel import control_table as ct
from drivers.dynamixel.faults import (ALERT_BIT, COMM_SUCCESS, describe_hardware_error, describe_packet_error,
                                      describe_result)
from drivers.dynamixel.health import BusHealth, bus_warnings
from drivers.dynamixel.homing import power_on_warning
from drivers.dynamixel.sdk import import_sdk, latency_fix, make_port_handler, usb_latency_timer_ms
from drivers.dynamixel.units import (TorqueModel, per_actuator, position_to_rad, temperature_to_celsius, to_signed,
                                     to_unsigned, torque_model_for, velocity_to_rad_s, voltage_to_volts)
from drivers.errors import DeviceConnectionError, DeviceError, MotorFault
from drivers.types import AppliedCommand, JointState

log = logging.getLogger("dnctl.dynamixel")

PING_ATTEMPTS = 3
STATUS_PACKET_BYTES = 11  # a status packet without parameters: header 4, id, length 2, instruction, error, CRC 2
ATTEMPTS = 3  # tries of one set-up or torque-off transaction before it counts as failed
REBOOT_WAIT_S = 3.0
# Indices into a status packet as the SDK returns it (protocol2_packet_handler).
_PKT_ID, _PKT_LENGTH_L, _PKT_LENGTH_H, _PKT_ERROR, _PKT_PARAMETER0 = 4, 5, 6, 8, 8


@dataclass(frozen=True)
class MotorInfo:
    """What a ping and the EEPROM tell about one motor."""

    motor_id: int
    model_number: int
    model: str
    firmware: int


@dataclass
class _ReplyFindings:
    """What one sync read's good replies report that may be a fault, each list in motor order:
    hardware (motor ID, Hardware Error Status, packet error), watchdog (IDs whose Bus Watchdog expired),
    reset (motor ID, Torque Enable, Bus Watchdog read: torque on but the motor lost activate()'s set-up),
    torque_on (IDs with torque on while the bus is not active: something other than activate() turned it on),
    goal_lost (motor ID, Goal Current held, Goal Current last sent: the motor has held another goal than the
    one dnctl sent for ``max_consecutive_errors`` reads in a row)."""

    hardware: list[tuple[int, int, int]] = field(default_factory=list)
    watchdog: list[int] = field(default_factory=list)
    reset: list[tuple[int, int, int]] = field(default_factory=list)
    torque_on: list[int] = field(default_factory=list)
    goal_lost: list[tuple[int, int, int]] = field(default_factory=list)


class DynamixelMotorBus(MotorBus):
    """See the module docstring. ``clock`` stamps every state; ``sdk`` is for tests (default: import it)."""

    def __init__(self, config: MotorsConfig, clock, sdk=None):
        super().__init__()
        self._config = config
        self._clock = clock
        self._sdk_module = sdk
        self._ids = tuple(config.ids)
        self._lock = threading.RLock()
        self._port = None
        self._packet = None
        self._writer = None
        self._models: Optional[tuple[str, ...]] = (config.model,) * len(self._ids) if config.model else None
        self._torque_model: Optional[TorqueModel] = (
            torque_model_for(self._config, self._models) if self._models else None)
        self._latency_ms = float(config.latency_timer_ms)
        self._layout = ct.STATE_LAYOUT
        self._voltage_limits = np.zeros((len(self._ids), 2))  # each motor's Min, Max Voltage Limit, V (connect)
        self._temperature_limit = np.zeros(len(self._ids))  # each motor's Temperature Limit, C (connect)
        self._homing_offset = np.zeros(len(self._ids), dtype=np.int64)  # each motor's Homing Offset (connect)
        self._reverse: Optional[tuple[bool, ...]] = None  # each motor's Drive Mode bit 0 (connect)
        self._pose_warnings: tuple[str, ...] = ()  # where a power cycle can put a joint a turn off (connect)
        self._settings_changed: list[str] = []  # what the last connect wrote because it differed
        self._usb_latency_ms: Optional[float] = None  # the adapter's FTDI latency timer (connect; None: none)
        self._reset_counters()
        self._fault: Optional[DeviceError] = None
        self._fault_needs_reboot = False
        self._applied: Optional[AppliedCommand] = None  # the last Goal Current that went out (set by activate)
        self.motor_info: tuple[MotorInfo, ...] = ()

    # -- properties of the contract
    @property
    def num_actuators(self) -> int:
        return len(self._ids)

    @property
    def ids(self) -> tuple[int, ...]:
        return self._ids

    @property
    def tau_max(self) -> np.ndarray:
        return self._require_model().tau_max.copy()

    @property
    def actuator_models(self) -> tuple[str, ...]:
        self._require_model()
        return self._models

    @property
    def reverse(self) -> tuple[bool, ...]:
        if self._reverse is None:
            raise DeviceError("the motors' directions (Drive Mode bit 0) are read at connect(): connect first")
        return self._reverse

    @property
    def zero_offset_rad(self) -> tuple[float, ...]:
        if self._reverse is None:  # read with it, in _configure
            raise DeviceError("the motors' Homing Offsets are read at connect(): connect first")
        return tuple(float(v) for v in position_to_rad(self._homing_offset))

    @property
    def torque_model(self) -> TorqueModel:
        return self._require_model()

    @property
    def fault(self) -> Optional[DeviceError]:
        """The fault that cut torque, until activate() or reboot() clears it."""
        return self._fault

    def diagnostics(self) -> BusHealth:
        return self.health

    def warnings(self) -> tuple[str, ...]:
        return bus_warnings(self._ids, self.health, self._config.port) + self._pose_warnings

    def settings_changed(self) -> tuple[str, ...]:
        return tuple(self._settings_changed)

    @property
    def health(self) -> BusHealth:
        """The bus after the last read, whole: the reading thread replaces it after decoding a read, so a
        `status` on the command thread never sees one motor's figures from one read and the rest from another."""
        return self._health

    def _snapshot_health(self) -> BusHealth:
        return BusHealth(
            stale=tuple(bool(s) for s in self._stale), consecutive_errors=tuple(int(e) for e in self._consecutive),
            total_errors=tuple(int(e) for e in self._total_errors), last_error=tuple(self._last_error),
            voltage_v=tuple(float(v) for v in self._voltage), temperature_c=tuple(float(t) for t in self._temperature),
            transactions=self._transactions, latency_timer_ms=self._latency_ms,
            temperature_limit_c=tuple(float(t) for t in self._temperature_limit),
            voltage_limits_v=tuple((float(low), float(high)) for low, high in self._voltage_limits),
            read=tuple(bool(r) for r in self._read_once), usb_latency_timer_ms=self._usb_latency_ms,
            lost_goal_writes=tuple(int(n) for n in self._lost_goal_writes),
            goal_checks=tuple(int(n) for n in self._goal_checks),
            hardware_error=tuple(describe_hardware_error(int(s)) if s else "" for s in self._hardware_status))

    def _require_model(self) -> TorqueModel:
        if self._torque_model is None:
            # Only a bus built directly (the diagnostics commands) gets here: the registry factory, which the
            # daemon uses, refuses an empty motors.model because it needs tau_max before connecting.
            raise DeviceError("motors.model is empty and the motors have not been read yet: connect() reads the "
                              "model (and so tau_max) from the motors; connect first or set motors.model")
        return self._torque_model

    def _reset_counters(self) -> None:
        m = len(self._ids)
        self._position_raw = np.zeros(m, dtype=np.int64)
        self._velocity_raw = np.zeros(m, dtype=np.int64)
        self._current_raw = np.zeros(m, dtype=np.int64)
        self._voltage = np.zeros(m)
        self._temperature = np.zeros(m)
        self._stale = np.ones(m, dtype=bool)
        self._good_at = np.full(m, np.nan)  # when each motor last answered (its held values are from then)
        self._read_at = np.nan  # when the last sync read went out
        self._read_once = np.zeros(m, dtype=bool)  # a good read since connect
        self._consecutive = np.zeros(m, dtype=np.int64)
        self._total_errors = np.zeros(m, dtype=np.int64)
        self._last_error = [""] * m
        self._hardware_status = np.zeros(m, dtype=np.int64)  # Hardware Error Status, from the last good read
        self._voltage_outside = np.zeros(m, dtype=np.int64)  # consecutive good reads outside those limits
        self._goal_misses = np.zeros(m, dtype=np.int64)  # consecutive good reads holding a goal not sent (active)
        self._lost_goal_writes = np.zeros(m, dtype=np.int64)  # good reads holding a goal not sent, since connect
        self._goal_checks = np.zeros(m, dtype=np.int64)  # good reads with the goal checked (active), since connect
        self._goal_sent: Optional[np.ndarray] = None  # the goal the motors should hold at the last sync read
        self._transactions = 0
        self._bus_errors = 0
        self._health = self._snapshot_health()

    # -- lifecycle hooks
    def _connect(self) -> None:
        config = self._config
        self._settings_changed = []
        sdk = self._sdk_module or import_sdk()
        self._sdk = sdk
        os_latency = usb_latency_timer_ms(config.port)
        if os_latency is not None and os_latency > config.latency_timer_ms:  # a lower one costs nothing
            log.warning("motors: the USB latency timer of %s is %d ms, above motors.latency_timer_ms = %d: every "
                        "reply may wait up to %d ms in the adapter, and the packet timeout is lengthened to match. "
                        "Fix: %s", config.port, os_latency, config.latency_timer_ms, os_latency,
                        latency_fix(config.port))
        if not config.watchdog_ms:
            log.warning("motors: the Bus Watchdog is off (motors.watchdog_ms = 0): if the daemon dies, the motors "
                        "hold their last goal until the service's stop hook turns torque off")
        # Never time out before the OS delivers: match the larger of the configured and the real timer.
        self._latency_ms = float(max(config.latency_timer_ms, os_latency or 0))
        self._usb_latency_ms = None if os_latency is None else float(os_latency)
        port = make_port_handler(sdk, config.port, self._latency_ms)
        try:
            opened = port.openPort()
        except Exception as error:  # pyserial raises SerialException (an OSError) with the reason
            raise DeviceConnectionError(
                f"cannot open {config.port}: {error}. Is the U2D2 plugged in, is the user in the dialout group, "
                f"and is no other process (a running daemon?) using the port?") from error
        if not opened or not port.setBaudRate(config.baudrate):
            port.closePort()
            raise DeviceConnectionError(f"{config.port}: baud rate {config.baudrate} is not supported")
        self._port = port
        self._packet = sdk.PacketHandler(2.0)
        try:
            with self._lock:
                self.motor_info = tuple(self._identify(i) for i in self._ids)
                models = tuple(info.model for info in self.motor_info)
                if config.model and any(model != config.model for model in models):
                    wrong = [f"ID {info.motor_id} is {info.model}" for info in self.motor_info
                             if info.model != config.model]
                    raise DeviceConnectionError(f"motors.model is {config.model} but {', '.join(wrong)}")
                if models != self._models:  # with motors.model set, the one built at construction stands
                    self._models = models
                    self._torque_model = torque_model_for(config, models)
                for info in self.motor_info:
                    if config.watchdog_ms and info.firmware < 38:
                        raise DeviceConnectionError(
                            f"motor {info.motor_id}: firmware v{info.firmware} has no Bus Watchdog (needs v38+): "
                            "update it with DYNAMIXEL Wizard 2.0, or set motors.watchdog_ms = 0 (unsafe)")
                # None until every motor is set up (_close_port clears it): all directions, or none
                self._reverse = tuple(self._configure(motor_id) for motor_id in self._ids)
                self._writer = sdk.GroupSyncWrite(port, self._packet, ct.GOAL_CURRENT.address, ct.GOAL_CURRENT.size)
                for motor_id in self._ids:
                    self._writer.addParam(motor_id, [0, 0])
                self._reset_counters()
                self._fault = None
                self._initial_read(hardware=False)
                self._pose_warnings = self._power_on_warnings()  # known once, at connect
        except DeviceError:  # a ConnectionError, hence an OSError: not a serial port error
            raise
        except OSError as error:  # the port failed during set-up (unplugged): pyserial raises OSError
            raise DeviceConnectionError(f"motor bus {config.port}: serial port error during set-up: {error}") \
                from error

    def _power_on_warnings(self) -> tuple[str, ...]:
        """Where a power cycle can make a joint read a turn off (drivers.dynamixel.homing)."""
        bounds = self._config.position_bounds(len(self._ids))  # (min, max) rad per motor, None for none
        found = (power_on_warning(motor_id, int(self._position_raw[k]), int(self._homing_offset[k]), *bounds[k])
                 for k, motor_id in enumerate(self._ids))
        return tuple(warning for warning in found if warning)

    def _release_failed_connect(self) -> None:
        """A connect that failed once the port was open: torque off on every motor that hears it (one may
        still hold a torque from before: another tool, a killed run without the watchdog), then close the
        port. A port that did not open has nothing to release."""
        if self._port is None:
            return
        try:
            with self._lock:
                failed = torque_off_confirmed(self._packet, self._port, self._ids)
            # None confirming is what a bus that does not answer at all gives (a wrong baud rate, no power):
            # the connect's own error says so. Some confirming and some not is news.
            if failed:
                log.log(logging.INFO if len(failed) == len(self._ids) else logging.WARNING,
                        "motors: after the failed connect, torque off was not confirmed by motor(s) %s",
                        ", ".join(map(str, failed)))
        except Exception as error:  # the reason the connect failed matters more than this one
            log.warning("motors: torque off after the failed connect failed: %r", error)
        self._close_port()

    def _activate(self) -> None:
        with self._lock, self._port_errors("activate"):
            if self._fault is not None and self._fault_needs_reboot:
                raise self._fault
            for motor_id in self._ids:  # a trip of an earlier run is cleared only once torque is surely off
                self._write_item(motor_id, ct.TORQUE_ENABLE, 0)
                self._write_item(motor_id, ct.BUS_WATCHDOG, 0)
            self._initial_read()  # every motor answers and reports no hardware error
            self._fault = None
            torque_written = False
            try:
                zero = np.zeros(len(self._ids), dtype=np.int64)
                timestamp = self._clock()
                # Confirmed and read back, before torque on: the goal in RAM is whatever the last run sent (a
                # killed daemon's), a sync write has no reply to say it arrived, and a firmware that kept the
                # old goal while torque is off would apply it at torque on.
                for motor_id in self._ids:
                    self._write_item(motor_id, ct.GOAL_CURRENT, 0)
                    held = self._read_item(motor_id, ct.GOAL_CURRENT)
                    if held != 0:
                        raise MotorFault(motor_id, f"the motor holds Goal Current {held} after dnctl wrote 0 with "
                                                   "torque off, so torque on would apply that goal: torque stays "
                                                   "off. A reboot re-initialises its RAM: stop the daemon, run "
                                                   f"`dnctl motors reboot --ids {motor_id}`, start it again. The "
                                                   "e-manual gives Goal Current no initial value: if this repeats "
                                                   "after the reboot, report it with the motor's firmware version "
                                                   "(`dnctl motors scan`)")
                self._applied = AppliedCommand(self._torque_model.torque(zero), zero, timestamp)
                self._goal_misses[:] = 0
                torque_written = True
                for motor_id in self._ids:
                    self._write_item(motor_id, ct.TORQUE_ENABLE, 1)
                for motor_id in self._ids:
                    self._write_item(motor_id, ct.BUS_WATCHDOG, self._armed_watchdog)
            except BaseException:
                failed = self._torque_off_all()
                if failed and torque_written:  # the bus stays passive: no later deactivate tries again
                    log.error("motors: after the failed activate, torque off was not confirmed by motor(s) %s: "
                              "cut the motor power if they still hold torque", ", ".join(map(str, failed)))
                elif failed:  # torque was off and confirmed so just before: a motor gone silent, no alarm
                    log.warning("motors: after the failed activate (before torque on), torque off was not "
                                "confirmed by motor(s) %s", ", ".join(map(str, failed)))
                raise

    def _deactivate(self) -> None:
        with self._lock:
            failed = self._torque_off_all()
        if not failed:
            return
        if isinstance(self._fault, DeviceConnectionError) and failed == list(self._ids):
            # The adapter is gone (a torque off in the trip and this one reached no motor): let go of its
            # device node now, not at reset_fault. Held open, it keeps a replugged U2D2 from getting its old
            # /dev/ttyUSBn back. The motors' watchdog is what stops them now.
            self._close_port()
        message = (f"torque off not confirmed by motor(s) {', '.join(map(str, failed))}: cut the motor power "
                   "if they still hold torque")
        log.error("motors: %s", message)
        known = getattr(self._fault, "motor_id", None)
        if failed != [known]:  # a motor already reported silent is no news; any other is
            raise DeviceError(message)

    def _disconnect(self) -> None:
        try:
            if self._port is not None:
                with self._lock:
                    failed = self._torque_off_all()  # never raises a serial error: the port is closed anyway
                if failed:
                    log.error("motors: torque off not confirmed by motor(s) %s at disconnect", failed)
        finally:
            self._close_port()

    def _close_port(self) -> None:
        self._reverse = None  # known only while connected: a motor may be set otherwise before the next connect
        if self._port is not None:
            try:
                self._port.closePort()
            except Exception as error:  # closing a vanished device must not mask the reason we are closing
                log.warning("motors: closing %s failed: %r", self._config.port, error)
            self._port = None

    # -- reads and writes
    def read_with_torque_off(self) -> JointState:
        """One sync read for the diagnostics commands, torque off (PASSIVE): a motor's latched hardware error
        is shown in ``health.hardware_error`` instead of raised, so `dnctl motors read` can watch an
        overheated motor cool down. Lost replies fault as in read()."""
        self._require(Lifecycle.PASSIVE, action="read with torque off")
        return self._read(hardware=False)

    def _read(self, hardware: bool = True) -> JointState:
        if self._port is None:  # let go after a lost adapter (_deactivate): nothing to read until connect()
            raise self._fault or DeviceConnectionError(f"motor bus {self._config.port}: the port is closed")
        with self._lock, self._port_errors("read"):
            replies = self._sync_read()
        timestamp = self._read_at
        self._check_errors(replies, hardware=hardware)
        model = self._torque_model
        position, velocity = position_to_rad(self._position_raw), velocity_to_rad_s(self._velocity_raw)
        held = bool(self._stale.any())
        if held:  # a silent motor's joint moved on meanwhile: where its last velocity took it, not where it was
            since = np.nan_to_num(timestamp - self._good_at) * self._stale
            position = position + velocity * since
        return JointState(position=position, velocity=velocity, torque=model.torque(self._current_raw),
                          current_raw=self._current_raw, timestamp=timestamp, held=held,
                          held_joints=tuple(int(k) for k in np.flatnonzero(self._stale)))

    def _write(self, torque: np.ndarray) -> AppliedCommand:
        if self._fault is not None:
            raise self._fault
        raw = self._torque_model.command(torque)
        with self._lock, self._port_errors("Goal Current write"):
            timestamp = self._clock()
            result = self._send_currents(raw)
            if result == COMM_SUCCESS:  # under the lock: a read between the write and this would count a miss
                self._applied = AppliedCommand(self._torque_model.torque(raw), raw, timestamp)
        if result != COMM_SUCCESS:
            self._bus_errors += 1
            if self._bus_errors >= self._config.max_consecutive_errors:
                self._trip(None, f"Goal Current sync write failed {self._bus_errors} times in a row "
                                 f"({describe_result(result)})")
            # Not sent (a sync write has no reply: a failure here means the packet did not leave the port
            # whole): the motors keep the last goal that went out, so that is what is applied.
            return self._applied
        self._bus_errors = 0
        return self._applied

    def _send_currents(self, raw: np.ndarray) -> int:
        for motor_id, value in zip(self._ids, raw):
            word = to_unsigned(int(value), 16)
            self._writer.changeParam(motor_id, [word & 0xFF, word >> 8])
        return self._writer.txPacket()

    def _sync_read(self) -> dict[int, tuple[int, int, bytes]]:
        """One SYNC READ of the state block: {id: (sdk result, status error byte, data)} for every id.

        The request goes out through the SDK (syncReadTx sets the matched packet timeout); the status
        packets are received with the SDK's rxPacket and dispatched by ID here, because GroupSyncRead
        discards both the error byte and, when one motor is silent, the replies of the motors after it.
        """
        sdk, port, packet = self._sdk, self._port, self._packet
        length = self._layout.length
        self._transactions += 1
        self._read_at = self._clock()  # the time of the values the good replies carry
        # Taken under the bus lock with the request: a write after it must not count as one the motors missed.
        self._goal_sent = None if self._applied is None else self._applied.current_raw.copy()
        result = packet.syncReadTx(port, ct.INDIRECT_DATA_1, length, list(self._ids), len(self._ids), False)
        if result != COMM_SUCCESS:
            port.is_using = False
            return {i: (result, 0, b"") for i in self._ids}
        replies: dict[int, tuple[int, int, bytes]] = {}
        answers, last = 0, sdk.COMM_RX_TIMEOUT
        while answers < len(self._ids):
            rxpacket, result = packet.rxPacket(port, False)
            if result == sdk.COMM_RX_TIMEOUT:
                break
            answers += 1
            if result != COMM_SUCCESS:
                last = result
                continue
            motor_id = rxpacket[_PKT_ID]
            declared = rxpacket[_PKT_LENGTH_L] | (rxpacket[_PKT_LENGTH_H] << 8)
            if motor_id in self._ids and declared == length + 4 and motor_id not in replies:
                data = bytes(rxpacket[_PKT_PARAMETER0 + 1:_PKT_PARAMETER0 + 1 + length])
                replies[motor_id] = (COMM_SUCCESS, rxpacket[_PKT_ERROR], data)
            else:
                last = sdk.COMM_RX_CORRUPT
        port.is_using = False
        for motor_id in self._ids:
            replies.setdefault(motor_id, (last, 0, b""))
        return replies

    def _check_errors(self, replies: dict[int, tuple[int, int, bytes]], tolerate: Optional[bool] = None,
                      hardware: bool = True, after_reboot: bool = False) -> None:
        """Decode good replies into the held state; turn errors past the tolerance into a fault.
        ``tolerate``: True never faults on missing replies, False faults on any, None uses the tolerance.
        ``hardware`` False: a hardware error is only logged (connect must succeed so reboot() can clear it).
        ``after_reboot``: reboot()'s own reads, where a hardware error has a cause that persists.
        The checks run in a fixed order: hardware error, voltage, watchdog, lost set-up, torque on while not
        active, a goal not held, silence; the first that trips raises (``_trip``)."""
        previous_status = self._hardware_status.copy()
        found = self._take_replies(replies)
        self._health = self._snapshot_health()
        if hardware:
            self._trip_on_hardware_error(found.hardware, after_reboot)
        else:
            self._log_hardware_errors(found.hardware, previous_status)
        self._trip_on_voltage(hardware)
        if found.watchdog:
            self._trip(found.watchdog[0],
                       f"bus watchdog expired: no instruction arrived for more than {self._config.watchdog_ms} ms "
                       "(the control loop or the serial link stalled), the motor stopped")
        if found.reset and hardware:
            motor_id, torque_enable, watchdog = found.reset[0]
            self._trip(motor_id, f"the motor no longer holds what activate set: Torque Enable {torque_enable} "
                                 f"(1 set), Bus Watchdog {watchdog} ({self._armed_watchdog} set). It has reset (a dip "
                                 "in its supply: check the power cable and connectors) or another program wrote to "
                                 "it; `dnctl reset-fault` sets it up again")
        if found.torque_on and hardware:
            self._trip(found.torque_on[0], "torque is on while dnctl holds it off (not active): another program "
                                           "or a second interface on the bus turned it on; dnctl turned it off")
        if found.goal_lost:
            motor_id, held, sent = found.goal_lost[0]
            self._trip(motor_id, f"the motor holds Goal Current {held}, not the {sent} dnctl sent, at "
                                 f"{self._config.max_consecutive_errors} reads in a row: its goal writes are lost "
                                 "(a sync write has no reply: noise on the bus, its cable or termination, or "
                                 "another program writing to it)")
        if tolerate is not True:
            self._trip_on_silence(1 if tolerate is False else self._config.max_consecutive_errors)

    @property
    def _armed_watchdog(self) -> int:
        """The Bus Watchdog value activate() writes (its unit is 20 ms)."""
        return self._config.watchdog_ms // ct.BUS_WATCHDOG_UNIT_MS

    def _take_replies(self, replies: dict[int, tuple[int, int, bytes]]) -> _ReplyFindings:
        """Decode every good reply into the held state and count the missing ones; return what the good
        replies report that may be a fault."""
        offsets = self._layout.offsets
        findings = _ReplyFindings()
        armed = self._armed_watchdog
        active = self.lifecycle is Lifecycle.ACTIVE
        for k, motor_id in enumerate(self._ids):
            result, error, data = replies[motor_id]
            if result != COMM_SUCCESS:
                self._stale[k] = True
                self._consecutive[k] += 1
                self._total_errors[k] += 1
                self._last_error[k] = describe_result(result)
                continue
            fields = [int.from_bytes(data[o:o + item.size], "little") for o, item in zip(offsets, self._layout.items)]
            status, current, velocity, position, voltage, temperature, watchdog, torque_enable, goal = fields
            self._current_raw[k] = to_signed(current, 16)
            self._velocity_raw[k] = to_signed(velocity, 32)
            self._position_raw[k] = to_signed(position, 32)
            self._voltage[k] = voltage_to_volts(voltage)
            self._temperature[k] = float(temperature_to_celsius(temperature))
            self._stale[k] = False
            self._good_at[k] = self._read_at
            self._read_once[k] = True
            self._consecutive[k] = 0
            self._hardware_status[k] = status
            low, high = self._voltage_limits[k]
            outside = high > 0 and not low <= self._voltage[k] <= high
            self._voltage_outside[k] = self._voltage_outside[k] + 1 if outside else 0
            if status or error & ALERT_BIT:
                findings.hardware.append((motor_id, status, error))
            if to_signed(watchdog, 8) == ct.BUS_WATCHDOG_TRIPPED:
                findings.watchdog.append(motor_id)
            elif active and not status and (torque_enable != 1 or watchdog != armed):
                findings.reset.append((motor_id, torque_enable, to_signed(watchdog, 8)))
            elif not active and torque_enable == 1:
                findings.torque_on.append(motor_id)
            elif active and self._goal_sent is not None:
                self._take_goal(k, to_signed(goal, 16), findings)
        return findings

    def _take_goal(self, k: int, held: int, findings: _ReplyFindings) -> None:
        """Motor ``k`` (active, set up) holds Goal Current ``held``: a sync write has no reply, so this read is
        where a goal the motor never took shows (a packet corrupted on the line, a second master writing)."""
        sent = int(self._goal_sent[k])
        self._goal_checks[k] += 1
        if held == sent:
            self._goal_misses[k] = 0
            return
        self._goal_misses[k] += 1
        self._lost_goal_writes[k] += 1
        if self._goal_misses[k] >= self._config.max_consecutive_errors:
            findings.goal_lost.append((self._ids[k], held, sent))

    def _log_hardware_errors(self, hardware_errors: list[tuple[int, int, int]], previous_status) -> None:
        for motor_id, status, error in hardware_errors:
            if status != previous_status[self._ids.index(motor_id)]:  # once, not at every read
                log.warning("motors: motor %d reports a hardware error: %s; it stays until the motor is "
                            "rebooted", motor_id, describe_hardware_error(status))

    def _trip_on_hardware_error(self, hardware_errors: list[tuple[int, int, int]], after_reboot: bool) -> None:
        if not hardware_errors:
            return
        motor_id, status, error = hardware_errors[0]
        what = f"hardware error: {describe_hardware_error(status)}" + \
            ("" if status else f" ({describe_packet_error(error)})")
        advice = (", again right after the reboot: its cause is still there (let the motor cool, take off "
                  "the load, check the supply), then reboot it again" if after_reboot  # not the reboot just done
                  else "; torque is cut until the motor is rebooted: fix the cause, then `dnctl reset-fault` "
                       "(the daemon reboots it), or with no daemon running `dnctl motors reboot --port "
                       f"{self._config.port} --ids {motor_id}`")
        self._trip(motor_id, what + advice, needs_reboot=True)

    def _trip_on_voltage(self, hardware: bool) -> None:
        # The factory Shutdown mask leaves the motor's own input-voltage error out (a supply out of range
        # does not cut its torque), so dnctl checks the voltage it reads against the motor's limits.
        # Consecutive reads: one sample of a dip under a current peak is not a failing supply. Only with
        # torque on: with it off there is nothing to stop, and `dnctl motors read` must go on showing it.
        if not hardware or self.lifecycle is not Lifecycle.ACTIVE:
            return
        sagging = [k for k in range(len(self._ids)) if self._voltage_outside[k] >= self._config.max_consecutive_errors]
        if sagging:
            k = sagging[0]
            low, high = self._voltage_limits[k]
            self._trip(self._ids[k], f"input voltage {self._voltage[k]:.1f} V outside the motor's limits "
                                     f"{low:.1f}-{high:.1f} V (Min/Max Voltage Limit) in "
                                     f"{int(self._voltage_outside[k])} consecutive reads: check the supply")

    def _trip_on_silence(self, limit: int) -> None:
        """A fault once a motor has missed ``limit`` reads in a row."""
        over = [i for k, i in enumerate(self._ids) if self._consecutive[k] >= limit]
        if over:
            k = self._ids.index(over[0])
            others = f"; also failing: {', '.join(map(str, over[1:]))}" if len(over) > 1 else ""
            self._trip(over[0], f"no valid reply in {int(self._consecutive[k])} consecutive reads "
                                f"(last: {self._last_error[k]}){others}")

    def _initial_read(self, hardware: bool = True, after_reboot: bool = False) -> None:
        """Sync reads until every motor has answered (up to the tolerance); then a silent one is a fault.
        ``hardware``, ``after_reboot``: as for _check_errors."""
        for _ in range(self._config.max_consecutive_errors):
            replies = self._sync_read()
            self._check_errors(replies, tolerate=True, hardware=hardware, after_reboot=after_reboot)
            if not self._stale.any():
                return
        self._check_errors(replies, tolerate=False, hardware=hardware, after_reboot=after_reboot)

    # -- faults
    def _trip(self, motor_id: Optional[int], reason: str, needs_reboot: bool = False) -> None:
        """Torque off everywhere (attempted), remember the fault, raise it. ``motor_id`` None: the bus itself
        failed (DeviceConnectionError) rather than one motor (MotorFault)."""
        with self._lock:
            failed = self._torque_off_all()
        if failed:
            reason += f"; torque off NOT confirmed by motor(s) {', '.join(map(str, failed))}"
        if motor_id is None:
            fault: DeviceError = DeviceConnectionError(f"motor bus {self._config.port}: {reason}")
        else:
            fault = MotorFault(motor_id, reason)
        self._fault = fault
        self._fault_needs_reboot = needs_reboot
        log.error("motors: %s", fault)
        raise fault

    def _torque_off_all(self) -> list[int]:
        """Goal 0 and torque off on every motor: one broadcast write (reaches all at once), then a confirmed
        write per motor (up to ATTEMPTS tries). Returns the ids that did not confirm. A serial error is
        logged, never raised, and the remaining writes are still tried.

        The Bus Watchdog is left as it is: a motor that missed the torque off may still hold torque, and its
        watchdog (tripped or armed) is then the only thing that stops it. ``_activate`` clears it."""
        if self._port is None:
            return list(self._ids)
        port = self._port
        port.is_using = False
        if self._writer is not None:
            _attempt(port, "Goal Current 0", lambda: self._send_currents(np.zeros(len(self._ids), dtype=np.int64)))
        return torque_off_confirmed(self._packet, port, self._ids)

    @contextlib.contextmanager
    def _port_errors(self, what: str):
        """pyserial raises OSError (SerialException is one) from inside SDK calls once the U2D2 is gone:
        make it this bus's fault like any other: torque off attempted, the fault remembered,
        DeviceConnectionError raised."""
        try:
            yield
        except DeviceError:
            raise  # already ours (DeviceConnectionError and DeviceTimeoutError are OSErrors too)
        except OSError as error:
            if self._port is not None:
                self._port.is_using = False  # the SDK leaves it set when the port raises mid-packet
            self._trip(None, f"serial port error during {what}: {error} (U2D2 unplugged, or its cable?)")

    # -- single-item access (setup, diagnostics)
    def _identify(self, motor_id: int) -> MotorInfo:
        result = None
        for _ in range(PING_ATTEMPTS):
            model_number, result, _ = self._packet.ping(self._port, motor_id)
            if result == COMM_SUCCESS:
                break
        else:
            raise DeviceConnectionError(
                f"motor {motor_id} does not answer a ping on {self._config.port} at {self._config.baudrate} baud "
                f"({describe_result(result)}): check its power, ID and baud rate (`dnctl motors scan --port "
                f"{self._config.port} --baud all`)")
        model = ct.MODEL_NUMBERS.get(model_number)
        if model is None:
            raise DeviceConnectionError(f"motor {motor_id} has model number {model_number}, not an XM430 "
                                        f"({', '.join(f'{n} {m}' for n, m in ct.MODEL_NUMBERS.items())})")
        # Before the first read: at Status Return Level 0 (left in RAM by another tool) a motor answers pings only.
        self._reply_to_everything(motor_id)
        return MotorInfo(motor_id, model_number, model, self._read_item(motor_id, ct.FIRMWARE_VERSION))

    def _configure(self, motor_id: int) -> bool:
        """Set ``motor_id`` up for dnctl (the module docstring's connect()); returns its direction (Drive Mode
        bit 0: True, reversed) as it now holds it."""
        self._write_item(motor_id, ct.TORQUE_ENABLE, 0)
        self._ensure_item(motor_id, ct.OPERATING_MODE, ct.OPERATING_MODE_CURRENT)
        k = self._ids.index(motor_id)
        drive_mode = self._drive_mode(k, self._read_item(motor_id, ct.DRIVE_MODE))
        self._ensure_item(motor_id, ct.DRIVE_MODE, drive_mode)  # read back: the motor now holds drive_mode
        self._ensure_item(motor_id, ct.RETURN_DELAY_TIME, 0)
        self._ensure_item(motor_id, ct.CURRENT_LIMIT, int(self._torque_model.current_limit[k]))
        self._voltage_limits[k] = voltage_to_volts([self._read_item(motor_id, ct.MIN_VOLTAGE_LIMIT),
                                                    self._read_item(motor_id, ct.MAX_VOLTAGE_LIMIT)])
        self._temperature_limit[k] = temperature_to_celsius(self._read_item(motor_id, ct.TEMPERATURE_LIMIT))
        self._homing_offset[k] = self._read_item(motor_id, ct.HOMING_OFFSET)
        shutdown = self._read_item(motor_id, ct.SHUTDOWN)
        if (shutdown & ct.SHUTDOWN.default) != ct.SHUTDOWN.default:  # someone cleared a bit that cuts torque
            self._ensure_item(motor_id, ct.SHUTDOWN, shutdown | ct.SHUTDOWN.default)
        addresses = self._layout.indirect_addresses()
        wanted = b"".join(a.to_bytes(2, "little") for a in addresses)
        data, result, error = self._packet.readTxRx(self._port, motor_id, ct.INDIRECT_ADDRESS_1, len(wanted))
        self._check(motor_id, "Indirect Address", result, error)
        if bytes(data) != wanted:
            result, error = self._packet.writeTxRx(self._port, motor_id, ct.INDIRECT_ADDRESS_1, len(wanted),
                                                   list(wanted))
            self._check(motor_id, "Indirect Address", result, error)
            self._settings_changed.append(f"motor {motor_id} Indirect Address 1..{len(addresses)}: mapped to "
                                          "the state dnctl reads in one sync read")
        self._write_item(motor_id, ct.BUS_WATCHDOG, 0)
        return bool(drive_mode & ct.DRIVE_MODE_REVERSE)

    def _drive_mode(self, k: int, now: int) -> int:
        """The Drive Mode motor ``k`` is set to from ``now``: Torque On by Goal Update off (only activate() may
        turn torque on, not a goal write), the direction bit as ``motors.reverse`` says (else as it is)."""
        mode = now & ~ct.DRIVE_MODE_TORQUE_ON_BY_GOAL
        if not self._config.reverse:
            return mode
        wanted = per_actuator(self._config.reverse, len(self._ids), 0.0, "reverse")[k]
        return (mode | ct.DRIVE_MODE_REVERSE) if wanted else (mode & ~ct.DRIVE_MODE_REVERSE)

    def _reply_to_everything(self, motor_id: int) -> None:
        """Status Return Level 2, so that every write is confirmed. Sent without waiting for a reply (at level
        0 or 1 a motor sends none), then one reply is awaited and dropped: the one a motor already at level
        2 sends would otherwise arrive during the next transaction and be taken for its answer (every read
        after it one reply behind). A read then checks the level."""
        port = self._port
        self._packet.write1ByteTxOnly(port, motor_id, ct.STATUS_RETURN_LEVEL.address, 2)
        port.setPacketTimeout(STATUS_PACKET_BYTES)
        self._packet.rxPacket(port, False)  # the reply, or a timeout: either way the line is quiet after it
        port.is_using = False
        level = self._read_item(motor_id, ct.STATUS_RETURN_LEVEL)
        if level != 2:
            raise DeviceConnectionError(f"motor {motor_id}: Status Return Level stays {level} after writing 2")

    def _check(self, motor_id: int, what: str, result: int, error: int) -> None:
        if result != COMM_SUCCESS:
            raise DeviceConnectionError(f"motor {motor_id}: {what}: {describe_result(result)}")
        if error & ~ALERT_BIT:
            raise DeviceError(f"motor {motor_id}: {what}: {describe_packet_error(error)}")

    def _read_item(self, motor_id: int, item: ct.Item) -> int:
        readers = {1: self._packet.read1ByteTxRx, 2: self._packet.read2ByteTxRx, 4: self._packet.read4ByteTxRx}
        for _ in range(ATTEMPTS):
            value, result, error = readers[item.size](self._port, motor_id, item.address)
            if result == COMM_SUCCESS:
                break
        self._check(motor_id, f"read {item.name}", result, error)
        return to_signed(value, 8 * item.size) if item.signed else int(value)

    def _write_item(self, motor_id: int, item: ct.Item, value: int) -> None:
        writers = {1: self._packet.write1ByteTxRx, 2: self._packet.write2ByteTxRx, 4: self._packet.write4ByteTxRx}
        encoded = to_unsigned(value, 8 * item.size, item.signed)
        for _ in range(ATTEMPTS):
            result, error = writers[item.size](self._port, motor_id, item.address, encoded)
            if result == COMM_SUCCESS:
                break
        self._check(motor_id, f"write {item.name} = {value}", result, error)

    def _ensure_item(self, motor_id: int, item: ct.Item, value: int) -> None:
        """``item`` = ``value``, written only where it differs, and read back: a confirmed write that did not
        take (another tool writing meanwhile, a firmware that clamps the value) is a DeviceConnectionError."""
        old = self._read_item(motor_id, item)
        if old != value:
            self._write_item(motor_id, item, value)
            now = self._read_item(motor_id, item)
            if now != value:
                raise DeviceConnectionError(f"motor {motor_id}: {item.name} reads {now} after writing {value} "
                                            f"(it was {old}): the setting did not take; check the motor with "
                                            "Dynamixel Wizard")
            change = f"motor {motor_id} {item.name} {old} -> {value}"
            self._settings_changed.append(change)
            log.info("motors: set %s%s", change, " (EEPROM)" if item.eeprom else "")

    # -- commands
    def _clear_latched_faults(self) -> None:
        """REBOOT exactly the motors whose Hardware Error Status is non-zero (``reboot``, which ends with a
        hardware-checked read): a MotorFault names a motor whose error persists. No error, no reboot."""
        with self._lock, self._port_errors("clearing hardware errors"):
            self._initial_read(hardware=False)  # a fresh Hardware Error Status of every motor
            latched = [motor_id for motor_id, status in zip(self._ids, self._hardware_status) if status]
            if latched:
                log.warning("motors: rebooting motor(s) %s to clear their hardware error", latched)
                self.reboot(latched)

    def homing_offset(self, motor_id: int) -> int:
        """The motor's Homing Offset (20), in position counts: Present Position = encoder position + it."""
        with self._lock, self._port_errors("read Homing Offset"):
            value = self._read_item(motor_id, ct.HOMING_OFFSET)
            self._homing_offset[self._ids.index(motor_id)] = value
            return value

    def set_homing_offset(self, motor_id: int, counts: int) -> None:
        """Write Homing Offset (EEPROM: only while PASSIVE, torque off)."""
        self._require(Lifecycle.PASSIVE, action="write Homing Offset")
        if motor_id not in self._ids:
            raise ValueError(f"motor {motor_id} is not on this bus ({list(self._ids)})")
        with self._lock, self._port_errors("write Homing Offset"):
            self._write_item(motor_id, ct.HOMING_OFFSET, int(counts))  # a confirmed write (Status Return Level 2)
            self._homing_offset[self._ids.index(motor_id)] = int(counts)

    def reboot(self, ids: Optional[Sequence[int]] = None) -> None:
        """REBOOT the given motors (default: all), wait until they answer, set them up again and clear the
        fault. Clears latched hardware errors (after fixing their cause). Only while PASSIVE: torque is off."""
        self._require(Lifecycle.PASSIVE, action="reboot motors")
        targets = tuple(self._ids if ids is None else ids)
        unknown = set(targets) - set(self._ids)
        if unknown:
            raise ValueError(f"ids {sorted(unknown)} are not on this bus ({list(self._ids)})")
        with self._lock, self._port_errors("reboot"):
            directions = {}  # of the rebooted motors, as set up again
            for motor_id in targets:
                result, error = self._packet.reboot(self._port, motor_id)
                self._check(motor_id, "reboot", result, error & ~ALERT_BIT)
            for motor_id in targets:
                deadline = time.monotonic() + REBOOT_WAIT_S
                while True:
                    _, result, _ = self._packet.ping(self._port, motor_id)
                    if result == COMM_SUCCESS:
                        break
                    if time.monotonic() > deadline:
                        raise DeviceConnectionError(f"motor {motor_id} did not come back within "
                                                    f"{REBOOT_WAIT_S} s of a reboot")
                    time.sleep(0.02)
                directions[motor_id] = self._configure(motor_id)
            if self._reverse is not None:
                self._reverse = tuple(directions.get(i, known) for i, known in zip(self._ids, self._reverse))
            self._fault = None
            self._fault_needs_reboot = False
            self._consecutive[:] = 0
            self._initial_read(after_reboot=True)
            self._pose_warnings = self._power_on_warnings()  # a reboot likely restarts the count within a turn


def torque_off_confirmed(packet, port, ids: Sequence[int]) -> list[int]:
    """Torque off: one broadcast write of Torque Enable = 0 (every motor on the bus at once, known or not),
    then a confirmed write to each of ``ids``, up to ATTEMPTS tries each (one lost status packet is no
    failure). packet, port: the SDK's PacketHandler (protocol 2.0) and open PortHandler. Returns the ids that
    did not confirm. A serial error (OSError) is logged, not raised: every motor is still tried, and one the
    port raised for counts as not confirmed. The bus's torque-off and the service's stop hook
    (diagnostics.torque_off) share it."""
    _attempt(port, "broadcast torque off",
             lambda: packet.write1ByteTxOnly(port, 0xFE, ct.TORQUE_ENABLE.address, 0))
    failed = []
    for motor_id in ids:
        for _ in range(ATTEMPTS):
            reply = _attempt(port, f"torque off of motor {motor_id}",
                             lambda: packet.write1ByteTxRx(port, motor_id, ct.TORQUE_ENABLE.address, 0))
            if reply is None:  # the port itself failed: retrying at once will not help; on to the next
                failed.append(motor_id)
                break
            result, error = reply
            # A status error other than the alert bit (a motor with a hardware error still obeys) means the
            # write was refused: not confirmed, try again.
            if result == COMM_SUCCESS and not error & ~ALERT_BIT:
                break
        else:
            failed.append(motor_id)
    return failed


def _attempt(port, what: str, transaction):
    """Run one SDK transaction of a torque off; a serial error (OSError) is logged and gives None, so the
    caller goes on to the other motors."""
    try:
        return transaction()
    except OSError as error:
        port.is_using = False  # the SDK leaves it set when the port raises mid-packet
        log.warning("motors: %s: serial port error: %s", what, error)
        return None
