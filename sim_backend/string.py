"""``string`` and ``string_floor``: a flexible string on a short arm of one XM430-W350 (setups B and C).

The string is a chain of ``links`` rigid links joined by pivots, with a damped rotary spring at every
joint (bending stiffness and damping); it hangs from the tip of a short arm. In ``string_floor`` a floor
with friction lies below the arm, so the lower part of the string rests on it and is dragged.
The arm is a dark robot part (not in the object mask); the string is drawn as a bright cord
``thickness_m`` wide, thick enough to survive the 64x64 binary image.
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
class StringParams:
    """arm_length_m, arm_mass_kg: the short arm (axis to tip). links: number of links (>= 20).
    length_m, mass_kg: the whole string. bending_stiffness_nm_rad, bending_damping_nms: per joint.
    thickness_m: drawn width and collision diameter. floor_y_m: height of the floor below the axis
    (string_floor only), floor_friction: Coulomb coefficient string/floor. initial_jitter_rad: bound of
    the seeded initial angle of each link. settle_s: settling time of the initial pose with a floor."""

    arm_length_m: float = 0.06
    arm_mass_kg: float = 0.02
    links: int = 24
    length_m: float = 0.32
    mass_kg: float = 0.04
    bending_stiffness_nm_rad: float = 1.5e-3
    bending_damping_nms: float = 1.0e-5
    thickness_m: float = 0.03
    floor_y_m: float = -0.22
    floor_friction: float = 0.8
    initial_jitter_rad: float = 0.02
    settle_s: float = 1.5

    @property
    def link_length_m(self) -> float:
        return self.length_m / self.links

    @property
    def reach_m(self) -> float:
        return self.arm_length_m + self.length_m + self.thickness_m / 2


STRING = StringParams()
STRING_SHADE = (228, 236, 240)  # BGR: a white cord
ARM_SHADE = (44, 44, 46)        # the robot's arm and housing: dark, like the curtain set-up
FLOOR_SHADE = (30, 31, 33)
_NO_SELF_COLLISION = pymunk.ShapeFilter(group=1)


class StringWorld(SimWorld):
    """Pose: ``set_pose(arm=rad, tilt=rad, bend=rad, settle=s)``.

    arm: the arm angle (0 hanging down, counter-clockwise positive). tilt: direction of the first link
    relative to hanging straight down. bend: total turning along the string, spread evenly over the joints
    (a circular arc; 0 is straight). With a floor, a link that would go through it continues along it.
    settle: seconds of physics with the arm held and torque off, so the string hangs (or lies) naturally.
    """

    scene_name = "string"
    actuator_models = ("XM430-W350",)
    view = View(centre=(0.0, 0.0), extent=2 * STRING.reach_m * 1.1)
    params = STRING
    has_floor = False

    def _build(self) -> list[pymunk.Body]:
        p = self.params
        self.space.gravity = (0.0, -9.81)
        arm_moment = p.arm_mass_kg * p.arm_length_m ** 2 / 3 + spec_for(self.actuator_models[0]).reflected_inertia
        self.arm = pymunk.Body(p.arm_mass_kg, arm_moment - p.arm_mass_kg * (p.arm_length_m / 2) ** 2)
        self.arm.center_of_gravity = (0.0, -p.arm_length_m / 2)
        self.arm.position = (0.0, 0.0)  # the origin is the motor axis
        self.space.add(self.arm, pymunk.PivotJoint(self.space.static_body, self.arm, (0.0, 0.0)))
        half = p.link_length_m / 2
        link_mass = p.mass_kg / p.links
        self.links: list[pymunk.Body] = []
        self._read_links = None
        previous, anchor = self.arm, (0.0, -p.arm_length_m)
        for _ in range(p.links):
            link = pymunk.Body(link_mass, link_mass * p.link_length_m ** 2 / 12)
            self.space.add(link, pymunk.PivotJoint(previous, link, anchor, (0.0, half)),
                           pymunk.DampedRotarySpring(previous, link, 0.0, p.bending_stiffness_nm_rad,
                                                     p.bending_damping_nms))
            if self.has_floor:
                shape = pymunk.Segment(link, (0.0, half), (0.0, -half), p.thickness_m / 2)
                shape.friction = 1.0
                shape.filter = _NO_SELF_COLLISION
                self.space.add(shape)
            self.links.append(link)
            previous, anchor = link, (0.0, -half)
        if self.has_floor:
            floor = pymunk.Segment(self.space.static_body, (-2.0, p.floor_y_m), (2.0, p.floor_y_m), 0.0)
            floor.friction = p.floor_friction  # pymunk multiplies the two coefficients
            self.space.add(floor)
        self._lay_out(0.0, 0.0, 0.0, np.zeros(p.links))
        return [self.arm]

    def _perturb(self) -> None:
        jitter = self.params.initial_jitter_rad
        self._lay_out(0.0, 0.0, 0.0, self._rng.uniform(-jitter, jitter, self.params.links))
        if self.has_floor:
            self.settle(self.params.settle_s, hold=[self.arm])

    def _lay_out(self, arm: float, tilt: float, bend: float, extra: np.ndarray) -> None:
        """Place the arm at ``arm`` and the links along a walk from its tip (see set_pose), at rest."""
        p = self.params
        self.arm.angle = arm
        self.arm.position = (0.0, 0.0)
        self.arm.velocity = (0.0, 0.0)
        self.arm.angular_velocity = 0.0
        point = np.array([p.arm_length_m * math.sin(arm), -p.arm_length_m * math.cos(arm)])
        turns = bend / max(1, p.links - 1) * np.arange(p.links) + tilt + extra
        lowest = p.floor_y_m + p.thickness_m / 2 if self.has_floor else -math.inf
        along_floor = None  # the angle of the links lying on the floor, once the walk has reached it
        for link, angle in zip(self.links, turns):
            direction = np.array([math.sin(angle), -math.cos(angle)])
            if along_floor is None and point[1] + direction[1] * p.link_length_m < lowest:
                # Lie down on the floor, heading where the string leans (to the right when straight).
                along_floor = -math.pi / 2 if math.sin(tilt + bend) < -1e-9 else math.pi / 2
                point = np.array([point[0], max(point[1], lowest)])
            if along_floor is not None:
                angle = along_floor
                direction = np.array([math.sin(angle), -math.cos(angle)])
            link.angle = float(angle)
            link.position = tuple(point + direction * p.link_length_m / 2)
            link.velocity = (0.0, 0.0)
            link.angular_velocity = 0.0
            point = point + direction * p.link_length_m

    def set_pose(self, arm: float = 0.0, tilt: float = 0.0, bend: float = 0.0, settle: float = 0.0) -> None:
        self._lay_out(float(arm) + self._zero[0], float(tilt), float(bend), np.zeros(self.params.links))
        self.settle(float(settle), hold=[self.arm])

    def string_points(self) -> np.ndarray:
        """(links + 1, 2) metres: the arm tip and the lower end of every link (the string's centre line)."""
        if self._read_links is None:
            self._read_links = self.pose_reader([self.arm, *self.links])
        poses = self._read_links()
        reach = np.concatenate([[self.params.arm_length_m], np.full(self.params.links, self.params.link_length_m / 2)])
        angle = poses[:, 0]
        return poses[:, 1:] + reach[:, None] * np.stack([np.sin(angle), -np.cos(angle)], axis=1)

    def _primitives(self):
        points = self.string_points()
        yield Primitive("polyline", np.array([[0.0, 0.0], points[0]]), 0.016, ARM_SHADE, is_object=False)
        yield Primitive("polyline", points, self.params.thickness_m, STRING_SHADE)

    def _static_primitives(self):
        yield Primitive("disc", np.zeros((1, 2)), 0.05, ARM_SHADE, height_m=0.03, is_object=False)


class StringFloorWorld(StringWorld):
    """The string on a floor with friction (setup C): the floor is ``floor_y_m`` below the axis."""

    scene_name = "string_floor"
    has_floor = True
    view = View(centre=(0.0, (STRING.reach_m + STRING.floor_y_m) / 2),
                extent=2 * STRING.reach_m * 1.1)

    def _static_primitives(self):
        p = self.params
        left, right = self.view.centre[0] - self.view.extent, self.view.centre[0] + self.view.extent
        bottom = p.floor_y_m - self.view.extent
        yield Primitive("polygon", np.array([[left, p.floor_y_m], [right, p.floor_y_m], [right, bottom],
                                             [left, bottom]]), 0.0, FLOOR_SHADE, is_object=False)
        yield from super()._static_primitives()
