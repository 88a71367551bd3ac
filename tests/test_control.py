"""CONTROL mode: the planner policy, the No Optimization baseline, episodes through the daemon's loop."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from daemon.config import load_config
from daemon.control import PlannerPolicy, create_control_policy, no_optimization, run_episode
from daemon.status import ModelInfo
from drivers.excitation import RandomTorque
from drivers.types import JointState
from model.perception import Percept, network_input

torch.set_num_threads(1)
S = 64


@pytest.fixture(scope="module")
def rod_model(tmp_path_factory):
    """An untrained exported rod model (M = 1, T = 5): control plumbing, not control quality."""
    from model.export import export_untrained
    from model.loading import load_model
    return load_model(export_untrained(tmp_path_factory.mktemp("models") / "rod_T5.pt"))


def lockstep_config():
    return load_config(None, ["sim.clock=lockstep", "sim.scene=rod"])


def percept(binary=None) -> Percept:
    binary = np.zeros((S, S), np.uint8) if binary is None else binary
    flow = np.random.default_rng(0).normal(size=(2, S, S)).astype(np.float32) * 0.1
    return Percept(binary=binary, flow=flow, depth=None, grey=binary * 200, frame_number=1, timestamp=0.0)


def state(position=0.3, velocity=-1.2, torque=0.05) -> JointState:
    return JointState(position=[position], velocity=[velocity], torque=[torque], current_raw=[10], timestamp=0.0)


def target_mask() -> np.ndarray:
    mask = np.zeros((S, S), np.uint8)
    mask[30:34, 32:60] = 1
    return mask


class RecordingPlanner:
    """Stands in for model.planner.Planner: records what the policy hands it."""

    num_actuators = 1
    seed = 40

    def __init__(self):
        self.calls, self.resets, self.targets = [], [], []

    def plan(self, image, joint):
        from model.planner import Plan
        self.calls.append((np.array(image), np.array(joint)))
        return Plan(torque=np.array([0.1]), sequence=np.full((5, 1), 0.1), loss_before=0.2, loss_after=0.1,
                    initialiser="shift", plan_ms=1.5, improved=True, predicted=np.zeros((S, S), np.float32))

    def reset(self, seed=None):
        self.resets.append(seed)

    def set_target(self, mask):
        self.targets.append(mask)


def test_planner_policy_hands_the_network_input_and_the_joint_state_to_the_planner():
    planner = RecordingPlanner()
    policy = PlannerPolicy(planner)
    p = percept(target_mask())
    output = policy.act(p, state(0.3, -1.2, 0.05))
    image, joint = planner.calls[0]
    np.testing.assert_array_equal(image, network_input(p))
    np.testing.assert_allclose(joint, [[0.3, -1.2, 0.05]])
    assert output.torque.tolist() == [0.1]
    assert (output.loss_before, output.loss_after, output.initialiser, output.plan_ms) == (0.2, 0.1, "shift", 1.5)
    assert output.predicted.shape == (S, S)
    policy.set_target(target_mask())
    policy.reset()
    policy.reset()  # each episode draws from the next seed: repeated episodes are independent
    policy.reseed(7)
    policy.reset()  # the episode that reseed chose the seed of (evaluation)
    policy.reset()
    assert len(planner.targets) == 1 and planner.resets == [40, 41, 7, 7, 8]


def test_an_episode_draws_from_the_seed_it_was_given_once():
    # `dnctl eval` runs episode e on planner seed e; a daemon's first episode after load_model on planner.seed.
    # Every reset draws the next seed, so the loop resets a policy once per episode, when control starts.
    planner = RecordingPlanner()
    policy = PlannerPolicy(planner)
    policy.reseed(3)
    run_episode(lockstep_config(), policy, target_mask(), cycles=2,
                info=ModelInfo(path="/m.pt", horizon=5, num_actuators=1, channels=3, image_size=S))
    assert planner.resets == [3, 3]  # reseed, then the episode's start: not 4
    planner = RecordingPlanner()
    run_episode(lockstep_config(), PlannerPolicy(planner), target_mask(), cycles=2,
                info=ModelInfo(path="/m.pt", horizon=5, num_actuators=1, channels=3, image_size=S))
    assert planner.resets == [40]


def test_no_optimization_is_the_recording_random_torque():
    from daemon.assembly import build_loop
    import dataclasses

    from daemon.recorder import make_random_torque
    config = lockstep_config()
    config = dataclasses.replace(config, record=dataclasses.replace(config.record, seed=5))  # not fresh each time
    motors = build_loop(config).motors
    policy = no_optimization(config, motors)
    reference = make_random_torque(config, motors.tau_max, motors.actuator_models)
    torques = [policy.act(percept(), state()).torque for _ in range(50)]
    np.testing.assert_array_equal(torques, [reference.next() for _ in range(50)])
    assert np.all(np.abs(torques) <= 0.2) and np.all(np.abs(np.diff(np.ravel(torques))) <= 0.1 + 1e-9)
    policy.reseed(3)
    policy.reset()  # the episode's start (daemon.policy.Policy.reseed: it takes effect there)
    again = RandomTorque(reference.tau_max, reference.dtau_max, seed=3, resolution=reference.resolution)
    np.testing.assert_array_equal(policy.act(percept(), state()).torque, again.next())
    policy.set_target(target_mask())  # ignored
    assert policy.act(percept(), state()).loss_before is None


def test_the_daemons_control_policy_plans_within_the_limits(rod_model):
    policy = create_control_policy(rod_model, lockstep_config(), np.array([0.2]))
    policy.set_target(target_mask())
    policy.reset()
    for k in range(5):
        output = policy.act(percept(target_mask()), state(0.1 * k))
        assert output.torque.shape == (1,) and abs(output.torque[0]) <= 0.2
        assert output.initialiser in ("constant", "shift")
        assert output.loss_before >= 0 and output.loss_after >= 0 and output.plan_ms > 0
        assert output.predicted.shape == (S, S)


def _info(model, path="rod_T5.pt"):
    meta = model.metadata
    return ModelInfo(path=path, horizon=meta.horizon, num_actuators=meta.num_actuators, channels=meta.channels,
                     image_size=meta.image_size)


def test_an_episode_runs_through_the_daemons_loop_in_control(rod_model):
    config = lockstep_config()
    policy = create_control_policy(rod_model, config, np.array([0.2]))
    trace = run_episode(config, policy, target_mask(), cycles=20, info=_info(rod_model), image_every=5)
    assert trace.chamfer.shape == (20,) and np.all(np.isfinite(trace.chamfer))
    assert trace.torque.shape == (20, 1) and np.all(np.abs(trace.torque) <= 0.2)
    np.testing.assert_allclose(np.diff(trace.time), 1 / 30, atol=1e-9)
    assert set(trace.initialiser) <= {"constant", "shift"}
    assert np.all(trace.plan_ms > 0) and trace.overruns == 0
    assert trace.images.shape == (4, S, S) and trace.image_index.tolist() == [0, 5, 10, 15]
    assert trace.predicted.shape == (4, S, S)
    np.testing.assert_array_equal(trace.target, target_mask())


def test_episodes_in_lockstep_are_reproducible(rod_model):
    config = lockstep_config()
    policy = create_control_policy(rod_model, config, np.array([0.2]))
    runs = []
    for _ in range(2):
        policy.reseed(4)
        runs.append(run_episode(config, policy, target_mask(), cycles=15, info=_info(rod_model)))
    np.testing.assert_array_equal(runs[0].torque, runs[1].torque)
    np.testing.assert_allclose(runs[0].chamfer, runs[1].chamfer, rtol=1e-6)  # cv2 float sums vary


def test_a_new_target_switches_at_once(rod_model):
    from daemon.assembly import build_loop
    config = lockstep_config()
    policy = create_control_policy(rod_model, config, np.array([0.2]))
    seen = []
    loop = build_loop(config, sinks=[lambda r: seen.append((r.mode.value, None if r.target is None
                                                            else int(r.target.sum())))])
    loop.open()
    try:
        loop.load_policy(policy, _info(rod_model))
        first, second = target_mask(), np.zeros((S, S), np.uint8)
        second[5:10, 5:10] = 1
        assert loop.set_target(first)
        loop.run(cycles=3)
        assert loop.set_target(second)
        np.testing.assert_array_equal(policy.planner.target_mask, second)
        loop.run(cycles=2)
        loop.stop()
        assert loop.mode.value == "IDLE"
    finally:
        loop.close()
    assert seen == [("CONTROL", int(first.sum()))] * 3 + [("CONTROL", 25)] * 2


class NaNNet(torch.nn.Module):
    """A broken model: every prediction NaN (still differentiable in the torques)."""

    def encode(self, image):
        return torch.zeros(image.shape[0], 1)

    def decode(self, features, joint, torques):
        return torques.sum(dim=(1, 2))[:, None, None] * torch.full((1, S, S), float("nan"))


def test_a_model_that_puts_out_nan_faults_instead_of_driving():
    from daemon.safety import UnsafeCommand
    from model.config import PlannerConfig
    from model.planner import Planner
    planner = Planner(NaNNet(), PlannerConfig(), [0.2], horizon=5)
    planner.set_target(target_mask())
    plan = planner.plan(network_input(percept()), np.zeros((1, 3)))
    assert np.all(np.isfinite(plan.torque))  # the planner alone would hand out a finite torque ...
    with pytest.raises(UnsafeCommand, match="not finite"):  # ... which the policy refuses
        PlannerPolicy(planner).act(percept(), state())


@pytest.mark.parametrize("before, after", [(0.2, math.inf), (math.nan, 0.1)])
def test_either_loss_not_finite_is_refused(before, after):
    # a guard on one of the two losses only would pass a plan scored by a broken model half the time
    from daemon.safety import UnsafeCommand

    class OneBadLoss(RecordingPlanner):
        def plan(self, image, joint):
            return dataclasses.replace(super().plan(image, joint), loss_before=before, loss_after=after)

    with pytest.raises(UnsafeCommand, match="not finite"):
        PlannerPolicy(OneBadLoss()).act(percept(), state())


def test_the_planner_blurs_the_target_as_the_model_was_trained_unless_told_otherwise(tmp_path):
    import dataclasses
    from model.export import export_untrained
    from model.loading import load_model
    from model.perception import blurred_target
    from daemon.control import create_planner
    model = load_model(export_untrained(tmp_path / "rod_T5.pt", beta=1.0))
    planner_config = lockstep_config().planner
    for beta, expected in ((0.0, 1.0), (0.3, 0.3)):  # 0: the model's; > 0: an override
        planner = create_planner(model, dataclasses.replace(planner_config, beta=beta), [0.2], warm_up=False)
        planner.set_target(target_mask())
        assert planner.beta == expected
        np.testing.assert_array_equal(planner._target.numpy(), blurred_target(target_mask(), expected))
