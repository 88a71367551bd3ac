"""``cloth``: a square sheet on a table, folded in half, moved by a 2-DOF arm of two XM430-W210, seen
from above (the paper's setup D, made planar).

pymunk is 2-D, so this scene is the table plane seen by a camera looking straight down. The sheet is a
``grid`` x ``grid`` lattice of point masses with inextensible structural links (slide joints: they resist
stretching, not compression, like cloth), weak shear springs, and Coulomb friction against the table at
every particle. The arm is a planar two-link parallelogram arm whose motors both sit on the base, above
the middle of the fold: motor 1 turns link 1, motor 2 turns link 2 through the parallelogram (so each joint
angle is its link's absolute angle, and each motor's reflected rotor inertia loads its own link). Its
gripper holds the middle of the sheet's far edge (row ``grid - 1``, the flap's free edge). Rotary stops
keep the arm in its workspace: motor 1 within ``shoulder_range_rad`` of its zero, the elbow within
``elbow_range_rad``.

It starts folded: rows 0..F lie flat (F = grid // 2), the rows beyond are folded back over them about row
F (a mirror image), so the flap lies on top and its free edge on the near edge. Turning both motors by
about +180 degrees (the gripper swings round the base, across the fold line) unfolds it. The joint
angles are zero at the folded pose.

Depth (what a camera above the table measures, metres): the table is at ``table_depth_m``. The sheet is
drawn layer by layer: a lattice cell whose corners keep their original orientation is the bottom layer,
``layer_height_m`` above the table; a cell seen mirror-imaged (negative signed area: folded over) lies on
top, one layer higher. So depth = table_depth_m - layers * layer_height_m with layers 1 or 2 (the layer
order of a once-folded sheet). The layer height is exaggerated (a real sheet is about 1 mm thick) so that
the depth channel, normalised over perception.depth_near_m..depth_far_m, shows the layer count; for this
scene depth_near_m = 0.75 and depth_far_m = 0.95 show it best. The arm passes ``arm_height_m`` above.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk

from sim_backend.render import Primitive, View
from sim_backend.world import SimWorld
from sim_backend.xm430 import spec_for


@dataclass(frozen=True)
class ClothParams:
    """grid: particles per side (>= 8; odd, so the gripper holds the middle of an edge). side_m: edge of the
    flat sheet. mass_kg: the whole sheet. table_friction: Coulomb coefficient sheet/table.
    shear_stiffness_n_m, shear_damping_n_s_m: springs across the cell diagonals.
    link_m: length of each arm link; link_mass_kg: each link. shoulder_range_rad: stops of motor 1 around
    its zero; elbow_range_rad: stops of the angle link 2 - link 1.
    table_depth_m, layer_height_m, arm_height_m: depth (see the module text).
    initial_jitter_m: bound of the seeded displacement of each particle."""

    grid: int = 9
    side_m: float = 0.24
    mass_kg: float = 0.03
    table_friction: float = 0.8
    shear_stiffness_n_m: float = 0.5
    shear_damping_n_s_m: float = 0.002
    link_m: float = 0.07
    link_mass_kg: float = 0.04
    shoulder_range_rad: tuple[float, float] = (-1.5, 3.6)
    elbow_range_rad: tuple[float, float] = (0.25, 2.9)
    table_depth_m: float = 0.9
    layer_height_m: float = 0.03
    arm_height_m: float = 0.08
    initial_jitter_m: float = 0.001

    @property
    def spacing_m(self) -> float:
        return self.side_m / (self.grid - 1)

    @property
    def fold_row(self) -> int:
        return self.grid // 2

    @property
    def base(self) -> tuple[float, float]:
        """The arm's base axis: above the middle of the fold line."""
        return (self.side_m / 2, self.fold_row * self.spacing_m)

    @property
    def gripped(self) -> int:
        """Index (row-major) of the particle the gripper holds: the middle of the far edge."""
        return (self.grid - 1) * self.grid + self.grid // 2


CLOTH = ClothParams()
FRONT_SHADE = (214, 222, 230)  # BGR: the sheet's upper side, a light fabric
BACK_SHADE = (178, 196, 222)   # its other side, seen where it is folded over (warmer, a little darker)
ARM_SHADE = (46, 46, 48)       # the robot: dark
HOUSING_SHADE = (38, 38, 40)


def _cell_corners(grid: int) -> np.ndarray:
    """(cells, 4) particle indices of each lattice cell, counter-clockwise in the flat sheet."""
    rows, cols = np.meshgrid(np.arange(grid - 1), np.arange(grid - 1), indexing="ij")
    base = (rows * grid + cols).ravel()
    return np.stack([base, base + 1, base + grid + 1, base + grid], axis=1)


def _signed_areas(quads: np.ndarray) -> np.ndarray:
    """(K, 4, 2) polygons -> (K,) signed areas (positive counter-clockwise)."""
    x, y = quads[..., 0], quads[..., 1]
    return 0.5 * np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1)


class ClothWorld(SimWorld):
    """Pose: ``set_pose(unfold=fraction, settle=s)``.

    unfold: 0 the initial fold, 1 the flat sheet; between, the flap rotated that fraction of the way about
    the fold line (seen from above its rows lie at cos(pi * (1 - unfold)) of their distance from the fold).
    The arm is put where the gripped particle is (elbow to the right). settle: seconds of physics with
    torque off afterwards.
    """

    scene_name = "cloth"
    actuator_models = ("XM430-W210", "XM430-W210")
    uses_depth = True
    params = CLOTH
    view = View(centre=CLOTH.base, extent=0.7, background_depth_m=CLOTH.table_depth_m,
                object_depth_m=CLOTH.table_depth_m)
    solver_iterations = 8

    def _build(self) -> list[pymunk.Body]:
        p = self.params
        if p.grid < 8 or p.grid % 2 == 0:
            raise ValueError(f"cloth grid: odd and >= 8, got {p.grid}")
        n, s = p.grid, p.spacing_m
        self.space.gravity = (0.0, 0.0)  # gravity is into the table: it only gives the friction
        particle_mass = p.mass_kg / (n * n)
        self.particles: list[pymunk.Body] = []
        for _ in range(n * n):
            body = pymunk.Body(particle_mass, math.inf)  # point masses: no rotation
            friction = pymunk.PivotJoint(self.space.static_body, body, (0.0, 0.0), (0.0, 0.0))
            friction.max_bias = 0.0  # a velocity constraint only: Coulomb friction, not a position lock
            friction.max_force = p.table_friction * particle_mass * 9.81
            self.space.add(body, friction)
            self.particles.append(body)
        index = np.arange(n * n).reshape(n, n)

        def pairs(dr: int, dc: int):
            for r in range(n):
                for c in range(n):
                    if 0 <= r + dr < n and 0 <= c + dc < n:
                        yield self.particles[index[r, c]], self.particles[index[r + dr, c + dc]]

        for dr, dc in ((0, 1), (1, 0)):
            for a, b in pairs(dr, dc):
                self.space.add(pymunk.SlideJoint(a, b, (0, 0), (0, 0), 0.3 * s, s))
        for dr, dc in ((1, 1), (1, -1)):
            for a, b in pairs(dr, dc):
                self.space.add(pymunk.DampedSpring(a, b, (0, 0), (0, 0), math.sqrt(2) * s,
                                                   p.shear_stiffness_n_m, p.shear_damping_n_s_m))
        self._cells = _cell_corners(n)
        self._read_particles = None
        self._lay_out(0.0)
        # The arm: two links along their local x axes; link 1 pivots on the base, link 2 on link 1's tip.
        reflected = spec_for(self.actuator_models[0]).reflected_inertia
        self.links: list[pymunk.Body] = []
        for _ in range(2):
            link = pymunk.Body(p.link_mass_kg, p.link_mass_kg * p.link_m ** 2 / 12 + reflected)
            link.center_of_gravity = (p.link_m / 2, 0.0)
            self.links.append(link)
        first, second = self.links
        self._grip = self.particles[p.gripped]
        self._place_arm()
        self.space.add(first, second,
                       pymunk.PivotJoint(self.space.static_body, first, p.base),
                       pymunk.PivotJoint(first, second, (p.link_m, 0.0), (0.0, 0.0)),
                       pymunk.PivotJoint(second, self._grip, (p.link_m, 0.0), (0.0, 0.0)))
        low, high = p.shoulder_range_rad
        self.space.add(pymunk.RotaryLimitJoint(self.space.static_body, first, first.angle + low,
                                               first.angle + high),
                       pymunk.RotaryLimitJoint(first, second, *p.elbow_range_rad))
        return self.links

    def _place_arm(self) -> None:
        """Links at rest with the gripper on the gripped particle, elbow to the right of base->gripper."""
        p = self.params
        base = np.array(p.base)
        target = np.array(tuple(self._grip.position)) - base
        distance = min(float(np.hypot(*target)), 2 * p.link_m * 0.999)
        heading = math.atan2(target[1], target[0])
        half_angle = math.acos(distance / (2 * p.link_m))
        first, second = self.links
        first.angle = heading - half_angle
        first.position = tuple(base)
        second.angle = heading + half_angle
        second.position = tuple(base + p.link_m * np.array([math.cos(first.angle), math.sin(first.angle)]))
        for link in self.links:
            link.velocity = (0.0, 0.0)
            link.angular_velocity = 0.0

    def _lay_out(self, unfold: float) -> None:
        """Particles at rest: rows up to the fold flat, the flap rows rotated about the fold line."""
        p = self.params
        s, fold = p.spacing_m, p.fold_row
        reach = math.cos(math.pi * (1.0 - unfold))
        for r in range(p.grid):
            y = r * s if r <= fold else fold * s + (r - fold) * s * reach
            for c in range(p.grid):
                body = self.particles[r * p.grid + c]
                body.position = (c * s, y)
                body.velocity = (0.0, 0.0)

    def _perturb(self) -> None:
        jitter = self.params.initial_jitter_m
        for body, offset in zip(self.particles, self._rng.uniform(-jitter, jitter, (len(self.particles), 2))):
            if body is not self._grip:
                body.position = (body.position.x + offset[0], body.position.y + offset[1])

    def set_pose(self, unfold: float = 0.0, settle: float = 0.0) -> None:
        if not 0.0 <= unfold <= 1.0:
            raise ValueError(f"unfold: a fraction in 0..1, got {unfold}")
        self._lay_out(float(unfold))
        self._place_arm()
        self.settle(float(settle))

    def particle_positions(self) -> np.ndarray:
        """(grid * grid, 2) metres, row-major from the near edge (row 0)."""
        if self._read_particles is None:
            self._read_particles = self.pose_reader(self.particles)
        return self._read_particles()[:, 1:]

    def folded_cells(self) -> np.ndarray:
        """(cells,) bool: the lattice cells seen mirror-imaged from above (folded over: the top layer)."""
        return _signed_areas(self.particle_positions()[self._cells]) < 0.0

    def arm_points(self) -> np.ndarray:
        """(3, 2) metres: base, elbow, gripper."""
        first, second = self.links
        return np.array([self.params.base, tuple(second.position),
                         tuple(second.local_to_world((self.params.link_m, 0.0)))])

    def _primitives(self):
        p = self.params
        quads = self.particle_positions()[self._cells]
        folded = _signed_areas(quads) < 0.0
        yield Primitive("polygons", quads[~folded], 0.0, FRONT_SHADE, height_m=p.layer_height_m, antialias=False)
        if folded.any():
            yield Primitive("polygons", quads[folded], 0.0, BACK_SHADE, height_m=2 * p.layer_height_m,
                            antialias=False)
        yield Primitive("polyline", self.arm_points(), 0.016, ARM_SHADE, height_m=p.arm_height_m,
                        is_object=False)
        # The motors' housing is above the sheet, so it is drawn over it (not into the background).
        yield Primitive("disc", np.array([p.base]), 0.05, HOUSING_SHADE, height_m=p.arm_height_m + 0.02,
                        is_object=False)
