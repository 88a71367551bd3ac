"""The demo's CONTROL stage: following telemetry from a target switch, and its figure (no daemon needed)."""
from __future__ import annotations

import numpy as np
import pytest

from tools.cmd_demo import DemoError, _toml_value, control_figure, follow_control


class FakeTelemetry:
    """Replays (topic, message) pairs like tools.client.Telemetry.receive; None when exhausted."""

    def __init__(self, items):
        self.items = list(items)

    def receive(self, timeout_s):
        return self.items.pop(0) if self.items else None


def cycle(time, mode="CONTROL", chamfer=10.0):
    return "cycle", {"time": time, "mode": mode, "chamfer": chamfer, "torque": [0.1], "plan_ms": 2.0,
                     "loss_before": 0.2, "loss_after": 0.1}


def image(time):
    mask = np.zeros((64, 64), np.uint8)
    mask[30:34, 10:50] = 255
    return "image", {"time": time, "height": 64, "width": 64, "current": mask.tobytes(), "target": mask.tobytes(),
                     "predicted": (mask // 2).tobytes()}


def test_follow_control_keeps_what_follows_the_target_switch_for_the_asked_loop_time():
    period = 1 / 30
    items = [cycle(0.0, "IDLE"), image(0.0), ("event", {"kind": "mode", "time": 0.01}),
             ("event", {"kind": "target", "time": 0.02})]
    items += [cycle(0.02 + k * period) for k in range(1, 100)]
    items.insert(10, image(0.2))
    stretch = follow_control(FakeTelemetry(items), seconds=1.0)
    times = [c["time"] for c in stretch.cycles]
    assert stretch.start == 0.02 and times[0] > 0.02 and times[-1] >= 1.02 and times[-2] < 1.02
    assert len(stretch.images) == 1 and stretch.images[0].current.shape == (64, 64)


def test_follow_control_says_so_when_no_control_telemetry_arrives():
    with pytest.raises(DemoError, match="no CONTROL telemetry"):
        follow_control(FakeTelemetry([cycle(0.0, "IDLE")]), seconds=1.0, timeout_s=1.0)


def test_the_control_figure_is_written(tmp_path):
    stretches = []
    for name, start in (("A1", 0.0), ("A2", 2.0)):
        items = [("event", {"kind": "target", "time": start})]
        for k in range(1, 40):
            items.append(cycle(start + k / 30, chamfer=100.0 / k))
            if k % 3 == 0:
                items.append(image(start + k / 30))
        stretches.append((name, follow_control(FakeTelemetry(items), seconds=1.0)))
    path = tmp_path / "control.png"
    control_figure(path, stretches, 0.2)
    assert path.stat().st_size > 10_000


def test_config_values_are_written_as_toml():
    import tomllib
    text = "\n".join(f"k{i} = {_toml_value(v)}" for i, v in enumerate([True, 3, 0.25, 'a "b" \\c', [1, 2], []]))
    assert list(tomllib.loads(text).values()) == [True, 3, 0.25, 'a "b" \\c', [1, 2], []]
