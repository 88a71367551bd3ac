"""Perception on images with known answers: the seven steps, flow sign and magnitude, DT, chamfer, PNG targets."""
from __future__ import annotations

import zlib

import cv2
import numpy as np
import pytest

from drivers.errors import ConfigError, DnctlError
from drivers.types import CameraFrame
from model.config import FLOW_METHOD_NAMES, PerceptionConfig
from model.perception import (FLOW_METHODS, Percept, Perception, PerceptionError, blurred_target, chamfer,
                              distance_transform, network_input, target_from_png)

S = 64
ROI = (80, 0, 480, 480)


def camera_image(disc=None, bar=None, background=20, noise=6.0, seed=0) -> np.ndarray:
    """A 640x480 BGR frame: dark curtain, optional bright disc (cx, cy, r) or bar (x0, y0, x1, y1) in ROI
    coordinates scaled to 64x64 (so the known answer is simple at S resolution)."""
    rng = np.random.default_rng(seed)
    image = np.full((480, 640, 3), background, np.float64)
    k = 480 / S
    if disc is not None:
        cx, cy, r = disc
        cv2.circle(image, (int(round(80 + cx * k)), int(round(cy * k))), int(round(r * k)), (230, 230, 230), -1)
    if bar is not None:
        x0, y0, x1, y1 = bar
        cv2.rectangle(image, (int(80 + x0 * k), int(y0 * k)), (int(80 + x1 * k) - 1, int(y1 * k) - 1),
                      (230, 230, 230), -1)
    image += rng.normal(0.0, noise, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def frame(image, n=0, depth=None) -> CameraFrame:
    return CameraFrame(color=image, depth=depth, frame_number=n, timestamp=n / 30)


def iou(a, b) -> float:
    a, b = a.astype(bool), b.astype(bool)
    return float((a & b).sum() / max(1, (a | b).sum()))


def test_config_lists_every_flow_method_and_validates():
    assert tuple(FLOW_METHODS) == FLOW_METHOD_NAMES
    assert PerceptionConfig().roi == ROI
    with pytest.raises(ConfigError, match="flow_method"):
        PerceptionConfig(flow_method="lucas")
    with pytest.raises(ConfigError, match="depth_near_m"):
        PerceptionConfig(depth_near_m=2.0, depth_far_m=1.0)
    with pytest.raises(ConfigError, match="roi"):
        PerceptionConfig(roi=(0, 0, 10, 0))
    # Dynamics-Net cannot take a side that is not a multiple of 32: refused here, not after recording
    for size in (48, 16, 288):
        with pytest.raises(ConfigError, match="size"):
            PerceptionConfig(size=size)
    assert PerceptionConfig(size=32).size == 32


def test_binary_matches_known_bar_and_percept_contract():
    perception = Perception(PerceptionConfig())
    percept = perception.process(frame(camera_image(bar=(10, 20, 50, 30)), n=7))
    expected = np.zeros((S, S), np.uint8)
    expected[20:30, 10:50] = 1
    assert isinstance(percept, Percept)
    assert percept.binary.dtype == np.uint8 and percept.binary.shape == (S, S)
    assert set(np.unique(percept.binary)) <= {0, 1}
    assert iou(percept.binary, expected) >= 0.9
    assert percept.flow.shape == (2, S, S) and percept.flow.dtype == np.float32
    assert not percept.flow.any()  # first frame: no previous frame, zero flow
    assert percept.depth is None
    assert percept.grey.shape == (S, S) and percept.grey.dtype == np.uint8
    assert percept.grey[25, 30] > 200 and percept.grey[5, 5] < 40
    assert (percept.frame_number, percept.timestamp) == (7, 7 / 30)
    with pytest.raises(ValueError):
        percept.binary[0, 0] = 1  # read-only


def test_opening_removes_speckle_and_closing_fills_a_hole():
    image = camera_image(bar=(10, 20, 50, 30), noise=0.0)
    k = 480 / S
    image[int(5 * k):int(5 * k) + 4, 80 + int(5 * k):80 + int(5 * k) + 4] = 230  # a sub-pixel speck
    image[int(25 * k):int(25 * k) + 6, 80 + int(30 * k):80 + int(30 * k) + 6] = 20  # a small dark hole
    binary = Perception(PerceptionConfig()).process(frame(image)).binary
    assert binary[5, 5] == 0 and binary[5:7, 5:7].sum() == 0
    assert binary[25, 30] == 1


def test_captured_background_is_subtracted_and_black_without_one():
    clutter = camera_image(noise=0.0)
    clutter[300:400, 100:200] = 200  # a bright fixture outside... inside the ROI, part of the background
    scene = clutter.copy()
    k = 480 / S
    cv2.circle(scene, (int(80 + 40 * k), int(20 * k)), int(5 * k), (230, 230, 230), -1)
    perception = Perception(PerceptionConfig())
    assert not perception.has_background
    without = perception.process(frame(scene)).binary
    assert without[int(350 / k), int((150 - 80) / k)] == 1  # the fixture counts as object on a black curtain
    perception.set_background(frame(clutter))
    assert perception.has_background
    perception.reset()
    with_bg = perception.process(frame(scene)).binary
    assert with_bg[int(350 / k), int((150 - 80) / k)] == 0
    assert with_bg[20, 40] == 1
    assert perception.has_background  # reset keeps the captured background


def test_running_background_follows_lighting_but_keeps_a_resting_object():
    config = PerceptionConfig(background="running", background_rate=0.2, threshold=40)
    perception = Perception(config)
    for n, level in enumerate(range(20, 120, 4)):  # the room slowly brightens by 100 grey levels
        image = camera_image(disc=(32, 32, 6), background=level, noise=0.0)
        percept = perception.process(frame(image, n))
    assert percept.binary[32, 32] == 1  # the resting disc is not absorbed
    assert percept.binary[5, 5] == 0 and percept.binary.sum() < 200
    captured = Perception(PerceptionConfig(threshold=40))  # captured mode, black: 116 > 40 everywhere
    assert captured.process(frame(camera_image(disc=(32, 32, 6), background=116, noise=0.0))).binary.mean() > 0.9


def test_running_background_recovers_from_a_lighting_step_larger_than_the_threshold():
    # The light is switched on: every pixel jumps by more than the threshold and reads "object". The model,
    # updated only where it sees background, would never see any again.
    perception = Perception(PerceptionConfig(background="running", background_rate=0.2, threshold=40))
    for n in range(5):
        perception.process(frame(camera_image(disc=(32, 32, 6), background=20, noise=0.0), n))
    first = perception.process(frame(camera_image(disc=(32, 32, 6), background=140, noise=0.0), 5)).binary
    assert first.mean() > 0.9
    for n in range(6, 40):
        percept = perception.process(frame(camera_image(disc=(32, 32, 6), background=140, noise=0.0), n))
    assert percept.binary[32, 32] == 1 and percept.binary.sum() < 200  # background again; the disc stays


def test_a_target_made_elsewhere_uses_the_live_background_as_it_is_now():
    # set_target binarises a camera-sized PNG on the command thread: with the running model, the live
    # background has followed the light since the capture, and the target must be made against it.
    config = PerceptionConfig(background="running", background_rate=0.2, threshold=40)
    live, target = Perception(config), Perception(config)
    empty = camera_image(background=20, noise=0.0)
    live.set_background(empty)
    target.set_background(empty)
    for n, level in enumerate(range(20, 80, 4)):  # the room brightens by 60 grey levels
        live_mask = live.process(frame(camera_image(disc=(32, 32, 6), background=level, noise=0.0), n)).binary
    image = camera_image(disc=(32, 32, 6), background=76, noise=0.0)
    assert target.binarise_image(image).sum() > 2 * live_mask.sum()  # against the old capture: far too wide
    target.use_background_of(live)
    assert np.array_equal(target.binarise_image(image), live.binarise_image(image))


def test_running_background_is_replaced_whole_never_changed_in_place():
    # The command thread copies the model (a recording's background.npy) while the loop updates it: an
    # update in place could hand it half of one frame's model and half of the next.
    perception = Perception(PerceptionConfig(background="running", background_rate=0.2, threshold=40))
    perception.process(frame(camera_image(background=20, noise=0.0), 0))
    held = perception._running
    kept = held.copy()
    perception.process(frame(camera_image(background=60, noise=0.0), 1))
    assert perception._running is not held and np.array_equal(held, kept)
    assert perception.background[5, 5] > kept[5, 5]  # the new model did follow the brighter room


@pytest.mark.parametrize("method", FLOW_METHOD_NAMES)
@pytest.mark.parametrize("dx,dy", [(2, 0), (-2, 0), (0, 3), (1, -1)])
def test_flow_sign_and_magnitude_on_a_known_shift(method, dx, dy):
    config = PerceptionConfig(flow_method=method)
    perception = Perception(config)
    perception.process(frame(camera_image(disc=(30, 30, 8), seed=1), 0))
    percept = perception.process(frame(camera_image(disc=(30 + dx, 30 + dy, 8), seed=2), 1))
    inside = percept.binary.astype(bool)
    measured = np.array([percept.flow[0][inside].mean(), percept.flow[1][inside].mean()]) * config.flow_scale
    tolerance = 0.35 if method != "farneback" else 0.6
    assert measured == pytest.approx([dx, dy], abs=tolerance)
    ys, xs = np.nonzero(inside)
    assert not percept.flow[:, :max(0, ys.min() - 4), :].any()  # flow_mask: zero away from the object


def test_flow_scale_clip_and_reset():
    config = PerceptionConfig(flow_scale=1.0, flow_mask=False)
    perception = Perception(config)
    perception.process(frame(camera_image(disc=(30, 30, 8), seed=1), 0))
    percept = perception.process(frame(camera_image(disc=(33, 30, 8), seed=2), 1))
    assert percept.flow.max() <= 1.0 and percept.flow.min() >= -1.0
    assert percept.flow[0, 30, 30] == pytest.approx(1.0)  # 3 px/frame clipped at 1.0 with flow_scale 1
    perception.reset()
    assert not perception.process(frame(camera_image(disc=(36, 30, 8)), 2)).flow.any()


def test_flow_after_missed_frames_is_per_period():
    """A frame two periods after the one before (a frame dropped) has flow over two periods; with the loop's
    period given it is scaled back to one, as the model learnt it; jitter under 1.5 periods is left alone."""
    config = PerceptionConfig(flow_method="dis")
    moved = camera_image(disc=(34, 30, 8), seed=2)

    def mean_dx(perception, n):
        perception.process(frame(camera_image(disc=(30, 30, 8), seed=1), 0))
        percept = perception.process(frame(moved, n))
        return float(percept.flow[0][percept.binary.astype(bool)].mean()) * config.flow_scale

    unscaled = mean_dx(Perception(config), 2)
    assert unscaled == pytest.approx(4.0, abs=0.4)  # the 4 px moved over the gap
    assert mean_dx(Perception(config, frame_period_s=1 / 30), 2) == pytest.approx(unscaled / 2, rel=1e-5)
    assert mean_dx(Perception(config, frame_period_s=1 / 30), 4) == pytest.approx(unscaled / 4, rel=1e-5)
    assert mean_dx(Perception(config, frame_period_s=1 / 30), 1) == pytest.approx(unscaled, rel=1e-5)
    jitter = Perception(config, frame_period_s=1 / 30)
    jitter.process(frame(camera_image(disc=(30, 30, 8), seed=1), 0))
    percept = jitter.process(CameraFrame(color=moved, depth=None, frame_number=1, timestamp=1.4 / 30))
    assert float(percept.flow[0][percept.binary.astype(bool)].mean()) * config.flow_scale == \
        pytest.approx(unscaled, rel=1e-5)
    with pytest.raises(PerceptionError, match="frame_period_s"):
        Perception(config, frame_period_s=0.0)


def test_depth_cropped_and_normalised():
    config = PerceptionConfig(depth_near_m=0.5, depth_far_m=1.5)
    depth = np.full((480, 640), 1.0, np.float32)
    depth[:, :80] = 0.2  # outside the ROI: must not appear
    depth[0:240, 80:320] = 0.5  # top-left quarter of the ROI at the near plane
    depth[240:480, 320:560] = 0.0  # bottom-right quarter unknown
    depth[240:480, 80:320] = np.nan  # bottom-left quarter unknown too (a NaN must not reach the network)
    percept = Perception(config, use_depth=True).process(frame(camera_image(), depth=depth))
    assert percept.depth.dtype == np.float32 and percept.depth.shape == (S, S)
    assert percept.depth[10, 10] == pytest.approx(1.0)
    assert percept.depth[10, 50] == pytest.approx(0.5)
    assert percept.depth[50, 50] == 0.0
    assert percept.depth[50, 10] == 0.0 and np.isfinite(percept.depth).all()
    assert 0.0 <= percept.depth.min() and percept.depth.max() <= 1.0
    assert network_input(percept).shape == (4, S, S)
    with pytest.raises(PerceptionError, match="no depth"):
        Perception(config, use_depth=True).process(frame(camera_image()))


def test_network_input_channels():
    perception = Perception(PerceptionConfig())
    perception.process(frame(camera_image(disc=(30, 30, 8)), 0))
    percept = perception.process(frame(camera_image(disc=(32, 30, 8)), 1))
    x = network_input(percept)
    assert x.shape == (3, S, S) and x.dtype == np.float32
    np.testing.assert_array_equal(x[0], percept.binary)
    np.testing.assert_array_equal(x[1:], percept.flow)


def test_roi_outside_the_frame_is_a_clear_error():
    perception = Perception(PerceptionConfig(roi=(400, 0, 480, 480)))
    with pytest.raises(PerceptionError, match="roi"):
        perception.process(frame(camera_image()))


def test_distance_transform_known_values():
    mask = np.zeros((S, S), np.uint8)
    mask[10, 10] = 1
    dt = distance_transform(mask)
    assert dt.dtype == np.float32 and dt.shape == (S, S)
    assert dt[10, 10] == 0
    assert dt[10, 13] == pytest.approx(3.0, abs=1e-3)
    assert dt[14, 13] == pytest.approx(5.0, abs=1e-3)
    assert np.allclose(distance_transform(np.zeros((S, S))), np.hypot(S, S))
    target = blurred_target(mask, beta=0.5)
    assert target[10, 10] == 1.0
    assert target[10, 13] == pytest.approx(1 - np.tanh(1.5), abs=1e-4)
    assert np.all((target >= 0) & (target <= 1)) and target[60, 60] < 1e-6


def test_chamfer_zero_symmetric_and_grows_with_displacement():
    def bar(shift):
        mask = np.zeros((S, S), np.uint8)
        mask[20:28, 10 + shift:40 + shift] = 1
        return mask
    assert chamfer(bar(0), bar(0)) == 0.0
    distances = [chamfer(bar(0), bar(s)) for s in range(0, 12, 2)]
    assert all(b > a for a, b in zip(distances, distances[1:]))
    assert chamfer(bar(0), bar(5)) == pytest.approx(chamfer(bar(5), bar(0)))
    one = np.zeros((S, S), np.uint8)
    one[5, 5] = 1
    other = np.zeros((S, S), np.uint8)
    other[5, 9] = 1
    assert chamfer(one, other) == pytest.approx(8.0, abs=1e-3)  # 4 px each way (eq. 5)
    assert chamfer(np.zeros((S, S)), np.zeros((S, S))) == 0.0
    with pytest.raises(PerceptionError):
        chamfer(np.zeros((S, S)), np.zeros((S, S + 1)))


def png(image) -> bytes:
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def test_target_from_png_accepts_camera_image_and_binary_masks():
    perception = Perception(PerceptionConfig())
    from_camera = target_from_png(png(camera_image(bar=(10, 20, 50, 30))), perception)
    expected = np.zeros((S, S), np.uint8)
    expected[20:30, 10:50] = 1
    assert from_camera.dtype == np.uint8 and iou(from_camera, expected) >= 0.9
    grey = cv2.cvtColor(camera_image(bar=(10, 20, 50, 30)), cv2.COLOR_BGR2GRAY)
    assert iou(target_from_png(png(grey), perception), expected) >= 0.9
    rgba = cv2.cvtColor(camera_image(bar=(10, 20, 50, 30)), cv2.COLOR_BGR2BGRA)
    assert iou(target_from_png(png(rgba), perception), expected) >= 0.9
    np.testing.assert_array_equal(target_from_png(png(expected * 255), perception), expected)
    np.testing.assert_array_equal(target_from_png(png(expected), perception), expected)
    colour_mask = cv2.cvtColor(expected * 255, cv2.COLOR_GRAY2BGR)
    np.testing.assert_array_equal(target_from_png(png(colour_mask), perception), expected)
    # the target does not disturb the flow state of a perception in use
    perception.process(frame(camera_image(disc=(30, 30, 8)), 0))
    target_from_png(png(camera_image(disc=(50, 50, 8))), perception)
    percept = perception.process(frame(camera_image(disc=(32, 30, 8)), 1))
    assert percept.flow[0][percept.binary.astype(bool)].mean() > 0


@pytest.mark.parametrize("data,message", [
    (b"GIF89a not a png", "not a PNG"),
    (b"\x89PNG\r\n\x1a\n truncated", "no IHDR header"),
    ("a string", "bytes"),
])
def test_target_from_png_rejects_non_png(data, message):
    with pytest.raises(PerceptionError, match=message):
        target_from_png(data, Perception(PerceptionConfig()))


def corrupt_idat(data: bytes) -> bytes:
    """``data`` with one byte of its first IDAT chunk's compressed stream flipped (the CRC left stale)."""
    at = data.index(b"IDAT") + 8
    return data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1:]


def with_fresh_crc(data: bytes, kind: bytes = b"IDAT") -> bytes:
    """``data`` with the CRC of its first ``kind`` chunk recomputed: damage only the decoder can find."""
    import zlib
    start = data.index(kind) - 4
    end = start + 8 + int.from_bytes(data[start:start + 4], "big")
    return data[:end] + zlib.crc32(data[start + 4:end]).to_bytes(4, "big") + data[end + 4:]


@pytest.mark.parametrize("damage, message", [
    (lambda d: d[:50], r"the PNG is truncated \(it ends inside its IDAT chunk\)$"),
    (lambda d: d[:-12], r"the PNG is truncated \(it ends before its IEND chunk\)$"),
    (corrupt_idat, r"the PNG is corrupt \(its IDAT chunk fails its CRC check\)$"),
    (lambda d: with_fresh_crc(corrupt_idat(d)), r"could not be decoded \(truncated or corrupt\)$"),
], ids=["cut after its header", "cut before IEND", "corrupt body", "corrupt body, CRC matching"])
def test_a_png_with_a_good_header_but_a_bad_body_is_refused(damage, message, capfd):
    # past the header checks: a sentence naming what is wrong, and nothing from libpng on stderr where the
    # chunks give it away (the daemon's journal would get a bare "libpng error: ..." line)
    mask = np.zeros((64, 64), np.uint8)
    mask[20:40, 20:40] = 1
    ok, encoded = cv2.imencode(".png", mask * 255)
    assert ok
    with pytest.raises(PerceptionError, match=message):
        target_from_png(damage(encoded.tobytes()), Perception(PerceptionConfig()))
    if "decoded" not in message:
        assert "libpng" not in capfd.readouterr().err


def with_claimed_size(png: bytes, width: int, height: int) -> bytes:
    """``png`` with its IHDR chunk saying width x height (CRC recomputed): a file that is small but claims
    any size, as a compressed PNG of a huge blank image does."""
    import zlib
    header = bytearray(png[12:29])  # chunk type, width, height and the other 5 fields
    header[4:8], header[8:12] = width.to_bytes(4, "big"), height.to_bytes(4, "big")
    return png[:12] + bytes(header) + zlib.crc32(bytes(header)).to_bytes(4, "big") + png[33:]


def test_an_ancillary_chunk_with_a_bad_crc_is_left_to_libpng_which_skips_it():
    mask = np.zeros((64, 64), np.uint8)
    mask[20:40, 20:40] = 1
    ok, encoded = cv2.imencode(".png", mask * 255)
    data = encoded.tobytes()
    text = b"tEXtComment\x00hello"
    chunk = (len(text) - 4).to_bytes(4, "big") + text + b"\x00\x00\x00\x00"  # a CRC of 0: wrong
    at = data.index(b"IDAT") - 4
    np.testing.assert_array_equal(target_from_png(data[:at] + chunk + data[at:], Perception(PerceptionConfig())),
                                  mask)


def test_a_camera_like_target_must_have_the_cameras_size_where_that_is_given():
    perception = Perception(PerceptionConfig())
    frame = np.full((480, 640, 3), 10, np.uint8)
    cv2.rectangle(frame, (300, 100), (340, 400), (230, 230, 230), -1)
    ok, encoded = cv2.imencode(".png", frame)
    assert target_from_png(encoded.tobytes(), perception, camera_size=(640, 480)).any()
    sheet = np.full((748, 1716, 3), 10, np.uint8)  # a contact sheet: larger than the ROI, not a camera frame
    ok, encoded = cv2.imencode(".png", sheet)
    with pytest.raises(PerceptionError, match=r"1716x748 PNG is neither a 64x64 mask nor a frame of this camera "
                                              r"\(640x480"):
        target_from_png(encoded.tobytes(), perception, camera_size=(640, 480))


def test_a_one_bit_mask_is_read_and_a_sixteen_bit_image_refused_from_its_header():
    perception = Perception(PerceptionConfig())
    mask = np.zeros((64, 64), np.uint8)
    mask[10:40, 30:34] = 1
    ok, one_bit = cv2.imencode(".png", mask * 255, [cv2.IMWRITE_PNG_BILEVEL, 1])
    assert one_bit.tobytes()[24] == 1  # IHDR bit depth
    np.testing.assert_array_equal(target_from_png(one_bit.tobytes(), perception), mask)
    ok, sixteen = cv2.imencode(".png", np.zeros((480, 640), np.uint16))
    with pytest.raises(PerceptionError, match="8-bit PNG, this one has 16 bits per sample"):
        target_from_png(sixteen.tobytes(), perception, camera_size=(640, 480))


def test_a_png_claiming_a_huge_size_is_refused_before_it_is_decoded():
    perception = Perception(PerceptionConfig())
    ok, encoded = cv2.imencode(".png", np.zeros((480, 640), np.uint8))
    claimed = with_claimed_size(encoded.tobytes(), 20000, 20000)
    with pytest.raises(PerceptionError, match=r"20000x20000 PNG is larger than any camera frame; at most 4096"):
        target_from_png(claimed, perception)
    with pytest.raises(PerceptionError, match="no IHDR"):
        target_from_png(encoded.tobytes()[:20], perception)
    # the patch itself is sound: the same file claiming its real size is read as before
    frame = np.full((480, 640, 3), 10, np.uint8)
    cv2.rectangle(frame, (300, 100), (340, 400), (230, 230, 230), -1)
    ok, colour = cv2.imencode(".png", frame)
    assert target_from_png(with_claimed_size(colour.tobytes(), 640, 480), perception).any()


def with_grey_transparency(encoded: bytes, level: int) -> bytes:
    """A grey PNG with a tRNS chunk (declaring ``level`` transparent) inserted after IHDR."""
    import struct
    import zlib
    body = b"tRNS" + struct.pack(">H", level)
    chunk = struct.pack(">I", 2) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    return encoded[:33] + chunk + encoded[33:]  # signature (8) + IHDR (25)


def test_a_grey_png_whose_trns_chunk_makes_pixels_transparent_is_refused():
    """OpenCV decodes a grey PNG without its tRNS transparency; the pixels it covers are a guess."""
    perception = Perception(PerceptionConfig())
    mask = np.zeros((S, S), np.uint8)
    mask[10:40, 30:34] = 1
    ok, encoded = cv2.imencode(".png", mask * 255)
    assert encoded.tobytes()[25] == 0  # IHDR colour type: grey
    with pytest.raises(PerceptionError, match="transparent pixels.*grey level 0 is declared transparent"):
        target_from_png(with_grey_transparency(encoded.tobytes(), 0), perception)
    # a transparent level that no pixel has changes nothing
    np.testing.assert_array_equal(target_from_png(with_grey_transparency(encoded.tobytes(), 7), perception), mask)
    ok, one_bit = cv2.imencode(".png", mask * 255, [cv2.IMWRITE_PNG_BILEVEL, 1])
    with pytest.raises(PerceptionError, match="grey level 255 is declared transparent"):  # 1-bit level 1 = 255
        target_from_png(with_grey_transparency(one_bit.tobytes(), 1), perception)


def low_depth_grey_png(samples: np.ndarray, depth: int) -> bytes:
    """A grey PNG of ``samples`` (H, W) stored at ``depth`` (1, 2 or 4) bits, written by hand: OpenCV writes
    only 1- and 8-bit grey."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")
    h, w = samples.shape
    per_byte = 8 // depth
    rows = b""
    for row in samples:
        padded = np.concatenate([row, np.zeros(-w % per_byte, row.dtype)]).reshape(-1, per_byte)
        packed = sum(padded[:, k].astype(np.int64) << (8 - depth * (k + 1)) for k in range(per_byte))
        rows += b"\0" + packed.astype(np.uint8).tobytes()
    header = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([depth, 0, 0, 0, 0])
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows))
            + chunk(b"IEND", b""))


@pytest.mark.parametrize("depth", [1, 2, 4])
def test_a_low_bit_depth_grey_mask_is_read_by_its_own_samples(depth):
    """0/1 and 0/max at 1, 2 and 4 bits are the mask; OpenCV's scaling to 0-255 (a 2-bit 1 is 85) is undone,
    and a third level is refused naming the file's own samples."""
    perception = Perception(PerceptionConfig())
    mask = np.eye(S, dtype=np.uint8)
    top = (1 << depth) - 1
    for high in {1, top}:
        np.testing.assert_array_equal(target_from_png(low_depth_grey_png(mask * high, depth), perception), mask)
    if depth > 1:
        three = (np.arange(S * S).reshape(S, S) % 3).astype(np.uint8)
        with pytest.raises(PerceptionError, match=rf"0/1 or 0/{top}\); it has 3 grey levels at {depth} bits"):
            target_from_png(low_depth_grey_png(three, depth), perception)


def test_an_opaque_rgba_png_reads_as_its_colour_channels():
    perception = Perception(PerceptionConfig())
    mask = np.eye(S, dtype=np.uint8)
    grey = np.repeat((mask * 255)[:, :, None], 3, axis=2)
    assert np.array_equal(target_from_png(png(np.dstack([grey, np.full((S, S), 255, np.uint8)])), perception), mask)


def test_target_from_png_rejects_wrong_shape_grey_levels_colour_and_empty():
    perception = Perception(PerceptionConfig())
    for image, message in [
        (np.zeros((100, 100), np.uint8), "neither"),
        (np.zeros((S, S + 1), np.uint8), "neither"),
        ((np.arange(S * S).reshape(S, S) % 7 * 30).astype(np.uint8),
         r"7 grey levels \(0, 30, 60, 90, 120, 150, \.\.\.\)"),
        ((np.arange(S * S).reshape(S, S) % 2 * 127).astype(np.uint8), r"2 grey levels \(0, 127\)"),
        (np.dstack([np.full((S, S, 3), 255, np.uint8), np.eye(S, dtype=np.uint8) * 255]), "transparent pixels"),
        (np.dstack([np.zeros((S, S), np.uint8), np.full((S, S), 255, np.uint8), np.zeros((S, S), np.uint8)]),
         "colour"),
        (np.zeros((S, S), np.uint8), "empty"),
        (camera_image(), "no object"),
        (np.zeros((S, S), np.uint16) + 1000, "8-bit"),
    ]:
        with pytest.raises(PerceptionError, match=message):
            target_from_png(png(image), perception)
    assert issubclass(PerceptionError, DnctlError) and issubclass(PerceptionError, ValueError)
