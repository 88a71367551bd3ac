"""Physics of the scenes: behaviour that the method depends on, asserted so that it can fail."""
import math

import numpy as np
import pytest

from drivers.clock import LockstepClock
from sim_backend.config import SimConfig
from drivers.excitation import RandomTorque
from sim_backend.rod import ROD
from sim_backend.scenes import SCENE_BUILDERS, make_world

FPS = 30


def world_of(scene, seed=0):
    world = make_world(SimConfig(scene=scene, clock="lockstep", seed=seed), LockstepClock())
    world.set_torque_enabled(True)
    return world


def drive(world, policy, seconds):
    """Run at 30 Hz: policy(world) -> torque (M,) each frame; returns (frames, M) joint angles."""
    angles = []
    for _ in range(int(round(seconds * FPS))):
        world.apply_torque(policy(world))
        world.advance_to(world.time + 1 / FPS)
        angles.append(world.joint_angles)
    return np.array(angles)


def test_the_tip_weight_makes_horizontal_unholdable():
    assert ROD.gravity_torque_horizontal() > 1.5 * 0.2


def test_zero_torque_keeps_the_rod_down():
    angles = drive(world_of("rod"), lambda w: np.zeros(1), 5.0)
    assert np.abs(angles).max() < 0.02  # only the seeded jitter (0.01 rad) and its swing


def test_constant_tau_max_from_rest_cannot_raise_the_rod_to_horizontal_and_hold_it():
    angles = drive(world_of("rod"), lambda w: w.tau_max, 8.0)[:, 0]
    assert angles.max() < math.pi / 2  # never reaches horizontal
    settled = angles[-2 * FPS:]
    assert np.ptp(settled) < 0.05 and settled.mean() < math.radians(45)  # rests well below it


def test_pumping_within_tau_max_brings_the_rod_above_horizontal():
    def pump(world):  # torque follows the velocity sign: energy goes in on every swing
        return world.tau_max * (1.0 if world.joint_velocities[0] >= 0 else -1.0)

    angles = drive(world_of("rod"), pump, 10.0)[:, 0]
    assert np.abs(angles).max() > math.pi / 2


@pytest.mark.parametrize("scene", ["string", "string_floor"])
def test_the_string_bends_while_it_moves(scene):
    world = world_of(scene)
    deviation = []

    def swing(w):
        points = w.string_points()
        start, end = points[0], points[-1]
        chord = (end - start) / np.linalg.norm(end - start)
        offsets = points - start
        deviation.append(np.abs(offsets[:, 0] * chord[1] - offsets[:, 1] * chord[0]).max())
        return w.tau_max * math.copysign(1.0, math.sin(2 * math.pi * 1.2 * w.time))

    drive(world, swing, 3.0)
    assert max(deviation[FPS:]) > 0.1 * world.params.length_m  # not a straight line


def test_on_the_floor_the_string_comes_to_rest_sooner_than_in_the_air():
    def time_to_rest(scene):
        world = world_of(scene)
        excite = RandomTorque(world.tau_max, 0.1, seed=5)
        drive(world, lambda w: excite.next(), 2.0)
        previous = world.string_points()
        for frame in range(20 * FPS):
            world.apply_torque(np.zeros(1))
            world.advance_to(world.time + 1 / FPS)
            points = world.string_points()
            if np.abs(points - previous).max() * FPS < 0.01:  # every point slower than 1 cm/s
                return frame / FPS
            previous = points
        return math.inf

    on_floor, in_air = time_to_rest("string_floor"), time_to_rest("string")
    assert on_floor < 0.5 * in_air


@pytest.mark.parametrize("scene", sorted(SCENE_BUILDERS))
def test_the_whole_scene_stays_inside_the_roi(scene):
    world = world_of(scene, seed=2)
    x, y, w, h = world.roi()
    policy = RandomTorque(world.tau_max, 0.1, seed=2)
    for frame in range(12 * FPS):
        world.apply_torque(policy.next())
        world.advance_to(world.time + 1 / FPS)
        if frame % 10 == 0:
            mask = world.true_mask()
            assert mask.any()
            inside = np.zeros_like(mask)
            inside[y + 2:y + h - 2, x + 2:x + w - 2] = True
            assert not (mask & ~inside).any(), f"object outside the ROI at frame {frame}"


def test_the_cloth_starts_folded_and_depth_shows_the_layers():
    world = world_of("cloth")
    folded = world.folded_cells()
    assert folded.mean() == pytest.approx(0.5, abs=0.01)  # the flap covers the other half
    frame = world.render()
    mask = world.true_mask()
    p = world.params
    table, one, two = p.table_depth_m, p.table_depth_m - p.layer_height_m, p.table_depth_m - 2 * p.layer_height_m
    assert abs(np.median(frame.depth[~mask]) - table) < 0.005
    assert abs(np.median(frame.depth[mask]) - two) < 0.005  # seen from above, all of it is two layers
    world.set_pose(unfold=1.0)
    assert not world.folded_cells().any()
    frame, mask = world.render(), world.true_mask()
    assert abs(np.median(frame.depth[mask]) - one) < 0.005
    assert mask.sum() > 1.8 * world.renderer().scale ** 2 * p.side_m ** 2 / 2  # twice the folded area


def test_the_cloth_arm_keeps_hold_and_the_sheet_does_not_tear():
    world = world_of("cloth", seed=1)
    policy = RandomTorque(world.tau_max, 0.1, seed=1)
    p = world.params
    for _ in range(6 * FPS):
        world.apply_torque(policy.next())
        world.advance_to(world.time + 1 / FPS)
        grid = world.particle_positions().reshape(p.grid, p.grid, 2)
        links = np.concatenate([np.linalg.norm(np.diff(grid, axis=0), axis=2).ravel(),
                                np.linalg.norm(np.diff(grid, axis=1), axis=2).ravel()])
        assert links.max() < 1.25 * p.spacing_m
        assert np.linalg.norm(world.arm_points()[2] - grid[-1, p.grid // 2]) < 0.002


def test_set_pose_puts_each_scene_in_the_described_state():
    rod = world_of("rod")
    rod.set_pose(angle=2.0)
    assert rod.joint_angles[0] == pytest.approx(2.0)
    assert rod.tip_position() == pytest.approx([ROD.length_m * math.sin(2.0), -ROD.length_m * math.cos(2.0)])
    string = world_of("string")
    string.set_pose(arm=1.0, bend=math.pi)
    points = string.string_points()
    assert string.joint_angles[0] == pytest.approx(1.0)
    assert np.linalg.norm(points[-1] - points[0]) < 0.7 * string.params.length_m  # an arc, not a line
    string.set_pose(arm=0.0, settle=1.0)
    assert np.abs(string.string_points()[:, 0]).max() < 0.01  # hangs straight down after settling
    with pytest.raises(TypeError, match="'angle'"):  # the rod's key: the string has none of that name
        string.set_pose(angle=1.0)


@pytest.mark.parametrize("scene", sorted(SCENE_BUILDERS))
def test_render_empty_is_the_workspace_without_the_object(scene):
    # What `dnctl capture-background` would capture: where the object is, the empty frame shows the dark
    # background; everywhere else it matches a live frame up to the sensor noise.
    world = world_of(scene)
    live, empty = world.render(), world.render_empty()
    mask = world.true_mask()
    assert mask.any() and live.color.shape == empty.color.shape
    grey_live = live.color.astype(np.float64).mean(axis=2)
    grey_empty = empty.color.astype(np.float64).mean(axis=2)
    assert grey_live[mask].mean() > grey_empty[mask].mean() + 50
    assert np.abs(grey_live[~mask] - grey_empty[~mask]).mean() < 10


@pytest.mark.parametrize("scene", ["rod", "cloth"])
def test_renderer_to_world_inverts_to_pixels(scene):
    renderer = world_of(scene).renderer()
    points = np.array([[0.0, 0.0], [0.1, -0.2], [-0.25, 0.05]])
    fixed = renderer.to_pixels(points).astype(np.float64) / 16  # SHIFT = 4 fractional bits
    x, y = renderer.to_world(fixed[:, 0], fixed[:, 1])
    assert np.allclose(np.stack([x, y], axis=1), points, atol=1 / 16 / renderer.scale)
