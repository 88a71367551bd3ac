"""daemon.safety.SafetyFilter on its own: the bus clamps too, so a loop test cannot tell whose clamp it saw."""
import math

import numpy as np
import pytest

from daemon.protocol import ProtocolError, _check_value
from daemon.safety import SafetyFilter, UnsafeCommand

TAU = np.array([0.2, 0.3])


def test_the_command_is_clamped_to_tau_max_per_actuator():
    safety = SafetyFilter(TAU, rate_limit=0.0, stale_after_s=0.5)
    np.testing.assert_array_equal(safety.filter([10.0, -10.0], 0.0, 0.0), [0.2, -0.3])
    np.testing.assert_array_equal(safety.filter([0.1, -0.1], 0.0, 0.0), [0.1, -0.1])


def test_a_saturating_policy_does_not_wind_the_rate_limit_up_past_tau_max():
    # asked for +-10 Nm for a second, the filter's own last command stays at the limit, so a reversal
    # starts coming back at once
    safety = SafetyFilter(TAU, rate_limit=0.05, stale_after_s=0.5)
    for _ in range(30):
        held = safety.filter([10.0, -10.0], 0.0, 0.0)
    np.testing.assert_allclose(held, [0.2, -0.3])
    np.testing.assert_allclose(safety.filter([-10.0, 10.0], 0.0, 0.0), [0.15, -0.25])
    safety.reset()  # torque was off: from zero again
    np.testing.assert_allclose(safety.filter([10.0, -10.0], 0.0, 0.0), [0.05, -0.05])


@pytest.mark.parametrize("command, observed_at, match", [
    ([math.nan, 0.0], 0.0, "non-finite"),
    ([0.0, math.inf], 0.0, "non-finite"),
    ([0.0], 0.0, "shape"),
    ([0.0, 0.0], -0.6, "stale"),
])
def test_unsafe_commands_are_refused(command, observed_at, match):
    with pytest.raises(UnsafeCommand, match=match):
        SafetyFilter(TAU, 0.0, 0.5).filter(command, observed_at, 0.0)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_protocol_number_must_be_finite_whatever_its_range_checks(value):
    # every float argument today is range-checked too; one added without a range must still refuse NaN
    with pytest.raises(ProtocolError, match="must be finite"):
        _check_value(value, float, "x")
