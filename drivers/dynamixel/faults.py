"""Readable names for what an XM430 and the SDK report: Hardware Error Status bits, status-packet error
numbers and the SDK's communication results.
"""
from __future__ import annotations

import enum

# SDK communication results (dynamixel_sdk.robotis_def), repeated here so naming them needs no SDK.
COMM_SUCCESS = 0
COMM_RESULTS: dict[int, str] = {
    0: "success",
    -1000: "port busy (another caller is using the port)",
    -1001: "failed to transmit the instruction packet",
    -1002: "failed to receive a status packet",
    -2000: "incorrect instruction packet",
    -3000: "still receiving a status packet",
    -3001: "timeout: no status packet",
    -3002: "corrupt status packet (bad CRC or truncated)",
    -9000: "not available in this protocol",
}

ALERT_BIT = 0x80  # status packet error byte: the device has a hardware error (see Hardware Error Status)
PACKET_ERRORS: dict[int, str] = {
    1: "result fail (the instruction could not be processed)",
    2: "instruction error (undefined instruction, or Action without Reg Write)",
    3: "CRC error (the instruction packet was corrupted)",
    4: "data range error (value out of range; also a goal write after a Bus Watchdog trip)",
    5: "data length error",
    6: "data limit error (value exceeds a limit, e.g. Goal Current beyond Current Limit)",
    7: "access error (read-only item, or an EEPROM item written while torque is on)",
}


class HardwareError(enum.IntFlag):
    """Hardware Error Status (address 70). Any of these, if set in Shutdown (63), cuts torque until REBOOT."""

    INPUT_VOLTAGE = 0x01
    OVERHEATING = 0x04
    MOTOR_ENCODER = 0x08
    ELECTRICAL_SHOCK = 0x10
    OVERLOAD = 0x20


HARDWARE_ERROR_TEXT: dict[HardwareError, str] = {
    HardwareError.INPUT_VOLTAGE: "input voltage out of the configured range (check the supply)",
    HardwareError.OVERHEATING: "overheating (internal temperature above Temperature Limit)",
    HardwareError.MOTOR_ENCODER: "motor encoder malfunction",
    HardwareError.ELECTRICAL_SHOCK: "electrical shock or insufficient power (check the supply and wiring)",
    HardwareError.OVERLOAD: "overload (a large load held continuously)",
}


def describe_hardware_error(status: int) -> str:
    """'overload (...); overheating (...)' for the set bits; unknown bits are named by value."""
    parts = [text for bit, text in HARDWARE_ERROR_TEXT.items() if status & bit]
    unknown = int(status) & ~sum(HARDWARE_ERROR_TEXT)
    if unknown:
        parts.append(f"unknown bits 0x{unknown:02x}")
    return "; ".join(parts) if parts else "no error"


def describe_result(result: int) -> str:
    return COMM_RESULTS.get(int(result), f"unknown result {result}")


def describe_packet_error(error: int) -> str:
    """The error byte of a status packet: the alert bit and the error number."""
    parts = []
    number = int(error) & ~ALERT_BIT
    if number:
        parts.append(PACKET_ERRORS.get(number, f"error number {number}"))
    if error & ALERT_BIT:
        parts.append("hardware alert (see Hardware Error Status)")
    return "; ".join(parts) if parts else "no error"
