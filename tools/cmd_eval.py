"""``dnctl eval``: the paper's control experiments in lockstep simulation (its Figs. 8 and 11).

For each scene, each of its two targets (``TARGETS``: one the object can hold still, one it cannot; on the
cloth's table every shape rests, so both cloth targets can be held), each
horizon T and each method (an initialiser, and No Optimization), ``--episodes``
episodes of ``--seconds`` from rest run in-process through the daemon's own loop
(daemon.control.run_episode -> daemon.assembly.build_loop). Every frame's chamfer distance to the target is
kept. Rate(th) is the fraction of a setting's frames (all its episodes pooled) whose chamfer is below th;
th10 is the chamfer below which No Optimization spends 10% of its frames for that target.

Outputs in ``--out``: ``rate_<scene>.png`` (a row per target, a column per T, a curve per method, like the
paper's figures), ``episode_<scene>_<target>.png`` (current images, chamfer and torque over time of the
first episode with T = 10 and Mixed, else the first method), ``target_<scene>_<target>.png`` (each target
image), ``summary.json``, ``table.md`` and ``chamfers.npz`` (every frame's chamfer per setting).
Models are read from ``--models DIR`` as ``<scene>_T<T>.pt`` (``dnctl train`` makes them); each one's metadata
must say the same (its horizon T, and recordings of that scene only), else EvalError before any episode. A
scene is run with the perception settings its models were trained with (from their metadata).
"""
from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Optional, Union

import numpy as np

from drivers.errors import DnctlError
from model.plotting import headless_pyplot
from tools.argtypes import positive_float, positive_int
from tools.rate_metrics import (ABOVE_TOLERANCE, draw_rates, largest_shortfall, rate, rate_grid, th10,
                                 within_tolerance)

HORIZONS = (5, 10, 15)
NO_OPTIMIZATION = "none"


@dataclass(frozen=True)
class EvalMethod:
    """A compared method: its label in figures and tables, and the planner method it runs (``initialiser``:
    a PlannerConfig.method, model.config.PLANNER_METHODS); None for No Optimization, the random-torque
    baseline that needs no model."""

    label: str
    initialiser: Optional[str]

    def planner_config(self, planner):
        """``planner`` (the configured PlannerConfig) with this method's initialiser; the rest unchanged."""
        return dataclasses.replace(planner, method=self.initialiser)


METHODS: dict[str, EvalMethod] = {
    "random": EvalMethod("Random", "random"),
    "constant": EvalMethod("Constant", "constant"),
    "shift": EvalMethod("Shift", "shift"),
    "mixed": EvalMethod("Mixed", "mixed"),
    NO_OPTIMIZATION: EvalMethod("No Optimization", None),
}
RATE_POINTS = 200
EPISODE_SEED = 1000  # episode e runs on world seed EPISODE_SEED + e and planner seed e, for every method


class EvalError(DnctlError, ValueError):
    """Bad options or missing inputs of `dnctl eval` (the message says what to do)."""


@dataclass(frozen=True)
class EvalTarget:
    """A target: ``name`` (the paper's A1, ...), the sim pose it is rendered from (``SimWorld.set_pose``
    keywords, docs/simulation.md), whether the object can stay there with a constant torque, and why."""

    name: str
    # Keywords, not a dataclass: each scene's set_pose takes its own keys (rod: angle, velocity; string: arm,
    # tilt, bend, settle; cloth: unfold, settle), so a type here would only repeat those signatures.
    pose: Mapping[str, float]
    holdable: bool
    description: str


TARGETS: dict[str, tuple[EvalTarget, EvalTarget]] = {
    "rod": (
        EvalTarget("A1", {"angle": 0.30}, True,
                   "rod raised 17 deg: held still with 0.12 Nm (tau_max 0.2 Nm holds it up to 30 deg)"),
        EvalTarget("A2", {"angle": 0.57}, False,
                   "rod raised 33 deg: beyond the static range (holding it needs 0.22 Nm > tau_max), so the "
                   "rod cannot rest there; the nearest it can stay is 30 deg, at +tau_max"),
    ),
    "string": (
        EvalTarget("B1", {"arm": 1.4, "settle": 2.0}, True,
                   "arm turned 80 deg, the string hanging still from its tip"),
        EvalTarget("B2", {"arm": 0.0, "tilt": 0.3}, False,
                   "string swung out 17 deg to the side, straight: it cannot stay there, only swing through it"),
    ),
    "string_floor": (
        EvalTarget("C1", {"arm": -1.2, "settle": 2.0}, True,
                   "arm turned 69 deg the other way, the string dragged along and lying still on the floor"),
        EvalTarget("C2", {"arm": 0.3, "tilt": 0.6}, False,
                   "string lifted off the floor, swung up 34 deg to the right: it falls back"),
    ),
    # On the table (planar, seen from above, with friction) every shape of the cloth rests, so both cloth
    # targets can be held: the fully and the partly unfolded sheet.
    "cloth": (
        EvalTarget("D1", {"unfold": 1.0, "settle": 2.0}, True, "the cloth unfolded flat (the paper's D)"),
        EvalTarget("D2", {"unfold": 0.7, "settle": 2.0}, True,
                   "the cloth 70% unfolded, lying still (no cloth shape is unholdable on the table)"),
    ),
}


# --- targets ------------------------------------------------------------------------------------------
def render_target(config, target: EvalTarget) -> np.ndarray:
    """(S, S) uint8 {0, 1}: the target's pose rendered by the scene's camera through the perception
    pipeline of live frames (tools.cmd_sim.target_mask, the same image as `dnctl sim target`).
    config: the eval config (its sim scene and perception)."""
    from tools.cmd_sim import target_mask

    mask = np.array(target_mask(config, target.pose), np.uint8)
    if not mask.any():
        raise EvalError(f"target {target.name} of {config.sim.scene} renders empty: check its pose {target.pose}")
    return mask


# --- runs -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Setting:
    """One cell of the experiment: scene x target x horizon x method (horizon None for No Optimization)."""

    scene: str
    target: str
    horizon: Optional[int]
    method: str


def scene_config(base, scene: str, seed: int):
    """``base`` with the sim scene, lockstep time and world seed of an episode (devices simulated)."""
    return dataclasses.replace(
        base, sim=dataclasses.replace(base.sim, scene=scene, seed=seed, clock="lockstep"),
        camera=dataclasses.replace(base.camera, type="sim"), motors=dataclasses.replace(base.motors, type="sim"))


def with_model_perception(base, models: Path, scene: str, horizons) -> object:
    """``base`` with the perception settings the scene's models were trained with, so that every method,
    No Optimization and the targets see frames as the models do (the daemon would be configured so).
    EvalError when the scene's models disagree about them."""
    from model.loading import read_metadata

    found = {h: read_metadata(model_path(models, scene, h)).perception for h in horizons}
    settings = set(found.values())
    if len(settings) > 1:
        values = {h: dataclasses.asdict(p) for h, p in found.items()}
        differing = [f for f in next(iter(values.values())) if len({repr(v[f]) for v in values.values()}) > 1]
        raise EvalError(f"the {scene} models were trained with different perception settings ("
                        + "; ".join(f"T={h}: " + ", ".join(f"{f} {v[f]}" for f in differing)
                                    for h, v in values.items())
                        + "): evaluate them separately (--horizons)")
    return dataclasses.replace(base, perception=settings.pop())


def model_path(models: Path, scene: str, horizon: int) -> Path:
    return models / f"{scene}_T{horizon}.pt"


def existing_model_path(models: Path, scene: str, horizon: int) -> Path:
    """``model_path``; EvalError saying how to make it when there is no file."""
    path = model_path(models, scene, horizon)
    if not path.is_file():
        raise EvalError(f"no model for {scene} with T = {horizon}: {path} is missing (make it with "
                        f"`dnctl train DATASET --horizon {horizon} --out {path}`, or point --models at the "
                        "directory that holds it)")
    return path


def check_model_identity(path: Path, metadata, scene: str, horizon: int) -> None:
    """EvalError unless the model's metadata says it is the ``scene`` model with T = ``horizon``: its
    horizon, and the scenes of the recordings it was trained on (exactly ``scene``). The file name alone
    proves nothing: a copied or renamed model would run and be reported as another setting."""
    scenes = sorted({dataset.scene for dataset in metadata.datasets})
    if metadata.horizon == horizon and scenes == [scene]:
        return
    if not scenes:
        trained = "no recorded dataset (untrained, or its metadata lists none)"
    else:
        trained = "recordings of " + ", ".join(s or "no sim scene (hardware or unlabelled)" for s in scenes)
    raise EvalError(f"{path} is not the {scene} model with T = {horizon}: its metadata says T = "
                    f"{metadata.horizon}, trained on {trained}; put the {scene} model with T = {horizon} "
                    f"there (`dnctl model info {path}` shows what a file is)")


def _policy_for(base, scene: str, horizon: Optional[int], method: str, models: Path):
    """(policy, ModelInfo) for a setting: the model loaded and prepared once; each episode reseeds the
    policy (``policy.reseed(e)``)."""
    from daemon.assembly import build_loop, hardware_spec
    from daemon.control import PlannerPolicy, create_planner, no_optimization
    from daemon.status import ModelInfo
    from model.loading import load_model

    config = scene_config(base, scene, EPISODE_SEED)
    loop = build_loop(config)  # only for its devices' description; nothing is opened
    tau_max = np.asarray(loop.motors.tau_max, dtype=np.float64)
    if method == NO_OPTIMIZATION:
        policy = no_optimization(config, loop.motors)
        info = ModelInfo(path="(no optimization)", horizon=0, num_actuators=len(tau_max),
                         channels=4 if loop.camera.has_depth else 3, image_size=config.perception.size)
        return policy, info
    path = existing_model_path(models, scene, horizon)
    loaded = load_model(path, expect=hardware_spec(loop, config))
    check_model_identity(path, loaded.metadata, scene, horizon)
    planner_config = METHODS[method].planner_config(config.planner)
    policy = PlannerPolicy(create_planner(loaded, planner_config, tau_max))
    meta = loaded.metadata
    info = ModelInfo(path=str(path), horizon=meta.horizon, num_actuators=meta.num_actuators,
                     channels=meta.channels, image_size=meta.image_size)
    return policy, info


@dataclass
class SettingResult:
    setting: Setting
    chamfer: list          # per episode: (K,) px
    traces: list           # per episode: EpisodeTrace (images kept for the first only)


def run_setting(base, setting: Setting, target_mask: np.ndarray, episodes: int, cycles: int, models: Path,
                progress=None) -> SettingResult:
    from daemon.control import run_episode

    policy, info = _policy_for(base, setting.scene, setting.horizon, setting.method, models)
    traces = []
    for episode in range(episodes):
        policy.reseed(episode)
        config = scene_config(base, setting.scene, EPISODE_SEED + episode)
        trace = run_episode(config, policy, target_mask, cycles, info, image_every=10 if episode == 0 else 0)
        traces.append(trace)
        if progress is not None:
            progress.update(1)
    return SettingResult(setting, [t.chamfer for t in traces], traces)


# --- metrics --------------------------------------------------------------------------------------------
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
    shortfall, shortfall_at = largest_shortfall(frames, reference_frames)
    traces = result.traces
    plan_ms = np.concatenate([t.plan_ms for t in traces])
    improved = np.concatenate([t.loss_after < t.loss_before for t in traces])
    names = [name for t in traces for name in t.initialiser if name is not None]
    return SettingSummary(
        rate_th10=float(rate(frames, np.array([threshold]))[0]),
        rate_th10_per_episode=tuple(float(rate(c, np.array([threshold]))[0]) for c in result.chamfer),
        chamfer_mean=float(frames.mean()), chamfer_median=float(np.median(frames)),
        chamfer_min=float(frames.min()),
        above_no_optimization=within_tolerance(shortfall),
        largest_shortfall=shortfall, shortfall_at_px=shortfall_at,
        rate_area_gain=float(np.trapezoid(curve - reference, grid) / (grid[-1] - grid[0])),
        plan_ms_median=float(np.median(plan_ms)), plan_ms_p99=float(np.percentile(plan_ms, 99)),
        step_improved_fraction=float(improved.mean()) if result.setting.method != NO_OPTIMIZATION else None,
        initialisers={name: names.count(name) for name in sorted(set(names))},
        frames=int(frames.size))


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
    perception: the settings each scene ran with (its models').
    """

    options: "EvalOptions"
    frames_per_episode: int
    scenes: Mapping[str, Mapping[str, TargetSummary]]
    perception: Mapping[str, object]
    checks: tuple[Check, ...]


# --- figures --------------------------------------------------------------------------------------------
def rate_figure(path: Path, scene: str, per_target: dict, horizons, methods) -> None:
    """per_target: target name -> (grid, th10, {horizon: {method: curve}}, no-optimisation curve)."""
    plt = headless_pyplot()
    rows, cols = len(per_target), len(horizons)
    figure, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    for r, (target, (grid, threshold, curves, reference)) in enumerate(per_target.items()):
        for c, horizon in enumerate(horizons):
            shown = {METHODS[m].label: curves[horizon][m] for m in methods if m in curves.get(horizon, {})}
            draw_rates(axes[r][c], grid, shown, reference, threshold, f"{scene} {target}, T = {horizon}",
                       METHODS[NO_OPTIMIZATION].label)
    axes[0][0].legend(fontsize=7, loc="lower right")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def episode_figure(path: Path, title: str, trace, tau_max) -> None:
    """Current images over time (target outlined), chamfer over time, torque over time."""
    import cv2
    plt = headless_pyplot()
    shown = min(len(trace.images), 10)
    picks = np.linspace(0, len(trace.images) - 1, shown).round().astype(int) if shown else []
    figure = plt.figure(figsize=(max(10, 1.3 * shown), 6.5))
    grid = figure.add_gridspec(3, max(shown, 1), height_ratios=[1.1, 1, 1])
    contours, _ = cv2.findContours(trace.target.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    for column, k in enumerate(picks):
        axis = figure.add_subplot(grid[0, column])
        axis.imshow(trace.images[k], cmap="gray", vmin=0, vmax=1)
        for contour in contours:
            points = contour[:, 0, :]
            axis.plot(np.append(points[:, 0], points[0, 0]), np.append(points[:, 1], points[0, 1]), "r-", lw=0.7)
        axis.set_title(f"{trace.time[trace.image_index[k]]:.1f} s", fontsize=8)
        axis.axis("off")
    axis = figure.add_subplot(grid[1, :])
    axis.plot(trace.time, trace.chamfer)
    axis.set_ylabel("d_chamfer [px]")
    axis.grid(alpha=0.3)
    axis = figure.add_subplot(grid[2, :])
    for m in range(trace.torque.shape[1]):
        axis.plot(trace.time, trace.torque[:, m], label=f"actuator {m}")
    for limit in np.atleast_1d(tau_max):
        axis.axhline(limit, color="grey", lw=0.6, ls=":")
        axis.axhline(-limit, color="grey", lw=0.6, ls=":")
    axis.set_ylabel("torque [Nm]")
    axis.set_xlabel("time [s]")
    axis.grid(alpha=0.3)
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


# --- the whole evaluation -------------------------------------------------------------------------------
@dataclass(frozen=True)
class EvalOptions:
    models: str                        # directory of <scene>_T<T>.pt
    scenes: tuple[str, ...] = ("rod", "string")
    horizons: tuple[int, ...] = HORIZONS
    methods: tuple[str, ...] = ("random", "constant", "shift", "mixed")
    targets: tuple[str, ...] = ()      # empty: both targets of each scene
    episodes: int = 5
    seconds: float = 10.0
    out: str = "eval-out"

    def __post_init__(self):
        unknown = [s for s in self.scenes if s not in TARGETS]
        if unknown:
            raise EvalError(f"unknown scene(s) {unknown}; choose from {', '.join(TARGETS)}")
        unknown = [m for m in self.methods if m not in METHODS or m == NO_OPTIMIZATION]
        if unknown:
            raise EvalError(f"unknown method(s) {unknown}; choose from "
                            f"{', '.join(m for m in METHODS if m != NO_OPTIMIZATION)} (No Optimization always runs)")
        if not self.horizons or any(h < 1 for h in self.horizons):
            raise EvalError(f"horizons must be >= 1, got {self.horizons}")
        if self.episodes < 1 or not (0 < self.seconds <= 600):
            raise EvalError("episodes must be >= 1 and seconds in (0, 600]")


def evaluate(base, options: EvalOptions, show_progress: bool = True) -> EvalSummary:
    """Run every setting, write the figures, summary.json and table.md to ``options.out``; return the summary."""
    from tqdm import tqdm

    cycles = int(round(options.seconds * base.daemon.rate_hz))
    if cycles < 1:  # an episode without a CONTROL cycle has no frame to score
        raise EvalError(f"--seconds {options.seconds:g} is shorter than one control cycle at "
                        f"{base.daemon.rate_hz:g} Hz: give at least {1 / base.daemon.rate_hz:.3g} s")
    out = Path(options.out)
    models = Path(options.models)
    plan = []
    for scene in options.scenes:
        targets = [t for t in TARGETS[scene] if not options.targets or t.name in options.targets]
        for target in targets:
            plan.append((scene, target, Setting(scene, target.name, None, NO_OPTIMIZATION)))
            plan += [(scene, target, Setting(scene, target.name, h, m)) for h in options.horizons
                     for m in options.methods]
    if not plan:
        raise EvalError(f"no target matches {options.targets}")
    from model.loading import read_metadata
    for scene in options.scenes:  # fail before hours of work, not after
        for horizon in options.horizons:
            path = existing_model_path(models, scene, horizon)
            check_model_identity(path, read_metadata(path), scene, horizon)
    bases = {scene: with_model_perception(base, models, scene, options.horizons) for scene in options.scenes}
    out.mkdir(parents=True, exist_ok=True)  # only once the inputs are known good: a refusal leaves nothing
    scenes: dict[str, dict[str, TargetSummary]] = {}
    results: dict[tuple, SettingResult] = {}
    masks: dict[tuple, np.ndarray] = {}
    with tqdm(total=len(plan) * options.episodes, desc="eval episodes", unit="ep", disable=not show_progress,
              file=sys.stderr) as progress:
        for scene, target, setting in plan:
            key = (scene, target.name)
            if key not in masks:
                masks[key] = render_target(scene_config(bases[scene], scene, EPISODE_SEED), target)
            horizon = "" if setting.horizon is None else f" T={setting.horizon}"  # No Optimization has none
            progress.set_postfix_str(f"{scene} {target.name}{horizon} {setting.method}", refresh=False)
            results[dataclasses.astuple(setting)] = run_setting(bases[scene], setting, masks[key],
                                                                options.episodes, cycles, models, progress)
    for scene in options.scenes:
        per_figure = {}
        scene_summary = scenes.setdefault(scene, {})
        for target in TARGETS[scene]:
            if (scene, target.name) not in masks:
                continue
            reference_result = results[(scene, target.name, None, NO_OPTIMIZATION)]
            reference_frames = np.concatenate(reference_result.chamfer)
            threshold = th10(reference_frames)
            every = [np.concatenate(r.chamfer) for k, r in results.items() if k[:2] == (scene, target.name)]
            grid = rate_grid(every, RATE_POINTS)
            reference = rate(reference_frames, grid)
            horizons: dict[int, dict[str, SettingSummary]] = {}
            curves: dict = {}
            for horizon in options.horizons:
                for method in options.methods:
                    result = results[(scene, target.name, horizon, method)]
                    horizons.setdefault(horizon, {})[method] = setting_summary(result, threshold,
                                                                               reference_frames, grid)
                    curves.setdefault(horizon, {})[method] = rate(np.concatenate(result.chamfer), grid)
            scene_summary[target.name] = TargetSummary(
                description=target.description, pose=target.pose, holdable=target.holdable, th10=threshold,
                no_optimization=setting_summary(reference_result, threshold, reference_frames, grid),
                horizons=horizons)
            per_figure[target.name] = (grid, threshold, curves, reference)
            _save_mask(out / f"target_{scene}_{target.name}.png", masks[(scene, target.name)])
            shown_horizon = 10 if 10 in options.horizons else options.horizons[0]
            shown_method = "mixed" if "mixed" in options.methods else options.methods[0]  # the paper's Fig. 7
            shown = results[(scene, target.name, shown_horizon, shown_method)]
            episode_figure(out / f"episode_{scene}_{target.name}.png",
                           f"{scene} {target.name}, T = {shown_horizon}, {METHODS[shown_method].label}, episode 0",
                           shown.traces[0], _tau_max(base, scene))
        if per_figure:
            rate_figure(out / f"rate_{scene}.png", scene, per_figure, options.horizons, options.methods)
    summary = EvalSummary(options=options, frames_per_episode=cycles, scenes=scenes,
                          perception={scene: bases[scene].perception for scene in options.scenes},
                          checks=checks(scenes))
    np.savez_compressed(out / "chamfers.npz", **{  # every frame's chamfer, (episodes, frames) per setting
        "_".join(str(part) for part in key): np.stack(result.chamfer) for key, result in results.items()})
    (out / "summary.json").write_text(json.dumps(dataclasses.asdict(summary), indent=1, sort_keys=False))
    (out / "table.md").write_text(table(summary))
    return summary


def _save_mask(path: Path, mask: np.ndarray) -> None:
    import cv2
    cv2.imwrite(str(path), (mask * 255).astype(np.uint8))


def _tau_max(base, scene: str) -> np.ndarray:
    from daemon.assembly import build_loop
    return np.asarray(build_loop(scene_config(base, scene, EPISODE_SEED)).motors.tau_max)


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
    return "\n".join(lines) + "\n"


# --- the command ----------------------------------------------------------------------------------------
def comma_names(text: str) -> tuple[str, ...]:
    """The --scenes, --targets and --methods lists: 'rod, string,' -> ('rod', 'string')."""
    return tuple(part.strip() for part in text.split(",") if part.strip())


def comma_ints(text: str) -> tuple[int, ...]:
    """The --horizons list: '5,10' -> (5, 10); EvalError for anything but integers."""
    try:
        return tuple(int(part) for part in comma_names(text))
    except ValueError:
        raise EvalError(f"expected comma-separated integers, got {text!r}") from None


def register(subparsers, common) -> None:
    parser = subparsers.add_parser(
        "eval", parents=[common], help="the paper's control experiments in lockstep simulation",
        description="Run the control experiments (scenes x targets x T x methods, No Optimization as the "
                    "baseline) through the daemon's loop in lockstep simulation; write Rate(th) figures, "
                    "per-episode figures, target images, summary.json, table.md and chamfers.npz.")
    parser.add_argument("--scenes", default="rod,string",
                        help="comma-separated, of: " + ", ".join(TARGETS) + " (default rod,string)")
    parser.add_argument("--targets", default="", help="comma-separated target names (default: both per scene)")
    parser.add_argument("--horizons", default="5,10,15", help="comma-separated T values (default 5,10,15)")
    parser.add_argument("--methods", default="random,constant,shift,mixed",
                        help="comma-separated, of: " + ", ".join(m for m in METHODS if m != NO_OPTIMIZATION)
                        + " (default all four; No Optimization always runs)")
    parser.add_argument("--episodes", type=positive_int, default=5, help="episodes per setting (default 5)")
    parser.add_argument("--seconds", type=positive_float, default=10.0, help="length of an episode (default 10 s)")
    parser.add_argument("--models", required=True,
                        help="directory of <scene>_T<T>.pt models (`make eval` trains them into eval-out/models)")
    parser.add_argument("--out", default="eval-out", help="output directory (default eval-out)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(run=run_eval)


def run_eval(args) -> int:
    from tools.cli import load_config_from

    options = EvalOptions(scenes=comma_names(args.scenes), horizons=comma_ints(args.horizons),
                          methods=comma_names(args.methods), targets=comma_names(args.targets),
                          episodes=args.episodes, seconds=args.seconds, models=args.models, out=args.out)
    import torch
    torch.set_num_threads(1)
    summary = evaluate(load_config_from(args), options, show_progress=not args.no_progress)
    print(table(summary), end="")
    print(f"figures, summary.json and table.md in {options.out}")
    return 0
