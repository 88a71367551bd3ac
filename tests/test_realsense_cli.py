"""``dnctl camera list|snapshot`` without a camera (the SDK's device list emptied: these run on the lab rig too)."""
import cv2
import numpy as np
import pyrealsense2  # noqa: F401  installed by make install: a broken install fails, never skips

from tools.cli import main


def no_camera(monkeypatch):
    """The real SDK, seeing no device, whether or not a D435 is plugged in."""
    monkeypatch.setattr("drivers.realsense.source.list_devices", lambda rs=None: [])


def test_camera_list_says_when_there_is_no_camera(capsys, monkeypatch):
    no_camera(monkeypatch)
    assert main(["camera", "list"]) == 1
    assert "no RealSense camera found" in capsys.readouterr().out


def test_snapshot_writes_colour_and_depth_pngs(tmp_path, capsys):
    out = tmp_path / "frame.png"
    assert main(["camera", "snapshot", "--backend", "fake", "--depth", "--warmup", "0", "--out", str(out)]) == 0
    color = cv2.imread(str(out))
    depth = cv2.imread(str(tmp_path / "frame-depth.png"), cv2.IMREAD_UNCHANGED)
    assert color.shape == (480, 640, 3) and depth.dtype == np.uint16 and int(depth[0, 0]) == 1000
    assert "depth aligned to colour" in capsys.readouterr().out


def test_snapshot_without_a_camera_is_a_clear_error(tmp_path, capsys, monkeypatch):
    no_camera(monkeypatch)
    assert main(["camera", "snapshot", "--out", str(tmp_path / "x.png"), "--warmup", "0"]) == 2
    assert "no RealSense camera found" in capsys.readouterr().err
