"""The control loop in-process, in lockstep, on the fake devices: schedule, modes, safety, recording."""
from __future__ import annotations

import dataclasses
import gc
import logging
import os
import re
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from daemon.loop import ControlLoop, ModeError
from daemon.policy import ConstantPolicy, ControlPolicy, PolicyOutput
from daemon.recorder import RecordingSummary
from daemon.policy import RandomTorquePolicy
from daemon.recording import RecordSession
from daemon.loop_values import Mode
from daemon.status import ModelInfo
from daemon.telemetry import event_message
from daemon.safety import SafetyFilter
from drivers.clock import LockstepClock
from drivers.config import CameraConfig, MotorsConfig
from drivers.base import Lifecycle
from drivers.errors import DeviceConnectionError
from drivers.excitation import RandomTorque
from drivers.fake import FakeCamera, FakeMotorBus
from drivers.types import CameraFrame

PERIOD = 1 / 30
TAU = 0.2


class StubPerception:
    """The perception contract in miniature: a 64x64 mask from the frame's brightest pixels."""

    def __init__(self):
        self.has_background = False
        self.resets = 0

    def process(self, frame):
        grey = frame.color[:448:7, ::10, 0]
        binary = (grey > 128).astype(np.uint8)
        return SimpleNamespace(binary=binary, frame_number=frame.frame_number, timestamp=frame.timestamp)

    def set_background(self, frame):
        self.has_background = True

    def reset(self):
        self.resets += 1


def stub_chamfer(a, b) -> float:
    return float(np.sum(np.asarray(a) != np.asarray(b)))


class Recorder:
    def __init__(self):
        self.cycles, self.events = [], []

    def cycle(self, record):
        self.cycles.append(record)

    def event(self, event):
        self.events.append(event)

    def kinds(self):
        return [e.kind for e in self.events]


def make_loop(clock=None, rate_limit=0.0, stale=0.5, camera_cls=FakeCamera, chamfer=stub_chamfer,
              motors_cls=FakeMotorBus, position_limits=None):
    clock = clock or LockstepClock()
    camera = camera_cls(CameraConfig(type="fake"), clock=clock.now)
    motors = motors_cls(MotorsConfig(type="fake", ids=(1, 2), tau_max=TAU), clock=clock.now)
    sink = Recorder()
    loop = ControlLoop(clock=clock, camera=camera, motors=motors, perception=StubPerception(),
                       safety=SafetyFilter(motors.tau_max, rate_limit, stale, position_limits), period=PERIOD,
                       chamfer=chamfer, max_frame_age_s=0.2, sinks=[sink.cycle], event_sinks=[sink.event])
    return loop, motors, sink


class ScriptedPolicy(ControlPolicy):
    """Returns what ``fn(cycle)`` gives; records targets and resets."""

    def __init__(self, fn):
        self.fn, self.calls, self.targets, self.resets = fn, 0, [], 0

    def set_target(self, mask):
        self.targets.append(mask)

    def reset(self):
        self.resets += 1

    def act(self, percept, state):
        self.calls += 1
        return PolicyOutput(torque=np.asarray(self.fn(self.calls), float), loss_before=1.0, loss_after=0.5)


INFO = ModelInfo(path="/m.pt", horizon=10, num_actuators=2, channels=3, image_size=64)
TARGET = np.eye(64, dtype=np.uint8)


def test_idle_runs_on_the_absolute_schedule_with_torque_off():
    loop, motors, sink = make_loop()
    with loop:
        assert loop.run(cycles=30) == 30
        assert loop.mode is Mode.IDLE and loop.overruns == 0 and not motors.torque_enabled
    times = np.array([r.time for r in sink.cycles])
    assert np.allclose(np.diff(times), PERIOD)
    assert all(r.mode is Mode.IDLE and not r.torque_on and r.state is not None for r in sink.cycles)
    assert [r.index for r in sink.cycles] == list(range(30))
    assert motors.lifecycle.value == "disconnected"


def test_overruns_are_skipped_and_counted_never_caught_up():
    clock = LockstepClock()
    loop, motors, sink = make_loop(clock)
    # cycle 3 takes 2.5 periods: slots 4 and 5 are missed; the next cycle runs at slot 6
    policy = ScriptedPolicy(lambda n: (clock.advance(2.5 * PERIOD) if n == 3 else None, [0.0, 0.0])[1])
    with loop:
        loop.load_policy(policy, INFO)
        loop.set_target(TARGET)
        loop.run(cycles=6)
    slots = [round(r.time / PERIOD) for r in sink.cycles]
    assert slots == [0, 1, 2, 5, 6, 7]
    assert loop.overruns == 2
    assert sink.cycles[-1].overruns == 2


def test_an_overrun_is_logged_with_where_the_time_went_and_the_log_is_rate_limited(caplog):
    clock = LockstepClock()
    loop, motors, sink = make_loop(clock)
    # cycles 3 and 5 each take 1.5 periods: one slot missed each; the second is counted into the next report.
    # Cycle 3 also touches 32 MB of fresh memory (hundreds of minor page faults in this thread) and runs
    # two garbage collections over 20,000 cyclic objects (the collector's time in the cycle).
    def act(n):
        if n == 3:
            np.ones(4_000_000).sum()
            for _ in range(2):
                garbage = [[] for _ in range(20_000)]
                for item in garbage:
                    item.append(item)
                del garbage, item
                gc.collect()
        if n in (3, 5):
            clock.advance(1.5 * PERIOD)
        return [0.0, 0.0]

    policy = ScriptedPolicy(act)
    callbacks_before = list(gc.callbacks)
    with caplog.at_level("WARNING", logger="dnctl.loop"):
        with loop:
            loop.load_policy(policy, INFO)
            loop.set_target(TARGET)
            loop.run(cycles=8)
    assert loop.overruns == 2
    warnings = [r.getMessage() for r in caplog.records if r.getMessage().startswith("deadline missed")]
    assert len(warnings) == 1
    assert "1 slot(s) skipped since the last report (1 in all)" in warnings[0]
    assert "plan" in warnings[0] and "on the CPU" in warnings[0]
    minor = re.search(r"page faults (\d+) minor, (\d+) major, involuntary context switches (\d+)", warnings[0])
    # 32 MB is 7,800 pages of 4 KiB; the kernel maps several per fault (fault-around, huge pages): 781 here
    assert minor is not None and int(minor.group(1)) >= 100
    collector = re.search(r"garbage collection ([\d.]+) ms in (\d+) collection\(s\), any thread", warnings[0])
    assert collector is not None and int(collector.group(2)) >= 2 and float(collector.group(1)) > 0.0
    assert gc.callbacks == callbacks_before  # the loop's timer is removed at close


def test_hypervisor_steal_is_in_status_and_in_the_overrun_warning(monkeypatch, caplog):
    import daemon.loop as loop_module
    import daemon.overruns as overruns_module

    # at construction; at open (the loop's and the overrun reporter's); at the overrun report; at status
    steal = iter([5.0, 5.0, 5.0, 7.5, 8.0])
    monkeypatch.setattr(loop_module, "steal_s", lambda: next(steal))
    monkeypatch.setattr(overruns_module, "steal_s", lambda: next(steal))
    clock = LockstepClock()
    loop, motors, sink = make_loop(clock)
    policy = ScriptedPolicy(lambda n: (clock.advance(1.5 * PERIOD) if n == 2 else None, [0.0, 0.0])[1])
    with caplog.at_level("WARNING", logger="dnctl.loop"):
        with loop:
            loop.load_policy(policy, INFO)
            loop.set_target(TARGET)
            loop.run(cycles=4)
            status = loop.status()
    warnings = [r.getMessage() for r in caplog.records if r.getMessage().startswith("deadline missed")]
    assert len(warnings) == 1 and "hypervisor steal since the last report 2.50 s (all CPUs)" in warnings[0]
    assert status.steal_s == 3.0  # since the loop opened


def test_cycle_timing_tells_time_off_the_cpu_from_work():
    loop, motors, sink = make_loop()
    # a policy that sleeps: its time is plan time but not the control thread's CPU time
    policy = ScriptedPolicy(lambda n: (time.sleep(0.05), [0.0, 0.0])[1])
    with loop:
        loop.load_policy(policy, INFO)
        loop.set_target(TARGET)
        loop.run(cycles=3)
    timing = [r.timing for r in sink.cycles if r.mode is Mode.CONTROL]
    assert timing and all(t.plan >= 0.05 and t.cpu < 0.5 * t.plan and t.cpu > 0 for t in timing)


def burn_cpu(seconds: float) -> None:
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


def test_cycle_cpu_time_covers_the_same_span_as_the_cycle_time():
    # the chamfer runs after the write, outside ``total``: its CPU time must not be counted in ``cpu``
    loop, motors, sink = make_loop(chamfer=lambda a, b: (burn_cpu(0.03), 0.0)[1])
    policy = ScriptedPolicy(lambda n: [0.0, 0.0])
    with loop:
        loop.load_policy(policy, INFO)
        loop.set_target(TARGET)
        loop.run(cycles=3)
    assert len(sink.cycles) == 3
    assert all(r.timing.cpu <= r.timing.total + 1e-3 for r in sink.cycles)


def test_no_model_means_the_target_is_stored_and_control_refused():
    loop, motors, sink = make_loop()
    with loop:
        assert loop.set_target(TARGET) is False
        assert loop.mode is Mode.IDLE and loop.target is not None
        with pytest.raises(ModeError) as caught:
            loop.start_control()
        assert caught.value.code == "no_model"
        loop.run(cycles=3)
        assert sink.cycles[-1].chamfer is not None


def test_control_without_target_is_refused():
    loop, _, _ = make_loop()
    with loop:
        loop.load_policy(ScriptedPolicy(lambda n: [0, 0]), INFO)
        with pytest.raises(ModeError) as caught:
            loop.start_control()
        assert caught.value.code == "no_target"


class ReversibleMotorBus(FakeMotorBus):
    """A fake bus whose motors' directions can be changed (as the Wizard, or motors.reverse at a reconnect)."""

    directions = (False, False)

    @property
    def reverse(self):
        return self.directions


def test_control_is_refused_while_the_motors_turn_otherwise_than_the_model_was_trained():
    # load_model checks the directions it finds; a reconnect since, or a daemon that started in FAULT,
    # leaves start_control to check them
    loop, motors, _ = make_loop(motors_cls=ReversibleMotorBus)
    with loop:
        loop.load_policy(ScriptedPolicy(lambda n: [0, 0]), dataclasses.replace(INFO, reverse=(False, True)))
        motors.directions = (False, False)
        with pytest.raises(ModeError) as caught:
            loop.set_target(TARGET)
        assert caught.value.code == "model_mismatch"
        assert ("the model /m.pt was trained with the motors turning reverse = [false, true], they now turn "
                "[false, false]") in str(caught.value)
        assert loop.mode is Mode.IDLE and not motors.torque_enabled
        motors.directions = (False, True)
        assert loop.set_target(TARGET) is True and loop.mode is Mode.CONTROL
        loop.stop()
        loop.load_policy(ScriptedPolicy(lambda n: [0, 0]), INFO)  # a model that does not say fits either
        motors.directions = (True, True)
        assert loop.set_target(TARGET) is True


class RezeroedMotorBus(FakeMotorBus):
    """A fake bus whose motors' zeros can be moved (as `dnctl motors zero --write` between two daemon runs)."""

    zeros = (0.0, 0.0)

    @property
    def zero_offset_rad(self):
        return self.zeros


def test_control_with_the_motors_zeroed_elsewhere_than_the_model_was_trained_with_is_warned_of(caplog):
    # a proxy for where the rest reads 0 (a new horn zeroed at the same rest has another offset): said, not refused
    loop, motors, _ = make_loop(motors_cls=RezeroedMotorBus)
    with loop, caplog.at_level("WARNING", logger="dnctl.loop"):
        loop.load_policy(ScriptedPolicy(lambda n: [0, 0]), dataclasses.replace(INFO, zero_offset_rad=(0.0, -3.1416)))
        motors.zeros = (0.0, -1.5708)  # the second motor zeroed a quarter turn away since
        assert loop.set_target(TARGET) is True and loop.mode is Mode.CONTROL
        (warning,) = [r.getMessage() for r in caplog.records if "Homing Offset" in r.getMessage()]
        assert "are at [+0.000, -1.571] rad, the model was made with them at [+0.000, -3.142] rad" in warning
        loop.stop()
        caplog.clear()
        for zeros in ((0.01, -3.13), (0.0, 3.1416)):  # within 0.02 rad, or a whole turn apart: the same positions
            motors.zeros = zeros
            assert loop.set_target(TARGET) is True
            loop.stop()
        loop.load_policy(ScriptedPolicy(lambda n: [0, 0]), INFO)  # a model that does not say agrees with any
        motors.zeros = (1.0, 1.0)
        assert loop.set_target(TARGET) is True
    assert not [r for r in caplog.records if "Homing Offset" in r.getMessage()]


def test_a_model_loads_before_the_motors_have_told_their_directions():
    # a daemon that started in FAULT (the motors unplugged) still takes load-model; start_control checks then
    from daemon.assembly import hardware_spec
    from daemon.config import load_config

    class Unconnected(FakeMotorBus):
        @property
        def reverse(self):
            raise DeviceConnectionError("the motors' directions are read at connect(): connect first")

    loop, motors, _ = make_loop(motors_cls=Unconnected)
    spec = hardware_spec(loop, load_config(overrides=["sim.clock=lockstep"]))
    assert spec.reverse == () and spec.num_actuators == 2
    assert spec.zero_offset_rad == ()
    loop, motors, _ = make_loop(motors_cls=ReversibleMotorBus)
    motors.directions = (True, False)
    spec = hardware_spec(loop, load_config(overrides=["sim.clock=lockstep"]))
    assert spec.reverse == (True, False) and spec.zero_offset_rad == (0.0, 0.0)


def test_set_target_with_a_model_starts_control_and_switches_targets():
    loop, motors, sink = make_loop()
    policy = ScriptedPolicy(lambda n: [0.1, -0.1])
    with loop:
        loop.load_policy(policy, INFO)
        assert loop.set_target(TARGET) is True
        assert loop.mode is Mode.CONTROL and motors.torque_enabled
        loop.run(cycles=5)
        second = np.zeros((64, 64), np.uint8)
        second[10, 10] = 1
        assert loop.set_target(second) is True
        loop.run(cycles=1)
        assert loop.stop() == (Mode.CONTROL, Mode.IDLE)
        assert not motors.torque_enabled
    assert len(policy.targets) == 2 and policy.targets[1][10, 10] == 1
    assert policy.resets >= 1 and policy.calls == 6
    active = [r for r in sink.cycles if r.mode is Mode.CONTROL]
    assert len(active) == 6 and all(np.allclose(r.torque, [0.1, -0.1]) for r in active)
    assert active[0].output.loss_after == 0.5
    assert "mode" in sink.kinds() and "model" in sink.kinds() and "target" in sink.kinds()


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, np.inf], [0.1, 0.1, 0.1]])
def test_unsafe_commands_write_zero_and_fault(bad):
    loop, motors, sink = make_loop()
    writes = []
    original = motors._write
    motors._write = lambda torque: (writes.append(torque.copy()), original(torque))[1]
    with loop:
        loop.load_policy(ScriptedPolicy(lambda n: [0.1, 0.1] if n < 3 else bad), INFO)
        loop.set_target(TARGET)
        loop.run(cycles=5)
        assert loop.mode is Mode.FAULT and not motors.torque_enabled
        assert np.allclose(writes[-1], 0.0)
        assert loop.status().fault and "UnsafeCommand" in loop.status().fault
    assert [r.mode for r in sink.cycles[-2:]] == [Mode.FAULT, Mode.FAULT]
    assert "fault" in sink.kinds()


def test_a_stale_command_faults():
    clock = LockstepClock()
    loop, motors, _ = make_loop(clock, stale=0.1)
    policy = ScriptedPolicy(lambda n: (clock.advance(0.2) if n == 2 else None, [0.05, 0.05])[1])
    with loop:
        loop.load_policy(policy, INFO)
        loop.set_target(TARGET)
        loop.run(cycles=3)
        assert loop.mode is Mode.FAULT and "stale" in loop.status().fault


def test_commands_are_clamped_and_rate_limited_without_fault():
    loop, motors, sink = make_loop(rate_limit=0.05)
    with loop:
        loop.load_policy(ScriptedPolicy(lambda n: [10.0, -10.0]), INFO)
        loop.set_target(TARGET)
        loop.run(cycles=6)
        assert loop.mode is Mode.CONTROL
    torques = np.array([r.torque for r in sink.cycles])
    assert np.allclose(torques[:4, 0], [0.05, 0.10, 0.15, 0.20])
    assert np.allclose(torques[4:], [TAU, -TAU])
    assert np.all(np.abs(np.diff(torques, axis=0)) <= 0.05 + 1e-12)


def test_a_joint_past_its_limit_gets_no_outward_torque_and_past_the_margin_faults():
    """The fake bus is a frictionless double integrator: pushed at +0.2 Nm, joint 0 passes its 0.05 rad limit,
    coasts on with its torque withheld (joint 1 keeps its own command) and past 0.05 + 0.1 rad the loop
    faults with torque off."""
    from daemon.safety import PositionLimits

    limits = PositionLimits(low=np.array([-1.0, -1.0]), high=np.array([0.05, 1.0]), margin=0.1)
    loop, motors, sink = make_loop(position_limits=limits)
    with loop:
        loop.load_policy(ConstantPolicy([0.2, 0.02]), INFO)
        loop.set_target(TARGET)
        loop.run(cycles=120)
        assert loop.mode is Mode.FAULT and not motors.torque_enabled
        assert "PositionLimitExceeded: actuator 0" in loop.status().fault
    active = [r for r in sink.cycles if r.mode is Mode.CONTROL]
    pushed = [r for r in active if r.state.position[0] <= 0.05]
    coasting = [r for r in active if r.state.position[0] > 0.05]
    assert pushed and coasting and max(r.state.position[0] for r in coasting) <= 0.15
    assert all(r.torque.tolist() == [0.2, 0.02] for r in pushed)
    assert all(r.torque.tolist() == [0.0, 0.02] for r in coasting)


def test_a_limit_fault_from_a_held_reading_says_the_position_is_estimated():
    """A lost reply's position is extrapolated by the bus (JointState.held): the fault must not quote it as
    measured."""
    import dataclasses

    from daemon.safety import PositionLimits

    limits = PositionLimits(low=np.array([-1.0, -1.0]), high=np.array([0.05, 1.0]), margin=0.1)
    loop, motors, sink = make_loop(position_limits=limits)
    read = motors._read
    motors._read = lambda: dataclasses.replace(read(), held=True, held_joints=(0,))
    with loop:
        loop.load_policy(ConstantPolicy([0.2, 0.02]), INFO)
        loop.set_target(TARGET)
        loop.run(cycles=120)
        assert loop.mode is Mode.FAULT
        assert "actuator 0 is at about +0.1" in loop.status().fault and "(estimated: " in loop.status().fault


def test_after_a_limit_fault_status_shows_no_joints_and_from_idle_record_and_control_wait_for_the_joint():
    """The joint coasts on past its limit after the fault (the fake bus has no friction): status must not show
    the reading from before the fault as if live. reset_fault goes to IDLE (torque off: the camera can be
    used, and the joints are read and shown live while the joint is moved back by hand); while a joint is
    further out than the margin, status warns, and record and control are refused (their first cycle would
    fault), the recording never started."""
    from daemon.safety import PositionLimits

    limits = PositionLimits(low=np.array([-1.0, -1.0]), high=np.array([0.05, 1.0]), margin=0.1)
    loop, motors, sink = make_loop(position_limits=limits)
    with loop:
        loop.load_policy(ConstantPolicy([0.2, 0.0]), INFO)
        loop.set_target(TARGET)
        loop.run(cycles=120)
        assert loop.mode is Mode.FAULT and loop.status().state is None
        motors._velocity[:] = 0.0  # stopped by hand, out where it coasted to
        assert loop.reset_fault() is Mode.IDLE and loop.status().fault is None
        # before any cycle: the reset read the joints, so status shows them and a record is refused
        assert loop.status().state.position[0] > 0.15
        with pytest.raises(ModeError, match=r"record refused: actuator 0 is at"):
            loop.start_record(record_session(ListWriter()))
        loop.run(cycles=31)  # the warnings are checked once a second
        out = loop.status().state.position[0]
        assert out > 0.15
        warning, = loop.status().warnings
        assert warning.startswith("actuator 0 is more than 0.1 rad") and "record and control are refused" in warning
        with pytest.raises(ModeError, match=rf"control refused: actuator 0 is at \+{out:.3f} rad.*by hand first"):
            loop.set_target(TARGET)  # control starts from IDLE this way too
        motors._position[:] = 0.12  # moved back by hand: past the limit, within the margin
        loop.run(cycles=31)
        assert loop.status().state.position[0] == pytest.approx(0.12) and loop.status().warnings == ()

        motors._position[0] = -1.2  # moved out again, torque off
        loop.run(cycles=31)
        warning, = loop.status().warnings
        motors._position[0] = -1.3
        loop.run(cycles=31)
        assert loop.status().warnings == (warning,)  # no live figure in it: it changes with the condition only
        with pytest.raises(ModeError, match=r"control refused: actuator 0 is at -1\.300 rad.*by hand first"):
            loop.start_control()
        writer = ListWriter()
        with pytest.raises(ModeError, match=r"record refused: actuator 0 is at -1\.300 rad"):
            loop.start_record(record_session(writer))
        assert loop.mode is Mode.IDLE and not motors.torque_enabled and loop.status().recording is None
        motors._position[0] = -1.05
        loop.run(cycles=31)
        assert loop.status().warnings == ()
        loop.start_control()
        assert loop.mode is Mode.CONTROL


def test_a_policy_exception_faults_with_torque_off():
    loop, motors, _ = make_loop()

    def boom(n):
        raise RuntimeError("planner bug")

    with loop:
        loop.load_policy(ScriptedPolicy(boom), INFO)
        loop.set_target(TARGET)
        loop.run(cycles=2)
        assert loop.mode is Mode.FAULT and not motors.torque_enabled
        assert "planner bug" in loop.status().fault


class FlakyCamera(FakeCamera):
    broken = False

    def _read(self):
        if FlakyCamera.broken:
            raise DeviceConnectionError("camera unplugged")
        return super()._read()


def test_device_error_faults_and_reset_fault_recovers():
    loop, motors, sink = make_loop(camera_cls=FlakyCamera)
    try:
        with loop:
            loop.run(cycles=2)
            FlakyCamera.broken = True
            loop.run(cycles=2)
            assert loop.mode is Mode.FAULT and "unplugged" in loop.status().fault
            assert loop.percept is None
            assert loop.reset_fault() is Mode.IDLE  # reopening works; the next read fails again
            loop.run(cycles=1)
            assert loop.mode is Mode.FAULT
            FlakyCamera.broken = False
            assert loop.reset_fault() is Mode.IDLE
            loop.run(cycles=3)
            assert loop.mode is Mode.IDLE and loop.status().fault is None and loop.overruns == 0
    finally:
        FlakyCamera.broken = False
    assert [e.kind for e in sink.events].count("fault") == 2


def test_a_reset_fault_whose_first_read_fails_keeps_fault_with_the_reason():
    loop, motors, sink = make_loop(camera_cls=FlakyCamera)
    try:
        with loop:
            FlakyCamera.broken = True
            loop.run(cycles=1)
            assert loop.mode is Mode.FAULT
            FlakyCamera.broken = False
            read = motors._read
            motors._read = lambda: (_ for _ in ()).throw(DeviceConnectionError("motor 1: no status packet"))
            assert loop.reset_fault() is Mode.FAULT and "no status packet" in loop.status().fault
            motors._read = read
            assert loop.reset_fault() is Mode.IDLE and loop.status().state is not None
    finally:
        FlakyCamera.broken = False


class MotorsWhoseCloseRaises(FakeMotorBus):
    """The first disconnect raises a bare non-DeviceError, as a driver bug (or a library error it missed)."""
    raised = False

    def _disconnect(self):
        super()._disconnect()
        if not self.raised:
            self.raised = True
            raise RuntimeError("close failed in the driver")


def test_a_reset_fault_whose_disconnect_raises_keeps_fault_with_the_reason_and_the_next_one_recovers():
    loop, motors, _ = make_loop(camera_cls=FlakyCamera, motors_cls=MotorsWhoseCloseRaises)
    try:
        with loop:
            loop.run(cycles=1)
            FlakyCamera.broken = True
            loop.run(cycles=1)
            FlakyCamera.broken = False
            assert loop.mode is Mode.FAULT
            assert loop.reset_fault() is Mode.FAULT  # not an internal error of the command: FAULT, with why
            assert "RuntimeError: close failed in the driver" in loop.status().fault
            assert motors.raised and not motors.torque_enabled
            assert loop.camera.lifecycle is Lifecycle.DISCONNECTED  # closed although the motors' close raised
            assert loop.reset_fault() is Mode.IDLE
            loop.run(cycles=2)
            assert loop.mode is Mode.IDLE and loop.status().fault is None
    finally:
        FlakyCamera.broken = False


class SlowToReconnectCamera(FlakyCamera):
    clock: LockstepClock  # set by the test: each (re)opening takes 0.3 s of it, and fails while broken

    def _connect(self):
        self.clock.advance(0.3)  # a camera's first frame takes time, and so does looking for a missing one
        if FlakyCamera.broken:
            raise DeviceConnectionError("camera unplugged")
        super()._connect()


@pytest.mark.parametrize("still_unplugged", [False, True], ids=["reconnects", "still-unplugged"])
def test_a_reset_fault_command_taken_by_a_cycle_counts_no_overruns(still_unplugged):
    # The daemon's way: the command reaches the loop through the mailbox, inside a cycle; the time spent
    # reopening devices is on purpose, not missed deadlines (docs/protocol.md: the schedule restarts), and
    # so is a reconnect that fails: each retry against an unplugged device would otherwise add its seconds
    # to `overruns`. On the lockstep clock the count is exact.
    clock = SlowToReconnectCamera.clock = LockstepClock()
    loop, motors, sink = make_loop(clock=clock, camera_cls=SlowToReconnectCamera)
    try:
        with loop:
            loop.run(cycles=2)
            FlakyCamera.broken = True
            loop.run(cycles=2)
            assert loop.mode is Mode.FAULT
            FlakyCamera.broken = still_unplugged
            for attempt in range(2 if still_unplugged else 1):
                reset = loop.mailbox.post(loop.reset_fault)
                started = clock.now()
                loop.run(cycles=3)
                if still_unplugged:
                    assert reset.result(0) is Mode.FAULT and "unplugged" in loop.status().fault
                else:
                    assert reset.result(0) is Mode.IDLE and loop.mode is Mode.IDLE
                assert clock.now() - started >= 0.3  # the reconnect did take its time
            assert loop.overruns == 0
    finally:
        FlakyCamera.broken = False


class PolicyRecordingCamera(FlakyCamera):
    """Notes the scheduling policy each (re)connection ran under and that of the thread it starts, as a
    RealSense camera starts its grabber and librealsense its own threads."""
    seen: list = []

    def _connect(self):
        started = []
        helper = threading.Thread(target=lambda: started.append(os.sched_getscheduler(0)))
        helper.start()
        helper.join()
        PolicyRecordingCamera.seen.append((os.sched_getscheduler(0), started[0]))
        super()._connect()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux scheduling policies")
def test_reset_fault_reconnects_at_normal_priority_not_the_control_threads():
    # The control thread runs SCHED_FIFO; threads inherit their creator's policy, so devices reconnected on
    # it would start their threads at FIFO too. SCHED_IDLE stands in for FIFO: it needs no privilege.
    PolicyRecordingCamera.seen = []
    loop, motors, sink = make_loop(camera_cls=PolicyRecordingCamera)
    outcome = []

    def control_thread():
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        try:
            FlakyCamera.broken = True
            loop.run(cycles=2)
            FlakyCamera.broken = False
            outcome.append((loop.mode, loop.reset_fault(), os.sched_getscheduler(0)))
        finally:
            FlakyCamera.broken = False

    with loop:
        thread = threading.Thread(target=control_thread)
        thread.start()
        thread.join()
    assert outcome == [(Mode.FAULT, Mode.IDLE, os.SCHED_IDLE)]  # the control thread keeps its own policy
    assert PolicyRecordingCamera.seen[-1] == (os.SCHED_OTHER, os.SCHED_OTHER)


def test_at_normal_priority_returns_the_result_and_raises_the_error():
    from daemon.hygiene import at_normal_priority
    assert at_normal_priority(lambda: threading.current_thread().name) == "dnctl-connect"
    with pytest.raises(DeviceConnectionError, match="gone"):
        at_normal_priority(lambda: (_ for _ in ()).throw(DeviceConnectionError("gone")))


def test_a_control_command_in_control_keeps_the_torque_rate_limit():
    # `dnctl control` again while controlling: the torque is on, so the rate limit goes on from the last
    # command, not from zero (a drop from 0.2 to 0.05 Nm in one cycle).
    loop, motors, sink = make_loop(rate_limit=0.05)
    with loop:
        loop.load_policy(ScriptedPolicy(lambda n: [0.2, -0.2]), INFO)
        loop.set_target(TARGET)
        loop.run(cycles=6)
        loop.start_control()
        loop.run(cycles=2)
        loop.stop()
        loop.start_control()  # from torque off: the ramp starts at zero again
        loop.run(cycles=1)
    torques = np.array([r.torque for r in sink.cycles if r.torque_on])
    assert np.allclose(torques[3:8], [[TAU, -TAU]] * 5)
    assert np.max(np.abs(np.diff(torques[:8], axis=0))) <= 0.05 + 1e-12
    assert np.allclose(torques[-1], [0.05, -0.05])


def test_record_after_control_ramps_up_from_zero_torque():
    # RECORD turns torque on before its mode is set: the rate limit must still start from 0 Nm, not from the
    # last CONTROL command (0.2 Nm), or the first recorded torque jumps 0.15 Nm from torque off.
    loop, motors, sink = make_loop(rate_limit=0.05)
    with loop:
        loop.load_policy(ScriptedPolicy(lambda n: [0.2, -0.2]), INFO)
        loop.set_target(TARGET)
        loop.run(cycles=6)
        loop.stop()
        loop.run(cycles=1)
        loop.start_record(record_session(ListWriter(), total=5))
        loop.run(cycles=1)
    first = [r for r in sink.cycles if r.mode is Mode.RECORD][0]
    assert np.all(np.abs(first.torque) <= 0.05 + 1e-12)


def test_a_record_start_that_fails_after_torque_on_leaves_idle_with_torque_off():
    # Before, a failure after the mode was set (here an event sink) left RECORD's cycle and torque on with no
    # session: one random-torque command went out, then the loop faulted on the missing session.
    loop, motors, sink = make_loop()

    def refuse_record(event):
        if getattr(event, "new", None) == Mode.RECORD.value:
            raise RuntimeError("sink broke")

    loop._event_sinks = (*loop._event_sinks, refuse_record)
    with loop:
        loop.run(cycles=1)
        with pytest.raises(RuntimeError, match="sink broke"):
            loop.start_record(record_session(ListWriter(), total=5))
        assert loop.mode is Mode.IDLE and motors.lifecycle is Lifecycle.PASSIVE and not motors.torque_enabled
        loop.run(cycles=3)
        assert loop.mode is Mode.IDLE and all(r.mode is Mode.IDLE and not r.torque_on for r in sink.cycles)


class StalledCamera(FakeCamera):
    """Delivers one frame, then keeps returning it: a backend that does not notice its own stall."""

    def _read(self):
        if not hasattr(self, "_only"):
            self._only = super()._read()
        return self._only


def test_a_camera_whose_newest_frame_grows_old_is_a_fault_with_torque_off():
    loop, motors, sink = make_loop(rate_limit=0.0, camera_cls=StalledCamera)
    with loop:
        loop.load_policy(ScriptedPolicy(lambda n: [0.1, 0.1]), INFO)
        loop.set_target(TARGET)
        loop.run(cycles=10)  # 0.33 s: past max_frame_age_s 0.2
        assert loop.mode is Mode.FAULT and "camera stalled" in loop.status().fault
        assert not motors.torque_enabled
    assert any(r.torque_on for r in sink.cycles)  # it did control before the frame grew old


def test_reset_fault_outside_fault_is_refused():
    loop, _, _ = make_loop()
    with loop:
        with pytest.raises(ModeError):
            loop.reset_fault()


class ListWriter:
    def __init__(self, capacity=None):
        self.records, self.stopped, self.capacity, self.refused = [], False, capacity, 0

    def submit(self, record):
        if self.capacity is not None and len(self.records) >= self.capacity:
            self.refused += 1
            return False
        self.records.append(record)
        return True

    def failure(self):
        return ""

    def stop(self):
        self.stopped = True
        return RecordingSummary("/rec", len(self.records), self.refused, 0.0, 0, "")


def record_session(writer, total=45, wait=None):
    policy = RandomTorquePolicy(RandomTorque([0.2, 0.2], 0.1, seed=0))
    extra = {} if wait is None else {"before_submit": wait}
    return RecordSession("/tmp/x", total, policy, writer, lambda i, p, s, a: (i, a.torque.copy()),
                         progress_every=30, **extra)


class SlowClosingWriter(ListWriter):
    """stop() (flush and fsync, on the finisher thread) waits until the test lets it finish."""

    def __init__(self):
        super().__init__()
        self.release = threading.Event()

    def stop(self):
        self.release.wait(10)
        return super().stop()


def test_a_recording_being_closed_stays_in_status_until_last_recording_names_it():
    # `dnctl record` polls status: between the end of RECORD and the dataset closed, the recording must be
    # in one of the two, or the client thinks the daemon lost it.
    loop, motors, sink = make_loop()
    writer = SlowClosingWriter()
    with loop:
        loop.start_record(record_session(writer, total=300))
        loop.run(cycles=5)
        loop.stop()
        status = loop.status()
        assert loop.mode is Mode.IDLE and status.last_recording is None
        assert status.recording is not None and status.recording.closing and status.recording.path == "/tmp/x"
        writer.release.set()
        for thread in loop._finishers:
            thread.join(10)
        status = loop.status()
        assert status.recording is None and status.last_recording.path == "/tmp/x"
        assert status.last_recording.frames == 5 and not status.last_recording.complete


class StatusDuringTorqueOff(FakeMotorBus):
    """Takes a status snapshot while torque goes off, as the server thread can (a Dynamixel torque off is a
    bus write and a confirmation per motor, long enough for a `status` to come in)."""
    loop: ControlLoop
    seen: list

    def _deactivate(self):
        if self.loop.mode is Mode.RECORD:
            self.seen.append(self.loop.status())
        super()._deactivate()


def test_a_recording_is_in_status_while_its_torque_goes_off():
    loop, motors, sink = make_loop(motors_cls=StatusDuringTorqueOff)
    motors.loop, motors.seen = loop, []
    with loop:
        loop.start_record(record_session(ListWriter(), total=300))
        loop.run(cycles=5)
        loop.stop()
        for thread in loop._finishers:
            thread.join(10)
    assert len(motors.seen) == 1
    shown = motors.seen[0].recording
    assert shown is not None and shown.path == "/tmp/x" and shown.closing


def test_the_newest_recording_is_last_recording_whichever_closes_first():
    # A stopped recording may still be flushing when the next one starts and ends: last_recording is the
    # one that ended last, not the one whose dataset happened to close last.
    loop, motors, sink = make_loop()
    first, second = SlowClosingWriter(), SlowClosingWriter()

    def session(path, writer, total):
        policy = RandomTorquePolicy(RandomTorque([0.2, 0.2], 0.1, seed=0))
        return RecordSession(path, total, policy, writer, lambda i, p, s, a: i, progress_every=30)

    with loop:
        loop.start_record(session("/rec/A", first, 300))
        loop.run(cycles=5)
        loop.stop()  # A: closing
        loop.start_record(session("/rec/B", second, 3))
        loop.run(cycles=5)  # B: complete, closing too
        shown = loop.status().recording
        assert loop.mode is Mode.IDLE and shown.path == "/rec/B" and shown.closing
        second.release.set()
        loop._finishers[-1].join(10)  # B's dataset closed, A's not yet
        status = loop.status()
        assert status.last_recording.path == "/rec/B"
        assert status.recording.path == "/rec/A" and status.recording.closing  # A is still shown meanwhile
        first.release.set()
        for thread in loop._finishers:
            thread.join(10)
        loop.run(cycles=1)  # the RecordDone events
    status = loop.status()
    assert status.recording is None and status.last_recording.path == "/rec/B"
    assert status.last_recording.frames == 3 and status.last_recording.complete
    assert [r.path for r in status.recent_recordings] == ["/rec/A", "/rec/B"]  # A's client finds it there
    assert sorted(e.path for e in sink.events if e.kind == "record_done") == ["/rec/A", "/rec/B"]


class UnconfirmedTorqueOff(FakeMotorBus):
    """Torque goes off, but a motor does not confirm it (the Dynamixel bus raises then)."""
    fail = False

    def _deactivate(self):
        super()._deactivate()
        if self.fail:
            raise DeviceConnectionError("torque off not confirmed by motor(s) 2")


def test_a_stop_whose_torque_off_fails_faults_and_still_closes_the_recording():
    clock = LockstepClock()
    camera = FakeCamera(CameraConfig(type="fake"), clock=clock.now)
    motors = UnconfirmedTorqueOff(MotorsConfig(type="fake", ids=(1, 2), tau_max=TAU), clock=clock.now)
    sink = Recorder()
    loop = ControlLoop(clock=clock, camera=camera, motors=motors, perception=StubPerception(),
                       safety=SafetyFilter(motors.tau_max, 0.0, 0.5), period=PERIOD, chamfer=stub_chamfer,
                       max_frame_age_s=0.2, sinks=[sink.cycle], event_sinks=[sink.event])
    writer = ListWriter()
    with loop:
        loop.start_record(record_session(writer, total=300))
        loop.run(cycles=5)
        motors.fail = True
        with pytest.raises(DeviceConnectionError, match="not confirmed"):
            loop.stop()
        assert loop.mode is Mode.FAULT and "not confirmed" in loop.status().fault
        assert not motors.torque_enabled
        loop.run(cycles=3)
        assert loop.mode is Mode.FAULT
    assert writer.stopped and len(writer.records) == 5  # the dataset is closed and keeps its frames
    done = [e for e in sink.events if e.kind == "record_done"]
    assert len(done) == 1 and not done[0].complete and done[0].frames == 5


def test_a_recording_that_completes_with_a_torque_off_that_fails_publishes_one_fault():
    loop, motors, sink = make_loop(motors_cls=UnconfirmedTorqueOff)
    with loop:
        loop.start_record(record_session(ListWriter(), total=5))
        motors.fail = True
        loop.run(cycles=8)
        for thread in loop._finishers:
            thread.join(10)
        assert loop.mode is Mode.FAULT and "not confirmed" in loop.status().fault
    faults = [e for e in sink.events if e.kind == "fault"]
    assert len(faults) == 1 and "not confirmed" in faults[0].reason
    assert [e.kind for e in sink.events].count("record_done") == 1


def test_a_fault_whose_torque_off_is_not_confirmed_enters_fault_with_its_own_reason_and_runs_on():
    # The torque off is attempted before anything else; one that a motor does not confirm is logged (the
    # motor watchdog stops it), never raised out of the cycle, and the first fault stays the reason.
    loop, motors, sink = make_loop(motors_cls=UnconfirmedTorqueOff)

    def boom(n):
        raise RuntimeError("planner bug")

    with loop:
        loop.load_policy(ScriptedPolicy(boom), INFO)
        loop.set_target(TARGET)
        motors.fail = True
        assert loop.run(cycles=3) == 3
        assert loop.mode is Mode.FAULT and "planner bug" in loop.status().fault
        assert motors.lifecycle is Lifecycle.PASSIVE and not motors.torque_enabled
    faults = [e for e in sink.events if e.kind == "fault"]
    assert len(faults) == 1 and "planner bug" in faults[0].reason


def test_record_writes_exactly_the_frames_asked_for_then_idles():
    loop, motors, sink = make_loop()
    writer = ListWriter()
    with loop:
        loop.start_record(record_session(writer))
        assert motors.torque_enabled
        loop.run(until=lambda r: loop.mode is Mode.IDLE)
        loop.run(cycles=2)
        assert not motors.torque_enabled
    assert len(writer.records) == 45 and writer.stopped
    assert [i for i, _ in writer.records] == list(range(45))
    torques = np.array([a for _, a in writer.records])
    assert np.max(np.abs(torques)) <= 0.2 + 1e-9 and np.max(np.abs(np.diff(torques, axis=0))) <= 0.1 + 1e-9
    done = [e for e in sink.events if e.kind == "record_done"]
    assert len(done) == 1 and done[0].complete and done[0].frames == 45 and done[0].summary.frames == 45
    # on the wire the summary is a map (docs/protocol.md)
    assert event_message(done[0], 0, 0.0)["summary"] == {"path": "/rec", "frames": 45, "dropped": 0,
                                                         "duration_s": 0.0, "gaps": 0, "error": ""}
    assert [e.frames for e in sink.events if e.kind == "record_progress"] == [30, 45]
    assert loop.status().last_recording.complete


def test_a_held_motor_state_is_not_recorded_but_left_as_a_gap():
    import dataclasses
    loop, motors, sink = make_loop()
    read = motors._read
    reads = iter(range(10_000))
    motors._read = lambda: dataclasses.replace(read(), held=next(reads) % 3 == 2)  # every third reply lost
    writer = ListWriter()
    with loop:
        loop.start_record(record_session(writer, total=30))
        loop.run(until=lambda r: loop.mode is Mode.IDLE)
    slots = [i for i, _ in writer.records]
    assert len(set(slots)) == 20 and set(slots) < set(range(30))  # 10 of the 30 slots missing: gaps
    (done,) = [e for e in sink.events if e.kind == "record_done"]
    assert (done.frames, done.dropped, done.total) == (20, 10, 30)
    assert loop.status().last_recording.dropped == 10


class LaggingCamera(FakeCamera):
    """Every fourth read finds the frame the read before had: a camera whose frames arrive late."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.reads, self.last = 0, None

    def _read(self):
        self.reads += 1
        if self.last is None or self.reads % 4:
            self.last = super()._read()
        return self.last


def test_a_repeated_camera_frame_is_not_perceived_again_nor_recorded_and_moves_the_schedule():
    from daemon.loop import REPHASE_S
    loop, motors, sink = make_loop(camera_cls=LaggingCamera)
    perceived = []
    process = loop._perception.process
    loop._perception.process = lambda frame: perceived.append(frame.frame_number) or process(frame)
    writer = ListWriter()
    with loop:
        loop.start_record(record_session(writer, total=40))
        loop.run(until=lambda r: loop.mode is Mode.IDLE)
    assert len(perceived) == len(set(perceived))  # each frame perceived once
    repeats = loop.repeated_frames
    assert repeats >= 8 and loop.status().repeated_frames == repeats
    (done,) = [e for e in sink.events if e.kind == "record_done"]
    assert done.frames + done.dropped == 40 and done.dropped >= 8  # every repeat is a gap, not a record
    slots = [i for i, _ in writer.records]
    assert len(slots) == len(set(slots)) == done.frames
    # the deadlines: one period apart, and REPHASE_S more after each repeat
    times = np.array([r.time for r in sink.cycles])
    steps = np.round(np.diff(times) / 1e-4) * 1e-4
    assert set(np.round(steps, 4)) <= {round(PERIOD, 4), round(PERIOD + REPHASE_S, 4)}
    assert np.sum(np.isclose(np.diff(times), PERIOD + REPHASE_S, atol=1e-6)) >= 8


class DeliveringCamera(FakeCamera):
    """Frame k is captured at k periods (its timestamp) and readable ``latency`` later, as a real camera's
    frames are (USB transfer, the SDK, alignment); it says when (``received``)."""

    latency = 0.008

    def _read(self):
        k = int((self._clock() - self.latency) // PERIOD)
        return CameraFrame(np.zeros((480, 640, 3), np.uint8), None, k, k * PERIOD,
                           received=k * PERIOD + self.latency)


def test_cycles_are_phased_on_when_frames_arrive_so_each_reads_the_newest():
    # Phased on capture times, every deadline fell 1 ms after a capture, before that frame could be read:
    # each cycle used the frame before, 36 ms old at 8 ms of latency (one repeat, then rephased once).
    loop, motors, sink = make_loop(clock=LockstepClock(start=1.0), camera_cls=DeliveringCamera)
    with loop:
        loop.run(cycles=3)  # the daemon's warm-up
        sink.cycles.clear()
        loop.run(cycles=60)
    ages = np.array([r.time - r.percept.timestamp for r in sink.cycles])
    assert loop.repeated_frames == 0
    assert np.allclose(ages, DeliveringCamera.latency + 0.001, atol=1e-6)  # FRAME_MARGIN_S after arrival


def test_stop_ends_a_recording_early_and_keeps_what_was_written():
    loop, motors, sink = make_loop()
    writer = ListWriter()
    with loop:
        loop.start_record(record_session(writer, total=1000))
        loop.run(cycles=10)
        assert loop.stop() == (Mode.RECORD, Mode.IDLE)
        loop.run(cycles=1)
        with pytest.raises(ModeError):
            loop.start_control()
    assert writer.stopped and len(writer.records) == 10
    done = [e for e in sink.events if e.kind == "record_done"][0]
    assert not done.complete and done.frames == 10


def test_a_failed_writer_ends_the_recording_and_keeps_what_it_wrote(caplog):
    class FailingWriter(ListWriter):  # the disk fills after 5 frames
        def submit(self, record):
            return len(self.records) < 5 and super().submit(record)

        def failure(self):
            return "No space left on device" if len(self.records) >= 5 else ""

    loop, motors, sink = make_loop()
    writer = FailingWriter()
    with loop, caplog.at_level(logging.ERROR, logger="dnctl.loop"):
        loop.start_record(record_session(writer, total=1000))
        loop.run(cycles=20)
        assert loop.mode is Mode.IDLE and not motors.torque_enabled
    assert writer.stopped and len(writer.records) == 5
    assert [r.getMessage() for r in caplog.records] == ["recording /tmp/x stopped: No space left on device"]
    done = [e for e in sink.events if e.kind == "record_done"]
    assert len(done) == 1 and not done[0].complete and done[0].frames == 5


def test_record_done_reports_what_the_writer_wrote_not_what_it_accepted():
    class DiscardingWriter(ListWriter):  # accepts 5, then fails having written only 3 of them
        def submit(self, record):
            return len(self.records) < 5 and super().submit(record)

        def failure(self):
            return "I/O error" if len(self.records) >= 5 else ""

        def stop(self):
            self.stopped = True
            return RecordingSummary("/rec", 3, 3, 0.0, 0, "I/O error")

    loop, _, sink = make_loop()
    with loop:
        loop.start_record(record_session(DiscardingWriter(), total=1000))
        loop.run(cycles=20)
    (done,) = [e for e in sink.events if e.kind == "record_done"]
    assert (done.frames, done.dropped, done.summary.error) == (3, 3, "I/O error")
    last = loop.status().last_recording
    assert (last.frames, last.dropped, last.complete) == (3, 3, False)


def test_motors_that_refuse_torque_fault_the_loop_and_the_request_changes_nothing():
    from drivers.errors import MotorFault
    loop, motors, sink = make_loop()

    def refuse():
        raise MotorFault(2, "hardware error: overload")

    motors._activate = refuse
    policy = ScriptedPolicy(lambda n: [0.1, -0.1])
    with loop:
        loop.load_policy(policy, INFO)
        with pytest.raises(MotorFault, match="overload"):
            loop.set_target(TARGET)
        assert loop.mode is Mode.FAULT and "overload" in loop.status().fault
        assert not loop.status().has_target and "target" not in sink.kinds()  # the target was not taken
        assert not motors.torque_enabled and policy.calls == 0
        loop.reset_fault()
        writer = ListWriter()
        with pytest.raises(MotorFault):
            loop.start_record(record_session(writer, total=10))
        assert loop.mode is Mode.FAULT and loop.status().recording is None
        loop.run(cycles=3)
        assert writer.records == [] and loop.mode is Mode.FAULT


def test_record_refused_unless_idle():
    loop, _, _ = make_loop()
    with loop:
        loop.start_record(record_session(ListWriter(), total=100))
        with pytest.raises(ModeError):
            loop.start_record(record_session(ListWriter()))


def test_a_full_writer_drops_and_counts_unless_the_session_waits_before_submitting():
    loop, _, sink = make_loop()
    with loop:
        loop.start_record(record_session(ListWriter(capacity=5), total=10))
        loop.run(until=lambda r: loop.mode is Mode.IDLE)
    assert [e for e in sink.events if e.kind == "record_done"][0].dropped == 5

    writer = ListWriter(capacity=5)

    def wait_for_room():  # what a lockstep session does: wait (the writer drains), then submit
        if len(writer.records) >= writer.capacity:
            writer.capacity += 1

    loop, _, sink = make_loop()
    with loop:
        loop.start_record(record_session(writer, total=10, wait=wait_for_room))
        loop.run(until=lambda r: loop.mode is Mode.IDLE)
    assert len(writer.records) == 10
    assert [e for e in sink.events if e.kind == "record_done"][0].dropped == 0


def test_the_lockstep_wait_holds_while_the_writer_queue_is_full_and_gives_up_at_its_deadline(monkeypatch):
    """daemon.recording's waiter, the before_submit of a lockstep recording (RecordingFactory.create)."""
    from daemon import recording

    class DrainingRecorder:  # the queue is full for the first four looks, then one record is written
        looks = 0

        def status(self):
            self.looks += 1
            return SimpleNamespace(queued=4 if self.looks < 5 else 3)

    draining = DrainingRecorder()
    recording._waiter(draining, capacity=4)()
    assert draining.looks == 5  # it waited for room, and went on as soon as there was some
    looks = []

    class StuckRecorder:  # a writer that never drains
        def status(self):
            looks.append(time.monotonic())
            return SimpleNamespace(queued=4)

    monkeypatch.setattr(recording, "LOCKSTEP_WAIT_S", 0.05)
    waiting = threading.Thread(target=recording._waiter(StuckRecorder(), capacity=4), daemon=True)
    began = time.monotonic()
    waiting.start()
    waiting.join(30)  # generous: a waiter that never gave up fails here instead of hanging the suite
    assert not waiting.is_alive(), "the lockstep wait never gave up on a writer that does not drain"
    assert len(looks) >= 2 and looks[-1] - began >= 0.04  # it did wait, about to its deadline, then went on


def test_close_while_controlling_turns_torque_off(monkeypatch):
    loop, motors, _ = make_loop()
    loop.open()
    loop.load_policy(ConstantPolicy([0.1, 0.1]), INFO)
    loop.set_target(TARGET)
    loop.run(cycles=2)
    assert motors.torque_enabled
    loop.close()
    assert not motors.torque_enabled and motors.lifecycle.value == "disconnected"


def test_lockstep_paces_idle_in_real_time_and_runs_record_flat_out(monkeypatch):
    import daemon.loop as loop_module
    sleeps = []
    monkeypatch.setattr(loop_module.time, "sleep", lambda s: sleeps.append(s))
    loop, _, _ = make_loop()
    with loop:
        loop.run(cycles=5)
        idle_sleeps = len(sleeps)
        loop.start_record(record_session(ListWriter(), total=50))
        loop.run(cycles=40)
    assert idle_sleeps >= 3  # IDLE waits a real period per cycle
    assert len(sleeps) == idle_sleeps  # RECORD never sleeps in lockstep


def test_capture_background_needs_a_frame():
    loop, _, sink = make_loop()
    with loop:
        with pytest.raises(ModeError) as caught:
            loop.capture_background()
        assert caught.value.code == "no_frame"
        loop.run(cycles=1)
        frame = loop.capture_background()
        assert loop.perception.has_background and frame.frame_number >= 1
    assert "background" in sink.kinds()


def test_capture_background_is_refused_while_recording_or_controlling():
    # A recording's frames must all be perceived against one background (the one it saved at its start).
    loop, _, sink = make_loop()
    writer = ListWriter()
    with loop:
        loop.start_record(record_session(writer, total=300))
        loop.run(cycles=2)
        with pytest.raises(ModeError, match="needs IDLE; the daemon is in RECORD") as caught:
            loop.capture_background()
        assert caught.value.code == "bad_state" and not loop.perception.has_background
        loop.stop()
        loop.load_policy(ScriptedPolicy(lambda n: [0.0, 0.0]), INFO)
        loop.set_target(TARGET)
        loop.run(cycles=1)
        with pytest.raises(ModeError, match="in CONTROL"):
            loop.capture_background()
        loop.stop()
        loop.capture_background()
    assert sink.kinds().count("background") == 1


def test_the_assembled_sim_loop_faults_on_a_nan_policy_and_recovers():
    """build_loop (what the daemon, eval and the demo use) on the sim rod with the real perception."""
    from daemon.assembly import build_loop, make_clock
    from daemon.config import load_config

    config = load_config(overrides=["sim.clock=lockstep"])
    sink = Recorder()
    loop = build_loop(config, clock=make_clock(config), sinks=[sink.cycle], event_sinks=[sink.event])
    with loop:
        loop.run(cycles=5)
        assert loop.percept.binary.shape == (64, 64) and loop.percept.binary.any()
        loop.load_policy(ConstantPolicy([np.nan]), INFO)
        loop.set_target(loop.percept.binary)
        loop.run(cycles=3)
        assert loop.mode is Mode.FAULT and "non-finite" in loop.status().fault
        assert loop.motors.lifecycle.value == "passive"
        assert loop.reset_fault() is Mode.IDLE
        loop.run(cycles=3)
        assert loop.mode is Mode.IDLE and loop.percept is not None
    assert sink.cycles[4].chamfer is None and sink.cycles[5].mode is Mode.FAULT
    assert sink.cycles[-1].mode is Mode.IDLE and sink.cycles[-1].chamfer is not None
    assert [e.kind for e in sink.events].count("fault") == 1


@pytest.mark.parametrize("limit", [None, 0.1])
def test_the_assembled_sim_rod_is_held_at_its_position_limit(limit):
    """motors.position_max_rad reaches the safety filter of build_loop, and the sim's sign convention is the
    filter's: pushed at tau_max the rod rises past 0.3 rad without a limit, and hovers at a 0.1 rad one,
    torque off whenever it is above (gravity brings it back before the margin)."""
    from daemon.assembly import build_loop, make_clock
    from daemon.config import load_config

    overrides = ["sim.clock=lockstep"] + ([f"motors.position_max_rad=[{limit}]"] if limit else [])
    config = load_config(overrides=overrides)
    sink = Recorder()
    loop = build_loop(config, clock=make_clock(config), sinks=[sink.cycle])
    with loop:
        loop.run(cycles=2)
        loop.load_policy(ConstantPolicy([0.2]), INFO)
        loop.set_target(loop.percept.binary)
        loop.run(cycles=90)
        assert loop.mode is Mode.CONTROL
    active = [r for r in sink.cycles if r.mode is Mode.CONTROL]
    highest = max(r.state.position[0] for r in active)
    if limit is None:
        assert highest > 0.3 and all(r.torque[0] > 0.19 for r in active)
    else:
        assert limit - 0.05 < highest < limit + 0.3
        assert all(r.torque[0] == 0.0 for r in active if r.state.position[0] > limit)
        assert sum(r.torque[0] > 0.19 for r in active if r.state.position[0] <= limit) > 10


def test_the_assembled_loop_scales_flow_after_a_missed_camera_frame_to_one_period():
    """The flow of the first frame after a dropped one spans two loop periods; build_loop gives perception
    the loop's period, so the percept the policy plans on (and RECORD stores) is per period again."""
    from daemon.assembly import build_loop, make_clock
    from daemon.config import load_config
    from drivers.types import CameraFrame
    from tests.test_perception import camera_image

    config = load_config(overrides=["sim.clock=lockstep", "daemon.rate_hz=20"])
    loop = build_loop(config, clock=make_clock(config))
    first = CameraFrame(color=camera_image(disc=(30, 30, 8), seed=1), depth=None, frame_number=0, timestamp=1.0)
    moved = camera_image(disc=(34, 30, 8), seed=2)
    flows = []
    for periods in (1, 2):
        loop.perception.reset()
        loop.perception.process(first)
        percept = loop.perception.process(CameraFrame(color=moved, depth=None, frame_number=periods,
                                                      timestamp=1.0 + periods / 20))
        flows.append(float(percept.flow[0][percept.binary.astype(bool)].mean()))
    assert flows[1] == pytest.approx(flows[0] / 2, rel=1e-5) and flows[0] > 0.3
    # a camera slower than the loop (15 fps at 30 Hz): frames two loop periods apart are its usual spacing
    slow = build_loop(load_config(overrides=["sim.clock=lockstep", "camera.fps=15"]), clock=make_clock(config))
    slow.perception.process(first)
    percept = slow.perception.process(CameraFrame(color=moved, depth=None, frame_number=1, timestamp=1.0 + 2 / 30))
    assert float(percept.flow[0][percept.binary.astype(bool)].mean()) == pytest.approx(flows[0], rel=1e-5)


def test_lockstep_needs_simulated_devices():
    from daemon.assembly import make_clock
    from daemon.config import load_config
    from drivers.errors import ConfigError

    with pytest.raises(ConfigError, match="sim.clock"):
        make_clock(load_config(overrides=["sim.clock=lockstep", "motors.type=dynamixel"]))
    assert make_clock(load_config(overrides=["sim.clock=lockstep", "motors.type=fake", "camera.type=fake"])).is_virtual


def test_the_recording_ledger_keeps_the_last_ended_and_the_recent_closed_in_order():
    from daemon.recording import RECENT_RECORDINGS, RecordingLedger, RecordingResult

    ledger = RecordingLedger()
    a, b = object(), object()  # the sessions: the ledger only tells them apart
    order_a, order_b = ledger.ended(a), ledger.ended(b)
    assert ledger.closing() is b and ledger.last is None
    ledger.closed(order_b, b, RecordingResult("/b", 3, 0, True))
    assert ledger.closing() is a and ledger.last.path == "/b"
    ledger.closed(order_a, a, RecordingResult("/a", 9, 0, False))  # older, closed later: not the last one
    assert ledger.closing() is None and ledger.last.path == "/b"
    assert [r.path for r in ledger.recent] == ["/a", "/b"]
    for k in range(RECENT_RECORDINGS):
        session = object()
        ledger.closed(ledger.ended(session), session, RecordingResult(f"/{k}", 1, 0, True))
    assert len(ledger.recent) == RECENT_RECORDINGS and ledger.recent[0].path == f"/{RECENT_RECORDINGS - 1}"
    assert ledger.last.path == f"/{RECENT_RECORDINGS - 1}"


class FailingToCloseWriter(ListWriter):
    def stop(self):
        raise OSError(5, "Input/output error")


def test_a_writer_that_fails_to_close_leaves_the_sessions_counts_each_cycle_once():
    from types import SimpleNamespace

    session = record_session(FailingToCloseWriter(), total=3)
    applied = SimpleNamespace(torque=np.zeros(2))
    session.take(0, SimpleNamespace(frame_number=1), SimpleNamespace(held=False), applied)
    session.take(1, SimpleNamespace(frame_number=2), SimpleNamespace(held=True), applied)  # a lost reply
    session.take(2, SimpleNamespace(frame_number=3), SimpleNamespace(held=False), applied)
    result, summary = session.close(complete=True)
    assert (result.frames, result.dropped, result.complete) == (2, 1, False)  # 3 cycles: 2 written, 1 held
    assert "Input/output error" in summary.error


class ErrorOnCloseWriter(ListWriter):
    """Writes everything but reports an error in its summary (e.g. the final fsync failed)."""

    def stop(self):
        self.stopped = True
        return RecordingSummary("/rec", len(self.records), 0, 0.0, 0, "OSError: fsync failed")


def test_record_done_is_incomplete_when_the_writer_reports_an_error_as_status_says():
    loop, motors, sink = make_loop()
    with loop:
        loop.start_record(record_session(ErrorOnCloseWriter(), total=3))
        loop.run(cycles=5)
        for thread in loop._finishers:
            thread.join(10)
        loop.run(cycles=1)  # the RecordDone event
    done = [e for e in sink.events if e.kind == "record_done"]
    assert len(done) == 1 and done[0].frames == 3 and not done[0].complete
    assert done[0].summary.error == "OSError: fsync failed"
    assert loop.status().last_recording.complete is False
