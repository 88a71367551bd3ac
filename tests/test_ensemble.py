"""bench/ensemble.py's experiment changes only how a candidate is scored: with one net it is the paper's step,
with several the loss is the mean of theirs and the gradient step follows that mean."""
import torch

from bench.ensemble import ensemble_step
from model.net import image_losses
from model.planning_net import normalised_step, stepper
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
        return types.SimpleNamespace(_plan_step="the paper's", warm_up=warm_up)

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
    assert planner.warm_up is False  # the paper's planner is not compiled for a step that replaces it
