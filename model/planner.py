"""The torque-sequence planner: the paper's Section II-B.

One call of ``Planner.plan`` is one control cycle:

1. the conv features of the current image are computed once, under ``no_grad`` (never back-propagated);
2. N initial torque sequences come from the configured initialiser (Random, Constant, Shift or Mixed);
3. all N go through ``net.decode`` in one batch; the loss of each is the training loss, the MSE between the
   predicted image and the blurred target ``1 - tanh(beta * DT(target))`` (for a net that predicts several
   steps on the way to t+T, ``decode_steps``: its step losses combined as ``config.score_steps`` says,
   STEP_SCORES_MIX);
4. the best one takes one normalised gradient step ``tau - gamma * g / |g|`` (gamma = step * tau_max per
   actuator), clipped to ``[-tau_max, tau_max]``, and is forwarded again;
5. the first torque of the optimised sequence is sent if its loss is lower, else that of the initial one;
   the sequence sent is kept for the next cycle's Shift.

oneDNN is switched off during ``plan``: PyTorch's native kernels are faster on these small batches. (An
anytime refinement of all candidates over the rest of a cycle budget was built and evaluated; it lost to the
single step, docs/method.md, and was removed.)

The net is any object with ``encode(image (B, C, S, S)) -> (B, F)`` and
``decode(features (B, F), joint (B, M, 3), torques (B, T, M)) -> (B, S, S)``, and optionally ``decode_steps``
-> (B, K, S, S) (the eager DynamicsNet or its TorchScript export); steps 1 and 3-4 then run one call each,
the gradient by autograd. The daemon plans
with the net's planning copy (model.planning_net), whose ``plan_step`` does steps 1 and 3-4 in one call,
with an explicit backward pass; which of the two is used is fixed when the planner is built (``stepper``).
The candidate, joint and last-sequence buffers are allocated in the constructor (the target in
``set_target``) and only filled by ``plan``; the step's and the net's results are new tensors each cycle.
Initialisers are a table (``INITIALISERS``) of factories that bind a slice of the candidate buffer once.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, NamedTuple, Optional

import numpy as np
import torch

from drivers.errors import DnctlError
from model.config import PLANNER_METHODS, RANDOM_DRAWS, SHIFT_NOISES, STEP_SCORES, PlannerConfig
from model.perception import blurred_target
from model.planning_net import stepper


class PlannerError(DnctlError, ValueError):
    """The planner was given something it cannot use (wrong shape, empty target, no target yet)."""


@dataclass(frozen=True)
class Plan:
    """What one planning cycle decided.

    torque: (M,) float64 Nm, the command to send now (first step of ``sequence``).
    sequence: (T, M) float64 Nm, the sequence ``torque`` comes from (kept for the next Shift).
    loss_before: loss of the best initial candidate. loss_after: loss of the optimised sequence (after the
    gradient step); ``improved`` is ``loss_after < loss_before``, and then ``sequence`` is the optimised one.
    initialiser: which initialiser made the chosen candidate: "random", "constant" or "shift".
    plan_ms: wall time of the whole call, ms.
    predicted: (S, S) float32 in [0, 1], the net's image at t+T for ``sequence``.
    """

    torque: np.ndarray
    sequence: np.ndarray
    loss_before: float
    loss_after: float
    initialiser: str
    plan_ms: float
    improved: bool = False
    predicted: Optional[np.ndarray] = None


# --- initialisers -------------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class SamplingContext:
    """What initialisers draw from. tau_max: (M,) Nm. previous: (T, M) Nm, the last sequence sent (zeros after
    ``reset``). alpha: Shift noise as a fraction of tau_max. generator: the planner's seeded generator.
    shift_noise: "sequence" or "element" (SHIFT_NOISE_SHAPES). random_draw: "walk" or "element"
    (RANDOM_DRAW_FILLS). random_step: the walk's largest change per step, as a fraction of tau_max."""

    tau_max: torch.Tensor
    previous: torch.Tensor
    alpha: float
    generator: torch.Generator
    shift_noise: str = "sequence"
    random_draw: str = "walk"
    random_step: float = 0.25


# A factory binds an (n, T, M) view of the candidate buffer once and returns the hot-path fill.
InitialiserFactory = Callable[[torch.Tensor, SamplingContext], Callable[[], None]]


def _uniform_elements(out: torch.Tensor, ctx: SamplingContext) -> Callable[[], None]:
    def fill() -> None:
        out.uniform_(-1.0, 1.0, generator=ctx.generator).mul_(ctx.tau_max)
    return fill


def _random_walks(out: torch.Tensor, ctx: SamplingContext) -> Callable[[], None]:
    steps = torch.empty(out.shape)
    step_scale = ctx.random_step * ctx.tau_max
    low, high = -ctx.tau_max, ctx.tau_max

    def fill() -> None:
        steps.uniform_(-1.0, 1.0, generator=ctx.generator)
        out[:, 0].copy_(steps[:, 0]).mul_(ctx.tau_max)
        steps.mul_(step_scale)
        for k in range(1, out.shape[1]):  # T small ops; clipped at every step, as RECORD clips its walk
            torch.add(out[:, k - 1], steps[:, k], out=out[:, k]).clamp_(low, high)
    return fill


# How Random draws an (n, T, M) slice, per PlannerConfig.random_draw. "walk" keeps the candidates in the
# distribution the net was trained on (RECORD's excitation changes torque by at most dtau_max per frame);
# "element" is the literal reading of the paper, every element independent (jumps of up to 2 tau_max).
RANDOM_DRAW_FILLS: dict[str, InitialiserFactory] = {
    "walk": _random_walks,
    "element": _uniform_elements,
}


def random_initialiser(out: torch.Tensor, ctx: SamplingContext) -> Callable[[], None]:
    """Random(n): n random sequences within [-tau_max, tau_max]: per ``ctx.random_draw`` random walks like
    RECORD's excitation (first step uniform in the limits, each next one a uniform change within
    +-random_step tau_max, clipped), or every element uniform."""
    return RANDOM_DRAW_FILLS[ctx.random_draw](out, ctx)


def constant_levels(n: int) -> torch.Tensor:
    """(n,) fractions of tau_max dividing [-1, 1] equally: endpoints included; n = 1 gives 0."""
    return torch.linspace(-1.0, 1.0, n) if n > 1 else torch.zeros(n)


def constant_initialiser(out: torch.Tensor, ctx: SamplingContext) -> Callable[[], None]:
    """Constant(n): n sequences constant in time at levels dividing [-tau_max, tau_max] equally.

    With M > 1 every actuator takes the same fraction of its own tau_max in a candidate.
    """
    levels = constant_levels(out.shape[0])[:, None, None] * ctx.tau_max  # (n, 1, M)
    table = levels.expand_as(out).clone()

    def fill() -> None:
        out.copy_(table)
    return fill


# Shape of Shift's noise draw for an (n, T, M) slice, per PlannerConfig.shift_noise.
SHIFT_NOISE_SHAPES: dict[str, Callable[[int, int, int], tuple[int, int, int]]] = {
    "sequence": lambda n, t, m: (n, 1, m),  # one offset per sample and actuator: the sequence keeps its shape
    "element": lambda n, t, m: (n, t, m),   # a draw per time step
}


def shift_initialiser(out: torch.Tensor, ctx: SamplingContext) -> Callable[[], None]:
    """Shift(n, alpha): the last sequence sent moved one step earlier (its last step repeated), plus uniform
    noise in [-alpha tau_max, alpha tau_max] for each of n samples (per ``ctx.shift_noise``: one offset per
    sample, or per element), clipped to the limits."""
    noise = torch.empty(SHIFT_NOISE_SHAPES[ctx.shift_noise](*out.shape))
    scale = ctx.alpha * ctx.tau_max
    low, high = -ctx.tau_max, ctx.tau_max

    def fill() -> None:
        out[:, :-1].copy_(ctx.previous[1:])
        out[:, -1].copy_(ctx.previous[-1])
        out.add_(noise.uniform_(-1.0, 1.0, generator=ctx.generator).mul_(scale)).clamp_(low, high)
    return fill


INITIALISERS: dict[str, InitialiserFactory] = {
    "random": random_initialiser,
    "constant": constant_initialiser,
    "shift": shift_initialiser,
}

# Which initialisers fill the N candidates, in order: method -> ((initialiser, count), ...).
COMPOSITIONS: dict[str, Callable[[PlannerConfig], tuple[tuple[str, int], ...]]] = {
    "random": lambda c: (("random", c.candidates),),
    "constant": lambda c: (("constant", c.candidates),),
    "shift": lambda c: (("shift", c.candidates),),
    "mixed": lambda c: (("constant", c.constant_candidates), ("shift", c.candidates - c.constant_candidates)),
}


class StepMix(NamedTuple):
    """How a candidate's step losses (a net predicting K steps, model/net.py) make its loss: the weights of
    model.planning_net.step_weights. They sum to 1, so with the paper's one-step net every mix is the loss at
    t+T."""

    nearest: float  # on the lowest step loss: reach the target at some step
    mean: float     # spread over every step: be near it all the way
    last: float     # on t+T, the paper's loss


# score_steps -> its weights under a PlannerConfig c: blend reaches the target and stays near it, in the
# proportion c.blend_nearest (docs/method.md)
STEP_SCORES_MIX: dict[str, Callable[[PlannerConfig], StepMix]] = {
    "blend": lambda c: StepMix(nearest=c.blend_nearest, mean=1.0 - c.blend_nearest, last=0.0),
    "nearest": lambda c: StepMix(nearest=1.0, mean=0.0, last=0.0),
    "mean": lambda c: StepMix(nearest=0.0, mean=1.0, last=0.0),
    "last": lambda c: StepMix(nearest=0.0, mean=0.0, last=1.0),
}
if (set(COMPOSITIONS) != set(PLANNER_METHODS) or set(RANDOM_DRAW_FILLS) != set(RANDOM_DRAWS)
        or set(SHIFT_NOISE_SHAPES) != set(SHIFT_NOISES) or set(STEP_SCORES_MIX) != set(STEP_SCORES)):
    raise ImportError("model.planner's tables and model.config's names (methods, random draws, shift noises, "
                      "step scores) disagree")

LABELS = tuple(INITIALISERS)
PAPER_BETA = 0.5  # the target blur when the config leaves it to a model's metadata but there is none


# --- the planner ----------------------------------------------------------------------------------------
class Planner:
    """Optimised torque sequences toward a target image through a Dynamics-Net.

    net: encode/decode as in the module docstring (eval mode; its parameters are not trained here).
    config: PlannerConfig. tau_max: (M,) Nm, positive. horizon: T. seed: of every random draw.
    timer: seconds, monotonic (injected for tests); ``plan_ms`` uses it.
    """

    def __init__(self, net, config: PlannerConfig, tau_max, horizon: int, seed: int = 0,
                 timer: Callable[[], float] = time.perf_counter):
        tau = np.asarray(tau_max, dtype=np.float64).reshape(-1)
        if tau.size < 1 or not np.all(np.isfinite(tau)) or np.any(tau <= 0):
            raise PlannerError(f"tau_max must be positive and finite per actuator, got {tau_max!r}")
        if int(horizon) < 1:
            raise PlannerError(f"horizon must be >= 1, got {horizon!r}")
        for name in ("encode", "decode"):
            if not callable(getattr(net, name, None)):
                raise PlannerError(f"the net has no {name}() method (need a Dynamics-Net)")
        self.net = net
        self.config = config
        self.horizon = int(horizon)
        self.num_actuators = m = tau.size
        self._timer = timer
        self._seed = int(seed)
        n, t = config.candidates, self.horizon

        # float32 limits rounded toward zero, so no float32 torque ever exceeds the caller's float64 limit
        tau32 = tau.astype(np.float32)
        tau32 = np.where(tau32.astype(np.float64) > tau, np.nextafter(tau32, np.float32(0)), tau32)
        self.tau_max = torch.from_numpy(tau32)
        self._low, self._high = -self.tau_max, self.tau_max
        self._gamma = config.step * self.tau_max                  # (M,) Nm, the step length per actuator
        self._mix = torch.tensor(STEP_SCORES_MIX[config.score_steps](config))  # (3,) step weights of the loss
        self._generator = torch.Generator().manual_seed(self._seed)
        self._previous = torch.zeros(t, m)                         # last sequence sent, for Shift
        self._candidates = torch.zeros(n, t, m)                    # (N, T, M) initial sequences
        self._joint = torch.zeros(1, m, 3)
        self._target: Optional[torch.Tensor] = None                # (S, S) blurred target
        self._target_mask: Optional[np.ndarray] = None             # (S, S) uint8 {0, 1}, as given

        context = SamplingContext(tau_max=self.tau_max, previous=self._previous, alpha=config.alpha,
                                  generator=self._generator, shift_noise=config.shift_noise,
                                  random_draw=config.random_draw, random_step=config.random_step)
        self._fills: list[Callable[[], None]] = []
        labels: list[int] = []
        start = 0
        for name, count in COMPOSITIONS[config.method](config):
            if count > 0:
                self._fills.append(INITIALISERS[name](self._candidates[start:start + count], context))
                labels += [LABELS.index(name)] * count
                start += count
        self._labels = tuple(labels)
        self._plan_step = stepper(net)

    # -- episode and target ------------------------------------------------------------------------------
    @property
    def seed(self) -> int:
        """The seed the draws restart from at ``reset``."""
        return self._seed

    def reset(self, seed: Optional[int] = None) -> None:
        """Start a new episode: forget the last sequence (Shift starts from zero torque) and restart the draws
        from ``seed`` (the one kept, when not given): the same seed repeats an episode's draws exactly."""
        self._previous.zero_()
        if seed is not None:
            self._seed = int(seed)
        self._generator.manual_seed(self._seed)

    def set_target(self, mask: np.ndarray) -> None:
        """mask: (S, S) {0, 1} (bool or integer), the target binary image. Takes effect at the next plan."""
        mask = np.asarray(mask)
        if mask.ndim != 2 or mask.shape[0] != mask.shape[1]:
            raise PlannerError(f"a target must be a square (S, S) binary image, got shape {mask.shape}")
        if not np.any(mask):
            raise PlannerError("the target image is empty (no object pixel)")
        binary = (mask != 0).astype(np.uint8)
        self._target = torch.from_numpy(blurred_target(binary, self.beta))
        binary.setflags(write=False)
        self._target_mask = binary

    @property
    def beta(self) -> float:
        """The target blur of the loss: config.beta, or the paper's 0.5 where that is 0 (no model metadata)."""
        return self.config.beta or PAPER_BETA

    @property
    def has_target(self) -> bool:
        return self._target is not None

    @property
    def target_mask(self) -> Optional[np.ndarray]:
        """(S, S) uint8 {0, 1}, read-only: the target binary image, or None before set_target."""
        return self._target_mask

    @property
    def candidates(self) -> np.ndarray:
        """(N, T, M) Nm: a copy of the initial candidates of the last plan (diagnostics, tests)."""
        return self._candidates.numpy().astype(np.float64)

    @property
    def candidate_initialisers(self) -> tuple[str, ...]:
        """The initialiser of each of the N candidates, in order."""
        return tuple(LABELS[i] for i in self._labels)

    @property
    def previous_sequence(self) -> np.ndarray:
        """(T, M) Nm: the sequence the next Shift starts from."""
        return self._previous.numpy().astype(np.float64)

    # -- one cycle -------------------------------------------------------------------------------------
    def plan(self, image, joint) -> Plan:
        """image: (C, S, S) float32 network input; joint: (M, 3) [position rad, velocity rad/s, torque Nm].

        oneDNN (mkldnn) is switched off for the duration of the call: for these small batches PyTorch's
        native kernels are faster (the decoder's four transposed convolutions at batch 10: 1.1 ms against
        2.7 ms with oneDNN, timed one by one on the 2-core development machine).
        """
        previous = torch.backends.mkldnn.enabled
        torch.backends.mkldnn.enabled = False
        try:
            return self._plan(image, joint)
        finally:
            torch.backends.mkldnn.enabled = previous

    def _plan(self, image, joint) -> Plan:
        started = self._timer()
        if self._target is None:
            raise PlannerError("no target set: call set_target(mask) first")
        image = torch.as_tensor(image, dtype=torch.float32)
        if image.ndim != 3 or image.shape[1:] != self._target.shape:
            raise PlannerError(f"image must be (C, {self._target.shape[0]}, {self._target.shape[1]}), "
                               f"got {tuple(image.shape)}")
        self._joint[0].copy_(torch.as_tensor(joint))
        with torch.no_grad():
            for fill in self._fills:
                fill()
            # conv features once, never back-propagated; N candidates; one step on the best; decoded again
            predicted, losses, best, optimised, predicted_after, after = self._plan_step(
                image[None], self._joint, self._candidates, self._target, self._mix, self._gamma, self._low,
                self._high)
        loss_before, loss_after = float(losses[best]), float(after)
        initial = self._candidates[best:best + 1]
        improved = loss_after < loss_before
        chosen, shown = (optimised[0], predicted_after[0]) if improved else (initial[0], predicted[best])
        self._previous.copy_(chosen)
        sequence = chosen.numpy().astype(np.float64)
        return Plan(torque=sequence[0].copy(), sequence=sequence, loss_before=loss_before, loss_after=loss_after,
                    initialiser=LABELS[self._labels[best]], plan_ms=(self._timer() - started) * 1000.0,
                    improved=improved, predicted=shown.numpy().copy())

    def warm_up(self, image_shape: tuple[int, int, int], cycles: int = 4) -> None:
        """Run ``cycles`` plans on a blank image toward a dummy target so a TorchScript net is compiled (its
        first calls are slow) before the first real cycle; then reset. Call off the loop."""
        c, s, _ = image_shape
        saved = self._target, self._target_mask
        mask = np.zeros((s, s), np.uint8)
        mask[s // 2, :] = 1
        self.set_target(mask)
        for _ in range(cycles):
            self.plan(np.zeros(image_shape, np.float32), np.zeros((self.num_actuators, 3)))
        self._target, self._target_mask = saved
        self.reset()

