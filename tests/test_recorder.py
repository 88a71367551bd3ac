"""RECORD mode parts: RandomTorque limits and seeding, the Recorder's queue, drops, summary, kill -9 and SIGTERM."""
from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from drivers.clock import LockstepClock
from daemon.config import Config, RecordConfig, load_config
from drivers.errors import ConfigError
from daemon.recorder import Recorder, describe_recording, record_limits
from drivers.excitation import RandomTorque
from model.recording_metadata import RecordingMetadata
from model import recording_writer
from model.dataset import open_dataset
from model.recording_format import DatasetError
from tests.test_dataset import make_record


@pytest.mark.parametrize("tau_max,dtau", [([0.2], 0.1), ([0.3, 0.3], 0.1), ([0.2, 0.5], [0.05, 0.2])])
def test_random_torque_stays_inside_both_limits(tau_max, dtau):
    policy = RandomTorque(tau_max, dtau, seed=3)
    torques = np.array([policy.next() for _ in range(5000)])
    assert torques.shape == (5000, len(tau_max))
    assert np.all(np.abs(torques) <= np.asarray(tau_max) + 1e-12)
    steps = np.abs(np.diff(np.vstack([np.zeros(len(tau_max)), torques]), axis=0))
    assert np.all(steps <= np.broadcast_to(dtau, steps.shape[1:]) + 1e-12)
    # it explores: uses most of the range and reaches both ends
    assert np.all(torques.max(axis=0) > 0.9 * np.asarray(tau_max))
    assert np.all(torques.min(axis=0) < -0.9 * np.asarray(tau_max))


def test_random_torque_is_seeded_and_resets():
    a, b, c = RandomTorque([0.2], 0.1, seed=1), RandomTorque([0.2], 0.1, seed=1), RandomTorque([0.2], 0.1, 2)
    first = [a.next() for _ in range(50)]
    np.testing.assert_array_equal(first, [b.next() for _ in range(50)])
    assert not np.array_equal(first, [c.next() for _ in range(50)])
    a.reset()
    np.testing.assert_array_equal(first, [a.next() for _ in range(50)])


def test_random_torque_on_a_resolution_grid_survives_rounding():
    q = 1.7826 * 0.00269  # one XM430-W350 current unit, in Nm
    policy = RandomTorque([0.2], 0.1, seed=0, resolution=q)
    torques = np.array([policy.next() for _ in range(5000)])[:, 0]
    applied = np.round(torques / q) * q  # what a motor rounding to the nearest unit applies
    assert np.abs(applied).max() <= 0.2 and np.abs(np.diff(applied)).max() <= 0.1
    assert np.abs(applied).max() > 0.19
    with pytest.raises(ValueError):
        RandomTorque([0.0], 0.1, seed=0)
    with pytest.raises(ValueError):
        RandomTorque([0.2], 0.001, seed=0, resolution=q)


def test_record_limits_and_metadata():
    config = Config()
    tau, dtau = record_limits(config, [0.3, 0.3])
    np.testing.assert_array_equal(tau, [0.3, 0.3])
    assert dtau == pytest.approx(config.record.dtau_max)
    tau, _ = record_limits(load_config(None, ["record.tau_max=0.1"]), [0.2])
    np.testing.assert_array_equal(tau, [0.1])
    tau, _ = record_limits(load_config(None, ["record.tau_max=0.5"]), [0.2])  # never past the motors' limit
    np.testing.assert_array_equal(tau, [0.2])
    meta = describe_recording(config, "rod", seed=7, tau_max=(0.2,))
    assert (meta.source, meta.seed, meta.tau_max, meta.rate_hz) == ("rod", 7, (0.2,), config.daemon.rate_hz)
    assert meta.config["perception"]["roi"] == [80, 0, 480, 480]
    assert meta.perception == config.perception and "numpy" in meta.versions


def test_recorder_writes_every_submitted_record(tmp_path):
    recorder = Recorder(tmp_path / "rec", RecordingMetadata(source="test"), RecordConfig()).start()
    assert all(recorder.submit(make_record(i)) for i in range(100))
    summary = recorder.stop()
    assert (summary.frames, summary.dropped, summary.gaps, summary.error) == (100, 0, 0, "")
    assert summary.duration_s == pytest.approx(99 / 30)
    assert recorder.stop() is summary  # idempotent
    ds = open_dataset(tmp_path / "rec")
    assert len(ds) == 100 and list(ds.frame_index) == list(range(100))
    assert ds.info().integrity.closed_cleanly and ds.summary.submitted == 100
    assert not recorder.submit(make_record(100))  # after stop: refused and counted
    assert recorder.dropped == 1


def gate_the_writer(monkeypatch) -> threading.Event:
    """Make every DatasetWriter.append wait until the returned event is set (a slow or hung disk)."""
    gate = threading.Event()
    original = recording_writer.DatasetWriter.append

    def gated_append(self, record, dropped=0):
        gate.wait()
        original(self, record, dropped)

    monkeypatch.setattr(recording_writer.DatasetWriter, "append", gated_append)
    return gate


def test_overflow_is_counted_never_silent(tmp_path, monkeypatch):
    gate = gate_the_writer(monkeypatch)
    recorder = Recorder(tmp_path / "rec", RecordingMetadata(), RecordConfig(queue_frames=8)).start()
    accepted = [recorder.submit(make_record(i)) for i in range(50)]
    assert accepted.count(False) >= 50 - 9 and recorder.status().dropped == accepted.count(False)
    gate.set()
    while recorder.status().queued:
        time.sleep(0.01)
    assert recorder.submit(make_record(60))
    summary = recorder.stop()
    assert summary.dropped == accepted.count(False) and summary.frames == accepted.count(True) + 1
    info = open_dataset(tmp_path / "rec").info()
    assert info.dropped == summary.dropped and info.frames == summary.frames
    assert info.gaps >= 1  # dropped records leave a hole in frame_index


def test_a_writer_stuck_with_its_queue_full_is_a_failure_and_what_it_wrote_stays(tmp_path, monkeypatch):
    # Before, a stalled disk left the robot driven by random torque for the whole recording, every frame
    # dropped, and said so only at stop.
    from daemon import recorder as recorder_module
    # 1 s: the 19 submits below must all come before it, even on a loaded machine that pauses the test
    monkeypatch.setattr(recorder_module, "WRITER_STALL_S", 1.0)
    gate = gate_the_writer(monkeypatch)
    recorder = Recorder(tmp_path / "rec", RecordingMetadata(), RecordConfig(queue_frames=8)).start()
    assert recorder.submit(make_record(0))
    deadline = time.monotonic() + 10
    while recorder.status().queued and time.monotonic() < deadline:  # the writer holds it, stuck at the gate
        time.sleep(0.001)
    accepted = 1 + sum(recorder.submit(make_record(i)) for i in range(1, 20))  # the queue fills: drops begin
    assert accepted == 9
    assert recorder.failure() == ""  # full for less than WRITER_STALL_S: a slow disk, not yet a stuck one
    time.sleep(1.1)
    assert not recorder.submit(make_record(20))
    assert "the writer took no record for" in recorder.failure() and "queue of 8 frames full" in recorder.failure()
    gate.set()  # the disk comes back: what was queued is written and the recording closes readable
    summary = recorder.stop()
    ds = open_dataset(tmp_path / "rec")
    assert len(ds) == accepted == summary.frames and ds.info().integrity.closed_cleanly
    assert "the writer took no record" in summary.error


def test_a_writer_hung_at_stop_still_closes_the_recording_once_it_is_released(tmp_path, monkeypatch):
    gate = gate_the_writer(monkeypatch)
    recorder = Recorder(tmp_path / "rec", RecordingMetadata(), RecordConfig(queue_frames=8, fsync_s=0.05)).start()
    accepted = sum(recorder.submit(make_record(i)) for i in range(20))
    summary = recorder.stop(timeout_s=0.3)  # the queue is full and the writer hung: stop() gives up, bounded
    assert "did not finish" in summary.error
    gate.set()  # the writer comes back: it must write what it took, notice the stop and close
    recorder._thread.join(10)
    assert not recorder._thread.is_alive()
    ds = open_dataset(tmp_path / "rec")
    assert ds.info().integrity.closed_cleanly and len(ds) == accepted


def test_an_unexpected_writer_error_ends_the_recording_with_its_reason(tmp_path, monkeypatch):
    def broken_append(self, record, dropped=0):
        raise ValueError("bad array")

    monkeypatch.setattr(recording_writer.DatasetWriter, "append", broken_append)
    recorder = Recorder(tmp_path / "rec", RecordingMetadata(), RecordConfig(fsync_s=0.05)).start()
    assert recorder.submit(make_record(0))
    for _ in range(500):  # the writer thread takes the record and fails
        if recorder.failure():
            break
        time.sleep(0.01)
    assert recorder.failure() == "ValueError: bad array"
    assert not recorder.submit(make_record(1))
    summary = recorder.stop()
    assert summary.error == "ValueError: bad array" and summary.frames == 0
    assert summary.dropped == 2  # the record the writer failed on, and the one refused after
    assert not recorder._thread.is_alive()


def test_recorder_refuses_an_existing_recording_and_bad_records(tmp_path):
    first = Recorder(tmp_path / "rec", RecordingMetadata(), RecordConfig()).start()
    first.submit(make_record(0))
    assert first.stop().frames == 1  # written and closed: its thread and lock gone before the next test
    with pytest.raises(DatasetError, match="never overwritten"):
        Recorder(tmp_path / "rec", RecordingMetadata(), RecordConfig()).start()
    recorder = Recorder(tmp_path / "two", RecordingMetadata(), RecordConfig()).start()
    assert recorder.submit(make_record(0, m=2))
    assert not recorder.submit(make_record(1, m=3))  # a different M: refused, reported
    summary = recorder.stop()
    assert "position" in summary.error and summary.dropped == 1 and summary.frames == 1


CHILD = textwrap.dedent("""
    import signal, sys, time
    from daemon.config import RecordConfig
    from daemon.recorder import Recorder
    from model.recording_metadata import RecordingMetadata
    from tests.test_dataset import make_record
    stopping = []
    signal.signal(signal.SIGTERM, lambda *a: stopping.append(1))
    recorder = Recorder(sys.argv[1], RecordingMetadata(source="child"), RecordConfig(fsync_s=1.0)).start()
    start, i = time.monotonic(), 0
    while not stopping:
        recorder.submit(make_record(i))
        print(i, recorder.status().written, flush=True)
        i += 1
        time.sleep(max(0.0, start + i / 30 - time.monotonic()))
    summary = recorder.stop()
    print("stopped", summary.frames, summary.dropped, flush=True)
""")


def run_child(path, written: int = 0):
    """The child recording at 30 Hz, once it has submitted 60 records (2 s) and its writer has written
    ``written`` (however long that takes: a loaded machine is slower, not wrong): (child, the last record
    number it printed, how many its writer had written then)."""
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True)
    last, done = -1, 0
    while last < 60 or done < written:
        last, done = map(int, child.stdout.readline().split())
        assert last < 30 * 60, f"the writer wrote {done} of {last + 1} records in a minute"
    return child, last, done


def test_kill_9_loses_only_the_records_still_queued(tmp_path):
    # Each record goes to the file with one os.write as the writer takes it (not at stop() or at an fsync):
    # whatever it had written when the process is killed is there. How far behind the child the writer runs
    # (in steady state a few records) depends on the machine's load: not asserted here.
    child, last, written = run_child(tmp_path / "rec", written=60)
    child.send_signal(signal.SIGKILL)
    child.wait(10)
    ds = open_dataset(tmp_path / "rec")
    assert list(ds.frame_index) == list(range(len(ds)))  # intact and contiguous from frame 0
    assert len(ds) >= written >= 60  # every record written before the kill is there
    info = ds.info()
    assert not info.integrity.closed_cleanly and "not closed cleanly" in info.integrity.describe()


def test_sigterm_loses_nothing(tmp_path):
    child, last, _ = run_child(tmp_path / "rec")
    child.send_signal(signal.SIGTERM)
    out, _ = child.communicate(timeout=20)
    *progress, final = out.splitlines()
    word, frames, dropped = final.split()
    submitted = (int(progress[-1].split()[0]) if progress else last) + 1
    assert word == "stopped" and child.returncode == 0 and int(dropped) == 0 and int(frames) == submitted
    ds = open_dataset(tmp_path / "rec")
    assert len(ds) == submitted and ds.info().integrity.closed_cleanly


def test_each_recording_draws_a_fresh_seed_unless_one_is_configured():
    from daemon.recorder import make_random_torque
    fresh = [make_random_torque(Config(), [0.2], ("XM430-W350",)) for _ in range(2)]
    assert fresh[0].seed != fresh[1].seed and min(p.seed for p in fresh) >= 0  # 2^-31 to be equal by chance
    assert not np.array_equal([fresh[0].next() for _ in range(20)], [fresh[1].next() for _ in range(20)])
    fixed = [make_random_torque(load_config(None, ["record.seed=7"]), [0.2], ("XM430-W350",)) for _ in range(2)]
    assert fixed[0].seed == fixed[1].seed == 7
    assert np.array_equal([fixed[0].next() for _ in range(20)], [fixed[1].next() for _ in range(20)])
    with pytest.raises(ConfigError, match="seed"):
        load_config(None, ["record.seed=-2"])


def test_make_random_torque_from_the_config_keeps_the_applied_limits():
    from daemon.recorder import make_random_torque, torque_resolution
    config = Config()
    q = torque_resolution(config.motors, ("XM430-W350",))
    assert q[0] == pytest.approx(4.1 / 2.3 * 0.00269)
    policy = make_random_torque(config, [0.2], ("XM430-W350",))
    torques = np.array([policy.next() for _ in range(3000)])[:, 0]
    np.testing.assert_array_equal(policy.tau_max, [0.2])
    assert np.abs(torques).max() <= 0.2 and np.abs(torques).max() > 0.19  # the draws themselves, unclipped
    applied = np.rint(torques / q[0]) * q[0]  # on the grid already: rounding changes nothing
    np.testing.assert_allclose(applied, torques, atol=1e-12)
    assert np.abs(np.diff(applied)).max() <= 0.1 + 1e-12
    continuous = make_random_torque(load_config(None, ["record.quantise=false"]), [0.3, 0.3],
                                    ("XM430-W210", "XM430-W210"))
    assert continuous.num_actuators == 2 and not np.any(continuous.resolution)


def test_a_directory_the_daemon_cannot_write_is_refused_naming_its_user_and_the_fix(tmp_path, monkeypatch):
    # Under systemd the daemon is user dnctl; a directory the operator made is theirs (dnctl experiment --out).
    import grp
    import os
    import pwd
    from types import SimpleNamespace

    from daemon.recording import RecordingFactory

    loop = SimpleNamespace(clock=LockstepClock())
    factory = RecordingFactory(load_config(None, []), loop, "sim")
    monkeypatch.setattr(os, "access", lambda path, mode: False)  # as for another user (the suite may be root)
    with pytest.raises(PermissionError) as refused:
        factory.create(1.0, str(tmp_path / "mine"))
    message = str(refused.value)
    user, group = pwd.getpwuid(os.geteuid()).pw_name, grp.getgrgid(os.getegid()).gr_name
    assert f"not writable by the daemon, which runs as user {user}" in message
    assert f"`chgrp {group} {tmp_path / 'mine'} && chmod g+rwxs {tmp_path / 'mine'}`" in message


def test_a_directory_that_cannot_be_made_names_the_nearest_one_that_exists(tmp_path, monkeypatch):
    import pathlib
    from types import SimpleNamespace

    from daemon.recording import RecordingFactory

    def refuse(self, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(self))

    loop = SimpleNamespace(clock=LockstepClock())
    factory = RecordingFactory(load_config(None, []), loop, "sim")
    monkeypatch.setattr(pathlib.Path, "mkdir", refuse)
    with pytest.raises(PermissionError) as refused:
        factory.create(1.0, str(tmp_path / "a" / "b" / "c"))
    assert refused.value.filename == str(tmp_path) and "chgrp" in str(refused.value)


def test_a_file_where_the_directory_goes_is_named_a_file_not_a_directory(tmp_path):
    from types import SimpleNamespace

    from daemon.recording import RecordingFactory

    factory = RecordingFactory(load_config(None, []), SimpleNamespace(clock=LockstepClock()), "sim")
    blocker = tmp_path / "passwd"
    blocker.write_text("root:x:0:0")
    with pytest.raises(NotADirectoryError) as itself:  # mkdir says "File exists"
        factory.create(1.0, str(blocker))
    assert itself.value.strerror == "it is a file, not a directory" and itself.value.filename == str(blocker)
    with pytest.raises(NotADirectoryError) as above:  # mkdir says "Not a directory", naming neither
        factory.create(1.0, str(blocker / "sub"))
    assert above.value.strerror == f"{blocker} is a file, not a directory"


def test_a_failed_fsync_does_not_count_a_record_already_written_as_lost(tmp_path, monkeypatch):
    calls = []
    real_sync = recording_writer.DatasetWriter.sync

    def sync_fails_once_frames_are_written(self):
        calls.append(self.frames)
        if self.frames >= 4:
            raise OSError(5, "Input/output error")
        real_sync(self)

    monkeypatch.setattr(recording_writer.DatasetWriter, "sync", sync_fails_once_frames_are_written)
    ticks = iter(range(0, 10_000))  # the writer's clock: a second passes between any two looks, a sync is due
    monkeypatch.setattr(recording_writer, "time", SimpleNamespace(monotonic=lambda: float(next(ticks))))
    recorder = Recorder(tmp_path / "rec", RecordingMetadata(source="test"), RecordConfig()).start()
    for i in (0, 1, 2, 10, 11, 12, 13, 14, 15, 16):  # a gap after frame 2
        recorder.submit(make_record(i))
    summary = recorder.stop()
    on_disk = open_dataset(tmp_path / "rec")
    assert "Input/output error" in summary.error
    assert summary.frames == len(on_disk) == 4 and summary.frames + summary.dropped == 10  # 4 written, 6 lost
    assert list(on_disk.frame_index) == [0, 1, 2, 10]  # ... and the summary describes those four
    assert summary.gaps == 1 and summary.duration_s == pytest.approx(10 / 30, abs=1e-3)  # rounded to 0.1 ms


def test_a_recording_whose_writer_failed_is_not_complete(tmp_path):
    # The loop hands over the last frame and ends the recording as complete; the writer may still fail on
    # frames in its queue (a full disk): what is on disk decides.
    from daemon.recorder import RecordingSummary
    from daemon.recording import RecordSession

    class FailedWriter:
        def stop(self):
            return RecordingSummary(str(tmp_path), 42, 3, 1.4, 0, "no space left on device")

    session = RecordSession(str(tmp_path), 45, None, FailedWriter(), None, progress_every=30)
    result, _ = session.close(complete=True)
    assert not result.complete and result.frames == 42
