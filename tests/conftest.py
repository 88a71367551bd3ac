"""Shared test set-up. Tests marked ``hardware`` run only with DNCTL_HARDWARE=1 (a real robot attached)."""
import os

import pytest


def pytest_collection_modifyitems(config, items):
    if os.environ.get("DNCTL_HARDWARE") == "1":
        return
    skip = pytest.mark.skip(reason="needs real hardware: set DNCTL_HARDWARE=1 with the robot attached")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)
