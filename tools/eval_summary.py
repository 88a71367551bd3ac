"""What an evaluation found: each setting's figures against No Optimization, the paper's results as
checks, and the Markdown table."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Mapping, Optional, Union

import numpy as np

from tools.eval_methods import METHODS, NO_OPTIMIZATION
from tools.rate_metrics import ABOVE_TOLERANCE, rate, rate_figures, within_tolerance

if TYPE_CHECKING:
    from tools.cmd_eval import EvalOptions
    from tools.eval_provenance import Machine, ModelProvenance
    from model.config import PlannerConfig


@dataclass(frozen=True)
class Setting:
    """One cell of the experiment: scene x target x horizon x method (horizon None for No Optimization)."""

    scene: str
    target: str
    horizon: Optional[int]
    method: str


@dataclass
class SettingResult:
    """A setting's episodes as they ran."""

    setting: Setting
    chamfer: list          # per episode: (K,) px
    traces: list           # per episode: EpisodeTrace (images kept for the first only)


@dataclass(frozen=True)
class SettingSummary:
    """The figures of one setting (all its episodes' frames pooled); a summary.json entry, field by field.

    rate_th10: Rate(th10). chamfer_*: px. above_no_optimization: the Rate curve is nowhere more than
    ABOVE_TOLERANCE below No Optimization's, at any threshold; largest_shortfall (> 0 where No Optimization's
    curve is higher) and shortfall_at_px say where it is lowest against it (``largest_shortfall``).
    rate_area_gain: the mean of curve minus No Optimization's over the figures' threshold grid.
    step_improved_fraction: share of cycles whose step lowered the loss (None for No Optimization).
    initialisers: how often each initialiser's candidate was chosen.
    """

    rate_th10: float
    rate_th10_per_episode: tuple[float, ...]
    chamfer_mean: float
    chamfer_median: float
    chamfer_min: float
    above_no_optimization: bool
    largest_shortfall: float
    shortfall_at_px: float
    rate_area_gain: float
    plan_ms_median: float
    plan_ms_p99: float
    step_improved_fraction: Optional[float]
    initialisers: Mapping[str, int]
    frames: int


def setting_summary(result: SettingResult, threshold: float, reference_frames: np.ndarray,
                    grid: np.ndarray) -> SettingSummary:
    """reference_frames: No Optimization's chamfers (all episodes); grid: the figures' thresholds, px."""
    frames = np.concatenate(result.chamfer)
    curve, reference = rate(frames, grid), rate(reference_frames, grid)
    figures = rate_figures(frames, reference_frames, threshold)  # as rate-report and experiment compute them
    traces = result.traces
    plan_ms = np.concatenate([t.plan_ms for t in traces])
    improved = np.concatenate([t.loss_after < t.loss_before for t in traces])
    names = [name for t in traces for name in t.initialiser if name is not None]
    return SettingSummary(
        rate_th10=figures.rate_th10,
        rate_th10_per_episode=tuple(float(rate(c, np.array([threshold]))[0]) for c in result.chamfer),
        chamfer_mean=float(frames.mean()), chamfer_median=figures.chamfer_median,
        chamfer_min=float(frames.min()),
        above_no_optimization=within_tolerance(figures.largest_shortfall),
        largest_shortfall=figures.largest_shortfall, shortfall_at_px=figures.shortfall_at_px,
        rate_area_gain=float(np.trapezoid(curve - reference, grid) / (grid[-1] - grid[0])),
        plan_ms_median=float(np.median(plan_ms)), plan_ms_p99=float(np.percentile(plan_ms, 99)),
        step_improved_fraction=float(improved.mean()) if result.setting.method != NO_OPTIMIZATION else None,
        initialisers={name: names.count(name) for name in sorted(set(names))},
        frames=figures.frames)


@dataclass(frozen=True)
class TargetSummary:
    """One target's results: the target, th10 (px), No Optimization's figures and each setting's by
    horizons[T][method]."""

    description: str
    pose: Mapping[str, float]
    holdable: bool
    th10: float
    no_optimization: SettingSummary
    horizons: Mapping[int, Mapping[str, SettingSummary]]


@dataclass(frozen=True)
class Check:
    """One of the paper's results, checked on this run (docs/method.md): what, the value found, whether it held."""

    check: str
    value: Union[float, str, list]
    passed: bool


@dataclass(frozen=True)
class EvalSummary:
    """What an evaluation found; summary.json is ``dataclasses.asdict`` of it (horizon keys become strings).

    frames_per_episode: CONTROL cycles per episode. scenes: scene -> target name -> TargetSummary.
    perception: the settings each scene ran with (its models'). models: each model's provenance, by scene
    and horizon. machine: where it ran. (Other weights give other figures, and `make eval`'s recipe gave
    other weights on another machine: docs/method.md.) planner: the [planner] settings every setting ran
    with (model.config.PlannerConfig; None in older summaries) but for its method and seed: each setting
    runs its own method, and episode e draws planner seed e.
    """

    options: "EvalOptions"
    frames_per_episode: int
    scenes: Mapping[str, Mapping[str, TargetSummary]]
    perception: Mapping[str, object]
    checks: tuple[Check, ...]
    models: tuple["ModelProvenance", ...] = ()
    machine: Optional["Machine"] = None
    planner: Optional["PlannerConfig"] = None


def checks(scenes: Mapping[str, Mapping[str, TargetSummary]]) -> tuple[Check, ...]:
    """The paper's results as checks on what ran (absent settings are skipped): on the rod, T = 10 with Mixed
    reaches Rate(th10) >= 0.7 on each target; on the string the best method reaches 0.5; every optimising
    curve lies above No Optimization's. scenes: EvalSummary.scenes."""
    found = []
    for scene, targets in scenes.items():
        for name, entry in targets.items():
            horizons = entry.horizons
            if scene == "rod" and "mixed" in horizons.get(10, {}):
                value = horizons[10]["mixed"].rate_th10
                found.append(Check(f"rod {name}: Rate(th10) with T=10, Mixed >= 0.7", value, value >= 0.7))
            if scene == "string":
                best = max(((r.rate_th10, f"T={h} {m}") for h, ms in horizons.items() for m, r in ms.items()),
                           default=None)
                if best is not None:
                    found.append(Check(f"string {name}: best Rate(th10) >= 0.5 ({best[1]})", best[0],
                                       best[0] >= 0.5))
            below = [f"T={h} {m}" for h, ms in horizons.items() for m, r in ms.items()
                     if not r.above_no_optimization]
            found.append(Check(f"{scene} {name}: every optimising curve above No Optimization", below or "all",
                               not below))
    return tuple(found)


def table(summary: EvalSummary) -> str:
    lines = ["| scene | target | T | method | Rate(th10) | mean chamfer px | above No Opt | plan ms p50/p99 |",
             "|---|---|---|---|---|---|---|---|"]
    for scene, targets in summary.scenes.items():
        for name, entry in targets.items():
            reference = entry.no_optimization
            lines.append(f"| {scene} | {name} (th10 = {entry.th10:.0f}) | - | No Optimization | "
                         f"{reference.rate_th10:.2f} | {reference.chamfer_mean:.0f} | - | - |")
            for horizon, methods in entry.horizons.items():
                for method, r in methods.items():
                    above = "yes" if r.above_no_optimization else \
                        f"no (-{r.largest_shortfall:.3f} at {r.shortfall_at_px:.0f} px)"
                    lines.append(f"| {scene} | {name} | {horizon} | {METHODS[method].label} | {r.rate_th10:.2f} | "
                                 f"{r.chamfer_mean:.0f} | {above} | {r.plan_ms_median:.1f}/{r.plan_ms_p99:.1f} |")
    lines.append("")
    lines.append(f"Rate(th10): share of frames (all episodes) with chamfer below th10, the chamfer below which No "
                 f"Optimization spends 10% of its frames. above No Opt: the Rate curve is nowhere more than "
                 f"{ABOVE_TOLERANCE:g} below No Optimization's (else: the largest shortfall and where).")
    lines.append("")
    lines += [f"- {'PASS' if c.passed else 'FAIL'}: {c.check}: {c.value}" for c in summary.checks]
    if summary.models or summary.machine:  # what made these numbers: other weights give other ones
        lines += ["", "Made with:"]
        lines += [f"- {model.describe()}" for model in summary.models]
        if summary.planner is not None:
            settings = {k: v for k, v in vars(summary.planner).items() if k not in ("method", "seed")}
            lines.append("- planner: " + ", ".join(f"{k} {v}" for k, v in settings.items()))
        if summary.machine is not None:
            lines.append(f"- machine: {summary.machine.describe()}")
    return "\n".join(lines) + "\n"
