"""systemd's notify protocol (Type=notify) and the watchdog, without libsystemd.

A notification is one datagram ("READY=1", "WATCHDOG=1", "STOPPING=1", "STATUS=...") to the AF_UNIX
socket named by $NOTIFY_SOCKET ("@" at the start means the abstract namespace). With $WATCHDOG_USEC set
(WatchdogSec= in the unit) the Watchdog thread sends WATCHDOG=1 every quarter period, but only while
``healthy()`` says the control loop finished a cycle recently (or is in a bounded reset_fault: see
``Heartbeat.excuse``): a stalled loop stops the pings and systemd restarts the service. Without
$NOTIFY_SOCKET everything here is a no-op.
"""
from __future__ import annotations

import logging
import os
import socket
import threading
from typing import Callable, Optional

log = logging.getLogger("dnctl.notify")


class Notifier:
    def __init__(self, address: Optional[str]):
        self._address = None
        if address:
            self._address = "\0" + address[1:] if address.startswith("@") else address
        self._socket: Optional[socket.socket] = None

    @classmethod
    def from_environment(cls) -> "Notifier":
        return cls(os.environ.get("NOTIFY_SOCKET"))

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def notify(self, message: str) -> bool:
        """Send one notification; False (and a log line) if it could not be delivered."""
        if self._address is None:
            return False
        try:
            if self._socket is None:
                self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._socket.sendto(message.encode(), self._address)
            return True
        except OSError as error:
            log.warning("systemd notification %r failed: %s", message, error)
            return False

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None


def watchdog_interval() -> Optional[float]:
    """A quarter of $WATCHDOG_USEC in seconds (None when the watchdog is off or meant for another process).
    Not systemd's suggested half: a ping withheld for a short stall (watchdog_stall_s) would then leave a gap
    of a whole WatchdogSec, and systemd would kill a daemon that was about to recover."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid.isdigit() and int(pid) != os.getpid()):
        return None
    try:
        value = int(usec)
    except ValueError:
        log.warning("ignoring WATCHDOG_USEC=%r (not an integer)", usec)
        return None
    return value / 4e6 if value > 0 else None


class Watchdog:
    """Sends WATCHDOG=1 every ``interval`` seconds while ``healthy()`` is true, on its own thread.

    ``wait(seconds) -> bool`` is how the thread waits before each check: True means stop. The default is
    the stop event's wait, so ``stop()`` ends a wait at once. A test injects its own (one that advances a
    fake clock and returns True after so many checks) to see exactly which checks pinged and which were
    withheld, without real time; ``stop()`` then just joins the thread, which ends when ``wait`` says so."""

    def __init__(self, notifier: Notifier, interval: float, healthy: Callable[[], bool],
                 wait: Optional[Callable[[float], bool]] = None):
        self._notifier = notifier
        self._interval = interval
        self._healthy = healthy
        self._stop = threading.Event()
        self._wait = wait if wait is not None else self._stop.wait
        self._thread = threading.Thread(target=self._run, name="dnctl-watchdog", daemon=True)
        self.withheld = 0

    def start(self) -> "Watchdog":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        was_healthy = True
        while not self._wait(self._interval):
            healthy = self._healthy()
            if healthy:
                self._notifier.notify("WATCHDOG=1")
            else:
                self.withheld += 1
            if healthy != was_healthy:
                log.log(logging.INFO if healthy else logging.WARNING, "control loop %s",
                        "healthy again: WATCHDOG=1 resumed" if healthy else "stalled: withholding WATCHDOG=1")
                was_healthy = healthy
