"""The devices' warnings (Device.warnings) watched once a second on the control thread: each change is
logged (the daemon's journal) and published as a `health` event, so a lab sees a hot motor or a camera
losing frames without asking `status`."""
from __future__ import annotations

import logging
from typing import Callable, Sequence

from daemon.records import Event, HealthChanged

log = logging.getLogger("dnctl.health")


class HealthWatch:
    """devices: the Devices whose warnings are watched; every: cycles between checks; emit: publishes an
    Event (the loop's event sinks). ``check(index)`` is called every cycle and costs nothing between checks."""

    def __init__(self, devices: Sequence, every: int, emit: Callable[[Event], None]):
        self._devices = tuple(devices)
        self._every = max(1, int(every))
        self._emit = emit
        self._current: tuple[str, ...] = ()
        self._failed = False

    @property
    def current(self) -> tuple[str, ...]:
        """The warnings of the last check (any thread)."""
        return self._current

    def check(self, index: int) -> None:
        if index % self._every:
            return
        try:
            now = tuple(warning for device in self._devices for warning in device.warnings())
        except Exception:  # a backend's bug here must not stop the loop that keeps the motors safe
            if not self._failed:
                log.exception("reading the devices' warnings failed; they are not watched until it works")
            self._failed = True
            return
        self._failed = False
        if now == self._current:
            return
        for warning in now:
            if warning not in self._current:
                log.warning("%s", warning)
        for warning in self._current:
            if warning not in now:
                log.info("no longer: %s", warning)
        self._current = now
        self._emit(HealthChanged(warnings=list(now)))
