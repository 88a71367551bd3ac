"""The `status` reply as the client types it (tools.status_reply): nested values typed, unknown keys ignored,
the keys an older daemon lacks defaulted. ``wire_status`` and its nested maps are what the tests' scripted
daemons answer (test_daemon_e2e checks them against a real daemon's keys); ``AnswersStatus`` gives a fake
client that answers ``call(cmd, **args)`` the typed methods of tools.client.Client (``status()`` and the rest)."""
from __future__ import annotations

import dataclasses

import pytest

from daemon.loop_values import Mode
from daemon.status import ModelInfo, RecordingResult, RecordingStatus
from tools.client import TypedCommands
from tools.status_reply import JointReading, StatusReply, StatusReplyError


def model_map(path="/m/rod_T5.pt", horizon=5, method="mixed", **changes) -> dict:
    return {"path": path, "horizon": horizon, "num_actuators": 1, "channels": 3, "image_size": 64, "method": method,
            "weights_sha256": "ab" * 32, **changes}


def recording_map(path="/data/rod-1", frames=3, total=300, dropped=0, closing=False) -> dict:
    return {"path": path, "frames": frames, "total": total, "dropped": dropped, "closing": closing}


def result_map(path="/data/rod-0", frames=300, dropped=0, complete=True) -> dict:
    return {"path": path, "frames": frames, "dropped": dropped, "complete": complete}


def joint_map(position=(0.0,), velocity=(0.0,), torque=(0.0,)) -> dict:
    return {"position": list(position), "velocity": list(velocity), "torque": list(torque)}


def wire_status(**changes) -> dict:
    """A whole `status` result map of the simulated rod in IDLE (docs/protocol.md), with ``changes``."""
    return {"mode": "IDLE", "fault": None, "cycle": 1200, "time": 40.0, "clock": "lockstep", "rate_hz": 30.0,
            "measured_hz": 30.0, "overruns": 0, "repeated_frames": 0, "loop_commands": 0, "lateness_ms_p99": 0.0,
            "cycle_ms_p99": 4.0, "steal_s": 0.0, "healthy": True, "num_actuators": 1, "tau_max": [0.2],
            "actuator_models": ["XM430-W350"], "camera": "sim", "motors": "sim", "scene": "rod", "image_size": 64,
            "has_background": False, "target": False, "model": None, "recording": None, "last_recording": None,
            "recent_recordings": [], "joint": joint_map(), "diagnostics": {"camera": None, "motors": None},
            "warnings": [], "source": "rod", "perception": {"size": 64, "threshold": 105}, "max_message_bytes": 4194304,
            "protocol": 1,
            "version": "0.1.0", "pid": 4242, **changes}


def wire_names() -> set:
    """The keys StatusReply reads, by their wire names."""
    return {field.name for field in dataclasses.fields(StatusReply)} - {"has_target"} | {"target"}


class AnswersStatus(TypedCommands):
    """For a fake client whose ``call(cmd, **args)`` answers maps: ``status()`` and the other typed methods
    (``stop()``, ``set_target(png)``, ...) as tools.client.Client's, built on that ``call``."""


def test_nested_maps_are_the_daemons_values_and_lists_are_tuples():
    wire = wire_status(mode="RECORD", model=model_map(), recording=recording_map(closing=True),
                       last_recording=result_map(), recent_recordings=[result_map(), result_map("/data/older")],
                       joint=joint_map((0.1,), (-0.2,), (0.05,)), target=True, warnings=["motor 1 is hot"])
    status = StatusReply.from_wire(wire)
    assert status.mode is Mode.RECORD and status.has_target and status.pid == 4242
    assert status.model == ModelInfo("/m/rod_T5.pt", 5, 1, 3, 64, "mixed", "ab" * 32)
    assert status.recording == RecordingStatus("/data/rod-1", 3, 300, 0, closing=True)
    assert status.last_recording == RecordingResult("/data/rod-0", 300, 0, True)
    assert [r.path for r in status.recent_recordings] == ["/data/rod-0", "/data/older"]
    assert status.joint == JointReading(position=(0.1,), velocity=(-0.2,), torque=(0.05,))
    assert status.tau_max == (0.2,) and status.actuator_models == ("XM430-W350",)
    assert status.warnings == ("motor 1 is hot",)
    assert status.diagnostics == {"camera": None, "motors": None}  # the backends' own maps, as sent
    assert StatusReply.from_wire(wire_status()).joint == JointReading((0.0,), (0.0,), (0.0,))
    assert StatusReply.from_wire(wire_status(joint=None)).joint is None  # FAULT


def test_keys_a_newer_daemon_adds_are_ignored():
    wire = wire_status(new_figure=1.5, model=model_map(new_field="x"), recording={**recording_map(), "rate": 2},
                       recent_recordings=[{**result_map(), "bytes": 10}], joint={**joint_map(), "current_raw": [3]})
    status = StatusReply.from_wire(wire)
    assert status.model.path == "/m/rod_T5.pt" and status.recording.total == 300
    assert status.recent_recordings[0].frames == 300 and status.joint.velocity == (0.0,)


def test_an_older_daemon_without_the_later_keys_is_read_with_what_its_silence_means():
    later = ("image_size", "repeated_frames", "loop_commands", "steal_s", "recent_recordings", "diagnostics",
             "warnings")
    wire = {k: v for k, v in wire_status(model=model_map(), recording=recording_map()).items() if k not in later}
    del wire["model"]["method"], wire["model"]["weights_sha256"], wire["recording"]["closing"]
    status = StatusReply.from_wire(wire)
    assert (status.image_size, status.repeated_frames, status.loop_commands, status.steal_s) == (None,) * 4
    assert status.recent_recordings == () and status.warnings == () and status.diagnostics is None
    assert status.model.method is None and status.model.weights_sha256 is None and status.recording.closing is False


@pytest.mark.parametrize("wire, message", [
    ({k: v for k, v in wire_status().items() if k != "cycle"}, "has no 'cycle'"),
    ({k: v for k, v in wire_status().items() if k != "target"}, "has no 'target'"),
    (wire_status(model={"path": "/m.pt"}), "has no 'model.horizon'"),
    (wire_status(recent_recordings=[{"path": "/d"}]), "has no 'recent_recordings.frames'"),
    (wire_status(joint={"position": [0.0]}), "has no 'joint.velocity'"),
    (wire_status(recording=[1, 2]), "gives recording as list, not a map"),
    (wire_status(mode="PAUSED"), "unknown mode 'PAUSED'"),
])
def test_a_reply_without_a_key_every_daemon_sends_says_which(wire, message):
    with pytest.raises(StatusReplyError, match=message.replace("(", r"\(")):
        StatusReply.from_wire(wire)


def test_the_fakes_map_has_every_key_the_reply_reads_and_no_other():
    assert set(wire_status()) == wire_names()


@pytest.mark.parametrize("module", ["tools.status_reply", "tools.replies"])  # `dnctl status`, `dnctl stop`
def test_the_typed_replies_import_none_of_the_recorder_dataset_or_drivers(module):
    import subprocess
    import sys
    from pathlib import Path

    heavy = ("daemon.recording", "daemon.recorder", "model.dataset", "model.recording_format", "model.recording_writer",
             "drivers.excitation", "numpy", "torch", "cv2")
    code = f"import sys, {module}; print([m for m in {heavy!r} if m in sys.modules])"
    loaded = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parents[1], capture_output=True,
                            text=True, check=True).stdout
    assert loaded.strip() == "[]"
