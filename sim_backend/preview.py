"""Run a scene under random torque and lay its camera frames out as a labelled contact sheet."""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from drivers.clock import LockstepClock
from drivers.excitation import RandomTorque
from sim_backend.config import SimConfig
from sim_backend.scenes import make_world
from sim_backend.world import SimWorld

FPS = 30
TILE = 240  # side of one tile of the sheet, pixels


@dataclass(frozen=True)
class PreviewRun:
    """frames: (K, H, W, 3) uint8 BGR at ``times`` (K,) s; depth: (K, H, W) float32 m or None;
    masks: (K, H, W) bool ground truth; torque: (K, M) Nm applied up to each frame; angles: (K, M) rad.
    tau_max, dtau_max: (M,) Nm and Nm per frame, the excitation's limits. seed: the world's.
    roi: (x, y, w, h). fps_wall: frames per wall-clock second achieved (physics + rendering of every frame).
    """

    scene: str
    seed: int
    tau_max: np.ndarray
    dtau_max: np.ndarray
    frames: np.ndarray
    depth: Optional[np.ndarray]
    masks: np.ndarray
    times: np.ndarray
    torque: np.ndarray
    angles: np.ndarray
    roi: tuple[int, int, int, int]
    fps_wall: float
    total_frames: int


def run_preview(sim: SimConfig, seconds: float, excitation: RandomTorque, keep: int = 12,
                world: Optional[SimWorld] = None) -> PreviewRun:
    """Lockstep run of ``sim.scene`` for ``seconds`` at 30 frames/s under the random torque ``excitation``
    (one per actuator; the caller makes it: `dnctl sim preview` takes RECORD's, see
    tools.cmd_sim.preview_run); keeps ``keep`` frames spread evenly (the first is the initial state)."""
    if seconds <= 0:
        raise ValueError(f"seconds: must be > 0, got {seconds}")
    clock = LockstepClock()
    world = world or make_world(sim, clock)
    if excitation.num_actuators != world.num_actuators:
        raise ValueError(f"excitation: {excitation.num_actuators} actuator(s), the scene has {world.num_actuators}")
    excitation.reset()  # from 0 Nm and the start of its seeded sequence
    world.set_torque_enabled(True)
    total = max(1, int(round(seconds * FPS)))
    kept = set(np.linspace(0, total - 1, min(keep, total)).round().astype(int).tolist())
    frames, depths, masks, times, torques, angles = [], [], [], [], [], []
    torque = np.zeros(world.num_actuators)
    world.renderer()  # the background bank, outside the timing
    started = time.perf_counter()
    for k in range(total):
        t = world.time + (1.0 / FPS if k else 0.0)
        world.advance_to(t)
        frame = world.render()
        if k in kept:
            frames.append(frame.color)
            depths.append(frame.depth)
            masks.append(world.true_mask())
            times.append(k / FPS)
            torques.append(torque.copy())
            angles.append(world.joint_angles)
        torque = world.apply_torque(excitation.next())
    fps = total / max(time.perf_counter() - started, 1e-9)
    world.set_torque_enabled(False)
    return PreviewRun(scene=sim.scene, seed=sim.seed, tau_max=excitation.tau_max.copy(),
                      dtau_max=excitation.dtau_max.copy(), frames=np.stack(frames),
                      depth=np.stack(depths) if world.uses_depth else None, masks=np.stack(masks),
                      times=np.array(times), torque=np.stack(torques), angles=np.stack(angles), roi=world.roi(),
                      fps_wall=fps, total_frames=total)


def _label(tile: np.ndarray, lines: list[str]) -> None:
    for row, text in enumerate(lines):
        y = 16 + 16 * row
        cv2.putText(tile, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(tile, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)


def depth_tile(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """(H, W) metres -> BGR colour map (near = warm, far = dark blue) of the same size."""
    scaled = np.clip((far - depth) / max(far - near, 1e-6), 0.0, 1.0)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)


def contact_sheet(run: PreviewRun, columns: int = 4) -> np.ndarray:
    """(H, W, 3) uint8: each kept frame's ROI (scaled to TILE pixels) with time, torque and joint angles;
    for depth scenes a row of depth maps under each row of frames; a title bar on top."""
    x, y, w, h = run.roi
    tiles, depth_tiles = [], []
    if run.depth is not None:
        roi_depth = run.depth[:, y:y + h, x:x + w]
        near, far = float(roi_depth.min()), float(roi_depth.max())
    for k in range(len(run.frames)):
        tile = cv2.resize(np.ascontiguousarray(run.frames[k, y:y + h, x:x + w]), (TILE, TILE),
                          interpolation=cv2.INTER_AREA)
        torque = " ".join(f"{t:+.2f}" for t in run.torque[k])
        angle = " ".join(f"{np.degrees(a):+.0f}" for a in run.angles[k])
        _label(tile, [f"t={run.times[k]:.2f} s", f"tau {torque} Nm", f"q {angle} deg"])
        tiles.append(tile)
        if run.depth is not None:
            dtile = cv2.resize(depth_tile(run.depth[k, y:y + h, x:x + w], near, far), (TILE, TILE),
                               interpolation=cv2.INTER_NEAREST)
            _label(dtile, [f"depth t={run.times[k]:.2f} s", f"{near:.3f}..{far:.3f} m"])
            depth_tiles.append(dtile)
    blank = np.zeros((TILE, TILE, 3), np.uint8)
    rows = []
    for start in range(0, len(tiles), columns):
        chunk = tiles[start:start + columns]
        rows.append(np.concatenate(chunk + [blank] * (columns - len(chunk)), axis=1))
        if depth_tiles:
            chunk = depth_tiles[start:start + columns]
            rows.append(np.concatenate(chunk + [blank] * (columns - len(chunk)), axis=1))
    sheet = np.concatenate(rows, axis=0)
    title = np.full((28, sheet.shape[1], 3), 60, np.uint8)
    limits = " ".join(f"{t:.2f}" for t in run.tau_max)
    steps = " ".join(f"{d:g}" for d in dict.fromkeys(run.dtau_max.tolist()))  # one value when all agree
    cv2.putText(title, f"{run.scene}  seed {run.seed}  random torque within +-{limits} Nm, {steps} Nm/frame  "
                f"(ROI {w}x{h} of the camera frame)", (8, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([title, sheet], axis=0)


def object_contrast(run: PreviewRun) -> float:
    """Grey-level margin between the object and the background inside the ROI: the 10th percentile of
    the object's pixels minus the 99th percentile of the background's, over the kept frames."""
    x, y, w, h = run.roi
    grey = np.stack([cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_BGR2GRAY) for f in run.frames])
    grey = grey[:, y:y + h, x:x + w].astype(np.float64)
    masks = run.masks[:, y:y + h, x:x + w]
    inner = np.stack([cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0 for m in masks])
    outer = np.stack([cv2.dilate(m.astype(np.uint8), np.ones((9, 9), np.uint8)) == 0 for m in masks])
    return float(np.percentile(grey[inner], 10) - np.percentile(grey[outer], 99))
