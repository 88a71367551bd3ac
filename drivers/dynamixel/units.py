"""XM430 device units <-> SI, and torque <-> Goal Current through a calibrated linear motor model.

Device units (e-manual): current 2.69 mA, velocity 0.229 rpm, position 4096 counts per revolution,
input voltage 0.1 V, temperature 1 degC. Raw values arrive from the SDK unsigned; ``to_signed`` restores
the two's complement. Every SI value produced here is an exact multiple of its unit, so SI -> raw
(rounding) -> SI gives back the same number: conversions are exact both ways on the device grid.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from drivers.config import (CURRENT_UNIT_A, MODEL_TAU_MAX, MODEL_TORQUE_CONSTANT,  # noqa: F401 (re-exported)
                            POSITION_UNIT_RAD, VELOCITY_UNIT_RAD_S, XM430_DATASHEET, MotorsConfig)
from drivers.dynamixel import control_table as ct
from drivers.errors import ConfigError

log = logging.getLogger("dnctl.motors")

VOLTAGE_UNIT_V = 0.1
TEMPERATURE_UNIT_C = 1.0


def to_signed(value, bits: int):
    """Two's complement of an unsigned ``bits``-wide integer (scalar or integer array)."""
    if isinstance(value, np.ndarray):
        value = value.astype(np.int64)
        return np.where(value >= 1 << (bits - 1), value - (1 << bits), value)
    value = int(value)
    return value - (1 << bits) if value >= 1 << (bits - 1) else value


def to_unsigned(value: int, bits: int, signed: bool = True) -> int:
    """The ``bits``-wide word that goes on the wire for ``value``: two's complement for a signed item, the
    value itself for an unsigned one. ValueError outside the item's range (a signed 16-bit item takes
    -32768..32767: 40000 would be read back by the motor as -25536)."""
    value = int(value)
    low, high = (-(1 << (bits - 1)), 1 << (bits - 1)) if signed else (0, 1 << bits)
    if not low <= value < high:
        raise ValueError(f"{value} does not fit in a {'signed' if signed else 'unsigned'} {bits}-bit item")
    return value & ((1 << bits) - 1)


def current_to_amps(raw):
    """Present/Goal Current units (signed) -> A."""
    return np.asarray(raw, dtype=np.float64) * CURRENT_UNIT_A


def amps_to_current(amps):
    """A -> nearest current unit (int64)."""
    return np.rint(np.asarray(amps, dtype=np.float64) / CURRENT_UNIT_A).astype(np.int64)


def velocity_to_rad_s(raw):
    return np.asarray(raw, dtype=np.float64) * VELOCITY_UNIT_RAD_S


def rad_s_to_velocity(rad_s):
    return np.rint(np.asarray(rad_s, dtype=np.float64) / VELOCITY_UNIT_RAD_S).astype(np.int64)


def position_to_rad(raw):
    return np.asarray(raw, dtype=np.float64) * POSITION_UNIT_RAD


def rad_to_position(rad):
    return np.rint(np.asarray(rad, dtype=np.float64) / POSITION_UNIT_RAD).astype(np.int64)


def voltage_to_volts(raw):
    return np.asarray(raw, dtype=np.float64) * VOLTAGE_UNIT_V


def temperature_to_celsius(raw):
    return np.asarray(raw, dtype=np.float64) * TEMPERATURE_UNIT_C


@dataclass(frozen=True)
class TorqueModel:
    """tau = torque_constant * I + torque_offset per actuator, with I = Goal/Present Current.

    torque_constant: (M,) Nm/A (> 0). torque_offset: (M,) Nm at zero current (a calibration intercept).
    tau_max: (M,) Nm, the torque limit. current_limit: (M,) int, the Current Limit in device units.
    ``command(tau)`` returns the Goal Current units to send: the nearest unit, clamped so that the torque
    it stands for stays within +-tau_max and the current within +-current_limit. ``torque(raw)`` is the
    torque a current stands for (used for both the applied command and the measured joint torque).
    """

    torque_constant: np.ndarray
    torque_offset: np.ndarray
    tau_max: np.ndarray
    current_limit: np.ndarray

    def __post_init__(self):
        for name, dtype in (("torque_constant", np.float64), ("torque_offset", np.float64),
                            ("tau_max", np.float64), ("current_limit", np.int64)):
            array = np.array(getattr(self, name), dtype=dtype)
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        nm_per_unit = self.torque_constant * CURRENT_UNIT_A
        # The largest and smallest current units whose torque lies inside [-tau_max, tau_max].
        high = np.minimum(np.floor((self.tau_max - self.torque_offset) / nm_per_unit + 1e-9), self.current_limit)
        low = np.maximum(np.ceil((-self.tau_max - self.torque_offset) / nm_per_unit - 1e-9), -self.current_limit)
        for name, value in (("_high", high.astype(np.int64)), ("_low", low.astype(np.int64)),
                            ("_nm_per_unit", nm_per_unit)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def command_range(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) (M,) int64: the Goal Current units ``command`` can return."""
        return self._low, self._high

    def command(self, tau: np.ndarray) -> np.ndarray:
        """(M,) Nm -> (M,) int64 Goal Current units, nearest, clamped to tau_max and the current limit."""
        raw = np.rint((np.asarray(tau, dtype=np.float64) - self.torque_offset) / self._nm_per_unit)
        return np.clip(raw, self._low, self._high).astype(np.int64)

    def torque(self, raw) -> np.ndarray:
        """(M,) current units -> (M,) Nm."""
        return np.asarray(raw, dtype=np.float64) * self._nm_per_unit + self.torque_offset


def per_actuator(values: Sequence[float], m: int, default: float, key: str) -> np.ndarray:
    """(m,) float64 from a config tuple: none (``default`` for all), one (for all) or m values."""
    if len(values) == 0:
        return np.full(m, default, dtype=np.float64)
    if len(values) == 1:
        return np.full(m, values[0], dtype=np.float64)
    if len(values) != m:
        raise ConfigError(key, f"{m} actuator(s): give none, one, or {m} values")
    return np.array(values, dtype=np.float64)


def current_limit_units(current_limit_a: float) -> int:
    """The Current Limit (38) in device units for ``current_limit_a``, an upper bound: the whole units
    within it (at least 1; a value a hair below a whole unit, from float division, counts as that unit),
    at most the XM430's default (its largest)."""
    units = math.floor(current_limit_a / CURRENT_UNIT_A + 1e-9)
    return int(min(ct.CURRENT_LIMIT.default, max(1, units)))


# A calibrated torque constant this far from the datasheet's stall ratio is a typo (1.71 written 0.171 sends
# ten times the torque the software believes), not friction: refused.
PLAUSIBLE_TORQUE_CONSTANT = (0.5, 2.0)
# Within those bounds but this far off, it is accepted with a warning: the Current Limit written to the motor
# (its own backstop) follows the calibration too, so a wrong low value lets the motor give up to twice tau_max.
USUAL_TORQUE_CONSTANT = (0.8, 1.25)


def _check_plausible(model: str, kt: np.ndarray, tau_max: float) -> None:
    """ConfigError for a tau_max above what the model can give (its stall torque) or a torque constant
    outside PLAUSIBLE_TORQUE_CONSTANT times its stall ratio: with either, the software's torque is not the
    motor's."""
    sheet = XM430_DATASHEET[model]
    if tau_max > sheet.stall_torque_nm:
        raise ConfigError("motors.tau_max", f"{tau_max:g} Nm is above the {model}'s stall torque "
                                            f"{sheet.stall_torque_nm:g} Nm (the paper's is {MODEL_TAU_MAX[model]:g})")
    low, high = (factor * sheet.torque_constant for factor in PLAUSIBLE_TORQUE_CONSTANT)
    odd = [k for k, value in enumerate(kt) if not low <= value <= high]
    if odd:
        raise ConfigError("motors.torque_constant", f"{kt[odd[0]]:g} Nm/A (actuator {odd[0]}) is outside "
                          f"{low:.2f}..{high:.2f} Nm/A, {PLAUSIBLE_TORQUE_CONSTANT[0]:g}-"
                          f"{PLAUSIBLE_TORQUE_CONSTANT[1]:g} times the {model}'s stall ratio "
                          f"{sheet.torque_constant:.2f} Nm/A: a typo? (docs/hardware.md, Torque calibration)")


def torque_model_for(config: MotorsConfig, models: Sequence[str]) -> TorqueModel:
    """The TorqueModel of ``config`` for one motor of each model in ``models`` (the same model for all):
    the model's torque constant and tau_max unless configured, the torque offset, and as current limit
    that of tau_max (or of ``current_limit_a`` if smaller), so that the motor itself refuses a goal beyond
    tau_max. Current Limit is one magnitude for both signs: with a torque offset the command range is
    lopsided and the limit is its larger side, so on the other side the motor would accept up to
    tau_max + 2 |offset| and only the software clamp (``command``) holds tau_max there. The one definition
    the hardware bus and the simulated one share."""
    m, model = len(models), models[0]
    if any(other != model for other in models):
        raise ConfigError("motors.model", f"mixed models on one bus ({', '.join(sorted(set(models)))}) are not "
                          "supported: one model per bus")
    kt = per_actuator(config.torque_constant, m, MODEL_TORQUE_CONSTANT[model], "motors.torque_constant")
    offset = per_actuator(config.torque_offset, m, 0.0, "motors.torque_offset")
    tau_max = np.full(m, config.tau_max or MODEL_TAU_MAX[model])
    _check_plausible(model, kt, float(tau_max[0]))
    configured = np.full(m, current_limit_units(config.current_limit_a))
    if np.any(np.abs(offset) >= tau_max):
        raise ConfigError("motors.torque_offset", f"must be smaller than tau_max ({tau_max.tolist()} Nm)")
    reachable = kt * configured * CURRENT_UNIT_A + offset
    if np.any(reachable < tau_max):
        log.warning("motors: Current Limit %.3f A gives at most %s Nm, below tau_max %s Nm: commands are "
                    "clamped by the current limit", config.current_limit_a, np.round(reachable, 3).tolist(),
                    tau_max.tolist())
    low, high = TorqueModel(kt, offset, tau_max, configured).command_range
    torque_model = TorqueModel(kt, offset, tau_max, np.maximum(high, -low))
    _warn_unusual(model, torque_model)
    return torque_model


def _warn_unusual(model: str, torque_model: TorqueModel) -> None:
    """A warning (one line for all actuators) for calibrated torque constants outside
    USUAL_TORQUE_CONSTANT times the stall ratio, with the torque the motor's Current Limit then allows at the
    stall ratio: above tau_max for a low constant (the backstop follows the calibration), below it for a high
    one (commands would give less than asked)."""
    sheet = XM430_DATASHEET[model]
    low, high = (factor * sheet.torque_constant for factor in USUAL_TORQUE_CONSTANT)
    kt = torque_model.torque_constant
    odd = [k for k, value in enumerate(kt) if not low <= value <= high]
    if not odd:
        return
    at_sheet = torque_model.current_limit * CURRENT_UNIT_A * sheet.torque_constant + torque_model.torque_offset
    found = "; ".join(f"actuator {k}: {kt[k]:g} Nm/A, {kt[k] / sheet.torque_constant:.2f} times, Current Limit "
                      f"{at_sheet[k]:.3f} Nm at the stall ratio for tau_max {torque_model.tau_max[k]:g} Nm"
                      for k in odd)
    log.warning("motors: torque_constant far from the %s's stall ratio %.2f Nm/A (%s). The Current Limit, the "
                "motor's own backstop, follows the calibration: were it wrong, the motor could give more than "
                "tau_max (a low constant) or less than asked (a high one). Check the calibration "
                "(docs/hardware.md, Torque calibration)", model, sheet.torque_constant, found)
