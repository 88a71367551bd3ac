"""SimWorld: one simulated robot (pymunk space, XM430 actuators, camera image formation) on one clock.

Time is lazy: nothing runs in the background. ``advance_to(t)`` integrates fixed substeps of
1 / SimConfig.physics_hz up to clock time t (devices call it whenever they are read or written), and the
commanded current is held between writes (zero-order hold). With a LockstepClock the world is therefore
exactly reproducible; with a RealClock it follows the wall clock in bursts.

Joint angles are zero at the scene's initial pose and positive counter-clockwise as seen by the camera
(world x right, y up). A scene subclass builds its bodies in ``_build`` (returning one driven body per
actuator, each pivoted on the ground at its motor axis), lists what to draw in ``_primitives`` and puts
itself in a described state in ``set_pose``.
"""
from __future__ import annotations

import abc
import collections
import math
from dataclasses import dataclass
from typing import Callable, ClassVar, Iterable, Optional

import numpy as np
import pymunk
import pymunk.batch

from drivers.config import MODEL_TAU_MAX
from drivers.dynamixel.units import (current_limit_units, position_to_rad, rad_s_to_velocity, rad_to_position,
                                     velocity_to_rad_s)
from drivers.types import CameraFrame
from sim_backend.config import SimConfig
from sim_backend.render import Primitive, Renderer, View, roi_of
from sim_backend.xm430 import DEFAULT_CURRENT_LIMIT_UNITS, SimulatedXM430, spec_for

# Time comparisons tolerate this much float error (s): a read at exactly k/hz must see step k.
_TIME_EPS = 1e-9


@dataclass(frozen=True)
class SensorReading:
    """What the motors report, quantised like an XM430: position (M,) rad (4096 counts/rev), velocity (M,)
    rad/s (0.229 rpm units), current_raw (M,) int32 in 2.69 mA units, time: world seconds of the sample."""

    position: np.ndarray
    velocity: np.ndarray
    current_raw: np.ndarray
    time: float


class SimWorld(abc.ABC):
    """The interface of every scene (see docs/simulation.md for each scene's parameters and poses)."""

    scene_name: ClassVar[str]
    actuator_models: ClassVar[tuple[str, ...]]
    uses_depth: ClassVar[bool] = False
    view: ClassVar[View]
    # Constraint solver iterations per substep: enough for the scene's joint chains to stay together.
    solver_iterations: ClassVar[int] = 10

    def __init__(self, sim: SimConfig, clock, current_limit_a: Optional[float] = None):
        self.sim = sim
        self._clock = clock
        self._dt = 1.0 / sim.physics_hz
        self._rng = np.random.default_rng([sim.seed, 0x1417])  # initial-state jitter of the scene
        limit_units = (DEFAULT_CURRENT_LIMIT_UNITS if current_limit_a is None
                       else current_limit_units(current_limit_a))  # as the hardware bus rounds it
        self.space = pymunk.Space()
        self.space.solver_mode = pymunk.SolverMode.BASELINE  # the deterministic, documented solver
        self.space.iterations = self.solver_iterations
        drives = self._build()
        if len(drives) != len(self.actuator_models):
            raise RuntimeError(f"{type(self).__name__}: {len(drives)} driven bodies for "
                               f"{len(self.actuator_models)} actuators")
        motors = []
        for model, body in zip(self.actuator_models, drives):
            spec = spec_for(model)
            # Stable Coulomb smoothing for an explicit step on the lightest load this joint can have.
            smoothing = max(0.01, 2.0 * spec.coulomb_friction_nm * self._dt / spec.reflected_inertia)
            motors.append(SimulatedXM430(spec, limit_units, friction_smoothing_rad_s=smoothing))
        self.motors: tuple[SimulatedXM430, ...] = tuple(motors)
        self._drives: tuple[pymunk.Body, ...] = tuple(drives)
        self._actuated = tuple(zip(self.motors, self._drives))
        self._t0 = float(clock.now())
        self._steps = 0
        self._history = None
        self._renderers: dict[tuple[int, int, bool], Renderer] = {}
        self._frames = 0
        self._zero = np.array([body.angle for body in drives])  # the nominal initial pose, before jitter
        self._perturb()
        latency_steps = int(round(sim.sensor_latency_s * sim.physics_hz))
        if latency_steps > 0:
            self._history = collections.deque([self._sample()], maxlen=latency_steps + 1)

    # ---- the scene's part --------------------------------------------------------------------------
    @abc.abstractmethod
    def _build(self) -> list[pymunk.Body]:
        """Add bodies and constraints to ``self.space``; return the driven body of each actuator."""

    @abc.abstractmethod
    def _primitives(self) -> Iterable[Primitive]:
        """What the camera sees now, far to near (later primitives cover earlier ones, in depth too)."""

    def _perturb(self) -> None:
        """Apply the seeded jitter of the initial state (``self._rng``), after the encoder zero is taken."""

    def _static_primitives(self) -> Iterable[Primitive]:
        """Parts that never move (motor housings, a floor): drawn once into the background bank."""
        return ()

    @abc.abstractmethod
    def set_pose(self, **pose: float) -> None:
        """Put the scene in a described state (keys documented per scene); velocities become zero unless
        the scene takes one (the rod's ``velocity``)."""

    # ---- the interface -----------------------------------------------------------------------------
    @property
    def num_actuators(self) -> int:
        return len(self.actuator_models)

    @property
    def tau_max(self) -> np.ndarray:
        """(M,) Nm: the paper's torque limit of each actuator's model (motors.tau_max may override it)."""
        return np.array([MODEL_TAU_MAX[model] for model in self.actuator_models])

    @property
    def time(self) -> float:
        """World time in clock seconds (the clock time of the last integrated substep)."""
        return self._t0 + self._steps * self._dt

    @property
    def joint_angles(self) -> np.ndarray:
        """(M,) rad, exact (not quantised): zero at the initial pose, counter-clockwise positive."""
        return np.array([body.angle for body in self._drives]) - self._zero

    @property
    def joint_velocities(self) -> np.ndarray:
        """(M,) rad/s, exact."""
        return np.array([body.angular_velocity for body in self._drives])

    def advance_to(self, t: float) -> None:
        """Integrate substeps until the world time reaches clock time ``t`` (never backwards)."""
        target = math.floor((t - self._t0) * self.sim.physics_hz + _TIME_EPS * self.sim.physics_hz)
        if target > self._steps:
            self.step(target - self._steps)

    def step(self, substeps: int) -> None:
        """Integrate ``substeps`` fixed substeps; the motors' torque is updated at each one."""
        space_step, dt, actuated, history = self.space.step, self._dt, self._actuated, self._history
        for _ in range(substeps):
            for motor, body in actuated:
                body.torque = motor.shaft_torque(body.angular_velocity)
            space_step(dt)
            if history is not None:
                self._steps += 1
                history.append(self._sample())
        if history is None:
            self._steps += substeps

    def set_torque_enabled(self, enabled: bool) -> None:
        for motor in self.motors:
            motor.set_torque_enabled(enabled)

    def apply_current(self, units) -> np.ndarray:
        """Goal Current (M,) in 2.69 mA units, held until the next call. Returns the units set (clipped)."""
        units = np.asarray(units)
        if units.shape != (self.num_actuators,):
            raise ValueError(f"units: expected shape ({self.num_actuators},), got {units.shape}")
        return np.array([motor.set_goal_current(int(u)) for motor, u in zip(self.motors, units)], np.int32)

    def apply_torque(self, tau) -> np.ndarray:
        """Hold torque ``tau`` (M,) Nm from now on (quantised to current units with the motors' own torque
        constant). Returns the torque (M,) Nm that the quantised current corresponds to."""
        tau = np.asarray(tau, dtype=np.float64)
        if tau.shape != (self.num_actuators,) or not np.all(np.isfinite(tau)):
            raise ValueError(f"tau: expected ({self.num_actuators},) finite Nm, got {tau!r}")
        units = self.apply_current([motor.torque_to_units(float(t)) for motor, t in zip(self.motors, tau)])
        return np.array([motor.units_to_torque(int(u)) for motor, u in zip(self.motors, units)])

    def _sample(self) -> tuple[float, tuple[float, ...], tuple[float, ...], tuple[int, ...]]:
        return (self.time, tuple(body.angle for body in self._drives),
                tuple(body.angular_velocity for body in self._drives),
                tuple(motor.present_current_units for motor in self.motors))

    def read_sensors(self) -> SensorReading:
        """The motors' readings, ``sim.sensor_latency_s`` old, quantised like the device."""
        time, angles, velocities, currents = self._history[0] if self._history is not None else self._sample()
        counts = rad_to_position(np.array(angles) - self._zero)
        return SensorReading(position_to_rad(counts), velocity_to_rad_s(rad_s_to_velocity(velocities)),
                             np.array(currents, np.int32), time)

    def renderer(self, resolution: tuple[int, int] = (640, 480), depth: Optional[bool] = None) -> Renderer:
        """The (cached) renderer for frames of ``resolution`` (width, height), with depth or not."""
        with_depth = self.uses_depth if depth is None else bool(depth)
        key = (int(resolution[0]), int(resolution[1]), with_depth)
        if key not in self._renderers:
            self._renderers[key] = Renderer(width=key[0], height=key[1], view=self.view, seed=self.sim.seed,
                                            noise_std=self.sim.camera_noise, with_depth=with_depth,
                                            static=self._static_primitives())
        return self._renderers[key]

    def render(self, resolution: tuple[int, int] = (640, 480), depth: Optional[bool] = None,
               frame_number: Optional[int] = None, timestamp: Optional[float] = None) -> CameraFrame:
        """The camera frame of the present state: BGR uint8 (H, W, 3), depth float32 metres where asked
        (default: where the scene uses depth). Numbered and stamped by the world unless told otherwise."""
        color, depth_image = self.renderer(resolution, depth).frame(self._primitives())
        self._frames += 1
        return CameraFrame(color, depth_image, self._frames if frame_number is None else frame_number,
                           self.time if timestamp is None else timestamp)

    def render_empty(self, resolution: tuple[int, int] = (640, 480), depth: Optional[bool] = None) -> CameraFrame:
        """A frame of the empty workspace (curtain and static parts, no object): a captured background."""
        color, depth_image = self.renderer(resolution, depth).frame(())
        return CameraFrame(color, depth_image, 0, self.time)

    def true_mask(self, resolution: tuple[int, int] = (640, 480)) -> np.ndarray:
        """(H, W) bool: the object's pixels in camera coordinates now (ground truth for perception)."""
        return self.renderer(resolution, False).mask(self._primitives())

    @staticmethod
    def roi(resolution: tuple[int, int] = (640, 480)) -> tuple[int, int, int, int]:
        """(x, y, width, height) of the centred square ROI inside which every scene draws its workspace."""
        return roi_of(*resolution)

    def body_states(self) -> np.ndarray:
        """(B, 6) float64 [angle, x, y, vx, vy, angular velocity] of every body, in space order: the exact
        physical state (x, y of the body origin), for determinism checks and diagnostics."""
        buffer = pymunk.batch.Buffer()
        fields = (pymunk.batch.BodyFields.POSITION | pymunk.batch.BodyFields.ANGLE
                  | pymunk.batch.BodyFields.VELOCITY | pymunk.batch.BodyFields.ANGULAR_VELOCITY)
        pymunk.batch.get_space_bodies(self.space, fields, buffer)
        return np.frombuffer(buffer.float_buf(), dtype=np.float64).reshape(-1, 6).copy()

    def pose_reader(self, bodies) -> Callable[[], np.ndarray]:
        """A fast reader of ``bodies``: calling it returns (N, 3) float64 [angle, x, y] (x, y of the body
        origin) in the order given, in one native call for the whole space (pymunk.batch)."""
        fields = pymunk.batch.BodyFields.BODY_ID | pymunk.batch.BodyFields.ANGLE | pymunk.batch.BodyFields.POSITION
        buffer = pymunk.batch.Buffer()
        pymunk.batch.get_space_bodies(self.space, fields, buffer)
        ids = np.frombuffer(buffer.int_buf(), dtype=np.int64)
        where = {int(body_id): row for row, body_id in enumerate(ids)}
        order = np.array([where[body.id] for body in bodies])
        space = self.space
        angle_position = pymunk.batch.BodyFields.ANGLE | pymunk.batch.BodyFields.POSITION

        def read() -> np.ndarray:
            buffer.clear()
            pymunk.batch.get_space_bodies(space, angle_position, buffer)
            return np.frombuffer(buffer.float_buf(), dtype=np.float64).reshape(-1, 3)[order]

        return read

    def settle(self, seconds: float, hold: Optional[Iterable[pymunk.Body]] = None) -> None:
        """Run ``seconds`` of physics with torque off and without advancing ``time``: used by set_pose.

        ``hold``: bodies kept where they are (pose re-imposed and velocity zeroed each substep), e.g. an arm
        held at a pose angle while the string hanging from it settles.
        """
        held = [(body, body.angle, body.position) for body in (hold or ())]
        saved = [(motor.goal_current_units, motor.torque_enabled) for motor in self.motors]
        for motor in self.motors:
            motor.set_torque_enabled(False)

        def pin() -> None:
            for body, angle, position in held:
                body.angle = angle
                body.position = position  # after the angle: the origin (the pivot) stays put
                body.velocity = (0.0, 0.0)
                body.angular_velocity = 0.0

        for _ in range(int(round(seconds * self.sim.physics_hz))):
            pin()
            self.space.step(self._dt)
        pin()
        for motor, (units, enabled) in zip(self.motors, saved):
            motor.set_torque_enabled(enabled)
            motor.set_goal_current(units)
        if self._history is not None:
            self._history.clear()
            self._history.append(self._sample())
