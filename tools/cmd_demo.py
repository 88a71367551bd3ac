"""``dnctl demo --out DIR``: the whole job on the simulated robot, no hardware needed (``make demo``).

The demo is a list of steps (DEMO_STEPS), each a function (config, out_dir) -> list of summary lines that
writes its pictures into ``out_dir``; they run in order and the summary is printed at the end.
First version: every scene runs under random torque (within tau_max, 0.1 Nm per frame) and its contact
sheet is written, with one target image per scene rendered from a described pose. Later steps (record,
train, control, evaluate) are added by the issues that own them.
"""
from __future__ import annotations

import time
from pathlib import Path

# One target pose per scene for the demo pictures (keys: docs/simulation.md, set_pose).
DEMO_POSES = {
    "rod": "angle=2.4",
    "string": "arm=2.0,bend=1.5",
    "string_floor": "arm=0.8,settle=1",
    "cloth": "unfold=1",
}
PREVIEW_SECONDS = 8.0


def scene_previews(config, out_dir: Path) -> list[str]:
    """Each scene under random torque: DIR/sim_<scene>.png, plus DIR/target_<scene>.png (the camera frame
    of a described pose) and its 64x64 binary DIR/target_<scene>_binary.png."""
    import dataclasses

    import cv2
    import numpy as np
    from drivers.clock import LockstepClock
    from model.perception import Perception
    from sim_backend.preview import contact_sheet, object_contrast, run_preview
    from sim_backend.scenes import SCENE_BUILDERS, make_world
    from tools.cmd_sim import parse_pose
    from tqdm import tqdm

    lines = [f"{'scene':<13} {'actuators':<24} {'tau_max Nm':>10} {'frames':>6} {'lockstep f/s':>12} "
             f"{'joint range deg':>16} {'contrast':>8}  picture"]
    for scene in tqdm(SCENE_BUILDERS, desc="scenes", unit="scene"):
        sim = dataclasses.replace(config.sim, scene=scene, clock="lockstep")
        run = run_preview(sim, PREVIEW_SECONDS, keep=12, tau_max=config.motors.tau_max or None)
        path = out_dir / f"sim_{scene}.png"
        cv2.imwrite(str(path), contact_sheet(run))
        world = make_world(sim, LockstepClock())
        world.set_pose(**parse_pose(DEMO_POSES[scene], world.set_pose))
        frame = world.render()
        cv2.imwrite(str(out_dir / f"target_{scene}.png"), frame.color)
        perception = Perception(config.perception, use_depth=False)
        perception.set_background(world.render_empty())
        cv2.imwrite(str(out_dir / f"target_{scene}_binary.png"), perception.process(frame).binary * np.uint8(255))
        span = np.degrees(run.angles.max(axis=0) - run.angles.min(axis=0))
        lines.append(f"{scene:<13} {','.join(world.actuator_models):<24} "
                     f"{','.join(f'{t:.2f}' for t in run.tau_max):>10} {run.total_frames:>6} "
                     f"{run.fps_wall:>12.0f} {','.join(f'{s:.0f}' for s in span):>16} "
                     f"{object_contrast(run):>8.0f}  {path}")
    return lines


# (title, step): run in this order by `dnctl demo`.
DEMO_STEPS = (
    ("the simulated scenes under random torque", scene_previews),
)


def demo(args) -> int:
    from tools.cli import load_config_from
    config = load_config_from(args)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    report = []
    for title, step in DEMO_STEPS:
        print(f"demo: {title}", flush=True)
        report.append(f"== {title}")
        report.extend(step(config, out_dir))
    print("\n".join(report))
    print(f"demo: done in {time.monotonic() - started:.0f} s; pictures in {out_dir}/")
    return 0


def register(subparsers, common) -> None:
    p = subparsers.add_parser("demo", parents=[common], help="run the demo on the simulated robot, write pictures")
    p.add_argument("--out", default="demo-out", metavar="DIR", help="where the pictures go (default demo-out)")
    p.set_defaults(run=demo)
