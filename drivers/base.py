"""The Camera and MotorBus contracts, with their lifecycle enforced here rather than by convention.

Lifecycle (after ros2_control): DISCONNECTED -> connect() -> PASSIVE -> activate() -> ACTIVE.
- PASSIVE: the device is open, reads work, torque is off, writes raise LifecycleError.
- ACTIVE: commands flow. deactivate() returns to PASSIVE (torque off), disconnect() closes.
Backends implement the underscored hooks; the public methods check the state and keep it consistent.
A hook that raises leaves the device in the safest state it can reach: a failed connect stays DISCONNECTED
after ``_release_failed_connect`` has let go of what it opened, a failed activate stays PASSIVE, and
disconnect() always ends DISCONNECTED.
"""
from __future__ import annotations

import abc
import enum
import logging
from typing import Optional

import numpy as np

from drivers.errors import LifecycleError
from drivers.types import AppliedCommand, CameraFrame, JointState

log = logging.getLogger("dnctl.drivers")


class Lifecycle(enum.Enum):
    DISCONNECTED = "disconnected"
    PASSIVE = "passive"
    ACTIVE = "active"


class Device(abc.ABC):
    """Common lifecycle of every device. Constructors do no I/O: connect() does."""

    def __init__(self) -> None:
        self._lifecycle = Lifecycle.DISCONNECTED

    @property
    def lifecycle(self) -> Lifecycle:
        return self._lifecycle

    def diagnostics(self) -> Optional[object]:
        """The backend's own health figures, shown by `status` (a frozen dataclass of plain values, read from
        any thread), or None where the backend has none. Default: None."""
        return None

    def warnings(self) -> tuple[str, ...]:
        """What a person should look at now, from the diagnostics (a part near a limit, a link that loses
        data), each a sentence naming the part and what to check. The texts hold no live figure, so they
        change only when a condition does: the daemon logs each change and publishes a `health` event. Any
        thread. Default: none."""
        return ()

    def settings_changed(self) -> tuple[str, ...]:
        """What the last connect() wrote into the device's own settings because they differed from what dnctl
        needs (e.g. a motor's Operating Mode in its EEPROM), one line each; `dnctl check` lists them. Default:
        none."""
        return ()

    def _require(self, *allowed: Lifecycle, action: str) -> None:
        if self._lifecycle not in allowed:
            names = " or ".join(state.value for state in allowed)
            raise LifecycleError(f"{type(self).__name__}: cannot {action} while {self._lifecycle.value} "
                                 f"(needs {names})")

    def connect(self) -> None:
        self._require(Lifecycle.DISCONNECTED, action="connect")
        try:
            self._connect()
        except BaseException:
            try:
                self._release_failed_connect()
            except Exception as error:  # the reason the connect failed matters more than this one
                log.warning("%s: releasing a failed connect failed: %r", type(self).__name__, error)
            raise
        self._lifecycle = Lifecycle.PASSIVE

    def activate(self) -> None:
        self._require(Lifecycle.PASSIVE, action="activate")
        self._activate()
        self._lifecycle = Lifecycle.ACTIVE

    def deactivate(self) -> None:
        """Back to PASSIVE (torque off). A no-op when already passive or disconnected."""
        if self._lifecycle is not Lifecycle.ACTIVE:
            return
        try:
            self._deactivate()
        finally:
            self._lifecycle = Lifecycle.PASSIVE

    def disconnect(self) -> None:
        """Deactivate if needed and close. Always ends DISCONNECTED, even if a hook raises."""
        if self._lifecycle is Lifecycle.DISCONNECTED:
            return
        try:
            self.deactivate()
        finally:
            try:
                self._disconnect()
            finally:
                self._lifecycle = Lifecycle.DISCONNECTED

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc_info) -> None:
        self.disconnect()

    @abc.abstractmethod
    def _connect(self) -> None: ...

    def _release_failed_connect(self) -> None:
        """``_connect`` raised: let go of what it had opened (and leave the hardware safe), so that connect()
        can be tried again. Its own errors are logged, and the connect's error is the one raised. Default:
        nothing to release."""

    def _activate(self) -> None:
        """Start commanding (motors: torque on). Default: nothing to do."""

    def _deactivate(self) -> None:
        """Stop commanding (motors: torque off). Default: nothing to do."""

    @abc.abstractmethod
    def _disconnect(self) -> None: ...


class Camera(Device):
    """A camera that always holds its newest frame.

    read() never waits for the next frame inside a control cycle: it returns the newest one the device
    has delivered (check ``frame.age(clock.now())``), and raises DeviceTimeoutError when none has ever
    arrived or the device stalled past its tolerance.
    """

    @property
    @abc.abstractmethod
    def has_depth(self) -> bool: ...

    @property
    @abc.abstractmethod
    def resolution(self) -> tuple[int, int]:
        """(width, height) in pixels."""

    def read(self) -> CameraFrame:
        self._require(Lifecycle.PASSIVE, Lifecycle.ACTIVE, action="read")
        return self._read()

    @abc.abstractmethod
    def _read(self) -> CameraFrame: ...

    def empty_scene(self) -> Optional[CameraFrame]:
        """A frame of the workspace without the object, where the backend can make one (a simulation),
        for the perception background; None (the default, every real camera): the person at the rig
        clears the view and the newest frame is taken."""
        return None


class MotorBus(Device):
    """M torque-controlled actuators read and written together.

    write() takes (M,) torques in Nm, clamps them to +-tau_max, sends them in one bus transaction and
    returns what was actually applied. Torque is off unless ACTIVE.
    """

    @property
    @abc.abstractmethod
    def num_actuators(self) -> int: ...

    @property
    @abc.abstractmethod
    def tau_max(self) -> np.ndarray:
        """(M,) float64 Nm: the configured torque limit of each actuator (positive)."""

    @property
    @abc.abstractmethod
    def actuator_models(self) -> tuple[str, ...]:
        """Model name of each actuator, e.g. ('XM430-W350',)."""

    @property
    def reverse(self) -> tuple[bool, ...]:
        """(M,) whether each actuator turns the other way than its own (a Dynamixel's Drive Mode bit 0, as
        connect found or set it), known once connected. Recordings and models hold in the direction they
        were made in, so both keep it (model.loading.HardwareSpec.reverse). Default: none reversed (fake,
        sim: their direction is fixed)."""
        return (False,) * self.num_actuators

    @property
    def zero_offset_rad(self) -> tuple[float, ...]:
        """(M,) rad, where each actuator's own setting puts its zero (a Dynamixel's Homing Offset: Present
        Position = encoder + offset), known once connected. The positions read are measured from it, so a
        recording and a model keep it, and the daemon warns of a model whose motors were zeroed elsewhere
        since (drivers.config.zeros_warning). Default: zeros (fake, sim: their zero is fixed)."""
        return (0.0,) * self.num_actuators

    def read(self) -> JointState:
        self._require(Lifecycle.PASSIVE, Lifecycle.ACTIVE, action="read")
        return self._read()

    def clear_latched_faults(self) -> None:
        """Clear the faults the actuators keep until told to (an XM430 keeps a hardware error, and its torque
        cut, until a REBOOT), so that a fault reset recovers in the process that holds the bus. Only while
        PASSIVE (torque off). Raises DeviceError naming the actuator when a fault persists (its cause is
        not fixed). The daemon's reset_fault calls it after reconnecting."""
        self._require(Lifecycle.PASSIVE, action="clear latched faults")
        self._clear_latched_faults()

    def write(self, torque) -> AppliedCommand:
        self._require(Lifecycle.ACTIVE, action="write torque")
        torque = np.asarray(torque, dtype=np.float64)
        if torque.shape != (self.num_actuators,):
            raise ValueError(f"torque: expected shape ({self.num_actuators},), got {torque.shape}")
        if not np.all(np.isfinite(torque)):
            raise ValueError(f"torque: not finite: {torque.tolist()}")
        limit = self.tau_max
        return self._write(np.clip(torque, -limit, limit))

    @abc.abstractmethod
    def _read(self) -> JointState: ...

    def _clear_latched_faults(self) -> None:
        """Default: the backend latches no faults (fake, sim)."""

    @abc.abstractmethod
    def _write(self, torque: np.ndarray) -> AppliedCommand:
        """Send already-clamped (M,) torques; return what was applied."""
