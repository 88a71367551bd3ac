"""Writing recordings (the format: model.recording_format): DatasetWriter appends FrameRecords to a new one.

Durability: the writer writes each record with one os.write (a killed process loses only what it had not
yet written) and fsyncs about once a second (power loss loses at most that); it holds the recording's lock
while it is open, so that no reader repairs it meanwhile. The reader's repair (model.dataset) writes
repairs.json with the same helpers: write_json_atomically, temporary_path, remove_quietly, utc_now.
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
from pathlib import Path
from typing import Any, Optional

import numpy as np

from model.recording_format import (BACKGROUND_FILE, CLOSED_FILE, CLOSED_RESERVE_BYTES, FORMAT, HEADER, LOCK_FILE,
                                    LOG_FILE, MAGIC, META_FILE, VERSION, CloseSummary, DatasetError, FrameRecord,
                                    RecordLayout)
from model.recording_metadata import RecordingMetadata

_log = logging.getLogger("dnctl.dataset")


def temporary_path(path: Path) -> Path:
    """Where write_json_atomically writes ``path`` before it renames it: ``path`` with ".tmp" added."""
    return path.with_name(path.name + ".tmp")


def write_json_atomically(path: Path, data: Any) -> None:
    """Write to a temporary name, fsync, rename, fsync the directory: the file is whole or absent. A
    temporary file already there with room (_reserve) is written over in place, needing no new blocks."""
    temporary = temporary_path(path)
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
    fd = os.open(temporary_path(path), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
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


def utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def remove_quietly(path: Path) -> None:
    """Remove the file ``path``; one that is not there or cannot be removed is left as it is."""
    try:
        path.unlink()
    except OSError:
        pass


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
            meta = {"format": FORMAT, "version": VERSION, "created_utc": utc_now(),
                    "layout": self.layout.to_json(), "metadata": self.metadata.to_json(),
                    "has_background": self.background is not None}
            write_json_atomically(self.path / META_FILE, meta)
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
            remove_quietly(self.path / name)
        remove_quietly(temporary_path(self.path / CLOSED_FILE))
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
            write_json_atomically(self.path / CLOSED_FILE,
                                  {"frames": self.frames, "closed_utc": utc_now(),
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
