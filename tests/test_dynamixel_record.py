"""The daemon's loop in RECORD mode with the Dynamixel backend on the XM430 emulator (its motor swings the
simulated rod) and the sim camera, on the real clock: a short run of the 1-minute benchmark
(bench/dynamixel_bus.py reports the figures; deadline misses are a timing figure, not asserted here)."""
import math

import numpy as np
import pytest

from bench.dynamixel_bus import record_on_emulator
from model.dataset import open_dataset


def test_record_mode_on_the_emulated_bus_writes_every_frame(tmp_path):
    # 34 ms packet timeouts, 10 tolerated errors and a 500 ms Bus Watchdog: on the shared 2-core machine the
    # emulator process can be descheduled for tens of ms, which a real motor (its own processor) never is.
    run = record_on_emulator(2.0, str(tmp_path), motors="dynamixel",
                             overrides=("motors.latency_timer_ms=16", "motors.max_consecutive_errors=10",
                                        "motors.reverse=[true]", "motors.watchdog_ms=500"))
    assert run.fault is None
    assert run.frames_planned == 60 and run.frames == 60 and run.dropped == 0
    (path,) = list(tmp_path.iterdir())
    dataset = open_dataset(path)
    # every frame in order; a gap only where the loop skipped slots (machine stalls are counted, not failed)
    segments = dataset.segments()
    assert np.all(np.diff(dataset.frame_index) > 0) and sum(b - a for a, b in segments) == 60
    assert len(segments) - 1 <= run.overruns
    assert run.joint_range[1] - run.joint_range[0] > 0.05  # random torque moved the emulated rod
    assert np.max(np.abs(dataset.command)) <= 0.2 + 1e-9
    # the recorded command is what the bus applied: whole Goal Current units of the W350's torque constant
    units = dataset.command / (4.1 / 2.3 * 0.00269)
    assert np.allclose(units, np.rint(units), atol=1e-6)
    assert dataset.metadata.clock == "realtime"
    assert dataset.metadata.motors_reverse == (True,)  # the direction connect set (Drive Mode bit 0) is kept
    assert dataset.metadata.motors_zero_offset_rad == pytest.approx((-math.pi,))  # the rig's Homing Offset
