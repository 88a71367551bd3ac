"""A CONTROL run from telemetry (tools/control_run.py): following it from a target switch or under way,
where it ends, its summary, files and figure (no daemon needed); `dnctl control-report` on the real daemon
is in test_control_daemon.py."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tools.cmd_demo import _toml_value
from tools.control_run import (ControlFollower, ControlRunError, control_figure, follow_control, save_run,
                               summarise)


class FakeTelemetry:
    """Replays (topic, message) pairs like tools.client.Telemetry.receive; None when exhausted."""

    def __init__(self, items):
        self.items = list(items)

    def receive(self, timeout_s):
        return self.items.pop(0) if self.items else None


def cycle(time, mode="CONTROL", chamfer=10.0, index=None, torque=(0.1,), overruns=0):
    return "cycle", {"time": time, "index": round(time * 30) if index is None else index, "mode": mode,
                     "chamfer": chamfer, "torque": list(torque), "plan_ms": 2.0, "loss_before": 0.2,
                     "loss_after": 0.1, "initialiser": "constant", "overruns": overruns}


def image(time, predicted=True):
    mask = np.zeros((64, 64), np.uint8)
    mask[30:34, 10:50] = 255
    return "image", {"time": time, "height": 64, "width": 64, "current": mask.tobytes(), "target": mask.tobytes(),
                     "predicted": (mask // 2).tobytes() if predicted else None}


def test_follow_control_keeps_what_follows_the_target_switch_for_the_asked_loop_time():
    period = 1 / 30
    items = [cycle(0.0, "IDLE"), image(0.0), ("event", {"kind": "mode", "time": 0.01}),
             ("event", {"kind": "target", "time": 0.02})]
    items += [cycle(0.02 + k * period) for k in range(1, 100)]
    items.insert(10, image(0.2))
    run = follow_control(FakeTelemetry(items), seconds=1.0)
    times = [c["time"] for c in run.cycles]
    assert run.start == 0.02 and times[0] > 0.02 and times[-1] >= 1.02 and times[-2] < 1.02
    assert len(run.images) == 1 and run.images[0].current.shape == (64, 64) and run.ended is None


def test_follow_control_says_so_when_no_control_telemetry_arrives():
    with pytest.raises(ControlRunError, match="no CONTROL telemetry arrived .no target switch was seen"):
        follow_control(FakeTelemetry([cycle(0.0, "IDLE")]), seconds=1.0, timeout_s=1.0)


def test_a_run_under_way_is_followed_from_its_first_control_cycle():
    follower = ControlFollower(1.0, from_target=False)
    for item in [("event", {"kind": "target", "time": 0.0}), cycle(0.1, "IDLE"), image(0.2), cycle(0.2),
                 cycle(0.3)]:
        follower.add(*item)
    assert [c["time"] for c in follower.run.cycles] == [0.2, 0.3] and not follower.done
    assert len(follower.run.images) == 0  # the image came before the first CONTROL cycle


def test_a_stop_ends_the_run_early_saying_why():
    follower = ControlFollower(10.0)
    for item in [("event", {"kind": "target", "time": 0.0}), cycle(0.1), cycle(0.2),
                 ("event", {"kind": "mode", "time": 0.25, "old": "CONTROL", "new": "IDLE", "reason": "stop"}),
                 cycle(0.3, "IDLE")]:
        follower.add(*item)
    assert follower.done and follower.run.ended == "the daemon left CONTROL for IDLE (stop)"
    assert len(follower.run.cycles) == 2


def test_silence_and_a_stopping_daemon_end_the_run():
    run = follow_control(FakeTelemetry([("event", {"kind": "target", "time": 0.0}), cycle(0.1)]), seconds=5.0)
    assert run.ended.startswith("no telemetry for")
    follower = ControlFollower(5.0)
    for item in [("event", {"kind": "target", "time": 0.0}), cycle(0.1),
                 ("event", {"kind": "stopping", "time": 0.2, "reason": "SIGTERM"})]:
        follower.add(*item)
    assert follower.done and follower.run.ended == "the daemon is stopping (SIGTERM)"


def test_the_summary_counts_lost_messages_overruns_and_where_the_chamfer_went():
    items = [("event", {"kind": "target", "time": 0.0})]
    kept = [k for k in range(1, 31) if k not in (7, 8, 20)]  # three messages lost
    items += [cycle(k / 30, chamfer=100.0 - k, overruns=k // 4) for k in kept]
    run = follow_control(FakeTelemetry(items), seconds=1.0)
    summary = summarise(run)
    assert summary.cycles == 27 and summary.lost == 3 and summary.overruns == 7
    assert summary.chamfer_first == 99.0 and summary.chamfer_min == 70.0
    assert summary.chamfer_median_second_half == float(np.median([100.0 - k for k in kept[13:]]))
    assert summary.improved == 1.0 and summary.initialisers == {"constant": 27} and summary.ended is None


def test_a_saved_run_reads_back(tmp_path):
    items = [("event", {"kind": "target", "time": 0.0})]
    for k in range(1, 31):
        items.append(cycle(k / 30, chamfer=None if k == 1 else float("nan") if k == 2 else 50.0))
        if k % 3 == 0:
            items.append(image(k / 30, predicted=k > 3))
    run = follow_control(FakeTelemetry(items), seconds=1.0)
    summary = save_run(tmp_path, run, {"model": {"horizon": 10}, "data": b"\x00"})
    lines = [json.loads(line) for line in (tmp_path / "cycles.jsonl").read_text().splitlines()]
    assert len(lines) == 30 and lines[1]["chamfer"] is None and lines[5]["chamfer"] == 50.0
    images = np.load(tmp_path / "images.npz")
    # the last cycle (1.0 s) ends the run: its image, which follows it, is not taken
    assert images["current"].shape == (9, 64, 64) and images["current"].dtype == np.uint8
    assert images["has_prediction"].tolist() == [False] + [True] * 8 and not images["predicted"][0].any()
    document = json.loads((tmp_path / "summary.json").read_text())
    assert document["cycles"] == 30 and document["model"] == {"horizon": 10} and document["images"] == 9
    assert document["chamfer_first"] is None and summary.chamfer_min == 50.0


@pytest.mark.parametrize("torque, tau_max", [((0.1,), [0.2]), ((0.1, -0.2), [0.3, 0.3])])
def test_the_control_figure_is_written(tmp_path, torque, tau_max):
    runs = []
    for name, start in (("A1", 0.0), ("A2", 2.0)):
        items = [("event", {"kind": "target", "time": start})]
        for k in range(1, 40):
            items.append(cycle(start + k / 30, chamfer=100.0 / k, torque=torque))
            if k % 3 == 0:
                items.append(image(start + k / 30))
        runs.append((name, follow_control(FakeTelemetry(items), seconds=1.0)))
    path = tmp_path / "control.png"
    control_figure(path, runs, tau_max, 10, "a title")
    assert path.stat().st_size > 10_000


def test_config_values_are_written_as_toml():
    import tomllib
    text = "\n".join(f"k{i} = {_toml_value(v)}" for i, v in enumerate([True, 3, 0.25, 'a "b" \\c', [1, 2], []]))
    assert list(tomllib.loads(text).values()) == [True, 3, 0.25, 'a "b" \\c', [1, 2], []]
