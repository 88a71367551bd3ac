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

The parts: tools.eval_scenes (targets, episode config), tools.eval_methods (methods, models, policies),
tools.eval_summary (figures per setting, checks, table), tools.eval_figures (PNG).
"""
from __future__ import annotations

import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tools.argtypes import comma_names, positive_float, positive_int
from tools.eval_figures import RatePanels, episode_figure, rate_figure, save_mask
from tools.eval_methods import METHODS, NO_OPTIMIZATION, check_model_identity, existing_model_path, model_path, \
    policy_for, with_model_perception
from tools.eval_provenance import model_provenance, this_machine
from tools.eval_scenes import EPISODE_SEED, TARGETS, EvalError, EvalTarget, render_target, scene_config
from tools.eval_summary import (EvalSummary, Setting, SettingResult, SettingSummary, TargetSummary, checks,
                                setting_summary, table)
from tools.rate_metrics import rate_grid, th10

HORIZONS = (5, 10, 15)
RATE_POINTS = 200  # thresholds of summary.json's rate_area_gain (the figures draw the exact curves)
SHOWN_HORIZON, SHOWN_METHOD = 10, "mixed"  # the episode figure's setting where it ran (the paper's Fig. 7)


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
    cycles = int(round(options.seconds * base.daemon.rate_hz))
    if cycles < 1:  # an episode without a CONTROL cycle has no frame to score
        raise EvalError(f"--seconds {options.seconds:g} is shorter than one control cycle at "
                        f"{base.daemon.rate_hz:g} Hz: give at least {1 / base.daemon.rate_hz:.3g} s")
    plan = _plan(options)
    models = Path(options.models)
    _check_models(models, options)  # fail before hours of work, not after
    bases = {scene: with_model_perception(base, models, scene, options.horizons) for scene in options.scenes}
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)  # only once the inputs are known good: a refusal leaves nothing
    targets = {(scene, target.name): (scene, target) for scene, target, _ in plan}
    masks = {key: render_target(scene_config(bases[scene], scene, EPISODE_SEED), target)
             for key, (scene, target) in targets.items()}
    results = _run_plan(bases, plan, masks, options, cycles, show_progress)
    scenes: dict[str, dict[str, TargetSummary]] = {}
    for scene in options.scenes:
        per_figure = {}
        scene_summary = scenes.setdefault(scene, {})
        for target in TARGETS[scene]:
            if (scene, target.name) not in masks:
                continue
            scene_summary[target.name], per_figure[target.name] = _summarise_target(scene, target, results, options)
            save_mask(out / f"target_{scene}_{target.name}.png", masks[(scene, target.name)])
            horizon = SHOWN_HORIZON if SHOWN_HORIZON in options.horizons else options.horizons[0]
            method = SHOWN_METHOD if SHOWN_METHOD in options.methods else options.methods[0]
            episode_figure(out / f"episode_{scene}_{target.name}.png",
                           f"{scene} {target.name}, T = {horizon}, {METHODS[method].label}, "
                           f"episode 1 of {options.episodes}",
                           results[Setting(scene, target.name, horizon, method)].traces[0], _tau_max(base, scene),
                           scene_summary[target.name].th10)
        if per_figure:
            rate_figure(out / f"rate_{scene}.png", scene, per_figure, options.horizons, options.methods,
                        f"{Path(options.models).name}/{scene}_T*.pt, {options.episodes} episodes of "
                        f"{options.seconds:g} s from rest per setting")
    summary = EvalSummary(options=options, frames_per_episode=cycles, scenes=scenes,
                          perception={scene: bases[scene].perception for scene in options.scenes},
                          checks=checks(scenes),
                          models=tuple(model_provenance(model_path(models, scene, horizon))
                                       for scene in options.scenes for horizon in options.horizons),
                          machine=this_machine(), planner=base.planner)
    np.savez_compressed(out / "chamfers.npz", **{  # every frame's chamfer, (episodes, frames) per setting
        "_".join(str(part) for part in dataclasses.astuple(setting)): np.stack(result.chamfer)
        for setting, result in results.items()})
    (out / "summary.json").write_text(json.dumps(dataclasses.asdict(summary), indent=1, sort_keys=False))
    (out / "table.md").write_text(table(summary))
    return summary


def _plan(options: EvalOptions) -> list[tuple[str, EvalTarget, Setting]]:
    """Every setting to run, No Optimization first for each target; EvalError when no target matches."""
    plan = []
    for scene in options.scenes:
        for target in TARGETS[scene]:
            if options.targets and target.name not in options.targets:
                continue
            plan.append((scene, target, Setting(scene, target.name, None, NO_OPTIMIZATION)))
            plan += [(scene, target, Setting(scene, target.name, h, m)) for h in options.horizons
                     for m in options.methods]
    if not plan:
        raise EvalError(f"no target matches {options.targets}")
    return plan


def _check_models(models: Path, options: EvalOptions) -> None:
    """EvalError unless every scene has its model for every horizon, and each says it is that model; a model
    that predicts worse than copying the current image is evaluated, with a warning on stderr."""
    from model.loading import read_metadata

    for scene in options.scenes:
        for horizon in options.horizons:
            path = existing_model_path(models, scene, horizon)
            metadata = read_metadata(path)
            check_model_identity(path, metadata, scene, horizon)
            held_out = metadata.metrics
            if held_out is not None and held_out.chamfer >= held_out.copy_chamfer:
                print(f"warning: {path} predicts its held-out images worse than copying the current image "
                      f"(chamfer {held_out.chamfer:.0f} px against {held_out.copy_chamfer:.0f} px): its results "
                      "say little about the method; record longer or train longer", file=sys.stderr)


def _run_plan(bases, plan, masks, options: EvalOptions, cycles: int,
              show_progress: bool) -> dict[Setting, SettingResult]:
    """Every setting's episodes, by setting, under one progress bar."""
    from tqdm import tqdm

    results = {}
    with tqdm(total=len(plan) * options.episodes, desc="eval episodes", unit="ep", disable=not show_progress,
              file=sys.stderr) as progress:
        for scene, target, setting in plan:
            horizon = "" if setting.horizon is None else f" T={setting.horizon}"  # No Optimization has none
            progress.set_postfix_str(f"{scene} {target.name}{horizon} {setting.method}", refresh=False)
            results[setting] = run_setting(bases[scene], setting, masks[(scene, target.name)], options.episodes,
                                           cycles, Path(options.models), progress)
    return results


def _summarise_target(scene: str, target: EvalTarget, results: dict[Setting, SettingResult],
                      options: EvalOptions) -> tuple[TargetSummary, RatePanels]:
    """The target's summary and its row of the rate figure."""
    reference_result = results[Setting(scene, target.name, None, NO_OPTIMIZATION)]
    reference_frames = np.concatenate(reference_result.chamfer)
    threshold = th10(reference_frames)
    grid = rate_grid([np.concatenate(r.chamfer) for s, r in results.items()
                      if (s.scene, s.target) == (scene, target.name)], RATE_POINTS)
    horizons: dict[int, dict[str, SettingSummary]] = {}
    chamfers: dict[int, dict[str, np.ndarray]] = {}
    for horizon in options.horizons:
        for method in options.methods:
            result = results[Setting(scene, target.name, horizon, method)]
            horizons.setdefault(horizon, {})[method] = setting_summary(result, threshold, reference_frames, grid)
            chamfers.setdefault(horizon, {})[method] = np.concatenate(result.chamfer)
    summary = TargetSummary(description=target.description, pose=target.pose, holdable=target.holdable,
                            th10=threshold,
                            no_optimization=setting_summary(reference_result, threshold, reference_frames, grid),
                            horizons=horizons)
    return summary, RatePanels(threshold, chamfers, reference_frames)


def run_setting(base, setting: Setting, target_mask: np.ndarray, episodes: int, cycles: int, models: Path,
                progress=None) -> SettingResult:
    """``episodes`` episodes of ``cycles`` CONTROL cycles from rest toward ``target_mask`` (S, S), each on
    its own world seed; the first keeps images for the episode figure. ``progress`` counts episodes."""
    from daemon.control import EpisodeFaulted, run_episode

    policy, info = policy_for(base, setting.scene, setting.horizon, setting.method, models)
    traces = []
    for episode in range(episodes):
        policy.reseed(episode)
        config = scene_config(base, setting.scene, EPISODE_SEED + episode)
        try:
            trace = run_episode(config, policy, target_mask, cycles, info, image_every=10 if episode == 0 else 0)
        except EpisodeFaulted as error:  # Rate(th) needs whole episodes: a cut one would flatter the setting
            horizon = "" if setting.horizon is None else f" T={setting.horizon}"
            hint = ("; random torque can carry the sim past motors.position_min_rad/max_rad: widen them or leave "
                    "them unset" if "PositionLimitExceeded" in str(error) else "")
            raise EvalError(f"{setting.scene} {setting.target}{horizon} {METHODS[setting.method].label}, episode "
                            f"{episode + 1}: {error} (nothing was written{hint})") from None
        traces.append(trace)
        if progress is not None:
            progress.update(1)
    return SettingResult(setting, [t.chamfer for t in traces], traces)


def _tau_max(base, scene: str) -> np.ndarray:
    from daemon.assembly import build_loop
    return np.asarray(build_loop(scene_config(base, scene, EPISODE_SEED)).motors.tau_max)


# --- the command ----------------------------------------------------------------------------------------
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
    parser.add_argument("--strict", action="store_true",
                        help="exit 1 when a check of the paper's results fails (default: 0, the checks are findings)")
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
    failed = [check for check in summary.checks if not check.passed]
    if args.strict and failed:
        print(f"--strict: {len(failed)} of {len(summary.checks)} checks failed", file=sys.stderr)
        return 1
    return 0
