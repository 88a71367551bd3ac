"""Injected time. Every device timestamp and every loop deadline comes from one Clock.

RealClock follows CLOCK_MONOTONIC and really sleeps. LockstepClock is virtual time: sleep_until() jumps
to the deadline at once, so a simulated world (which advances to ``clock.now()`` when read) runs as fast
as the machine allows and identically on every run.
"""
from __future__ import annotations

import abc
import threading
import time


class Clock(abc.ABC):
    @abc.abstractmethod
    def now(self) -> float:
        """Seconds, monotonic."""

    @abc.abstractmethod
    def sleep_until(self, deadline: float) -> None:
        """Return at (not before) ``deadline``; at once if it has passed."""

    @property
    @abc.abstractmethod
    def is_virtual(self) -> bool: ...

    @property
    def name(self) -> str:
        """"lockstep" or "realtime", as `sim.clock` names them (status, recordings' metadata, the log)."""
        return "lockstep" if self.is_virtual else "realtime"


class RealClock(Clock):
    # Sleep to within this margin of the deadline, then spin: time.sleep overshoots by up to ~0.1 ms.
    SPIN_S = 0.0002

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, deadline: float) -> None:
        remaining = deadline - time.monotonic()
        if remaining > self.SPIN_S:
            time.sleep(remaining - self.SPIN_S)
        while time.monotonic() < deadline:
            pass

    @property
    def is_virtual(self) -> bool:
        return False


class LockstepClock(Clock):
    """Virtual time starting at ``start``. Thread-safe; time never goes backwards."""

    def __init__(self, start: float = 0.0):
        self._now = float(start)
        self._lock = threading.Lock()

    def now(self) -> float:
        return self._now

    def sleep_until(self, deadline: float) -> None:
        with self._lock:
            if deadline > self._now:
                self._now = float(deadline)

    def advance(self, seconds: float) -> None:
        with self._lock:
            self._now += max(0.0, float(seconds))

    @property
    def is_virtual(self) -> bool:
        return True
