"""The RECORD policy's random torque, shared by the daemon (recording), the simulation's preview and the
benchmarks: one rule, so that what a scene is looked at under is what a model is trained from. The daemon
and `dnctl sim preview` make it from ``[record]`` with daemon.recorder.make_random_torque.
"""
from __future__ import annotations

import numpy as np


class RandomTorque:
    """The RECORD policy: random torque within +-tau_max whose change per frame is at most dtau_max.

    Each ``next()`` adds a uniform step in [-dtau_max, dtau_max] per actuator to the previous torque and
    clips to [-tau_max, tau_max]; since the previous torque is inside the box, the clipped change is never
    larger than the step. Starts from 0 Nm. Seeded: the same seed gives the same sequence.
    tau_max: (M,) Nm (> 0); dtau_max: scalar or (M,) Nm per frame.
    resolution: scalar or (M,) Nm; > 0 keeps every torque on the grid k * resolution (bounds rounded toward
    zero), so a motor that rounds to the nearest current unit of that size applies exactly the drawn torque
    and the limits hold for the applied torque too (see torque_resolution()). 0 = continuous.
    """

    def __init__(self, tau_max, dtau_max, seed: int, resolution=0.0):
        self.tau_max = np.array(tau_max, dtype=np.float64).reshape(-1)
        self.dtau_max = np.broadcast_to(np.asarray(dtau_max, np.float64), self.tau_max.shape).copy()
        self.resolution = np.broadcast_to(np.asarray(resolution, np.float64), self.tau_max.shape).copy()
        if self.tau_max.size == 0 or not np.all(self.tau_max > 0):
            raise ValueError(f"RandomTorque: tau_max must be (M,) > 0, got {tau_max!r}")
        if not np.all(self.dtau_max > 0):
            raise ValueError(f"RandomTorque: dtau_max must be > 0, got {dtau_max!r}")
        if np.any(self.resolution < 0) or np.any(self.dtau_max < self.resolution):
            raise ValueError(f"RandomTorque: resolution must be in [0, dtau_max], got {resolution!r}")
        self.seed = int(seed)
        self._quantised = bool(np.all(self.resolution > 0))
        if np.any(self.resolution > 0) and not self._quantised:
            raise ValueError("RandomTorque: give a resolution for every actuator or for none")
        self.reset()

    @property
    def num_actuators(self) -> int:
        return int(self.tau_max.shape[0])

    def reset(self) -> None:
        """Back to 0 Nm and the start of the seeded sequence."""
        self._rng = np.random.default_rng(self.seed)
        self._torque = np.zeros_like(self.tau_max)

    def next(self) -> np.ndarray:
        """(M,) float64 Nm, the next torque."""
        if self._quantised:
            q = self.resolution
            bound = np.floor(self.tau_max / q + 1e-9)
            step = np.floor(self.dtau_max / q + 1e-9).astype(np.int64)
            units = np.rint(self._torque / q) + self._rng.integers(-step, step + 1)
            self._torque = np.clip(units, -bound, bound) * q
        else:
            step = self._rng.uniform(-self.dtau_max, self.dtau_max)
            self._torque = np.clip(self._torque + step, -self.tau_max, self.tau_max)
        return self._torque.copy()
