"""The clock a simulated daemon runs on, chosen by ``sim.clock``: real time or lockstep virtual time."""
from __future__ import annotations

from drivers.clock import Clock, LockstepClock, RealClock
from sim_backend.config import SimConfig

CLOCKS = {"realtime": RealClock, "lockstep": LockstepClock}


def make_clock(sim: SimConfig) -> Clock:
    """RealClock for ``realtime`` (the world follows the wall clock), LockstepClock for ``lockstep``
    (virtual time from 0: the loop's sleep_until jumps, the world runs as fast as the machine allows)."""
    return CLOCKS[sim.clock]()
