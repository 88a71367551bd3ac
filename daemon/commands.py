"""The command handlers: one method per protocol command, run on the command-server thread.

Heavy or blocking work (PNG decoding and target perception, model loading, creating a dataset, PNG
encoding) happens here, off the control thread; what changes loop state is handed to the loop through its
Mailbox and waited for (``daemon.command_timeout_s``, then ``busy``). ``table()`` maps every name of
daemon.protocol.COMMANDS (plus the test hooks when enabled) to its handler; each takes the validated
argument dataclass and returns the reply's ``result`` map.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import time
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from daemon import protocol
from daemon.assembly import hardware_spec, source_name
from daemon.loop import ControlLoop
from daemon.protocol import ErrorCode, ProtocolError
from daemon.loop_values import FAULT_HINT, Mode, back_to_idle_hint
from daemon.sandbox import private_tmp_refusal
from daemon.status import LoopStatus, ModelInfo
from daemon.telemetry import float_list
from drivers.config import zeros_agree, zeros_warning
from drivers.errors import DeviceError
from model.config import perception_differences

log = logging.getLogger("dnctl.commands")


def status_result(status: LoopStatus, static: dict) -> dict:
    state = status.state
    return {
        **static,
        "mode": status.mode.value, "fault": status.fault, "cycle": status.cycle, "time": status.time,
        "measured_hz": status.measured_hz, "overruns": status.overruns,
        "repeated_frames": status.repeated_frames, "loop_commands": status.commands,
        "lateness_ms_p99": status.lateness_ms_p99, "cycle_ms_p99": status.cycle_ms_p99,
        "steal_s": status.steal_s,
        "has_background": status.has_background, "target": status.has_target,
        "model": None if status.model is None else dataclasses.asdict(status.model),
        "recording": None if status.recording is None else dataclasses.asdict(status.recording),
        "last_recording": None if status.last_recording is None else dataclasses.asdict(status.last_recording),
        "recent_recordings": [dataclasses.asdict(result) for result in status.recent_recordings],
        "joint": None if state is None else {
            "position": float_list(state.position), "velocity": float_list(state.velocity),
            "torque": float_list(state.torque)},
        "diagnostics": {"camera": _plain(status.camera_diagnostics), "motors": _plain(status.motors_diagnostics)},
        "warnings": list(status.warnings),
    }


def _plain(diagnostics) -> Optional[dict]:
    """A backend's diagnostics dataclass as a wire map (msgpack sends its tuples as arrays), or None."""
    return None if diagnostics is None else dataclasses.asdict(diagnostics)


class Commands:
    """loop: the running ControlLoop. config: the daemon's Config. recordings: RecordingFactory.
    control_factory(loaded_model, method) -> ControlPolicy: builds what CONTROL runs from a loaded model,
    planning with the initialiser ``method``."""

    def __init__(self, loop: ControlLoop, config, recordings, control_factory: Callable):
        from model.perception import Perception

        self._loop = loop
        self._config = config
        self._recordings = recordings
        self._control_factory = control_factory
        self._timeout = config.daemon.command_timeout_s
        # Targets go through their own Perception (same config; the live background, taken at each
        # set_target) on this thread, so a camera-sized PNG never costs the control thread time.
        self._target_perception = Perception(config.perception, use_depth=loop.camera.has_depth)
        motors = loop.motors
        self._static = {
            "clock": loop.clock.name, "rate_hz": config.daemon.rate_hz,
            "num_actuators": motors.num_actuators, "tau_max": float_list(motors.tau_max),
            "actuator_models": list(motors.actuator_models), "camera": config.camera.type,
            "motors": config.motors.type, "image_size": config.perception.size,
            "scene": config.sim.scene if config.camera.type == "sim" else None, "source": source_name(config),
            "perception": dataclasses.asdict(config.perception), "max_message_bytes": config.daemon.max_message_bytes,
            "protocol": protocol.PROTOCOL_VERSION, "version": _version(), "pid": os.getpid(),
        }

    def table(self) -> dict[str, Callable[[Any], dict]]:
        handlers = {
            "status": self.status, "set_target": self.set_target, "control": self.control,
            "capture_target": self.capture_target, "capture_background": self.capture_background,
            "record": self.record, "stop": self.stop, "load_model": self.load_model,
            "reset_fault": self.reset_fault,
        }
        if self._config.daemon.test_hooks:
            handlers["debug_stall"] = self.debug_stall
        return handlers

    def commands(self) -> dict[str, type]:
        """The accepted command names and their argument types."""
        if self._config.daemon.test_hooks:
            return {**protocol.COMMANDS, **protocol.TEST_COMMANDS}
        return dict(protocol.COMMANDS)

    def _call(self, action: Callable[[], Any]) -> Any:
        return self._loop.mailbox.call(action, self._timeout)

    def healthy(self) -> bool:
        return self._loop.heartbeat.age(time.monotonic()) < self._config.daemon.watchdog_stall_s

    # --- handlers -----------------------------------------------------------------------------------
    def status(self, args) -> dict:
        result = status_result(self._loop.status(), dict(self._static))
        result["healthy"] = self.healthy()
        return result

    def set_target(self, args) -> dict:
        from model.perception import target_from_png

        # The live background as it is now: in running mode it has followed the light since any capture.
        self._target_perception.use_background_of(self._loop.perception)
        mask = target_from_png(args.png, self._target_perception, camera_size=self._loop.camera.resolution)
        control = self._call(lambda: self._loop.set_target(mask))
        return {"pixels": int(mask.sum()), "control": bool(control), "mode": self._loop.mode.value}

    def control(self, args) -> dict:
        self._call(self._loop.start_control)
        return {"mode": self._loop.mode.value}

    def capture_target(self, args) -> dict:
        import cv2

        percept = self._loop.percept
        if percept is None:
            why = ("the daemon is in FAULT" + FAULT_HINT if self._loop.mode is Mode.FAULT
                   else "no camera frame has been processed yet")
            raise ProtocolError(ErrorCode.NO_FRAME, f"no current image: {why}")
        ok, png = cv2.imencode(".png", np.asarray(percept.binary, np.uint8) * np.uint8(255))
        if not ok:
            raise ProtocolError(ErrorCode.INTERNAL, "PNG encoding of the current image failed")
        return {"png": png.tobytes(), "frame_number": int(percept.frame_number)}

    def capture_background(self, args) -> dict:
        from daemon import background_store

        frame = self._call(self._loop.capture_background)
        try:  # here, not on the control thread: an fsync can take long
            kept = str(background_store.save(self._config.daemon.state_dir, frame.color))
        except OSError as error:  # the background is in use anyway: only a restart would lose it
            log.warning("the background is in use but not kept for a restart: %s", error)
            kept = None
        return {"frame_number": int(frame.frame_number), "kept": kept}

    def record(self, args) -> dict:
        mode = self._loop.mode
        if mode is not Mode.IDLE:  # before create() makes a dataset directory; start_record checks it again
            raise ProtocolError(ErrorCode.BAD_STATE, f"record needs IDLE; the daemon is in {mode.value}"
                                                     + back_to_idle_hint(mode))
        try:
            session = self._recordings.create(args.minutes, args.out_dir)
        except OSError as error:
            raise ProtocolError(ErrorCode.IO_ERROR, f"cannot create the recording in "
                                                    f"{args.out_dir or self._recordings.default_dir}: "
                                                    f"{error.strerror or error}") from None
        try:
            self._call(lambda: self._loop.start_record(session))
        except BaseException:
            session.writer.stop()
            raise
        return {"path": session.path, "frames": session.total}

    def stop(self, args) -> dict:
        before, after = self._call(self._loop.stop)
        return {"stopped": before.value, "mode": after.value}

    def load_model(self, args) -> dict:
        from model.loading import load_model, module_weights_sha256

        mode = self._loop.mode
        if mode in (Mode.RECORD, Mode.CONTROL):
            # Loading compiles TorchScript with the interpreter lock held for long stretches (~1 s): that
            # would cost deadlines of a loop that is moving the robot.
            raise ProtocolError(ErrorCode.BAD_STATE, f"load_model needs IDLE (the daemon is in {mode.value}): "
                                                     "stop first; loading stalls the interpreter")
        refusal = private_tmp_refusal(Path(args.path).absolute())
        if refusal:
            raise ProtocolError(ErrorCode.IO_ERROR, refusal)
        spec = hardware_spec(self._loop, self._config)  # the devices read once: the check and the zeros' warning
        loaded = load_model(args.path, expect=spec)
        meta = loaded.metadata
        if meta.perception != self._config.perception:
            differ = [f"{name} {getattr(meta.perception, name)!r} (daemon: {getattr(self._config.perception, name)!r})"
                      for name in perception_differences(meta.perception, self._config.perception)]
            log.warning("model %s was trained with other perception settings than the daemon's: %s", args.path,
                        ", ".join(differ))
        method = args.method or self._config.planner.method
        policy = self._control_factory(loaded, method)
        info = ModelInfo(path=args.path, horizon=meta.horizon, num_actuators=meta.num_actuators,
                         channels=meta.channels, image_size=meta.image_size, method=method,
                         weights_sha256=module_weights_sha256(loaded.module), reverse=meta.reverse,
                         zero_offset_rad=meta.zero_offset_rad)
        held_out = meta.metrics
        beats_copy = None if held_out is None else bool(held_out.chamfer < held_out.copy_chamfer)
        warnings = _zeros_warnings(args.path, meta.zero_offset_rad, spec.zero_offset_rad)
        if beats_copy is False:  # loaded all the same: the user asked for it, and may want to see it fail
            # said while it stays loaded too (status, watch): set-target starts control with it
            warnings += (f"the loaded model predicts its held-out images worse than copying the current image "
                         f"(chamfer {held_out.chamfer:.0f} px against {held_out.copy_chamfer:.0f} px): control "
                         "with it is unlikely to reach a target; record or train longer",)
            log.warning("model %s predicts its held-out images worse than copying the current image "
                        "(chamfer %.1f px against %.1f px): record or train longer before relying on it",
                        args.path, held_out.chamfer, held_out.copy_chamfer)
        self._call(lambda: self._loop.load_policy(policy, info, warnings))
        return {**dataclasses.asdict(info), "perception_matches": meta.perception == self._config.perception,
                "beats_copy": beats_copy, "warnings": list(warnings)}

    def reset_fault(self, args) -> dict:
        return {"mode": self._call(self._loop.reset_fault).value}

    def debug_stall(self, args) -> dict:
        self._loop.mailbox.post(lambda: self._loop.stall(args.seconds))  # not waited for: it stalls
        return {}


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("dnctl")
    except PackageNotFoundError:  # not installed (a bare checkout)
        return "unknown"


def _zeros_warnings(path: str, trained: tuple[float, ...], now: tuple[float, ...]) -> tuple[str, ...]:
    """A model trained with the motors zeroed elsewhere is loaded with a warning (drivers.config.zeros_warning);
    motors not connected (a daemon in FAULT: ``now`` empty) say nothing yet: control start checks them."""
    if zeros_agree(trained, now):
        return ()
    warning = zeros_warning("the loaded model", trained, now)
    log.warning("model %s: %s", path, warning)
    return (warning,)

def error_codes():
    """(exception type, code) pairs, first match wins: how a handler's exception becomes an error reply.
    ProtocolError and ModeError carry their own code."""
    from daemon.mailbox import LoopBusy
    from model.loading import ModelLoadError, ModelMismatchError
    from model.perception import PerceptionError
    from model.planning_net import PlanningNetError
    from model.recording_format import DatasetError

    return (
        (LoopBusy, ErrorCode.BUSY),
        (ModelMismatchError, ErrorCode.MODEL_MISMATCH),
        (ModelLoadError, ErrorCode.MODEL_ERROR),
        (PlanningNetError, ErrorCode.MODEL_ERROR),  # a net the planner cannot take (e.g. an older export)
        (PerceptionError, ErrorCode.INVALID_ARGUMENT),
        (DatasetError, ErrorCode.IO_ERROR),
        (OSError, ErrorCode.IO_ERROR),
        (DeviceError, ErrorCode.DEVICE_ERROR),  # a motor that refuses torque at control/record/set_target
    )
