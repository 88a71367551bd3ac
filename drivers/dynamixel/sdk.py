"""The one place dynamixel_sdk is imported (lazily), and the port handler dnctl uses instead of the SDK's.

``MatchedPortHandler`` subclasses the SDK's PortHandler and changes, for its own instances only:
- the packet timeout: the SDK computes ``tx_time * bytes + 2 * LATENCY_TIMER + 2`` ms from the module
  constant LATENCY_TIMER = 16 (for a stock FTDI latency timer), so a silent motor stalls a read for ~34 ms,
  longer than a 30 Hz cycle. Here the latency term comes from the instance's ``latency_timer_ms`` (1 when
  the OS latency timer is set to 1 ms, see ``usb_latency_timer_ms``). The SDK module constant is left
  untouched: other code in the process that uses the stock PortHandler keeps the stock behaviour.
- the clock: monotonic instead of wall time (an NTP step cannot stretch or cut a timeout).
- waiting: the SDK's receive loop still polls readPort() until its packet timeout, but an empty poll first
  waits in select() for up to POLL_WAIT_S (0.5 ms), returning as soon as a byte arrives: a pending read
  wakes about every 0.5 ms instead of spinning a core without pause.
- exclusive open: a second process (``dnctl motors read`` while the daemon runs) gets a clear "port busy"
  instead of interleaving packets with the daemon.
- errors: every failure of the port is an OSError (pyserial's SerialException), also the flush at the start of
  each transaction, which pyserial lets out as termios.error once the U2D2 is unplugged.
- baud rates: every rate of the XM430's Baud Rate item opens, also 4.5 Mbaud, which the SDK's setBaudRate
  refuses (its list stops at 4 Mbaud); pyserial sets such a rate as a custom speed (Linux termios2), which
  the U2D2's FTDI chip takes.
"""
from __future__ import annotations

import functools
import os
import select
import termios
import time
from pathlib import Path
from typing import Optional

from drivers.config import XM430_RATES
from drivers.errors import MissingExtraError

EXTRA = "dynamixel"
POLL_WAIT_S = 0.0005  # longest single wait for the first byte; the packet timeout still bounds the total


def import_sdk():
    """dynamixel_sdk, or MissingExtraError naming the pip extra."""
    try:
        import dynamixel_sdk
    except ImportError as error:
        raise MissingExtraError(getattr(error, "name", None) or "dynamixel_sdk", EXTRA) from error
    return dynamixel_sdk


@functools.lru_cache(maxsize=None)
def _port_handler_class(sdk):
    import serial

    class MatchedPortHandler(sdk.PortHandler):
        """A PortHandler whose packet timeout uses ``latency_timer_ms`` instead of the module's 16."""

        def __init__(self, port_name: str, latency_timer_ms: float, exclusive: bool = True):
            super().__init__(port_name)
            self.latency_timer_ms = float(latency_timer_ms)
            self.exclusive = exclusive

        def setPacketTimeout(self, packet_length):  # noqa: N802 (SDK naming)
            self.packet_start_time = self.getCurrentTime()
            self.packet_timeout = self.tx_time_per_byte * packet_length + 2.0 * self.latency_timer_ms + 2.0

        def getCurrentTime(self):  # noqa: N802
            return time.monotonic() * 1000.0

        def getCFlagBaud(self, baudrate):  # noqa: N802
            return baudrate if baudrate in XM430_RATES else super().getCFlagBaud(baudrate)

        def readPort(self, length):  # noqa: N802
            if not self.ser.in_waiting:
                select.select([self.ser.fileno()], [], [], POLL_WAIT_S)
            return self.ser.read(length)

        def clearPort(self):  # noqa: N802
            self._flush_input()

        def _flush_input(self):
            # pyserial flushes with termios.tcflush, which raises termios.error (not an OSError) on the hung-up
            # tty an unplugged U2D2 leaves; as SerialException it is a port error like a failed read or write.
            try:
                self.ser.reset_input_buffer()
            except termios.error as error:
                raise serial.SerialException(f"flushing the port failed: {error}") from error

        def setupPort(self, cflag_baud):  # noqa: N802
            if self.is_open:
                self.closePort()
            self.ser = serial.Serial(port=self.port_name, baudrate=self.baudrate, bytesize=serial.EIGHTBITS,
                                     timeout=0, exclusive=self.exclusive)
            self.is_open = True
            self._flush_input()
            self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
            return True

    return MatchedPortHandler


def make_port_handler(sdk, port_name: str, latency_timer_ms: float, exclusive: bool = True):
    """A MatchedPortHandler (see the module docstring) for ``port_name``. Opens nothing."""
    return _port_handler_class(sdk)(port_name, latency_timer_ms, exclusive)


def usb_latency_timer_ms(port: str) -> Optional[int]:
    """The OS latency timer of a USB serial port (FTDI: /sys/bus/usb-serial/devices/ttyUSBn/latency_timer),
    following symlinks such as /dev/serial/by-id/...; None where the port has none (pty, CDC-ACM)."""
    try:
        name = Path(os.path.realpath(port)).name
        return int(Path(f"/sys/bus/usb-serial/devices/{name}/latency_timer").read_text().strip())
    except (OSError, ValueError):
        return None


def latency_warning(port: str, timer_ms: float) -> str:
    """The warning for an FTDI latency timer above 1 ms on ``port`` (`status`, `dnctl check`), with its fix."""
    return (f"the USB latency timer of {port} is {timer_ms:g} ms, not 1 ms: every lost reply stalls a read "
            f"longer. Fix: {latency_fix(port)}")


def latency_fix(port: str) -> str:
    """The exact commands that set the latency timer of ``port`` to 1 ms, now and permanently."""
    name = Path(os.path.realpath(port)).name
    return (f"echo 1 | sudo tee /sys/bus/usb-serial/devices/{name}/latency_timer  (now), and permanently: "
            f"sudo cp {UDEV_RULE_SOURCE} /etc/udev/rules.d/ && sudo udevadm control --reload "
            f"&& sudo udevadm trigger  (see docs/hardware.md)")


# The rule in this installation (e.g. /opt/dnctl/systemd/...): the fix is run from anywhere (the journal's
# reader is not in the source tree).
UDEV_RULE_SOURCE = Path(__file__).resolve().parents[2] / "systemd" / "99-dnctl-ftdi.rules"
