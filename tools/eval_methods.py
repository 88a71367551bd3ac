"""The evaluation's methods and their models: which policy each compared method runs, where its model
file is, and the checks that a model is the one its setting needs."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from tools.eval_scenes import EPISODE_SEED, EvalError, scene_config

NO_OPTIMIZATION = "none"


@dataclass(frozen=True)
class EvalMethod:
    """A compared method: its label in figures and tables, the planner method it runs (``initialiser``:
    a PlannerConfig.method, model.config.PLANNER_METHODS; None for No Optimization, the random-torque
    baseline that needs no model), and its colour in every figure (a matplotlib colour)."""

    label: str
    initialiser: Optional[str]
    color: str

    def planner_config(self, planner):
        """``planner`` (the configured PlannerConfig) with this method's initialiser; the rest unchanged."""
        return dataclasses.replace(planner, method=self.initialiser)


METHODS: dict[str, EvalMethod] = {
    "random": EvalMethod("Random", "random", "tab:blue"),
    "constant": EvalMethod("Constant", "constant", "tab:orange"),
    "shift": EvalMethod("Shift", "shift", "tab:green"),
    "mixed": EvalMethod("Mixed", "mixed", "tab:red"),
    NO_OPTIMIZATION: EvalMethod("No Optimization", None, "black"),
}


def method_colors() -> dict[str, str]:
    """label -> colour of every method, for draw_rates."""
    return {method.label: method.color for method in METHODS.values()}


def with_model_perception(base, models: Path, scene: str, horizons) -> object:
    """``base`` with the perception settings the scene's models were trained with, so that every method,
    No Optimization and the targets see frames as the models do (the daemon would be configured so).
    EvalError when the scene's models disagree about them."""
    from model.config import perception_differences
    from model.loading import read_metadata

    found = {h: read_metadata(model_path(models, scene, h)).perception for h in horizons}
    settings = set(found.values())
    if len(settings) > 1:
        first = next(iter(found.values()))
        differ = {name for p in found.values() for name in perception_differences(first, p)}
        differing = [f.name for f in dataclasses.fields(first) if f.name in differ]
        raise EvalError(f"the {scene} models were trained with different perception settings ("
                        + "; ".join(f"T={h}: " + ", ".join(f"{f} {getattr(p, f)}" for f in differing)
                                    for h, p in found.items())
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


def policy_for(base, scene: str, horizon: Optional[int], method: str, models: Path):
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
