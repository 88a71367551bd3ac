"""bench/ensemble.py's experiment changes only how a candidate is scored: with one net it is the paper's step,
with several the loss is the mean of theirs and the gradient step follows that mean."""
import torch

from bench.ensemble import JOINED_BY, differences, ensemble_step
from model.net import image_losses
from model.planning_net import combined_losses, normalised_step, stepper
from tests.test_horizon_family import _inputs
from tests.test_planner_toy import ToyRod


def test_with_one_net_it_is_the_papers_step():
    net, args = ToyRod(), _inputs()
    ours, papers = ensemble_step([net], args[4])(*args), stepper(net)(*args)
    assert ours[2] == papers[2]
    for a, b in zip(ours[:2] + ours[3:], papers[:2] + papers[3:]):
        torch.testing.assert_close(a, b)


def test_two_nets_score_by_the_mean_of_their_losses_and_step_down_its_gradient():
    first, second = ToyRod(gain=1.0), ToyRod(gain=3.0)
    image, joint, torques, target, mix, gamma, low, high = args = _inputs()

    def mean_loss(tau):
        return torch.stack([image_losses(n.decode(n.encode(image), joint, tau), target)
                            for n in (first, second)]).mean(0)

    with torch.no_grad():
        expected = mean_loss(torques)
    predicted, losses, best, optimised, _, after = ensemble_step([first, second], mix)(*args)
    torch.testing.assert_close(losses, expected)
    assert best == int(torch.argmin(expected))
    with torch.no_grad():
        torch.testing.assert_close(predicted, first.decode(first.encode(image), joint, torques))
    tau = torques[best:best + 1].clone().requires_grad_(True)
    (gradient,) = torch.autograd.grad(mean_loss(tau).sum(), tau)
    torch.testing.assert_close(optimised, normalised_step(torques[best:best + 1], gradient, gamma, low, high))
    with torch.no_grad():
        torch.testing.assert_close(after, mean_loss(optimised))
    # the second net changes the scores: the mean is neither net's loss alone
    with torch.no_grad():
        alone = image_losses(first.decode(first.encode(image), joint, torques), target)
    assert not torch.allclose(losses, alone)


def test_eval_with_runs_dnctl_eval_with_every_planner_scoring_by_the_given_step(monkeypatch):
    import types

    import daemon.control as control
    import tools.cli
    from bench.scored_step import eval_with

    def paper_planner(model, planner_config, tau_max, seed=None, warm_up=True):
        return types.SimpleNamespace(_plan_step="the paper's", built_with=(model, planner_config, tau_max, seed),
                                     warm_up=warm_up)

    monkeypatch.setattr(control, "create_planner", paper_planner)  # restored after the test
    built = []

    def dnctl(argv):
        built.append((argv, control.create_planner("model", "config", [0.2], seed=3)))
        return 0

    monkeypatch.setattr(tools.cli, "main", dnctl)
    assert eval_with(lambda model, config: ("ours", model, config), ["--", "--scenes", "rod"]) == 0
    (argv, planner), = built
    assert argv == ["eval", "--scenes", "rod"]
    assert planner._plan_step == ("ours", "model", "config")
    assert planner.built_with == ("model", "config", [0.2], 3)  # the paper's planner, as dnctl eval asked
    assert planner.warm_up is False  # the paper's planner is not compiled for a step that replaces it


class StepToy(torch.nn.Module):
    """A net predicting K = 3 steps (t+2, t+3, t+4) for M = 2: encode(image) -> (B, 1) zeros;
    decode_steps(features, joint, torques (B, 4, 2)) -> (B, 3, 8, 8), a blob at a position that is a sum of
    the torques so far weighted per time step and actuator (``weights`` (4, 2)), so the torque gradient
    depends on the step and the actuator."""

    side = 8

    def __init__(self, weights: torch.Tensor):
        super().__init__()
        self.weights = weights
        self.xs = torch.arange(self.side, dtype=torch.float32).view(1, 1, self.side).expand(1, self.side, -1)

    def encode(self, image):
        return torch.zeros(image.shape[0], 1)

    def decode_steps(self, features, joint, torques):
        images = []
        for k in (2, 3, 4):
            position = 3.5 + 10.0 * (torques[:, :k] * self.weights[:k]).sum((1, 2))
            images.append(torch.exp(-(self.xs - position.view(-1, 1, 1)) ** 2))
        return torch.stack(images, 1)

    def decode(self, features, joint, torques):
        return self.decode_steps(features, joint, torques)[:, -1]


def test_multi_step_nets_combine_their_own_steps_before_the_mean_and_step_down_its_gradient():
    generator = torch.Generator().manual_seed(1)
    nets = [StepToy(torch.rand(4, 2, generator=generator) - 0.5) for _ in range(2)]
    image, joint = torch.zeros(1, 3, 8, 8), torch.zeros(1, 2, 3)
    torques = torch.rand(7, 4, 2, generator=generator) * 0.4 - 0.2
    target = torch.zeros(8, 8)
    target[:, 6] = 1.0
    mix = torch.tensor([0.875, 0.125, 0.0])  # blend leaning on the nearest step
    limit = torch.full((2,), 0.2)

    def mean_loss(tau, of=nets):
        return torch.stack([combined_losses(n.decode_steps(None, joint, tau), target, mix)[0] for n in of]).mean(0)

    predicted, losses, best, optimised, _, after = ensemble_step(nets, mix)(
        image, joint, torques, target, mix, 0.25 * limit, -limit, limit)
    with torch.no_grad():
        torch.testing.assert_close(losses, mean_loss(torques))
        torch.testing.assert_close(predicted, nets[0].decode(None, joint, torques))
        # each net's steps are combined by its own nearest step: averaging the step losses first, or leaving
        # the mix out, would score otherwise
        steps_averaged = combined_losses(torch.stack([n.decode_steps(None, joint, torques) for n in nets]).mean(0),
                                         target, mix)[0]
        assert not torch.allclose(losses, steps_averaged)
        nearest_only = torch.stack([combined_losses(n.decode_steps(None, joint, torques), target,
                                                    torch.tensor([1.0, 0.0, 0.0]))[0] for n in nets]).mean(0)
        assert not torch.allclose(losses, nearest_only)
    assert best == int(torch.argmin(mean_loss(torques)))

    def stepped(of):
        tau = torques[best:best + 1].clone().requires_grad_(True)
        (gradient,) = torch.autograd.grad(mean_loss(tau, of).sum(), tau)
        return normalised_step(torques[best:best + 1], gradient, 0.25 * limit, -limit, limit)

    torch.testing.assert_close(optimised, stepped(nets))
    for alone in ([nets[0]], [nets[1]]):  # the step follows both nets, not either one
        assert not torch.allclose(optimised, stepped(alone))
    with torch.no_grad():
        torch.testing.assert_close(after, mean_loss(optimised))


def test_nets_that_disagree_in_what_an_ensemble_shares_are_named():
    import types

    def metadata(**changes):
        fields = {name: 1 for name in JOINED_BY} | {"reverse": (), "zero_offset_rad": ()}
        return types.SimpleNamespace(**(fields | changes))

    assert differences(metadata(), metadata()) == []
    assert differences(metadata(), metadata(beta=0.2, rate_hz=15)) == ["rate_hz", "beta"]
    assert differences(metadata(reverse=(True,)), metadata(reverse=(False,))) == ["reverse"]
    assert differences(metadata(reverse=(True,)), metadata()) == []  # a model that does not say agrees
    assert differences(metadata(zero_offset_rad=(0.0,)), metadata(zero_offset_rad=(1.0,))) == ["zero_offset_rad"]
    assert differences(metadata(zero_offset_rad=(0.0,)), metadata()) == []
