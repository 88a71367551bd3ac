"""What the machine takes from the daemon that its own timings cannot show: CPU time the hypervisor gave to
other guests (steal, the eighth value of /proc/stat's "cpu" line). It stays 0 on bare metal; on a virtual
machine it comes in bursts of tens of milliseconds that stall the control thread whatever it runs, and a
deadline miss beside it is the machine's (docs/install.md, "Timing on this kind of machine").
"""
from __future__ import annotations

import os

PROC_STAT = "/proc/stat"
STEAL_FIELD = 8  # in each "cpu" line: the name, then user nice system idle iowait irq softirq steal (ticks)


def steal_s(path: str = PROC_STAT) -> float:
    """Steal so far, all CPUs together, in seconds (0.0 where the file is missing or has no steal field).
    Reads one small file: about 30 us, for status and overrun reports, not for every cycle."""
    try:
        with open(path) as stat:
            fields = stat.readline().split()
        return int(fields[STEAL_FIELD]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0
