"""A simulated Dynamixel XM430 in current control (Operating Mode 0), usable on its own.

The model, all at the output shaft (after the gearbox):
- Goal Current in device units (2.69 mA) is clipped to the Current Limit.
- Back-EMF: the supply voltage bounds the current the driver can push at output speed w:
  i in [-I_stall (1 + w/w0), I_stall (1 - w/w0)], with I_stall the stall current and w0 the no-load speed
  at the supply voltage (both scale linearly with it). So the available torque falls to zero at the
  no-load speed and the motor brakes beyond it; the result is clipped to the Current Limit again, so the
  present current never exceeds it.
- Torque = k_t * i with k_t = stall torque / stall current (the e-manual's ratio; it includes the gearbox
  efficiency). The real curve has an offset near zero current; it is not modelled (calibrate on hardware).
- Gear friction opposes motion: Coulomb c * tanh(w / w_eps) (smoothed so an explicit step stays stable)
  plus viscous b * w.
- Reflected rotor inertia J_rotor * N^2 is added to the load by whoever integrates the joint.
- Sensors: Present Current in 2.69 mA units here; Present Position in encoder counts (4096 per revolution,
  multi-turn) and Present Velocity in 0.229 rpm units are quantised by ``SimWorld.read_sensors`` with
  drivers.dynamixel.units, as the emulator does. Sensor latency (``sim.sensor_latency_s``) is applied there
  too: it keeps the readings of the last substeps.

The Protocol 2.0 emulator of the hardware tests drives this class directly; the sim worlds (``world.py``)
call ``shaft_torque`` once per physics substep.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.config import CURRENT_UNIT_A, XM430_DATASHEET, XM430Datasheet
from drivers.dynamixel.control_table import CURRENT_LIMIT

DEFAULT_CURRENT_LIMIT_UNITS = CURRENT_LIMIT.default   # about 3.2 A, the XM430's largest
NOMINAL_SUPPLY_V = 12.0
# Default speed (rad/s) below which Coulomb friction is smoothed (tanh), see SimulatedXM430.
FRICTION_SMOOTHING_RAD_S = 0.01


@dataclass(frozen=True, kw_only=True)
class XM430Spec:
    """One XM430 model: its datasheet figures at 12 V (drivers.config.XM430_DATASHEET, the table the motor
    buses' torque constant comes from too), plus the estimated mechanical parameters.

    rotor_inertia_kgm2: motor-side rotor inertia (estimate); the output sees rotor_inertia * N^2.
    coulomb_friction_nm, viscous_friction_nms: gear friction at the output (estimates; Nm and Nm/(rad/s)).
    """

    model: str
    datasheet: XM430Datasheet
    rotor_inertia_kgm2: float
    coulomb_friction_nm: float
    viscous_friction_nms: float

    @property
    def torque_constant(self) -> float:
        """k_t in Nm/A at the output (stall torque / stall current)."""
        return self.datasheet.torque_constant

    @property
    def no_load_speed(self) -> float:
        """No-load output speed at 12 V, rad/s."""
        return self.datasheet.no_load_rpm * 2 * math.pi / 60

    @property
    def reflected_inertia(self) -> float:
        """Rotor inertia seen at the output, kg m^2."""
        return self.rotor_inertia_kgm2 * self.datasheet.gear_ratio ** 2


# The rotor inertia (9.6e-8 kg m^2) is an estimate for the XM430's coreless motor; it gives about
# 0.012 kg m^2 at the W350 output and 0.0043 at the W210 output, dominating light loads as on hardware.
SPECS: dict[str, XM430Spec] = {
    "XM430-W350": XM430Spec(model="XM430-W350", datasheet=XM430_DATASHEET["XM430-W350"], rotor_inertia_kgm2=9.6e-8,
                            coulomb_friction_nm=0.015, viscous_friction_nms=0.005),
    "XM430-W210": XM430Spec(model="XM430-W210", datasheet=XM430_DATASHEET["XM430-W210"], rotor_inertia_kgm2=9.6e-8,
                            coulomb_friction_nm=0.010, viscous_friction_nms=0.003),
}


def spec_for(model: str) -> XM430Spec:
    try:
        return SPECS[model]
    except KeyError:
        raise ValueError(f"unknown XM430 model {model!r}; known: {sorted(SPECS)}") from None


class SimulatedXM430:
    """One XM430 in current control. Plain floats in the hot path (``shaft_torque``), no numpy.

    current_limit_units: Current Limit (address 38) in 2.69 mA units. supply_v: input voltage; stall
    current and no-load speed scale with it. friction_smoothing_rad_s: speed below which Coulomb friction
    is smoothed (a physics step of dt on load inertia J is stable for values above 2 c dt / J).
    Torque starts disabled, as after power-up.
    """

    def __init__(self, spec: XM430Spec, current_limit_units: int = DEFAULT_CURRENT_LIMIT_UNITS,
                 supply_v: float = NOMINAL_SUPPLY_V,
                 friction_smoothing_rad_s: float = FRICTION_SMOOTHING_RAD_S):
        if current_limit_units <= 0:
            raise ValueError(f"current_limit_units: must be > 0, got {current_limit_units}")
        if supply_v <= 0:
            raise ValueError(f"supply_v: must be > 0, got {supply_v}")
        if friction_smoothing_rad_s <= 0:
            raise ValueError(f"friction_smoothing_rad_s: must be > 0, got {friction_smoothing_rad_s}")
        self.spec = spec
        self.current_limit_units = int(current_limit_units)
        self.supply_v = float(supply_v)
        self._k_t = spec.torque_constant
        self._limit_a = self.current_limit_units * CURRENT_UNIT_A
        self._stall_a = spec.datasheet.stall_current_a * supply_v / NOMINAL_SUPPLY_V
        self._w0 = spec.no_load_speed * supply_v / NOMINAL_SUPPLY_V
        self._coulomb = spec.coulomb_friction_nm
        self._viscous = spec.viscous_friction_nms
        self._smoothing = float(friction_smoothing_rad_s)
        self.torque_enabled = False
        self._goal_units = 0
        self._goal_a = 0.0
        self.present_current_a = 0.0

    # ---- conversions (both ways) -------------------------------------------------------------------
    @property
    def torque_constant(self) -> float:
        return self._k_t

    @property
    def current_limit_a(self) -> float:
        return self._limit_a

    @property
    def no_load_speed(self) -> float:
        """rad/s at the configured supply voltage: the speed limit."""
        return self._w0

    @property
    def reflected_inertia(self) -> float:
        return self.spec.reflected_inertia

    def torque_to_units(self, torque_nm: float) -> int:
        """Nearest Goal Current (units) for a torque, clipped to the Current Limit."""
        units = round(torque_nm / (self._k_t * CURRENT_UNIT_A))
        return max(-self.current_limit_units, min(self.current_limit_units, units))

    def units_to_torque(self, units: int) -> float:
        """Torque (Nm) that a current of ``units`` produces (no friction)."""
        return units * CURRENT_UNIT_A * self._k_t

    # ---- control table items -----------------------------------------------------------------------
    @property
    def goal_current_units(self) -> int:
        return self._goal_units

    def set_goal_current(self, units: int) -> int:
        """Write Goal Current; like the device, it is clipped to the Current Limit. Returns what was set."""
        units = max(-self.current_limit_units, min(self.current_limit_units, int(units)))
        self._goal_units = units
        self._goal_a = units * CURRENT_UNIT_A
        return units

    def set_torque_enabled(self, enabled: bool) -> None:
        """Torque Enable. Off: no current flows (the bridge is open) and Goal Current is reset to 0."""
        self.torque_enabled = bool(enabled)
        if not enabled:
            self.set_goal_current(0)
            self.present_current_a = 0.0

    @property
    def present_current_units(self) -> int:
        return round(self.present_current_a / CURRENT_UNIT_A)

    # ---- the physics -------------------------------------------------------------------------------
    def motor_current(self, velocity: float) -> float:
        """The current (A) that flows at output speed ``velocity`` (rad/s) for the present goal."""
        if not self.torque_enabled:
            return 0.0
        ratio = velocity / self._w0
        current = min(max(self._goal_a, -self._stall_a * (1.0 + ratio)), self._stall_a * (1.0 - ratio))
        return min(max(current, -self._limit_a), self._limit_a)

    def friction_torque(self, velocity: float) -> float:
        """Gear friction (Nm) opposing output speed ``velocity`` (rad/s): returned with the sign of -w."""
        return -(self._coulomb * math.tanh(velocity / self._smoothing) + self._viscous * velocity)

    def shaft_torque(self, velocity: float) -> float:
        """Net torque (Nm) on the output at speed ``velocity`` (rad/s): motor minus gear friction.

        Updates ``present_current_a``. Called once per physics substep (zero-order hold in between).
        """
        current = self.motor_current(velocity)
        self.present_current_a = current
        return self._k_t * current + self.friction_torque(velocity)
