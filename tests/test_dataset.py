"""Recordings: round trip, numpy-only reading, torn-tail repair, corrupt records, segments and info."""
from __future__ import annotations

import dataclasses
import json
import os
import zlib

import numpy as np
import pytest

from model.config import PerceptionConfig
from model.dataset import open_dataset
from model.recording_format import LOG_FILE, MAGIC, META_FILE, CloseSummary, DatasetError, FrameRecord, RecordLayout
from model.recording_metadata import RecordingMetadata
from model.recording_writer import DatasetWriter

S = 16


def make_record(i: int, m: int = 2, depth: bool = False, seed: int = 0) -> FrameRecord:
    rng = np.random.default_rng(seed + i)
    return FrameRecord(
        frame_index=i, timestamp=i / 30, frame_number=100 + i,
        binary=(rng.random((S, S)) > 0.5).astype(np.uint8),
        flow=rng.uniform(-1, 1, (2, S, S)).astype(np.float32),
        depth=rng.random((S, S)).astype(np.float32) if depth else None,
        grey=rng.integers(0, 256, (S, S), dtype=np.uint8),
        position=rng.normal(size=m), velocity=rng.normal(size=m), joint_torque=rng.normal(size=m) * 0.1,
        state_timestamp=i / 30 + 0.001, command=np.full(m, 0.01 * (i % 7)), command_timestamp=i / 30 + 0.002)


def write(path, indices, m=2, depth=False, close=True, metadata=None, background=None):
    layout = RecordLayout(num_actuators=m, size=S, use_depth=depth)
    writer = DatasetWriter(path, layout, metadata or RecordingMetadata(source="test"), background=background).open()
    for i in indices:
        writer.append(make_record(i, m, depth), dropped=0)
    if close:
        writer.close(CloseSummary(dropped=0, gaps=0, error="", submitted=len(indices)))
    return writer


@pytest.mark.parametrize("camera_numbers, segments", [
    ([100, 101, 102, 104, 105, 106], [(0, 3), (3, 6)]),  # the camera skipped a frame between slots 2 and 3
    ([100, 102, 104, 106, 108, 110], [(0, 6)]),  # a camera at twice the loop's rate: its usual step is 2
    ([100, 102, 104, 105, 107, 109], [(0, 3), (3, 6)]),  # ... and one slot whose frame came a frame early
    ([100, 101, 102, 3, 4, 5], [(0, 3), (3, 6)]),  # the camera reconnected: its counter began again
])
def test_a_frame_the_camera_skipped_is_a_gap_though_every_loop_slot_is_there(tmp_path, camera_numbers, segments):
    import dataclasses
    layout = RecordLayout(num_actuators=2, size=S)
    writer = DatasetWriter(tmp_path / "rec", layout, RecordingMetadata(source="test")).open()
    for i, number in enumerate(camera_numbers):
        writer.append(dataclasses.replace(make_record(i), frame_number=number), dropped=0)
    writer.close(CloseSummary(dropped=0, gaps=0, error="", submitted=len(camera_numbers)))
    ds = open_dataset(tmp_path / "rec")
    assert list(ds.frame_index) == list(range(6)) and ds.segments() == segments
    assert ds.info().gaps == len(segments) - 1 and ds.info().missing_frames == 0


@pytest.mark.parametrize("depth", [False, True])
def test_round_trip_every_field(tmp_path, depth):
    background = np.full((S, S), 7, np.uint8)
    metadata = RecordingMetadata(source="rod", config={"daemon": {"rate_hz": 30.0}},
                                 perception=PerceptionConfig(size=32, roi=(0, 0, 0, 0)), rate_hz=30.0,
                                 tau_max=(0.2, 0.2, 0.3), dtau_max=(0.1,), seed=7, frames_planned=20,
                                 minutes=0.01, actuator_models=("XM430-W350",) * 3,
                                 motors_reverse=(False, True, False), camera_has_depth=depth,
                                 clock="lockstep", background_captured=False, versions={"numpy": "2"})
    write(tmp_path / "rec", range(20), m=3, depth=depth, metadata=metadata, background=background)
    ds = open_dataset(tmp_path / "rec")
    assert len(ds) == 20
    assert ds.metadata == metadata
    np.testing.assert_array_equal(ds.background, background)
    for i in (0, 7, 19):
        expected = make_record(i, 3, depth)
        np.testing.assert_array_equal(ds.binary[i], expected.binary)
        np.testing.assert_array_equal(ds.grey[i], expected.grey)
        np.testing.assert_allclose(ds.flow[i], expected.flow, atol=1e-3)  # stored as float16
        np.testing.assert_array_equal(ds.position[i], expected.position)
        np.testing.assert_array_equal(ds.velocity[i], expected.velocity)
        np.testing.assert_array_equal(ds.joint_torque[i], expected.joint_torque)
        np.testing.assert_array_equal(ds.command[i], expected.command)
        assert ds.timestamp[i] == expected.timestamp and ds.frame_index[i] == i
        assert ds.frame_number[i] == 100 + i
        if depth:
            np.testing.assert_allclose(ds.depth[i], expected.depth, atol=1e-3)
    assert (ds.depth is None) == (not depth)
    assert ds.binary.shape == (20, S, S) and ds.flow.shape == (20, 2, S, S) and ds.command.shape == (20, 3)
    info = ds.info()
    assert info.frames == 20 and info.gaps == 0 and info.integrity.closed_cleanly
    assert info.integrity.describe() == "closed cleanly, intact"
    with pytest.raises(ValueError):
        ds.binary[0, 0, 0] = 1  # read-only


def test_readable_with_numpy_alone_as_documented(tmp_path):
    write(tmp_path / "rec", range(5))
    meta = json.loads((tmp_path / "rec" / "meta.json").read_text())
    layout = meta["layout"]
    dtype = np.dtype([tuple(h) for h in layout["header"]] + [(n, d, tuple(s)) for n, d, s in layout["fields"]])
    assert dtype.itemsize == layout["record_bytes"]
    records = np.fromfile(tmp_path / "rec" / "frames.log", dtype=dtype)
    assert len(records) == 5 and np.all(records["magic"] == b"DNFR")
    raw = (tmp_path / "rec" / "frames.log").read_bytes()
    n = layout["record_bytes"]
    assert all(zlib.crc32(raw[i * n + 12:(i + 1) * n]) == records["crc"][i] for i in range(5))
    np.testing.assert_array_equal(records["binary"][3], make_record(3).binary)


def test_torn_tail_is_cut_off_and_reported(tmp_path):
    path = tmp_path / "rec"
    write(path, range(10), close=False)._release()  # as after kill -9: no closed.json
    log = path / LOG_FILE
    record_bytes = RecordLayout(2, S).record_bytes
    with open(log, "ab") as handle:
        handle.write(MAGIC + b"\x00" * (record_bytes // 2))  # half a record
    ds = open_dataset(path)
    assert len(ds) == 10
    integrity = ds.integrity
    assert not integrity.closed_cleanly and integrity.repaired
    assert integrity.torn_bytes == 4 + record_bytes // 2 and integrity.torn_records == 1
    assert "not closed cleanly" in integrity.describe() and "cut off" in integrity.describe()
    assert log.stat().st_size == 10 * record_bytes
    again = open_dataset(path)
    assert len(again) == 10 and again.integrity.torn_bytes == 0
    assert len(again.integrity.previous_repairs) == 1 and "repaired on" in again.integrity.describe()


def test_bad_crc_in_the_tail_and_in_the_middle(tmp_path):
    path = tmp_path / "rec"
    write(path, range(10))
    log = path / LOG_FILE
    n = RecordLayout(2, S).record_bytes
    data = bytearray(log.read_bytes())
    data[4 * n + 100] ^= 0xFF  # corrupt record 4 (middle)
    data[9 * n + 100] ^= 0xFF  # corrupt record 9 (tail)
    log.write_bytes(bytes(data))
    ds = open_dataset(path)
    assert list(ds.frame_index) == [0, 1, 2, 3, 5, 6, 7, 8]
    assert ds.integrity.corrupt_records == (4,) and ds.integrity.torn_records == 1
    assert ds.segments() == [(0, 4), (4, 8)]
    assert ds.info().gaps == 1 and ds.info().missing_frames == 1
    # the bad tail record is cut from the file, once: the next open finds nothing to repair
    assert ds.integrity.repaired and log.stat().st_size == 9 * n
    again = open_dataset(path)
    assert list(again.frame_index) == [0, 1, 2, 3, 5, 6, 7, 8]
    assert again.integrity.torn_bytes == 0 and not again.integrity.repaired
    assert len(again.integrity.previous_repairs) == 1


@pytest.mark.parametrize("verify", [True, False])
def test_a_tail_of_whole_zero_records_is_cut_not_read_as_frames(tmp_path, verify):
    # a power loss can leave the file longer with its last blocks never written: zeros, record-sized
    path = tmp_path / "rec"
    write(path, range(5), close=False)._release()
    log = path / LOG_FILE
    n = RecordLayout(2, S).record_bytes
    with open(log, "ab") as handle:
        handle.write(b"\0" * (2 * n))
    ds = open_dataset(path, verify=verify)
    assert list(ds.frame_index) == [0, 1, 2, 3, 4]
    assert ds.integrity.torn_records == 2 and log.stat().st_size == 5 * n


def test_live_recording_is_not_repaired(tmp_path):
    path = tmp_path / "rec"
    writer = write(path, range(3), close=False)
    os.write(writer._fd, b"DNFR partial")  # the writer is mid-record
    ds = open_dataset(path)
    assert len(ds) == 3 and ds.integrity.live and not ds.integrity.repaired
    assert (path / LOG_FILE).stat().st_size == 3 * RecordLayout(2, S).record_bytes + 12
    writer._release()


def test_segments_and_torque_statistics(tmp_path):
    path = tmp_path / "rec"
    write(path, [0, 1, 2, 3, 10, 11, 12])
    ds = open_dataset(path)
    assert ds.segments() == [(0, 4), (4, 7)]
    info = ds.info()
    assert info.gaps == 1 and info.missing_frames == 6 and info.segments == 2
    command = np.asarray(ds.command)
    assert info.max_abs_tau == pytest.approx(tuple(np.abs(command).max(axis=0)))
    # the jump across the gap (frame 3 -> 10) is not a per-frame change
    assert info.max_abs_dtau == pytest.approx((0.01, 0.01))
    json.dumps(info.to_dict())


def rewrite_metadata(path, metadata: dict) -> None:
    meta = json.loads((path / META_FILE).read_text())
    (path / META_FILE).write_text(json.dumps({**meta, "metadata": metadata}))


def test_metadata_of_older_recordings_comes_from_their_config(tmp_path):
    # Recordings of older versions wrote only source, config, perception and rate: the RECORD limit and
    # the rest come from the config they saved, the frame rate from the daemon section; unknown keys pass.
    write(tmp_path / "rec", range(3))
    rewrite_metadata(tmp_path / "rec", {"scene": "rod", "note": "x", "config": {
        "daemon": {"rate_hz": 15.0}, "record": {"tau_max": 0.0}, "motors": {"model": "XM430-W210"},
        "perception": {"size": 32, "roi": [0, 0, 0, 0], "removed_setting": 1}}})
    metadata = open_dataset(tmp_path / "rec").metadata
    assert (metadata.source, metadata.rate_hz, metadata.tau_max) == ("rod", 15.0, (0.3,))
    assert metadata.perception == PerceptionConfig(size=32, roi=(0, 0, 0, 0))
    assert metadata.seed is None and metadata.frames_planned is None


@pytest.mark.parametrize("metadata, named", [({"seed": "7"}, "seed"), ({"tau_max": ["a"]}, "tau_max"),
                                             ({"motors_reverse": [1]}, "motors_reverse"),
                                             ({"perception": {"size": 33}}, "perception"), ([], "list")])
def test_metadata_this_version_cannot_take_is_named_and_the_recording_stays_readable(tmp_path, metadata, named):
    # e.g. perception settings a later version no longer accepts (size 33): the frames are still there
    from model.train import TrainingError, recording_facts
    write(tmp_path / "rec", range(3))
    rewrite_metadata(tmp_path / "rec", metadata)
    dataset = open_dataset(tmp_path / "rec")
    assert len(dataset) == 3 and any(named in problem for problem in dataset.metadata.problems)
    assert dataset.info().metadata_problems == dataset.metadata.problems
    with pytest.raises(TrainingError, match=f"cannot be read in full: .*{named}"):
        recording_facts(dataset)


def test_a_zero_or_empty_value_falls_back_to_the_saved_config(tmp_path):
    write(tmp_path / "rec", range(3))
    rewrite_metadata(tmp_path / "rec", {"tau_max": 0, "perception": {}, "config": {
        "motors": {"tau_max": 0.15}, "perception": {"threshold": 60}}})
    metadata = open_dataset(tmp_path / "rec").metadata
    assert metadata.tau_max == (0.15,) and metadata.perception == PerceptionConfig(threshold=60)
    assert hash(metadata) == hash(dataclasses.replace(metadata, config={}))  # hashable; config is not hashed


def test_writer_refuses_existing_recordings_and_bad_records(tmp_path):
    write(tmp_path / "rec", range(2))
    with pytest.raises(DatasetError, match="never overwritten"):
        write(tmp_path / "rec", range(2))
    writer = DatasetWriter(tmp_path / "other", RecordLayout(2, S), RecordingMetadata()).open()
    with pytest.raises(DatasetError, match="position"):
        writer.append(make_record(0, m=3))
    with pytest.raises(DatasetError, match="depth"):
        writer.append(make_record(0, depth=True))
    writer.close()
    assert len(open_dataset(tmp_path / "other")) == 0


def test_open_rejects_what_is_not_a_recording(tmp_path):
    with pytest.raises(DatasetError, match="no such"):
        open_dataset(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="meta.json is missing"):
        open_dataset(tmp_path / "empty")
    write(tmp_path / "rec", range(1))
    meta = json.loads((tmp_path / "rec" / "meta.json").read_text())
    meta["version"] = 99
    (tmp_path / "rec" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="version 99"):
        open_dataset(tmp_path / "rec")


def test_open_reports_malformed_files_clearly(tmp_path):
    write(tmp_path / "rec", range(1))
    meta_path = tmp_path / "rec" / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text("[1, 2]")
    with pytest.raises(DatasetError, match="not a JSON object"):
        open_dataset(tmp_path / "rec")
    meta_path.write_text(json.dumps({**meta, "layout": {"size": "x"}}))
    with pytest.raises(DatasetError, match="no valid record layout"):
        open_dataset(tmp_path / "rec")
    meta_path.write_text(json.dumps(meta))


@pytest.mark.parametrize("damage", ['[{"utc": "x"}, 3]', "", '{"utc'])
def test_a_damaged_repair_log_leaves_the_frames_readable_and_cuts_nothing(tmp_path, damage):
    """A cut is logged before it is made; with a log that cannot be read, a torn tail is read past, not cut."""
    path = tmp_path / "rec"
    write(path, range(10), close=False)._release()
    log = path / LOG_FILE
    with open(log, "ab") as handle:
        handle.write(MAGIC + b"\x00" * 9)  # a torn record
    size = log.stat().st_size
    (path / "repairs.json").write_text(damage)
    ds = open_dataset(path)
    assert len(ds) == 10 and not ds.integrity.repaired and log.stat().st_size == size
    problem, = ds.integrity.problems
    assert problem.startswith(f"{path / 'repairs.json'}: ") and problem.endswith(
        "read without it, and a torn tail is left as it is (not cut)")
    assert (path / "repairs.json").read_text() == damage


def test_from_parts_takes_percept_state_and_applied_command():
    from drivers.types import AppliedCommand, JointState
    from model.perception import Percept
    percept = Percept(binary=np.zeros((S, S), np.uint8), flow=np.zeros((2, S, S), np.float32), depth=None,
                      grey=np.zeros((S, S), np.uint8), frame_number=5, timestamp=1.5)
    state = JointState(np.ones(1), np.zeros(1), np.zeros(1), np.zeros(1, np.int32), 1.6)
    applied = AppliedCommand(np.full(1, 0.1), np.zeros(1, np.int32), 1.7)
    record = FrameRecord.from_parts(9, percept, state, applied)
    assert (record.frame_index, record.timestamp, record.frame_number) == (9, 1.5, 5)
    assert record.state_timestamp == 1.6 and record.command_timestamp == 1.7 and record.command[0] == 0.1
    RecordLayout.of(record).check(record)


def test_a_short_write_on_a_full_disk_is_cut_back_and_loses_no_other_record(tmp_path, monkeypatch):
    # A full disk first writes part of a record and raises nothing: that part must not stay, or every
    # later record sits off the fixed boundaries and the reader throws them away.
    import model.recording_writer as recording_writer
    path = tmp_path / "rec"
    layout = RecordLayout(num_actuators=2, size=S)
    writer = DatasetWriter(path, layout, RecordingMetadata(source="test")).open()
    for i in range(3):
        writer.append(make_record(i))
    real_write = os.write
    monkeypatch.setattr(recording_writer.os, "write", lambda fd, data: real_write(fd, data[:len(data) // 3]))
    with pytest.raises(DatasetError, match=r"only \d+ of \d+ bytes written \(disk full\?, \d+ KiB free on its disk\)"):
        writer.append(make_record(3))
    monkeypatch.setattr(recording_writer.os, "write", real_write)  # space freed: the next records go on
    for i in range(4, 8):
        writer.append(make_record(i))
    writer.close(CloseSummary(dropped=1, gaps=0, error="", submitted=8))
    assert (path / LOG_FILE).stat().st_size == 7 * layout.record_bytes
    ds = open_dataset(path)
    assert list(ds.frame_index) == [0, 1, 2, 4, 5, 6, 7] and not ds.integrity.repaired


def test_a_recording_that_cannot_be_created_leaves_nothing_behind(tmp_path, monkeypatch):
    # A full disk at creation: the background is half written and numpy raises. No directory may stay
    # that holds a lock and part of a background but no meta.json ("not a dnctl recording").
    import model.recording_writer as recording_writer
    path = tmp_path / "recordings" / "rod-1"

    def half_written(handle, array):
        handle.write(b"\x93NUMPY" + b"\0" * 100)
        raise OSError("4096 requested and 3968 written")

    monkeypatch.setattr(recording_writer.np, "save", half_written)
    writer = DatasetWriter(path, RecordLayout(num_actuators=1, size=S), RecordingMetadata(source="test"),
                           background=np.zeros((S, S), np.uint8))
    with pytest.raises(DatasetError, match=r"cannot create the recording: 4096 requested and 3968 written, "
                                           r"\d+ KiB free on its disk; nothing was left behind"):
        writer.open()
    assert not path.exists() and (tmp_path / "recordings").is_dir()
    empty = tmp_path / "empty"
    empty.mkdir()  # a directory the caller made is kept, emptied
    with pytest.raises(DatasetError):
        DatasetWriter(empty, RecordLayout(num_actuators=1, size=S), RecordingMetadata(),
                      background=np.zeros((S, S), np.uint8)).open()
    assert empty.is_dir() and not any(empty.iterdir())


def test_a_reader_takes_the_lock_before_it_looks_at_the_log(tmp_path, monkeypatch):
    # A reader that sized the log while the writer was mid-record and locked only after the writer closed
    # would cut the finished recording back to what it had seen.
    import model.dataset as dataset
    path = tmp_path / "rec"
    writer = write(path, range(5), close=False)
    os.write(writer._fd, b"DNFR partial")  # mid-record, as the reader looks
    real_lock = dataset._try_lock
    order = []

    def lock_after_the_writer_finishes(p):
        order.append("lock")
        return real_lock(p)

    real_stat = type(path / LOG_FILE).stat
    monkeypatch.setattr(dataset, "_try_lock", lock_after_the_writer_finishes)
    monkeypatch.setattr(type(path), "stat", lambda self, **kw: (order.append("size of the log") if self.name == LOG_FILE
                                                                else None) or real_stat(self, **kw))
    ds = open_dataset(path)
    assert order.index("lock") < order.index("size of the log")
    assert ds.integrity.live and not ds.integrity.repaired
    writer._release()


def test_room_for_closed_json_is_kept_from_the_start(tmp_path):
    # A disk that something else fills while it records must not keep the recording from closing with its
    # counts and error: closed.json is written over a temporary file allocated when the recording opened.
    from model.recording_format import CLOSED_FILE, CLOSED_RESERVE_BYTES

    writer = write(tmp_path / "rec", range(3), close=False)
    reserve = tmp_path / "rec" / (CLOSED_FILE + ".tmp")
    assert reserve.stat().st_size == CLOSED_RESERVE_BYTES and reserve.stat().st_blocks * 512 >= CLOSED_RESERVE_BYTES
    inode = reserve.stat().st_ino
    writer.close(CloseSummary(dropped=0, gaps=0, error="x" * 500, submitted=3))
    closed = tmp_path / "rec" / CLOSED_FILE
    assert closed.stat().st_ino == inode and not reserve.exists()  # the reserved file itself, renamed
    assert json.loads(closed.read_text())["frames"] == 3 and closed.stat().st_size < CLOSED_RESERVE_BYTES


def test_a_new_recordings_own_directory_entry_is_made_durable(tmp_path, monkeypatch):
    from model import recording_writer

    synced = []
    real = recording_writer._fsync_dir
    monkeypatch.setattr(recording_writer, "_fsync_dir", lambda path: synced.append(path) or real(path))
    write(tmp_path / "recordings" / "rec", range(2))
    assert tmp_path / "recordings" in synced  # the parent, where the recording's name lives


@pytest.mark.parametrize("failing", ["log", "cut"])
def test_a_cut_is_never_made_without_its_log_entry(tmp_path, monkeypatch, failing):
    from model import dataset

    path = tmp_path / "rec"
    write(path, range(10), close=False)._release()  # killed: no closed.json, a torn tail follows
    log = path / LOG_FILE
    with open(log, "ab") as handle:
        handle.write(MAGIC + b"\x00" * 100)
    size = log.stat().st_size
    if failing == "log":  # no room for repairs.json: nothing is cut either
        def no_room(target, data):
            raise OSError(28, "No space left on device", str(target))
        monkeypatch.setattr(dataset, "write_json_atomically", no_room)  # the reader's repair calls it
    else:  # the cut itself fails after the log was written: the log goes back to what it said
        def refuse(target, length):
            raise OSError(30, "Read-only file system", str(target))
        monkeypatch.setattr(dataset.os, "truncate", refuse)
    ds = open_dataset(path)
    assert len(ds) == 10 and not ds.integrity.repaired and log.stat().st_size == size
    repairs = path / "repairs.json"
    assert not repairs.exists() or json.loads(repairs.read_text()) == []
    assert not (path / "repairs.json.tmp").exists()


def test_a_reader_killed_between_logging_and_cutting_is_not_logged_twice(tmp_path):
    path = tmp_path / "rec"
    write(path, range(10), close=False)._release()
    with open(path / LOG_FILE, "ab") as handle:
        handle.write(MAGIC + b"\x00" * 100)
    torn = 104
    (path / "repairs.json").write_text(json.dumps([{"utc": "then", "torn_bytes": torn, "torn_records": 1,
                                                    "frames_kept": 10}]))  # logged, then killed: not cut
    ds = open_dataset(path)
    assert ds.integrity.repaired and (path / LOG_FILE).stat().st_size == 10 * RecordLayout(2, S).record_bytes
    assert len(json.loads((path / "repairs.json").read_text())) == 1


def test_close_summary_round_trips_and_old_close_records_still_read(tmp_path):
    # closed.json keeps its shape (the writer's frames and closed_utc, then the summary's four counts); one
    # written without a summary, or by an older writer that left counts out, still reads.
    summary = CloseSummary(dropped=2, gaps=1, error="disk full", submitted=7)
    writer = write(tmp_path / "rec", range(5), close=False)
    writer.close(summary)
    closed = json.loads((tmp_path / "rec" / "closed.json").read_text())
    assert sorted(closed) == ["closed_utc", "dropped", "error", "frames", "gaps", "submitted"]
    ds = open_dataset(tmp_path / "rec")
    assert ds.summary == summary and ds.info().summary == summary and ds.info().dropped == 2
    assert ds.info().to_dict()["summary"] == closed  # `dataset info --json` shows closed.json as it is
    write(tmp_path / "bare", range(3), close=False).close()
    bare = open_dataset(tmp_path / "bare")
    assert bare.summary is None and bare.info().to_dict()["summary"] == bare.closed and "frames" in bare.closed
    (tmp_path / "bare" / "closed.json").write_text(json.dumps({"frames": 3, "closed_utc": "x", "dropped": 1}))
    assert open_dataset(tmp_path / "bare").summary == CloseSummary(dropped=1, gaps=0, error="", submitted=0)
    # a summary without dropped: the writer's own count (the last record's) stands, as before the summary
    counted = DatasetWriter(tmp_path / "counted", RecordLayout(num_actuators=2, size=S),
                            RecordingMetadata(source="test")).open()
    for i in range(3):
        counted.append(make_record(i, 2, False), dropped=4)
    counted.close()
    (tmp_path / "counted" / "closed.json").write_text(json.dumps({"frames": 3, "closed_utc": "x", "gaps": 0}))
    assert open_dataset(tmp_path / "counted").info().dropped == 4
    # a count that is not a number loses the summary, not the recording: its frames stay readable
    (tmp_path / "bare" / "closed.json").write_text(json.dumps({"frames": 3, "dropped": "many"}))
    damaged = open_dataset(tmp_path / "bare")
    assert damaged.summary is None and len(damaged) == 3


@pytest.mark.parametrize("closed", [b'{"frames": 8, "dro', b"", b'"done"'])
def test_a_damaged_close_record_reads_as_not_closed_cleanly_and_names_the_file(tmp_path, closed):
    # garbage, 0 bytes, no object: the frames do not depend on closed.json; a damaged one says nothing of the close
    write(tmp_path / "rec", range(8))
    (tmp_path / "rec" / "closed.json").write_bytes(closed)
    ds = open_dataset(tmp_path / "rec")
    assert len(ds) == 8 and ds.closed == {} and ds.summary is None
    assert not ds.integrity.closed_cleanly and not ds.integrity.live
    text = ds.integrity.describe()
    assert "not closed cleanly (its closed.json cannot be read)" in text
    assert "closed.json: " in text and "read as not closed cleanly" in text


@pytest.mark.parametrize("cut", [b"not numpy", b"", None])
def test_a_damaged_background_is_a_warning_and_the_frames_stay_readable(tmp_path, cut):
    write(tmp_path / "rec", range(8), background=np.full((S, S), 30, np.uint8))
    path = tmp_path / "rec" / "background.npy"
    path.write_bytes(path.read_bytes()[:-40] if cut is None else cut)  # None: truncated
    ds = open_dataset(tmp_path / "rec")
    assert len(ds) == 8 and ds.background is None and ds.integrity.closed_cleanly
    assert "background.npy: cannot read the background" in ds.integrity.describe()
    assert "intact" not in ds.integrity.describe()
