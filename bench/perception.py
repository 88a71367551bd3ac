"""Perception + optical flow per frame, and the accuracy that chose the flow method.

Frames: the sim rod driven by the RECORD policy (RandomTorque 0.2 Nm, 0.1 Nm/frame) in lockstep, rendered
once before timing. Ground truth: the rod is rigid and turns about its motor axis, so every object pixel of
frame k moves by the rotation of the measured angle change between k and k+1; the end-point error (EPE) is
taken over the true object pixels of frame k at 64x64 (px per frame). Reference in the same run: the
pipeline without flow (steps 1-7 only). Target: perception + flow <= 2 ms per frame.
"""
from __future__ import annotations

import time

import numpy as np

from drivers.excitation import RandomTorque
from drivers.clock import LockstepClock
from model.config import FLOW_METHOD_NAMES, PerceptionConfig
from model.perception import Perception
from sim_backend.config import SimConfig
from sim_backend.scenes import make_world

TARGET_MS = 2.0


def rod_sequence(frames: int, seed: int = 0):
    """(frames list of CameraFrame, angles (N,) rad of the rod body, world) under random torque."""
    clock = LockstepClock()
    world = make_world(SimConfig(scene="rod", clock="lockstep", seed=seed), clock)
    world.set_torque_enabled(True)
    policy = RandomTorque(world.tau_max, 0.1, seed=seed)
    rendered, angles = [], []
    for _ in range(frames):
        world.apply_torque(policy.next())
        clock.advance(1 / 30)
        world.advance_to(clock.now())
        rendered.append(world.render())
        angles.append(world.rod.angle)
    return rendered, np.array(angles), world


def true_flows(world, angles: np.ndarray, config: PerceptionConfig) -> list:
    """(2, S, S) px/frame flow of a rigid rotation about the axis, for each consecutive pair."""
    s = config.size
    renderer = world.renderer()
    x0, y0, w, _ = config.roi
    k = w / s
    cols, rows = np.meshgrid(np.arange(s), np.arange(s))
    # 64x64 pixel centres -> camera pixels -> world metres (y up)
    px = x0 + (cols + 0.5) * k
    py = y0 + (rows + 0.5) * k
    wx, wy = renderer.to_world(px, py)
    flows = []
    for a in range(len(angles) - 1):
        d = angles[a + 1] - angles[a]
        c, si = np.cos(d), np.sin(d)
        nx, ny = c * wx - si * wy, si * wx + c * wy  # the axis is at the world origin
        flows.append(np.stack([(nx - wx) * renderer.scale / k, -(ny - wy) * renderer.scale / k]))
    return flows


def truth_masks(world_frames_masks, config):
    import cv2
    x, y, w, h = config.roi
    out = []
    for mask in world_frames_masks:
        coverage = cv2.resize(mask[y:y + h, x:x + w].astype(np.float32), (config.size, config.size),
                              interpolation=cv2.INTER_AREA)
        out.append(coverage >= 0.5)
    return out


def run(quick: bool) -> None:
    n = 60 if quick else 600
    frames, angles, world = rod_sequence(n + 1)
    # ground-truth masks need the poses again: replay the angles
    masks = []
    for angle in angles:
        world.rod.angle = angle
        masks.append(world.true_mask())
    base = PerceptionConfig()
    truths = truth_masks(masks, base)
    flows = true_flows(world, angles, base)
    speed = np.array([np.abs(f[0][t]).mean() + np.abs(f[1][t]).mean() for f, t in zip(flows, truths)])
    print(f"{n} frames of the sim rod under RandomTorque(0.2 Nm, 0.1 Nm/frame); true object motion "
          f"mean {speed.mean():.2f}, p99 {np.percentile(speed, 99):.2f} px/frame at 64x64")

    def timed(fn, repeats=3) -> float:
        best = float("inf")
        for _ in range(repeats):
            started = time.perf_counter()
            fn()
            best = min(best, (time.perf_counter() - started) / n * 1e3)
        return best

    reference = Perception(base)
    ref_ms = timed(lambda: [reference.binarise_image(f.color) for f in frames[1:]])
    print(f"reference, steps 1-7 without flow: {ref_ms:.3f} ms/frame")
    print(f"{'method':<14} {'ms/frame':>9} {'x ref':>6} {'EPE px':>7} {'rel. EPE':>8} {'sign ok':>7}  target <= "
          f"{TARGET_MS} ms")
    for method in FLOW_METHOD_NAMES:
        config = PerceptionConfig(flow_method=method)

        def pipeline():
            perception = Perception(config)
            return [perception.process(f) for f in frames]

        ms = timed(lambda: pipeline()[1:]) * (n + 1) / n
        percepts = pipeline()
        errors, magnitudes, signs = [], [], []
        for a in range(n):
            truth, flow = truths[a], flows[a]
            measured = np.asarray(percepts[a + 1].flow) * config.flow_scale
            err = np.hypot(measured[0] - flow[0], measured[1] - flow[1])[truth]
            errors.append(err.mean())
            magnitudes.append(np.hypot(flow[0], flow[1])[truth].mean())
            moving = truth & (np.abs(flow[0]) > 0.5)
            if moving.any():
                signs.append(np.mean(np.sign(measured[0][moving]) == np.sign(flow[0][moving])))
        epe = float(np.mean(errors))
        print(f"{method:<14} {ms:9.3f} {ms / ref_ms:6.2f} {epe:7.3f} {epe / np.mean(magnitudes):8.2f} "
              f"{np.mean(signs):7.1%}  {'ok' if ms <= TARGET_MS else 'OVER'}")
