"""A CONTROL run from telemetry (tools/control_run.py): following it from a target switch or under way,
where it ends, its summary, files and figure (no daemon needed); `dnctl control-report` on the real daemon
is in test_control_daemon.py."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tools.control_run import (ControlFollower, ControlRunError, RunSetting, control_figure, follow,
                               follow_control, save_run, summarise)

PERIOD = 1 / 30


class FakeTelemetry:
    """Replays (topic, message) pairs like tools.client.Telemetry.receive; None when exhausted."""

    def __init__(self, items):
        self.items = list(items)

    def receive(self, timeout_s):
        return self.items.pop(0) if self.items else None


def cycle(index, mode="CONTROL", chamfer=10.0, torque=(0.1,), overruns=0):
    return "cycle", {"time": index * PERIOD, "index": index, "mode": mode, "chamfer": chamfer,
                     "torque": list(torque), "plan_ms": 2.0, "loss_before": 0.2, "loss_after": 0.1,
                     "initialiser": "constant", "overruns": overruns}


def image(index, predicted=True):
    mask = np.zeros((64, 64), np.uint8)
    mask[30:34, 10:50] = 255
    return "image", {"time": index * PERIOD, "index": index, "height": 64, "width": 64, "current": mask.tobytes(),
                     "target": mask.tobytes(), "predicted": (mask // 2).tobytes() if predicted else None}


def event(kind, index, **keys):
    # an event is stamped with the cycle about to run and the clock a little after its deadline
    return "event", {"kind": kind, "index": index, "time": index * PERIOD + 0.001, **keys}


def test_a_run_from_a_target_switch_starts_with_the_cycle_the_switch_named():
    items = [cycle(0, "IDLE"), image(0), event("mode", 1, old="IDLE", new="CONTROL"), event("target", 1)]
    items += [cycle(k) for k in range(1, 100)]
    items.insert(10, image(9))
    run = follow_control(FakeTelemetry(items), seconds=1.0, rate_hz=30)
    # the cycle that took the new target is the first; 1 s at 30 Hz is 30 cycles, as a recording's frames
    assert run.start_index == 1 and [c["index"] for c in run.cycles] == list(range(1, 31))
    assert len(run.images) == 1 and run.images[0].current.shape == (64, 64) and run.ended is None


def test_no_control_telemetry_is_an_error_saying_what_was_seen():
    with pytest.raises(ControlRunError, match=r"no CONTROL telemetry arrived \(no telemetry for 5 s\)"):
        follow_control(FakeTelemetry([cycle(0, "IDLE")]), seconds=1.0, rate_hz=30)


def test_a_missed_target_event_falls_back_to_the_status_after_the_switch():
    follower = ControlFollower(1.0, 30)
    follower.switch_no_later_than(5)
    for k in range(3, 9):  # the subscription connected late: no target event
        follower.add(*cycle(k))
    assert follower.run.start_index == 5 and [c["index"] for c in follower.run.cycles] == [5, 6, 7, 8]


def test_without_a_start_the_follower_gives_up_instead_of_waiting_forever():
    class Endless:
        def receive(self, timeout_s):
            return cycle(1)  # CONTROL cycles of a run it never saw start

    follower = ControlFollower(1.0, 30)
    follow(Endless(), follower, start_timeout_s=0.05)
    assert follower.done and follower.run.ended == "no CONTROL run started within 0.05 s"


def test_a_run_under_way_is_followed_from_its_first_control_cycle():
    follower = ControlFollower(1.0, 30, from_target=False)
    for item in [cycle(1, "IDLE"), image(1), cycle(2), image(2), cycle(3)]:
        follower.add(*item)
    assert [c["index"] for c in follower.run.cycles] == [2, 3] and not follower.done
    assert [i.time for i in follower.run.images] == [2 * PERIOD]


def test_a_stop_ends_the_run_early_saying_why():
    follower = ControlFollower(10.0, 30)
    for item in [event("target", 1), cycle(1), cycle(2), event("mode", 3, old="CONTROL", new="IDLE", reason="stop"),
                 cycle(3, "IDLE")]:
        follower.add(*item)
    assert follower.done and follower.run.ended == "the daemon left CONTROL for IDLE (stop)"
    assert len(follower.run.cycles) == 2


def test_another_target_switch_ends_the_run():
    follower = ControlFollower(10.0, 30)
    for item in [event("target", 1), cycle(1), cycle(2), event("target", 3), cycle(3)]:
        follower.add(*item)
    assert follower.done and follower.run.ended.startswith("the target was switched")
    assert len(follower.run.cycles) == 2


def test_silence_and_a_stopping_daemon_end_the_run():
    run = follow_control(FakeTelemetry([event("target", 1), cycle(1)]), seconds=5.0, rate_hz=30)
    assert run.ended == "no telemetry for 5 s"
    follower = ControlFollower(5.0, 30)
    for item in [event("target", 1), cycle(1), event("stopping", 2, reason="SIGTERM")]:
        follower.add(*item)
    assert follower.done and follower.run.ended == "the daemon is stopping (SIGTERM)"


def test_the_summary_counts_lost_messages_overruns_and_where_the_chamfer_went():
    kept = [k for k in range(1, 31) if k not in (7, 8, 20)]  # three messages lost
    items = [event("target", 1)] + [cycle(k, chamfer=100.0 - k, overruns=k // 4) for k in kept]
    summary = summarise(follow_control(FakeTelemetry(items), seconds=1.0, rate_hz=30))
    assert summary.cycles == 27 and summary.lost == 3 and summary.overruns == 7
    assert summary.chamfer_first == 99.0 and summary.chamfer_min == 70.0
    assert summary.chamfer_median_second_half == float(np.median([100.0 - k for k in kept[13:]]))
    assert summary.improved == 1.0 and summary.initialisers == {"constant": 27} and summary.ended is None


def setting(size=64):
    return RunSetting(model_path="/m/rod_T10.pt", horizon=10, method="mixed", camera="sim", motors="sim", scene="rod",
                      tau_max=(0.2,), rate_hz=30.0, image_size=size, target_png=None, seconds_asked=1.0,
                      weights_sha256="ab" * 32)


def test_a_saved_run_reads_back(tmp_path):
    items = [event("target", 1)]
    for k in range(1, 32):
        items.append(cycle(k, chamfer=None if k == 1 else float("nan") if k == 2 else 50.0))
        if k % 3 == 0:
            items.append(image(k, predicted=k > 3))
    run = follow_control(FakeTelemetry(items), seconds=1.0, rate_hz=30)
    summary = save_run(tmp_path, run, setting())
    lines = [json.loads(line) for line in (tmp_path / "cycles.jsonl").read_text().splitlines()]
    assert len(lines) == 30 and lines[0]["chamfer"] is None and lines[1]["chamfer"] is None
    assert lines[5]["chamfer"] == 50.0
    images = np.load(tmp_path / "images.npz")
    # the last cycle (index 30) ends the run: its image, which follows it, is not taken
    assert images["current"].shape == (9, 64, 64) and images["current"].dtype == np.uint8
    assert images["has_prediction"].tolist() == [False] + [True] * 8 and not images["predicted"][0].any()
    document = json.loads((tmp_path / "summary.json").read_text())
    assert document["cycles"] == 30 and document["horizon"] == 10 and document["images"] == 9
    assert document["weights_sha256"] == "ab" * 32
    assert document["chamfer_first"] is None and summary.chamfer_min == 50.0 and document["start_index"] == 1


def test_a_run_without_images_still_writes_an_empty_images_file(tmp_path):
    run = follow_control(FakeTelemetry([event("target", 1), cycle(1), cycle(2)]), seconds=1.0, rate_hz=30)
    save_run(tmp_path, run, setting(size=32))
    images = np.load(tmp_path / "images.npz")
    assert images["current"].shape == (0, 32, 32) and images["time"].shape == (0,)


@pytest.mark.parametrize("torque, tau_max", [((0.1,), [0.2]), ((0.1, -0.2), [0.3, 0.3])])
def test_the_control_figure_is_written(tmp_path, torque, tau_max):
    runs = []
    for name, first in (("A1", 1), ("A2", 70)):
        items = [event("target", first)]
        for k in range(first, first + 40):
            items.append(cycle(k, chamfer=100.0 / (k - first + 1), torque=torque))
            if k % 3 == 0:
                items.append(image(k))
        runs.append((name, follow_control(FakeTelemetry(items), seconds=1.0, rate_hz=30)))
    path = tmp_path / "control.png"
    control_figure(path, runs, tau_max, 10, "a title")
    assert path.stat().st_size > 10_000


def test_the_run_setting_of_an_older_daemon_says_what_it_lacks():
    """A daemon without model.method in status gives a setting whose method is None (not the text "None")
    and without model.weights_sha256 one whose digest is None;
    one without image_size cannot be followed, and says so instead of failing on int(None)."""
    from tests.test_status_reply import model_map, wire_status
    from tools.control_run import ControlRunError, RunSetting
    from tools.status_reply import StatusReply

    # which weights ran goes into summary.json with the rest of the setting
    current = RunSetting.from_status(StatusReply.from_wire(wire_status(model=model_map())), None, 5.0)
    assert current.weights_sha256 == "ab" * 32
    model = model_map()
    del model["method"], model["weights_sha256"]
    setting = RunSetting.from_status(StatusReply.from_wire(wire_status(model=model)), None, 5.0)
    assert setting.method is None and setting.image_size == 64 and setting.horizon == 5
    assert setting.weights_sha256 is None
    older = wire_status(model=model_map())
    del older["image_size"]
    with pytest.raises(ControlRunError, match="no image_size"):
        RunSetting.from_status(StatusReply.from_wire(older), None, 5.0)
