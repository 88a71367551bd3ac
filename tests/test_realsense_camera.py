"""RealSenseCamera on pyrealsense2's software device: synthetic colour + depth through the real SDK frames,
the syncer's matcher and rs.align; the grabber thread, frame age, stall recovery (also when a reconnection
fails or hangs), exposure, the checker."""
import functools
import logging
import os
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np
import pyrealsense2 as rs  # installed by make install (with libusb-1.0): a broken install fails, never skips
import pytest

from drivers.checker import check_camera
from drivers.clock import RealClock
from drivers.config import CameraConfig
from drivers.base import Lifecycle
from drivers.errors import DeviceConnectionError, DeviceError, DeviceTimeoutError, MissingExtraError
from drivers.realsense import source as source_module
from drivers.realsense import sdk as rs_sdk
from drivers.realsense.camera import RealSenseCamera
from drivers.realsense.source import PipelineSource
from drivers.realsense.software import SoftwareD435
from drivers.registry import BackendContext, create_camera

W, H = 320, 240


def square_scene(index):
    """Colour: grey level = frame index; depth: a 40 px square at 1.0 m, unknown (0) elsewhere."""
    color = np.full((H, W, 3), index % 256, np.uint8)
    depth = np.zeros((H, W), np.float32)
    depth[100:140, 140:180] = 1.0
    return color, depth


def camera(depth=True, scene=square_scene, source_type=SoftwareD435, **config):
    source = source_type(width=W, height=H, fps=30, depth=depth, scene=scene, focal_px=600.0, baseline_m=0.015,
                         capture_latency_ms=config.pop("latency_ms", 0.0))
    settings = CameraConfig(type="realsense", width=W, height=H, fps=30, depth=depth, **config)
    return RealSenseCamera(settings, clock=time.monotonic, source=source), source


def newest_number(cam) -> int:
    try:
        return cam.read().frame_number
    except DeviceTimeoutError:  # stale while the camera recovers
        return -1


def wait_until(condition, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_depth_is_aligned_to_colour_through_rs_align():
    cam, _ = camera()
    with cam:
        frame = cam.read()
        assert frame.color.shape == (H, W, 3) and frame.depth.shape == (H, W)
        columns = np.flatnonzero(frame.depth[120] > 0)
        # depth sits 15 mm beside colour: at 1 m the square moves 600 * 0.015 / 1.0 = 9 px to the right
        assert columns.min() == pytest.approx(140 + 9, abs=1) and columns.max() == pytest.approx(179 + 9, abs=1)
        assert np.allclose(frame.depth[frame.depth > 0], 1.0, atol=1e-3)  # z16 millimetres -> metres
        assert frame.depth[50, 50] == 0.0  # unknown stays 0
        assert not frame.color.flags.writeable and not frame.depth.flags.writeable
        first = frame.frame_number
        assert wait_until(lambda: newest_number(cam) >= first + 3)
        later = cam.read()
        assert int(later.color[0, 0, 0]) == later.frame_number % 256  # the pixels of that very frame


def test_the_newest_frame_carries_its_capture_age():
    cam, _ = camera(latency_ms=40.0)
    with cam:
        frame = cam.read()
        age = frame.age(time.monotonic())
        assert age >= 0.04  # the system_time stamp is mapped onto the daemon clock (no upper bound: the
        # machine's load adds to it; an arrival-time stamp, the unmapped fallback, would be younger than 40 ms)


class HeldInWait(SoftwareD435):
    """After ``hold()`` every wait() of the grabber blocks, delivering nothing, until the test lets it time out
    (``let_go(n)``: that many waits return None, as a stalled camera's do); ``unhold()`` ends it.
    ``held_waits``: the held waits entered so far."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._held = threading.Event()
        self._let_go = threading.Semaphore(0)
        self.held_waits = 0

    def hold(self):
        self._held.set()

    def let_go(self, waits: int):
        for _ in range(waits):
            self._let_go.release()

    def unhold(self):
        self._held.clear()
        self._let_go.release()

    def wait(self, timeout_ms):
        if not self._held.is_set():
            return super().wait(timeout_ms)
        self.held_waits += 1
        self._let_go.acquire()
        return None


def read_elsewhere(cam, timeout_s: float = 10.0):
    """cam.read() on another thread: the frame it returned or the DeviceError it raised. Fails unless it
    returned within ``timeout_s`` (generous: with the grabber held, a read that waited for it, or for a frame
    timeout of 60 s, would not return at all)."""
    outcome = []

    def reader():
        try:
            outcome.append(cam.read())
        except DeviceError as error:
            outcome.append(error)

    thread = threading.Thread(target=reader, daemon=True)
    thread.start()
    thread.join(timeout_s)
    assert not thread.is_alive(), "read() waited for the grabber"
    return outcome[0]


def test_reading_does_not_wait_and_a_stalled_camera_is_an_error():
    # frame_timeout_ms 60 s, longer than read_elsewhere waits: a read that waited for a frame could not pass
    cam, source = camera(max_frame_age_s=0.15, frame_timeout_ms=60_000, reset_after_timeouts=1000,
                         source_type=HeldInWait)
    with cam:
        try:
            newest = cam.read().frame_number
            source.hold()
            assert wait_until(lambda: source.held_waits == 1)  # the grabber is stuck inside the SDK's wait
            answers = []

            def stale():
                answers.append(read_elsewhere(cam))
                return isinstance(answers[-1], DeviceError)

            assert wait_until(stale, 30)
            (error,), frames = answers[-1:], answers[:-1]
            assert isinstance(error, DeviceTimeoutError) and "ms old" in str(error)  # the reason, not a hang
            assert frames  # reads were answered before the frame grew too old
            # each read answered from the frame it had (the grabber may have published one more before it
            # got stuck), while no wait of the grabber had ended
            assert len({frame.frame_number for frame in frames}) <= 1
            assert all(frame.frame_number >= newest for frame in frames)
            assert source.held_waits == 1 and cam.stats.timeouts == 0
            source.let_go(2)  # two frame waits time out
            assert wait_until(lambda: cam.stats.timeouts == 2 and source.held_waits == 3)
            with pytest.raises(DeviceTimeoutError, match="ms old"):
                cam.read()
            assert cam.stats.timeouts == 2 and cam.stats.resets == 0
        finally:
            source.unhold()


def test_repeated_timeouts_lead_to_a_hardware_reset_and_reconnection():
    cam, source = camera(frame_timeout_ms=50, reset_after_timeouts=3)
    with cam:
        before = cam.read().frame_number
        source.stall()
        assert wait_until(lambda: cam.stats.resets >= 1)
        assert wait_until(lambda: newest_number(cam) > before + 2)  # flowing again, numbers still rising
        assert source.hardware_resets >= 1 and source.starts >= 2


class TimesOutOnCue(SoftwareD435):
    """Each wait() returns None at once (a frame timeout, as a camera warming up or stalled gives) while
    ``time_out(n)`` has waits left to spoil, then delivers again: the test says how many timeouts there are,
    not the machine's speed. ``before_first``: that many spoilt waits from start() on, before any frame."""

    def __init__(self, before_first: int = 0, **kwargs):
        super().__init__(**kwargs)
        self._lock = threading.Lock()
        self._spoil = before_first

    def time_out(self, waits: int):
        with self._lock:
            self._spoil += waits

    @property
    def left(self) -> int:
        with self._lock:
            return self._spoil

    def wait(self, timeout_ms):
        with self._lock:
            if self._spoil:
                self._spoil -= 1
                return None
        return super().wait(timeout_ms)


def test_timeouts_during_the_warm_up_do_not_reset_the_camera(monkeypatch):
    from drivers.realsense import camera as camera_module
    # No deadline on the warm-up here (a stream that never delivers is reset after WARM_UP_S: the test
    # after this one), so the rule is seen whatever the machine's speed: before the first frame a stream's
    # timeouts do not count toward a reset, after it the same number in a row does.
    monkeypatch.setattr(camera_module, "WARM_UP_S", 3600.0)
    limit = 3
    factory = functools.partial(TimesOutOnCue, before_first=limit)
    # frame_timeout_ms 2 s: the software device's own waits (a frame every 33 ms) never time out, only the
    # spoilt ones (which return at once) do
    cam, source = camera(frame_timeout_ms=2_000, reset_after_timeouts=limit, source_type=factory)
    with cam:  # connect returns with the first frame, after `limit` timeouts in a row
        cam.read()
        assert source.left == 0 and cam.stats.timeouts >= limit
        assert cam.stats.resets == 0 and source.hardware_resets == 0
        source.time_out(limit)  # once frames have come, the same timeouts in a row do reset it
        assert wait_until(lambda: cam.stats.resets == 1)
        assert wait_until(lambda: source.hardware_resets == 1 and source.starts == 2)
        assert cam.stats.timeouts >= 2 * limit


class NeverDelivers(SoftwareD435):
    """Starts, and never gives a frame (as a D435 that needs a hardware reset after power-up can)."""

    def wait(self, timeout_ms):
        time.sleep(timeout_ms / 1000)
        return None


def test_a_camera_that_never_delivers_is_reset_after_the_warm_up_within_connects_wait(monkeypatch):
    from drivers.realsense import camera as camera_module
    monkeypatch.setattr(camera_module, "WARM_UP_S", 0.3)
    monkeypatch.setattr(camera_module, "FIRST_FRAME_TIMEOUT_S", 1.5)
    cam, source = camera(frame_timeout_ms=50, reset_after_timeouts=2, source_type=NeverDelivers)
    with pytest.raises(DeviceTimeoutError, match="no frame within 1.5 s"):
        cam.connect()
    assert source.hardware_resets >= 1  # so the next reset_fault opens a freshly reset camera


def test_frames_that_cannot_be_converted_are_counted_and_named_when_none_comes(monkeypatch, caplog):
    from drivers.realsense import camera as camera_module
    monkeypatch.setattr(camera_module, "FIRST_FRAME_TIMEOUT_S", 0.5)
    source = SoftwareD435(width=W, height=H, fps=30, depth=False, scene=square_scene)
    cam = RealSenseCamera(CameraConfig(type="realsense", width=2 * W, height=2 * H, fps=30, depth=False),
                          clock=time.monotonic, source=source)  # the stream is not what the config says
    with caplog.at_level(logging.WARNING), pytest.raises(DeviceTimeoutError, match="differs from the configured"):
        cam.connect()
    assert cam.stats.errors >= 5  # every frame counted, ...
    assert len([r for r in caplog.records if "conversion failed" in r.getMessage()]) == 1  # ... logged once


class CameraNotBackYet(SoftwareD435):
    """The first start() after a stop fails (the camera has not re-enumerated yet); wait() while stopped
    raises AttributeError, as PipelineSource once did."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.failed_starts = 0
        self.streaming = False

    def start(self):
        if self.starts >= 1 and self.failed_starts == 0:
            self.failed_starts += 1
            raise DeviceConnectionError("no RealSense camera found")
        super().start()
        self.streaming = True

    def stop(self):
        super().stop()
        self.streaming = False

    def wait(self, timeout_ms):
        if not self.streaming:
            raise AttributeError("'NoneType' object has no attribute 'try_wait_for_frames'")
        return super().wait(timeout_ms)


def grabbers() -> list[threading.Thread]:
    return [thread for thread in threading.enumerate() if thread.name == "realsense-grabber"]


def test_a_failed_reconnection_is_retried_until_frames_flow_again():
    cam, source = camera(frame_timeout_ms=50, reset_after_timeouts=2, source_type=CameraNotBackYet)
    with cam:
        [grabber] = grabbers()
        before = cam.read().frame_number
        source.stall()
        assert wait_until(lambda: source.failed_starts == 1)
        assert grabber.is_alive()
        assert wait_until(lambda: newest_number(cam) > before + 2)  # the retry reconnected
        assert grabbers() == [grabber]
        stats = cam.stats
        assert stats.resets >= 2 and stats.errors >= 1 and source.starts >= 2


def test_an_sdk_error_while_starting_is_a_connection_error_and_leaves_nothing_streaming():
    class NoSensor(SoftwareD435):
        stops = 0

        def color_sensor(self):
            raise RuntimeError("failed to set power state")  # what pyrealsense2 raises

        def stop(self):
            NoSensor.stops += 1
            super().stop()

    cam, source = camera(source_type=NoSensor)
    with pytest.raises(DeviceConnectionError, match="cannot start streaming: failed to set power state"):
        cam.connect()
    assert NoSensor.stops == 1 and source.starts == 1 and grabbers() == []
    assert cam.lifecycle is Lifecycle.DISCONNECTED


def test_any_error_from_the_source_is_counted_and_logged_once_per_episode(caplog):
    failures = threading.Semaphore(0)

    class Failing(SoftwareD435):
        def wait(self, timeout_ms):
            if failures.acquire(blocking=False):
                raise ValueError("not an SDK error")
            return super().wait(timeout_ms)

    cam, _ = camera(frame_timeout_ms=50, reset_after_timeouts=1000, source_type=Failing)
    with cam, caplog.at_level(logging.INFO, logger="dnctl.realsense"):
        [grabber] = grabbers()
        before = cam.read().frame_number
        failures.release(5)
        assert wait_until(lambda: cam.stats.errors == 5 and newest_number(cam) > before + 2)
        assert grabbers() == [grabber] and "not an SDK error" in cam.stats.last_error
    logged = [record for record in caplog.records if "not an SDK error" in record.getMessage()]
    assert len(logged) == 1 and logged[0].levelno == logging.ERROR
    assert any("frames flowing again" in record.getMessage() for record in caplog.records)


class HangingReset(SoftwareD435):
    """hardware_reset() blocks until ``release`` is set, whatever the stop event says: stuck in the SDK."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.resetting, self.release = threading.Event(), threading.Event()

    def hardware_reset(self, stop=None):
        self.resetting.set()
        self.release.wait()
        super().hardware_reset(stop)


def test_frame_numbers_keep_rising_across_a_disconnect_and_connect():
    cam, source = camera()
    with cam:
        assert wait_until(lambda: newest_number(cam) >= 5)
        before = cam.read().frame_number
    with cam:  # connect returns once the first frame of the new stream (numbered 1 by the device) is in
        first = cam.read().frame_number
        assert first > before
        assert wait_until(lambda: newest_number(cam) > first)  # and they go on rising
    assert source.starts == 2


def test_connect_refuses_while_the_old_grabber_is_stuck_in_a_hardware_reset():
    cam, source = camera(frame_timeout_ms=50, reset_after_timeouts=2, source_type=HangingReset)
    cam.connect()
    [old] = grabbers()
    source.stall()
    assert source.resetting.wait(5)
    cam.disconnect()  # gives up waiting for the grabber after its join timeout
    assert old.is_alive()
    with pytest.raises(DeviceConnectionError, match=r"still inside a hardware reset; try again in \d+ s"):
        cam.connect()
    assert grabbers() == [old] and source.starts == 1  # no second grabber, the source left alone
    source.release.set()
    old.join(timeout=5)
    assert not old.is_alive() and source.starts == 1  # stopped, not reopened
    with cam:
        [new] = grabbers()
        assert new is not old and cam.read().frame_number >= 1
    assert grabbers() == []


def test_a_stopped_pipeline_source_waits_for_nothing_and_a_stop_ends_its_reset_wait():
    source = PipelineSource(CameraConfig(type="realsense", serial="000000000042"), rs)
    assert source.wait(10) is None  # never started: nothing to wait for
    stop = threading.Event()
    stop.set()
    source.hardware_reset(stop)  # returns at once instead of waiting 15 s for a camera that is not there


class PluggableD435:
    """A device handle for FakeRs; once unplugged its calls raise, like the SDK's for a device gone."""

    def __init__(self, serial, usb="3.2"):
        self.serial, self.usb, self.unplugged = serial, usb, False

    def supports(self, field):
        return True

    def get_info(self, field):
        if self.unplugged:
            raise RuntimeError("device disconnected")
        return {"serial": self.serial, "usb": self.usb}.get(field, field)

    def hardware_reset(self):
        self.get_info("serial")


class FakeRs:
    """The part of pyrealsense2 that PipelineSource.start/hardware_reset and list_devices touch."""

    camera_info = SimpleNamespace(name="name", serial_number="serial", firmware_version="firmware",
                                  usb_type_descriptor="usb")
    stream = SimpleNamespace(color="color", depth="depth")
    format = SimpleNamespace(bgr8="bgr8", z16="z16")

    def __init__(self, *devices):
        self.devices = list(devices)

    def context(self):
        return SimpleNamespace(query_devices=lambda: list(self.devices))

    def config(self):
        return SimpleNamespace(enable_device=lambda serial: None, enable_stream=lambda *args: None)

    def pipeline(self):
        return SimpleNamespace(start=lambda settings: SimpleNamespace(get_device=lambda: self.devices[0]),
                               stop=lambda: None)


def test_a_camera_on_a_usb_2_link_is_named_in_a_warning_and_in_the_error(caplog):
    sdk = FakeRs(PluggableD435("123", usb="2.1"))
    source = PipelineSource(CameraConfig(type="realsense", serial=""), sdk)
    with caplog.at_level(logging.WARNING, logger="dnctl.realsense"):
        source.start()
    assert any("USB 2.1 link" in record.getMessage() for record in caplog.records)

    def refuse(settings):
        raise RuntimeError("Couldn't resolve requests")

    sdk.pipeline = lambda: SimpleNamespace(start=refuse, stop=lambda: None)
    with pytest.raises(DeviceConnectionError, match=r"Couldn't resolve requests \(it is on a USB 2.1 link"):
        source.start()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="dnctl.realsense"):
        PipelineSource(CameraConfig(type="realsense", serial=""), FakeRs(PluggableD435("9"))).start()
    assert not caplog.records  # USB 3: nothing to say


def test_a_reset_after_an_unplug_waits_for_the_camera_it_had(monkeypatch):
    monkeypatch.setattr(source_module, "RESET_SETTLE_S", 0.0)
    monkeypatch.setattr(source_module, "RECONNECT_WAIT_S", 0.1)
    camera_123 = PluggableD435("123")
    sdk = FakeRs(camera_123)
    source = PipelineSource(CameraConfig(type="realsense", serial=""), sdk)  # the first camera found
    source.start()
    source.stop()
    camera_123.unplugged, sdk.devices = True, []
    for _ in range(2):  # the grabber retries: the serial is remembered, not read from the dead handle
        with pytest.raises(DeviceConnectionError, match="RealSense 123 did not come back"):
            source.hardware_reset()
    sdk.devices = [PluggableD435("123")]  # plugged in again
    source.hardware_reset()
    source.start()
    assert source.description == "RealSense name 123"


def test_exposure_settings_reach_the_colour_sensor():
    cam, source = camera(depth=False, exposure_us=2_000)
    with cam:
        sensor = source.color_sensor()
        assert sensor.get_option(rs.option.enable_auto_exposure) == 0
        assert sensor.get_option(rs.option.exposure) == 20  # 100 us units
    cam, source = camera(depth=False, exposure_us=0)
    with cam:
        sensor = source.color_sensor()
        assert sensor.get_option(rs.option.enable_auto_exposure) == 1
        assert sensor.get_option(rs.option.auto_exposure_priority) == 0  # the rate holds under auto exposure


@pytest.mark.parametrize("depth", [True, False])
def test_contract_checker_over_the_software_device(depth):
    check_camera(lambda: camera(depth=depth)[0])


def test_a_missing_sdk_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(MissingExtraError, match=r"dnctl\[realsense\]"):
        rs_sdk.import_rs()


@pytest.mark.hardware
def test_contract_checker_over_a_real_d435():
    settings = CameraConfig(type="realsense", serial=os.environ.get("DNCTL_REALSENSE_SERIAL", ""), depth=True)
    check_camera(lambda: create_camera(settings, BackendContext(None, RealClock())))


class EveryOtherFrameLost(SoftwareD435):
    """Numbers its frames 2, 4, 6, ...: every other frame the camera took never arrives."""

    def _push(self, sensor, profile, pixels, bpp, index, timestamp_ms):
        super()._push(sensor, profile, pixels, bpp, 2 * index, timestamp_ms)


def test_the_camera_s_stats_are_its_diagnostics_and_count_frames_that_never_arrived():
    cam, _ = camera()
    with cam:
        assert wait_until(lambda: cam.stats.frames >= 3)
        assert cam.diagnostics().frames >= 3 and cam.diagnostics().resets == 0 and cam.diagnostics().skipped == 0
    cam, _ = camera(depth=False, source_type=EveryOtherFrameLost)
    with cam:
        assert wait_until(lambda: cam.stats.frames >= 6)
        stats = cam.stats
        assert stats.frames - 2 <= stats.skipped <= stats.frames + 1  # one lost before each published but the first
    from dataclasses import asdict
    from tools.cmd_daemon import _diagnostics_lines
    (line,) = _diagnostics_lines({"camera": asdict(stats), "motors": None})  # as `dnctl status` shows it
    assert line.startswith(f"camera    {stats.frames} frames ({stats.skipped} not delivered), 0 timeouts")


# --- what rs.pipeline does that a bare syncer does not ------------------------------------------------------
def record_depth_stall(path: str, frames: int = 60, depth_until: int = 20, size=(64, 48), fps: int = 30) -> None:
    """A .bag of a software D435 whose depth stream stops after frame ``depth_until`` while colour goes on
    (librealsense #3906). Colour frame n has grey level n, depth frame n reads 1000 + n mm."""
    w, h = size

    def stream(kind, uid, bpp, fmt):
        intrinsics = rs.intrinsics()
        intrinsics.width, intrinsics.height, intrinsics.ppx, intrinsics.ppy = w, h, w / 2, h / 2
        intrinsics.fx = intrinsics.fy = 60.0
        intrinsics.model, intrinsics.coeffs = rs.distortion.none, [0.0] * 5
        video = rs.video_stream()
        video.type, video.index, video.uid, video.width, video.height = kind, 0, uid, w, h
        video.fps, video.bpp, video.fmt, video.intrinsics = fps, bpp, fmt, intrinsics
        return video

    device = rs.software_device()
    device.register_info(rs.camera_info.name, "software D435")
    device.register_info(rs.camera_info.serial_number, "0042")
    depth_sensor = device.add_sensor("Stereo Module")
    depth_profile = depth_sensor.add_video_stream(stream(rs.stream.depth, 0, 2, rs.format.z16))
    depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
    color_sensor = device.add_sensor("RGB Camera")
    color_profile = color_sensor.add_video_stream(stream(rs.stream.color, 1, 3, rs.format.bgr8))
    identity = rs.extrinsics()
    identity.rotation, identity.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0, 0]
    depth_profile.register_extrinsics_to(color_profile, identity)
    recorder = rs.recorder(path, device)
    sensors = recorder.query_sensors()
    for sensor in sensors:
        sensor.open(sensor.get_stream_profiles()[0])
        sensor.start(lambda frame: None)
    alive, start_ms = [], time.time() * 1000

    def push(sensor, profile, pixels, bpp, number, timestamp):
        frame = rs.software_video_frame()
        frame.pixels, frame.bpp, frame.stride = pixels, bpp, w * bpp
        frame.timestamp, frame.domain, frame.frame_number = timestamp, rs.timestamp_domain.system_time, number
        frame.profile = profile.as_video_stream_profile()
        if bpp == 2:
            frame.depth_units = 0.001
        sensor.on_video_frame(frame)

    for n in range(1, frames + 1):
        timestamp = start_ms + n * 1000 / fps
        color, depth = np.full((h, w, 3), n % 256, np.uint8), np.full((h, w), 1000 + n, np.uint16)
        alive.append((color, depth))  # the SDK does not copy the pixels
        if n <= depth_until:
            push(depth_sensor, depth_profile, depth, 2, n, timestamp)
        push(color_sensor, color_profile, color, 3, n, timestamp)
        time.sleep(0.002)
    for sensor in sensors:
        sensor.stop()
        sensor.close()
    del recorder, sensors


class PipelinePlayback:
    """A FrameSource as PipelineSource is (rs.pipeline, try_wait_for_frames), playing a recording."""

    description = "pipeline playback"

    def __init__(self, path: str):
        self.path, self.pipeline, self.device = path, None, None

    def start(self):
        settings = rs.config()
        settings.enable_device_from_file(self.path, repeat_playback=False)
        self.pipeline = rs.pipeline()
        self.device = self.pipeline.start(settings).get_device()
        self.device.as_playback().set_real_time(False)

    def wait(self, timeout_ms):
        ok, frames = self.pipeline.try_wait_for_frames(int(timeout_ms))
        return frames if ok else None

    def color_sensor(self):
        return self.device.first_color_sensor()

    def hardware_reset(self, stop=None):
        pass

    def stop(self):
        if self.pipeline is not None:
            try:
                self.pipeline.stop()
            except RuntimeError:
                pass
            self.pipeline = None


def test_a_stalled_depth_stream_is_not_published_as_fresh_frames(tmp_path, monkeypatch):
    # rs.pipeline puts the last frame of each stream into every frameset: once depth stops, colour keeps
    # coming with depth frame 20 forever. Those framesets must not pass for fresh frames.
    path = str(tmp_path / "depth_stall.db3")
    record_depth_stall(path)
    cam = RealSenseCamera(CameraConfig(type="realsense", width=64, height=48, fps=30, depth=True,
                                       frame_timeout_ms=300, max_frame_age_s=5.0),
                          clock=time.monotonic, source=PipelinePlayback(path))
    monkeypatch.setattr(cam, "_apply_exposure", lambda sensor: None)  # a playback sensor has no options
    published = []
    convert = cam._convert
    monkeypatch.setattr(cam, "_convert", lambda frames: (lambda frame: published.append(frame) or frame)(
        convert(frames)))
    cam.connect()
    try:
        assert wait_until(lambda: cam.stats.timeouts > 0)  # the recording has been played to its end
    finally:
        cam.disconnect()
    frames = [frame for frame in published if frame is not None]
    colour = [int(frame.color[0, 0, 0]) for frame in frames]
    assert max(colour) == 21 and len(published) > len(frames) + 20  # colour 22..60 came, and was dropped
    assert all(round(float(frame.depth.max()) * 1000) == min(n, 20) + 1000 for frame, n in zip(frames, colour))


class RestartedInsideTheSdk(SoftwareD435):
    """As librealsense's pipeline does after a lost device comes back inside try_wait_for_frames: the stream
    starts again (frame numbers from 1, the sensor at its defaults) without the backend's start()."""

    def restart_behind_the_backends_back(self):
        SoftwareD435.stop(self)
        SoftwareD435.start(self)


def test_a_stream_restarted_by_the_sdk_keeps_numbers_rising_and_the_exposure():
    cam, source = camera(depth=False, source_type=RestartedInsideTheSdk, exposure_us=4_000, max_frame_age_s=5.0,
                         frame_timeout_ms=50)  # the grabber is soon back from its wait on the old stream
    with cam:
        assert wait_until(lambda: newest_number(cam) > 20)
        before = newest_number(cam)
        source.restart_behind_the_backends_back()
        assert wait_until(lambda: newest_number(cam) > before + 10)  # before: pinned at `before` for ever
        sensor = source.color_sensor()
        assert sensor.get_option(rs.option.enable_auto_exposure) == 0 and sensor.get_option(rs.option.exposure) == 40
        assert cam.stats.resets == 1


def test_a_frame_says_when_it_became_readable():
    cam, _ = camera(depth=True, latency_ms=20.0)
    with cam:
        assert wait_until(lambda: newest_number(cam) > 5)
        frame = cam.read()
        # received after the capture (20 ms of latency), and no later than now
        assert frame.timestamp + 0.015 <= frame.received <= time.monotonic()
