"""Every way out ends with torque off and a closed, readable dataset: SIGTERM and SIGINT while recording."""
from __future__ import annotations

import signal

import numpy as np
import pytest

from test_daemon_support import DaemonProcess, wait_until


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_while_recording_turns_torque_off_and_keeps_the_dataset(signum, tmp_path):
    from model.dataset import open_dataset

    daemon = DaemonProcess(clock="lockstep").start()
    try:
        with daemon.telemetry(topics=(b"event", b"cycle")) as events:
            assert events.receive(30) is not None  # the first message: the subscription is live
            with daemon.client() as client:
                path = client.call("record", minutes=30.0, out_dir=str(tmp_path))["path"]
            assert wait_until(lambda: daemon.status()["recording"]["frames"] >= 90, 60)
            assert daemon.signal(signum) == 0, daemon.log()
            received = []
            while (item := events.receive(1.0)) is not None:
                if item[0] == "event":
                    received.append(item[1])
        kinds = [m["kind"] for m in received]
        # The loop went to IDLE (torque off) before the daemon said it was stopping.
        torque_off = next(i for i, m in enumerate(received) if m["kind"] == "mode" and m["new"] == "IDLE")
        assert received[torque_off]["old"] == "RECORD"
        assert kinds.index("stopping") > torque_off and received[kinds.index("stopping")]["reason"] == signum.name
        done = next(m for m in received if m["kind"] == "record_done")
        assert done["path"] == path and not done["complete"]
        assert "torque off" in daemon.log() and signum.name in daemon.log()
        dataset = open_dataset(path)
        assert dataset.integrity.closed_cleanly and len(dataset) == done["frames"] >= 90
        assert np.all(np.diff(dataset.frame_index) == 1)
    finally:
        daemon.cleanup()


def test_sigterm_while_recording_on_protocol_motors_leaves_their_torque_off(tmp_path):
    # the motors' own state, not the daemon's word for it: XM430s emulated on a pty, the real dynamixel-sdk
    from drivers.dynamixel.emulator import EmulatorSettings, Xm430Emulator

    with Xm430Emulator(EmulatorSettings(ids=(1,))) as emulator:
        daemon = DaemonProcess(clock="realtime", sections={
            "camera": {"type": "sim"},
            "motors": {"type": "dynamixel", "port": emulator.port, "ids": [1], "model": "XM430-W350",
                       "latency_timer_ms": 16, "max_consecutive_errors": 10, "watchdog_ms": 500}}).start()
        try:
            with daemon.client() as client:
                client.call("record", minutes=30.0, out_dir=str(tmp_path))
            assert wait_until(lambda: emulator.snapshot(1).torque_enabled, 10), daemon.log()
            assert wait_until(lambda: daemon.status()["recording"]["frames"] >= 30, 30), daemon.log()
            assert daemon.signal(signal.SIGTERM) == 0, daemon.log()
            snapshot = emulator.snapshot(1)
            assert not snapshot.torque_enabled and not snapshot.watchdog_tripped  # turned off, not timed out
        finally:
            daemon.cleanup()


# Loaded by the daemon's interpreter through PYTHONPATH: a command server whose thread dies, as it would if
# its socket failed (handle() itself never raises an Exception).
BREAK_THE_SERVER = '''
import sys
sys.path.insert(0, {root!r})
import daemon.server


class ServerBroke(BaseException):
    pass


_handle = daemon.server.CommandServer.handle


def handle(self, data):
    if data == b"break the server":
        raise ServerBroke("injected by the test")
    return _handle(self, data)


daemon.server.CommandServer.handle = handle
'''


def test_a_daemon_whose_command_server_dies_exits_with_1_and_torque_off(tmp_path):
    # It can no longer be commanded, so it must not run on (the systemd watchdog would still be fed by the
    # loop): it stops, torque off and dataset closed, with status 1 for the unit's Restart=on-failure.
    import zmq

    from daemon.endpoints import resolve
    from model.dataset import open_dataset
    from test_daemon_support import ROOT

    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(BREAK_THE_SERVER.format(root=str(ROOT)))
    daemon = DaemonProcess(clock="lockstep", env={"PYTHONPATH": str(hook)}).start()
    try:
        with daemon.client() as client:
            path = client.call("record", minutes=30.0, out_dir=str(tmp_path))["path"]
        assert wait_until(lambda: daemon.status()["recording"]["frames"] >= 30, 60)
        context = zmq.Context()
        try:
            raw = context.socket(zmq.REQ)
            raw.connect(resolve(daemon.config.daemon).command)
            raw.send(b"break the server")  # not a request: only the hook above reacts to it
            exited = wait_until(lambda: daemon.process.poll() is not None, 30)
        finally:
            context.destroy(linger=0)
        assert exited and daemon.process.returncode == 1, daemon.log()
        log = daemon.log()
        assert "the command server failed" in log and "ServerBroke: injected by the test" in log
        assert "mode RECORD -> IDLE" in log  # torque off, through the loop's own close
        dataset = open_dataset(path)
        assert dataset.integrity.closed_cleanly and len(dataset) >= 30
    finally:
        daemon.cleanup()


def test_sigterm_while_controlling_turns_torque_off_before_the_daemon_stops(tmp_path):
    """The planner running and torque on: the loop leaves CONTROL (torque off) before `stopping`."""
    from model.export import export_untrained

    model = export_untrained(tmp_path / "rod_T5.pt")
    daemon = DaemonProcess(clock="lockstep").start()
    try:
        target = tmp_path / "target.png"
        daemon.dnctl("sim", "target", "--scene", "rod", "--pose", "angle=0.4", "--out", str(target), check=True)
        daemon.dnctl("load-model", str(model), check=True)
        with daemon.telemetry(topics=(b"event", b"cycle")) as telemetry:
            assert telemetry.receive(30) is not None  # the first message: the subscription is live
            daemon.dnctl("set-target", str(target), check=True)
            assert wait_until(lambda: daemon.status()["mode"] == "CONTROL", 30)
            assert daemon.signal(signal.SIGTERM) == 0, daemon.log()
            received = []
            while (item := telemetry.receive(1.0)) is not None:
                received.append(item)
        events = [m for topic, m in received if topic == "event"]
        kinds = [m["kind"] for m in events]
        torque_off = next(i for i, m in enumerate(events) if m["kind"] == "mode" and m["new"] == "IDLE")
        assert events[torque_off]["old"] == "CONTROL" and kinds.index("stopping") > torque_off
        controlled = [m for topic, m in received if topic == "cycle" and m["mode"] == "CONTROL"]
        assert controlled and all(m["torque_on"] for m in controlled)
        assert "torque off" in daemon.log()
    finally:
        daemon.cleanup()
