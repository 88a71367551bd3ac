import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from drivers.base import Lifecycle
from drivers.checker import ContractViolation, check_camera, check_motor_bus
from drivers.clock import LockstepClock
from drivers.config import CameraConfig, MotorsConfig
from drivers.errors import DeviceError, LifecycleError
from drivers.fake import FakeCamera, FakeMotorBus
from drivers.types import CameraFrame, JointState


def test_checker_passes_over_the_fake_backends():
    clock = LockstepClock()
    check_camera(lambda: FakeCamera(CameraConfig(type="fake", depth=True), clock=clock.now))
    check_motor_bus(lambda: FakeMotorBus(MotorsConfig(type="fake", ids=(1, 2)), clock=clock.now))


# Where the contract checker runs over each registered backend (through its registry factory where it can be
# made offline). A backend added to drivers/registry.py without a checker run fails the test below.
CHECKER_RUNS = {
    ("camera", "fake"): "test_drivers:test_checker_passes_over_the_fake_backends",
    ("motors", "fake"): "test_drivers:test_checker_passes_over_the_fake_backends",
    ("camera", "sim"): "test_sim_devices:test_contract_checker_passes_over_the_sim_camera_and_bus",
    ("motors", "sim"): "test_sim_devices:test_contract_checker_passes_over_the_sim_camera_and_bus",
    ("camera", "realsense"): "test_realsense_camera:test_contract_checker_over_the_software_device",
    ("motors", "dynamixel"): "test_dynamixel_bus:test_contract_checker_over_the_registry_factory",
}


def test_the_contract_checker_runs_over_every_registered_backend():
    import importlib

    from drivers.registry import CAMERA_BACKENDS, MOTOR_BUS_BACKENDS
    registered = {("camera", name) for name in CAMERA_BACKENDS} | {("motors", name) for name in MOTOR_BUS_BACKENDS}
    assert registered == set(CHECKER_RUNS), "a registered backend without a contract checker run (or a stale entry)"
    for where in CHECKER_RUNS.values():
        module, test = where.split(":")
        assert callable(getattr(importlib.import_module(module), test, None)), f"{where} does not exist"


def test_lifecycle_is_enforced_by_the_base_class():
    bus = FakeMotorBus(MotorsConfig(type="fake"))
    with pytest.raises(LifecycleError):
        bus.activate()
    bus.connect()
    with pytest.raises(LifecycleError, match="passive"):
        bus.write([0.0])
    bus.activate()
    assert bus.write([1.0]).torque[0] == pytest.approx(0.2)
    bus.disconnect()
    assert bus.lifecycle is Lifecycle.DISCONNECTED and not bus.torque_enabled


def test_write_clamps_each_actuator_to_its_own_tau_max():
    class TwoLimits(FakeMotorBus):  # a bus whose actuators have different limits
        @property
        def tau_max(self):
            return np.array([0.2, 0.1])

    with TwoLimits(MotorsConfig(type="fake", ids=(1, 2))) as bus:
        bus.activate()
        assert bus.write([1.0, -1.0]).torque.tolist() == [0.2, -0.1]
        assert bus.write([-1.0, 1.0]).torque.tolist() == [-0.2, 0.1]


class HookLog(FakeMotorBus):
    """Records the lifecycle hooks the base class calls; ``fail``: the torque off raises, as a Dynamixel bus's
    does when a motor does not confirm it."""

    def __init__(self, config):
        super().__init__(config)
        self.calls, self.fail = [], False

    def _deactivate(self):
        self.calls.append("deactivate")
        super()._deactivate()
        if self.fail:
            raise DeviceError("torque off not confirmed by motor(s) 1")

    def _disconnect(self):
        self.calls.append("disconnect")
        super()._disconnect()


def test_disconnect_while_active_runs_the_torque_off_hook_first_and_closes_even_if_it_raises():
    bus = HookLog(MotorsConfig(type="fake"))
    bus.connect()
    bus.disconnect()
    assert bus.calls == ["disconnect"]  # passive: torque is already off
    bus.calls.clear()
    bus.connect()
    bus.activate()
    bus.write([0.1])
    bus.disconnect()
    assert bus.calls == ["deactivate", "disconnect"]
    bus.calls.clear()
    bus.connect()
    bus.activate()
    bus.fail = True
    with pytest.raises(DeviceError, match="not confirmed"):  # the caller hears of it
        bus.disconnect()
    assert bus.calls == ["deactivate", "disconnect"] and bus.lifecycle is Lifecycle.DISCONNECTED


class FailingConnect(FakeMotorBus):
    """A bus whose connect fails after it opened something (``opened``); ``release_fails``: the release that
    the base class then asks for raises too."""

    def __init__(self, config):
        super().__init__(config)
        self.opened, self.fail, self.release_fails = False, True, False

    def _connect(self):
        self.opened = True
        if self.fail:
            raise DeviceError("motor 2 does not answer")
        super()._connect()

    def _release_failed_connect(self):
        self.opened = False
        if self.release_fails:
            raise OSError("the port is gone")


def test_a_failed_connect_is_released_by_the_base_class_and_can_be_tried_again(caplog):
    bus = FailingConnect(MotorsConfig(type="fake"))
    with pytest.raises(DeviceError, match="motor 2 does not answer"):
        bus.connect()
    assert not bus.opened and bus.lifecycle is Lifecycle.DISCONNECTED
    bus.release_fails = True  # the connect's own error is the one the caller gets; the other is logged
    with pytest.raises(DeviceError, match="motor 2 does not answer"):
        bus.connect()
    assert "releasing a failed connect failed: OSError('the port is gone')" in caplog.text
    bus.fail = False
    bus.connect()
    assert bus.opened and bus.lifecycle is Lifecycle.PASSIVE


def test_checker_catches_a_backend_that_does_not_clamp():
    class Unclamped(FakeMotorBus):
        def _write(self, torque):  # reports (and would send) ten times the clamped torque: a broken backend
            return super()._write(torque * 10.0)

    with pytest.raises(ContractViolation, match="clamped"):
        check_motor_bus(lambda: Unclamped(MotorsConfig(type="fake")))


@pytest.mark.parametrize("zeros", [(0,), (float("nan"),), (0.0, 0.0)])
def test_checker_catches_motor_zeros_the_daemon_cannot_keep(zeros):
    class BadZeros(FakeMotorBus):
        zero_offset_rad = zeros  # one finite float per actuator is what recordings and models keep

    with pytest.raises(ContractViolation, match="zero_offset_rad"):
        check_motor_bus(lambda: BadZeros(MotorsConfig(type="fake")))


@dataclasses.dataclass
class MutableFigures:
    reads: int = 0


@dataclasses.dataclass(frozen=True)
class ArrayFigures:
    currents: object = None


# A fake backend of each kind, its config and its checker.
DEVICES = {"motors": (FakeMotorBus, MotorsConfig, check_motor_bus), "camera": (FakeCamera, CameraConfig, check_camera)}


# status sends diagnostics() as a map from another thread; the health watch compares warnings() tuples;
# capture-background takes empty_scene() as the perception background, so it must be the camera's size
@pytest.mark.parametrize("kind, hook, report, rule", [
    ("motors", "diagnostics", MutableFigures(), "frozen"),
    ("motors", "diagnostics", ArrayFigures(np.zeros(2)), "plain values"),
    ("motors", "diagnostics", {"reads": 1}, "dataclass instance"),
    ("motors", "warnings", ["motor 1 is hot"], "tuple of non-empty strings"),
    ("motors", "settings_changed", ("",), "tuple of non-empty strings"),
    ("camera", "empty_scene",
     CameraFrame(color=np.zeros((2, 2, 3), np.uint8), depth=None, frame_number=0, timestamp=0.0), "empty_scene"),
    ("camera", "warnings", ["the camera is slow"], "tuple of non-empty strings"),
    ("camera", "diagnostics", MutableFigures(), "frozen"),
])
def test_checker_catches_reports_the_daemon_cannot_use(kind, hook, report, rule):
    fake, config, check = DEVICES[kind]
    bad = type("BadReports", (fake,), {hook: lambda self: report})
    with pytest.raises(ContractViolation, match=rule):
        check(lambda: bad(config(type="fake")))


def test_values_are_frozen_and_validated():
    state = JointState([0.0], [1.0], [0.1], [3], 0.0)
    with pytest.raises(ValueError):
        state.position[0] = 1.0
    with pytest.raises(ValueError, match="velocity"):
        JointState([0.0, 1.0], [1.0], [0.1, 0.1], [3, 3], 0.0)


def test_the_registry_names_each_backends_torque_off_hook():
    from drivers import dynamixel, registry
    from drivers.errors import ConfigError

    assert registry.motor_bus_torque_off(MotorsConfig(type="dynamixel")) is dynamixel.torque_off
    assert registry.motor_bus_torque_off(MotorsConfig(type="fake")) is None  # connect + disconnect is its torque off
    assert registry.motor_bus_torque_off(MotorsConfig(type="sim")) is None
    with pytest.raises(ConfigError, match="unknown backend 'nope'"):
        registry.motor_bus_torque_off(SimpleNamespace(type="nope"))


def test_the_registry_names_each_backends_preflight_hook():
    from drivers import registry
    from drivers.dynamixel.preflight import port_checks
    from drivers.errors import ConfigError
    from drivers.realsense.preflight import link_checks

    assert registry.preflight("motors", MotorsConfig(type="dynamixel")) is port_checks
    assert registry.preflight("camera", CameraConfig(type="realsense")) is link_checks
    for kind, section in (("motors", MotorsConfig(type="sim")), ("camera", CameraConfig(type="fake"))):
        assert registry.preflight(kind, section) is None  # opening it is the whole check
    with pytest.raises(ConfigError, match="unknown backend 'nope'"):
        registry.preflight("camera", SimpleNamespace(type="nope"))
