"""The simulated camera's image formation: a black curtain with texture, lighting noise and flicker, and
the scene's bright object drawn with anti-aliased OpenCV primitives, plus depth in metres where asked.

Speed comes from doing the expensive parts once: a bank of noisy, flickering backgrounds (colour and
depth) is drawn when the renderer is made, with the scene's static parts (motor housings, a floor) in it;
each frame copies one bank entry chosen by a seeded generator and draws a handful of primitives on it.
No per-frame full-image random noise is generated.

Geometry: world metres, x to the right and y up (the camera's view), are mapped so that ``View.centre``
lands on the centre of the centred square ROI (for 640x480: x 80..560, y 0..480) and ``View.extent``
metres span the ROI side. Every scene's workspace lies inside its view, so the whole scene is in the ROI.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Optional

import cv2
import numpy as np

# Sub-pixel precision of cv2 drawing: coordinates are fixed point with this many fractional bits.
SHIFT = 4
_ONE = 1 << SHIFT
BANK_SIZE = 24          # noisy backgrounds drawn once; each frame uses one
FLICKER_STD = 0.04      # relative std of the frame-to-frame lighting gain (mains flicker, auto gain)
DEPTH_NOISE_M = 0.001   # std of the depth noise, metres (a D435 at under 1 m)


@dataclass(frozen=True)
class View:
    """Where the world sits in the image: ``centre`` (x, y) metres maps to the ROI centre and ``extent``
    metres span the ROI side. ``background_depth_m``: depth of the background (curtain or table) seen by the
    camera; ``object_depth_m``: depth of the plane the object moves in (height 0 of the primitives)."""

    centre: tuple[float, float]
    extent: float
    background_depth_m: float = 1.2
    object_depth_m: float = 0.8


@dataclass(frozen=True)
class Primitive:
    """One thing to draw, in world coordinates.

    kind: "polyline" (points (N, 2), an open line of ``width`` metres), "disc" (points (1, 2) centre,
    ``width`` = diameter), "polygon" (points (N, 2), filled, convex or nearly so) or "polygons"
    (points (K, N, 2): K such polygons of one shade, drawn in order).
    shade: BGR colour at unit lighting gain. height_m: distance toward the camera from the object plane
    (depth = object_depth_m - height_m). is_object: part of the ground-truth mask (``true_mask``); a
    non-object primitive drawn later hides the object where it covers it. antialias: smooth edges in the
    colour image (off for many small polygons, where it would cost more than it shows).
    """

    kind: str
    points: np.ndarray
    width: float
    shade: tuple[int, int, int]
    height_m: float = 0.0
    is_object: bool = True
    antialias: bool = True

    def __post_init__(self):
        if self.kind not in _DRAW:
            raise ValueError(f"unknown primitive kind {self.kind!r} (known: {', '.join(_DRAW)})")


def _draw_polyline(image, pixels, item, thickness, value, line_type):
    cv2.polylines(image, [pixels], False, value, thickness, line_type, SHIFT)


def _draw_disc(image, pixels, item, radius, value, line_type):
    cv2.circle(image, (int(pixels[0, 0]), int(pixels[0, 1])), radius, value, -1, line_type, SHIFT)


def _draw_polygon(image, pixels, item, size, value, line_type):
    cv2.fillConvexPoly(image, pixels, value, line_type, SHIFT)


def _draw_polygons(image, pixels, item, size, value, line_type):
    for polygon in pixels.reshape(item.points.shape):
        cv2.fillConvexPoly(image, polygon, value, line_type, SHIFT)


# Primitive.kind -> draw(image, fixed-point pixels (N, 2), primitive, size, value, line type).
_DRAW = {"polyline": _draw_polyline, "disc": _draw_disc, "polygon": _draw_polygon, "polygons": _draw_polygons}


def roi_of(width: int, height: int) -> tuple[int, int, int, int]:
    """The centred square ROI (x, y, side, side) of a width x height frame: (80, 0, 480, 480) for 640x480."""
    side = min(width, height)
    return (width - side) // 2, (height - side) // 2, side, side


def curtain_texture(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32 grey levels of a black curtain: vertical folds and a fine weave, mean about 22."""
    x = np.arange(width, dtype=np.float32)
    folds = np.zeros(width, np.float32)
    for period, amplitude in ((140.0, 4.0), (61.0, 2.5), (23.0, 1.0)):
        folds += amplitude * np.sin(2 * np.pi * x / period + rng.uniform(0, 2 * np.pi))
    vertical = 1.5 * np.sin(2 * np.pi * np.arange(height, dtype=np.float32) / 310.0 + rng.uniform(0, 2 * np.pi))
    weave = cv2.GaussianBlur(rng.normal(0.0, 2.0, (height, width)).astype(np.float32), (0, 0), 1.2)
    return 22.0 + folds[None, :] + vertical[:, None] + weave


class Renderer:
    """Draws frames of one size for one view. Made once per (resolution, depth) and reused.

    width, height: frame size. view: the scene's View. seed: the background bank and the per-frame choice.
    noise_std: per-pixel lighting noise, grey levels. with_depth: also produce depth (float32 metres).
    static: primitives drawn into the bank (not part of the object, never moving).
    """

    def __init__(self, width: int, height: int, view: View, seed: int, noise_std: float, with_depth: bool,
                 static: Iterable[Primitive] = ()):
        self.width, self.height = int(width), int(height)
        self.view = view
        self.with_depth = bool(with_depth)
        self.roi = roi_of(self.width, self.height)
        x0, y0, side, _ = self.roi
        self.scale = side / view.extent  # pixels per metre
        self._origin = np.array([x0 + side / 2.0, y0 + side / 2.0])
        self._centre = np.array(view.centre, dtype=np.float64)
        rng = np.random.default_rng([seed, 0x5EED, self.width, self.height])
        self._pick = np.random.default_rng([seed, 0xF1C])
        texture = curtain_texture(self.width, self.height, rng)
        tint = np.array([1.05, 0.97, 1.0], np.float32)  # BGR: a faintly blue-black cloth
        self._gains = np.clip(1.0 + FLICKER_STD * rng.standard_normal(BANK_SIZE), 0.85, 1.15)
        self._colour_bank = []
        self._depth_bank = []
        static = tuple(static)
        for gain in self._gains:
            noise = rng.normal(0.0, noise_std, (self.height, self.width, 1)).astype(np.float32)
            image = (texture[:, :, None] * tint * gain + noise).clip(0, 255).astype(np.uint8)
            depth = None
            if self.with_depth:
                depth = np.full((self.height, self.width), view.background_depth_m, np.float32)
                depth += rng.normal(0.0, DEPTH_NOISE_M, depth.shape).astype(np.float32)
            self.draw(static, image, depth, gain)
            self._colour_bank.append(image)
            self._depth_bank.append(depth)

    def to_pixels(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) world metres -> (N, 2) int32 fixed-point pixels (``SHIFT`` fractional bits)."""
        pixels = (np.asarray(points, dtype=np.float64) - self._centre) * (self.scale * _ONE)
        pixels[:, 1] *= -1.0  # image y grows downward
        pixels += self._origin * _ONE
        return np.rint(pixels).astype(np.int32)

    def to_world(self, x_px: np.ndarray, y_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frame pixel coordinates (float, any shape) -> world metres (x, y up): the inverse of to_pixels."""
        return ((np.asarray(x_px, np.float64) - self._origin[0]) / self.scale + self._centre[0],
                -(np.asarray(y_px, np.float64) - self._origin[1]) / self.scale + self._centre[1])

    def pixels_of_length(self, metres: float) -> int:
        return max(1, int(round(metres * self.scale)))

    def draw(self, primitives: Iterable[Primitive], color: Optional[np.ndarray], depth: Optional[np.ndarray],
             gain: float, mask: Optional[np.ndarray] = None) -> None:
        """Draw ``primitives`` into whichever of ``color`` (anti-aliased), ``depth`` and ``mask`` are given.

        The mask gets 1 under object primitives and 0 under the others (they occlude), without
        anti-aliasing.
        """
        for item in primitives:
            pixels = self.to_pixels(item.points.reshape(-1, 2))
            draw = _DRAW[item.kind]
            size = self._size_of(item)  # line thickness or disc radius, once for every target
            if color is not None:
                draw(color, pixels, item, size, tuple(min(255.0, c * gain) for c in item.shade),
                     cv2.LINE_AA if item.antialias else cv2.LINE_8)
            if depth is not None:
                draw(depth, pixels, item, size, float(self.view.object_depth_m - item.height_m), cv2.LINE_8)
            if mask is not None:  # a nearer non-object part (an arm) hides the object behind it
                draw(mask, pixels, item, size, 1 if item.is_object else 0, cv2.LINE_8)

    def _size_of(self, item: Primitive) -> int:
        """A disc's radius in fixed-point pixels, else a line's thickness in pixels (unused by polygons)."""
        if item.kind == "disc":
            return int(round(item.width / 2 * self.scale * _ONE))
        return self.pixels_of_length(item.width)

    def frame(self, primitives: Iterable[Primitive]) -> tuple[np.ndarray, Optional[np.ndarray]]:
        """A new (color (H, W, 3) uint8 BGR, depth (H, W) float32 metres or None) with ``primitives`` drawn."""
        index = int(self._pick.integers(BANK_SIZE))
        color = self._colour_bank[index].copy()
        depth = self._depth_bank[index].copy() if self.with_depth else None
        self.draw(primitives, color, depth, float(self._gains[index]))
        return color, depth

    def mask(self, primitives: Iterable[Primitive]) -> np.ndarray:
        """(H, W) bool: the pixels covered by the object primitives."""
        mask = np.zeros((self.height, self.width), np.uint8)
        self.draw(primitives, None, None, 1.0, mask=mask)
        return mask.astype(bool)
