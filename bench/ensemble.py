"""An experiment, not a feature: plan on an ensemble of Dynamics-Nets, each trained on its own recording.

Which string target the planner reaches was found to depend on the particular models (docs/method.md, "The
same on a second sample of models"): two samples of nets trained by the same recipe control string B2 very
differently. Planning on the mean loss of several such nets (as model-based RL does against a single model's
errors) is the obvious test of that. Here each candidate's loss is the mean over the nets of the planner's
own loss (its step losses combined by ``[planner] score_steps``); the rest is the paper's step: the best
candidate by that loss, one normalised gradient step of it (by autograd through every net), sent if it lowers
the loss. Results: docs/method.md ("An ensemble of two samples").

    python -m bench.ensemble --with second/models -- --scenes string --horizons 10,15 \
        --models first/models --out ensemble

Every model of ``--models`` is joined by the file of the same name in each ``--with`` folder, which must
agree with it in everything ``JOINED_BY`` names and in its motors' directions. Everything after ``--`` is
`dnctl eval`'s own arguments; the evaluation runs as `dnctl eval` does, with the planners built here. Its
provenance (summary.json, table.md) names the ``--models`` nets only.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

# What the nets of an ensemble must share (model.loading.ModelMetadata): one image and joint state go in, one
# torque sequence means one motion at one frame rate, one blurred target is scored.
JOINED_BY = ("horizon", "predicted_steps", "num_actuators", "channels", "image_size", "tau_max", "rate_hz",
             "beta", "perception")


def differences(mine, theirs) -> list[str]:
    """The fields two models' metadata must share and do not (JOINED_BY; reverse and the motors' zeros unless
    either leaves them unsaid, as training treats recordings that do not say)."""
    from drivers.config import zeros_agree

    differ = [name for name in JOINED_BY if getattr(theirs, name) != getattr(mine, name)]
    if mine.reverse and theirs.reverse and mine.reverse != theirs.reverse:
        differ.append("reverse")
    if not zeros_agree(mine.zero_offset_rad, theirs.zero_offset_rad):
        differ.append("zero_offset_rad")
    return differ


def ensemble_step(nets: list, mix: torch.Tensor):
    """A planner ``plan_step`` (model.planning_net's contract) scoring every candidate by the mean over ``nets``
    (planning nets of one horizon and step count) of their step losses combined by ``mix`` (3,)
    (model.planning_net.step_weights). The image that stands for a candidate is the first net's at t+T."""
    from bench.scored_step import autograd_plan_step
    from model.planning_net import combined_losses, decoder_of_steps

    decoders = [decoder_of_steps(net) for net in nets]

    def losses_of(features, joint, torques, target):
        images = [decode(f, joint, torques) for decode, f in zip(decoders, features)]
        losses = torch.stack([combined_losses(i, target, mix)[0] for i in images]).mean(0)
        return losses, images[0][:, -1]

    return autograd_plan_step(nets, losses_of)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.ensemble", description=__doc__.split("\n")[0])
    parser.add_argument("--with", dest="others", required=True,
                        help="comma-separated folders holding models of the same names as --models")
    parser.add_argument("eval_args", nargs=argparse.REMAINDER, help="-- then `dnctl eval`'s arguments")
    args = parser.parse_args(argv)
    others = [Path(p) for p in args.others.split(",") if p]

    from bench.scored_step import eval_with
    from model.loading import load_model
    from model.planner import STEP_SCORES_MIX
    from model.planning_net import planning_net

    def plan_step_for(model, planner_config):
        nets = [planning_net(model.module)]
        for folder in others:
            loaded = load_model(folder / Path(model.path).name)
            differ = differences(model.metadata, loaded.metadata)
            if differ:
                raise SystemExit(f"{loaded.path} and {model.path} differ in {', '.join(differ)}: the nets of an "
                                 "ensemble must share these")
            nets.append(planning_net(loaded.module))
        return ensemble_step(nets, torch.tensor(STEP_SCORES_MIX[planner_config.score_steps](planner_config)))

    return eval_with(plan_step_for, args.eval_args)


if __name__ == "__main__":
    sys.exit(main())
