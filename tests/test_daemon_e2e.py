"""End to end: the real daemon process on the simulated rod (lockstep), driven by the `dnctl` client."""
from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from test_daemon_support import DNCTL, ROOT, DaemonProcess, png_bytes, wait_until


def start_daemon():
    # Deprecation warnings as errors: torch's TorchScript notices (load-model below) must never break it.
    process = DaemonProcess(clock="lockstep", env={"PYTHONWARNINGS": "error::DeprecationWarning"}).start()
    yield process
    process.cleanup()


daemon = pytest.fixture(scope="module")(start_daemon)
# A daemon of its own for the test that loads a model: the shared one must keep none, whatever the order.
model_daemon = pytest.fixture(scope="module")(start_daemon)


def idle(daemon) -> bool:
    return daemon.status()["mode"] == "IDLE"


def test_status_text_and_json(daemon):
    text = daemon.dnctl("status", check=True).stdout
    assert "mode      IDLE" in text and "scene rod" in text and "lockstep" in text
    status = json.loads(daemon.dnctl("status", "--json", check=True).stdout)
    assert status["mode"] == "IDLE" and status["protocol"] == 1 and status["num_actuators"] == 1
    assert status["clock"] == "lockstep" and status["healthy"] and status["fault"] is None
    assert isinstance(status["steal_s"], float) and status["steal_s"] >= 0.0


def test_the_typed_status_reads_every_key_the_daemon_sends(daemon):
    from tests.test_status_reply import wire_names, wire_status
    from tools.status_reply import JointReading

    with daemon.client() as client:
        wire = client.call("status")
        status = client.status()
    # every key typed (a new one of the daemon's wants its field), and the tests' scripted daemons answer the same
    assert set(wire) == wire_names() == set(wire_status())
    assert status.pid == wire["pid"] and status.rate_hz == wire["rate_hz"] and status.scene == "rod"
    assert isinstance(status.joint, JointReading) and len(status.joint.position) == status.num_actuators
    assert status.tau_max == tuple(wire["tau_max"]) and status.image_size == 64


def test_no_daemon_gives_a_clear_message(tmp_path):
    process = subprocess.run(DNCTL + ["status", "--set", f"daemon.runtime_dir={tmp_path}/none"], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
    assert process.returncode == 2
    assert "no dnctl daemon answers" in process.stderr and "dnctl daemon" in process.stderr


def test_capture_target_then_set_target(daemon, tmp_path):
    out = tmp_path / "new" / "dir" / "target.png"  # missing folders are made
    assert "wrote" in daemon.dnctl("capture-target", str(out), check=True).stdout
    image = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert image.shape == (64, 64) and set(np.unique(image)) <= {0, 255} and image.any()
    result = daemon.dnctl("set-target", str(out), check=True)
    assert "stored (load a model to control)" in result.stdout
    status = daemon.status()
    assert status["target"] and status["mode"] == "IDLE"


def test_set_target_from_a_camera_image(daemon, tmp_path):
    from daemon.config import load_config
    from drivers.clock import LockstepClock
    from sim_backend.scenes import make_world

    config = load_config(overrides=["sim.clock=lockstep"])
    world = make_world(config.sim, LockstepClock())
    frame = world.render((640, 480), False, frame_number=0, timestamp=0.0)
    path = tmp_path / "camera.png"
    path.write_bytes(png_bytes(frame.color))
    result = daemon.dnctl("set-target", str(path), check=True)
    assert "object pixels" in result.stdout
    pixels = int(result.stdout.split("target: ")[1].split()[0])
    assert pixels > 20


def test_capture_background(daemon, tmp_path):
    with daemon.client() as client:
        captured = client.call("capture_background")
        assert daemon.status()["has_background"]
        # the simulation captures its empty scene (nobody can lift the rod out): the rod is still seen in
        # a frame perceived after the capture, against the new background
        assert wait_until(lambda: client.call("capture_target")["frame_number"] > captured["frame_number"], 30)
        target = client.call("capture_target")
    image = cv2.imdecode(np.frombuffer(target["png"], np.uint8), cv2.IMREAD_UNCHANGED)
    assert target["frame_number"] > captured["frame_number"] and int((image > 0).sum()) > 20
    result = daemon.dnctl("capture-background", check=True)  # the CLI's wording
    assert "background captured" in result.stdout


def test_record_makes_a_readable_dataset_with_every_frame(daemon, tmp_path):
    from model.dataset import open_dataset

    result = daemon.dnctl("record", "--minutes", "0.2", "--out", str(tmp_path), check=True)
    path = result.stdout.strip().splitlines()[-1]
    assert path.startswith(str(tmp_path))
    assert "360 frames, 0 dropped" in result.stderr
    dataset = open_dataset(path)
    assert len(dataset) == 360 and dataset.segments() == [(0, 360)]
    assert np.max(np.abs(dataset.command)) <= 0.2 + 1e-9
    assert np.max(np.abs(np.diff(dataset.command, axis=0))) <= 0.1 + 1e-9
    assert np.all(np.diff(dataset.frame_index) == 1)
    assert dataset.metadata.source == "rod" and dataset.metadata.frames_planned == 360
    # (this module's daemon is shared: test_capture_background may have run first)
    assert dataset.metadata.background_captured is daemon.status()["has_background"]
    assert dataset.background is not None
    assert dataset.integrity.closed_cleanly
    assert wait_until(lambda: idle(daemon), 10)


def test_stop_ends_a_recording_early(daemon, tmp_path):
    from model.dataset import open_dataset

    with daemon.client() as client:
        started = client.call("record", minutes=30.0, out_dir=str(tmp_path))
        assert daemon.status()["mode"] == "RECORD"
        assert wait_until(lambda: daemon.status()["recording"]["frames"] > 30, 30)
    result = daemon.dnctl("stop", check=True)
    assert "RECORD -> IDLE" in result.stdout
    assert wait_until(lambda: (daemon.status()["last_recording"] or {}).get("path") == started["path"], 30)
    last = daemon.status()["last_recording"]
    assert not last["complete"] and 30 < last["frames"] < started["frames"]
    assert len(open_dataset(started["path"])) == last["frames"]


def test_record_ctrl_c_stops_cleanly(daemon, tmp_path):
    from model.dataset import open_dataset

    # A shell starts background jobs with SIGINT ignored, and Python keeps an inherited SIG_IGN: give the
    # client the SIGINT of a terminal, however this suite was started.
    process = subprocess.Popen(DNCTL + ["record", "--minutes", "30", "--out", str(tmp_path)], cwd=ROOT,
                               env=daemon.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert wait_until(lambda: (daemon.status()["recording"] or {}).get("frames", 0) > 60, 60)
        process.send_signal(signal.SIGINT)
        out, err = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 130, err
    path = out.strip().splitlines()[-1]
    assert "dropped (incomplete)" in err
    assert wait_until(lambda: idle(daemon), 10)
    assert len(open_dataset(path)) > 60


def test_record_refuses_bad_minutes_from_the_cli(daemon):
    for minutes in ("nan", "-1", "0", "inf"):  # refused by the CLI itself, before it asks the daemon
        result = daemon.dnctl("record", "--minutes", minutes)
        assert result.returncode == 2 and "--minutes: expected a number > 0" in result.stderr, result.stderr
    result = daemon.dnctl("record", "--minutes", "1e12")  # a number, but past the daemon's limit
    assert result.returncode == 2 and "[invalid_argument]" in result.stderr, result.stderr
    assert idle(daemon)


def test_load_model_refuses_a_bad_file_and_keeps_none(daemon, tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"this is not a TorchScript archive")
    result = daemon.dnctl("load-model", str(bad))
    assert result.returncode == 2 and "[model_error]" in result.stderr
    missing = daemon.dnctl("load-model", str(tmp_path / "missing.pt"))
    assert missing.returncode == 2 and "[model_error]" in missing.stderr
    assert daemon.status()["model"] is None


def test_load_model_refuses_a_model_for_other_hardware(daemon, tmp_path):
    import torch

    from model.export import export_model, make_metadata
    from model.net import DynamicsNet, NetSpec

    torch.set_num_threads(1)
    net = DynamicsNet(NetSpec(channels=3, num_actuators=2, horizon=3))
    path = export_model(net, make_metadata(net, 0.2), tmp_path / "two_arms.pt")
    result = daemon.dnctl("load-model", str(path))
    assert result.returncode == 2 and "[model_mismatch]" in result.stderr and "actuators" in result.stderr
    assert daemon.status()["model"] is None


def test_control_without_model_is_refused(daemon):
    result = daemon.dnctl("control")
    assert result.returncode == 2 and "[no_model]" in result.stderr
    assert idle(daemon)


def test_reset_fault_outside_fault_is_refused(daemon):
    result = daemon.dnctl("reset-fault")
    assert result.returncode == 2 and "[bad_state]" in result.stderr


def test_a_daemon_whose_motors_cannot_be_opened_serves_in_fault_and_reset_fault_says_why(tmp_path):
    missing = str(tmp_path / "ttyUSB9")
    process = DaemonProcess(clock="realtime", sections={"motors": {"type": "dynamixel", "model": "XM430-W350",
                                                                   "port": missing}})
    # subscribed before the daemon binds: its `started` event (after the warm-up cycles) carries the fault
    telemetry = process.telemetry(topics=(b"event",))
    process.start()
    try:
        started = None
        deadline = time.monotonic() + 20
        while started is None and time.monotonic() < deadline:
            item = telemetry.receive(1.0)
            if item is not None and item[1]["kind"] == "started":
                started = item[1]
        assert started is not None and started["mode"] == "FAULT"
        assert started["fault"].startswith("DeviceConnectionError at start-up")
        status = process.status()
        assert status["mode"] == "FAULT" and status["fault"].startswith("DeviceConnectionError at start-up")
        assert f"cannot open {missing}" in status["fault"]
        result = process.dnctl("reset-fault")  # still unplugged
        assert result.returncode == 1 and "mode FAULT  (still: DeviceConnectionError" in result.stdout
        assert process.status()["healthy"]
        # what the user is told to do next, in FAULT
        target = tmp_path / "t.png"
        target.write_bytes(png_bytes(np.pad(np.ones((20, 4), np.uint8) * 255, ((10, 34), (30, 30)))))
        result = process.dnctl("set-target", str(target), check=True)
        assert "stored; no control in FAULT (DeviceConnectionError" in result.stdout and "reset-fault" in result.stdout
        result = process.dnctl("capture-target", str(tmp_path / "c.png"))
        assert result.returncode == 2 and "no current image: the daemon is in FAULT" in result.stderr
        result = process.dnctl("record", "--minutes", "1")
        assert result.returncode == 2 and "record needs IDLE; the daemon is in FAULT (`dnctl status` says why; " \
                                          "`dnctl reset-fault` once the cause is fixed)" in result.stderr
    finally:
        telemetry.close()
        process.cleanup()


def test_telemetry_json_lines(daemon):
    result = daemon.dnctl("telemetry", "--json", "--count", "5", "--topics", "cycle", check=True)
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert len(lines) == 5 and all(m["type"] == "cycle" and m["v"] == 1 for m in lines)
    assert all(m["mode"] == "IDLE" and m["torque_on"] is False for m in lines)
    indices = [m["index"] for m in lines]
    assert indices == list(range(indices[0], indices[0] + 5))


def test_images_arrive_in_telemetry(daemon):
    result = daemon.dnctl("telemetry", "--json", "--count", "2", "--topics", "image", check=True)
    import base64
    for line in result.stdout.splitlines():
        message = json.loads(line)
        current = np.frombuffer(base64.b64decode(message["current"]), np.uint8)
        assert current.size == message["height"] * message["width"] == 64 * 64
        assert set(np.unique(current)) <= {0, 255}


def test_watch_draws_the_live_view(daemon):
    result = daemon.dnctl("watch", "--seconds", "1.5", check=True)
    assert "mode       IDLE" in result.stdout and "missed deadlines" in result.stdout
    assert "\x1b[" not in result.stdout  # into a pipe: no terminal control codes


@pytest.fixture(scope="module")
def rod_model(tmp_path_factory):
    """An untrained exported model for the rod (M = 1, T = 5): control plumbing, not control quality."""
    import torch

    from model.export import export_model, make_metadata
    from model.net import DynamicsNet, NetSpec

    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = DynamicsNet(NetSpec(channels=3, num_actuators=1, horizon=5))
    return export_model(net, make_metadata(net, 0.2), tmp_path_factory.mktemp("model") / "rod_T5.pt")


def test_a_model_worse_than_copying_loads_with_a_warning(model_daemon, tmp_path):
    import torch

    from model.export import export_model, make_metadata
    from model.loading import ValidationMetrics
    from model.net import DynamicsNet, NetSpec

    net = DynamicsNet(NetSpec(channels=3, num_actuators=1, horizon=5))
    poor = ValidationMetrics(samples=35, loss=0.26, chamfer=8634.6, copy_chamfer=1911.0, mean_chamfer=1120.9)
    with torch.no_grad():
        path = export_model(net, make_metadata(net, 0.2, metrics=poor), tmp_path / "poor_T5.pt")
    result = model_daemon.dnctl("load-model", str(path), check=True)
    assert "worse than copying the current image" in result.stderr
    assert model_daemon.status()["model"]["path"] == str(path)
    # and while it stays loaded, status (and watch) say so: set-target would start control with it
    deadline = time.monotonic() + 10
    while not any("the loaded model predicts" in w for w in model_daemon.status()["warnings"]):
        assert time.monotonic() < deadline, model_daemon.status()["warnings"]
        time.sleep(0.2)


def test_load_model_then_set_target_controls_and_stop_idles(model_daemon, rod_model, tmp_path):
    daemon = model_daemon
    result = daemon.dnctl("load-model", str(rod_model), check=True)
    assert "T=5, M=1, 3 channels, 64 px" in result.stdout
    assert "worse than copying" not in result.stderr  # no held-out figures: nothing to warn about
    assert daemon.status()["model"]["horizon"] == 5
    target = tmp_path / "target.png"
    mask = np.zeros((64, 64), np.uint8)
    mask[8:40, 30:34] = 255  # the rod hanging down
    target.write_bytes(png_bytes(mask))
    assert "controlling toward it; mode CONTROL" in daemon.dnctl("set-target", str(target), check=True).stdout
    lines = daemon.dnctl("telemetry", "--count", "5", "--topics", "cycle", check=True).stdout.splitlines()
    cycles = [json.loads(line) for line in lines]
    assert all(c["mode"] == "CONTROL" and c["torque_on"] for c in cycles)
    assert all(isinstance(c["loss_before"], float) and isinstance(c["loss_after"], float) for c in cycles)
    assert all(c["plan_ms"] > 0 and c["timing"]["plan"] > 0 for c in cycles)
    assert all(c["initialiser"] in ("random", "constant", "shift") and c["chamfer"] is not None for c in cycles)
    assert all(abs(c["torque"][0]) <= 0.2 + 1e-9 for c in cycles)
    # a new target switches at once, still controlling; a model cannot be swapped under control
    assert "mode CONTROL" in daemon.dnctl("set-target", str(target), check=True).stdout
    refused = daemon.dnctl("load-model", str(rod_model))
    assert refused.returncode == 2 and "[bad_state]" in refused.stderr
    assert "CONTROL -> IDLE" in daemon.dnctl("stop", check=True).stdout
    assert idle(daemon)
    assert "mode CONTROL" in daemon.dnctl("control", check=True).stdout  # stored target, loaded model
    daemon.dnctl("stop", check=True)
    assert idle(daemon)


def test_client_retries_on_a_new_socket_then_gives_up(daemon):
    """Lazy pirate: a silent daemon (SIGSTOP) costs a timeout per attempt; the client retries on a fresh
    socket and succeeds once the daemon answers again, or gives up after its bounded attempts."""
    import threading

    from tools.client import Client, DaemonUnavailable

    daemon.process.send_signal(signal.SIGSTOP)
    resume = threading.Timer(0.8, daemon.process.send_signal, args=(signal.SIGCONT,))
    try:
        with Client.from_config(daemon.config, timeout_s=0.3, attempts=2) as client:
            with pytest.raises(DaemonUnavailable, match="no reply after 2 attempts"):
                client.call("status")
            assert client.retries == 1  # the second attempt went out on a fresh socket, then it gave up
        resume.start()
        # attempts: 2 cover the 0.8 s stop; the rest are room for a loaded machine to answer after it
        with Client.from_config(daemon.config, timeout_s=0.5, attempts=12) as client:
            assert client.call("status")["mode"] == "IDLE"
            assert client.retries >= 1
    finally:
        resume.cancel()
        daemon.process.send_signal(signal.SIGCONT)


def test_a_captured_background_is_kept_for_the_next_start_of_the_same_camera():
    # A restart (watchdog, Restart=on-failure, reboot) must not fall back to the curtain grey without a word.
    first = DaemonProcess().start()
    try:
        with first.client() as client:
            kept = client.call("capture_background")["kept"]
        assert kept == str(first.state / "background.png") and Path(kept).is_file()
    finally:
        first.stop()
    again = DaemonProcess(sections={"daemon": {"state_dir": str(first.state)}}).start()
    other = DaemonProcess(sections={"daemon": {"state_dir": str(first.state)}, "camera": {"width": 848}})
    try:
        assert again.status()["has_background"]
        assert "perception background restored from" in again.log()
        again.stop()
        other.start()  # another frame size: not its background
        assert not other.status()["has_background"]
        assert "is 640x480, the camera gives 848x480: no background restored" in other.log()
    finally:
        for process in (again, other, first):
            process.stop()
            process.cleanup()
