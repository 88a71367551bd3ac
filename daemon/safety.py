"""The safety filter: the one path from any policy to the motors.

Rules, in order: the command must have shape (M,) and be finite; it must come from a fresh observation
(a command computed from a frame older than ``stale_after_s`` is not sent); it is clamped to +-tau_max and
its change per cycle to +-rate_limit. A command that breaks the first two rules raises UnsafeCommand: the
loop then writes zero torque and enters FAULT. Clamping is not a fault (policies may aim at the limit).
"""
from __future__ import annotations

import numpy as np

from drivers.errors import DnctlError


class UnsafeCommand(DnctlError):
    """A policy produced a command that must not reach the motors (wrong shape, NaN/inf, stale)."""


class SafetyFilter:
    """tau_max: (M,) Nm > 0. rate_limit: Nm per cycle, 0 = none. stale_after_s: observation age bound, s."""

    def __init__(self, tau_max, rate_limit: float, stale_after_s: float):
        self._tau_max = np.asarray(tau_max, dtype=np.float64).copy()
        if self._tau_max.ndim != 1 or not np.all(self._tau_max > 0):
            raise ValueError(f"tau_max: expected (M,) positive values, got {self._tau_max}")
        self._shape = self._tau_max.shape
        # inf when off, so the hot path is the same clip either way.
        self._rate = np.full(self._shape, float(rate_limit) if rate_limit > 0 else np.inf)
        self._stale_after_s = float(stale_after_s)
        self._previous = np.zeros(self._shape)

    @property
    def tau_max(self) -> np.ndarray:
        return self._tau_max.copy()

    def reset(self) -> None:
        """Forget the previous command (torque was off): the rate limit starts from zero."""
        self._previous = np.zeros(self._shape)

    def filter(self, torque, observed_at: float, now: float) -> np.ndarray:
        """(M,) float64 Nm safe to send, or UnsafeCommand. ``observed_at``: timestamp of the frame the
        command was computed from; ``now``: the clock at the write."""
        command = np.asarray(torque, dtype=np.float64)
        if command.shape != self._shape:
            raise UnsafeCommand(f"policy returned torque of shape {command.shape}, expected {self._shape}")
        if not np.all(np.isfinite(command)):
            raise UnsafeCommand(f"policy returned a non-finite torque {command.tolist()}")
        age = now - observed_at
        if age > self._stale_after_s:
            raise UnsafeCommand(f"stale command: computed from a frame {age:.3f} s old "
                                f"(limit {self._stale_after_s:g} s)")
        limited = np.clip(command, self._previous - self._rate, self._previous + self._rate)
        np.clip(limited, -self._tau_max, self._tau_max, out=limited)
        self._previous = limited
        return limited
