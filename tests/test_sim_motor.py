"""The simulated XM430: conversions, the current limit and the back-EMF speed limit."""
import logging
import math

import numpy as np
import pytest

from drivers.config import MODEL_TAU_MAX, MODEL_TORQUE_CONSTANT, XM430_DATASHEET, MotorsConfig
from drivers.dynamixel.units import (POSITION_UNIT_RAD, VELOCITY_UNIT_RAD_S, rad_s_to_velocity, rad_to_position,
                                     torque_model_for)
from sim_backend.xm430 import CURRENT_UNIT_A, SPECS, SimulatedXM430, spec_for


@pytest.mark.parametrize("model", sorted(SPECS))
def test_torque_and_current_units_convert_both_ways(model):
    motor = SimulatedXM430(spec_for(model))
    for torque in np.linspace(-1.0, 1.0, 41):
        units = motor.torque_to_units(torque)
        assert abs(motor.units_to_torque(units) - torque) <= motor.units_to_torque(1) / 2 + 1e-12
    assert motor.units_to_torque(1) == pytest.approx(CURRENT_UNIT_A * motor.spec.datasheet.stall_torque_nm
                                                     / motor.spec.datasheet.stall_current_a)


@pytest.mark.parametrize("model", sorted(XM430_DATASHEET))
def test_the_sim_physics_and_the_motor_buses_use_one_datasheet(model):
    """The sim bus converts torque to current with MODEL_TORQUE_CONSTANT and its physics turns current into
    torque with the spec's: both come from XM430_DATASHEET, so they cannot disagree."""
    assert set(SPECS) == set(XM430_DATASHEET) == set(MODEL_TORQUE_CONSTANT) == set(MODEL_TAU_MAX)
    sheet = XM430_DATASHEET[model]
    assert spec_for(model).datasheet is sheet
    assert MODEL_TORQUE_CONSTANT[model] == spec_for(model).torque_constant == sheet.torque_constant
    assert SimulatedXM430(spec_for(model)).torque_constant == sheet.stall_torque_nm / sheet.stall_current_a
    bus_model = torque_model_for(MotorsConfig(model=model), (model,))
    expected = pytest.approx(7 * CURRENT_UNIT_A * sheet.torque_constant, rel=1e-12)  # up to float rounding
    assert bus_model.torque(7)[0] == expected and SimulatedXM430(spec_for(model)).units_to_torque(7) == expected


def test_spec_figures_match_the_datasheet():
    w350, w210 = spec_for("XM430-W350"), spec_for("XM430-W210")
    assert w350.torque_constant == pytest.approx(4.1 / 2.3) and w210.torque_constant == pytest.approx(3.0 / 2.3)
    assert w350.no_load_speed == pytest.approx(46 * 2 * math.pi / 60)
    assert w350.reflected_inertia > w210.reflected_inertia  # N^2: 353.5 vs 212.6
    assert rad_to_position(2 * math.pi) == 4096  # the sim's and the emulator's quantisation (units)
    assert rad_s_to_velocity(VELOCITY_UNIT_RAD_S * 10) == 10
    assert POSITION_UNIT_RAD == pytest.approx(0.0015340, rel=1e-4)
    with pytest.raises(ValueError, match="unknown XM430"):
        spec_for("XM540")


@pytest.mark.parametrize("model", sorted(SPECS))
def test_the_current_never_exceeds_the_current_limit(model):
    limit_units = 400  # about 1.08 A
    motor = SimulatedXM430(spec_for(model), current_limit_units=limit_units)
    motor.set_torque_enabled(True)
    w0 = motor.no_load_speed
    for goal in (-5000, -limit_units, -37, 0, 37, limit_units, 5000):
        assert abs(motor.set_goal_current(goal)) <= limit_units
        for velocity in np.linspace(-4 * w0, 4 * w0, 81):
            current = motor.motor_current(float(velocity))
            assert abs(current) <= limit_units * CURRENT_UNIT_A + 1e-12
            motor.shaft_torque(float(velocity))
            assert abs(motor.present_current_units) <= limit_units


@pytest.mark.parametrize("model", sorted(SPECS))
def test_the_motor_saturates_at_its_speed_limit(model):
    """Full current on the bare output (reflected inertia only): it speeds up to just under the no-load
    speed and never beyond; past it (driven from outside) it brakes."""
    motor = SimulatedXM430(spec_for(model))
    motor.set_torque_enabled(True)
    motor.set_goal_current(motor.current_limit_units)
    inertia, dt, velocity, fastest = motor.reflected_inertia, 1 / 600, 0.0, 0.0
    for _ in range(1200):
        velocity += motor.shaft_torque(velocity) / inertia * dt
        fastest = max(fastest, velocity)
    w0 = motor.no_load_speed
    assert 0.95 * w0 < velocity <= w0 and fastest <= w0
    assert motor.shaft_torque(1.2 * w0) < 0  # above the no-load speed the back-EMF brakes
    assert motor.shaft_torque(0.5 * w0) > 0


def test_supply_voltage_scales_the_speed_limit():
    low = SimulatedXM430(spec_for("XM430-W350"), supply_v=11.1)
    high = SimulatedXM430(spec_for("XM430-W350"), supply_v=14.8)
    assert high.no_load_speed / low.no_load_speed == pytest.approx(14.8 / 11.1)


def test_torque_off_means_no_current():
    motor = SimulatedXM430(spec_for("XM430-W350"))
    motor.set_goal_current(100)
    assert motor.motor_current(0.0) == 0.0  # torque not enabled yet
    motor.set_torque_enabled(True)
    motor.set_goal_current(100)
    assert motor.motor_current(0.0) == pytest.approx(100 * CURRENT_UNIT_A)
    motor.set_torque_enabled(False)
    assert motor.goal_current_units == 0 and motor.motor_current(0.0) == 0.0
    assert motor.shaft_torque(0.0) == 0.0 and motor.shaft_torque(1.0) < 0  # friction remains


@pytest.mark.parametrize("settings, key, message", [
    ({"tau_max": 10.0}, "motors.tau_max", "10 Nm is above the XM430-W350's stall torque 4.1 Nm"),
    ({"tau_max": 4.2}, "motors.tau_max", "4.2 Nm is above the XM430-W350's stall torque 4.1 Nm"),  # just above
    # an offset as large as tau_max: zero current stands for a torque at or past the limit, either sign
    ({"tau_max": 0.2, "torque_offset": (0.2,)}, "motors.torque_offset", "must be smaller than tau_max"),
    ({"tau_max": 0.2, "torque_offset": (-0.25,)}, "motors.torque_offset", "must be smaller than tau_max"),
    ({"torque_constant": (0.171,)}, "motors.torque_constant", "0.171 Nm/A (actuator 0) is outside 0.89..3.57"),
    ({"torque_constant": (1.71, 17.4), "ids": (1, 2)}, "motors.torque_constant", "(actuator 1)"),
])
def test_a_torque_the_motor_cannot_give_or_a_calibration_typo_is_refused(settings, key, message):
    # Before: tau_max 10 Nm on a W350 was taken (the safety filter clamped at a meaningless 10 Nm), and a
    # torque constant of 0.171 for 1.71 sent about ten times the torque the software believed.
    from drivers.errors import ConfigError
    config = MotorsConfig(model="XM430-W350", **settings)
    with pytest.raises(ConfigError) as refused:
        torque_model_for(config, ("XM430-W350",) * len(config.ids))
    assert refused.value.key == key and message in str(refused.value)


def test_a_calibrated_torque_constant_far_from_the_datasheets_is_taken_with_a_warning(caplog):
    # 0.9 Nm/A on a W350 (stall ratio 1.78): the Current Limit follows the calibration (82 units), which at
    # the stall ratio is about twice tau_max; 1.71 Nm/A is a usual calibration and says nothing. (Once per
    # start: tests/test_dynamixel_bus.py.)
    with caplog.at_level(logging.WARNING, logger="dnctl"):
        torque_model_for(MotorsConfig(model="XM430-W350", torque_constant=(1.71,)), ("XM430-W350",))
        assert not caplog.records
        torque_model_for(MotorsConfig(model="XM430-W350", torque_constant=(0.9,)), ("XM430-W350",))
    (record,) = caplog.records
    assert ("actuator 0: 0.9 Nm/A, 0.50 times, Current Limit 0.393 Nm at the stall ratio for tau_max 0.2 Nm"
            in record.getMessage())
    assert "could give more than tau_max (a low constant)" in record.getMessage()


def test_a_calibrated_torque_constant_near_the_datasheets_is_taken():
    model = torque_model_for(MotorsConfig(model="XM430-W210", torque_constant=(1.0,), tau_max=3.0), ("XM430-W210",))
    assert model.tau_max.tolist() == [3.0]
