"""The planning copy of a Dynamics-Net: what the planner runs every control cycle.

``planning_net(net)`` turns a DynamicsNet (eager or its TorchScript export) into a frozen TorchScript
``PlanningNet`` with batch norm folded into the preceding layers and the parameters as constants (no weight
gradient can ever be computed). Besides ``encode`` and ``decode`` (the net's signatures and results) it has
``score``: the batched decode of the planner's N candidates, their losses and the torque gradient of the best
one, by an explicit adjoint (backward) pass through the decoder instead of autograd; and ``plan_step``, one
whole planning step in one call (encode, score, the normalised gradient step, the second decode). For these
tiny batches PyTorch's per-operation overhead, not arithmetic, sets much of the time: the explicit pass saves
the second forward of the best candidate that autograd needs and the autograd engine itself, and one call
saves the Python between the steps (bench/planner.py).

Shapes (F features, M actuators, T horizon, S image side, N candidates, K predicted steps):

    encode(image (1, C, S, S))                                   -> features (1, F)
    decode(features (B|1, F), joint (B|1, M, 3), torques (B, T, M)) -> image (B, S, S) at t+T
    decode_steps(features, joint, torques)                       -> images (B, K, S, S)
    score(features (1, F), joint (1, M, 3), torques (N, T, M), target (S, S), mix (3,))
        -> predicted (N, S, S) at t+T, losses (N,), best index, gradient (1, T, M) of losses[best]
    plan_step(image (1, C, S, S), joint (1, M, 3), torques (N, T, M), target (S, S), mix (3,),
              gamma (M,), low (M,), high (M,))
        -> predicted (N, S, S), losses (N,), best index, optimised (1, T, M), its prediction (1, S, S)
           and loss (1,); optimised = normalised_step(torques[best:best + 1], gradient, gamma, low, high)

The loss is the training loss, the mean over pixels of (predicted - target)^2 against the blurred target, at
each predicted step; a candidate's loss combines its K step losses by ``mix`` = (nearest, mean, last)
weights (``step_weights``; model.planner.STEP_SCORES_MIX). With the paper's one-step net every mix that sums to
1 gives the loss at t+T.
``scorer(net)`` and ``stepper(net)`` give the same ``score`` and ``plan_step`` for any net with encode/decode,
the gradient by autograd: the planner falls back to them; the tests check the explicit adjoint against
``scorer``, and ``planning_net`` checks the copy against both.
"""
from __future__ import annotations

import copy
from typing import Callable, List, Tuple

import torch
import torch.nn.functional as F

from drivers.errors import DnctlError
from model.net import step_losses, wrap_angle


def step_weights(losses: torch.Tensor, mix: torch.Tensor) -> torch.Tensor:
    """(B, K) step losses, mix (3,) -> (B, K) weights: mix[0] on each row's lowest loss (reach the target at
    some step), mix[1] / K on every step (be near it all the way), mix[2] on the last (the paper's t+T)."""
    nearest = torch.zeros_like(losses).scatter_(1, torch.argmin(losses, 1, keepdim=True), 1.0)
    last = torch.zeros_like(losses)
    last[:, -1] = 1.0
    return mix[0] * nearest + mix[1] / losses.shape[1] + mix[2] * last


def combined_losses(images: torch.Tensor, target: torch.Tensor, mix: torch.Tensor
                    ) -> Tuple[torch.Tensor, torch.Tensor]:
    """images (B, K, S, S), target (S, S), mix (3,) -> each candidate's loss (B,) and its step weights (B, K)
    (constants of the gradient: piecewise, the lowest step fixed)."""
    losses = step_losses(images, target)
    weights = step_weights(losses.detach(), mix)
    return (weights * losses).sum(1), weights


def normalised_step(tau: torch.Tensor, gradient: torch.Tensor, gamma: torch.Tensor, low: torch.Tensor,
                    high: torch.Tensor) -> torch.Tensor:
    """(B, T, M) -> (B, T, M): ``tau - gamma * g / |g|`` per sequence (gamma (M,) Nm per actuator), clipped
    to [low, high] (M,). A sequence whose gradient is not finite takes no step (the paper's rule then sends
    the initial sequence, where a NaN step would fault the loop)."""
    norm = torch.linalg.vector_norm(gradient.flatten(1), 2.0, [1]).clamp_min(1e-12)[:, None, None]
    # inf / inf and NaN are NaN and finite / inf is 0: zeroing the NaNs zeroes the whole step (one op)
    return torch.clamp(tau - gamma * torch.nan_to_num(gradient / norm, 0.0, 0.0, 0.0), low, high)


class PlanningNetError(DnctlError, ValueError):
    """The net cannot be made into a planning copy (not a DynamicsNet layout, or the copy disagrees)."""


class PlanningNet(torch.nn.Module):
    """A DynamicsNet with batch norm folded, for planning. Build it with ``planning_net``; see the module
    docstring for the methods and shapes. Layers, as model/net.py: conv block (5 convolutions + ReLU), the
    image-feature linear layer; FC block (4 linear + ReLU), the first transposed convolution as the matrix
    it is on the 2x2 bottleneck, three transposed convolutions + ReLU, the output one and a sigmoid."""

    def __init__(self, net):
        super().__init__()
        from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

        self.channels = int(net.channels)
        self.num_actuators = int(net.num_actuators)
        self.horizon = int(net.horizon)
        self.image_size = int(net.image_size)
        self.feature_size = int(net.feature_size)
        self.bottleneck_side = int(net.bottleneck_side)
        self.predicted_steps = int(net.predicted_steps)
        with torch.no_grad():
            self.image_mean = net.image_mean.detach().clone().view(1, -1, 1, 1)
            self.image_std = net.image_std.detach().clone().view(1, -1, 1, 1)
            self.joint_mean = net.joint_mean.detach().clone()
            self.joint_std = net.joint_std.detach().clone()
            self.torque_scale = net.torque_scale.detach().clone()
            convs = [fuse_conv_bn_eval(block[0], block[1]) for block in net.conv]
            self.conv_weight: List[torch.Tensor] = [c.weight.detach() for c in convs]
            self.conv_bias: List[torch.Tensor] = [c.bias.detach() for c in convs]
            feature = fuse_linear_bn_eval(net.image_feature[0], net.image_feature[1])
            self.feature_weight, self.feature_bias = feature.weight.detach(), feature.bias.detach()
            fcs = [fuse_linear_bn_eval(block[0], block[1]) for block in net.fc]
            self.fc_weight: List[torch.Tensor] = [f.weight.detach() for f in fcs]     # (out, in)
            self.fc_bias: List[torch.Tensor] = [f.bias.detach() for f in fcs]
            deconvs = [fuse_conv_bn_eval(block[0], block[1], transpose=True) for block in net.deconv]
            # The first one on the fixed 2x2 grid: its matrix (row i = response to input i, minus the bias);
            # the native kernel's per-call overhead is 6x the product's there.
            first = deconvs[0]
            c, s = first.in_channels, self.bottleneck_side
            offset = first(torch.zeros(1, c, s, s))
            self.dense_shape: List[int] = [-1] + list(offset.shape[1:])
            self.dense_weight = (first(torch.eye(c * s * s).view(-1, c, s, s)) - offset).flatten(1)  # (in, out)
            self.dense_bias = offset.flatten()
            self.deconv_weight: List[torch.Tensor] = [d.weight.detach() for d in deconvs[1:]]  # (in, out, 3, 3)
            self.deconv_bias: List[torch.Tensor] = [d.bias.detach() for d in deconvs[1:]]
            self.output_weight = net.output.weight.detach().clone()
            self.output_bias = net.output.bias.detach().clone()

    def forward(self, image: torch.Tensor, joint: torch.Tensor, torques: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(image), joint, torques)

    @torch.jit.export
    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """image (B, C, S, S) raw [binary, flow x, flow y, (depth)] -> features (B, F)."""
        x = (image - self.image_mean) / self.image_std
        for weight, bias in zip(self.conv_weight, self.conv_bias):
            x = torch.relu(F.conv2d(x, weight, bias, stride=2, padding=1))
        return torch.relu(F.linear(x.flatten(1), self.feature_weight, self.feature_bias))

    @torch.jit.export
    def decode(self, features: torch.Tensor, joint: torch.Tensor, torques: torch.Tensor) -> torch.Tensor:
        """features (B|1, F), joint (B|1, M, 3) raw SI, torques (B, T, M) Nm -> image (B, S, S) in [0, 1]."""
        return self._activations(features, joint, torques)[-1][:, -1]

    @torch.jit.export
    def decode_steps(self, features: torch.Tensor, joint: torch.Tensor, torques: torch.Tensor) -> torch.Tensor:
        """As ``decode``, every predicted step: -> images (B, K, S, S) in [0, 1]."""
        return self._activations(features, joint, torques)[-1]

    def _activations(self, features: torch.Tensor, joint: torch.Tensor, torques: torch.Tensor) -> List[torch.Tensor]:
        """Every layer's output after its ReLU (the masks of the adjoint pass); the last is the images (B, K, S, S)."""
        batch = torques.shape[0]
        joint = (torch.cat([wrap_angle(joint[:, :, :1]), joint[:, :, 1:]], dim=2) - self.joint_mean) / self.joint_std
        x = torch.cat([features.expand(batch, -1), joint.flatten(1).expand(batch, -1),
                       (torques / self.torque_scale).flatten(1)], dim=1)
        out: List[torch.Tensor] = []
        for weight, bias in zip(self.fc_weight, self.fc_bias):
            x = torch.relu(F.linear(x, weight, bias))
            out.append(x)
        x = torch.relu(torch.addmm(self.dense_bias, x, self.dense_weight)).view(self.dense_shape)
        out.append(x)
        for weight, bias in zip(self.deconv_weight, self.deconv_bias):
            x = torch.relu(F.conv_transpose2d(x, weight, bias, stride=2, padding=1, output_padding=1))
            out.append(x)
        x = torch.sigmoid(F.conv_transpose2d(x, self.output_weight, self.output_bias, stride=2, padding=1,
                                             output_padding=1))
        out.append(x)
        return out

    def _torque_gradient(self, out: List[torch.Tensor], target: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """The adjoint pass: ``out`` the activations of B candidates, ``weights`` (B, K) their step weights ->
        (B, T, M), the gradient of each candidate's loss by its own torque sequence. Each transposed
        convolution's adjoint is the convolution with the same weight; a ReLU passes the gradient where its
        output is > 0 (as autograd does)."""
        predicted = out[-1]
        g = (predicted - target) * (2.0 / float(target.numel())) * predicted * (1.0 - predicted)
        g = F.conv2d(g * weights[:, :, None, None], self.output_weight, stride=2, padding=1)
        for k in range(len(self.deconv_weight) - 1, -1, -1):
            g = F.conv2d(g * (out[len(self.fc_weight) + 1 + k] > 0), self.deconv_weight[k], stride=2, padding=1)
        g = torch.mm((g * (out[len(self.fc_weight)] > 0)).flatten(1), self.dense_weight.t())
        for k in range(len(self.fc_weight) - 1, -1, -1):
            g = torch.mm(g * (out[k] > 0), self.fc_weight[k])
        start = self.feature_size + 3 * self.num_actuators
        return g[:, start:].reshape(-1, self.horizon, self.num_actuators) / self.torque_scale

    @torch.jit.export
    def score(self, features: torch.Tensor, joint: torch.Tensor, torques: torch.Tensor,
              target: torch.Tensor, mix: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, int, torch.Tensor]:
        """The N candidates' predictions at t+T and losses, the best one's index and its torque gradient
        (1, T, M)."""
        out = self._activations(features, joint, torques)
        losses, weights = combined_losses(out[-1], target, mix)
        best = int(torch.argmin(losses))
        gradient = self._torque_gradient([a[best:best + 1] for a in out], target, weights[best:best + 1])
        return out[-1][:, -1], losses, best, gradient

    @torch.jit.export
    def plan_step(self, image: torch.Tensor, joint: torch.Tensor, torques: torch.Tensor, target: torch.Tensor,
                  mix: torch.Tensor, gamma: torch.Tensor, low: torch.Tensor, high: torch.Tensor
                  ) -> Tuple[torch.Tensor, torch.Tensor, int, torch.Tensor, torch.Tensor, torch.Tensor]:
        """One planning step (module docstring): score the candidates, step the best one, decode it again."""
        features = self.encode(image)
        predicted, losses, best, gradient = self.score(features, joint, torques, target, mix)
        optimised = normalised_step(torques[best:best + 1], gradient, gamma, low, high)
        after = self.decode_steps(features, joint, optimised)
        return predicted, losses, best, optimised, after[:, -1], combined_losses(after, target, mix)[0]


def planning_net(net) -> torch.jit.ScriptModule:
    """The frozen TorchScript PlanningNet of ``net``, a DynamicsNet (eager or exported; eval statistics).

    Checked against ``net`` on random inputs (features, predictions, the torque gradients of ``score``, the
    best candidate's and each one's alone, and ``plan_step``'s optimised sequence and loss after the step,
    against autograd through ``net``). Raises PlanningNetError if ``net`` is not a DynamicsNet layout or the
    copy disagrees with it.
    """
    from model.loading import quiet_torchscript
    from model.net import DynamicsNet, NetSpec

    try:
        spec = NetSpec(int(net.channels), int(net.num_actuators), int(net.horizon), int(net.image_size),
                       int(getattr(net, "predicted_steps", 1)))  # 1: exported before it existed
        eager = DynamicsNet(spec)
        eager.load_state_dict(copy.deepcopy(net.state_dict()))
    except (AttributeError, RuntimeError, ValueError) as error:
        raise PlanningNetError(f"not a DynamicsNet, cannot prepare it for planning: {error}") from None
    with quiet_torchscript():
        frozen = torch.jit.freeze(torch.jit.script(PlanningNet(eager.eval()).eval()),
                                  preserved_attrs=["encode", "decode", "decode_steps", "score", "plan_step"])
    _check_agreement(net, frozen, spec)
    return frozen


# --- scoring by autograd: any net with encode/decode --------------------------------------------------
Score = Callable[..., Tuple[torch.Tensor, torch.Tensor, int, torch.Tensor]]


def decoder_of_steps(net) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]:
    """``net.decode_steps`` where ``net`` has it, else ``net.decode`` as one step (B, 1, S, S)."""
    if callable(getattr(net, "decode_steps", None)):
        return net.decode_steps
    return lambda features, joint, torques: net.decode(features, joint, torques)[:, None]


def _autograd_score(decode_steps, features, joint, torques, target, mix):
    with torch.no_grad():
        predicted = decode_steps(features, joint, torques)
        losses = combined_losses(predicted, target, mix)[0]
    best = int(torch.argmin(losses))
    tau = torques[best:best + 1].detach().clone().requires_grad_(True)
    with torch.enable_grad():
        loss = combined_losses(decode_steps(features, joint, tau), target, mix)[0].sum()
        (gradient,) = torch.autograd.grad(loss, tau)
    return predicted[:, -1], losses, best, gradient


def scorer(net) -> Score:
    """``net.score`` where ``net`` has it (a PlanningNet), else the same contract computed by autograd
    through ``net.decode_steps`` or ``net.decode`` (the second forward of the best candidate included)."""
    if callable(getattr(net, "score", None)):
        return net.score
    decode_steps = decoder_of_steps(net)
    return lambda *args: _autograd_score(decode_steps, *args)


PlanStep = Callable[..., Tuple[torch.Tensor, torch.Tensor, int, torch.Tensor, torch.Tensor, torch.Tensor]]


def _step_by_parts(net, score: Score, image, joint, torques, target, mix, gamma, low, high):
    with torch.no_grad():
        features = net.encode(image)
    predicted, losses, best, gradient = score(features, joint, torques, target, mix)
    with torch.no_grad():
        optimised = normalised_step(torques[best:best + 1], gradient, gamma, low, high)
        after = decoder_of_steps(net)(features, joint, optimised)
    return predicted, losses, best, optimised, after[:, -1], combined_losses(after, target, mix)[0]


def stepper(net) -> PlanStep:
    """``net.plan_step`` where ``net`` has it (a PlanningNet), else the same contract from ``net.encode``,
    ``scorer(net)`` and ``net.decode``, one call each."""
    if callable(getattr(net, "plan_step", None)):
        return net.plan_step
    score = scorer(net)
    return lambda *args: _step_by_parts(net, score, *args)


def _check_agreement(reference, candidate, spec) -> None:
    generator = torch.Generator().manual_seed(0)
    b, s, m, t = 3, spec.image_size, spec.num_actuators, spec.horizon
    image = torch.rand(1, spec.channels, s, s, generator=generator)
    joint = torch.randn(1, m, 3, generator=generator)
    joint[..., 0] *= 20.0  # positions many turns out: a net must wrap them as model.net does (a freely spinning arm)
    torques = torch.rand(b, t, m, generator=generator) * 2 - 1
    target = torch.rand(s, s, generator=generator)
    mix = torch.tensor([0.25, 0.5, 0.25])  # every kind of step weight at once
    results = []
    for module in (reference, candidate):
        score = scorer(module)
        with torch.no_grad():
            features = module.encode(image)
        predicted, losses, best, gradient = score(features, joint, torques, target, mix)
        # each candidate alone is the best of its batch: the adjoint pass is checked for every sequence
        each = torch.cat([score(features, joint, torques[i:i + 1], target, mix)[3] for i in range(b)])
        limit = torch.ones(m)
        step = stepper(module)(image, joint, torques, target, mix, 0.25 * limit, -limit, limit)
        results.append((best, features, predicted, losses, gradient, each, step[3], step[5]))
    (best_reference, *reference_values), (best_candidate, *candidate_values) = results
    hint = "(a model exported by an older dnctl, which did not wrap joint positions? train it again)"
    if best_reference != best_candidate:
        raise PlanningNetError(f"the planning copy picks candidate {best_candidate}, the net {best_reference} {hint}")
    names = ("features", "prediction", "losses", "torque gradient of the best", "torque gradients",
             "optimised sequence", "loss after the step")
    for name, a, b_ in zip(names, reference_values, candidate_values):
        # gradients of an untrained net can be ~1e-7: their tolerance scales with them; the step's direction
        # is the gradient's divided by its norm, so it takes the gradients' relative tolerance as absolute
        scale = max(1e-3, float(a.abs().max())) if "gradient" in name else max(1.0, float(a.abs().max()))
        atol = 1e-3 if name == "optimised sequence" else 1e-5 * scale
        if not torch.allclose(a, b_, rtol=1e-3, atol=atol):
            raise PlanningNetError(f"the planning copy of the net disagrees with it in its {name} "
                                   f"by {float((a - b_).abs().max()):.3g} {hint}")
