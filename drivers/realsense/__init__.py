"""Intel RealSense D435 camera on pyrealsense2: colour (+ depth aligned to colour), newest frame held by a
background thread, hardware reset on repeated timeouts.

Modules: ``sdk`` (the lazy import), ``source`` (where framesets come from: the real pipeline, by serial),
``software`` (pyrealsense2's software device fed with synthetic frames: the same SDK path without a
camera, for tests and dry runs), ``camera`` (the Camera backend), ``preflight`` (`dnctl check` of the
camera: there, on USB 3). pyrealsense2 is imported only when a camera connects.
"""
from __future__ import annotations


def create_camera(config, context):
    """Registry factory (``camera.type = "realsense"``): an unconnected RealSenseCamera on the daemon clock."""
    from drivers.realsense.camera import RealSenseCamera

    return RealSenseCamera(config, clock=context.clock.now)
