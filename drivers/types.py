"""Frozen value types that cross the driver boundary. SI units everywhere, times in seconds.

Arrays inside these values are made read-only on construction, so a value once read cannot be changed
by whoever holds it (the recorder and the planner see the same frame).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np


def _frozen_array(value, dtype, name: str, ndim: int) -> np.ndarray:
    array = np.array(value, dtype=dtype, copy=True)
    if array.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimensions, got shape {array.shape}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class CameraFrame:
    """One camera frame.

    color: (H, W, 3) uint8, BGR (OpenCV order).
    depth: (H, W) float32 metres aligned to ``color``, 0 where unknown; None when the camera has no depth.
    frame_number: increasing counter from the device; a jump means frames were dropped.
    timestamp: capture time in seconds on the daemon's clock (``Clock.now()``), not the device's.
    received: when the backend had the frame ready for read(), on the same clock; None where that is its
    capture time (simulation). A real camera's frame becomes readable some ms after capture (USB transfer,
    the SDK, alignment): the loop schedules its cycles just after this time, not after the capture.
    """

    color: np.ndarray
    depth: Optional[np.ndarray]
    frame_number: int
    timestamp: float
    received: Optional[float] = None

    def __post_init__(self):
        color = np.asarray(self.color)
        if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
            raise ValueError(f"color: expected (H, W, 3) uint8, got {color.shape} {color.dtype}")
        color = color.view()  # a read-only view, not a copy: frames are large and read every cycle
        color.setflags(write=False)
        object.__setattr__(self, "color", color)
        if self.depth is not None:
            depth = np.asarray(self.depth, dtype=np.float32)
            if depth.shape != color.shape[:2]:
                raise ValueError(f"depth: expected shape {color.shape[:2]}, got {depth.shape}")
            depth = depth.view()
            depth.setflags(write=False)
            object.__setattr__(self, "depth", depth)

    def age(self, now: float) -> float:
        """Seconds between capture and ``now``."""
        return now - self.timestamp


@dataclass(frozen=True)
class JointState:
    """The state of M actuators at one instant.

    position: (M,) float64 rad, velocity: (M,) float64 rad/s, torque: (M,) float64 Nm (estimated from current),
    current_raw: (M,) int32 device units (2.69 mA for XM430), timestamp: seconds on the daemon's clock.
    held: True when some motor's reply was lost in this read and its last values are repeated, its position
    advanced at its last velocity (a bus tolerates a few lost replies before it faults): good enough to plan
    with, not a measurement to record. held_joints: which actuators (indices) those are; () where the bus
    does not say.
    """

    position: np.ndarray
    velocity: np.ndarray
    torque: np.ndarray
    current_raw: np.ndarray
    timestamp: float
    held: bool = False
    held_joints: tuple[int, ...] = ()

    def __post_init__(self):
        position = _frozen_array(self.position, np.float64, "position", 1)
        m = position.shape[0]
        object.__setattr__(self, "position", position)
        for name, dtype in (("velocity", np.float64), ("torque", np.float64), ("current_raw", np.int32)):
            array = _frozen_array(getattr(self, name), dtype, name, 1)
            if array.shape[0] != m:
                raise ValueError(f"{name}: expected {m} actuators, got {array.shape[0]}")
            object.__setattr__(self, name, array)

    @property
    def num_actuators(self) -> int:
        return int(self.position.shape[0])


@dataclass(frozen=True)
class AppliedCommand:
    """What a motor bus actually sent, after its own clamping and quantisation: the command the motors
    apply. After a write that did not go out (a bus may tolerate a few), that is the last one that did, its
    timestamp included: the motors keep the last goal they received.

    torque: (M,) float64 Nm, the torque the sent current corresponds to.
    current_raw: (M,) int32 device units written as Goal Current.
    timestamp: seconds on the daemon's clock, when it was sent.
    """

    torque: np.ndarray
    current_raw: np.ndarray
    timestamp: float

    def __post_init__(self):
        torque = _frozen_array(self.torque, np.float64, "torque", 1)
        current = _frozen_array(self.current_raw, np.int32, "current_raw", 1)
        if current.shape != torque.shape:
            raise ValueError(f"current_raw: expected shape {torque.shape}, got {current.shape}")
        object.__setattr__(self, "torque", torque)
        object.__setattr__(self, "current_raw", current)
