"""The paper's planning step around a scoring of the experiments' own (bench/horizon_family.py,
bench/ensemble.py): the best candidate by that score, one normalised gradient step of it by autograd, the
optimised sequence scored again. The result is model.planning_net's ``plan_step`` contract."""
from __future__ import annotations

from typing import Callable, Sequence

import torch

# losses_of(features (one (1, F) per net), joint (1, M, 3), torques (B, T, M), target (S, S))
#     -> losses (B,), the image that stands for each candidate (B, S, S)
LossesOf = Callable[[list, torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def autograd_plan_step(nets: Sequence, losses_of: LossesOf):
    """A ``plan_step`` that encodes the image with every net of ``nets`` (under no_grad) and scores
    candidates by ``losses_of``; its gradient flows through ``losses_of`` only."""
    from model.planning_net import normalised_step

    def step(image, joint, torques, target, planner_mix, gamma, low, high):  # planner_mix: in losses_of
        with torch.no_grad():
            features = [net.encode(image) for net in nets]
            losses, predicted = losses_of(features, joint, torques, target)
        best = int(torch.argmin(losses))
        tau = torques[best:best + 1].detach().clone().requires_grad_(True)
        with torch.enable_grad():
            (gradient,) = torch.autograd.grad(losses_of(features, joint, tau, target)[0].sum(), tau)
        with torch.no_grad():
            optimised = normalised_step(torques[best:best + 1], gradient, gamma, low, high)
            after, predicted_after = losses_of(features, joint, optimised, target)
        return predicted, losses, best, optimised, predicted_after, after
    return step


def eval_with(plan_step_for: Callable, eval_args: list[str]) -> int:
    """Run `dnctl eval` with ``eval_args`` (a leading ``--`` dropped), every planner it builds scoring by
    ``plan_step_for(model, planner_config)`` (model: model.loading.LoadedModel) instead of the paper's step."""
    import daemon.control as control
    from tools.cli import main as dnctl

    paper_planner = control.create_planner

    def create_planner(model, planner_config, tau_max, seed=None, warm_up=True):
        planner = paper_planner(model, planner_config, tau_max, seed=seed, warm_up=False)
        planner._plan_step = plan_step_for(model, planner_config)  # the planner's scoring replaced
        return planner

    control.create_planner = create_planner  # dnctl eval builds its planners through this name
    return dnctl(["eval", *(eval_args[1:] if eval_args[:1] == ["--"] else eval_args)])
