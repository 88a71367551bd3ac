"""The loop's rolling window of cycle timings, for the status figures (measured rate, p99 lateness and cycle)."""
from __future__ import annotations

import numpy as np


class TimingWindow:
    """The last ``size`` cycles' lateness, total and end time (real seconds), for status figures.

    Written by the control thread, read by the server thread; a torn read costs at most one sample.
    """

    def __init__(self, size: int = 300):
        self._lateness = np.zeros(size)
        self._total = np.zeros(size)
        self._ended = np.zeros(size)
        self._size = size
        self._count = 0

    def add(self, lateness: float, total: float, ended: float) -> None:
        slot = self._count % self._size
        self._lateness[slot] = lateness
        self._total[slot] = total
        self._ended[slot] = ended
        self._count += 1

    def summary(self) -> tuple[float, float, float]:
        """(measured rate Hz, lateness p99 ms, cycle time p99 ms) over the window; zeros when empty."""
        n = min(self._count, self._size)
        if n < 2:
            return 0.0, 0.0, 0.0
        ended = np.sort(self._ended[:n])
        span = ended[-1] - ended[0]
        rate = (n - 1) / span if span > 0 else 0.0
        return (float(rate), float(np.percentile(self._lateness[:n], 99) * 1e3),
                float(np.percentile(self._total[:n], 99) * 1e3))


# --- events -------------------------------------------------------------------------------------------
