"""The one image pipeline of dnctl: recording, targets and control all call this code.

Per camera frame (CameraFrame, BGR uint8 (H, W, 3), optional depth in metres):
  1. crop to ``roi``            2. grey + resize to S x S (area average)
  3. background subtraction     4. Gaussian blur
  5. threshold -> {0, 1}        6. closing       7. opening
plus optical flow (2, S, S) from the previous and the current grey ROI image, and depth cropped, resized
and normalised to [0, 1] where the scene uses it. See docs/perception.md for the choices and figures.

Scales (documented contract, also in docs/perception.md):
  binary: (S, S) uint8 in {0, 1}, 1 = object.
  flow:   (2, S, S) float32, channel 0 = x (right), 1 = y (down), in S-pixels per frame divided by
          ``flow_scale`` and clipped to [-1, 1]; 0 outside the object when ``flow_mask``; all 0 on the first
          frame after construction or reset(). With ``frame_period_s`` given, flow over a gap (a frame more
          than 1.5 periods after the one before, i.e. one or more frames missed) is scaled to one period.
  depth:  (S, S) float32 in [0, 1], (far - d) / (far - near) clipped: 1 = at or nearer than depth_near_m,
          0 = at or beyond depth_far_m or unknown (d == 0 or NaN).
  grey:   (S, S) uint8, the resized grey ROI before background subtraction.

Without a captured background (``has_background`` False) the background is a uniform ``curtain_level`` grey,
the paper's dark curtain, so ``threshold`` means the same (grey levels above the background) with or without
one. In ``running`` mode the background starts from the captured frame (or the uniform curtain) and then
follows slow lighting changes at pixels currently classified as background.

Importable without torch; OpenCV is imported here because perception is useless without it.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from drivers.errors import DnctlError
from model.config import PerceptionConfig

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# The largest target PNG decoded, per side: above any camera frame (a D435 colour stream is at most
# 1920x1080). A PNG's size is in its header, and a tiny file can claim gigapixels (20000x20000 grey,
# 389 KB, took the daemon's memory from 0.3 to 1.9 GB in cv2.imdecode); such a file is refused unread.
TARGET_MAX_SIDE = 4096
# In running background mode, a frame more than this share "object" is taken for a lighting change.
LIGHTING_STEP_SHARE = 0.6


class PerceptionError(DnctlError, ValueError):
    """An image cannot be used: not a PNG, wrong size, ROI outside the frame, not binary, ..."""


@dataclass(frozen=True)
class Percept:
    """What perception makes of one frame (arrays read-only; scales in the module docstring).

    binary: (S, S) uint8 {0, 1}. flow: (2, S, S) float32 [x, y]. depth: (S, S) float32 [0, 1] or None.
    grey: (S, S) uint8. frame_number: the camera's counter. timestamp: capture time, s (daemon clock).
    """

    binary: np.ndarray
    flow: np.ndarray
    depth: Optional[np.ndarray]
    grey: np.ndarray
    frame_number: int
    timestamp: float

    def __post_init__(self):
        for name in ("binary", "flow", "depth", "grey"):
            array = getattr(self, name)
            if array is not None:
                array.setflags(write=False)

    @property
    def size(self) -> int:
        return int(self.binary.shape[0])


def _make_dis(preset: int, finest_scale=None, refinement_iterations=None):
    def make():
        dis = cv2.DISOpticalFlow_create(preset)
        if finest_scale is not None:
            dis.setFinestScale(finest_scale)
        if refinement_iterations is not None:
            dis.setVariationalRefinementIterations(refinement_iterations)
        return lambda prev, cur: dis.calc(prev, cur, None)
    return make


def _make_farneback():
    # pyr_scale 0.5, 3 levels, window 9, 3 iterations, poly_n 5, poly_sigma 1.1: tuned for 64x64 frames.
    return lambda prev, cur: cv2.calcOpticalFlowFarneback(prev, cur, None, 0.5, 3, 9, 3, 5, 1.1, 0)


# The dense optical-flow methods OpenCV (headless) offers; each factory returns flow(prev, cur) -> (S, S, 2)
# float32 in pixels per frame. "dis" is DIS tuned for 64x64 images (the ultrafast preset's 8 px patches and
# 12 descent iterations, but down to half resolution instead of a quarter, plus 5 variational refinement
# iterations): the most accurate and among the fastest in bench/perception.py (docs/perception.md).
FLOW_METHODS = {
    "dis": _make_dis(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, finest_scale=1, refinement_iterations=5),
    "dis_ultrafast": _make_dis(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST),
    "dis_fast": _make_dis(cv2.DISOPTICAL_FLOW_PRESET_FAST),
    "dis_medium": _make_dis(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM),
    "farneback": _make_farneback,
}


def _kernel(side: int):
    """A square structuring element (None for side 1, a no-op) and the anchors of its two passes: the
    element, then its reflection, so that opening and closing do not shift the image for even sides."""
    first = (side - 1) // 2
    second = side - 1 - first
    kernel = None if side == 1 else np.ones((side, side), np.uint8)
    return kernel, ((first, first), (second, second))


class Perception:
    """The seven-step pipeline with state: background, previous grey frame (for flow), running model.

    ``Perception(config, use_depth, frame_period_s)`` does no I/O; ``process(frame)`` is the hot path (about
    0.5 ms with flow on a 640x480 frame, see docs/perception.md). ``frame_period_s``: the usual period between the
    frames it is given (the loop's, or the camera's where that is slower), so that flow stays per period after
    a missed frame; None: flow is per frame given, whatever their timestamps.
    """

    def __init__(self, config: PerceptionConfig, use_depth: bool = False, frame_period_s: Optional[float] = None):
        if config.flow_method not in FLOW_METHODS:
            raise PerceptionError(f"perception.flow_method: unknown {config.flow_method!r} "
                                  f"(known: {', '.join(FLOW_METHODS)})")
        self.config = config
        self.use_depth = bool(use_depth)
        self._size = (config.size, config.size)
        self._closing, self._closing_anchors = _kernel(config.closing_kernel)
        self._opening, self._opening_anchors = _kernel(config.opening_kernel)
        self._blur = (config.blur_kernel, config.blur_kernel)
        self._flow = FLOW_METHODS[config.flow_method]()
        self._flow_gain = np.float32(1.0 / config.flow_scale)
        if frame_period_s is not None and not frame_period_s > 0:
            raise PerceptionError(f"frame_period_s must be > 0, got {frame_period_s!r}")
        self._period = frame_period_s
        self._depth_near = np.float32(config.depth_near_m)
        self._depth_span = np.float32(config.depth_far_m - config.depth_near_m)
        self._curtain = np.full(self._size, config.curtain_level, np.uint8)
        self._captured: Optional[np.ndarray] = None
        self._running: Optional[np.ndarray] = None
        self._previous: Optional[np.ndarray] = None
        self._previous_binary: Optional[np.ndarray] = None
        self._previous_timestamp = 0.0

    # --- background ---------------------------------------------------------------------------------
    @property
    def has_background(self) -> bool:
        """True once set_background() has been given a frame."""
        return self._captured is not None

    @property
    def background(self) -> np.ndarray:
        """(S, S) uint8 grey background in use: the running model, the captured frame, or the uniform curtain."""
        return self._current_background().copy()

    def set_background(self, frame) -> None:
        """Capture ``frame`` (CameraFrame, or a BGR (H, W, 3) uint8 array) as the empty scene."""
        color = frame.color if hasattr(frame, "color") else np.asarray(frame)
        self._captured = self._grey_roi(color)
        self._running = None  # running mode restarts from the captured frame

    def use_background_of(self, other: "Perception") -> None:
        """Binarise with ``other``'s background as it is now (its running model, its captured frame or the
        curtain), as a fixed one: a target made on another thread must match the live frames' pipeline."""
        self._captured = other.background
        self._running = None

    def reset(self) -> None:
        """Forget the previous frame (the next flow is zero) and restart the running model; keep the
        captured background."""
        self._previous = None
        self._previous_binary = None
        self._running = None

    # --- the pipeline -------------------------------------------------------------------------------
    def _grey_roi(self, color: np.ndarray) -> np.ndarray:
        """Steps 1-2: (H, W, 3) uint8 BGR -> (S, S) uint8 grey."""
        if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
            raise PerceptionError(f"expected a (H, W, 3) uint8 colour image, got {color.shape} {color.dtype}")
        return self._shrink(cv2.cvtColor(self._crop(color), cv2.COLOR_BGR2GRAY))

    def _shrink(self, grey: np.ndarray) -> np.ndarray:
        """Step 2's resize, an area average: halve exactly (2x2 means) while both sides stay >= 2 S, then
        area-average to S x S.

        An area average straight from 480 to 64 (a non-integer factor, 7.5) costs 0.4-0.5 ms; halving first
        (bilinear at exactly 1/2 is the 2x2 mean) gives nearly the same image in about a quarter of the time.
        """
        size = self.config.size
        while grey.shape[0] >= 4 * size and grey.shape[1] >= 4 * size:
            grey = cv2.resize(grey, (grey.shape[1] // 2, grey.shape[0] // 2), interpolation=cv2.INTER_LINEAR)
        return cv2.resize(grey, self._size, interpolation=cv2.INTER_AREA)

    def _crop(self, image: np.ndarray) -> np.ndarray:
        x, y, w, h = self.config.roi
        if w == 0 or h == 0:
            return image
        if x + w > image.shape[1] or y + h > image.shape[0]:
            raise PerceptionError(f"perception.roi {self.config.roi} lies outside the {image.shape[1]}x"
                                  f"{image.shape[0]} image")
        return image[y:y + h, x:x + w]

    def _steps(self, grey: np.ndarray, background: np.ndarray) -> tuple[np.ndarray, ...]:
        """Steps 3-7 on (S, S) uint8 grey: the (S, S) uint8 image after each, (difference, blurred,
        thresholded {0, 1}, closed, opened). The last one is the binary image."""
        diff = cv2.absdiff(grey, background)
        blurred = cv2.GaussianBlur(diff, self._blur, self.config.blur_sigma) if self.config.blur_kernel > 1 else diff
        _, thresholded = cv2.threshold(blurred, self.config.threshold, 1, cv2.THRESH_BINARY)
        closed = self._close(thresholded)
        return diff, blurred, thresholded, closed, self._open(closed)

    def _binarise(self, grey: np.ndarray, background: np.ndarray) -> np.ndarray:
        """Steps 3-7: (S, S) uint8 grey -> (S, S) uint8 {0, 1}."""
        return self._steps(grey, background)[-1]

    def _close(self, binary: np.ndarray) -> np.ndarray:
        """Step 6, dilate then erode. The second step uses the reflected anchor so that an even-sized element
        does not shift the image (cv2.morphologyEx does, by one pixel for side 2)."""
        kernel, (first, second) = self._closing, self._closing_anchors
        if kernel is None:
            return binary
        return cv2.erode(cv2.dilate(binary, kernel, anchor=first), kernel, anchor=second)

    def _open(self, binary: np.ndarray) -> np.ndarray:
        """Step 7, erode then dilate (reflected anchor as in _close)."""
        kernel, (first, second) = self._opening, self._opening_anchors
        if kernel is None:
            return binary
        return cv2.dilate(cv2.erode(binary, kernel, anchor=first), kernel, anchor=second)

    def _current_background(self) -> Optional[np.ndarray]:
        # Read once: `background` is also read from the command thread (a recording's background.npy) while
        # the loop thread may reset the running model to None.
        running, captured = self._running, self._captured
        if running is not None:
            return cv2.convertScaleAbs(running)
        return self._curtain if captured is None else captured

    def _update_running(self, grey: np.ndarray, binary: np.ndarray) -> None:
        if self.config.background != "running":
            return
        running = self._running
        # A new array each frame, replaced whole: the command thread may be copying the old one.
        running = (self._curtain if self._captured is None else self._captured).astype(np.float32) \
            if running is None else running.copy()
        # Only pixels seen as background update the model, so a resting object is not absorbed. Most of the
        # image "object" is no object but a lighting step larger than the threshold: then every pixel
        # updates, or the model would never see background again.
        mask = None if binary.mean() > LIGHTING_STEP_SHARE else 1 - binary
        cv2.accumulateWeighted(grey, running, self.config.background_rate, mask=mask)
        self._running = running

    def _depth(self, depth: Optional[np.ndarray]) -> Optional[np.ndarray]:
        if not self.use_depth:
            return None
        if depth is None:
            raise PerceptionError("perception was built with use_depth but the frame has no depth")
        small = cv2.resize(self._crop(depth), self._size, interpolation=cv2.INTER_NEAREST)
        normalised = (self._depth_near + self._depth_span - small) / self._depth_span
        np.clip(normalised, 0.0, 1.0, out=normalised)
        normalised[~(small > 0)] = 0.0  # unknown depth (0, or NaN) reads as far
        return normalised

    def process(self, frame) -> Percept:
        """The hot path: CameraFrame -> Percept. Keeps this frame for the next frame's flow."""
        grey = self._grey_roi(frame.color)
        binary = self._binarise(grey, self._current_background())
        if self._previous is None:
            flow = np.zeros((2,) + self._size, np.float32)
        else:
            raw = self._flow(self._previous, grey)
            flow = np.multiply(raw.transpose(2, 0, 1), self._gain_since(frame.timestamp))
            np.clip(flow, -1.0, 1.0, out=flow)
            if self.config.flow_mask:
                flow *= (binary | self._previous_binary)
        self._update_running(grey, binary)
        self._previous = grey
        self._previous_binary = binary
        self._previous_timestamp = float(frame.timestamp)
        return Percept(binary=binary, flow=flow, depth=self._depth(frame.depth), grey=grey,
                       frame_number=int(frame.frame_number), timestamp=float(frame.timestamp))

    def _gain_since(self, timestamp: float) -> np.float32:
        """Flow gain for a frame at ``timestamp``: 1/flow_scale, divided by the periods since the previous
        frame when one or more were missed. The model learnt flow over one period; over two the motion is
        about twice as large, and without this the first cycle after a dropped camera frame would plan on it."""
        if self._period is None:
            return self._flow_gain
        periods = (float(timestamp) - self._previous_timestamp) / self._period
        return self._flow_gain if periods <= 1.5 else np.float32(self._flow_gain / periods)

    def binarise_image(self, color: np.ndarray) -> np.ndarray:
        """Steps 1-7 on one BGR image, without touching the flow state: (S, S) uint8 {0, 1}."""
        return self._binarise(self._grey_roi(color), self._current_background())

    def stages(self, color: np.ndarray) -> list[tuple[str, np.ndarray]]:
        """Every stage of the pipeline on one BGR image, for `dnctl perception debug`.

        Returns (name, image) pairs: BGR images for input and crop, (S, S) uint8 for the rest (binary
        stages scaled to 0/255).
        """
        grey = self._grey_roi(color)
        diff, blurred, thresholded, closed, opened = self._steps(grey, self._current_background())
        crop = self._crop(color)
        return [("input", color), ("1 crop", np.ascontiguousarray(crop)), ("2 grey+resize", grey),
                ("3 background", diff), ("4 blur", blurred), ("5 threshold", thresholded * 255),
                ("6 closing", closed * 255), ("7 opening", opened * 255)]


def network_input(percept: Percept) -> np.ndarray:
    """(C, S, S) float32: [binary, flow x, flow y] plus depth when the percept has it (C = 3 or 4)."""
    channels = 3 if percept.depth is None else 4
    out = np.empty((channels,) + percept.binary.shape, np.float32)
    out[0] = percept.binary
    out[1:3] = percept.flow
    if percept.depth is not None:
        out[3] = percept.depth
    return out


def _as_mask(mask, name: str = "mask") -> np.ndarray:
    array = np.asarray(mask)
    if array.ndim != 2:
        raise PerceptionError(f"{name}: expected a 2-D mask, got shape {array.shape}")
    return array > 0.5


def distance_transform(mask) -> np.ndarray:
    """(S, S) float32: Euclidean distance in pixels from each pixel to the nearest object pixel.

    ``mask``: (S, S), object where > 0.5 (bool, {0, 1}, {0, 255} or [0, 1] floats all work). 0 on object
    pixels. An empty mask has no nearest object pixel: every pixel gets the image diagonal, a finite bound.
    """
    object_pixels = _as_mask(mask)
    if not object_pixels.any():
        h, w = object_pixels.shape
        return np.full((h, w), np.float32(np.hypot(h, w)))
    background = np.where(object_pixels, 0, 1).astype(np.uint8)
    return cv2.distanceTransform(background, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def blurred_target(mask, beta: float = 0.5) -> np.ndarray:
    """(S, S) float32 in [0, 1]: 1 - tanh(beta * DT(mask)), the loss target of the paper's eq. (4)."""
    return (1.0 - np.tanh(beta * distance_transform(mask))).astype(np.float32)


def chamfer(a, b) -> float:
    """The paper's eq. (5) in px: sum(A * DT(B) + B * DT(A)) for two (S, S) masks (object where > 0.5).

    0 for identical masks, symmetric, grows with displacement. Two empty masks give 0; one empty mask
    gives (object pixels of the other) * diagonal.
    """
    mask_a, mask_b = _as_mask(a, "a"), _as_mask(b, "b")
    if mask_a.shape != mask_b.shape:
        raise PerceptionError(f"chamfer: shapes differ, {mask_a.shape} and {mask_b.shape}")
    return float(distance_transform(mask_b)[mask_a].sum(dtype=np.float64)
                 + distance_transform(mask_a)[mask_b].sum(dtype=np.float64))



def chamfers_to(target, frames) -> np.ndarray:
    """(N,) float64: ``chamfer(frame, target)`` for each of ``frames`` (N, S, S), the target's distance
    transform computed once."""
    target_mask = _as_mask(target, "target")
    target_distance = distance_transform(target_mask)
    out = np.empty(len(frames), np.float64)
    for k, frame in enumerate(frames):
        mask = _as_mask(frame, "frame")
        if mask.shape != target_mask.shape:
            raise PerceptionError(f"chamfer: shapes differ, {mask.shape} and {target_mask.shape}")
        out[k] = (target_distance[mask].sum(dtype=np.float64)
                  + distance_transform(mask)[target_mask].sum(dtype=np.float64))
    return out

def _grey_transparent_level(data: bytes) -> Optional[int]:
    """The 8-bit grey level a grey PNG's tRNS chunk declares transparent, or None (no such chunk, or not a
    grey PNG). OpenCV decodes grey PNGs without it, so it is read here from the chunks before IDAT."""
    if data[25] != 0:  # IHDR colour type 0 = grey; palette and RGB tRNS come back from OpenCV as alpha
        return None
    depth, offset = data[24], 8
    while offset + 8 <= len(data):
        length, kind = int.from_bytes(data[offset:offset + 4], "big"), data[offset + 4:offset + 8]
        if kind in (b"IDAT", b"IEND"):
            return None
        if kind == b"tRNS" and length >= 2:
            level = int.from_bytes(data[offset + 8:offset + 10], "big")
            return level * 255 // ((1 << depth) - 1)  # 1-, 2- and 4-bit grey are decoded scaled to 0-255
        offset += 12 + length
    return None


def _grey_samples(image: np.ndarray, data: bytes) -> tuple[np.ndarray, int, int]:
    """(samples, largest sample, bit depth) of a decoded PNG as the file stores them: OpenCV scales 1-, 2- and
    4-bit grey to 0-255 (a 2-bit 1 comes back as 85), so those are scaled back; 8-bit images are as decoded."""
    depth = data[24]
    if data[25] != 0 or depth >= 8:  # colour types other than grey hold 8 bits per sample once decoded
        return image, 255, 8
    top = (1 << depth) - 1
    return (image.astype(np.uint16) * top // 255).astype(np.uint8), top, depth


def png_size(data: bytes, what: str = "target") -> tuple[int, int]:
    """(width, height) from a PNG's header, refused (PerceptionError starting with ``what``) unless the bytes
    start like a PNG with a size of at most TARGET_MAX_SIDE px per side: a tiny file can claim gigapixels."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise PerceptionError(f"{what}: expected PNG bytes, got {type(data).__name__}")
    data = bytes(data[:26])
    if not data.startswith(PNG_SIGNATURE):
        raise PerceptionError(f"{what}: not a PNG file (the PNG signature is missing)")
    # The first chunk is IHDR: length, type, then width and height as big-endian 32-bit integers.
    if len(data) < 26 or data[12:16] != b"IHDR":
        raise PerceptionError(f"{what}: the PNG could not be decoded (truncated or corrupt: no IHDR header)")
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if max(width, height) > TARGET_MAX_SIDE:
        raise PerceptionError(f"{what}: a {width}x{height} PNG is larger than any camera frame; at most "
                              f"{TARGET_MAX_SIDE} px per side is decoded")
    return width, height


def _check_chunks(data: bytes, what: str) -> None:
    """Every chunk whole, and every critical one (IHDR, PLTE, IDAT, IEND: an upper-case first letter)
    matching its CRC, up to IEND: what libpng refuses, said here instead of on the daemon's stderr (libpng
    prints its errors there) and naming the chunk. An ancillary chunk (text, gamma, ...) with a bad CRC is
    left to libpng, which skips it with a warning, as every viewer does."""
    offset = len(PNG_SIGNATURE)
    while True:
        if offset + 12 > len(data):
            raise PerceptionError(f"{what}: the PNG is truncated (it ends before its IEND chunk)")
        length = int.from_bytes(data[offset:offset + 4], "big")
        kind = data[offset + 4:offset + 8]
        end = offset + 8 + length
        if end + 4 > len(data):
            raise PerceptionError(f"{what}: the PNG is truncated (it ends inside its {kind.decode('latin-1')} "
                                  "chunk)")
        critical = kind[:1].isupper()
        if critical and zlib.crc32(data[offset + 4:end]) != int.from_bytes(data[end:end + 4], "big"):
            raise PerceptionError(f"{what}: the PNG is corrupt (its {kind.decode('latin-1')} chunk fails its "
                                  "CRC check)")
        if kind == b"IEND":
            return
        offset = end + 4


def decode_png(data: bytes, what: str = "target") -> np.ndarray:
    """PNG bytes -> uint8 (H, W) grey or (H, W, 3) BGR, as set_target and `dnctl perception debug` read them.

    Refused with a PerceptionError that starts with ``what``: what ``png_size`` refuses, 16 bits per sample,
    and any transparent pixel (alpha below 255, or a grey level that a tRNS chunk declares transparent):
    what lies under it is a guess, object or not.
    """
    png_size(data, what)
    data = bytes(data)
    _check_chunks(data, what)
    if data[24] > 8:  # IHDR bit depth: 16-bit is refused before it is decoded (1-8 are read)
        raise PerceptionError(f"{what}: expected an 8-bit PNG, this one has {data[24]} bits per sample")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise PerceptionError(f"{what}: the PNG could not be decoded (truncated or corrupt)")
    if image.dtype != np.uint8:
        raise PerceptionError(f"{what}: expected an 8-bit PNG, got {image.dtype}")
    transparent = ("the PNG has transparent pixels, so which pixels are the object is ambiguous: save it "
                   "without transparency (flattened, no alpha channel)")
    if image.ndim == 3 and image.shape[2] == 4:
        if np.any(image[:, :, 3] < 255):
            raise PerceptionError(f"{what}: {transparent}")
        image = image[:, :, :3]
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise PerceptionError(f"{what}: unsupported PNG layout {image.shape}")
    level = _grey_transparent_level(data) if image.ndim == 2 else None
    if level is not None and np.any(image == level):
        raise PerceptionError(f"{what}: {transparent} (grey level {level} is declared transparent)")
    return image


def as_bgr(image: np.ndarray) -> np.ndarray:
    """A ``decode_png`` image as the (H, W, 3) BGR that the pipeline takes (grey repeated into 3 channels)."""
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else np.ascontiguousarray(image)


def target_from_png(data: bytes, perception: Perception,
                    camera_size: Optional[tuple[int, int]] = None) -> np.ndarray:
    """A target image from PNG bytes: (S, S) uint8 {0, 1}.

    An S x S PNG must be binary (every pixel 0/1 or 0/255, grey or colour; a 2- or 4-bit grey PNG 0/1 or 0/3,
    0/15: its own samples) and is used as is; a larger one
    (a camera frame, grey, colour or with alpha, containing the ROI; at most TARGET_MAX_SIDE px per side;
    exactly ``camera_size`` (width, height) where that is given: the daemon's camera) goes through steps
    1-7 with the perception's current background. Anything else raises PerceptionError saying why
    (``decode_png`` for what any PNG must be).
    """
    size = perception.config.size
    width, height = png_size(data, "target")
    if camera_size is not None and (width, height) not in ((size, size), tuple(camera_size)):
        raise PerceptionError(f"target: a {width}x{height} PNG is neither a {size}x{size} mask nor a frame of "
                              f"this camera ({camera_size[0]}x{camera_size[1]}: camera.width x camera.height)")
    image = decode_png(data, "target")
    h, w = image.shape[:2]
    if (h, w) == (size, size):
        if image.ndim == 3:
            if not (np.array_equal(image[:, :, 0], image[:, :, 1])
                    and np.array_equal(image[:, :, 0], image[:, :, 2])):
                raise PerceptionError(f"target: a {size}x{size} PNG must be a binary mask (grey, 0/1 or "
                                      "0/255), this one has colour")
            image = image[:, :, 0]
        image, top, depth = _grey_samples(image, data)
        values = np.unique(image)
        if set(values.tolist()) <= {0, 1}:
            mask = image.astype(np.uint8)
        elif set(values.tolist()) <= {0, top}:
            mask = (image // top).astype(np.uint8)
        else:
            shown = ", ".join(str(v) for v in values[:6]) + (", ..." if len(values) > 6 else "")
            at = f" at {depth} bits" if depth < 8 else ""
            raise PerceptionError(f"target: a {size}x{size} PNG must be binary (0/1 or 0/{top}); it has "
                                  f"{len(values)} grey levels{at} ({shown})")
        if not mask.any():
            raise PerceptionError("target: the mask is empty (no object pixel)")
        return mask
    x, y, rw, rh = perception.config.roi
    if rw and rh and (w < x + rw or h < y + rh):
        raise PerceptionError(f"target: a {w}x{h} PNG is neither a {size}x{size} mask nor a camera image "
                              f"containing the ROI {perception.config.roi}")
    mask = perception.binarise_image(as_bgr(image))
    if not mask.any():
        raise PerceptionError("target: perception found no object in the image (empty mask)")
    return mask
