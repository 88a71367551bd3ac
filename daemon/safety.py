"""The safety filter: the one path from any policy to the motors.

Rules, in order: the command must have shape (M,) and be finite; it must come from a fresh observation
(a command computed from a frame older than ``stale_after_s`` is not sent); it is clamped to +-tau_max and
its change per cycle to +-rate_limit; a joint past its soft position limit gets no torque that pushes it
further out (torque back into the range stays), cut to 0 at once. A command that breaks the first two
rules raises UnsafeCommand, and so do joint positions that are not (M,) finite values and a joint carried
past a limit by more than the margin (PositionLimitExceeded): the loop then writes zero torque and enters
FAULT. Clamping and withholding are not faults (policies may aim at the limit).

The position limits exist because in current control the XM430 enforces none: its Min/Max Position Limit
items act in position control modes only, so only software keeps a swinging arm off its end stops.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from drivers.errors import ConfigError, DnctlError

log = logging.getLogger("dnctl.safety")

LOG_EVERY_S = 10.0  # a joint's withholding is logged at most this often


class UnsafeCommand(DnctlError):
    """A policy produced a command that must not reach the motors (wrong shape, NaN/inf, stale)."""


class PositionLimitExceeded(UnsafeCommand):
    """A joint is past its position limit by more than the margin: no torque may be sent until it is back."""


@dataclass(frozen=True)
class PositionLimits:
    """Soft joint limits. low, high: (M,) float64 rad (-inf, +inf where there is none); margin: rad a joint may
    be carried past a limit (momentum, gravity) while its outward torque is withheld, before it is a fault."""

    low: np.ndarray
    high: np.ndarray
    margin: float
    # the fault bounds (limit -+ margin), derived once: the filter compares against them every cycle
    _fault_low: np.ndarray = field(init=False, repr=False, compare=False)
    _fault_high: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        low = np.asarray(self.low, dtype=np.float64).copy()
        high = np.asarray(self.high, dtype=np.float64).copy()
        if low.ndim != 1 or low.shape != high.shape:
            raise ValueError(f"position limits: expected two (M,) arrays, got shapes {low.shape} and {high.shape}")
        if np.any(np.isnan(low)) or np.any(np.isnan(high)) or not np.all(low < high):
            raise ValueError(f"position limits: expected low < high, got {low.tolist()} and {high.tolist()}")
        if not (np.isfinite(self.margin) and self.margin > 0):
            raise ValueError(f"position limits: the margin must be finite and > 0, got {self.margin}")
        low.setflags(write=False)
        high.setflags(write=False)
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        object.__setattr__(self, "margin", float(self.margin))
        object.__setattr__(self, "_fault_low", low - self.margin)
        object.__setattr__(self, "_fault_high", high + self.margin)

    @classmethod
    def none(cls, num_actuators: int) -> "PositionLimits":
        return cls(np.full(num_actuators, -np.inf), np.full(num_actuators, np.inf), margin=1.0)

    @classmethod
    def from_config(cls, motors, num_actuators: int) -> "PositionLimits":
        """From ``[motors]`` (drivers.config.MotorsConfig.position_bounds) for a bus of ``num_actuators``;
        ConfigError names the key of a list whose length fits neither."""
        try:
            bounds = motors.position_bounds(num_actuators)
        except ConfigError as error:
            raise error.under("motors") from None
        low = [-np.inf if value is None else value for value, _ in bounds]
        high = [np.inf if value is None else value for _, value in bounds]
        return cls(np.array(low), np.array(high), motors.position_margin_rad)

    def outside(self, position: np.ndarray) -> np.ndarray:
        """(M,) bool: the joints past a limit."""
        return (position > self.high) | (position < self.low)

    def beyond_margin(self, position: np.ndarray, with_position: bool = True, estimated: Sequence[int] = ()
                      ) -> Optional[str]:
        """Where the first joint further than ``margin`` past its range is ("actuator 0 is at +0.400 rad, more
        than ..."; without the position, "actuator 0 is more than ...", a text that stays the same while the
        joint moves), or None when every joint is within the margin. ``estimated``: the joints whose positions are
        extrapolated (JointState.held_joints): the text says so instead of quoting one as measured."""
        beyond = (position > self._fault_high) | (position < self._fault_low)
        if not beyond.any():
            return None
        k = int(np.flatnonzero(beyond)[0])
        limit = self.high[k] if position[k] > self.high[k] else self.low[k]
        at = f" at {position[k]:+.3f} rad," if with_position else ""
        if with_position and k in estimated:
            at = (f" at about {position[k]:+.3f} rad (estimated: a motor's reply was lost, and its last position "
                  "read was carried on at its last velocity),")
        return (f"actuator {k} is{at}"
                + f" more than {self.margin:g} rad (motors.position_margin_rad) past its position limit "
                f"{limit:+.3f} rad; its range is [{self.low[k]:+.3f}, {self.high[k]:+.3f}] rad")

    def check_inside_margin(self, position: np.ndarray, estimated: Sequence[int] = ()) -> None:
        """PositionLimitExceeded unless every joint is within ``margin`` of its range (``estimated``: as in
        beyond_margin)."""
        where = self.beyond_margin(position, estimated=estimated)
        if where is not None:
            raise PositionLimitExceeded(f"{where}: torque off. Move it back into the range by hand, then "
                                        "dnctl reset-fault")


class SafetyFilter:
    """tau_max: (M,) Nm > 0. rate_limit: Nm per cycle, 0 = none. stale_after_s: observation age bound, s.
    position_limits: PositionLimits of the M joints (default: none)."""

    def __init__(self, tau_max, rate_limit: float, stale_after_s: float, position_limits: PositionLimits = None):
        self._tau_max = np.asarray(tau_max, dtype=np.float64).copy()
        if self._tau_max.ndim != 1 or not np.all(self._tau_max > 0):
            raise ValueError(f"tau_max: expected (M,) positive values, got {self._tau_max}")
        self._shape = self._tau_max.shape
        # inf when off, so the hot path is the same clip either way.
        self._rate = np.full(self._shape, float(rate_limit) if rate_limit > 0 else np.inf)
        self._stale_after_s = float(stale_after_s)
        # No limits are infinite ones, for the same reason.
        self._limits = position_limits or PositionLimits.none(self._shape[0])
        if self._limits.low.shape != self._shape:
            raise ValueError(f"position limits for {self._limits.low.shape[0]} actuators, tau_max for "
                             f"{self._shape[0]}")
        self._previous = np.zeros(self._shape)
        self._withheld = np.zeros(self._shape, dtype=bool)  # the joints past a limit at the last command
        self._logged_at = np.full(self._shape, -np.inf)  # when each joint's last withholding was logged
        self._excursions = np.zeros(self._shape, dtype=np.int64)  # excursions past a limit not logged yet

    @property
    def position_limits(self) -> PositionLimits:
        return self._limits

    def reset(self) -> None:
        """Forget the previous command (torque was off): the rate limit starts from zero."""
        self._previous = np.zeros(self._shape)
        self._withheld = np.zeros(self._shape, dtype=bool)

    def filter(self, torque, position, observed_at: float, now: float, estimated: Sequence[int] = ()
               ) -> np.ndarray:
        """(M,) float64 Nm safe to send, or UnsafeCommand. ``position``: (M,) rad, the joints as last read;
        ``observed_at``: timestamp of the frame the command was computed from; ``now``: the clock at the
        write; ``estimated``: the joints whose positions are extrapolated (JointState.held_joints), said in a
        fault."""
        command = np.asarray(torque, dtype=np.float64)
        if command.shape != self._shape:
            raise UnsafeCommand(f"policy returned torque of shape {command.shape}, expected {self._shape}")
        if not np.all(np.isfinite(command)):
            raise UnsafeCommand(f"policy returned a non-finite torque {command.tolist()}")
        age = now - observed_at
        if age > self._stale_after_s:
            raise UnsafeCommand(f"stale command: computed from a frame {age:.3f} s old "
                                f"(limit {self._stale_after_s:g} s)")
        position = np.asarray(position, dtype=np.float64)
        if position.shape != self._shape or not np.all(np.isfinite(position)):  # NaN would pass as inside
            raise UnsafeCommand(f"joint positions {position.tolist()}: expected {self._shape[0]} finite values")
        self._limits.check_inside_margin(position, estimated)
        limited = np.clip(command, self._previous - self._rate, self._previous + self._rate)
        np.clip(limited, -self._tau_max, self._tau_max, out=limited)
        above, below = position > self._limits.high, position < self._limits.low
        limited[(above & (limited > 0)) | (below & (limited < 0))] = 0.0
        self._note_withheld(above | below, position, now)
        self._previous = limited
        return limited

    def _note_withheld(self, past: np.ndarray, position: np.ndarray, now: float) -> None:
        # Once per excursion, and per joint at most once every LOG_EVERY_S with the excursions in between
        # counted: a joint held at its limit by gravity crosses it again and again (the daemon's log is
        # queued, but a line a second per joint would still bury the rest).
        newly = past & ~self._withheld
        self._withheld = past
        if not newly.any():
            return
        self._excursions += newly
        for k in np.flatnonzero(newly & (now - self._logged_at >= LOG_EVERY_S)):
            more = int(self._excursions[k]) - 1
            log.warning("actuator %d at %+.3f rad is past its position limit [%+.3f, %+.3f] rad: while it is, "
                        "torque that would push it further out is withheld%s", k, position[k], self._limits.low[k],
                        self._limits.high[k], f" ({more} more time(s) since the last such line)" if more else "")
            self._logged_at[k] = now
            self._excursions[k] = 0
