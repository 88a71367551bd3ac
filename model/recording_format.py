"""The recording format: an append-only, crash-safe log of fixed-size frame records, readable with numpy alone.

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
  .lock           empty: the writer holds flock(LOCK_EX) on it; a reader that cannot take it repairs nothing

This module holds the file names, a record's layout (RecordLayout) and contents (FrameRecord), closed.json's
summary (CloseSummary), the disk space a recording takes (recording_bytes) and DatasetError. It does no I/O:
model.recording_writer writes recordings, model.dataset reads, verifies and repairs them.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Optional

import numpy as np

from drivers.errors import DnctlError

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
