"""A toy differentiable Dynamics-Net (same encode/decode shapes as the real one) and checks of the toy itself.

ToyRod draws a soft blob on a circle of radius ``radius`` px around the image centre. Its angle at t+T is
``position + features + gain * mean_t(sum_m torques)``: smooth in the torques, so a small normalised step
along the negative gradient lowers the loss. ``features`` is the angle of the image's centroid (encode),
so the conv-once path is exercised. ``flip_gradient`` makes the backward pass lie (it returns the negative
gradient), so a step makes things worse: the planner must then keep the initial sequence.
"""
from __future__ import annotations

import math

import numpy as np
import torch

S = 64


class _Flip(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        return -grad


class ToyRod(torch.nn.Module):
    """encode(image (B, C, S, S)) -> (B, 1);
    decode(features (B, 1), joint (B, M, 3), torques (B, T, M)) -> (B, S, S)."""

    def __init__(self, gain: float = 2.0, radius: float = 20.0, sigma: float = 3.0, flip_gradient: bool = False):
        super().__init__()
        self.gain, self.radius, self.sigma, self.flip = gain, radius, sigma, flip_gradient
        ys, xs = torch.meshgrid(torch.arange(S, dtype=torch.float32), torch.arange(S, dtype=torch.float32),
                                indexing="ij")
        self.register_buffer("xs", xs - S / 2)
        self.register_buffer("ys", ys - S / 2)

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        mass = image[:, 0].flatten(1).sum(1).clamp_min(1e-6)
        cx = (image[:, 0] * self.xs).flatten(1).sum(1) / mass
        cy = (image[:, 0] * self.ys).flatten(1).sum(1) / mass
        return torch.atan2(cy, cx)[:, None] * (mass[:, None] > 1e-3)

    def angle(self, features, joint, torques) -> torch.Tensor:
        torques = _Flip.apply(torques) if self.flip else torques
        return joint[:, 0, 0] + features[:, 0] + self.gain * torques.sum(2).mean(1)

    def decode(self, features, joint, torques) -> torch.Tensor:
        angle = self.angle(features, joint, torques)[:, None, None]
        dx = self.xs - self.radius * torch.cos(angle)
        dy = self.ys - self.radius * torch.sin(angle)
        return torch.exp(-(dx * dx + dy * dy) / (2 * self.sigma ** 2))

    def forward(self, image, joint, torques):
        return self.decode(self.encode(image), joint, torques)


def blob_mask(angle: float, radius: float = 20.0, size: int = 3) -> np.ndarray:
    """(S, S) uint8 target: a small square at ``angle`` on the toy's circle."""
    mask = np.zeros((S, S), np.uint8)
    x = int(round(S / 2 + radius * math.cos(angle)))
    y = int(round(S / 2 + radius * math.sin(angle)))
    mask[max(y - size // 2, 0):y + size // 2 + 1, max(x - size // 2, 0):x + size // 2 + 1] = 1
    return mask


def test_toy_gradient_matches_finite_difference():
    torch.manual_seed(0)
    net = ToyRod()
    features, joint = torch.zeros(1, 1), torch.zeros(1, 1, 3)
    tau = (torch.rand(1, 10, 1) - 0.5) * 0.2
    target = torch.rand(S, S)
    tau.requires_grad_(True)
    loss = (net.decode(features, joint, tau) - target).square().mean()
    (grad,) = torch.autograd.grad(loss, tau)
    eps = 1e-3
    probe = tau.detach().clone()
    probe[0, 3, 0] += eps
    up = (net.decode(features, joint, probe) - target).square().mean()
    probe[0, 3, 0] -= 2 * eps
    down = (net.decode(features, joint, probe) - target).square().mean()
    assert abs(float((up - down) / (2 * eps)) - float(grad[0, 3, 0])) < 1e-3 * max(1.0, abs(float(grad[0, 3, 0])))


def test_flipped_toy_lies_about_the_gradient():
    net, liar = ToyRod(), ToyRod(flip_gradient=True)
    args = (torch.zeros(1, 1), torch.zeros(1, 1, 3))
    tau = torch.full((1, 10, 1), 0.05, requires_grad=True)
    target = torch.rand(S, S, generator=torch.Generator().manual_seed(1))
    (g1,) = torch.autograd.grad((net.decode(*args, tau) - target).square().mean(), tau)
    (g2,) = torch.autograd.grad((liar.decode(*args, tau) - target).square().mean(), tau)
    assert torch.allclose(g1, -g2)


def test_encode_finds_the_blob_angle():
    net = ToyRod()
    image = torch.zeros(1, 3, S, S)
    image[0, 0] = torch.from_numpy(blob_mask(1.0).astype(np.float32))
    assert abs(float(net.encode(image)[0, 0]) - 1.0) < 0.1
