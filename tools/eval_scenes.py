"""The evaluation's scenes: each one's two targets (the paper's A1/A2, B1/B2, ...), the simulated
configuration an episode runs in, and the target images, rendered as live frames are perceived."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from drivers.errors import DnctlError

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


def scene_config(base, scene: str, seed: int):
    """``base`` with the sim scene, lockstep time and world seed of an episode (devices simulated)."""
    return dataclasses.replace(
        base, sim=dataclasses.replace(base.sim, scene=scene, seed=seed, clock="lockstep"),
        camera=dataclasses.replace(base.camera, type="sim"), motors=dataclasses.replace(base.motors, type="sim"))


def render_target(config, target: EvalTarget) -> np.ndarray:
    """(S, S) uint8 {0, 1}: the target's pose rendered by the scene's camera through the perception
    pipeline of live frames (tools.cmd_sim.target_mask, the same image as `dnctl sim target`).
    config: the eval config (its sim scene and perception)."""
    from tools.cmd_sim import target_mask

    mask = np.array(target_mask(config, target.pose), np.uint8)
    if not mask.any():
        raise EvalError(f"target {target.name} of {config.sim.scene} renders empty: check its pose {target.pose}")
    return mask
