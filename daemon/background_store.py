"""The captured perception background, kept across daemon restarts.

`capture_background` lives in the daemon's memory; a restart (the watchdog, Restart=on-failure, a reboot)
would otherwise fall back to the uniform curtain grey without a word. The captured camera frame is kept as
``<daemon.state_dir>/background.png`` (lossless, the whole frame, so a new ROI or image size still applies
to it) and given to the perception again at start when it is the camera's size.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

log = logging.getLogger("dnctl.background")

FILE = "background.png"


def save(state_dir: str, color: np.ndarray) -> Path:
    """Write the BGR (H, W, 3) uint8 frame, whole or not at all (a temporary file renamed). OSError when the
    directory cannot take it."""
    directory = Path(state_dir)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / FILE
    ok, png = cv2.imencode(".png", np.ascontiguousarray(color))
    if not ok:
        raise OSError(f"{path}: PNG encoding of the background failed")
    temporary = path.with_name(f".{FILE}.tmp")
    try:
        with open(temporary, "wb") as handle:
            handle.write(png.tobytes())
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    finally:
        if temporary.exists():
            temporary.unlink()
    return path


def load(state_dir: str, resolution: tuple[int, int]) -> Optional[np.ndarray]:
    """The kept frame, or None: none kept, unreadable, or of another size than ``resolution`` (width, height):
    another camera or mode, for which it is no background (each but the first logged)."""
    path = Path(state_dir) / FILE
    if not path.is_file():
        return None
    color = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if color is None:
        log.warning("%s cannot be read as a PNG: no background restored (dnctl capture-background)", path)
        return None
    width, height = resolution
    if color.shape[:2] != (height, width):
        log.warning("%s is %dx%d, the camera gives %dx%d: no background restored (dnctl capture-background)",
                    path, color.shape[1], color.shape[0], width, height)
        return None
    return color
