"""Dynamics-Net (the paper's Section II-A and II-C): image + flow (+ depth), joint state and a torque
sequence in, the image T frames later out (and, with ``predicted_steps`` K > 1, the images at K steps on the
way: the paper's Discussion suggests outputting "the images not only at t+T but also at [t+1, t+T]").

Shapes (B batch, C input channels 3 or 4, S image side, M actuators, T horizon, F = 128 features, K
predicted steps, 1 as in the paper):

    encode(image (B, C, S, S))                                        -> features (B, F)
    decode(features (B, F), joint (B, M, 3), torques (B, T, M))       -> image (B, S, S) in [0, 1] at t+T
    decode_steps(features (B, F), joint (B, M, 3), torques (B, T, M)) -> images (B, K, S, S) at t + steps
    forward(image, joint, torques) = decode(encode(image), joint, torques)

``steps`` (NetSpec.steps, the scripted module's ``steps``) are the K frame offsets, evenly spaced and ending at
T: ceil(T k / K) for k = 1..K (T = 15, K = 3: 5, 10, 15); the last image of ``decode_steps`` is ``decode``'s.

``image`` channels: binary object mask {0, 1}, optical flow x, flow y (S-pixels per frame / flow_scale,
clipped to [-1, 1], as model.perception makes them), depth in [0, 1] (cloth only). ``joint[..., 0:3]``:
position rad, velocity rad/s, torque Nm. ``torques``: the command at t .. t+T-1 in Nm. Callers pass raw SI
values: the normalisation (statistics of the training data) lives in the module's buffers and is exported
with it. The position is first wrapped to [-pi, pi) (``wrap_angle``): a revolute joint's pose repeats every
turn, and a joint that spins freely (the string's light arm turns many times under random torque) would
otherwise reach values never seen in training.

Layers, as the paper gives them:
- Conv block: five 3x3 convolutions, stride 2, padding 1, with 4, 8, 16, 32, 64 channels (64 -> 2 px), each
  followed by batch norm and ReLU. Its 64 x 2 x 2 = 256 outputs are mapped to the 128-unit image feature by
  one linear layer (+ batch norm, ReLU). The paper gives the FC input as 128 + M(3 + T) but not how the
  256 conv values become 128; this linear layer is our reading and belongs to ``encode``.
- FC block: 128 + M(3+T) -> 128 -> 128 -> 128 -> 256 units (linear, batch norm, ReLU).
- Deconv block: the conv block mirrored: the 256 units as 64 x 2 x 2, five 3x3 transposed convolutions,
  stride 2, with 32, 16, 8, 4, 1 channels (2 -> 64 px); batch norm and ReLU except at the output, which is a
  sigmoid. With K predicted steps the output layer has K channels, one image per step; nothing else changes.

The planner computes ``encode`` once per cycle (under ``torch.no_grad()``) and back-propagates through
``decode`` only: nothing in ``decode`` depends on the conv block's parameters.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

FEATURES = 128
CONV_CHANNELS = (4, 8, 16, 32, 64)
FC_UNITS = (128, 128, 128)


@dataclass(frozen=True)
class NetSpec:
    """The sizes a Dynamics-Net is built for (all taken from the training data).

    channels: input channels, 3 (binary, flow x, flow y) or 4 (+ depth). num_actuators: M.
    horizon: T, frames predicted ahead and length of the torque sequence. image_size: S, a multiple of 32.
    predicted_steps: K, images predicted on the way to t+T, the last at t+T (1: the paper's net).
    """

    channels: int
    num_actuators: int
    horizon: int
    image_size: int = 64
    predicted_steps: int = 1

    def __post_init__(self):
        if self.channels not in (3, 4):
            raise ValueError(f"channels: 3 or 4, got {self.channels}")
        if self.num_actuators < 1:
            raise ValueError(f"num_actuators: must be >= 1, got {self.num_actuators}")
        if self.horizon < 1:
            raise ValueError(f"horizon: must be >= 1, got {self.horizon}")
        if self.image_size < 32 or self.image_size % 32:
            raise ValueError(f"image_size: a multiple of 32, got {self.image_size}")
        if not 1 <= self.predicted_steps <= self.horizon:
            raise ValueError(f"predicted_steps: in 1..horizon ({self.horizon}), got {self.predicted_steps}")

    @property
    def steps(self) -> tuple[int, ...]:
        """The K frame offsets of the predicted images, evenly spaced, the last T."""
        return predicted_steps(self.horizon, self.predicted_steps)

    @property
    def bottleneck_side(self) -> int:
        """Side of the conv block's output (2 for S = 64)."""
        return self.image_size // 2 ** len(CONV_CHANNELS)


@dataclass(frozen=True)
class Normalisation:
    """Input statistics of the training data; the module subtracts the mean and divides by the scale.

    image_mean, image_std: (C,) per input channel. joint_mean, joint_std: (M, 3) per actuator and
    quantity (wrapped position rad, velocity rad/s, torque Nm). torque_scale: (M,) Nm, the torque sequence is
    divided by it (tau_max).
    """

    image_mean: tuple[float, ...]
    image_std: tuple[float, ...]
    joint_mean: tuple[tuple[float, float, float], ...]
    joint_std: tuple[tuple[float, float, float], ...]
    torque_scale: tuple[float, ...]

    @staticmethod
    def identity(spec: NetSpec) -> "Normalisation":
        m = spec.num_actuators
        return Normalisation(image_mean=(0.0,) * spec.channels, image_std=(1.0,) * spec.channels,
                             joint_mean=((0.0, 0.0, 0.0),) * m, joint_std=((1.0, 1.0, 1.0),) * m,
                             torque_scale=(1.0,) * m)

    def check(self, spec: NetSpec) -> None:
        """Raise ValueError unless every statistic has the spec's shape and every scale is > 0."""
        shapes = {"image_mean": (spec.channels,), "image_std": (spec.channels,),
                  "joint_mean": (spec.num_actuators, 3), "joint_std": (spec.num_actuators, 3),
                  "torque_scale": (spec.num_actuators,)}
        for name, shape in shapes.items():
            value = torch.tensor(getattr(self, name), dtype=torch.float64)
            if tuple(value.shape) != shape:
                raise ValueError(f"normalisation.{name}: expected shape {shape}, got {tuple(value.shape)}")
            if not torch.isfinite(value).all():
                raise ValueError(f"normalisation.{name}: must be finite")
            if name != "image_mean" and name != "joint_mean" and not (value > 0).all():
                raise ValueError(f"normalisation.{name}: must be > 0")


def predicted_steps(horizon: int, count: int) -> tuple[int, ...]:
    """``count`` frame offsets in 1..horizon, evenly spaced and ending at ``horizon``: ceil(T k / K)."""
    return tuple(-(-horizon * k // count) for k in range(1, count + 1))


def describe_steps(steps) -> str:
    """', predicting t+5, t+10, t+15' for a net of several steps; '' for the paper's one (for one-line summaries)."""
    return ", predicting " + ", ".join(f"t+{k}" for k in steps) if len(steps) > 1 else ""


def wrap_angle(position: torch.Tensor) -> torch.Tensor:
    """Angles in rad wrapped to [-pi, pi) (same shape)."""
    return torch.remainder(position + math.pi, 2 * math.pi) - math.pi


def image_losses(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The training loss per sample: predicted (B, S, S), target (S, S) or (B, S, S) -> (B,), the mean over
    pixels of the squared difference (the target is the blurred image, model.perception.blurred_target)."""
    return (predicted - target).square().mean(dim=(1, 2))


def step_losses(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``image_losses`` per predicted step: predicted (B, K, S, S), target (S, S) or (B, K, S, S) -> (B, K)."""
    batch, steps = predicted.shape[0], predicted.shape[1]
    target = target.flatten(0, 1) if target.dim() == 4 else target
    return image_losses(predicted.flatten(0, 1), target).view(batch, steps)


def _conv(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_channels, out_channels, 3, stride=2, padding=1, bias=False),
                         nn.BatchNorm2d(out_channels), nn.ReLU())


def _deconv(in_channels: int, out_channels: int) -> nn.Sequential:
    return nn.Sequential(nn.ConvTranspose2d(in_channels, out_channels, 3, stride=2, padding=1,
                                            output_padding=1, bias=False),
                         nn.BatchNorm2d(out_channels), nn.ReLU())


def _linear(in_units: int, out_units: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_units, out_units, bias=False), nn.BatchNorm1d(out_units), nn.ReLU())


class DynamicsNet(nn.Module):
    """The paper's Dynamics-Net. Scriptable as is (model/export.py); see the module docstring for shapes."""

    __jit_unused_properties__ = ["spec"]

    def __init__(self, spec: NetSpec, normalisation: Normalisation | None = None):
        super().__init__()
        normalisation = normalisation or Normalisation.identity(spec)
        normalisation.check(spec)
        # Plain ints are scripted as attributes, so callers of the exported module can read them.
        self.channels = spec.channels
        self.num_actuators = spec.num_actuators
        self.horizon = spec.horizon
        self.image_size = spec.image_size
        self.feature_size = FEATURES
        self.bottleneck_side = spec.bottleneck_side
        self.predicted_steps = spec.predicted_steps
        self.steps = list(spec.steps)

        side = spec.bottleneck_side
        conv_out = CONV_CHANNELS[-1] * side * side
        channels = (spec.channels,) + CONV_CHANNELS
        self.conv = nn.Sequential(*[_conv(a, b) for a, b in zip(channels[:-1], channels[1:])])
        self.image_feature = _linear(conv_out, FEATURES)
        units = (FEATURES + spec.num_actuators * (3 + spec.horizon),) + FC_UNITS
        self.fc = nn.Sequential(*[_linear(a, b) for a, b in zip(units[:-1], units[1:])],
                                _linear(FC_UNITS[-1], conv_out))
        mirrored = CONV_CHANNELS[::-1]
        self.deconv = nn.Sequential(*[_deconv(a, b) for a, b in zip(mirrored[:-1], mirrored[1:])])
        self.output = nn.ConvTranspose2d(mirrored[-1], spec.predicted_steps, 3, stride=2, padding=1,
                                         output_padding=1)

        self.register_buffer("image_mean", torch.zeros(spec.channels))
        self.register_buffer("image_std", torch.ones(spec.channels))
        self.register_buffer("joint_mean", torch.zeros(spec.num_actuators, 3))
        self.register_buffer("joint_std", torch.ones(spec.num_actuators, 3))
        self.register_buffer("torque_scale", torch.ones(spec.num_actuators))
        self.set_normalisation(normalisation)

    @property
    def spec(self) -> NetSpec:
        return NetSpec(self.channels, self.num_actuators, self.horizon, self.image_size, self.predicted_steps)

    @torch.jit.unused
    def set_normalisation(self, normalisation: Normalisation) -> None:
        normalisation.check(self.spec)
        with torch.no_grad():
            for name in ("image_mean", "image_std", "joint_mean", "joint_std", "torque_scale"):
                getattr(self, name).copy_(torch.tensor(getattr(normalisation, name), dtype=torch.float32))

    @torch.jit.unused
    def normalisation(self) -> Normalisation:
        def rows(t):
            return tuple(tuple(float(v) for v in row) for row in t.tolist())
        return Normalisation(image_mean=tuple(self.image_mean.tolist()), image_std=tuple(self.image_std.tolist()),
                             joint_mean=rows(self.joint_mean), joint_std=rows(self.joint_std),
                             torque_scale=tuple(self.torque_scale.tolist()))

    def forward(self, image: torch.Tensor, joint: torch.Tensor, torques: torch.Tensor) -> torch.Tensor:
        """image (B, C, S, S), joint (B, M, 3), torques (B, T, M) Nm -> predicted image (B, S, S) at t+T."""
        return self.decode(self.encode(image), joint, torques)

    @torch.jit.export
    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """image (B, C, S, S) raw [binary, flow x, flow y, (depth)] -> image features (B, F)."""
        if image.dim() != 4 or image.shape[1] != self.channels or image.shape[2] != self.image_size \
                or image.shape[3] != self.image_size:
            raise ValueError(f"image: expected (B, {self.channels}, {self.image_size}, {self.image_size}), "
                             f"got {list(image.shape)}")
        x = (image - self.image_mean.view(1, -1, 1, 1)) / self.image_std.view(1, -1, 1, 1)
        return self.image_feature(self.conv(x).flatten(1))

    @torch.jit.export
    def decode(self, features: torch.Tensor, joint: torch.Tensor, torques: torch.Tensor) -> torch.Tensor:
        """features (B|1, F), joint (B|1, M, 3) raw SI, torques (B, T, M) Nm -> image (B, S, S) in [0, 1] at
        t+T (the last of ``decode_steps``).

        A batch of one in ``features`` and ``joint`` is broadcast over the torque batch (the planner's N
        candidates from one state).
        """
        return self.decode_steps(features, joint, torques)[:, -1]

    @torch.jit.export
    def decode_steps(self, features: torch.Tensor, joint: torch.Tensor, torques: torch.Tensor) -> torch.Tensor:
        """As ``decode``, every predicted step: -> images (B, K, S, S) in [0, 1] at t + ``steps``."""
        if features.dim() != 2 or features.shape[1] != self.feature_size:
            raise ValueError(f"features: expected (B, {self.feature_size}), got {list(features.shape)}")
        if joint.dim() != 3 or joint.shape[1] != self.num_actuators or joint.shape[2] != 3:
            raise ValueError(f"joint: expected (B, {self.num_actuators}, 3), got {list(joint.shape)}")
        if torques.dim() != 3 or torques.shape[1] != self.horizon or torques.shape[2] != self.num_actuators:
            raise ValueError(f"torques: expected (B, {self.horizon}, {self.num_actuators}), "
                             f"got {list(torques.shape)}")
        batch = torques.shape[0]
        features = features.expand(batch, -1)
        joint = torch.cat([wrap_angle(joint[:, :, :1]), joint[:, :, 1:]], dim=2)
        joint = ((joint - self.joint_mean) / self.joint_std).expand(batch, -1, -1)
        sequence = torques / self.torque_scale
        x = torch.cat([features, joint.flatten(1), sequence.flatten(1)], dim=1)
        x = self.fc(x).view(batch, -1, self.bottleneck_side, self.bottleneck_side)
        return torch.sigmoid(self.output(self.deconv(x)))
