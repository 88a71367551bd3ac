"""Random torque for looking at and measuring the scenes (preview, demo, benchmark).

The same rule as the RECORD policy (daemon.recorder.RandomTorque), kept here because sim_backend imports
nothing of daemon/: each frame adds a uniform step in [-dtau_max, dtau_max] per actuator and clips to
+-tau_max, starting from 0 Nm.
"""
from __future__ import annotations

import numpy as np


class RandomWalkTorque:
    """tau_max: (M,) Nm. dtau_max: Nm per frame. seed: the sequence. ``next() -> (M,)`` Nm."""

    def __init__(self, tau_max, dtau_max: float = 0.1, seed: int = 0):
        self.tau_max = np.asarray(tau_max, dtype=np.float64).reshape(-1)
        if self.tau_max.size == 0 or not np.all(self.tau_max > 0):
            raise ValueError(f"tau_max: (M,) > 0 Nm, got {tau_max!r}")
        if dtau_max <= 0:
            raise ValueError(f"dtau_max: > 0 Nm per frame, got {dtau_max!r}")
        self.dtau_max = float(dtau_max)
        self._rng = np.random.default_rng([seed, 0x7A0])
        self._torque = np.zeros_like(self.tau_max)

    def next(self) -> np.ndarray:
        step = self._rng.uniform(-self.dtau_max, self.dtau_max, self._torque.shape)
        self._torque = np.clip(self._torque + step, -self.tau_max, self.tau_max)
        return self._torque.copy()
