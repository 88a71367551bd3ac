"""Reading, verifying and repairing recordings (the format: model.recording_format).

open_dataset() memory-maps frames.log and checks every record's magic, length and CRC: a torn tail is cut
off (repaired, logged in repairs.json first) when no writer holds the recording's lock. Dataset holds the
valid records as arrays; Integrity says what the check found, DatasetInfo summarises a recording
(``dnctl dataset info``) and non_finite() names the float fields that hold a NaN or an infinity.
"""
from __future__ import annotations

import fcntl
import json
import logging
import os
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from model.recording_format import (BACKGROUND_FILE, CLOSED_FILE, FORMAT, HEADER, LOCK_FILE, LOG_FILE, MAGIC,
                                    META_FILE, REPAIRS_FILE, VERSION, CloseSummary, DatasetError, RecordLayout)
from model.recording_metadata import RecordingMetadata
from model.recording_writer import remove_quietly, temporary_path, utc_now, write_json_atomically

_log = logging.getLogger("dnctl.dataset")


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

    def __init__(self, path: Path, *, metadata: RecordingMetadata, layout: RecordLayout, records: np.ndarray,
                 integrity: Integrity, closed: dict, summary: Optional[CloseSummary],
                 background: Optional[np.ndarray]):
        """closed: closed.json as read (empty where none was written); summary: what of it parsed."""
        self.path = path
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
        """(start, stop) row ranges with no skipped or dropped frame: frame_index (the loop's slot) rises by
        exactly 1, and frame_number (the camera's counter) by the recording's usual step (1 where camera and
        loop run at one rate, 2 for a camera at twice the loop's), so that a frame the camera itself skipped
        (phase drift on hardware, a reconnect) is a gap as well."""
        if len(self) == 0:
            return []
        camera_steps = np.diff(self.frame_number)
        steps, counts = np.unique(camera_steps[camera_steps > 0], return_counts=True)
        usual = steps[np.argmax(counts)] if len(steps) else 1
        breaks = np.nonzero((np.diff(self.frame_index) != 1) | (camera_steps != usual))[0] + 1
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
            else:
                hint = "; `dnctl record` makes one (docs/data.md)"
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
        raise DatasetError(f"{path}: no such recording directory (`dnctl record` makes one and prints its path)")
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
            "utc": utc_now(), "torn_bytes": torn_bytes, "torn_records": torn_records, "frames_kept": int(good.size)})
        records = _map(log, layout, whole)
    kept = records[:whole] if not corrupt else records[good]
    closed_frames = closed.get("frames") if isinstance(closed, dict) else None
    missing = max(0, closed_frames - len(kept)) if isinstance(closed_frames, int) else 0
    integrity = Integrity(closed_cleanly=bool(closed), live=live, torn_bytes=torn_bytes,
                          torn_records=torn_records, repaired=repaired, corrupt_records=corrupt,
                          previous_repairs=previous, missing_since_close=missing, problems=tuple(problems),
                          close_record_unreadable=close_record_unreadable)
    return Dataset(path, metadata=metadata, layout=layout, records=kept, integrity=integrity, closed=closed,
                   summary=summary, background=background)


def _cut_and_log(path: Path, log: Path, size: int, repairs: list, repair: dict) -> bool:
    """Cut the torn tail of ``log`` back to ``size`` bytes, the repair logged in repairs.json first: a cut
    is never made that the log does not tell (a full disk, a kill between the two). False, nothing cut,
    where either cannot be done (a read-only copy or file system, a full disk): it is then read as it is."""
    last = repairs[-1] if repairs else {}
    if all(last.get(key) == repair[key] for key in ("torn_bytes", "frames_kept")):
        return _cut(log, size)  # logged by a reader killed before it cut: the same cut, not a second one
    try:
        write_json_atomically(path / REPAIRS_FILE, repairs + [repair])
    except OSError:
        remove_quietly(temporary_path(path / REPAIRS_FILE))
        return False
    if _cut(log, size):
        return True
    try:  # not cut after all: the log goes back to what it said
        write_json_atomically(path / REPAIRS_FILE, repairs)
    except OSError:
        pass
    return False


def _cut(log: Path, size: int) -> bool:
    try:
        os.truncate(log, size)
    except OSError:
        return False
    return True


def _map(log: Path, layout: RecordLayout, count: int) -> np.ndarray:
    """The first ``count`` records of ``log`` as a read-only structured memory map."""
    if count == 0:
        return np.zeros(0, layout.record_dtype)
    return np.memmap(log, dtype=layout.record_dtype, mode="r", shape=(count,))
