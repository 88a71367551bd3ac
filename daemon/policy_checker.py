"""The shipped contract checker for loop policies (daemon/policy.py): run it over any Policy (the tests do,
over every one the daemon and the evaluation use).

``check_policy(policy, num_actuators, size)`` drives the policy as the loop does (a target first for a
ControlPolicy, then reset and a few act calls) and raises ContractViolation naming the first broken rule:
the output's types and shapes, that ``reseed(s)`` then ``reset()`` repeats the same outputs for the
same inputs, and for a policy that draws, that another seed changes them.
"""
from __future__ import annotations

import math

import numpy as np

from daemon.policy import ControlPolicy, Policy, PolicyOutput
from drivers.checker import ContractViolation
from drivers.types import JointState
from model.perception import Percept

STEPS = 4


def _check(condition: bool, rule: str) -> None:
    if not condition:
        raise ContractViolation(rule)


def inputs(num_actuators: int, size: int, step: int) -> tuple[Percept, JointState]:
    """The step-th (Percept, JointState) the checker feeds: a bar that moves, joints that turn."""
    binary = np.zeros((size, size), np.uint8)
    binary[size // 4:size // 2, (step * 3) % size] = 1
    flow = np.zeros((2, size, size), np.float32)
    grey = binary * np.uint8(200)
    percept = Percept(binary=binary, flow=flow, depth=None, grey=grey, frame_number=step, timestamp=step / 30)
    angle = np.full(num_actuators, 0.05 * step)
    state = JointState(position=angle, velocity=np.full(num_actuators, 0.1), torque=np.zeros(num_actuators),
                       current_raw=np.zeros(num_actuators, np.int32), timestamp=step / 30)
    return percept, state


def _episode(policy: Policy, num_actuators: int, size: int, seed: int) -> list[PolicyOutput]:
    policy.reseed(seed)
    policy.reset()
    return [policy.act(*inputs(num_actuators, size, step)) for step in range(STEPS)]


def _check_output(output, num_actuators: int, size: int) -> None:
    _check(isinstance(output, PolicyOutput), "act() returns a PolicyOutput")
    torque = output.torque
    _check(isinstance(torque, np.ndarray) and torque.shape == (num_actuators,),
           f"PolicyOutput.torque is an ndarray of shape ({num_actuators},)")
    _check(bool(np.all(np.isfinite(torque))), "PolicyOutput.torque is finite")
    for name in ("loss_before", "loss_after", "plan_ms"):
        value = getattr(output, name)
        _check(value is None or (isinstance(value, float) and math.isfinite(value)),
               f"PolicyOutput.{name} is None or a finite float")
    _check(output.initialiser is None or isinstance(output.initialiser, str), "PolicyOutput.initialiser is a str")
    predicted = output.predicted
    if predicted is not None:
        _check(isinstance(predicted, np.ndarray) and predicted.shape == (size, size),
               f"PolicyOutput.predicted is None or an ndarray of shape ({size}, {size})")
        _check(bool(np.all((predicted >= 0) & (predicted <= 1))), "PolicyOutput.predicted is within [0, 1]")


def check_policy(policy: Policy, num_actuators: int, size: int, draws: bool = False) -> None:
    """ContractViolation unless ``policy`` (for M = ``num_actuators`` motors and S x S = ``size`` images)
    keeps the Policy contract. ``draws``: the policy draws random numbers, so another seed must give other
    torques (a reseed that does nothing would pass the same-seed rule)."""
    _check(isinstance(policy, Policy), "a policy is a daemon.policy.Policy")
    if isinstance(policy, ControlPolicy):
        target = np.zeros((size, size), np.uint8)
        target[size // 4:size // 2, size // 2] = 1
        policy.set_target(target)
    first = _episode(policy, num_actuators, size, seed=3)
    for output in first:
        _check_output(output, num_actuators, size)
    again = _episode(policy, num_actuators, size, seed=3)
    _check(all(np.array_equal(a.torque, b.torque) for a, b in zip(first, again)),
           "reseed(s) then reset() repeats the same torques for the same inputs")
    if draws:
        other = _episode(policy, num_actuators, size, seed=4)
        _check(not all(np.array_equal(a.torque, b.torque) for a, b in zip(first, other)),
               "another seed gives other torques (reseed reaches the policy's draws)")
