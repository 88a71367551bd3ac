"""Time spent in Python's cyclic garbage collector, for the loop's overrun report.

A collection runs on whichever thread allocates when a generation fills and holds the GIL throughout, so
one on any thread stalls the control thread; its time shows as the control thread's own CPU time (when it
ran the collection) or as time off the CPU (another thread ran it). ``CollectorTimer`` sums every
collection's duration, process-wide, through ``gc.callbacks``; the loop reads ``totals()`` at a cycle's start
and at an overrun, and the difference is what the collector took in that cycle. A callback costs about
1 us per collection, and collections are rare after ``gc.freeze`` (daemon.hygiene).
"""
from __future__ import annotations

import gc
import time


class CollectorTimer:
    """Sums the garbage collector's time while installed (``install``/``remove``, or as a context)."""

    def __init__(self) -> None:
        self._seconds = 0.0
        self._collections = 0
        self._started = 0.0

    def totals(self) -> tuple[float, int]:
        """(seconds spent collecting, completed collections) since ``install``."""
        return self._seconds, self._collections

    def install(self) -> None:
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)

    def remove(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def __enter__(self) -> "CollectorTimer":
        self.install()
        return self

    def __exit__(self, *exc_info) -> None:
        self.remove()

    def _callback(self, phase: str, info: dict) -> None:
        # Collections cannot nest or overlap (the GIL is held), so one start time is enough.
        if phase == "start":
            self._started = time.perf_counter()
        else:
            self._seconds += time.perf_counter() - self._started
            self._collections += 1
