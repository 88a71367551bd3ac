"""A D435 made of pyrealsense2's ``software_device``: synthetic colour (+ depth) frames pushed in real time
through the real SDK (frame objects, the syncer's matcher, ``rs.align``), with the faults of the field.

``SoftwareD435`` is a ``FrameSource``: give it to ``RealSenseCamera(source=...)`` to run the whole backend
without a camera. Its depth sensor sits ``baseline_m`` to the left of the colour sensor (registered as
extrinsics), so aligning depth to colour shifts an object at z metres by ``focal_px * baseline_m / z``
pixels, as on the device. ``stall()`` stops delivery until ``hardware_reset()`` (the "Frame didn't arrive
within 5000" failure and its usual cure).
"""
from __future__ import annotations

import collections
import threading
import time
from typing import Callable, Optional

import numpy as np

from drivers.realsense.sdk import import_rs

# frame index -> (colour (H, W, 3) uint8 BGR, depth (H, W) float32 metres or None)
SyntheticScene = Callable[[int], tuple[np.ndarray, Optional[np.ndarray]]]
DEPTH_UNITS_M = 0.001


def moving_disc(width: int, height: int, fps: int) -> SyntheticScene:
    """A bright disc circling on a dark background (the paper's black curtain) at 0.6 m in front of a wall
    at 1.0 m; one revolution every 2 s."""
    ys, xs = np.mgrid[0:height, 0:width]

    def scene(index: int):
        angle = 2 * np.pi * index / (2 * fps)
        cx, cy = width / 2 + 0.3 * width * np.cos(angle), height / 2 + 0.3 * height * np.sin(angle)
        inside = (xs - cx) ** 2 + (ys - cy) ** 2 < (0.06 * width) ** 2
        color = np.full((height, width, 3), 18, np.uint8)
        color[inside] = (225, 230, 235)
        depth = np.where(inside, 0.6, 1.0).astype(np.float32)
        return color, depth

    return scene


class SoftwareD435:
    """See the module docstring. ``capture_latency_ms``: how old each frame is when pushed (its system_time
    timestamp lies that far in the past), so the backend's age estimate can be checked."""

    def __init__(self, *, width: int = 640, height: int = 480, fps: int = 30, depth: bool = True,
                 serial: str = "000000000001", scene: Optional[SyntheticScene] = None, baseline_m: float = 0.015,
                 focal_px: float = 600.0, capture_latency_ms: float = 0.0):
        self.width, self.height, self.fps, self.depth = width, height, fps, depth
        self.serial = serial
        self.scene = scene or moving_disc(width, height, fps)
        self.baseline_m, self.focal_px = baseline_m, focal_px
        self.capture_latency_ms = capture_latency_ms
        self.description = f"software D435 {serial}"
        self.hardware_resets = 0
        self.starts = 0
        self._rs = import_rs()
        self._stalled = threading.Event()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._alive: collections.deque = collections.deque(maxlen=16)  # the SDK does not copy pixels

    # -- the device
    def _intrinsics(self):
        rs = self._rs
        intrinsics = rs.intrinsics()
        intrinsics.width, intrinsics.height = self.width, self.height
        intrinsics.ppx, intrinsics.ppy = self.width / 2, self.height / 2
        intrinsics.fx = intrinsics.fy = self.focal_px
        intrinsics.model = rs.distortion.none
        intrinsics.coeffs = [0.0] * 5
        return intrinsics

    def _range(self, low: float, high: float, step: float, default: float):
        # set by name: pyrealsense2 2.59's positional option_range(min, max, step, default) swaps the last two
        span = self._rs.option_range()
        span.min, span.max, span.step, span.default = low, high, step, default
        return span

    def _stream(self, kind, uid: int, bpp: int, fmt):
        rs = self._rs
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid = kind, 0, uid
        stream.width, stream.height, stream.fps, stream.bpp, stream.fmt = self.width, self.height, self.fps, bpp, fmt
        stream.intrinsics = self._intrinsics()
        return stream

    def start(self) -> None:
        rs = self._rs
        device = rs.software_device()
        device.register_info(rs.camera_info.name, "Software D435")
        device.register_info(rs.camera_info.serial_number, self.serial)
        color_sensor = device.add_sensor("RGB Camera")
        color_profile = color_sensor.add_video_stream(self._stream(rs.stream.color, 1, 3, rs.format.bgr8))
        color_sensor.add_option(rs.option.enable_auto_exposure, self._range(0, 1, 1, 1), True)
        color_sensor.add_option(rs.option.auto_exposure_priority, self._range(0, 1, 1, 1), True)
        color_sensor.add_option(rs.option.exposure, self._range(1, 10000, 1, 156), True)  # D435 RGB: 100 us
        sensors = [(color_sensor, color_profile)]
        self._depth_sensor = self._depth_profile = None
        if self.depth:
            depth_sensor = device.add_sensor("Stereo Module")
            depth_profile = depth_sensor.add_video_stream(self._stream(rs.stream.depth, 0, 2, rs.format.z16))
            depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS_M)
            extrinsics = rs.extrinsics()
            extrinsics.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
            extrinsics.translation = [self.baseline_m, 0.0, 0.0]
            depth_profile.register_extrinsics_to(color_profile, extrinsics)
            sensors.insert(0, (depth_sensor, depth_profile))
            self._depth_sensor, self._depth_profile = depth_sensor, depth_profile
        device.create_matcher(rs.matchers.default)
        self._syncer = rs.syncer()
        for sensor, profile in sensors:
            sensor.open(profile)
            sensor.start(self._syncer)
        self._device, self._sensors = device, sensors
        self._color_sensor, self._color_profile = color_sensor, color_profile
        self.starts += 1
        self._stop.clear()
        self._thread = threading.Thread(target=self._push_loop, name="software-d435", daemon=True)
        self._thread.start()

    def _push(self, sensor, profile, pixels: np.ndarray, bpp: int, index: int, timestamp_ms: float) -> None:
        rs = self._rs
        frame = rs.software_video_frame()
        frame.pixels = pixels
        frame.bpp, frame.stride = bpp, self.width * bpp
        frame.timestamp, frame.domain = timestamp_ms, rs.timestamp_domain.system_time
        frame.frame_number = index
        frame.profile = profile.as_video_stream_profile()
        if bpp == 2:
            frame.depth_units = DEPTH_UNITS_M
        sensor.on_video_frame(frame)

    def _push_loop(self) -> None:
        period, index = 1.0 / self.fps, 0
        next_time = time.monotonic()
        while not self._stop.is_set():
            next_time += period
            delay = next_time - time.monotonic()
            if delay > 0 and self._stop.wait(delay):
                return
            if self._stalled.is_set():
                continue
            index += 1
            color, depth = self.scene(index)
            color = np.ascontiguousarray(color, dtype=np.uint8)
            timestamp_ms = time.time() * 1000.0 - self.capture_latency_ms
            buffers = [color]
            if self.depth:
                raw = np.ascontiguousarray(np.rint(np.asarray(depth) / DEPTH_UNITS_M).astype(np.uint16))
                buffers.append(raw)
                self._push(self._depth_sensor, self._depth_profile, raw, 2, index, timestamp_ms)
            self._push(self._color_sensor, self._color_profile, color, 3, index, timestamp_ms)
            self._alive.append(buffers)

    # -- the FrameSource protocol
    def wait(self, timeout_ms: int):
        ok, frames = self._syncer.try_wait_for_frames(int(timeout_ms))
        return frames if ok else None

    def color_sensor(self):
        return self._color_sensor

    def hardware_reset(self, stop: Optional[threading.Event] = None) -> None:
        self.hardware_resets += 1
        self._stalled.clear()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        for sensor, _ in getattr(self, "_sensors", ()):
            try:
                sensor.stop()
                sensor.close()
            except RuntimeError:
                pass
        self._sensors = ()

    # -- fault injection
    def stall(self) -> None:
        """Stop delivering frames until hardware_reset()."""
        self._stalled.set()
