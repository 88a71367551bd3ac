"""Config sections of model/: ``[perception]``, ``[train]`` and ``[planner]``. No heavy imports here."""
from __future__ import annotations

from dataclasses import dataclass

from drivers.config import require


@dataclass(frozen=True)
class PerceptionConfig:
    """The seven-step image pipeline and optical flow (see docs/perception.md).

    roi: (x, y, width, height) of the crop in camera pixels; (0, 0, 0, 0) takes the whole frame.
    size: side of the square binary image (64 in the paper).
    background: "captured" (subtract a frame captured with `dnctl capture-background`) or "running"
    (a running-average model).
    blur_kernel: odd Gaussian kernel side. threshold: grey-level difference that counts as object.
    closing_kernel, opening_kernel: side of the square structuring elements.
    """

    roi: tuple[int, int, int, int] = (0, 0, 0, 0)
    size: int = 64
    background: str = "captured"
    blur_kernel: int = 3
    threshold: int = 40
    closing_kernel: int = 3
    opening_kernel: int = 2

    def __post_init__(self):
        require(len(self.roi) == 4 and all(v >= 0 for v in self.roi), "roi", "(x, y, width, height) >= 0")
        require(8 <= self.size <= 256, "size", "must be in 8..256")
        require(self.background in ("captured", "running"), "background", "captured or running")
        require(self.blur_kernel >= 1 and self.blur_kernel % 2 == 1, "blur_kernel", "odd and >= 1")
        require(0 < self.threshold < 256, "threshold", "must be in 1..255")
        require(self.closing_kernel >= 1, "closing_kernel", "must be >= 1")
        require(self.opening_kernel >= 1, "opening_kernel", "must be >= 1")


PLANNER_METHODS = ("random", "constant", "shift", "mixed")


@dataclass(frozen=True)
class PlannerConfig:
    """The torque-sequence planner (the paper's Section II-B; see docs/method.md).

    method: the initialiser, random, constant, shift or mixed (the paper's Initialize-methods).
    candidates: N, initial sequences per cycle (10). constant_candidates: N_constant of mixed (3).
    alpha: Shift noise as a fraction of tau_max (0.25). step: gamma as a fraction of tau_max (0.25).
    beta: blur scale of the target in the loss 1 - tanh(beta * DT) (0.5, as in training).
    budget_ms: per-cycle planning budget in ms; anytime refinement starts no iteration that would end past it.
    anytime: after the paper's single step, spend the rest of the budget on further steps of all N candidates.
    """

    method: str = "mixed"
    candidates: int = 10
    constant_candidates: int = 3
    alpha: float = 0.25
    step: float = 0.25
    beta: float = 0.5
    budget_ms: float = 15.0
    anytime: bool = False

    def __post_init__(self):
        require(self.method in PLANNER_METHODS, "method", "one of " + ", ".join(PLANNER_METHODS))
        require(self.candidates >= 1, "candidates", "must be >= 1")
        require(0 <= self.constant_candidates <= self.candidates, "constant_candidates", "in 0..candidates")
        require(0 <= self.alpha <= 1, "alpha", "must be in 0..1")
        require(0 < self.step <= 1, "step", "must be in (0, 1]")
        require(self.beta > 0, "beta", "must be > 0")
        require(0 < self.budget_ms < 33, "budget_ms", "must be in (0, 33) ms")
