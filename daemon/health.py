"""The devices' warnings (Device.warnings, and the loop's own about the joints) watched once a second on the
control thread: each change is logged (the daemon's journal) and published as a `health` event, so a lab
sees a hot motor or a camera losing frames without asking `status`."""
from __future__ import annotations

import logging
from typing import Callable, Iterable, Sequence

from daemon.loop_values import Event, HealthChanged

log = logging.getLogger("dnctl.health")


class HealthWatch:
    """sources: what is watched, each a callable giving its current warnings (a Device's ``warnings``);
    every: cycles between checks; emit: publishes an Event (the loop's event sinks). ``check(index)`` is
    called every cycle and costs nothing between checks."""

    def __init__(self, sources: Sequence[Callable[[], Iterable[str]]], every: int, emit: Callable[[Event], None]):
        self._sources = tuple(sources)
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
            now = tuple(warning for source in self._sources for warning in source())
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
