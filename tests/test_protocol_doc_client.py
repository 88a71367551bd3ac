"""A client written from docs/protocol.md alone: nothing of dnctl is imported by the client code below
(only zmq, msgpack and the standard library); the fixture merely starts a daemon."""
from __future__ import annotations

import time

import msgpack
import pytest
import zmq

from test_daemon_support import DaemonProcess


@pytest.fixture(scope="module")
def daemon():
    process = DaemonProcess(clock="lockstep").start()
    yield process
    process.cleanup()


class DocClient:
    """REQ socket, one msgpack map per request, lazy pirate on timeout (as the doc describes)."""

    def __init__(self, runtime_dir):
        self.endpoint = f"ipc://{runtime_dir}/command.sock"
        self.telemetry_endpoint = f"ipc://{runtime_dir}/telemetry.sock"
        self.context = zmq.Context()
        self.socket = None

    def call(self, cmd, args=None, attempts=3):
        request = {"v": 1, "cmd": cmd, "id": "doc-client"}
        if args is not None:
            request["args"] = args
        for _ in range(attempts):
            if self.socket is None:
                self.socket = self.context.socket(zmq.REQ)
                self.socket.setsockopt(zmq.LINGER, 0)
                self.socket.setsockopt(zmq.SNDTIMEO, 3000)
                self.socket.connect(self.endpoint)
            try:
                self.socket.send(msgpack.packb(request, use_bin_type=True))
                if self.socket.poll(3000):
                    return msgpack.unpackb(self.socket.recv(), raw=False)
            except zmq.Again:
                pass  # no peer took it: as silence
            self.socket.close()
            self.socket = None
        raise TimeoutError("no daemon")

    def close(self):
        if self.socket is not None:
            self.socket.close()
        self.context.term()


@pytest.fixture
def client(daemon):
    doc_client = DocClient(daemon.runtime)
    yield doc_client
    doc_client.close()


def test_status_as_documented(client):
    reply = client.call("status")
    assert reply["v"] == 1 and reply["ok"] is True and reply["cmd"] == "status" and reply["id"] == "doc-client"
    result = reply["result"]
    documented = ("mode", "fault", "cycle", "time", "clock", "rate_hz", "measured_hz", "overruns", "loop_commands",
                  "lateness_ms_p99", "cycle_ms_p99", "steal_s", "healthy", "num_actuators", "tau_max",
                  "actuator_models", "camera", "motors", "scene", "has_background", "target", "model", "recording",
                  "last_recording", "recent_recordings", "joint", "protocol", "version", "pid", "image_size",
                  "diagnostics", "warnings")
    assert set(documented) <= set(result)
    assert result["diagnostics"] == {"camera": None, "motors": None}  # the simulation reports none
    assert result["warnings"] == []
    assert result["image_size"] == 64  # S of the default perception: set_target's mask side
    assert result["mode"] in ("IDLE", "RECORD", "CONTROL", "FAULT") and result["protocol"] == 1


def test_errors_are_data_as_documented(client):
    reply = client.call("record", {"minutes": -1.0})
    assert reply["ok"] is False and reply["error"]["code"] == "invalid_argument"
    assert reply["cmd"] == "record"
    reply = client.call("nonsense")
    assert reply["error"]["code"] == "unknown_command" and reply["cmd"] is None


def test_capture_target_then_set_target_round_trip(client):
    captured = client.call("capture_target")["result"]
    assert captured["png"].startswith(b"\x89PNG") and isinstance(captured["frame_number"], int)
    reply = client.call("set_target", {"png": captured["png"]})
    assert reply["ok"] and reply["result"]["pixels"] > 0 and reply["result"]["control"] is False


def test_record_events_and_stop_as_documented(client, tmp_path):
    context = zmq.Context.instance()
    sub = context.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"event")
    sub.setsockopt(zmq.SUBSCRIBE, b"cycle")
    sub.connect(client.telemetry_endpoint)
    try:
        # the documented slow-joiner wait: the first cycle message says the subscription is live
        assert sub.poll(30000) and sub.recv_multipart()[0] == b"cycle"
        started = client.call("record", {"minutes": 0.1, "out_dir": str(tmp_path)})["result"]
        assert started["frames"] == 180 and started["path"].startswith(str(tmp_path))
        kinds, cycle_keys, done = [], None, None
        deadline = time.monotonic() + 60
        while done is None and time.monotonic() < deadline:
            if not sub.poll(1000):
                continue
            topic, payload = sub.recv_multipart()
            message = msgpack.unpackb(payload, raw=False)
            assert message["v"] == 1 and message["type"] == topic.decode()
            if topic == b"cycle":
                cycle_keys = set(message)
            else:
                kinds.append(message["kind"])
                if message["kind"] == "record_done":
                    done = message
        assert done is not None and done["path"] == started["path"] and done["frames"] == 180
        assert done["complete"] is True and done["dropped"] == 0
        assert "mode" in kinds and "record_progress" in kinds
        assert {"index", "time", "mode", "position", "velocity", "joint_torque", "torque", "torque_on",
                "loss_before", "loss_after", "initialiser", "plan_ms", "chamfer", "overruns", "timing",
                "frame_number"} <= cycle_keys
    finally:
        sub.close()
    assert client.call("stop")["result"] == {"stopped": "IDLE", "mode": "IDLE"}
