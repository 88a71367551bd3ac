"""daemon.safety.SafetyFilter on its own: the bus clamps too, so a loop test cannot tell whose clamp it saw."""
import math

import numpy as np
import pytest

from daemon.protocol import ProtocolError, _check_value
from daemon.safety import SafetyFilter, UnsafeCommand

TAU = np.array([0.2, 0.3])
HOME = np.zeros(2)  # joint positions, rad


def test_the_command_is_clamped_to_tau_max_per_actuator():
    safety = SafetyFilter(TAU, rate_limit=0.0, stale_after_s=0.5)
    np.testing.assert_array_equal(safety.filter([10.0, -10.0], HOME, 0.0, 0.0), [0.2, -0.3])
    np.testing.assert_array_equal(safety.filter([0.1, -0.1], HOME, 0.0, 0.0), [0.1, -0.1])


def test_a_saturating_policy_does_not_wind_the_rate_limit_up_past_tau_max():
    # asked for +-10 Nm for a second, the filter's own last command stays at the limit, so a reversal
    # starts coming back at once
    safety = SafetyFilter(TAU, rate_limit=0.05, stale_after_s=0.5)
    for _ in range(30):
        held = safety.filter([10.0, -10.0], HOME, 0.0, 0.0)
    np.testing.assert_allclose(held, [0.2, -0.3])
    np.testing.assert_allclose(safety.filter([-10.0, 10.0], HOME, 0.0, 0.0), [0.15, -0.25])
    safety.reset()  # torque was off: from zero again
    np.testing.assert_allclose(safety.filter([10.0, -10.0], HOME, 0.0, 0.0), [0.05, -0.05])


@pytest.mark.parametrize("tau_max", [[0.2, 0.0], [0.2, -0.3], [[0.2, 0.3]]])
def test_tau_max_must_be_one_positive_limit_per_actuator(tau_max):
    # a negative limit would make the clip's bounds cross (numpy then gives the upper one, -0.3 Nm, whatever
    # was asked), a zero one is a config mistake: refused when the filter is made, not found at the motors
    with pytest.raises(ValueError, match="tau_max: expected"):
        SafetyFilter(tau_max, rate_limit=0.0, stale_after_s=0.5)


@pytest.mark.parametrize("command, observed_at, match", [
    ([math.nan, 0.0], 0.0, "non-finite"),
    ([0.0, math.inf], 0.0, "non-finite"),
    ([0.0], 0.0, "shape"),
    ([0.0, 0.0], -0.6, "stale"),
])
def test_unsafe_commands_are_refused(command, observed_at, match):
    with pytest.raises(UnsafeCommand, match=match):
        SafetyFilter(TAU, 0.0, 0.5).filter(command, HOME, observed_at, 0.0)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_protocol_number_must_be_finite_whatever_its_range_checks(value):
    # every float argument today is range-checked too; one added without a range must still refuse NaN
    with pytest.raises(ProtocolError, match="must be finite"):
        _check_value(value, float, "x")


# --- soft position limits ------------------------------------------------------------------------------
from hypothesis import given, strategies as st  # noqa: E402

from daemon.safety import PositionLimitExceeded, PositionLimits  # noqa: E402

LIMITS = PositionLimits(low=np.array([-0.5, -1.0]), high=np.array([0.5, 1.0]), margin=0.3)


def test_past_a_limit_only_torque_back_into_the_range_is_sent():
    safety = SafetyFilter(TAU, 0.0, 0.5, LIMITS)
    outside = np.array([0.6, -1.1])  # actuator 0 above its range, actuator 1 below
    np.testing.assert_array_equal(safety.filter([0.1, -0.1], outside, 0.0, 0.0), [0.0, 0.0])
    np.testing.assert_array_equal(safety.filter([-0.1, 0.1], outside, 0.0, 0.0), [-0.1, 0.1])
    np.testing.assert_array_equal(safety.filter([0.1, -0.1], [0.49, -0.99], 0.0, 0.0), [0.1, -0.1])  # inside


@pytest.mark.parametrize("position", [[0.0, np.nan], [0.0], [0.0, 0.0, 0.0]])
def test_joint_positions_must_be_finite_and_one_per_actuator(position):
    # a NaN compares as inside every range: it must not pass as a joint within its limits
    with pytest.raises(UnsafeCommand, match="joint positions"):
        SafetyFilter(TAU, 0.0, 0.5, LIMITS).filter([0.1, 0.1], position, 0.0, 0.0)


def test_position_limits_for_another_number_of_actuators_are_refused():
    # one actuator's limits would otherwise broadcast over both joints of a two-motor bus
    one = PositionLimits(low=np.array([-0.5]), high=np.array([0.5]), margin=0.3)
    with pytest.raises(ValueError, match="position limits for 1 actuators, tau_max for 2"):
        SafetyFilter(TAU, 0.0, 0.5, one)


def test_without_limits_any_position_passes():
    np.testing.assert_array_equal(SafetyFilter(TAU, 0.0, 0.5).filter([0.1, -0.1], [1e3, -1e3], 0.0, 0.0),
                                  [0.1, -0.1])


@pytest.mark.parametrize("position, match", [([0.0, -1.31], "actuator 1 is at -1.310 rad"),
                                             ([0.81, 0.0], r"actuator 0 is at \+0.810 rad.*limit \+0.500")])
def test_a_joint_carried_past_the_margin_faults(position, match):
    with pytest.raises(PositionLimitExceeded, match=match):
        SafetyFilter(TAU, 0.0, 0.5, LIMITS).filter([0.0, 0.0], position, 0.0, 0.0)
    # just inside the margin: the outward torque withheld, not a fault
    inside = np.sign(position) * (np.abs(position) - 0.02)
    outward = np.sign(position) * 0.1
    np.testing.assert_array_equal(SafetyFilter(TAU, 0.0, 0.5, LIMITS).filter(outward, inside, 0.0, 0.0), [0.0, 0.0])


def test_a_fault_from_an_extrapolated_position_says_so_and_only_for_that_joint():
    with pytest.raises(PositionLimitExceeded, match=r"actuator 0 is at about \+0.810 rad \(estimated: .*lost"):
        SafetyFilter(TAU, 0.0, 0.5, LIMITS).filter([0.0, 0.0], [0.81, 0.0], 0.0, 0.0, estimated=(0,))
    # actuator 1's reply was lost, actuator 0 was measured past its limit: quoted as measured
    with pytest.raises(PositionLimitExceeded, match=r"actuator 0 is at \+0.810 rad, more than"):
        SafetyFilter(TAU, 0.0, 0.5, LIMITS).filter([0.0, 0.0], [0.81, 0.0], 0.0, 0.0, estimated=(1,))


def test_the_rate_limit_ramps_up_again_from_the_withheld_zero():
    safety = SafetyFilter(TAU, 0.05, 0.5, LIMITS)
    for _ in range(5):
        safety.filter([0.2, 0.0], HOME, 0.0, 0.0)
    np.testing.assert_allclose(safety.filter([0.2, 0.0], [0.6, 0.0], 0.0, 0.0), [0.0, 0.0])
    np.testing.assert_allclose(safety.filter([0.2, 0.0], HOME, 0.0, 0.0), [0.05, 0.0])


def test_a_limit_reached_is_logged_once_per_excursion_and_at_most_every_10_s(caplog):
    safety = SafetyFilter(TAU, 0.0, 0.5, LIMITS)
    out, inside = [0.6, 0.0], [0.0, 0.0]
    with caplog.at_level("WARNING", logger="dnctl.safety"):
        for position, now in ((out, 0.0), ([0.7, 0.0], 0.1), (out, 0.2), (inside, 0.3), (out, 0.4), (inside, 0.5),
                              (out, 0.6), (inside, 9.0), (out, 10.1), (out, 10.2)):
            safety.filter([0.1, 0.0], position, now, now)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and all("actuator 0" in line and "withheld" in line for line in lines)
    assert "more time" not in lines[0] and lines[1].endswith("(2 more time(s) since the last such line)")


@given(command=st.lists(st.floats(-10, 10), min_size=2, max_size=2),
       position=st.tuples(st.floats(-0.79, 0.79), st.floats(-1.29, 1.29)))  # within the margin
def test_the_output_never_pushes_a_joint_further_past_its_limit(command, position):
    out = SafetyFilter(TAU, 0.0, 0.5, LIMITS).filter(command, position, 0.0, 0.0)
    position = np.array(position)
    assert np.all(np.abs(out) <= TAU)
    assert np.all(out[position > LIMITS.high] <= 0) and np.all(out[position < LIMITS.low] >= 0)


def test_limits_from_the_config_are_one_for_all_or_one_per_actuator():
    from drivers.config import MotorsConfig
    from drivers.errors import ConfigError

    config = MotorsConfig(ids=(1, 2), position_max_rad=(1.0,), position_min_rad=(-1.0, -2.0))
    both = PositionLimits.from_config(config, 2)
    np.testing.assert_array_equal(both.high, [1.0, 1.0])
    np.testing.assert_array_equal(both.low, [-1.0, -2.0])
    none = PositionLimits.from_config(MotorsConfig(), 1)
    assert none.low.tolist() == [-np.inf] and none.high.tolist() == [np.inf] and none.margin == 0.3
    # the sim's actuators are its scene's, whatever motors.ids says: counted against the bus, not the ids
    with pytest.raises(ConfigError, match="motors.position_max_rad: 2 values for 1 actuator"):
        PositionLimits.from_config(MotorsConfig(ids=(1, 2), position_max_rad=(1.0, 1.0)), 1)


@pytest.mark.parametrize("fields, match", [
    ({"position_min_rad": (1.0,), "position_max_rad": (0.5,)}, "position_min_rad: must be below"),
    ({"ids": (1, 2), "position_min_rad": (0.0,), "position_max_rad": (1.0, -1.0)}, "must be below"),
    ({"position_max_rad": (math.inf,)}, "position_max_rad: must be finite"),
    ({"ids": (1, 2), "position_max_rad": (1.0, 1.0, 1.0)}, "position_max_rad: give none"),
    ({"position_margin_rad": 0.0}, "position_margin_rad"),
])
def test_bad_position_limits_are_refused_with_their_key(fields, match):
    from drivers.config import MotorsConfig
    from drivers.errors import ConfigError

    with pytest.raises(ConfigError, match=match):
        MotorsConfig(**fields)
