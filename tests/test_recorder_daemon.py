"""RECORD against the real daemon process on the sim: `dnctl record --minutes 6` in lockstep gives exactly
10,800 frames within the torque limits; kill -9 mid-recording keeps every frame its writer had written
and `dataset info` reports the truncation; SIGTERM loses nothing. (Real time: bench/recording.py.)"""
from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from test_daemon_support import DaemonProcess, wait_until


def dataset_info(daemon, path) -> dict:
    return json.loads(daemon.dnctl("dataset", "info", path, "--json", check=True).stdout)


@pytest.fixture(scope="module")
def lockstep():
    process = DaemonProcess(clock="lockstep").start()
    yield process
    process.cleanup()


def test_lockstep_six_minutes_is_exactly_10800_frames_within_the_limits(lockstep, tmp_path):
    started = time.monotonic()
    result = lockstep.dnctl("record", "--minutes", "6", "--out", str(tmp_path), timeout=300, check=True)
    seconds = time.monotonic() - started
    path = result.stdout.strip().splitlines()[-1]
    info = dataset_info(lockstep, path)
    print(f"lockstep 6-minute recording: {seconds:.1f} s wall")
    assert info["frames"] == 10_800 and info["gaps"] == 0 and info["dropped"] == 0
    assert info["duration_s"] == pytest.approx(360.0, abs=1e-6)
    assert max(info["max_abs_tau"]) <= 0.2 and max(info["max_abs_dtau"]) <= 0.1
    assert max(info["max_abs_tau"]) > 0.19  # the policy uses the range
    assert info["integrity"]["closed_cleanly"] and info["source"] == "rod"
    meta = json.loads((Path(path) / "meta.json").read_text())["metadata"]
    assert meta["config"]["record"]["seed"] == -1 and meta["seed"] >= 0  # the fresh seed it was drawn with
    text = lockstep.dnctl("dataset", "info", path, check=True).stdout
    assert "frames        10800" in text and "closed cleanly, intact" in text


def start_recording(daemon, out_dir) -> str:
    with daemon.client() as client:
        return client.call("record", minutes=30.0, out_dir=str(out_dir))["path"]


def recorded_frames(daemon) -> int:
    return (daemon.status()["recording"] or {}).get("frames", 0)


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_kill_9_mid_recording_keeps_every_frame_written(clock, tmp_path):
    from model.dataset import open_dataset
    daemon = DaemonProcess(clock=clock).start()
    try:
        path = start_recording(daemon, tmp_path)
        assert wait_until(lambda: recorded_frames(daemon) > 90, 60)
        old = recorded_frames(daemon)  # frames the loop had handed to the writer by now
        # ... and once the writer has them in the file (it writes each as it takes it; how far behind the loop
        # it runs depends on the machine's load, not asserted here), the kill:
        assert wait_until(lambda: len(open_dataset(path)) >= old, 60), "the writer does not write as it goes"
        daemon.process.send_signal(signal.SIGKILL)
        daemon.process.wait(30)
    finally:
        daemon.cleanup()
    dataset = open_dataset(path)
    assert len(dataset) >= old
    # Intact: every record from the first on reads back in order. The cycle index may jump where the loop
    # skipped a slot on a loaded machine (a gap, reported by dataset info), never repeat or go back.
    index = np.asarray(dataset.frame_index)
    assert index[0] == 0 and bool(np.all(np.diff(index) > 0))
    info = dataset_info(daemon, path)
    assert info["frames"] == len(dataset) and not info["integrity"]["closed_cleanly"]
    assert "not closed cleanly" in info["integrity"]["description"]


def test_sigterm_mid_recording_loses_nothing(tmp_path):
    from model.dataset import open_dataset
    daemon = DaemonProcess(clock="realtime").start()
    try:
        path = start_recording(daemon, tmp_path)
        assert wait_until(lambda: recorded_frames(daemon) > 60, 60)
        made = recorded_frames(daemon)
        assert daemon.signal(signal.SIGTERM) == 0
    finally:
        daemon.cleanup()
    dataset = open_dataset(path)
    info = dataset_info(daemon, path)
    assert info["integrity"]["closed_cleanly"] and info["integrity"]["torn_bytes"] == 0
    assert dataset.closed["frames"] == len(dataset) == dataset.summary.submitted >= made
    assert info["dropped"] == 0  # a gap here would be a skipped slot (overrun), which is timing, not loss
