"""RealSenseCamera: the Camera backend on pyrealsense2.

A grabber thread waits on the source (``frame_timeout_ms`` per wait), aligns depth to colour with
``rs.align(rs.stream.color)`` when depth is on, copies the pixels out of the SDK's buffers, and publishes
the newest CameraFrame under a lock; read() only takes that reference, so it never blocks the loop.

Timestamps are on the daemon's clock. With a host-synchronised frame timestamp (global_time or system_time
domain, the D435 default with global time enabled) the capture time is mapped onto it: ``now - (wall time -
frame time)``, clamped to [now - 1 s, now]; otherwise the arrival time is used. read() raises
DeviceTimeoutError when no frame has arrived yet or the newest one is older than ``max_frame_age_s`` (the loop
turns that into a fault). After ``reset_after_timeouts`` consecutive wait timeouts (a new stream's once it has
delivered a frame, or ``WARM_UP_S`` after it started) the grabber hardware-resets the camera and opens it
again (``stats.resets``); frame numbers stay increasing across the reconnection. A failed reconnection (camera
unplugged, not back yet) is retried after a pause of ``frame_timeout_ms`` (at most 1 s) until it works or the
camera is disconnected. Any error from the source is counted (``stats.errors``), kept in ``stats.last_error``
and logged once per episode (until frames flow again): the grabber does not end while the camera is connected
(a bug in it is logged, and read() raises DeviceError with it).

Each connect() starts a grabber with its own stop event; disconnect() waits at most ``JOIN_TIMEOUT_S`` for
it. A grabber that outlives that (stuck inside the SDK, e.g. in a hardware reset) stops the source itself
when it returns, and connect() raises DeviceConnectionError until then rather than start a second grabber
on the same device.

With depth on, a frameset is published only with fresh depth (rs.pipeline repeats the last frame of a stream
that stalls, so colour would come with frozen depth): one repeat passes, more are dropped, and framesets
without fresh depth for as long as ``reset_after_timeouts`` timeouts take get the hardware reset too. Colour
frame numbers that go back mean librealsense restarted the stream itself (after a lost device came back
inside a wait): numbering continues and the exposure is set again. Each frame carries ``received``, when it
was ready to read, on the daemon's clock: the loop phases its cycles on it.

Exposure: ``exposure_us = 0`` keeps auto exposure with auto_exposure_priority off (so auto exposure may not
lower the frame rate); otherwise auto exposure is off and the colour sensor's exposure is set (in its unit
of 100 us, clamped to the sensor's range).
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

from drivers.base import Camera
from drivers.config import CameraConfig
from drivers.errors import DeviceConnectionError, DeviceError, DeviceTimeoutError
from drivers.realsense.sdk import import_rs
from drivers.realsense.source import RECONNECT_WAIT_S, FrameSource, PipelineSource
from drivers.types import CameraFrame

log = logging.getLogger("dnctl.realsense")

FIRST_FRAME_TIMEOUT_S = 10.0  # warm-up: the first frames of a D435 can take seconds
# A stream's frame timeouts count toward a hardware reset only this long after it started, if it has given
# no frame yet: a warm-up is not a stall, but a camera that never starts delivering still gets its reset
# (within connect()'s wait, so the next reset_fault finds a freshly reset camera).
WARM_UP_S = 4.0
COLOR_EXPOSURE_UNIT_US = 100.0
MAX_TIMESTAMP_AGE_S = 1.0
# Framesets in a row allowed to repeat the last depth frame (it came one period late) before they are dropped.
MAX_DEPTH_REPEATS = 1
# disconnect() runs on the daemon's control thread (reset_fault; systemd's WatchdogSec is 2 s): it lets the
# grabber finish its current frame wait (frame_timeout_ms, 1 s by default) but never waits longer than this
JOIN_TIMEOUT_S = 1.5


# Thresholds of camera_warnings: a D435 on a good USB 3 port delivers every frame.
SKIPPED_SHARE = 0.01
SKIPPED_MIN_FRAMES = 300  # 10 s at 30 Hz


def camera_warnings(stats: "CameraStats") -> tuple[str, ...]:
    """What to look at, from ``stats``; each text holds no live figure (`status` shows those), so it
    changes only when the condition does."""
    found = []
    seen = stats.frames + stats.skipped
    if seen >= SKIPPED_MIN_FRAMES and stats.skipped > SKIPPED_SHARE * seen:
        found.append(f"the camera loses more than {SKIPPED_SHARE:.0%} of its frames before they reach the "
                     "daemon: use a USB 3 port and cable, lower the CPU load (docs/hardware.md)")
    if stats.resets:
        found.append("the camera stopped delivering frames and was reset since it connected: check its USB "
                     "cable and port")
    if stats.errors:
        found.append("the camera reported errors since it connected (`dnctl status` shows the last)")
    return tuple(found)


@dataclass(frozen=True)
class CameraStats:
    """frames: framesets published. timeouts: wait timeouts since connect. resets: hardware resets tried,
    and stream restarts inside the SDK. errors: errors from the source (failed waits, conversions and
    reconnections). last_error: why the grabber last failed ("" if never). skipped: gaps in the colour frame
    numbers of the published frames within one stream: frames that never reached the grabber, or came
    without depth where depth is on."""

    frames: int
    timeouts: int
    resets: int
    errors: int
    last_error: str
    skipped: int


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
        self._stop = threading.Event()  # the current grabber's; a new one per connect
        self._thread: Optional[threading.Thread] = None
        self._resetting_since: Optional[float] = None  # monotonic time the grabber entered hardware_reset
        self._frames = self._timeouts = self._resets = self._errors = self._skipped = 0
        self._failing = False  # in an episode of source errors (logged once), until frames flow again
        self._stream_number: Optional[int] = None  # the last colour frame number of the current stream
        self._depth_number: Optional[int] = None  # the last depth frame number published from it
        self._depth_repeats = 0  # framesets in a row that came with that same depth frame
        self._stream_started = 0.0  # time.monotonic() when the current stream started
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

    def diagnostics(self) -> CameraStats:
        return self.stats

    def warnings(self) -> tuple[str, ...]:
        return camera_warnings(self.stats)

    @property
    def stats(self) -> CameraStats:
        return CameraStats(frames=self._frames, timeouts=self._timeouts, resets=self._resets, errors=self._errors,
                           last_error=self._last_error, skipped=self._skipped)

    # -- lifecycle
    def _connect(self) -> None:
        self._refuse_while_the_old_grabber_runs()
        self._rs = import_rs()
        self._source = self._given_source or PipelineSource(self._config, self._rs)
        self._align = self._rs.align(self._rs.stream.color) if self._config.depth else None
        self._synced_domains = (self._rs.timestamp_domain.global_time, self._rs.timestamp_domain.system_time)
        self._latest, self._fatal = None, None
        self._frames = self._timeouts = self._resets = self._errors = self._skipped = 0
        self._failing = False
        # A reopened stream counts from 1 again: continue after the last number handed out, so numbers keep
        # rising across a reconnect (a number not above the last one reads as the same frame again).
        self._number_offset = self._last_number
        self._open_source()
        self._first.clear()
        # a fresh event: an old grabber's is never cleared, so it can never come back to life
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._grab_loop, args=(self._stop,), name="realsense-grabber",
                                        daemon=True)
        self._thread.start()
        if not self._first.wait(FIRST_FRAME_TIMEOUT_S):
            self._shutdown()
            raise DeviceTimeoutError(f"{self._source.description}: no frame within {FIRST_FRAME_TIMEOUT_S} s of "
                                     f"starting ({self._last_error or 'nothing arrived'}); check the USB 3 link")

    def _disconnect(self) -> None:
        self._shutdown()

    def _shutdown(self) -> None:
        """Stop the grabber, waiting at most JOIN_TIMEOUT_S; one still running then stops the source itself."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=min(self._config.frame_timeout_ms / 1000 + 0.5, JOIN_TIMEOUT_S))
            if self._thread.is_alive():
                log.warning("camera: the grabber thread is still inside %s; it stops the camera when it returns",
                            "a hardware reset" if self._resetting_since is not None else "the SDK")
                return  # keep the reference: connect() refuses until it has gone
            self._thread = None
        if self._source is not None:
            self._source.stop()

    def _refuse_while_the_old_grabber_runs(self) -> None:
        """A second grabber on the same device would fight the first one over it: refuse until it has gone."""
        if self._thread is None or not self._thread.is_alive():
            return
        since = self._resetting_since
        if since is not None:
            left = max(1, math.ceil(RECONNECT_WAIT_S - (time.monotonic() - since)))  # PipelineSource's bound
            raise DeviceConnectionError(f"{self._source.description}: the previous camera thread is still inside "
                                        f"a hardware reset; try again in {left} s")
        left = max(1, math.ceil(self._config.frame_timeout_ms / 1000))
        raise DeviceConnectionError(f"{self._source.description}: the previous camera thread is still inside the "
                                    f"SDK (opening or waiting for the camera); try again in {left} s")

    def _open_source(self) -> None:
        """Start the stream and set the exposure; any failure (pyrealsense2 raises bare RuntimeErrors) stops
        the stream again and is a DeviceConnectionError, which the loop handles as a device fault."""
        self._new_stream()
        self._stream_started = time.monotonic()
        try:
            self._source.start()
            self._apply_exposure(self._source.color_sensor())
        except DeviceError:
            self._source.stop()
            raise
        except Exception as error:
            self._source.stop()
            raise DeviceConnectionError(f"{self._source.description}: cannot start streaming: {error}") from error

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
    def _grab_loop(self, stop: threading.Event) -> None:
        try:
            self._grab(stop)
        except Exception as error:  # a bug here, not a device error: make it loud, reads report it
            self._fatal = error
            log.exception("camera: the grabber thread failed")
        finally:
            try:
                self._source.stop()  # the grabber owns the source while it runs
            except Exception as error:
                log.warning("camera: stopping %s failed: %r", self._source.description, error)

    def _grab(self, stop: threading.Event) -> None:
        timeouts_in_a_row = 0
        streaming = True  # _connect opened the source
        # Framesets that arrive but give no frame (colour without fresh depth: a stalled depth stream) get
        # the reset that timeouts get, after as long as those would take.
        unusable_limit_s = self._config.reset_after_timeouts * self._config.frame_timeout_ms / 1000
        published_at = time.monotonic()
        while not stop.is_set():
            if not streaming:  # the last reconnection failed: back off, then try again
                if stop.wait(min(1.0, self._config.frame_timeout_ms / 1000)):
                    return
                streaming = self._recover(stop)
                continue
            try:
                frames = self._source.wait(self._config.frame_timeout_ms)
            except Exception as error:  # the SDK raises RuntimeError on device loss; any error is a lost frame
                frames = None
                self._failed(f"waiting for frames failed: {error!r}")
            if stop.is_set():
                return
            if frames is None:
                self._timeouts += 1
                warming_up = (self._stream_number is None
                              and time.monotonic() - self._stream_started < WARM_UP_S)
                timeouts_in_a_row += not warming_up
                if timeouts_in_a_row >= self._config.reset_after_timeouts:
                    timeouts_in_a_row = 0
                    log.warning("camera: %d frame timeouts in a row on %s: hardware reset and reconnect",
                                self._config.reset_after_timeouts, self._source.description)
                    streaming = self._recover(stop)
                    published_at = time.monotonic()
                continue
            try:
                frame = self._convert(frames)
            except Exception as error:  # a malformed frameset is dropped, not fatal; counted, logged once
                self._failed(f"frame conversion failed: {error!r}")
                continue
            if frame is None and self._stream_number is not None \
                    and time.monotonic() - published_at >= unusable_limit_s:
                log.warning("camera: frames arrive but none has fresh depth for %.1f s on %s (a stalled depth "
                            "stream): hardware reset and reconnect", unusable_limit_s, self._source.description)
                streaming = self._recover(stop)
                published_at = time.monotonic()
            if frame is not None:
                published_at = time.monotonic()
                timeouts_in_a_row = 0  # only a published frame counts: colour without depth is no recovery
                with self._lock:
                    self._latest = frame
                self._frames += 1
                self._first.set()
                if self._failing:
                    self._failing = False
                    log.info("camera: frames flowing again (%d errors so far)", self._errors)

    def _recover(self, stop: threading.Event) -> bool:
        """Hardware reset and reopen; False if that failed (the caller retries). Returns early on ``stop``."""
        self._resets += 1
        self._number_offset = self._last_number
        try:
            self._source.stop()
            self._resetting_since = time.monotonic()
            try:
                self._source.hardware_reset(stop)
            finally:
                self._resetting_since = None
            if stop.is_set():
                return False
            self._open_source()
            return True
        except Exception as error:  # reads report the frame age meanwhile
            self._failed(f"reconnect failed: {error!r}")
            return False

    def _failed(self, reason: str) -> None:
        """Count a source error and keep it for read(); log only the first of an episode."""
        self._errors += 1
        self._last_error = reason
        if self._failing:
            log.debug("camera: %s", reason)
            return
        self._failing = True
        log.error("camera: %s (retrying; further errors are not logged until frames flow again)", reason)

    def _convert(self, frames) -> Optional[CameraFrame]:
        arrival, arrival_wall = self._clock(), time.time()  # together: the align and copy below take ms
        color_frame = frames.get_color_frame()
        if not color_frame:
            return None
        raw = int(color_frame.get_frame_number())
        if self._stream_number is not None and raw < self._stream_number:  # never within one stream
            self._stream_restarted()
        if self._align is not None:
            if not self._fresh_depth(frames.get_depth_frame()):
                return None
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
        if self._stream_number is not None and raw > self._stream_number + 1:
            self._skipped += raw - self._stream_number - 1  # captured, never reached us (USB bandwidth, CPU)
        self._stream_number = raw if self._stream_number is None else max(raw, self._stream_number)
        number = self._number_offset + raw
        number = max(number, self._last_number)
        self._last_number = number
        timestamp = max(self._capture_time(color_frame, arrival, arrival_wall), self._last_timestamp)
        self._last_timestamp = timestamp
        return CameraFrame(color, depth, number, timestamp, received=self._clock())

    def _new_stream(self) -> None:
        """A new stream numbers its colour and depth frames afresh."""
        self._stream_number = self._depth_number = None
        self._depth_repeats = 0

    def _fresh_depth(self, depth_frame) -> bool:
        """Whether a frameset's depth frame may be published with its colour. rs.pipeline keeps the last
        frame of each stream and puts it into every frameset, so a depth stream that stalls (librealsense
        #3906) gives fresh colour with the same old depth forever: one repeat (a depth frame one period late)
        passes, more do not."""
        if not depth_frame:
            return False  # the first framesets of a stream can lack one of the two
        number = int(depth_frame.get_frame_number())
        if self._depth_number is not None and number <= self._depth_number:
            self._depth_repeats += 1
            return self._depth_repeats <= MAX_DEPTH_REPEATS
        self._depth_number, self._depth_repeats = number, 0
        return True

    def _stream_restarted(self) -> None:
        """The colour frame numbers began again within one stream: librealsense restarted the pipeline
        itself (inside a wait, after the device was lost and came back). Continue the numbers as after a
        reconnect, and set the exposure again: the restarted device has its defaults."""
        log.warning("camera: the stream on %s restarted inside the SDK (the camera was lost and came back): "
                    "frame numbers continue, exposure is set again", self._source.description)
        self._resets += 1
        self._number_offset = self._last_number
        self._new_stream()
        try:
            self._apply_exposure(self._source.color_sensor())
        except Exception as error:  # the frames still count; the exposure may be the camera's default
            self._failed(f"setting the exposure after the restart failed: {error!r}")

    def _capture_time(self, frame, arrival: float, arrival_wall: float) -> float:
        """The capture time on our clock: the arrival time less the frame's age at arrival, which the
        host-synced timestamp domains give in wall-clock ms (the arrival time itself otherwise)."""
        if frame.get_frame_timestamp_domain() not in self._synced_domains:
            return arrival
        age = arrival_wall - frame.get_timestamp() / 1000.0
        return arrival - float(np.clip(age, 0.0, MAX_TIMESTAMP_AGE_S))

    # -- the contract
    def _read(self) -> CameraFrame:
        if self._fatal is not None:
            raise DeviceError(f"camera: the grabber thread failed: {self._fatal!r}")
        with self._lock:
            frame = self._latest
        if frame is None:
            raise DeviceTimeoutError(f"camera: no frame yet ({self._last_error or 'starting'})")
        age = self._clock() - frame.timestamp
        if age > self._config.max_frame_age_s:
            raise DeviceTimeoutError(f"camera: the newest frame is {age * 1000:.0f} ms old (limit "
                                     f"{self._config.max_frame_age_s * 1000:.0f} ms): the camera stalled "
                                     f"({self._timeouts} timeouts, {self._resets} resets, {self._errors} errors; "
                                     f"{self._last_error or '-'})")
        return frame
