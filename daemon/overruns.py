"""Where an overrunning cycle's time went: the control loop's deadline-miss warning.

``OverrunReporter.cycle_started`` marks each cycle's start (this thread's rusage, the garbage collector's
totals); ``report`` is called when the cycle overran and logs its phases, its CPU time, this thread's page
faults and involuntary context switches since the mark, the collector's time in the cycle (any thread: a
collection holds the GIL) and the hypervisor's steal since the last report. At most one warning every
``interval_s``: a machine that stalls often must not also flood the journal from the control thread; the
slots missed meanwhile are counted into the next warning.
"""
from __future__ import annotations

import logging
import resource

from daemon.collector import CollectorTimer
from daemon.machine import steal_s
from daemon.loop_values import CycleTiming

log = logging.getLogger("dnctl.loop")  # the loop's warning: users filter and read it as the loop's

OVERRUN_LOG_INTERVAL_S = 10.0


def thread_usage() -> resource.struct_rusage:
    """The calling thread's page faults and context switches so far (Linux; about 1 us)."""
    return resource.getrusage(resource.RUSAGE_THREAD)


class OverrunReporter:
    """See the module docstring. ``open``/``close`` install and remove the collector timer (while the loop
    runs); every method runs on the control thread."""

    def __init__(self, interval_s: float = OVERRUN_LOG_INTERVAL_S):
        self._interval_s = float(interval_s)
        self._collector = CollectorTimer()
        self._usage = thread_usage()
        self._collected = (0.0, 0)
        self._steal = 0.0
        self._unreported = 0
        self._next_log = 0.0

    def open(self) -> None:
        self._collector.install()
        self._steal = steal_s()

    def close(self) -> None:
        self._collector.remove()

    def cycle_started(self) -> None:
        self._usage = thread_usage()
        self._collected = self._collector.totals()

    def report(self, timing: CycleTiming, whole: float, missed: int, overruns: int, now: float) -> None:
        """``missed`` slots were skipped after this cycle (``overruns`` in all). ``whole``: s from wake-up to
        after the sinks; ``now``: time.monotonic(), for the rate limit."""
        self._unreported += missed
        if now < self._next_log:
            return
        self._next_log = now + self._interval_s
        usage, started = thread_usage(), self._usage
        (collecting, collections), (collecting_before, collections_before) = (self._collector.totals(),
                                                                             self._collected)
        steal, steal_before = steal_s(), self._steal
        self._steal = steal
        log.warning("deadline missed: %d slot(s) skipped since the last report (%d in all); the cycle: read "
                    "%.1f, perception %.1f, plan %.1f, write %.1f, after the write %.1f ms; on the CPU %.1f of "
                    "the %.1f ms to the write (the rest: hypervisor steal, other threads); this thread's page "
                    "faults %d minor, %d major, involuntary context switches %d; garbage collection %.1f ms "
                    "in %d collection(s), any thread; hypervisor steal since the last report %.2f s (all CPUs)",
                    self._unreported, overruns, timing.read * 1e3, timing.perception * 1e3,
                    timing.plan * 1e3, timing.write * 1e3,
                    (whole - timing.total) * 1e3, timing.cpu * 1e3, timing.total * 1e3,
                    usage.ru_minflt - started.ru_minflt, usage.ru_majflt - started.ru_majflt,
                    usage.ru_nivcsw - started.ru_nivcsw, (collecting - collecting_before) * 1e3,
                    collections - collections_before, steal - steal_before)
        self._unreported = 0
