"""Recordings: an append-only, crash-safe log of fixed-size frame records, readable with numpy alone.

A recording is a directory (format in docs/data.md, which is the contract):
  meta.json       written once, atomically, before the first frame: format, version, record layout, metadata
  background.npy  (S, S) uint8, the background perception subtracted: the captured one, or the uniform
                  curtain (every daemon recording has one; a writer given none writes none)
  frames.log      records, each a 12-byte header (b"DNFR", payload bytes u32, CRC-32 of the payload u32)
                  and a packed little-endian payload whose fields meta.json lists; every record has the same
                  size, so frame i starts at byte i * record_bytes
  closed.json     written atomically by a clean close (frames, drops); missing after a crash. It is written
                  over closed.json.tmp, allocated when the recording opens, so a full disk cannot stop it
  repairs.json    appended by open_dataset() each time it cut a torn tail off frames.log

Durability: the writer writes each record with one os.write (a killed process loses only what it had not
yet written) and fsyncs about once a second (power loss loses at most that). A reader checks every record's
magic, length and CRC: a torn tail is cut off (repaired) when no writer holds the recording's lock.
"""
from __future__ import annotations

import datetime
import fcntl
import json
import logging
import os
import shutil
import time
import zlib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Optional

import numpy as np

from drivers.errors import DnctlError
from model.recording_metadata import RecordingMetadata

_log = logging.getLogger("dnctl.dataset")

FORMAT = "dnctl-recording"
VERSION = 1
MAGIC = b"DNFR"
HEADER = np.dtype([("magic", "S4"), ("length", "<u4"), ("crc", "<u4")])
META_FILE, LOG_FILE, CLOSED_FILE, REPAIRS_FILE, BACKGROUND_FILE, LOCK_FILE = (
    "meta.json", "frames.log", "closed.json", "repairs.json", "background.npy", ".lock")
# closed.json's temporary file, made with this much room when the recording opens: a disk that others fill
# meanwhile cannot keep the recording from closing cleanly with its error and counts on disk.
CLOSED_RESERVE_BYTES = 16 * 1024


# What a recording holds besides its records: meta.json, background.npy, closed.json's reserve (an upper bound).
RECORDING_FILES_BYTES = 256 * 1024


def recording_bytes(layout: "RecordLayout", frames: int) -> int:
    """The disk space a recording of ``frames`` records of ``layout`` takes, its other files included."""
    return frames * layout.record_bytes + RECORDING_FILES_BYTES


class DatasetError(DnctlError, ValueError):
    """A recording cannot be created, appended to or read (the message says which file and why)."""


@dataclass(frozen=True)
class CloseSummary:
    """What the owner of a recording says of it at a clean close: DatasetWriter.close() writes it into
    closed.json beside the writer's ``frames`` and ``closed_utc`` (docs/data.md). dropped: records not
    written (refused, or discarded after a writer failure); gaps: jumps in frame_index among those written;
    error: why the writer stopped, "" if it did not; submitted: records accepted for writing."""

    dropped: int
    gaps: int
    error: str
    submitted: int

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, closed: dict) -> Optional["CloseSummary"]:
        """The summary in ``closed`` (closed.json as read); None where it has none (no closed.json, or a
        writer closed without one). A field an older or other writer left out reads as 0 (error "").
        TypeError, ValueError: a count that is not a number."""
        if not any(f.name in closed for f in fields(cls)):
            return None
        return cls(dropped=int(closed.get("dropped", 0)), gaps=int(closed.get("gaps", 0)),
                   error=str(closed.get("error") or ""), submitted=int(closed.get("submitted", 0)))


@dataclass(frozen=True)
class FrameRecord:
    """One control cycle as recorded. Arrays are used as given (not copied): pass read-only ones.

    frame_index: the slot since the recording started (0 for the first; consecutive while no slot is skipped
    or record dropped: docs/data.md).
    timestamp: camera capture time, s (daemon clock). frame_number: the camera's counter.
    binary (S, S) uint8 {0, 1}; flow (2, S, S) float32; depth (S, S) float32 [0, 1] or None;
    grey (S, S) uint8: the Percept fields (model/perception.py).
    position rad, velocity rad/s, joint_torque Nm: (M,) float64 joint state; state_timestamp, s.
    command: (M,) float64 Nm, the applied (clipped, quantised) torque; command_timestamp, s.
    """

    frame_index: int
    timestamp: float
    frame_number: int
    binary: np.ndarray
    flow: np.ndarray
    depth: Optional[np.ndarray]
    grey: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    joint_torque: np.ndarray
    state_timestamp: float
    command: np.ndarray
    command_timestamp: float

    @classmethod
    def from_parts(cls, frame_index: int, percept, state, applied) -> "FrameRecord":
        """From a Percept, a JointState and an AppliedCommand (duck-typed: model/ imports no driver)."""
        return cls(frame_index=int(frame_index), timestamp=percept.timestamp, frame_number=percept.frame_number,
                   binary=percept.binary, flow=percept.flow, depth=percept.depth, grey=percept.grey,
                   position=state.position, velocity=state.velocity, joint_torque=state.torque,
                   state_timestamp=state.timestamp, command=applied.torque,
                   command_timestamp=applied.timestamp)


@dataclass(frozen=True)
class RecordLayout:
    """The fixed layout of every record of one recording: M actuators, S x S images, depth or not."""

    num_actuators: int
    size: int = 64
    use_depth: bool = False

    @classmethod
    def of(cls, record: FrameRecord) -> "RecordLayout":
        return cls(num_actuators=int(np.shape(record.position)[0]), size=int(np.shape(record.binary)[0]),
                   use_depth=record.depth is not None)

    def fields(self) -> list[tuple[str, str, tuple[int, ...]]]:
        """(name, numpy dtype string, shape) of the payload, in file order."""
        m, s = self.num_actuators, self.size
        fields = [("frame_index", "<i8", ()), ("timestamp", "<f8", ()), ("frame_number", "<i8", ()),
                  ("state_timestamp", "<f8", ()), ("command_timestamp", "<f8", ()), ("dropped", "<u8", ()),
                  ("position", "<f8", (m,)), ("velocity", "<f8", (m,)), ("joint_torque", "<f8", (m,)),
                  ("command", "<f8", (m,)), ("binary", "u1", (s, s)), ("grey", "u1", (s, s)),
                  ("flow", "<f2", (2, s, s))]
        if self.use_depth:
            fields.append(("depth", "<f2", (s, s)))
        return fields

    @property
    def payload_dtype(self) -> np.dtype:
        return np.dtype([(name, dtype, shape) for name, dtype, shape in self.fields()])

    @property
    def record_dtype(self) -> np.dtype:
        """Header and payload: ``np.fromfile(frames.log, record_dtype)`` reads a whole recording."""
        return np.dtype(HEADER.descr + self.payload_dtype.descr)

    @property
    def record_bytes(self) -> int:
        return self.record_dtype.itemsize

    def check(self, record: FrameRecord) -> None:
        """Raise DatasetError unless ``record`` fits this layout (shapes and depth presence)."""
        m, s = self.num_actuators, self.size
        expected = {"binary": (s, s), "grey": (s, s), "flow": (2, s, s), "position": (m,), "velocity": (m,),
                    "joint_torque": (m,), "command": (m,)}
        for name, shape in expected.items():
            if np.shape(getattr(record, name)) != shape:
                raise DatasetError(f"frame {record.frame_index}: {name} has shape "
                                   f"{np.shape(getattr(record, name))}, the recording's layout needs {shape}")
        if (record.depth is not None) != self.use_depth:
            raise DatasetError(f"frame {record.frame_index}: depth is "
                               f"{'missing' if self.use_depth else 'present'} but the recording "
                               f"{'has' if self.use_depth else 'has no'} depth")
        if self.use_depth and np.shape(record.depth) != (s, s):
            raise DatasetError(f"frame {record.frame_index}: depth has shape {np.shape(record.depth)}")

    def to_json(self) -> dict:
        return {"num_actuators": self.num_actuators, "size": self.size, "use_depth": self.use_depth,
                "magic": MAGIC.decode(), "header": [[n, d] for n, d in HEADER.descr],
                "fields": [[n, d, list(s)] for n, d, s in self.fields()], "record_bytes": self.record_bytes}


def _temporary(path: Path) -> Path:
    return path.with_name(path.name + ".tmp")


def _write_json_atomically(path: Path, data: Any) -> None:
    """Write to a temporary name, fsync, rename, fsync the directory: the file is whole or absent. A
    temporary file already there with room (_reserve) is written over in place, needing no new blocks."""
    temporary = _temporary(path)
    text = json.dumps(data, indent=1, sort_keys=True).encode()
    reserved = temporary.exists() and temporary.stat().st_size >= len(text)
    with open(temporary, "r+b" if reserved else "wb") as handle:
        handle.write(text)
        handle.truncate(len(text))
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temporary, path)
    _fsync_dir(path.parent)


def _reserve(path: Path, size: int) -> None:
    """Make ``path``'s temporary file with ``size`` bytes allocated (zeros), fsynced."""
    fd = os.open(_temporary(path), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.posix_fallocate(fd, 0, size)
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _free_space(path: Path) -> str:
    """", N KiB free on its disk" for an error message (empty where it cannot be told)."""
    for candidate in (path, *path.parents):
        try:
            return f", {shutil.disk_usage(candidate).free // 1024} KiB free on its disk"
        except OSError:
            continue
    return ""


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def require_new_recording_dir(path: Path) -> None:
    """DatasetError unless ``path`` is absent or an empty directory: a recording is never overwritten."""
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise DatasetError(f"{path}: exists and is not an empty directory (a recording is never overwritten)")


class DatasetWriter:
    """Appends FrameRecords to a new recording. Not thread-safe: one writer thread owns it.

    ``DatasetWriter(path, layout, metadata)`` does no I/O; ``open()`` creates the directory (which must not
    exist or be empty), writes meta.json and background.npy and takes the recording's lock.
    """

    def __init__(self, path, layout: RecordLayout, metadata: RecordingMetadata,
                 background: Optional[np.ndarray] = None, fsync_s: float = 1.0):
        self.path = Path(path)
        self.layout = layout
        self.metadata = metadata
        self.background = background
        self.fsync_s = float(fsync_s)
        self.frames = 0
        self._fd: Optional[int] = None
        self._lock_fd: Optional[int] = None
        self._buffer = np.zeros(1, layout.payload_dtype)
        # The payload fields a FrameRecord supplies (all but the writer's own drop counter), in file order.
        self._record_fields = tuple(name for name, _, _ in layout.fields() if name != "dropped")
        self._header = np.zeros(1, HEADER)
        self._last_sync = 0.0

    def open(self) -> "DatasetWriter":
        require_new_recording_dir(self.path)
        made_dir, locked = not self.path.exists(), False
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            self._lock_fd = os.open(self.path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
            fcntl.flock(self._lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            locked = True  # from here on what is in the directory is this writer's
            if self.background is not None:
                background = np.ascontiguousarray(self.background, dtype=np.uint8)
                with open(self.path / BACKGROUND_FILE, "wb") as handle:
                    np.save(handle, background)
                    handle.flush()
                    os.fsync(handle.fileno())
            meta = {"format": FORMAT, "version": VERSION, "created_utc": _utc_now(),
                    "layout": self.layout.to_json(), "metadata": self.metadata.to_json(),
                    "has_background": self.background is not None}
            _write_json_atomically(self.path / META_FILE, meta)
            _reserve(self.path / CLOSED_FILE, CLOSED_RESERVE_BYTES)
            self._fd = os.open(self.path / LOG_FILE, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            _fsync_dir(self.path)
            if made_dir:  # the recording's own entry too: without it a power cut can lose the whole directory
                _fsync_dir(self.path.parent)
        except OSError as error:
            if locked:  # never another writer's files
                self._remove_partial(made_dir)
            self._release()
            left = "; nothing was left behind" if locked else ""
            raise DatasetError(f"{self.path}: cannot create the recording: {error}{_free_space(self.path)}"
                               f"{left}") from None
        self._last_sync = time.monotonic()
        return self

    def _remove_partial(self, made_dir: bool) -> None:
        """After a failed open(): the files it began (a half-written background on a full disk), and the
        directory if it made it, so that no directory is left that looks like a recording and is not one."""
        for name in (BACKGROUND_FILE, META_FILE, LOG_FILE, LOCK_FILE):
            _remove_quietly(self.path / name)
        _remove_quietly(_temporary(self.path / CLOSED_FILE))
        if made_dir:
            try:
                self.path.rmdir()
            except OSError:
                pass

    def append(self, record: FrameRecord, dropped: int = 0) -> None:
        """Write one record (one os.write; sync_if_due makes it durable). ``dropped``: records dropped before
        this one, cumulative."""
        if self._fd is None:
            raise DatasetError(f"{self.path}: the writer is not open")
        self.layout.check(record)
        row = self._buffer[0]
        for name in self._record_fields:
            row[name] = getattr(record, name)
        row["dropped"] = dropped
        payload = self._buffer.tobytes()
        self._header[0] = (MAGIC, len(payload), zlib.crc32(payload))
        data = self._header.tobytes() + payload
        try:
            written = os.write(self._fd, data)
        except OSError as error:
            self._cut_to(self.frames * self.layout.record_bytes)
            raise DatasetError(f"{self.path / LOG_FILE}: write failed: {error}") from None
        if written != len(data):  # a full disk first writes part of a record and raises nothing
            self._cut_to(self.frames * self.layout.record_bytes)
            raise DatasetError(f"{self.path / LOG_FILE}: only {written} of {len(data)} bytes written (disk full?"
                               f"{_free_space(self.path)}); the {self.frames} records before it are kept")
        self.frames += 1

    def sync_if_due(self) -> None:
        """sync() when the last one is ``fsync_s`` old. Apart from append(): a failed fsync must not make a
        record that is already written count as lost."""
        if time.monotonic() - self._last_sync >= self.fsync_s:
            self.sync()

    def _cut_to(self, size: int) -> None:
        """Back to the last whole record after a failed write: a part-record would shift every later one
        off the fixed record boundaries a reader relies on. (O_APPEND: the next write goes to the new end.)"""
        try:
            os.ftruncate(self._fd, size)
        except OSError as error:
            _log.error("dataset: cannot cut %s back to %d bytes after a failed write: %s", self.path / LOG_FILE,
                      size, error)

    def sync(self) -> None:
        """Make everything written so far durable (fsync)."""
        if self._fd is not None:
            os.fsync(self._fd)
            self._last_sync = time.monotonic()

    def close(self, summary: Optional[CloseSummary] = None) -> None:
        """fsync and write closed.json (``summary`` is added to it). Idempotent."""
        if self._fd is None:
            return
        try:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = None
            _write_json_atomically(self.path / CLOSED_FILE,
                                   {"frames": self.frames, "closed_utc": _utc_now(),
                                    **(summary.to_json() if summary is not None else {})})
        finally:
            self._release()

    def _release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor drops the flock
            self._lock_fd = None


@dataclass(frozen=True)
class Integrity:
    """What open_dataset found: clean close, a torn tail (cut off or not), corrupt records in the middle."""

    closed_cleanly: bool
    live: bool
    torn_bytes: int
    torn_records: int
    repaired: bool
    corrupt_records: tuple[int, ...]
    previous_repairs: tuple[dict, ...]
    missing_since_close: int = 0  # records closed.json counts that frames.log no longer holds
    problems: tuple[str, ...] = ()  # side files (closed.json, repairs.json, background.npy) not readable, how read
    close_record_unreadable: bool = False  # closed.json is there but cannot be read (one of the problems)

    def describe(self, intact: str = "closed cleanly, intact") -> str:
        """What was found, or ``intact`` when nothing was (DatasetInfo says less where a value is not finite)."""
        parts = []
        if self.live:
            parts.append("recording in progress (a writer holds the lock): read as is, nothing repaired")
        elif not self.closed_cleanly:
            why = "its closed.json cannot be read" if self.close_record_unreadable else "the recorder was killed"
            parts.append(f"not closed cleanly ({why}): read up to the last whole record"
                         + ("" if self.torn_bytes else ", which ends the file"))
        if self.torn_bytes:
            parts.append(f"torn tail: {self.torn_bytes} bytes ({self.torn_records} partial or bad records) "
                         + ("cut off" if self.repaired else "ignored (not repaired)"))
        if self.corrupt_records:
            parts.append(f"{len(self.corrupt_records)} corrupt records skipped (bad header or CRC) at "
                         f"{list(self.corrupt_records[:10])}")
        for repair in self.previous_repairs:
            parts.append(f"repaired on {repair.get('utc')}: cut {repair.get('torn_bytes')} torn bytes")
        if self.missing_since_close:
            parts.append(f"{self.missing_since_close} of the records closed.json counts are missing from the "
                         "log (it was cut or damaged after the recording closed)")
        parts.extend(self.problems)
        return "; ".join(parts) or intact


# The float fields of a record. A NaN or an infinity in one is written so (its CRC is valid): no reader repairs it,
# `dnctl dataset info` names it and `dnctl train` refuses the recording.
FLOAT_FIELDS = ("timestamp", "state_timestamp", "command_timestamp", "position", "velocity", "joint_torque",
                "command", "flow", "depth")


@dataclass(frozen=True)
class NonFinite:
    """A float field that holds a NaN or an infinity: in how many frames, the first one's frame_index."""

    field: str
    frames: int
    first_frame_index: int

    def describe(self) -> str:
        return (f"{self.field} is not finite (NaN or inf) in {self.frames} frame(s), the first at frame_index "
                f"{self.first_frame_index}")


def non_finite(dataset) -> tuple[NonFinite, ...]:
    """The FLOAT_FIELDS of ``dataset`` (those it has) that hold a NaN or an infinity, in FLOAT_FIELDS' order."""
    found = []
    for name in FLOAT_FIELDS:
        values = getattr(dataset, name, None)
        if values is None or len(values) == 0:
            continue
        finite = np.isfinite(np.asarray(values)).reshape(len(values), -1).all(axis=1)
        if not finite.all():
            row = int(np.argmin(finite))
            index = getattr(dataset, "frame_index", None)
            found.append(NonFinite(name, int((~finite).sum()), int(index[row]) if index is not None else row))
    return tuple(found)


@dataclass(frozen=True)
class DatasetInfo:
    """Summary of a recording (``dnctl dataset info``). Torque figures are over the applied command, Nm;
    the per-frame change is taken inside segments only (a gap is not a frame)."""

    path: str
    frames: int
    duration_s: float
    rate_hz: float
    segments: int
    gaps: int
    missing_frames: int
    dropped: int
    num_actuators: int
    size: int
    use_depth: bool
    max_abs_tau: tuple[float, ...]
    max_abs_dtau: tuple[float, ...]
    mean_tau: tuple[float, ...]
    std_tau: tuple[float, ...]
    source: str
    integrity: Integrity
    summary: Optional[CloseSummary] = None  # closed.json's close summary; None: it has none
    frames_planned: Optional[int] = None  # what the recording was started for (metadata), if it says
    metadata_problems: tuple[str, ...] = ()  # metadata values this version could not take (RecordingMetadata)
    closed: dict = field(default_factory=dict)  # closed.json as read ({}: none): to_dict()'s ``summary``
    non_finite: tuple[NonFinite, ...] = ()  # float fields holding a NaN or an infinity (whole records, valid CRC)
    background_captured: Optional[bool] = None  # the metadata's: a captured background (None: it does not say)

    def describe_integrity(self) -> str:
        """Integrity.describe(), and the values no CRC checks: the float fields with a NaN or an infinity."""
        if not self.non_finite:
            return self.integrity.describe()
        damaged = ", ".join(f"{n.field} ({n.frames} frame(s))" for n in self.non_finite)
        return (self.integrity.describe(intact="closed cleanly, every record whole")
                + f"; NaN or inf in {damaged}: `dnctl train` refuses the recording")

    def to_dict(self) -> dict:
        """As JSON takes it: non-finite figures (a duration from NaN timestamps) are None."""
        from model.jsonable import as_json
        data = asdict(self)
        data["integrity"]["description"] = self.describe_integrity()
        data["summary"] = data.pop("closed")  # the file as it is, whatever wrote it
        return as_json(data)


class Dataset:
    """A recording opened for reading (``open_dataset``). Arrays have one row per valid record, in order.

    binary (N, S, S) uint8; grey (N, S, S) uint8; flow (N, 2, S, S) float16 (cast with .astype(np.float32));
    depth (N, S, S) float16 or None; position, velocity, joint_torque, command (N, M) float64;
    timestamp, state_timestamp, command_timestamp (N,) float64 s; frame_index, frame_number (N,) int64;
    dropped (N,) uint64 (records dropped before each one). Arrays are read-only: views of a memory map, or
    a copy in memory of the good records where some were corrupt.
    """

    def __init__(self, path: Path, meta: dict, metadata: RecordingMetadata, layout: RecordLayout,
                 records: np.ndarray, integrity: Integrity, closed: dict, summary: Optional[CloseSummary],
                 background: Optional[np.ndarray]):
        self.path = path
        self.meta = meta
        self.metadata = metadata
        self.layout = layout
        self.integrity = integrity
        self.closed = closed
        self.summary = summary
        self.background = background
        self._records = records
        for name, _, _ in layout.fields():
            setattr(self, name, records[name])
        if not layout.use_depth:
            self.depth = None

    def __len__(self) -> int:
        return int(self._records.shape[0])

    def segments(self) -> list[tuple[int, int]]:
        """(start, stop) row ranges whose frame_index increases by exactly 1 (no skipped or dropped frame)."""
        if len(self) == 0:
            return []
        breaks = np.nonzero(np.diff(self.frame_index) != 1)[0] + 1
        edges = [0, *breaks.tolist(), len(self)]
        return list(zip(edges[:-1], edges[1:]))

    def info(self) -> DatasetInfo:
        n, m = len(self), self.layout.num_actuators
        segments = self.segments()
        command = np.asarray(self.command)
        rows = np.nonzero(np.isfinite(self.timestamp))[0]  # a NaN time is named (non_finite), not summed
        times = np.asarray(self.timestamp)[rows]
        if n:
            duration = float(times[-1] - times[0]) + (float(np.median(np.diff(times))) if len(times) > 1 else 0.0) \
                if len(times) else 0.0
            steps = [np.abs(np.diff(command[a:b], axis=0)) for a, b in segments if b - a > 1]
            dtau = np.max(np.concatenate(steps), axis=0) if steps else np.zeros(m)
            jumps = np.diff(self.frame_index)
            missing = int(np.sum(jumps[jumps > 1] - 1))
            stats = (np.max(np.abs(command), axis=0), dtau, command.mean(axis=0), command.std(axis=0))
        else:
            duration, missing = 0.0, 0
            stats = (np.zeros(m),) * 4
        dropped = (self.summary.dropped if self.summary is not None and "dropped" in self.closed
                   else int(self.dropped[-1] if n else 0))  # else the writer's own count, in the last record
        rate = float(rows[-1] - rows[0]) / float(times[-1] - times[0]) if len(times) > 1 and times[-1] > times[0] \
            else 0.0
        as_tuple = lambda a: tuple(round(float(v), 6) for v in a)  # noqa: E731
        return DatasetInfo(path=str(self.path), frames=n, duration_s=round(duration, 4), rate_hz=round(rate, 3),
                           segments=len(segments), gaps=max(0, len(segments) - 1), missing_frames=missing,
                           dropped=dropped, num_actuators=m, size=self.layout.size, use_depth=self.layout.use_depth,
                           max_abs_tau=as_tuple(stats[0]), max_abs_dtau=as_tuple(stats[1]),
                           mean_tau=as_tuple(stats[2]), std_tau=as_tuple(stats[3]),
                           source=self.metadata.source, integrity=self.integrity,
                           summary=self.summary, frames_planned=self.metadata.frames_planned,
                           metadata_problems=self.metadata.problems, closed=dict(self.closed),
                           non_finite=non_finite(self), background_captured=self.metadata.background_captured)


def _read_json(path: Path, what: str) -> Any:
    try:
        with open(path) as handle:
            return json.load(handle)
    except FileNotFoundError:
        hint = ""
        if path.name == META_FILE:  # `dnctl record --out DIR` writes DIR/<scene>-<time>/: name those
            inside = sorted(meta.parent.name for meta in path.parent.glob(f"*/{META_FILE}"))
            if inside:
                listed = ", ".join(inside[:5]) + (", ..." if len(inside) > 5 else "")
                hint = f"; it holds the recording(s) {listed}: give one of them"
        raise DatasetError(f"{path.parent}: not a dnctl recording ({path.name} is missing){hint}") from None
    except (OSError, json.JSONDecodeError) as error:
        raise DatasetError(f"{path}: cannot read the {what}: {error}") from None


def _layout_from_meta(meta: dict, path: Path) -> RecordLayout:
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: meta.json holds a {type(meta).__name__}, not a JSON object")
    if meta.get("format") != FORMAT:
        raise DatasetError(f"{path}: format is {meta.get('format')!r}, not {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise DatasetError(f"{path}: format version {meta.get('version')} is not supported (this dnctl reads "
                           f"{VERSION})")
    try:
        spec = meta["layout"]
        layout = RecordLayout(int(spec["num_actuators"]), int(spec["size"]), bool(spec["use_depth"]))
        fields = spec["fields"]
    except (KeyError, TypeError, ValueError) as error:
        raise DatasetError(f"{path}: meta.json has no valid record layout ({type(error).__name__}: "
                           f"{error})") from None
    if [[n, d, list(s)] for n, d, s in layout.fields()] != fields:
        raise DatasetError(f"{path}: the record fields in meta.json do not match format version {VERSION}")
    return layout


def _try_lock(path: Path) -> Optional[int]:
    """A non-blocking exclusive lock on the recording, or None when a writer holds it (or it is read-only)."""
    try:
        fd = os.open(path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return fd
    except OSError:
        os.close(fd)
        return None


def open_dataset(path, repair: bool = True, verify: bool = True) -> Dataset:
    """Open a recording for reading; 10,800 frames open (and verify) in well under a second.

    verify: check every record's CRC (else only magic and length). repair: when no writer holds the
    recording, cut a torn tail off frames.log and note it in repairs.json. Raises DatasetError when the
    path is not a recording or its meta.json is unreadable.
    """
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: no such recording directory")
    # The lock first, then what the files say: a writer that closes after we looked at the log's size must
    # not find us cutting the log to that older size.
    lock = _try_lock(path)
    try:
        return _open_under(path, lock, repair, verify)
    finally:
        if lock is not None:
            os.close(lock)


def _open_under(path: Path, lock: Optional[int], repair: bool, verify: bool) -> Dataset:
    """open_dataset's work; ``lock``: the recording's lock fd (held by the caller), or None while a writer
    holds it (then nothing is repaired)."""
    meta = _read_json(path / META_FILE, "metadata")
    layout = _layout_from_meta(meta, path)
    metadata = RecordingMetadata.from_json(meta.get("metadata", {}))  # never raises: problems are listed
    problems = []  # side files that cannot be read: the frames stay readable without them
    closed, close_record_unreadable = {}, False
    if (path / CLOSED_FILE).exists():  # the writer closed; one that cannot be read says nothing of how
        try:
            closed = _read_json(path / CLOSED_FILE, "close record")
            if not isinstance(closed, dict):
                raise DatasetError(f"{path / CLOSED_FILE}: holds a {type(closed).__name__}, not a JSON object")
        except DatasetError as error:
            problems.append(f"{error}: read as not closed cleanly")
            closed, close_record_unreadable = {}, True
    try:
        summary = CloseSummary.from_json(closed)
    except (TypeError, ValueError) as error:  # the frames stay readable: only the owner's summary is lost
        _log.warning("%s: the close summary is not valid (%s); read without it", path / CLOSED_FILE, error)
        summary = None
    repairs = []
    if (path / REPAIRS_FILE).exists():
        try:
            repairs = _read_json(path / REPAIRS_FILE, "repair log")
            if not isinstance(repairs, list) or not all(isinstance(entry, dict) for entry in repairs):
                raise DatasetError(f"{path / REPAIRS_FILE}: not a JSON list of repair records")
        except DatasetError as error:  # a cut must be logged before it is made: with no log, none is made
            problems.append(f"{error}: read without it, and a torn tail is left as it is (not cut)")
            repairs, repair = [], False
    background = None
    if (path / BACKGROUND_FILE).exists():
        try:
            background = np.load(path / BACKGROUND_FILE, allow_pickle=False)
        except (OSError, ValueError, EOFError) as error:  # EOFError: an empty file
            problems.append(f"{path / BACKGROUND_FILE}: cannot read the background ({error or 'empty file'}): "
                            "read without it (training does not use it; the frames hold the images made with it)")
    for problem in problems:
        _log.warning("%s", problem)
    log = path / LOG_FILE
    size = log.stat().st_size if log.exists() else 0
    rb = layout.record_bytes
    count = size // rb
    records = _map(log, layout, count)
    valid = (records["magic"] == MAGIC) & (records["length"] == rb - HEADER.itemsize)
    raw = None
    if verify and count:
        raw = memoryview(records.view(np.uint8))
        crc = records["crc"]
        for i in np.nonzero(valid)[0].tolist():
            if zlib.crc32(raw[i * rb + HEADER.itemsize:(i + 1) * rb]) != crc[i]:
                valid[i] = False
    good = np.nonzero(valid)[0]
    whole = int(good[-1]) + 1 if good.size else 0  # records up to the last valid one
    torn_bytes = size - whole * rb
    torn_records = count - whole + (1 if size % rb else 0)
    corrupt = tuple(int(i) for i in np.nonzero(~valid[:whole])[0])
    previous = tuple(repairs)
    repaired = False
    live = lock is None and not (path / CLOSED_FILE).exists()
    if repair and torn_bytes and lock is not None:
        records = raw = None  # unmap before truncating
        repaired = _cut_and_log(path, log, whole * rb, list(repairs), {
            "utc": _utc_now(), "torn_bytes": torn_bytes, "torn_records": torn_records, "frames_kept": int(good.size)})
        records = _map(log, layout, whole)
    kept = records[:whole] if not corrupt else records[good]
    closed_frames = closed.get("frames") if isinstance(closed, dict) else None
    missing = max(0, closed_frames - len(kept)) if isinstance(closed_frames, int) else 0
    integrity = Integrity(closed_cleanly=bool(closed), live=live, torn_bytes=torn_bytes,
                          torn_records=torn_records, repaired=repaired, corrupt_records=corrupt,
                          previous_repairs=previous, missing_since_close=missing, problems=tuple(problems),
                          close_record_unreadable=close_record_unreadable)
    return Dataset(path, meta, metadata, layout, kept, integrity, closed, summary, background)


def _cut_and_log(path: Path, log: Path, size: int, repairs: list, repair: dict) -> bool:
    """Cut the torn tail of ``log`` back to ``size`` bytes, the repair logged in repairs.json first: a cut
    is never made that the log does not tell (a full disk, a kill between the two). False, nothing cut,
    where either cannot be done (a read-only copy or file system, a full disk): it is then read as it is."""
    last = repairs[-1] if repairs else {}
    if all(last.get(key) == repair[key] for key in ("torn_bytes", "frames_kept")):
        return _cut(log, size)  # logged by a reader killed before it cut: the same cut, not a second one
    try:
        _write_json_atomically(path / REPAIRS_FILE, repairs + [repair])
    except OSError:
        _remove_quietly(_temporary(path / REPAIRS_FILE))
        return False
    if _cut(log, size):
        return True
    try:  # not cut after all: the log goes back to what it said
        _write_json_atomically(path / REPAIRS_FILE, repairs)
    except OSError:
        pass
    return False


def _cut(log: Path, size: int) -> bool:
    try:
        os.truncate(log, size)
    except OSError:
        return False
    return True


def _remove_quietly(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


def _map(log: Path, layout: RecordLayout, count: int) -> np.ndarray:
    """The first ``count`` records of ``log`` as a read-only structured memory map."""
    if count == 0:
        return np.zeros(0, layout.record_dtype)
    return np.memmap(log, dtype=layout.record_dtype, mode="r", shape=(count,))
