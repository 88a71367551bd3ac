"""RealSenseCamera: the Camera backend on pyrealsense2.

A grabber thread waits on the source (``frame_timeout_ms`` per wait), aligns depth to colour with
``rs.align(rs.stream.color)`` when depth is on, copies the pixels out of the SDK's buffers, and publishes
the newest CameraFrame under a lock; read() only takes that reference, so it never blocks the loop.

Timestamps are on the daemon's clock. With a host-synchronised frame timestamp (global_time or
system_time domain, the D435 default with global time enabled) the capture time is mapped onto it:
``now - (wall time - frame time)``, clamped to [now - 1 s, now]; otherwise the arrival time is used.
read() raises DeviceTimeoutError when no frame has arrived yet or the newest one is older than
``max_frame_age_s`` (the loop turns that into a fault). After ``reset_after_timeouts`` consecutive wait
timeouts the grabber hardware-resets the camera and opens it again (``stats.resets``); frame numbers stay
increasing across the reconnection.

Exposure: ``exposure_us = 0`` keeps auto exposure with auto_exposure_priority off (so auto exposure may not
lower the frame rate); otherwise auto exposure is off and the colour sensor's exposure is set (in its unit
of 100 us, clamped to the sensor's range).
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from drivers.base import Camera
from drivers.config import CameraConfig
from drivers.errors import DeviceError, DeviceTimeoutError
from drivers.realsense.sdk import import_rs
from drivers.realsense.source import FrameSource, PipelineSource
from drivers.types import CameraFrame

log = logging.getLogger("dnctl.realsense")

FIRST_FRAME_TIMEOUT_S = 10.0  # warm-up: the first frames of a D435 can take seconds
COLOR_EXPOSURE_UNIT_US = 100.0
MAX_TIMESTAMP_AGE_S = 1.0


@dataclass(frozen=True)
class CameraStats:
    """frames: framesets published. timeouts: wait timeouts since connect. resets: hardware resets done.
    last_error: why the grabber last failed ("" if never)."""

    frames: int
    timeouts: int
    resets: int
    last_error: str


class RealSenseCamera(Camera):
    """See the module docstring. ``source``: a FrameSource (default: the real device by serial)."""

    def __init__(self, config: CameraConfig, clock, source: Optional[FrameSource] = None):
        super().__init__()
        self._config = config
        self._clock = clock
        self._given_source = source
        self._source: Optional[FrameSource] = None
        self._latest: Optional[CameraFrame] = None
        self._lock = threading.Lock()
        self._first = threading.Event()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._frames = self._timeouts = self._resets = 0
        self._last_error = ""
        self._fatal: Optional[BaseException] = None
        self._number_offset = 0
        self._last_number = 0
        self._last_timestamp = float("-inf")

    @property
    def has_depth(self) -> bool:
        return self._config.depth

    @property
    def resolution(self) -> tuple[int, int]:
        return self._config.width, self._config.height

    @property
    def stats(self) -> CameraStats:
        return CameraStats(self._frames, self._timeouts, self._resets, self._last_error)

    # -- lifecycle
    def _connect(self) -> None:
        self._rs = import_rs()
        self._source = self._given_source or PipelineSource(self._config, self._rs)
        self._align = self._rs.align(self._rs.stream.color) if self._config.depth else None
        self._synced_domains = (self._rs.timestamp_domain.global_time, self._rs.timestamp_domain.system_time)
        self._latest, self._fatal = None, None
        self._frames = self._timeouts = self._resets = 0
        self._open_source()
        self._first.clear()
        self._stop.clear()
        self._thread = threading.Thread(target=self._grab_loop, name="realsense-grabber", daemon=True)
        self._thread.start()
        if not self._first.wait(FIRST_FRAME_TIMEOUT_S):
            self._shutdown()
            raise DeviceTimeoutError(f"{self._source.description}: no frame within {FIRST_FRAME_TIMEOUT_S} s of "
                                     f"starting ({self._last_error or 'nothing arrived'}); check the USB 3 link")

    def _disconnect(self) -> None:
        self._shutdown()

    def _shutdown(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self._config.frame_timeout_ms / 1000 + 5)
            self._thread = None
        if self._source is not None:
            self._source.stop()

    def _open_source(self) -> None:
        self._source.start()
        self._apply_exposure(self._source.color_sensor())

    def _apply_exposure(self, sensor) -> None:
        rs, exposure_us = self._rs, self._config.exposure_us

        def set_option(option, value):
            if sensor.supports(option):
                sensor.set_option(option, value)
            else:
                log.warning("camera: the colour sensor has no option %s", option)

        if exposure_us == 0:
            set_option(rs.option.enable_auto_exposure, 1)
            set_option(rs.option.auto_exposure_priority, 0)
            return
        set_option(rs.option.enable_auto_exposure, 0)
        if sensor.supports(rs.option.exposure):
            span = sensor.get_option_range(rs.option.exposure)
            units = float(np.clip(round(exposure_us / COLOR_EXPOSURE_UNIT_US), span.min, span.max))
            if units * COLOR_EXPOSURE_UNIT_US != exposure_us:
                log.warning("camera: exposure %d us set as %.0f us (the colour sensor's unit is 100 us, range "
                            "%g..%g)", exposure_us, units * COLOR_EXPOSURE_UNIT_US, span.min, span.max)
            sensor.set_option(rs.option.exposure, units)
        else:
            log.warning("camera: the colour sensor has no exposure option")

    # -- the grabber thread
    def _grab_loop(self) -> None:
        timeouts_in_a_row = 0
        while not self._stop.is_set():
            try:
                frames = self._source.wait(self._config.frame_timeout_ms)
            except RuntimeError as error:  # the SDK raises on device loss
                frames, self._last_error = None, str(error)
            if self._stop.is_set():
                return
            if frames is None:
                self._timeouts += 1
                timeouts_in_a_row += 1
                if timeouts_in_a_row >= self._config.reset_after_timeouts:
                    timeouts_in_a_row = 0
                    self._recover()
                continue
            timeouts_in_a_row = 0
            try:
                frame = self._convert(frames)
            except Exception as error:  # a malformed frameset is dropped, not fatal
                self._last_error = f"frame conversion failed: {error!r}"
                log.warning("camera: %s", self._last_error)
                continue
            if frame is not None:
                with self._lock:
                    self._latest = frame
                self._frames += 1
                self._first.set()

    def _recover(self) -> None:
        """Hardware reset and reopen, after ``reset_after_timeouts`` timeouts in a row."""
        log.warning("camera: %d frame timeouts in a row on %s: hardware reset and reconnect",
                    self._config.reset_after_timeouts, self._source.description)
        self._resets += 1
        self._number_offset = self._last_number
        try:
            self._source.stop()
            self._source.hardware_reset()
            self._open_source()
        except Exception as error:  # keep trying on the next round of timeouts; reads report the age
            self._last_error = f"reconnect failed: {error}"
            log.error("camera: %s", self._last_error)
            time.sleep(min(1.0, self._config.frame_timeout_ms / 1000))

    def _convert(self, frames) -> Optional[CameraFrame]:
        arrival = self._clock()
        if self._align is not None:
            if not frames.get_depth_frame():
                return None  # the first framesets of a stream can lack one of the two
            frames = self._align.process(frames)
        color_frame = frames.get_color_frame()
        if not color_frame:
            return None
        color = np.array(np.asanyarray(color_frame.get_data()), dtype=np.uint8, copy=True)
        depth = None
        if self._align is not None:
            depth_frame = frames.get_depth_frame()
            if not depth_frame:
                return None
            depth = np.asanyarray(depth_frame.get_data()).astype(np.float32) * np.float32(
                depth_frame.as_depth_frame().get_units())
        if color.shape != (self._config.height, self._config.width, 3):
            raise DeviceError(f"colour frame {color.shape} differs from the configured "
                              f"{self._config.width}x{self._config.height}")
        number = self._number_offset + int(color_frame.get_frame_number())
        number = max(number, self._last_number)
        self._last_number = number
        timestamp = max(self._capture_time(color_frame, arrival), self._last_timestamp)
        self._last_timestamp = timestamp
        return CameraFrame(color, depth, number, timestamp)

    def _capture_time(self, frame, arrival: float) -> float:
        if frame.get_frame_timestamp_domain() not in self._synced_domains:
            return arrival
        age = time.time() - frame.get_timestamp() / 1000.0
        return arrival - float(np.clip(age, 0.0, MAX_TIMESTAMP_AGE_S))

    # -- the contract
    def _read(self) -> CameraFrame:
        with self._lock:
            frame = self._latest
        if frame is None:
            raise DeviceTimeoutError(f"camera: no frame yet ({self._last_error or 'starting'})")
        age = self._clock() - frame.timestamp
        if age > self._config.max_frame_age_s:
            raise DeviceTimeoutError(f"camera: the newest frame is {age * 1000:.0f} ms old (limit "
                                     f"{self._config.max_frame_age_s * 1000:.0f} ms): the camera stalled "
                                     f"({self._timeouts} timeouts, {self._resets} resets; {self._last_error or '-'})")
        return frame
