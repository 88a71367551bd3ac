"""An experiment, not a feature: score each candidate at several horizons, as the paper's Discussion suggests
("output the images not only at t+T but also at [t+1, t+T]"), with the models at hand instead of a new net.

The planner of a T model normally scores a sequence by the loss of its image at t+T. Here the sequence's
first k steps also go through the scene's model for horizon k, for every k in ``--family`` up to T (the
`make eval` models: T = 5, 10, 15), and the candidate's loss is the ``min`` (reach the target at any of
those horizons), the ``mean`` (be near it at all of them) or the ``blend`` (half of each) of the losses.
Everything else is the paper's step: the best candidate by that loss, one normalised gradient step (by
autograd through the nets), sent if it lowers the loss. Results: docs/method.md ("Scoring several horizons").

    python -m bench.horizon_family --combine min -- --scenes string --horizons 10,15 \
        --models eval-out/models --out family-min

Everything after ``--`` is `dnctl eval`'s own arguments; the evaluation runs as `dnctl eval` does, with the
planners built here.
"""
from __future__ import annotations

import argparse
import re
import sys

import torch

# --combine -> the planner's step score it is (model.planner.STEP_SCORES_MIX): the family's horizons stand
# for a multi-step net's steps, so a candidate's loss is combined as there.
COMBINES = {"min": "nearest", "blend": "blend", "mean": "mean"}


def family_step(nets: list[tuple[object, int]], combine: str, planner_config=None):
    """A planner ``plan_step`` (model.planning_net's contract) scoring every candidate with ``nets``: pairs of
    (planning net of horizon k, k), the longest last. planner_config: the [planner] settings (its
    blend_nearest weighs ``blend``; default: PlannerConfig())."""
    from bench.scored_step import autograd_plan_step
    from model.config import PlannerConfig
    from model.planner import STEP_SCORES_MIX

    mix = torch.tensor(STEP_SCORES_MIX[COMBINES[combine]](planner_config or PlannerConfig()))

    def losses_of(features, joint, torques, target):
        from model.planning_net import combined_losses

        images = torch.stack([net.decode(f, joint, torques[:, :k]) for (net, k), f in zip(nets, features)], dim=1)
        combined, weights = combined_losses(images, target, mix)
        # the image that stands for a candidate: its most weighted horizon's, the longest of equals (mean)
        shown = weights.shape[1] - 1 - weights.flip(1).argmax(dim=1)
        return combined, images[torch.arange(images.shape[0]), shown]

    return autograd_plan_step([net for net, _ in nets], losses_of)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.horizon_family", description=__doc__.split("\n")[0])
    parser.add_argument("--combine", choices=sorted(COMBINES), default="min")
    parser.add_argument("--family", default="5,10,15",
                        help="horizons whose models score a sequence besides T's own (those < T)")
    parser.add_argument("eval_args", nargs=argparse.REMAINDER, help="-- then `dnctl eval`'s arguments")
    args = parser.parse_args(argv)
    family = sorted(int(k) for k in args.family.split(","))

    from bench.scored_step import eval_with
    from model.loading import load_model
    from model.planning_net import planning_net

    def plan_step_for(model, planner_config):
        horizon = model.metadata.horizon
        nets = []
        for k in sorted({k for k in family if k < horizon} | {horizon}):
            loaded = load_model(re.sub(r"_T\d+\.pt$", f"_T{k}.pt", model.path))
            if loaded.metadata.horizon != k:
                raise SystemExit(f"{loaded.path} is not a T = {k} model (its metadata: T = {loaded.metadata.horizon})")
            nets.append((planning_net(loaded.module), k))
        return family_step(nets, args.combine, planner_config)

    return eval_with(plan_step_for, args.eval_args)


if __name__ == "__main__":
    sys.exit(main())
