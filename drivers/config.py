"""Config sections of the two device kinds. Validation names the field; the loader adds the section."""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from typing import Optional

from drivers.errors import ConfigError

_log = logging.getLogger("dnctl.config")


def require(condition: bool, key: str, reason: str) -> None:
    """Raise ConfigError(key, reason) unless ``condition`` holds. Used by every config dataclass."""
    if not condition:
        raise ConfigError(key, reason)


D435_COLOUR_MAX_FPS = 60


@dataclass(frozen=True)
class CameraConfig:
    """``[camera]``: which camera, at which resolution and rate.

    type: backend name (sim, fake, realsense). serial: RealSense serial number, "" for the first found.
    width, height, fps: colour stream. depth: also stream depth aligned to colour.
    exposure_us: manual exposure in microseconds, 0 for auto exposure (with auto_exposure_priority off).
    max_frame_age_s: a frame older than this when read is a fault (stalled camera).
    frame_timeout_ms: (realsense) longest wait of the grabber thread for one frameset.
    reset_after_timeouts: (realsense) consecutive frame timeouts after which the camera gets a hardware
    reset and is opened again.
    """

    type: str = "sim"
    serial: str = ""
    width: int = 640
    height: int = 480
    fps: int = 30
    depth: bool = False
    exposure_us: int = 0
    max_frame_age_s: float = 0.2
    frame_timeout_ms: int = 1000
    reset_after_timeouts: int = 3

    def __post_init__(self):
        require(self.width > 0 and self.height > 0, "width", "resolution must be positive")
        require(10 <= self.frame_timeout_ms <= 60_000, "frame_timeout_ms", "must be in 10..60000 ms")
        require(self.reset_after_timeouts >= 1, "reset_after_timeouts", "must be >= 1")
        require(0 < self.fps <= 90, "fps", "must be in 1..90")
        require(self.type != "realsense" or self.fps <= D435_COLOUR_MAX_FPS, "fps",
                f"a D435's colour stream runs at most {D435_COLOUR_MAX_FPS} fps (90 is depth only)")
        require(self.exposure_us >= 0, "exposure_us", "must be >= 0 (0 = auto)")
        # A frame cannot be exposed for longer than it lasts: the sensor would lower its frame rate instead.
        require(self.type != "realsense" or self.exposure_us <= 1e6 / self.fps, "exposure_us",
                f"at most one frame period ({1e6 / self.fps:.0f} us at {self.fps} fps): a longer exposure lowers "
                "the frame rate")
        require(self.max_frame_age_s > 0, "max_frame_age_s", "must be > 0")


@dataclass(frozen=True)
class MotorsConfig:
    """``[motors]``: the actuators and their limits.

    type: backend name (sim, fake, dynamixel). port, baudrate: serial bus (dynamixel).
    ids: Dynamixel IDs, one per actuator, in the order of the model's actuator axis.
    model: XM430-W350 or XM430-W210 (the sim takes the scene's model when left at "").
    tau_max: torque limit in Nm (positive); 0 takes the default of the model (0.2 W350, 0.3 W210, the paper's).
    current_limit_a: upper bound of the motors' Current Limit, in amperes: dynamixel writes the smaller of this
        and the current tau_max needs; the sim uses it as given.
    torque_constant: Nm per A, one per actuator or one for all; empty takes the model's stall ratio.
    torque_offset: Nm at zero current (calibration), one per actuator or one for all; empty means 0.
    watchdog_ms: Bus Watchdog period (multiple of 20 ms, 20..2540), 0 disables (not recommended).
    max_consecutive_errors: failed bus transactions tolerated in a row before a fault (also reads of an input
        voltage outside the motor's Min/Max Voltage Limit).
    latency_timer_ms: (dynamixel) the USB serial latency timer the packet timeout is matched to (1 with the
    udev rule; the SDK assumes 16). If the OS reports a larger one, that one is used and a warning names the fix.
    position_min_rad, position_max_rad: soft joint limits in rad, one per actuator or one for all; empty: none.
        Past one, torque that pushes the joint further out is withheld (daemon.safety).
    position_margin_rad: how far past a limit a joint may be carried before it is a fault (torque off).
    reverse: (dynamixel) each motor's Drive Mode bit 0 (clockwise positive), one per id or one for all, set
        and checked at connect; empty: left as each motor has it. Position limits and a trained model hold
        only in the direction they were made in, so giving it here keeps the direction with them.
    """

    type: str = "sim"
    port: str = "/dev/ttyUSB0"
    baudrate: int = 1_000_000
    ids: tuple[int, ...] = (1,)
    model: str = ""
    tau_max: float = 0.0
    current_limit_a: float = 1.0
    torque_constant: tuple[float, ...] = ()
    torque_offset: tuple[float, ...] = ()
    watchdog_ms: int = 100
    max_consecutive_errors: int = 3
    latency_timer_ms: int = 1
    position_min_rad: tuple[float, ...] = ()
    position_max_rad: tuple[float, ...] = ()
    position_margin_rad: float = 0.3
    reverse: tuple[bool, ...] = ()

    def __post_init__(self):
        require(len(self.ids) >= 1, "ids", "at least one motor id")
        require(len(set(self.ids)) == len(self.ids), "ids", "ids must be unique")
        require(all(0 <= i <= 252 for i in self.ids), "ids", "Dynamixel ids are 0..252")
        require(self.model in ("", "XM430-W350", "XM430-W210"), "model", "XM430-W350, XM430-W210 or empty")
        require(math.isfinite(self.tau_max) and self.tau_max >= 0, "tau_max",
                "must be finite and >= 0 (0 = model default)")
        require(0 < self.current_limit_a <= 3.2, "current_limit_a", "must be in (0, 3.2] A")
        require(self.baudrate in XM430_RATES, "baudrate", "must be one an XM430 can be set to: "
                + ", ".join(map(str, XM430_RATES)))
        for name in ("torque_constant", "torque_offset"):
            values = getattr(self, name)
            require(len(values) in (0, 1, len(self.ids)), name, "give none, one, or one per id")
        require(all(math.isfinite(k) and k > 0 for k in self.torque_constant), "torque_constant",
                "must be finite and > 0")
        require(all(math.isfinite(b) for b in self.torque_offset), "torque_offset", "must be finite")
        # |torque_offset| < tau_max is checked where tau_max is known (units.torque_model_for), not here:
        # `dnctl torque-off` loads this section too, and must run whatever the calibration says.
        require(self.watchdog_ms == 0 or (20 <= self.watchdog_ms <= 2540 and self.watchdog_ms % 20 == 0),
                "watchdog_ms", "0 or a multiple of 20 in 20..2540")
        # at most 10: a silent motor's position is carried on from its last velocity meanwhile (a third of
        # a second at 30 Hz), so the limits still see where the joint likely is
        require(1 <= self.max_consecutive_errors <= 10, "max_consecutive_errors", "must be 1..10")
        require(1 <= self.latency_timer_ms <= 255, "latency_timer_ms", "must be in 1..255 ms")
        for name in ("position_min_rad", "position_max_rad"):
            values = getattr(self, name)
            require(len(values) in (0, 1, len(self.ids)), name, "give none, one for all, or one per id")
            require(all(math.isfinite(v) for v in values), name, "must be finite (leave the list empty for none)")
        require(all(low < high for low, high in self.position_bounds(len(self.ids))
                    if low is not None and high is not None), "position_min_rad", "must be below position_max_rad")
        require(math.isfinite(self.position_margin_rad) and self.position_margin_rad > 0, "position_margin_rad",
                "must be finite and > 0")
        require(len(self.reverse) in (0, 1, len(self.ids)), "reverse", "give none, one for all, or one per id")

    def position_bounds(self, num_actuators: int) -> tuple[tuple[Optional[float], Optional[float]], ...]:
        """(position_min_rad, position_max_rad) of each of ``num_actuators``, None where there is no limit:
        each list is empty, one for all, or one per actuator. ConfigError names the list otherwise (the sim's
        actuators are its scene's, whatever ``ids`` says, so the count is the bus's, not always len(ids))."""
        def side(name: str) -> tuple[Optional[float], ...]:
            values = getattr(self, name)
            if len(values) not in (0, 1, num_actuators):
                raise ConfigError(name, f"{len(values)} values for {num_actuators} actuator(s): give none, one "
                                        "for all, or one per actuator")
            return tuple(values) if len(values) == num_actuators else (values[0] if values else None,) * num_actuators

        return tuple(zip(side("position_min_rad"), side("position_max_rad")))

    def for_ids(self, ids) -> "MotorsConfig":
        """This section for other motors of the same bus (`dnctl motors ... --ids`): a calibration or position
        limit given per id follows its ids; one for all stays. A per-id field cannot give an id it does not
        list, and the model's default (which the config does not know) cannot stand in for that one id:
        then a calibration falls back to the model's default, a position limit to the narrowest one given and
        the direction to each motor's own, for all of ``ids``, with a warning."""
        ids = tuple(ids)

        def per_id(name: str, fallback: tuple, said: str) -> tuple:
            values = getattr(self, name)
            if len(values) <= 1:
                return values
            unknown = [i for i in ids if i not in self.ids]
            if not unknown:
                return tuple(values[self.ids.index(i)] for i in ids)
            _log.warning("motors.%s is given per id and motor(s) %s are not in motors.ids: %s for all of %s",
                         name, unknown, said, list(ids))
            return fallback

        model_default = "the model's default is used"
        # a motor of unknown mounting gets the narrowest range given, not none (motors hold turns torque on)
        return replace(self, ids=ids, torque_constant=per_id("torque_constant", (), model_default),
                       torque_offset=per_id("torque_offset", (), model_default),
                       position_min_rad=per_id("position_min_rad", (max(self.position_min_rad, default=0.0),),
                                               "the highest lower position limit is used"),
                       position_max_rad=per_id("position_max_rad", (min(self.position_max_rad, default=0.0),),
                                               "the lowest upper position limit is used"),
                       reverse=per_id("reverse", (), "each motor's own direction is left as it is"))


def describe_reverse(reverse) -> str:
    """Motor directions as ``motors.reverse`` writes them: (True, False) -> "[true, false]"."""
    return "[" + ", ".join("true" if value else "false" for value in reverse) + "]"


# How far a motor's zero may lie from the one a model was trained with before dnctl says so: 13 counts of an
# XM430 (1.1 deg), more than the few counts by which two runs of `dnctl motors zero` at the same rest differ.
ZERO_OFFSET_TOL_RAD = 0.02


def zeros_agree(trained, now) -> bool:
    """Whether motors whose zeros lie at ``now`` (M,) rad agree with ``trained`` (M,) rad (drivers.base.
    MotorBus.zero_offset_rad) to ZERO_OFFSET_TOL_RAD, whole turns apart counting as the same (positions are
    wrapped to one turn for the model); either empty (not said) agrees."""
    return not trained or not now or all(abs(math.remainder(a - b, 2.0 * math.pi)) <= ZERO_OFFSET_TOL_RAD
                                         for a, b in zip(trained, now))


def describe_zeros(zeros) -> str:
    """Motor zeros in rad: (0.0, -1.5708) -> "[+0.000, -1.571] rad"."""
    return "[" + ", ".join(f"{value:+.3f}" for value in zeros) + "] rad"


def zeros_warning(what: str, trained, now) -> str:
    """What to say when the motors' zeros ``now`` disagree with those ``what`` (a model, a recording) was made
    with. A warning, not a refusal: the zero is a proxy for where the rest pose reads 0, and a motor or horn
    replaced and zeroed again at the same rest pose has another Homing Offset and the same positions."""
    return (f"the motors' zeros (Homing Offset) are at {describe_zeros(now)}, {what} was made with them at "
            f"{describe_zeros(trained)}: if the motors were zeroed again at another pose since, every joint "
            "position it sees is shifted (record and train again); after a new motor or horn zeroed at the "
            "same rest pose, ignore this")


@dataclass(frozen=True, kw_only=True)
class XM430Datasheet:
    """e-Manual figures of one XM430 model at 12 V: stall torque (Nm) and stall current (A), no-load speed
    (rpm) and gear (reduction) ratio N. The one table of them: the motor buses' default torque constant
    (MODEL_TORQUE_CONSTANT) and the simulated XM430 (sim_backend.xm430.SPECS) are derived from it."""

    stall_torque_nm: float
    stall_current_a: float
    no_load_rpm: float
    gear_ratio: float

    @property
    def torque_constant(self) -> float:
        """k_t in Nm/A at the output: stall torque / stall current (the ratio includes the gearbox)."""
        return self.stall_torque_nm / self.stall_current_a


XM430_DATASHEET = {
    "XM430-W350": XM430Datasheet(stall_torque_nm=4.1, stall_current_a=2.3, no_load_rpm=46.0, gear_ratio=353.5),
    "XM430-W210": XM430Datasheet(stall_torque_nm=3.0, stall_current_a=2.3, no_load_rpm=77.0, gear_ratio=212.6),
}
# The XM430's Baud Rate item (address 8): code -> bits per second (e-Manual).
XM430_BAUD_RATES: dict[int, int] = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000,
                                    6: 4_000_000, 7: 4_500_000}
XM430_RATES: tuple[int, ...] = tuple(sorted(XM430_BAUD_RATES.values()))  # the rates alone, slowest first
# Paper defaults per model: tau_max (Nm); and the stall torque/stall current ratio (Nm/A) at 12 V.
MODEL_TAU_MAX = {"XM430-W350": 0.2, "XM430-W210": 0.3}
MODEL_TORQUE_CONSTANT = {model: sheet.torque_constant for model, sheet in XM430_DATASHEET.items()}
# XM430 control-table units (e-Manual): the one definition the backends, the emulator and RECORD share.
CURRENT_UNIT_A = 0.00269                              # Goal/Present Current, A per unit
VELOCITY_UNIT_RAD_S = 0.229 * 2.0 * math.pi / 60.0    # Present Velocity: 0.229 rpm = 0.0239808 rad/s
COUNTS_PER_REV = 4096                                 # Present Position: counts per revolution
POSITION_UNIT_RAD = 2.0 * math.pi / COUNTS_PER_REV    # 0.00153398 rad
