"""Dynamixel Protocol 2.0 packets, written from the ROBOTIS e-manual independently of dynamixel_sdk.

Packet: FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAMS... | CRC_L CRC_H, where LEN counts INST through
CRC after byte stuffing, and the CRC-16 (polynomial 0x8005, initial 0, not reflected) covers everything
before it, stuffed. Stuffing: wherever FF FF FD appears from the instruction on, an extra FD follows.
Status packets use INST 0x55 and put the error byte first among the parameters.

The emulator speaks through this module; the backend speaks through the real SDK, so a test that passes
is two implementations agreeing on the wire.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE

INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_REBOOT = 0x08
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83

ERR_RESULT_FAIL = 1
ERR_INSTRUCTION = 2
ERR_CRC = 3
ERR_DATA_RANGE = 4
ERR_DATA_LENGTH = 5
ERR_DATA_LIMIT = 6
ERR_ACCESS = 7
ERR_ALERT = 0x80


def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes) -> int:
    """CRC-16/BUYPASS (poly 0x8005, init 0): the Protocol 2.0 checksum."""
    crc = 0
    for byte in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]) & 0xFFFF
    return crc


def stuff(head: bytes, body: bytes) -> bytes:
    """``body`` (INST + params) stuffed: FD after each FF FF FD, looking back into ``head`` (as the SDK)."""
    out = bytearray()
    window = bytearray(head[-2:])
    for byte in body:
        out.append(byte)
        if byte == 0xFD and window[-2:] == b"\xff\xff":
            out.append(0xFD)
            window = bytearray(b"\xfd\xfd")
        else:
            window = (window + bytes([byte]))[-2:]
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Inverse of ``stuff`` over INST + params (FF FF FD FD -> FF FF FD)."""
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if body[i] == 0xFD and i + 1 < len(body) and body[i + 1] == 0xFD and out[-3:-1] == b"\xff\xff":
            i += 1  # skip the stuffing byte
        i += 1
    return bytes(out)


def encode(packet_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete, stuffed packet with its CRC."""
    head = HEADER + bytes([packet_id])
    body = stuff(head + b"\x00\x00", bytes([instruction]) + bytes(params))
    length = len(body) + 2
    frame = head + bytes([length & 0xFF, length >> 8]) + body
    crc = crc16(frame)
    return frame + bytes([crc & 0xFF, crc >> 8])


def status(packet_id: int, error: int, params: bytes = b"") -> bytes:
    """A status packet (INST 0x55) answering an instruction."""
    return encode(packet_id, INST_STATUS, bytes([error]) + bytes(params))


@dataclass(frozen=True)
class Packet:
    """A decoded instruction packet. ``crc_ok`` False: the packet arrived but its checksum is wrong."""

    packet_id: int
    instruction: int
    params: bytes
    crc_ok: bool = True


class PacketReader:
    """Incremental parser: ``feed(bytes)`` then ``next()`` until it returns None.

    Bytes before a header are dropped (line noise); a packet whose declared length exceeds ``max_length``
    is skipped by one byte and the search resumes.
    """

    def __init__(self, max_length: int = 1024):
        self._buffer = bytearray()
        self._max_length = max_length

    def feed(self, data: bytes) -> None:
        self._buffer.extend(data)

    def next(self) -> Optional[Packet]:
        while True:
            start = self._buffer.find(HEADER)
            if start < 0:
                # keep a possible partial header at the end
                del self._buffer[:max(0, len(self._buffer) - 3)]
                return None
            del self._buffer[:start]
            if len(self._buffer) < 7:
                return None
            length = self._buffer[5] | (self._buffer[6] << 8)
            if length < 3 or length > self._max_length:
                del self._buffer[0]
                continue
            total = 7 + length
            if len(self._buffer) < total:
                return None
            frame = bytes(self._buffer[:total])
            del self._buffer[:total]
            crc = frame[-2] | (frame[-1] << 8)
            body = unstuff(frame[7:-2])
            return Packet(frame[4], body[0], body[1:], crc_ok=crc16(frame[:-2]) == crc)
