"""The policy contract checker (daemon/policy_checker.py) over every policy the loop runs: the planner, No
Optimization, RECORD's random torque and the tests' constant policy; and that it catches broken ones."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from daemon.config import load_config
from daemon.control import create_control_policy, no_optimization
from daemon.policy import ConstantPolicy, Policy, PolicyOutput, RandomTorquePolicy
from daemon.policy_checker import check_policy
from drivers.checker import ContractViolation
from drivers.excitation import RandomTorque

M, S = 2, 64


@pytest.fixture(scope="module")
def planner_policy(tmp_path_factory):
    from model.export import export_untrained
    from model.loading import load_model
    model = load_model(export_untrained(tmp_path_factory.mktemp("models") / "m.pt", num_actuators=M))
    # Random: every candidate is drawn (with Mixed, an untrained net may pick a Constant candidate every time)
    config = load_config(None, ["sim.scene=cloth", "planner.method=random"])
    return create_control_policy(model, config, np.array([0.2, 0.2]))


def the_policies():
    config = load_config(None, ["record.seed=-1"])  # a fresh seed: reseed must still make episodes repeat
    motors = SimpleNamespace(tau_max=np.array([0.2, 0.2]), actuator_models=("XM430-W210",) * M)
    return {"constant": lambda: ConstantPolicy([0.1, -0.1]),
            "no optimization": lambda: no_optimization(config, motors),
            "record": lambda: RandomTorquePolicy(RandomTorque(np.array([0.2, 0.2]), np.array([0.05, 0.05]), seed=1))}


@pytest.mark.parametrize("name", list(the_policies()))
def test_every_simple_policy_keeps_the_contract(name):
    check_policy(the_policies()[name](), M, S, draws=name != "constant")


def test_the_planner_keeps_the_contract(planner_policy):
    check_policy(planner_policy, M, S, draws=True)


def test_a_reseed_that_does_nothing_is_caught():
    policy = the_policies()["record"]()
    policy.reseed = lambda seed: None  # its RandomTorque restarts its own seed at every reset
    with pytest.raises(ContractViolation, match="another seed gives other torques"):
        check_policy(policy, M, S, draws=True)


class WrongShape(Policy):
    def act(self, percept, state):
        return PolicyOutput(torque=np.zeros(M + 1))


class Unseeded(Policy):
    """Draws from a generator that reseed does not reach."""

    def __init__(self):
        self._rng = np.random.default_rng()

    def act(self, percept, state):
        return PolicyOutput(torque=self._rng.uniform(-0.1, 0.1, M))


class NotFinite(Policy):
    def act(self, percept, state):
        return PolicyOutput(torque=np.array([0.0, np.nan]), loss_before=0.1)


@pytest.mark.parametrize("policy, rule", [(WrongShape(), "shape (2,)"), (Unseeded(), "repeats the same torques"),
                                          (NotFinite(), "torque is finite")])
def test_the_checker_names_the_broken_rule(policy, rule):
    with pytest.raises(ContractViolation, match=rule.replace("(", r"\(").replace(")", r"\)")):
        check_policy(policy, M, S)
