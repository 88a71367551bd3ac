"""Perception against the simulator's ground truth: the binary image of a rendered frame matches the mask of
the true geometry (cropped and resized the same way), and flow follows the rod's known motion."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from drivers.clock import LockstepClock
from model.config import PerceptionConfig
from model.perception import Perception
from sim_backend.config import SimConfig
from sim_backend.render import SHIFT
from sim_backend.scenes import make_world


def true_binary(mask: np.ndarray, config: PerceptionConfig) -> np.ndarray:
    """(480, 640) bool -> (S, S) {0, 1}: crop to the ROI, area-resize, a pixel is object if half covered."""
    x, y, w, h = config.roi
    coverage = cv2.resize(mask[y:y + h, x:x + w].astype(np.float32), (config.size, config.size),
                          interpolation=cv2.INTER_AREA)
    return (coverage >= 0.5).astype(np.uint8)


def iou(a, b) -> float:
    a, b = a.astype(bool), b.astype(bool)
    return float((a & b).sum() / max(1, (a | b).sum()))


def rod_at(angle: float, seed: int = 3):
    world = make_world(SimConfig(scene="rod", clock="lockstep", seed=seed), LockstepClock())
    world.set_pose(angle=angle)
    return world


@pytest.mark.parametrize("angle", [-2.8, -1.6, -0.9, -0.3, 0.4, 1.1, 2.0, 3.0])
def test_rod_mask_matches_true_geometry(angle):
    config = PerceptionConfig()
    world = rod_at(angle)
    percept = Perception(config).process(world.render())
    truth = true_binary(world.true_mask(), config)
    assert truth.sum() > 40  # the rod and its weight are in view
    assert iou(percept.binary, truth) >= 0.9


def test_rod_mask_over_a_sweep_of_poses_with_and_without_background():
    """41 poses, with the uniform curtain and with a captured (empty) background frame. The rod is about
    2.5 px wide at 64x64: where a whole edge column sits at 47-53 % coverage (the rod exactly vertical) one
    column more or less costs 10-20 % IoU, so single poses may dip; the sweep must stay high."""
    config = PerceptionConfig()
    world = rod_at(0.0, seed=1)
    empty, _ = world.renderer().frame([])
    for background in (None, empty):
        perception = Perception(config)
        if background is not None:
            perception.set_background(background)
        ious = []
        for angle in np.linspace(-3.1, 3.1, 41):
            world.set_pose(angle=angle)
            ious.append(iou(perception.process(world.render()).binary, true_binary(world.true_mask(), config)))
        ious = np.array(ious)
        assert ious.mean() >= 0.95 and np.mean(ious >= 0.9) >= 0.9 and ious.min() >= 0.75


@pytest.mark.parametrize("velocity", [3.0, -3.0])
def test_flow_follows_the_swinging_rod(velocity):
    """Hanging down (angle 0) and turning counter-clockwise the tip moves right (+x) in the image; the flow
    at the weight has that sign and roughly the size of the tip's displacement in one frame."""
    config = PerceptionConfig()
    perception = Perception(config)
    clock = LockstepClock()
    world = make_world(SimConfig(scene="rod", clock="lockstep", seed=1), clock)
    world.set_pose(angle=-0.1 * np.sign(velocity), velocity=velocity)
    perception.process(world.render())
    before = world.tip_position()
    clock.advance(1 / 30)
    world.advance_to(clock.now())
    percept = perception.process(world.render())
    moved_m = world.tip_position() - before
    metres_per_pixel = world.view.extent / config.size
    expected_px = moved_m[0] / metres_per_pixel
    tip = world.renderer().to_pixels(world.tip_position()[None, :])[0] / (1 << SHIFT)  # fixed-point pixels
    col = int((tip[0] - config.roi[0]) * config.size / config.roi[2])
    row = int((tip[1] - config.roi[1]) * config.size / config.roi[3])
    window = (slice(row - 2, row + 3), slice(col - 2, col + 3))
    measured_px = float(np.mean(percept.flow[0][window])) * config.flow_scale
    assert np.sign(measured_px) == np.sign(expected_px) == np.sign(velocity)
    assert measured_px == pytest.approx(expected_px, rel=0.5)


@pytest.mark.parametrize("scene", ["string", "string_floor", "cloth"])
def test_flexible_scenes_under_random_torque_match_their_truth(scene):
    """The flexible scenes while the RECORD policy moves them: mean IoU >= 0.9 over 20 sampled frames; the
    cloth's depth channel is in [0, 1] and reads the sheet nearer (higher) than the table around it."""
    from drivers.excitation import RandomTorque
    clock = LockstepClock()
    world = make_world(SimConfig(scene=scene, clock="lockstep", seed=1), clock)
    world.set_torque_enabled(True)
    policy = RandomTorque(world.tau_max, 0.1, seed=0)
    config = PerceptionConfig()
    perception = Perception(config, use_depth=world.uses_depth)
    ious = []
    for k in range(200):
        world.apply_torque(policy.next())
        clock.advance(1 / 30)
        world.advance_to(clock.now())
        if k % 10 == 9:
            percept = perception.process(world.render())
            ious.append(iou(percept.binary, true_binary(world.true_mask(), config)))
    assert np.mean(ious) >= 0.9 and min(ious) >= 0.8
    assert (percept.depth is not None) == (scene == "cloth")
    if percept.depth is not None:
        assert 0.0 <= percept.depth.min() and percept.depth.max() <= 1.0
        sheet = percept.binary.astype(bool)
        assert np.median(percept.depth[sheet]) > np.median(percept.depth[~sheet]) + 0.1
