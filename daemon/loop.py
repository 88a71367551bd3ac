"""The fixed-rate control loop: one code path for the daemon, `dnctl eval`, the demo and the tests.

Schedule: absolute deadlines on the injected Clock (``next += period``). A cycle that ends after the next
deadline skips the slots it missed and counts them in ``overruns`` (ros2_control's policy); it never runs
catch-up cycles. Each cycle: wait for the deadline, run the commands other threads posted (Mailbox), then
the mode's cycle function:

- IDLE:           read camera + motors, perception, chamfer to the target; torque off.
- RECORD/CONTROL: the same, then policy -> safety filter -> one motor write; RECORD also hands the frame
                  to the dataset writer.
- FAULT:          devices untouched; a heartbeat record only.

The cycle function, the pacing and the policy are chosen when the mode changes, never per cycle.

Camera phase: deadlines fall just after the time a frame became readable (``restart_schedule``; a real
camera delivers each frame some milliseconds after capture, so a phase on capture times would always read
the frame before the newest). Its clock drifts against ours and the delivery jitters, so a cycle can
still find the frame it already had. Such a repeat is not perceived again (the last percept stands: a second look
at the same image would report the object at rest), RECORD leaves a gap there instead of writing it
twice, it is counted (``repeated_frames``), and the schedule moves REPHASE_S later until frames are fresh
again.

Time in simulation (LockstepClock): RECORD and CONTROL run as fast as the machine allows (virtual time
jumps to each deadline); IDLE and FAULT are paced in real time (one cycle per real period), so an idle
simulated daemon does not burn a core while virtual time still advances one period per cycle.

Faults: a DeviceError, an UnsafeCommand from the safety filter or any other exception in a cycle turns the
torque off and enters FAULT with the reason published, and so does a device that cannot be opened at
``open()``; ``reset_fault()`` reopens the devices and clears the faults the motors latch. From IDLE, RECORD
and CONTROL are refused while a joint is further past its position limit than the margin (their first
cycle would fault; IDLE shows the joints live and warns meanwhile). ``close()``
(every way out: stop, signals, exceptions) ends any recording and leaves every device disconnected.

Threads: every method that changes state runs on the control thread (through the Mailbox in the daemon,
directly in-process); ``status()`` and ``post_event()`` may be called from any thread.
"""
from __future__ import annotations

import logging
import math
import queue
import threading
import time
from typing import Any, Callable, Optional, Sequence

import numpy as np

from daemon.health import HealthWatch
from daemon.hygiene import at_normal_priority, normal_priority
from daemon.machine import steal_s
from daemon.mailbox import Mailbox
from daemon.overruns import OverrunReporter
from daemon.policy import ControlPolicy, Policy
from daemon.protocol import ErrorCode, ProtocolError
from daemon.recording import RecordingLedger, RecordSession
from daemon.loop_values import (
    FAULT_HINT, TRANSITIONS, BackgroundCaptured, CycleRecord, CycleTiming, Event, Faulted, Heartbeat, Mode,
    ModeChanged, ModelLoaded, RecordDone, RecordProgress, TargetSet, back_to_idle_hint,
)
from daemon.safety import SafetyFilter, UnsafeCommand
from daemon.status import LoopStatus, ModelInfo
from daemon.timing_window import TimingWindow
from drivers.base import Camera, Lifecycle, MotorBus
from drivers.clock import Clock
from drivers.config import describe_reverse, zeros_agree, zeros_warning
from drivers.errors import DeviceError, DeviceTimeoutError

log = logging.getLogger("dnctl.loop")

# Deadlines fall this long after a frame became readable (see restart_schedule).
FRAME_MARGIN_S = 0.001
# A cycle that found the frame it already had moves the schedule this much later (the module docstring).
REPHASE_S = 0.002
# reset_fault may block the control thread this long (a camera's first frame can take 10 s, motor reboots
# seconds) before the heartbeat, and with it the systemd watchdog, counts the loop as stalled.
RESET_FAULT_MAX_S = 30.0
_tick = time.perf_counter  # work durations: real time, whatever the loop clock
_thread_cpu = time.thread_time  # this thread's CPU time (excludes hypervisor steal): tells stalls from work


class ModeError(ProtocolError):
    """A command is not allowed in the current mode. ``code`` is the protocol error code."""

    def __init__(self, message: str, code: str = ErrorCode.BAD_STATE):
        super().__init__(code, message)


def fault_reason(error: BaseException, when: str = "") -> str:
    """The fault text of ``error``: its type, then what it says ("PositionLimitExceeded: actuator 0 ...";
    with ``when``, "DeviceConnectionError at start-up: ...")."""
    return f"{type(error).__name__}{' ' + when if when else ''}: {error}"


class ControlLoop:
    """See the module docstring. Constructors do no I/O: ``open()`` connects the devices.

    clock: drivers.clock.Clock. camera, motors: unconnected devices. perception: model.perception
    Perception (process(frame) -> Percept). period: s. chamfer(a, b) -> float px (model.perception.chamfer).
    max_frame_age_s: the newest frame may be at most this old (a camera stall -> FAULT); a repeated frame
    is counted in ``repeated_frames``, not perceived again.
    sinks: called with every CycleRecord; event_sinks: with every Event (control thread).
    """

    def __init__(self, *, clock: Clock, camera: Camera, motors: MotorBus, perception, safety: SafetyFilter,
                 period: float, chamfer: Callable[[Any, Any], float], max_frame_age_s: float,
                 sinks: Sequence[Callable[[CycleRecord], None]] = (),
                 event_sinks: Sequence[Callable[[Event], None]] = ()):
        self._clock = clock
        self._camera = camera
        self._motors = motors
        self._perception = perception
        self._safety = safety
        self._period = float(period)
        self._chamfer = chamfer
        self._max_frame_age_s = float(max_frame_age_s)
        self._sinks = tuple(sinks)
        self._event_sinks = tuple(event_sinks)
        self.mailbox = Mailbox()
        self.heartbeat = Heartbeat()
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        self._timing = TimingWindow()
        self._finishers: list[threading.Thread] = []
        self._ledger = RecordingLedger()  # the recordings ended: closing, closed
        self._mode = Mode.IDLE
        self._fault: Optional[str] = None
        # Per mode: the cycle, and what follows the motor write (RECORD hands the frame to the writer).
        self._cycles = {Mode.IDLE: self._cycle_idle, Mode.RECORD: self._cycle_active,
                        Mode.CONTROL: self._cycle_active, Mode.FAULT: self._cycle_fault}
        self._afters = {Mode.IDLE: self._after_nothing, Mode.RECORD: self._after_record,
                        Mode.CONTROL: self._after_nothing, Mode.FAULT: self._after_nothing}
        self._cycle = self._cycles[Mode.IDLE]
        self._after_write = self._afters[Mode.IDLE]
        self._pace = self._pace_for(Mode.IDLE)
        self._policy: Optional[Policy] = None
        self._control_policy: Optional[ControlPolicy] = None
        self._model: Optional[ModelInfo] = None
        self._recording: Optional[RecordSession] = None
        self._target: Optional[np.ndarray] = None
        self._frame = None
        self._percept = None
        self._state = None
        self._index = 0
        self._overruns = 0
        self._repeated = False  # this cycle's frame is the one the last cycle had
        self._rescheduled = False  # restart_schedule ran during this cycle
        self._repeated_frames = 0
        self._next_deadline = 0.0
        self._started_cpu = 0.0
        self._overrun_reporter = OverrunReporter()
        self._model_warnings: tuple[str, ...] = ()  # what load_policy was told about the loaded model
        self._health = HealthWatch((camera.warnings, motors.warnings, self._joint_warnings,
                                    lambda: self._model_warnings),
                                   every=round(1.0 / self._period), emit=self._emit)
        self._steal_at_open = steal_s()
        self._idle_real_next = 0.0
        self._zero = np.zeros(motors.num_actuators)
        self._zero.setflags(write=False)

    # --- properties (any thread) --------------------------------------------------------------------
    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def clock(self) -> Clock:
        return self._clock

    @property
    def overruns(self) -> int:
        return self._overruns

    @property
    def repeated_frames(self) -> int:
        """Cycles that found the camera frame the cycle before had (see the module docstring)."""
        return self._repeated_frames

    @property
    def index(self) -> int:
        return self._index

    @property
    def camera(self) -> Camera:
        return self._camera

    @property
    def motors(self) -> MotorBus:
        return self._motors

    @property
    def perception(self):
        return self._perception

    @property
    def percept(self):
        """The newest Percept (None before the first frame and after a fault)."""
        return self._percept

    @property
    def target(self) -> Optional[np.ndarray]:
        return self._target

    def status(self) -> LoopStatus:
        rate, lateness, total = self._timing.summary()
        # In this order: an ending recording is in the ledger before _recording is cleared, and the ledger
        # lists it as closed before it stops listing it as closing (RecordingLedger).
        recording, closing = self._recording, self._ledger.closing()
        shown = (recording.status() if recording is not None
                 else closing.status(closing=True) if closing is not None else None)
        return LoopStatus(
            mode=self._mode, fault=self._fault, cycle=self._index, time=self._clock.now(),
            overruns=self._overruns, repeated_frames=self._repeated_frames, commands=self.mailbox.posted,
            measured_hz=rate, lateness_ms_p99=lateness, cycle_ms_p99=total, steal_s=steal_s() - self._steal_at_open,
            has_background=bool(self._perception.has_background), has_target=self._target is not None,
            model=self._model, recording=shown,
            last_recording=self._ledger.last, recent_recordings=self._ledger.recent, state=self._state,
            camera_diagnostics=self._camera.diagnostics(), motors_diagnostics=self._motors.diagnostics(),
            warnings=self._health.current)

    def post_event(self, event: Event) -> None:
        """Any thread: publish ``event`` from the control thread at the start of the next cycle."""
        self._events.put(event)

    # --- lifecycle ----------------------------------------------------------------------------------
    def open(self) -> None:
        """Connect the devices (torque off) and start in IDLE. A device that cannot be opened (a DeviceError:
        unplugged, not found, not answering) starts the loop in FAULT with the reason instead, as if it had
        been lost later: a service must not die of a loose cable; ``reset_fault`` connects again."""
        try:
            self._camera.connect()
            self._camera.activate()
            self._motors.connect()
        except DeviceError as error:
            self._motors.disconnect()
            self._camera.disconnect()
            self._enter_fault(error, "at start-up")
        except BaseException:
            self._camera.disconnect()
            raise
        self._overrun_reporter.open()
        self._steal_at_open = steal_s()

    def close(self) -> None:
        """Torque off, end any recording (its dataset closed and readable), disconnect everything."""
        try:
            if self._recording is not None:
                self._end_recording(complete=False, asynchronous=False)
            if self._mode is Mode.CONTROL:
                self._set_mode(Mode.IDLE, "loop closed")
        finally:
            try:
                self._motors.disconnect()
            finally:
                self._camera.disconnect()
                for thread in self._finishers:
                    thread.join()
                self._drain_events()
                self._overrun_reporter.close()

    def __enter__(self) -> "ControlLoop":
        self.open()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # --- running ------------------------------------------------------------------------------------
    def run(self, cycles: Optional[int] = None, until: Optional[Callable[[CycleRecord], bool]] = None,
            stop: Optional[threading.Event] = None) -> int:
        """Run cycles until ``cycles`` have run, ``until(record)`` is true, or ``stop`` is set.
        The schedule starts at the call (``restart_schedule``: the first deadline is now without a camera
        frame yet, else the next one phase-locked to the camera). Returns the number of cycles run."""
        self.restart_schedule()
        count = 0
        while (cycles is None or count < cycles) and not (stop is not None and stop.is_set()):
            record = self.step()
            count += 1
            if until is not None and until(record):
                break
        return count

    def restart_schedule(self) -> None:
        """Anchor the schedule at now (nothing counts as missed), phase-locked to the camera: deadlines fall
        FRAME_MARGIN_S after the time a frame became readable (``CameraFrame.received``, or its capture time
        where the backend gives none), the first one after the newest frame's (which this loop has already
        seen), so each cycle reads the frame that has just arrived, neither the previous one again nor, locked
        to capture times, always the one before the newest."""
        now = self._clock.now()
        frame = self._frame
        self._rescheduled = True  # a cycle running now (a command it took) must not count this as missed
        if frame is None:
            self._next_deadline = now
        else:
            phase = (frame.timestamp if frame.received is None else frame.received) + FRAME_MARGIN_S
            self._next_deadline = phase + max(1, math.ceil((now - phase) / self._period)) * self._period
        self._idle_real_next = time.monotonic()

    def step(self) -> CycleRecord:
        """One cycle: wait for its deadline, take posted commands, run the mode's cycle, publish.

        Lateness is measured on the loop clock (0 in lockstep); the work durations in CycleTiming on the
        real performance counter, in every mode, since they are what the machine spent."""
        deadline = self._next_deadline
        self._pace(deadline)
        lateness = self._clock.now() - deadline
        started = _tick()
        self._started_cpu = _thread_cpu()
        self._overrun_reporter.cycle_started()
        self._rescheduled = False
        self.mailbox.drain()
        self._drain_events()
        try:
            record = self._cycle(deadline, lateness, started)
        except UnsafeCommand as error:
            self._write_zero()
            record = self._fault_cycle(deadline, lateness, started, error)
        except DeviceError as error:
            record = self._fault_cycle(deadline, lateness, started, error)
        except Exception as error:  # a bug must not leave torque on: fault (torque off first), log the traceback
            mode = self._mode
            record = self._fault_cycle(deadline, lateness, started, error)
            log.exception("unexpected error in a %s cycle", mode.value)
        for sink in self._sinks:
            sink(record)
        self._health.check(self._index)  # after the write: it never delays a command
        self._index += 1
        end = self._clock.now()
        finished = time.monotonic()
        self._timing.add(record.timing.lateness, record.timing.total, finished)
        self.heartbeat.beat(finished)
        following = deadline + self._period + (REPHASE_S if self._repeated else 0.0)
        self._repeated = False
        if self._rescheduled:  # a command restarted the schedule (reset_fault reopens devices on purpose)
            following = self._next_deadline
        elif end >= following:  # overrun: skip the missed slots, never catch up
            missed = int((end - following) // self._period) + 1
            self._overruns += missed
            following += missed * self._period
            self._overrun_reporter.report(record.timing, _tick() - started, missed, self._overruns, finished)
        self._next_deadline = following
        return record

    # --- pacing -------------------------------------------------------------------------------------
    def _pace_for(self, mode: Mode) -> Callable[[float], None]:
        if self._clock.is_virtual and mode in (Mode.IDLE, Mode.FAULT):
            return self._pace_virtual_in_real_time
        return self._clock.sleep_until

    def _pace_virtual_in_real_time(self, deadline: float) -> None:
        self._idle_real_next = max(self._idle_real_next + self._period, time.monotonic())
        delay = self._idle_real_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self._clock.sleep_until(deadline)

    # --- cycles -------------------------------------------------------------------------------------
    def _sense(self):
        frame = self._camera.read()
        now = self._clock.now()
        if frame.age(now) > self._max_frame_age_s:
            raise DeviceTimeoutError(f"camera: the newest frame is {frame.age(now):.3f} s old "
                                     f"(limit {self._max_frame_age_s:g} s): the camera stalled")
        state = self._motors.read()
        read_done = _tick()
        last = self._frame
        self._repeated = (last is not None and self._percept is not None
                          and frame.frame_number == last.frame_number)
        if self._repeated:
            self._repeated_frames += 1
            percept = self._percept
        else:
            percept = self._perception.process(frame)
        self._frame, self._percept, self._state = frame, percept, state
        return state, percept, read_done

    def _score(self, percept) -> Optional[float]:
        target = self._target
        return None if target is None else self._chamfer(percept.binary, target)

    def _cycle_idle(self, deadline: float, lateness: float, started: float) -> CycleRecord:
        state, percept, read_done = self._sense()
        chamfer = self._score(percept)
        done, done_cpu = _tick(), _thread_cpu()
        timing = CycleTiming(lateness=lateness, read=read_done - started, perception=done - read_done, plan=0.0,
                             write=0.0, total=done - started, cpu=done_cpu - self._started_cpu)
        return CycleRecord(index=self._index, time=deadline, mode=self._mode, state=state, percept=percept,
                           torque=self._zero, torque_on=False, output=None, chamfer=chamfer, target=self._target,
                           overruns=self._overruns, timing=timing)

    def _cycle_active(self, deadline: float, lateness: float, started: float) -> CycleRecord:
        mode = self._mode  # RECORD may end (-> IDLE) inside this cycle
        state, percept, read_done = self._sense()
        perceived = _tick()
        output = self._policy.act(percept, state)
        planned = _tick()
        torque = self._safety.filter(output.torque, state.position, percept.timestamp, self._clock.now(),
                                     state.held_joints)
        applied = self._motors.write(torque)
        written, written_cpu = _tick(), _thread_cpu()
        chamfer = self._score(percept)
        self._after_write(deadline, percept, state, applied)
        timing = CycleTiming(lateness=lateness, read=read_done - started, perception=perceived - read_done,
                             plan=planned - perceived, write=written - planned, total=written - started,
                             cpu=written_cpu - self._started_cpu)
        return CycleRecord(index=self._index, time=deadline, mode=mode, state=state, percept=percept,
                           torque=applied.torque, torque_on=True, output=output, chamfer=chamfer,
                           target=self._target, overruns=self._overruns, timing=timing)

    def _cycle_fault(self, deadline: float, lateness: float, started: float) -> CycleRecord:
        timing = CycleTiming(lateness=lateness, read=0.0, perception=0.0, plan=0.0, write=0.0,
                             total=_tick() - started, cpu=_thread_cpu() - self._started_cpu)
        return CycleRecord(index=self._index, time=deadline, mode=Mode.FAULT, state=None, percept=None,
                           torque=self._zero, torque_on=False, output=None, chamfer=None, target=self._target,
                           overruns=self._overruns, timing=timing)

    def _after_nothing(self, deadline, percept, state, applied) -> None:
        pass

    def _after_record(self, deadline, percept, state, applied) -> None:
        session = self._recording
        slot = round((deadline - session.start_time) / self._period)  # a skipped slot shows as a gap
        failure = session.take(slot, percept, state, applied)
        if failure:  # a dead writer would drop every frame: end the recording, keep what is written
            self._end_recording(complete=False, asynchronous=True)  # IDLE: torque off, then the log
            log.error("recording %s stopped: %s", session.path, failure)
            return
        if session.progress_due:
            self._emit(RecordProgress(path=session.path, frames=session.frames, total=session.total,
                                      dropped=session.dropped))
        if session.done:
            self._end_recording(complete=True, asynchronous=True)

    def _fault_cycle(self, deadline: float, lateness: float, started: float, error: Exception) -> CycleRecord:
        # A FAULT cycle touches no device, so an error while in FAULT was raised after the cycle entered it
        # (a failed torque off enters FAULT, then re-raises for its caller): it is published once.
        if self._mode is not Mode.FAULT:
            self._enter_fault(error)
        return self._cycle_fault(deadline, lateness, started)

    def _write_zero(self) -> None:
        try:
            self._motors.write(self._zero)
        except Exception:  # the fault that follows turns torque off regardless
            log.exception("zero-torque write after an unsafe command failed")

    # --- mode changes (control thread) --------------------------------------------------------------
    def _set_mode(self, mode: Mode, reason: str) -> None:
        """Switch the cycle function, pacing and torque for ``mode``; publish the change."""
        old = self._mode
        if mode not in TRANSITIONS[old]:
            raise ModeError(f"cannot go from {old.value} to {mode.value}")
        torque_on = mode in (Mode.RECORD, Mode.CONTROL)
        if torque_on:
            self._activate_motors()
        else:
            self._deactivate_motors()
        self._install(mode)
        if mode is not old:
            log.info("mode %s -> %s (%s)", old.value, mode.value, reason)
            self._emit(ModeChanged(old.value, mode.value, reason))

    def _install(self, mode: Mode) -> None:
        """The mode, its cycle function, after-write step and pacing (torque is the caller's)."""
        self._mode = mode
        self._cycle = self._cycles[mode]
        self._after_write = self._afters[mode]
        self._pace = self._pace_for(mode)

    def _activate_motors(self) -> None:
        """Torque on (PASSIVE -> ACTIVE). Motors that refuse are a device fault like any other: FAULT, and the
        error goes on to the command that asked for torque."""
        if self._motors.lifecycle is not Lifecycle.PASSIVE:
            return
        try:
            self._motors.activate()
        except DeviceError as error:
            self._enter_fault(error)
            raise
        # From torque off, whichever command asked (record activates before its mode is set): the rate limit
        # ramps up from 0 Nm, not from the last command of an earlier run.
        self._safety.reset()

    def _deactivate_motors(self) -> None:
        """Torque off (ACTIVE -> PASSIVE; the bus is PASSIVE afterwards even if it raises). A motor that does not
        confirm it is a device fault: FAULT, and the error goes on to the command that asked."""
        try:
            self._motors.deactivate()
        except DeviceError as error:
            self._enter_fault(error)
            raise

    def _enter_fault(self, error: BaseException, when: str = "") -> None:
        """FAULT for ``error`` (its reason: fault_reason; ``when``: where it came, as "at start-up")."""
        reason, error_type = fault_reason(error, when), type(error).__name__
        self._fault = reason
        self._percept = self._state = None  # FAULT reads no device: status shows no stale joints or image
        try:  # torque off before anything that can be slow (a log write waits for journald)
            self._motors.deactivate()  # ends PASSIVE even if the hook raises
        except Exception:
            log.exception("torque off during the fault failed (the motor watchdog stops the motors)")
        log.error("FAULT: %s", reason)
        if self._recording is not None:
            self._end_recording(complete=False, asynchronous=True, next_mode=None)
        self._emit(Faulted(reason, error_type))
        self._set_mode(Mode.FAULT, reason)

    def _end_recording(self, complete: bool, asynchronous: bool, next_mode: Optional[Mode] = Mode.IDLE) -> None:
        session = self._recording
        order = self._ledger.ended(session)  # status shows it as closing from now on, through the torque off
        self._recording = None
        try:
            if next_mode is not None:
                self._set_mode(next_mode, "recording complete" if complete else "recording stopped")
        finally:  # a torque off that failed (now FAULT) still closes the dataset
            self._finish_recording(order, session, complete, asynchronous)

    def _finish_recording(self, order: int, session: RecordSession, complete: bool, asynchronous: bool) -> None:
        """Close ``session``'s dataset (on its own thread if ``asynchronous``); then it is ``last_recording``
        unless a recording that ended after it (a higher ``order``) closed first."""
        def finish():
            if asynchronous:
                normal_priority()  # started by the control thread: do not inherit its SCHED_FIFO
            result, summary = session.close(complete)
            self._ledger.closed(order, session, result)
            self.post_event(RecordDone(path=session.path, frames=result.frames, total=session.total,
                                       dropped=result.dropped, complete=result.complete, summary=summary))

        if asynchronous:  # closing a dataset flushes and fsyncs: never on the control thread
            thread = threading.Thread(target=finish, name="dnctl-record-finish")
            self._finishers = [t for t in self._finishers if t.is_alive()] + [thread]
            thread.start()
        else:
            finish()

    # --- commands (control thread) ------------------------------------------------------------------
    def start_record(self, session: RecordSession) -> None:
        if self._mode is not Mode.IDLE:
            raise ModeError(f"record needs IDLE; the daemon is in {self._mode.value} (stop it first)")
        self._refuse_joints_beyond_margin("record")
        self._activate_motors()  # before the session is installed: a refusal leaves no recording behind
        previous_policy = self._policy
        try:
            session.policy.reset()
            session.start_time = self._next_deadline  # this cycle's deadline: commands run at its start
            self._policy = session.policy
            self._recording = session
            self._set_mode(Mode.RECORD, f"recording {session.total} frames to {session.path}")
        except BaseException:  # all of it undone, torque off: never RECORD's torque without its session
            self._recording, self._policy = None, previous_policy
            self._install(Mode.IDLE)
            self._deactivate_motors()
            raise

    def load_policy(self, policy: ControlPolicy, info: ModelInfo, warnings: tuple[str, ...] = ()) -> None:
        """Install the control policy (a loaded model); it takes over at once when in CONTROL, a new episode
        for it, else its episode begins at the next start_control. (Reset once per episode: each reset
        draws the next planner seed, so a reset here as well made episode e of `dnctl eval` draw seed e + 1.)
        ``warnings``: what status and the health event say about the model while it is loaded."""
        if self._target is not None:
            policy.set_target(self._target)
        if self._mode is Mode.CONTROL:
            policy.reset()  # before it is installed: one that fails leaves the running policy and its status
        self._control_policy, self._model, self._model_warnings = policy, info, tuple(warnings)
        if self._mode is Mode.CONTROL:
            self._policy = policy
        self._emit(ModelLoaded(info.path, info.horizon))

    def set_target(self, mask: np.ndarray) -> bool:
        """Store the (S, S) {0, 1} target; with a control policy and in IDLE or CONTROL, control toward
        it (at once). Returns whether control is running toward it."""
        mask = np.array(mask, dtype=np.uint8)
        mask.setflags(write=False)
        previous = self._target
        if self._control_policy is not None:
            self._control_policy.set_target(mask)  # first: a target it refuses changes nothing
        self._target = mask
        try:
            controlling = self._control_toward_target()
        except BaseException:  # e.g. the motors refuse torque: a refused request changes nothing
            self._target = previous
            if previous is not None and self._control_policy is not None:
                self._control_policy.set_target(previous)
            raise
        self._emit(TargetSet(int(mask.sum())))
        return controlling

    def _control_toward_target(self) -> bool:
        if self._control_policy is None:
            return False
        if self._mode is Mode.CONTROL:
            return True
        if self._mode is Mode.IDLE:
            self.start_control()
            return True
        return False

    def start_control(self) -> None:
        if self._control_policy is None:
            raise ModeError("control needs a model: load one first (`dnctl load-model FILE.pt`, request load_model)",
                            code=ErrorCode.NO_MODEL)
        if self._target is None:
            raise ModeError("control needs a target: set one first (`dnctl set-target FILE.png`, request set_target)",
                            code=ErrorCode.NO_TARGET)
        if self._mode not in (Mode.IDLE, Mode.CONTROL):
            raise ModeError(f"control needs IDLE; the daemon is in {self._mode.value}"
                            + back_to_idle_hint(self._mode))
        if self._mode is Mode.IDLE:
            self._refuse_joints_beyond_margin("control")
            self._refuse_a_model_of_other_joints()
            self._control_policy.reset()
        self._policy = self._control_policy
        self._set_mode(Mode.CONTROL, "control toward the target")

    def _refuse_a_model_of_other_joints(self) -> None:
        # load_model checked the directions of the motors it found; a reconnect since (reset_fault) reads them
        # afresh, and a daemon that started in FAULT had none to check. A model that does not say them fits
        # any. A model of other zeros is only said (drivers.config.zeros_warning).
        if self._model is None:
            return
        trained = self._model.reverse
        now = tuple(self._motors.reverse)
        if trained and now != trained:
            raise ModeError(f"control refused: the model {self._model.path} was trained with the motors turning "
                            f"reverse = {describe_reverse(trained)}, they now turn {describe_reverse(now)} "
                            "(motors.reverse, Drive Mode bit 0): load a model of these directions",
                            code=ErrorCode.MODEL_MISMATCH)
        zeros = tuple(self._motors.zero_offset_rad)  # load_model warned of what it found; a reconnect reads anew
        if not zeros_agree(self._model.zero_offset_rad, zeros):
            log.warning("control with %s: %s", self._model.path,
                        zeros_warning("the model", self._model.zero_offset_rad, zeros))

    def _refuse_joints_beyond_margin(self, command: str) -> None:
        # A joint moved (by hand, torque off) further past its limit than the margin: the first cycle with
        # torque would fault at once, and a recording would end with nothing in it.
        state = self._state
        where = (None if state is None
                 else self._safety.position_limits.beyond_margin(state.position, estimated=state.held_joints))
        if where is not None:
            raise ModeError(f"{command} refused: {where}. Move it back into the range by hand first")

    def _joint_warnings(self) -> tuple[str, ...]:
        # In IDLE only: while torque is on the safety filter logs its own withholding, and a fault says why.
        state = self._state
        if self._mode is not Mode.IDLE or state is None:
            return ()
        where = self._safety.position_limits.beyond_margin(state.position, with_position=False)  # a stable text
        return () if where is None else (f"{where}: record and control are refused until it is moved back",)

    def stop(self) -> tuple[Mode, Mode]:
        """RECORD or CONTROL -> IDLE, torque off. Returns (mode before, mode after)."""
        before = self._mode
        if before is Mode.RECORD:
            self._end_recording(complete=False, asynchronous=True)
        elif before is Mode.CONTROL:
            self._set_mode(Mode.IDLE, "stop")
        return before, self._mode

    def capture_background(self) -> Any:
        """The newest frame becomes the perception background (or the camera's ``empty_scene()`` where it
        has one: the simulation). Returns that CameraFrame."""
        if self._mode in (Mode.RECORD, Mode.CONTROL):  # it changes every image from here on: not mid-run
            raise ModeError(f"capture_background needs IDLE; the daemon is in {self._mode.value} (stop it first, "
                            "then take the object out of view)")
        if self._mode is Mode.FAULT:
            raise ModeError("capture_background needs a camera frame; the daemon is in FAULT" + FAULT_HINT,
                            code=ErrorCode.NO_FRAME)
        if self._frame is None:
            raise ModeError("no camera frame yet", code=ErrorCode.NO_FRAME)
        frame = self._camera.empty_scene() or self._frame
        self._perception.set_background(frame)
        self._emit(BackgroundCaptured(int(frame.frame_number)))
        return frame

    def reset_fault(self) -> Mode:
        """FAULT -> IDLE after reopening the devices and clearing the faults the motors latch (an XM430's
        hardware error, cleared only by a reboot: ``MotorBus.clear_latched_faults``, torque off); a device
        that still fails, or a latched fault that persists, keeps FAULT with the new reason. The heartbeat
        is excused for up to RESET_FAULT_MAX_S meanwhile: a slow reconnect is not a stalled loop."""
        if self._mode is not Mode.FAULT:
            raise ModeError(f"reset_fault needs FAULT; the daemon is in {self._mode.value}")
        self.heartbeat.excuse(time.monotonic() + RESET_FAULT_MAX_S)
        try:
            at_normal_priority(self._reconnect)
        except Exception as error:  # a device that still fails, or a driver's own bug: FAULT stays, with why
            if not isinstance(error, DeviceError):
                log.exception("reset_fault: reconnecting the devices raised")
            self._fault = fault_reason(error)
            self._emit(Faulted(self._fault, type(error).__name__))
            return self._mode
        finally:
            self.heartbeat.beat(time.monotonic())  # ends the excuse: the devices are done, one way or the other
            # Reconnecting takes time on purpose, whether it worked or not: it is not a missed deadline. The
            # schedule starts from now: the last frame is from the camera as it was before the reconnect.
            self._frame = None
            self.restart_schedule()
        self._perception.reset()
        self._fault = None
        self._set_mode(Mode.IDLE, "fault reset")
        return self._mode

    def _reconnect(self) -> None:
        """Disconnect and connect both devices again, clear the motors' latched faults (torque off), and read
        the joints."""
        try:
            self._motors.disconnect()
        finally:  # the camera is closed even when the motors' disconnect raised
            self._camera.disconnect()
        self._camera.connect()
        self._camera.activate()
        self._motors.connect()
        self._motors.clear_latched_faults()
        # Read once now: a record or control taken before the first IDLE cycle is refused while a joint is
        # still past its limit, and status shows the joints from the reply on.
        self._state = self._motors.read()

    def stall(self, seconds: float) -> None:
        """Test hook: block the control thread (real time) to exercise watchdogs and overrun counting."""
        time.sleep(seconds)

    # --- events -------------------------------------------------------------------------------------
    def _emit(self, event: Event) -> None:
        for sink in self._event_sinks:
            sink(event)

    def _drain_events(self) -> None:
        while True:
            try:
                event = self._events.get_nowait()
            except queue.Empty:
                return
            self._emit(event)
