"""`dnctl sim preview` and `dnctl sim target`: the pictures are written and show the object clearly."""
import cv2
import numpy as np
import pytest

from daemon.config import load_config
from daemon.recorder import torque_resolution
from sim_backend.preview import TILE, object_contrast
from sim_backend.scenes import SCENE_BUILDERS
from tools.cli import main
from tools.cmd_sim import preview_run


@pytest.mark.parametrize("scene", sorted(SCENE_BUILDERS))
def test_preview_writes_a_png_in_which_the_object_is_clearly_visible(scene, tmp_path, capsys):
    out = tmp_path / f"{scene}.png"
    assert main(["sim", "preview", "--scene", scene, "--seconds", "1", "--frames", "4", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    sheet = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    rows = 2 if SCENE_BUILDERS[scene].uses_depth else 1
    assert sheet.shape == (28 + rows * TILE, 4 * TILE)
    tiles = sheet[28:28 + TILE].reshape(TILE, 4, TILE).transpose(1, 0, 2)[:, 50:]  # below the labels
    for tile in tiles:
        assert np.median(tile) < 45  # the dark curtain
        assert (tile > 150).mean() > 0.01  # the bright object
    run = preview_run(load_config(None, [f"sim.scene={scene}", "sim.clock=lockstep"]), 1.0, keep=4)
    assert object_contrast(run) > 100  # object vs background grey levels inside the ROI, after noise


@pytest.mark.parametrize("scene", ["rod", "cloth"])
def test_the_preview_runs_under_the_record_excitation(scene):
    """What a scene is looked at under is what `dnctl record` trains from: record.tau_max, record.dtau_max
    and the current grid (it used 0.1 Nm/frame within the motors' tau_max, off the grid)."""
    config = load_config(None, [f"sim.scene={scene}", "sim.clock=lockstep", "record.tau_max=0.15",
                                "record.dtau_max=0.02"])
    run = preview_run(config, 2.0, keep=60)  # every frame: 2 s at 30 frames/s
    assert len(run.torque) == 60 and run.tau_max.tolist() == [0.15] * run.torque.shape[1]
    assert run.dtau_max.tolist() == [0.02] * run.torque.shape[1]
    assert np.abs(run.torque).max() <= 0.15 + 1e-9
    assert np.abs(np.diff(run.torque, axis=0)).max() <= 0.02 + 1e-9
    assert np.abs(run.torque).max() > 0.05  # it did move
    grid = torque_resolution(config.motors, SCENE_BUILDERS[scene].actuator_models)
    assert np.allclose(run.torque / grid, np.rint(run.torque / grid), atol=1e-6)
    again = preview_run(config, 2.0, keep=60)
    assert np.array_equal(run.torque, again.torque)  # seeded with sim.seed where record.seed is -1


def test_sim_target_writes_the_binary_image_of_the_described_state(tmp_path):
    out, frame = tmp_path / "t.png", tmp_path / "frame.png"
    assert main(["sim", "target", "--scene", "rod", "--pose", "angle=1.5708", "--out", str(out),
                 "--frame", str(frame)]) == 0
    binary = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    assert binary.shape == (64, 64) and set(np.unique(binary)) == {0, 255}
    ys, xs = np.nonzero(binary)
    assert xs.mean() > 40 and abs(ys.mean() - 32) < 4  # horizontal, to the right of the axis (centre)
    assert cv2.imread(str(frame)).shape == (480, 640, 3)
    camera = tmp_path / "camera.png"
    assert main(["sim", "target", "--scene", "cloth", "--pose", "unfold=1", "--camera", "--out", str(camera)]) == 0
    assert cv2.imread(str(camera)).shape == (480, 640, 3)


def test_sim_target_takes_the_scene_of_the_config_without_scene(tmp_path, capsys):
    out = tmp_path / "t.png"
    assert main(["--set", "sim.scene=string", "sim", "target", "--pose", "arm=1.0", "--out", str(out)]) == 0
    assert capsys.readouterr().out.startswith("string: wrote the 64x64 binary target")


@pytest.mark.parametrize("scene, pose, message", [
    ("rod", "angel=1", "angle, velocity"), ("rod", "angle=up", "not a number"),
    ("rod", "angle=0.3,angle=0.5", "angle given twice"), ("rod", "angle=1e30", "not a finite number in"),
    ("string", "settle=1e6", "settle: '1e6' is not a finite number in 0..60"),  # it ran for minutes
    ("string", "settle=-1", "in 0..60"), ("string", "bend=100", "bend: '100'"),
])
def test_a_bad_pose_is_refused_with_the_accepted_keys(scene, pose, message, tmp_path, capsys):
    assert main(["sim", "target", "--scene", scene, "--pose", pose, "--out", str(tmp_path / "t.png")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "t.png").exists()
