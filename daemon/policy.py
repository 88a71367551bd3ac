"""What the loop asks for a torque: the Policy contract, and the simple policies the daemon itself needs.

A Policy is called once per cycle on the control thread with the cycle's Percept and JointState and
returns a PolicyOutput. The loop puts the safety filter (daemon/safety.py) between the output and the
motors, so a policy may return anything of shape (M,): out-of-range values are clamped, a non-finite one
faults the loop with the torque off.

daemon/policy_checker.py checks an implementation against this contract (the tests run it over every policy).

CONTROL seam (for the planner): ``daemon/control.py`` provides
``create_control_policy(model: model.loading.LoadedModel, config: daemon.config.Config, tau_max: (M,)
np.ndarray) -> ControlPolicy``. The daemon calls it off the control thread when `load_model` succeeds and
hands the result to the loop; ``set_target(mask)`` is called on the control thread whenever a target is
set. ``reset()`` starts an episode, once per episode: when CONTROL is entered from IDLE, when a model is
loaded while in CONTROL (the new policy's episode begins at once), and for the RECORD policy when a
recording starts.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass(frozen=True)
class PolicyOutput:
    """One cycle's decision.

    torque: (M,) float64 Nm, the torque to send now (before the safety filter).
    loss_before, loss_after: planner loss of the chosen sequence before and after the gradient step.
    initialiser: name of the initialiser the chosen candidate came from (random, constant, shift).
    plan_ms: time the policy spent, ms (its own measurement; the loop also times the call).
    predicted: (S, S) float32 in [0, 1], the model's image at t+T for the chosen sequence, for telemetry.
    """

    torque: np.ndarray
    loss_before: Optional[float] = None
    loss_after: Optional[float] = None
    initialiser: Optional[str] = None
    plan_ms: Optional[float] = None
    predicted: Optional[np.ndarray] = None


class Policy(abc.ABC):
    """Maps (Percept, JointState) to a PolicyOutput. Called only on the control thread."""

    def reset(self) -> None:
        """Start a new episode: forget what the last one kept (e.g. the planner's sequence); an implementation
        may move on to its next seed (PlannerPolicy does). Called once per episode. Default: nothing."""

    def reseed(self, seed: int) -> None:
        """The next episode (after the next ``reset``) draws from ``seed``: the same seed, the same outputs for
        the same inputs (evaluation runs one seed per episode). Default: nothing (a policy without draws)."""

    @abc.abstractmethod
    def act(self, percept, state) -> PolicyOutput:
        """percept: model.perception.Percept; state: drivers.types.JointState."""


class ControlPolicy(Policy):
    """A policy that drives toward a target image (the planner)."""

    @abc.abstractmethod
    def set_target(self, mask: np.ndarray) -> None:
        """mask: (S, S) uint8 {0, 1}, the target binary image."""


class ConstantPolicy(ControlPolicy):
    """Always the same torque; ignores targets (tests drive the loop with it)."""

    def __init__(self, torque):
        self._output = PolicyOutput(torque=np.array(torque, dtype=np.float64))

    def set_target(self, mask: np.ndarray) -> None:
        pass

    def act(self, percept, state) -> PolicyOutput:
        return self._output


class RandomTorquePolicy(Policy):
    """RandomTorque (drivers.excitation) as a loop Policy: RECORD's policy, and No Optimization's."""

    def __init__(self, source):
        self._source = source

    def reset(self) -> None:
        self._source.reset()

    def reseed(self, seed: int) -> None:
        self._source.seed = int(seed)

    def act(self, percept, state) -> PolicyOutput:
        return PolicyOutput(torque=self._source.next())
