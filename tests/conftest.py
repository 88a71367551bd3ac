"""Shared test set-up. Tests marked ``hardware`` run only with DNCTL_HARDWARE=1 (a real robot attached)."""
import os

import pytest
from hypothesis import settings

# Property tests draw the same examples on every run and machine (seeded tests; a failure in CI reproduces
# here). HYPOTHESIS_PROFILE=explore draws new ones, for a local search for counterexamples.
settings.register_profile("seeded", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "seeded"))


def pytest_collection_modifyitems(config, items):
    if os.environ.get("DNCTL_HARDWARE") == "1":
        return
    skip = pytest.mark.skip(reason="needs real hardware: set DNCTL_HARDWARE=1 with the robot attached")
    for item in items:
        if item.get_closest_marker("hardware"):  # the marker, not any keyword (a parametrize id) of that name
            item.add_marker(skip)
