"""CONTROL mode: the planner as the loop's ControlPolicy, and the paper's No Optimization baseline.

The daemon calls ``create_control_policy(model, config, tau_max)`` off the control thread when a model
has been loaded (daemon/policy.py describes the seam): it makes the planning copy of the net
(model.planning_net.planning_net), builds the Planner and warms it up, so the first CONTROL cycle runs at
full speed. ``dnctl eval`` and the demo build the same policy and run it through the same loop.

Per cycle (control thread) ``PlannerPolicy.act`` turns the Percept into the network input, the JointState
into the (M, 3) joint input the model was trained with (position rad, velocity rad/s, measured torque Nm)
and returns the planner's first torque with its telemetry (losses, initialiser, plan time, prediction).
A plan whose losses are not finite (the model put out NaN or inf) raises UnsafeCommand: the loop faults.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from daemon.policy import ControlPolicy, PolicyOutput, RandomTorquePolicy
from daemon.loop_values import Mode
from daemon.safety import UnsafeCommand
from drivers.errors import DnctlError
from model.perception import network_input


class PlannerPolicy(ControlPolicy):
    """Drives toward the target image with a model.planner.Planner (one ``plan`` per cycle)."""

    def __init__(self, planner):
        self.planner = planner
        self._joint = np.zeros((planner.num_actuators, 3))
        self._next_seed = planner.seed

    def reset(self) -> None:
        """A new episode: the planner forgets its kept sequence (Shift starts from zero torque) and draws from
        the next seed (planner.seed, then one more per episode), so that repeated episodes are independent."""
        self.planner.reset(seed=self._next_seed)
        self._next_seed += 1

    def reseed(self, seed: int) -> None:
        """The next episode draws from ``seed`` (evaluation: one seed per episode)."""
        self._next_seed = int(seed)
        self.planner.reset(seed=seed)

    def set_target(self, mask: np.ndarray) -> None:
        """mask: (S, S) uint8 {0, 1}. Raises model.planner.PlannerError (state unchanged) if unusable."""
        self.planner.set_target(mask)

    def act(self, percept, state) -> PolicyOutput:
        joint = self._joint
        joint[:, 0] = state.position
        joint[:, 1] = state.velocity
        joint[:, 2] = state.torque
        plan = self.planner.plan(network_input(percept), joint)
        if not (math.isfinite(plan.loss_before) and math.isfinite(plan.loss_after)):
            # A broken model (NaN/inf out) still yields a finite torque, picked by comparing NaNs: never send it.
            raise UnsafeCommand(f"the model's prediction is not finite (loss before {plan.loss_before}, "
                                f"after {plan.loss_after}): the model is broken or got an input it cannot take")
        return PolicyOutput(torque=plan.torque, loss_before=plan.loss_before, loss_after=plan.loss_after,
                            initialiser=plan.initialiser, plan_ms=plan.plan_ms, predicted=plan.predicted)


class NoOptimization(RandomTorquePolicy, ControlPolicy):
    """The paper's baseline: random torque exactly as in recording (RECORD's own policy, made by
    ``no_optimization(config, motors)`` with the RECORD limits and grid); the target is ignored."""

    def set_target(self, mask: np.ndarray) -> None:
        pass


def no_optimization(config, motors) -> NoOptimization:
    """The No Optimization policy for ``motors`` (a MotorBus: tau_max, actuator_models) under ``config``:
    daemon.recorder.make_random_torque, the RECORD policy itself."""
    from daemon.recorder import make_random_torque
    return NoOptimization(make_random_torque(config, motors.tau_max, motors.actuator_models))


def create_planner(model, planner_config, tau_max, seed: int | None = None, warm_up: bool = True):
    """model.planner.Planner on the planning copy of ``model`` (a model.loading.LoadedModel).

    tau_max: (M,) Nm of the hardware (the loader has checked it against the model's). seed: of the
    planner's draws (default: planner_config.seed). warm_up: run a few plans before returning, so that
    TorchScript compiles before the first cycle.
    """
    from model.planner import Planner
    from model.planning_net import planning_net

    metadata = model.metadata
    if planner_config.beta == 0:  # the default: the loss the model was trained with
        planner_config = dataclasses.replace(planner_config, beta=metadata.beta)
    planner = Planner(planning_net(model.module), planner_config, np.asarray(tau_max, dtype=np.float64),
                      metadata.horizon, seed=planner_config.seed if seed is None else seed)
    if warm_up:
        planner.warm_up((metadata.channels, metadata.image_size, metadata.image_size))
    return planner


def create_control_policy(model, config, tau_max) -> PlannerPolicy:
    """The daemon's CONTROL policy for a loaded model. model: model.loading.LoadedModel; config:
    daemon.config.Config (its ``planner`` section); tau_max: (M,) Nm of the motors. Off the control thread."""
    return PlannerPolicy(create_planner(model, config.planner, tau_max))


# --- control episodes in-process (dnctl eval, the demo, bench/control_run) --------------------------------
@dataclass(frozen=True)
class EpisodeTrace:
    """One CONTROL episode, K cycles.

    time: (K,) s since the first cycle. chamfer: (K,) px to the target (the loop's). torque: (K, M) Nm
    applied. position: (K, M) rad. loss_before, loss_after: (K,) planner losses (NaN for a policy without
    them). initialiser: K names (None without). plan_ms: (K,) the policy's call as the loop timed it.
    cycle_ms: (K,) wake-up to end of the write. lateness_ms: (K,) wake-up after the deadline.
    images: (k, S, S) uint8, every ``image_every``-th binary image, at ``image_index`` (k,).
    predicted: (k, S, S) float32 predictions at the same cycles (or None). target: (S, S) uint8.
    overruns: skipped deadlines (0 in lockstep).
    """

    time: np.ndarray
    chamfer: np.ndarray
    torque: np.ndarray
    position: np.ndarray
    loss_before: np.ndarray
    loss_after: np.ndarray
    initialiser: tuple
    plan_ms: np.ndarray
    cycle_ms: np.ndarray
    lateness_ms: np.ndarray
    images: np.ndarray
    image_index: np.ndarray
    predicted: Optional[np.ndarray]
    target: np.ndarray
    overruns: int


@dataclass(frozen=True)
class _TraceRow:
    """One CONTROL cycle's figures, as TraceSink keeps them (times in loop s, durations in ms)."""

    time: float
    chamfer: float
    torque: np.ndarray
    position: np.ndarray
    loss_before: float
    loss_after: float
    initialiser: Optional[str]
    plan_ms: float
    cycle_ms: float
    lateness_ms: float


class TraceSink:
    """A loop sink that keeps what an EpisodeTrace needs from CONTROL cycles (other modes are skipped).

    image_every: keep every n-th binary image and prediction (0: none)."""

    def __init__(self, image_every: int = 0):
        self.image_every = int(image_every)
        self._rows: list[_TraceRow] = []
        self._images: list[np.ndarray] = []
        self._predicted: list[Optional[np.ndarray]] = []
        self._image_index: list[int] = []
        self._target: Optional[np.ndarray] = None

    def __call__(self, record) -> None:
        if record.mode is not Mode.CONTROL or record.percept is None:
            return
        output = record.output
        loss_before = math.nan if output is None or output.loss_before is None else output.loss_before
        loss_after = math.nan if output is None or output.loss_after is None else output.loss_after
        chamfer = math.nan if record.chamfer is None else record.chamfer
        k = len(self._rows)
        self._rows.append(_TraceRow(
            time=record.time, chamfer=chamfer, torque=record.torque, position=record.state.position,
            loss_before=loss_before, loss_after=loss_after,
            initialiser=None if output is None else output.initialiser, plan_ms=record.timing.plan * 1e3,
            cycle_ms=record.timing.total * 1e3, lateness_ms=record.timing.lateness * 1e3))
        self._target = record.target
        if self.image_every and k % self.image_every == 0:
            self._images.append(np.array(record.percept.binary, np.uint8))
            self._predicted.append(None if output is None or output.predicted is None
                                   else np.array(output.predicted, np.float32))
            self._image_index.append(k)

    @property
    def cycles(self) -> int:
        """CONTROL cycles kept so far."""
        return len(self._rows)

    def trace(self, overruns: int) -> EpisodeTrace:
        if not self._rows:
            raise RuntimeError("no CONTROL cycle was recorded")
        rows = self._rows

        def column(name: str) -> np.ndarray:
            return np.array([getattr(row, name) for row in rows], np.float64)

        time = column("time")
        s = self._target.shape[0]
        predicted = (np.stack(self._predicted) if self._predicted and all(p is not None for p in self._predicted)
                     else None)
        return EpisodeTrace(
            time=time - time[0], chamfer=column("chamfer"), torque=np.stack([row.torque for row in rows]),
            position=np.stack([row.position for row in rows]), loss_before=column("loss_before"),
            loss_after=column("loss_after"), initialiser=tuple(row.initialiser for row in rows),
            plan_ms=column("plan_ms"), cycle_ms=column("cycle_ms"), lateness_ms=column("lateness_ms"),
            images=np.stack(self._images) if self._images else np.zeros((0, s, s), np.uint8),
            image_index=np.array(self._image_index, np.int64), predicted=predicted,
            target=np.array(self._target, np.uint8), overruns=int(overruns))


class EpisodeFaulted(DnctlError):
    """The loop faulted during an episode: its remaining cycles were not controlled, so it has no trace."""


def run_episode(config, policy, target: np.ndarray, cycles: int, info, clock=None, image_every: int = 0,
                sinks=()) -> EpisodeTrace:
    """One CONTROL episode from the world's initial state, through daemon.assembly.build_loop: the loop,
    devices, perception and safety filter of the daemon. config: daemon.config.Config (sim devices for a
    simulated episode; lockstep or real time per ``sim.clock``). policy: a ControlPolicy. target: (S, S)
    uint8. cycles: how many CONTROL cycles. info: daemon.status.ModelInfo of the policy's model.
    clock: the loop's clock (default: make_clock(config), lockstep or real time per ``sim.clock``).
    image_every: keep every Nth image (0: none). sinks: more per-cycle sinks (progress, telemetry).
    EpisodeFaulted when the loop faults before the last cycle (the rest of the episode would be FAULT cycles,
    torque off: a shorter trace would pass for a whole one)."""
    from daemon.assembly import build_loop

    trace = TraceSink(image_every)
    loop = build_loop(config, clock=clock, sinks=(trace, *sinks))
    loop.open()
    try:
        loop.load_policy(policy, info)
        loop.set_target(target)  # IDLE -> CONTROL at once
        loop.run(cycles=cycles)
        if loop.mode is Mode.FAULT:
            raise EpisodeFaulted(f"the loop faulted after {trace.cycles} of {cycles} CONTROL cycles: "
                                 f"{loop.status().fault}")
    finally:
        loop.close()
    return trace.trace(overruns=loop.overruns)
