"""Behaviour of model.planner on the toy differentiable rod (tests/test_planner_toy.py). Seeded."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from model.config import PLANNER_METHODS, RANDOM_DRAWS, SHIFT_NOISES, PlannerConfig
from model.perception import blurred_target
from model.planner import COMPOSITIONS, INITIALISERS, Planner, PlannerError, constant_levels
from test_planner_toy import S, ToyRod, blob_mask

torch.set_num_threads(1)

IMAGE = np.zeros((3, S, S), np.float32)


def joint(m: int, position: float = 0.0) -> np.ndarray:
    state = np.zeros((m, 3))
    state[:, 0] = position
    return state


def make(method="mixed", tau_max=(0.2,), horizon=10, seed=0, net=None, target=1.0, **config) -> Planner:
    planner = Planner(net or ToyRod(), PlannerConfig(method=method, **config), tau_max, horizon, seed=seed)
    planner.set_target(blob_mask(target))
    return planner


def losses_of(planner: Planner, net, candidates: np.ndarray, position: float = 0.0) -> np.ndarray:
    """The loss of each candidate, computed independently of the planner."""
    target = torch.from_numpy(blurred_target(planner.target_mask, planner.beta))
    tau = torch.as_tensor(candidates, dtype=torch.float32)
    n, m = tau.shape[0], tau.shape[2]
    with torch.no_grad():
        features = net.encode(torch.from_numpy(IMAGE)[None]).expand(n, -1)
        predicted = net.decode(features, torch.as_tensor(joint(m, position), dtype=torch.float32)[None]
                               .expand(n, -1, -1), tau)
    return (predicted - target).square().mean(dim=(1, 2)).numpy()


def test_every_configured_method_has_a_composition_of_known_initialisers():
    assert set(COMPOSITIONS) == set(PLANNER_METHODS)
    for method in PLANNER_METHODS:
        parts = COMPOSITIONS[method](PlannerConfig(method=method))
        assert all(name in INITIALISERS for name, _ in parts)
        assert sum(count for _, count in parts) == PlannerConfig().candidates


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(method=st.sampled_from(PLANNER_METHODS), m=st.integers(1, 2), horizon=st.integers(1, 15),
       candidates=st.integers(1, 12), constant_fraction=st.floats(0, 1), alpha=st.floats(0, 1),
       step=st.floats(0.01, 1), tau=st.lists(st.floats(0.01, 3.0), min_size=2, max_size=2),
       seed=st.integers(0, 2 ** 31 - 1), target=st.floats(-math.pi, math.pi),
       position=st.floats(-3, 3), noise=st.sampled_from(SHIFT_NOISES), draw=st.sampled_from(RANDOM_DRAWS),
       random_step=st.floats(0.01, 2))
@example(method="random", m=1, horizon=1, candidates=1, constant_fraction=0.0, alpha=0.0, step=1.0,
         tau=[2.3113495279720415, 1.0], seed=0, target=0.0, position=1.0,
         noise="element", draw="element", random_step=0.5)  # float32 rounding
def test_candidates_and_outputs_never_leave_the_bounds(method, m, horizon, candidates, constant_fraction, alpha,
                                                       step, tau, seed, target, position, noise, draw,
                                                       random_step):
    tau_max = np.array(tau[:m])
    planner = Planner(ToyRod(), PlannerConfig(
        method=method, candidates=candidates, constant_candidates=int(constant_fraction * candidates),
        alpha=alpha, step=step, shift_noise=noise, random_draw=draw, random_step=random_step), tau_max, horizon,
        seed=seed)
    planner.set_target(blob_mask(target))
    for cycle in range(4):
        plan = planner.plan(IMAGE, joint(m, position + 0.3 * cycle))
        for array in (planner.candidates, plan.sequence, plan.torque[None, None], planner.previous_sequence):
            assert np.all(np.abs(array) <= tau_max + 1e-7), (cycle, array)
        assert plan.sequence.shape == (horizon, m) and plan.torque.shape == (m,)
        np.testing.assert_array_equal(plan.torque, plan.sequence[0])
        assert np.isfinite(plan.loss_before) and np.isfinite(plan.loss_after)


def test_random_walks_change_by_at_most_their_step_and_elements_jump():
    walks = make("random", tau_max=(0.2, 0.4), candidates=50, horizon=12, seed=2, random_draw="walk",
                 random_step=0.5)
    walks.plan(IMAGE, joint(2))
    change = np.abs(np.diff(walks.candidates, axis=1))             # (N, T-1, M)
    limit = 0.5 * np.array([0.2, 0.4])
    assert np.all(change <= limit + 1e-6) and np.all(change.max(axis=(0, 1)) > 0.8 * limit)
    first = walks.candidates[:, 0, :]                               # the start is uniform in the limits
    assert np.all(np.abs(first) <= [0.2, 0.4]) and np.all(np.ptp(first, axis=0) > [0.3, 0.6])
    elements = make("random", tau_max=(0.2,), candidates=50, horizon=12, seed=2, random_draw="element")
    elements.plan(IMAGE, joint(1))
    assert np.abs(np.diff(elements.candidates, axis=1)).max() > 0.3  # independent draws jump


def test_constant_divides_the_limits_equally():
    planner = make("constant", tau_max=(0.2, 0.4), candidates=5)
    planner.plan(IMAGE, joint(2))
    levels = np.array([-1, -0.5, 0, 0.5, 1])
    expected = levels[:, None, None] * np.array([0.2, 0.4])[None, None, :] * np.ones((1, 10, 1))
    np.testing.assert_allclose(planner.candidates, expected, atol=1e-7)
    assert constant_levels(1).tolist() == [0.0]


def test_shift_shifts_the_last_sequence_sent():
    planner = make("shift", alpha=0.0, horizon=6)
    first = planner.plan(IMAGE, joint(1, 0.4))  # from rest: every candidate is zero torque
    assert np.all(planner.candidates == 0)
    planner.plan(IMAGE, joint(1, 0.4))
    shifted = np.concatenate([first.sequence[1:], first.sequence[-1:]])
    for candidate in planner.candidates:
        np.testing.assert_allclose(candidate, shifted, atol=1e-7)


def test_shift_noise_stays_within_alpha_of_the_shifted_sequence():
    planner = make("shift", alpha=0.25, seed=3)
    previous = planner.plan(IMAGE, joint(1, 0.5)).sequence
    for _ in range(5):
        plan = planner.plan(IMAGE, joint(1, 0.5))
        shifted = np.clip(np.concatenate([previous[1:], previous[-1:]]), -0.2, 0.2)
        deviation = np.abs(planner.candidates - shifted[None])
        assert np.all(deviation <= 0.25 * 0.2 + 1e-7)
        assert deviation.max() > 0.01  # noise was really added
        previous = plan.sequence


@pytest.mark.parametrize("noise", ["sequence", "element"])
def test_shift_noise_is_one_offset_per_sample_or_one_draw_per_element(noise):
    planner = make("shift", alpha=0.25, seed=8, shift_noise=noise)
    planner.plan(IMAGE, joint(1, 0.2))  # from rest: the shifted sequence is zero, candidates are the noise
    deviation = planner.candidates[:, :, 0]
    spread_in_time = np.ptp(deviation, axis=1)
    if noise == "sequence":
        assert np.all(spread_in_time < 1e-7) and np.ptp(deviation[:, 0]) > 0.01
    else:
        assert np.all(spread_in_time > 1e-4)


def test_mixed_has_the_right_composition():
    planner = make("mixed", candidates=10, constant_candidates=3, alpha=0.25, seed=1, shift_noise="element")
    assert planner.candidate_initialisers == ("constant",) * 3 + ("shift",) * 7
    previous = planner.plan(IMAGE, joint(1, 0.3)).sequence
    planner.plan(IMAGE, joint(1, 0.3))
    constants, shifts = planner.candidates[:3], planner.candidates[3:]
    np.testing.assert_allclose(constants[:, :, 0], np.array([-0.2, 0.0, 0.2])[:, None] * np.ones((1, 10)),
                               atol=1e-7)
    shifted = np.concatenate([previous[1:], previous[-1:]])
    assert np.all(np.abs(shifts - shifted[None]) <= 0.05 + 1e-7)
    assert len({tuple(row.ravel()) for row in shifts}) == 7  # seven distinct noisy samples


def test_reset_forgets_the_sequence_and_reproduces_the_draws():
    planner = make("random", seed=5)
    first = [planner.plan(IMAGE, joint(1)).torque.copy() for _ in range(3)]
    assert np.any(planner.previous_sequence != 0)
    planner.reset()
    assert np.all(planner.previous_sequence == 0)
    again = [planner.plan(IMAGE, joint(1)).torque.copy() for _ in range(3)]
    np.testing.assert_array_equal(first, again)
    planner.reset(seed=6)
    assert not np.array_equal(planner.plan(IMAGE, joint(1)).torque, first[0])


@pytest.mark.parametrize("seed", range(20))
def test_one_gradient_step_lowers_the_loss_on_a_differentiable_model(seed):
    rng = np.random.default_rng(seed)
    target = float(rng.uniform(-math.pi, math.pi))
    planner = make("random", seed=seed, target=target, random_draw="element")
    # The target lies 0.2..0.4 rad (4..8 px) from where the rod is going: near enough for an informative
    # gradient, beyond what the random candidates (about +-0.15 rad) reach, and far more than one step
    # (gain * gamma / sqrt(T) = 0.03 rad), so the step cannot overshoot.
    position = target - rng.choice([-1, 1]) * rng.uniform(0.2, 0.4)
    plan = planner.plan(IMAGE, joint(1, position))
    best = planner.candidates[int(np.argmin(losses_of(planner, planner.net, planner.candidates, position)))]
    assert plan.loss_after < plan.loss_before
    assert plan.improved
    step = plan.sequence - best
    assert np.linalg.norm(step) <= 0.25 * 0.2 + 1e-6  # gamma g / |g|, then clipped
    assert np.linalg.norm(step) > 0.5 * 0.25 * 0.2
    np.testing.assert_allclose(losses_of(planner, planner.net, plan.sequence[None], position), plan.loss_after,
                               rtol=1e-4)


def test_selection_sends_the_optimised_torque_when_the_loss_falls():
    net = ToyRod()
    planner = make("random", net=net, target=0.3, seed=4, random_draw="element")
    plan = planner.plan(IMAGE, joint(1))
    losses = losses_of(planner, net, planner.candidates)
    assert plan.loss_before == pytest.approx(losses.min(), rel=1e-5)
    assert plan.improved and plan.loss_after < plan.loss_before
    assert not np.allclose(plan.sequence, planner.candidates[np.argmin(losses)])
    np.testing.assert_array_equal(planner.previous_sequence, plan.sequence)


def test_selection_keeps_the_initial_torque_when_the_step_makes_it_worse():
    liar = ToyRod(flip_gradient=True)  # its backward returns the negative gradient: the step climbs
    planner = make("constant", net=liar, target=0.35)
    plan = planner.plan(IMAGE, joint(1))
    losses = losses_of(planner, liar, planner.candidates)
    best = planner.candidates[int(np.argmin(losses))]
    assert plan.loss_after > plan.loss_before
    assert not plan.improved
    np.testing.assert_allclose(plan.sequence, best, atol=1e-7)
    np.testing.assert_allclose(plan.torque, best[0], atol=1e-7)
    np.testing.assert_array_equal(planner.previous_sequence, plan.sequence)  # Shift starts from what was sent
    assert plan.initialiser == "constant"


def test_a_gradient_that_is_not_finite_takes_no_step_and_a_finite_one_its_full_step():
    # Before, an inf element made the step inf/inf = NaN for the whole sequence: a NaN loss after the step,
    # and the loop faulted where the paper sends the initial sequence.
    from model.planning_net import normalised_step
    tau = torch.tensor([[[0.05], [0.1]], [[0.0], [-0.1]]])
    gradient = torch.tensor([[[float("inf")], [1.0]], [[3.0], [4.0]]])
    gamma, low, high = torch.tensor([0.05]), torch.tensor([-0.2]), torch.tensor([0.2])
    stepped = normalised_step(tau, gradient, gamma, low, high)
    assert torch.isfinite(stepped).all()
    torch.testing.assert_close(stepped[0], tau[0])  # not finite: unchanged
    torch.testing.assert_close(stepped[1], tau[1] - 0.05 * torch.tensor([[0.6], [0.8]]))  # g / |g| = (0.6, 0.8)
    nan = normalised_step(tau[:1], torch.full((1, 2, 1), float("nan")), gamma, low, high)
    torch.testing.assert_close(nan, tau[:1])


def test_the_chosen_initialiser_is_reported():
    planner = make("mixed", seed=2, target=0.3)
    seen = []
    for k in range(30):
        position = 0.3 + 0.1 * k
        plan = planner.plan(IMAGE, joint(1, position))
        best = int(np.argmin(losses_of(planner, planner.net, planner.candidates, position)))  # found independently
        assert plan.initialiser == planner.candidate_initialisers[best]
        seen.append(plan.initialiser)
    assert set(seen) == {"constant", "shift"}  # both kinds won somewhere: the check above saw each label


def test_conv_features_are_computed_once_per_cycle_and_never_back_propagated():
    calls = []

    class Counting(ToyRod):
        def encode(self, image):
            calls.append(torch.is_grad_enabled())
            return super().encode(image)

    planner = make("mixed", net=Counting())
    planner.plan(IMAGE, joint(1))
    assert calls == [False]


@pytest.mark.parametrize("bad, message", [
    (dict(tau_max=[0.0]), "tau_max"),
    (dict(tau_max=[float("nan")]), "tau_max"),
    (dict(horizon=0), "horizon"),
    (dict(net=object()), "encode"),
])
def test_bad_construction_is_refused(bad, message):
    args = dict(net=ToyRod(), config=PlannerConfig(), tau_max=[0.2], horizon=10)
    args.update(bad)
    with pytest.raises(PlannerError, match=message):
        Planner(**args)


def test_bad_targets_and_images_are_refused_and_change_nothing():
    planner = Planner(ToyRod(), PlannerConfig(), [0.2], 10)
    with pytest.raises(PlannerError, match="no target"):
        planner.plan(IMAGE, joint(1))
    with pytest.raises(PlannerError, match="empty"):
        planner.set_target(np.zeros((S, S), np.uint8))
    with pytest.raises(PlannerError, match="square"):
        planner.set_target(np.ones((S, S + 1), np.uint8))
    assert not planner.has_target
    planner.set_target(blob_mask(0.5))
    with pytest.raises(PlannerError, match="image"):
        planner.plan(np.zeros((3, 32, 32), np.float32), joint(1))
    assert planner.plan(IMAGE, joint(1)).sequence.shape == (10, 1)


def _net_with_batch_norm_statistics(m: int, horizon: int, predicted_steps: int = 1):
    from model.net import DynamicsNet, NetSpec
    torch.manual_seed(0)
    net = DynamicsNet(NetSpec(3, m, horizon, predicted_steps=predicted_steps)).eval()
    for module in net.modules():  # non-trivial batch-norm statistics, so folding is really exercised
        if isinstance(module, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
    return net


def test_the_planning_copy_of_a_dynamics_net_agrees_with_it_and_plans_the_same():
    from model.export import script
    from model.planning_net import planning_net
    net = _net_with_batch_norm_statistics(2, 5)
    copy = planning_net(script(net))
    assert "batch_norm" not in str(copy.decode.graph)
    from model.planning_net import stepper
    assert stepper(copy) == copy.plan_step  # the one-call step survives freezing (else: the slower by-parts path)
    image = (np.random.default_rng(0).random((3, S, S)) < 0.2).astype(np.float32)
    plans = []
    for module in (net, copy):
        planner = Planner(module, PlannerConfig(method="mixed"), [0.2, 0.3], 5, seed=7)
        planner.set_target(blob_mask(0.5))
        plans.append([planner.plan(image, joint(2, 0.1)) for _ in range(3)])
    for a, b in zip(*plans):
        np.testing.assert_allclose(a.sequence, b.sequence, atol=1e-4)
        assert a.loss_before == pytest.approx(b.loss_before, rel=1e-3)
        assert a.loss_after == pytest.approx(b.loss_after, rel=1e-3)


@pytest.mark.parametrize("m", [1, 2])
def test_the_explicit_backward_pass_gives_autograds_torque_gradients(m):
    from model.planning_net import planning_net, scorer
    net = _net_with_batch_norm_statistics(m, 4)
    copy = planning_net(net)
    generator = torch.Generator().manual_seed(3)
    features = net.encode(torch.rand(1, 3, S, S, generator=generator)).detach()
    joint_state = torch.randn(1, m, 3, generator=generator)
    torques = (torch.rand(6, 4, m, generator=generator) * 2 - 1) * 0.2
    target = torch.rand(S, S, generator=generator)
    tau = torques.clone().requires_grad_(True)
    losses = (net.decode(features, joint_state, tau) - target).square().mean(dim=(1, 2))
    (expected,) = torch.autograd.grad(losses.sum(), tau)
    scale = float(expected.abs().max())
    assert scale > 0
    for score in (scorer(copy), scorer(net)):
        with torch.no_grad():
            predicted, got_losses, best, gradient = score(features, joint_state, torques, target, LAST)
            # each candidate alone is the best of its batch: the adjoint pass checked for every sequence
            alone = [score(features, joint_state, torques[i:i + 1], target, LAST)[3][0] for i in range(6)]
        assert best == int(torch.argmin(losses))
        torch.testing.assert_close(got_losses, losses.detach(), rtol=1e-4, atol=1e-7)
        torch.testing.assert_close(gradient[0], expected[best], rtol=1e-3, atol=1e-4 * scale)
        torch.testing.assert_close(torch.stack(alone), expected, rtol=1e-3, atol=1e-4 * scale)
        assert predicted.shape == (6, S, S)


LAST = torch.tensor([0.0, 0.0, 1.0])  # step weights: the loss at t+T alone (model.planner.STEP_SCORES_MIX)


@pytest.mark.parametrize("score_steps", ["blend", "nearest", "mean", "last"])
def test_a_net_predicting_several_steps_is_scored_by_its_step_losses_and_their_exact_gradient(score_steps):
    from model.planner import STEP_SCORES_MIX
    from model.planning_net import planning_net, scorer
    from model.net import DynamicsNet, NetSpec
    torch.manual_seed(0)
    net = DynamicsNet(NetSpec(3, 2, 6, predicted_steps=3)).train()
    with torch.no_grad():  # batch-norm statistics of real forward passes: live ReLUs, a gradient to check
        for _ in range(5):
            net(torch.rand(16, 3, S, S), torch.randn(16, 2, 3), torch.rand(16, 6, 2) * 0.4 - 0.2)
    net.eval()
    copy = planning_net(net)
    mix = torch.tensor(STEP_SCORES_MIX[score_steps](PlannerConfig(blend_nearest=0.8)))
    generator = torch.Generator().manual_seed(4)
    features = net.encode(torch.rand(1, 3, S, S, generator=generator)).detach()
    joint_state = torch.randn(1, 2, 3, generator=generator)
    torques = (torch.rand(6, 6, 2, generator=generator) * 2 - 1) * 0.2
    target = torch.rand(S, S, generator=generator)
    # the reference, written out: per candidate the loss at each of the 3 steps, weighted
    tau = torques.clone().requires_grad_(True)
    each = (net.decode_steps(features, joint_state, tau) - target).square().mean(dim=(2, 3))  # (6, 3)
    nearest = torch.nn.functional.one_hot(each.detach().argmin(1), 3).float()
    weights = mix[0] * nearest + mix[1] / 3 + mix[2] * torch.tensor([0.0, 0.0, 1.0])
    losses = (weights * each).sum(1)
    (expected,) = torch.autograd.grad(losses.sum(), tau)
    scale = float(expected.abs().max())
    assert scale > 0  # a gradient that can be wrong (an all-zero one would pass any relative tolerance)
    for score in (scorer(copy), scorer(net)):
        with torch.no_grad():
            predicted, got_losses, best, gradient = score(features, joint_state, torques, target, mix)
            alone = torch.stack([score(features, joint_state, torques[i:i + 1], target, mix)[3][0]
                                 for i in range(6)])
        assert best == int(torch.argmin(losses))
        torch.testing.assert_close(got_losses, losses.detach(), rtol=1e-4, atol=1e-7)
        torch.testing.assert_close(alone, expected, rtol=1e-3, atol=1e-4 * scale)
        torch.testing.assert_close(predicted, net.decode(features, joint_state, torques).detach(), rtol=1e-4,
                                   atol=1e-5)
    if score_steps != "last":  # the earlier steps decide: another loss than t+T's alone
        assert not torch.allclose(losses, each[:, -1])


def test_planning_copy_refuses_what_is_not_a_dynamics_net():
    from model.planning_net import PlanningNetError, planning_net
    with pytest.raises(PlanningNetError, match="not a DynamicsNet"):
        planning_net(ToyRod())


def test_planning_copy_refuses_a_net_that_does_not_wrap_joint_positions(monkeypatch):
    import model.net
    from model.planning_net import PlanningNetError, planning_net
    net = _net_with_batch_norm_statistics(1, 4)
    monkeypatch.setattr(model.net, "wrap_angle", lambda position: position)  # an old export's decode
    with pytest.raises(PlanningNetError, match="wrap joint positions"):
        planning_net(net)
