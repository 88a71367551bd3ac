"""``rod``: a rigid rod with a weight at its tip on one XM430-W350 (the paper's setup A).

The tip weight makes the gravity torque at horizontal (about 0.40 Nm) twice tau_max (0.2 Nm): a constant
torque settles near 30 degrees, so the rod must be swung up dynamically. It starts hanging down (angle 0),
with a seeded jitter of at most ``initial_jitter_rad``. Only gear friction damps it, so pumping works.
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
class RodParams:
    """length_m: axis to tip. rod_mass_kg, tip_mass_kg: the bar and the weight (a disc of tip_radius_m).
    rod_width_m: drawn width of the bar. initial_jitter_rad: bound of the seeded initial angle."""

    length_m: float = 0.30
    rod_mass_kg: float = 0.03
    tip_mass_kg: float = 0.12
    tip_radius_m: float = 0.035
    rod_width_m: float = 0.03
    initial_jitter_rad: float = 0.01

    @property
    def mass(self) -> float:
        return self.rod_mass_kg + self.tip_mass_kg

    @property
    def centre_of_gravity_m(self) -> float:
        """Distance from the axis to the centre of gravity."""
        return (self.rod_mass_kg * self.length_m / 2 + self.tip_mass_kg * self.length_m) / self.mass

    @property
    def moment_about_axis(self) -> float:
        """kg m^2, without the motor's reflected inertia."""
        return (self.rod_mass_kg * self.length_m ** 2 / 3
                + self.tip_mass_kg * (self.length_m ** 2 + self.tip_radius_m ** 2 / 2))

    def gravity_torque_horizontal(self, g: float = 9.81) -> float:
        """Nm needed to hold the rod horizontal."""
        return self.mass * g * self.centre_of_gravity_m


ROD = RodParams()
BAR_SHADE = (226, 232, 235)   # BGR: a white bar
TIP_SHADE = (200, 214, 228)   # the weight, slightly warmer
HOUSING_SHADE = (38, 38, 40)  # the motor: dark, static


class RodWorld(SimWorld):
    """Pose: ``set_pose(angle=rad, velocity=rad/s)``; angle 0 hangs down, positive is counter-clockwise."""

    scene_name = "rod"
    actuator_models = ("XM430-W350",)
    view = View(centre=(0.0, 0.0), extent=2 * (ROD.length_m + ROD.tip_radius_m) * 1.12)
    params = ROD

    def _build(self) -> list[pymunk.Body]:
        p = self.params
        self.space.gravity = (0.0, -9.81)
        moment = p.moment_about_axis + spec_for(self.actuator_models[0]).reflected_inertia
        cog = p.centre_of_gravity_m
        self.rod = pymunk.Body(p.mass, moment - p.mass * cog ** 2)
        self.rod.center_of_gravity = (0.0, -cog)
        self.rod.position = (0.0, 0.0)  # the body origin is the motor axis
        self.space.add(self.rod, pymunk.PivotJoint(self.space.static_body, self.rod, (0.0, 0.0)))
        return [self.rod]

    def _perturb(self) -> None:
        jitter = self.params.initial_jitter_rad
        self._place(float(self._rng.uniform(-jitter, jitter)), 0.0)

    def _place(self, angle: float, velocity: float) -> None:
        self.rod.angle = angle
        self.rod.position = (0.0, 0.0)  # after the angle: the origin is the pivot
        cog = self.rod.local_to_world(self.rod.center_of_gravity)
        self.rod.velocity = (-velocity * cog.y, velocity * cog.x)  # rotation about the pivot
        self.rod.angular_velocity = velocity

    def set_pose(self, angle: float = 0.0, velocity: float = 0.0) -> None:
        self._place(float(angle) + self._zero[0], float(velocity))
        self.settle(0.0)

    def tip_position(self) -> np.ndarray:
        """(2,) metres: the weight's centre."""
        angle = self.rod.angle
        return np.array([self.params.length_m * math.sin(angle), -self.params.length_m * math.cos(angle)])

    def _primitives(self):
        tip = self.tip_position()
        yield Primitive("polyline", np.array([[0.0, 0.0], tip]), self.params.rod_width_m, BAR_SHADE)
        yield Primitive("disc", tip[None, :], 2 * self.params.tip_radius_m, TIP_SHADE)

    def _static_primitives(self):
        yield Primitive("disc", np.zeros((1, 2)), 0.05, HOUSING_SHADE, height_m=0.03, is_object=False)
