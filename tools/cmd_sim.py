"""``dnctl sim preview`` and ``dnctl sim target``: look at a simulated scene, render a target image.

preview: runs the scene in lockstep under RECORD's random torque (``[record]``: within record.tau_max, at
most record.dtau_max change per frame, on the current grid; seeded with record.seed, or sim.seed where that
is -1) and writes a contact sheet of camera frames (and depth where the scene uses it) with labels.
target: puts the scene in a described state (``--pose key=value,...``, keys per scene in
docs/simulation.md) and writes the target image: the 64x64 binary image that perception makes of the
rendered frame (what ``dnctl set-target`` uses as is), or with ``--camera`` the camera-size frame (which
set-target passes through perception itself). ``--frame FILE`` also writes the rendered camera frame.

``target_frame`` and ``target_mask`` are the one way dnctl renders a target of a described state (this
command, ``dnctl eval``'s targets, the demo's pictures).
"""
from __future__ import annotations

import inspect
import math
from pathlib import Path
from typing import Mapping

from drivers.errors import ConfigError, DnctlError
from tools.argtypes import png_path, positive_float, positive_int, seed


def target_frame(config, pose: Mapping[str, float]):
    """The CameraFrame of ``config.sim.scene`` (world seed ``config.sim.seed``) put in ``pose``
    (``SimWorld.set_pose`` keywords), as the sim camera delivers it: ``config.camera``'s resolution, depth
    where the camera has it. set_pose's errors (TypeError, ValueError) pass through."""
    from drivers.clock import LockstepClock
    from sim_backend.scenes import make_world
    world = make_world(config.sim, LockstepClock())
    world.set_pose(**pose)
    return world.render((config.camera.width, config.camera.height), world.uses_depth or config.camera.depth)


def frame_target_mask(config, frame):
    """(S, S) uint8 {0, 1}: the binary image ``config.perception`` makes of ``frame`` with no captured
    background (the uniform ``curtain_level`` grey). That is how live frames are processed in `dnctl eval`
    and in a sim daemon that has not run `dnctl capture-background` (daemon.assembly.build_loop sets no
    background), and how sim recordings were; docs/simulation.md, "Target images"."""
    from model.perception import Perception
    return Perception(config.perception).binarise_image(frame.color)


def target_mask(config, pose: Mapping[str, float]):
    """(S, S) uint8 {0, 1}: the target image of ``pose``, ``frame_target_mask`` of ``target_frame``."""
    return frame_target_mask(config, target_frame(config, pose))


def _config(args):
    from tools.cli import load_config_from
    overrides = list(args.overrides)
    if args.scene is not None:  # else the config's sim.scene (--set sim.scene=... included)
        overrides.append(f"sim.scene={args.scene}")
    if args.seed is not None:
        overrides.append(f"sim.seed={args.seed}")
    args.overrides = overrides
    return load_config_from(args)


def _write_png(path: str, image) -> None:
    """``path``: a png_path (--out, --frame)."""
    import cv2
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(target), image):
        raise DnctlError(f"could not write {path}")


def preview_run(config, seconds: float, keep: int = 12):
    """sim_backend.preview.run_preview of ``config.sim.scene`` under the excitation `dnctl record` would
    send the sim's motors (daemon.recorder.make_random_torque of ``config``, for the tau_max the sim motor
    bus has), seeded with ``record.seed``, or ``sim.seed`` where that is -1 so that a preview repeats."""
    import dataclasses

    from daemon.recorder import make_random_torque
    from drivers.clock import LockstepClock
    from drivers.dynamixel.units import torque_model_for
    from sim_backend.preview import run_preview
    from sim_backend.scenes import make_world
    world = make_world(config.sim, LockstepClock())
    if config.record.seed < 0:
        config = dataclasses.replace(config, record=dataclasses.replace(config.record, seed=config.sim.seed))
    motors_tau_max = torque_model_for(config.motors, world.actuator_models).tau_max
    excitation = make_random_torque(config, motors_tau_max, world.actuator_models)
    return run_preview(config.sim, seconds, excitation, keep=keep, world=world)


def preview(args) -> int:
    from sim_backend.preview import contact_sheet, object_contrast
    config = _config(args)
    run = preview_run(config, args.seconds, keep=args.frames)
    _write_png(args.out, contact_sheet(run))
    print(f"{run.scene}: {run.total_frames} frames ({args.seconds:g} s at 30 fps) in lockstep at "
          f"{run.fps_wall:.0f} frames/s; object/background margin {object_contrast(run):.0f} grey levels; "
          f"wrote {args.out}")
    return 0


# What a described pose may ask for: angles within a turn and a half either way, speeds a motor reaches
# (the XM430's no-load speed is about 5 rad/s), and settling up to a minute of simulated time.
POSE_LIMITS = {"angle": (-3 * math.pi, 3 * math.pi), "arm": (-3 * math.pi, 3 * math.pi),
               "tilt": (-math.pi, math.pi), "bend": (-2 * math.pi, 2 * math.pi), "velocity": (-20.0, 20.0),
               "settle": (0.0, 60.0), "unfold": (0.0, 1.0)}


def parse_pose(text: str, set_pose) -> dict[str, float]:
    """``"angle=1.2,velocity=0"`` -> {"angle": 1.2, "velocity": 0.0}, checked against set_pose's keys, each
    given once and within POSE_LIMITS."""
    known = [name for name in inspect.signature(set_pose).parameters]
    pose: dict[str, float] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in known:
            raise ConfigError("--pose", f"{item!r}: expected key=value with key one of {', '.join(known)}")
        if key in pose:
            raise ConfigError("--pose", f"{key} given twice")
        try:
            pose[key] = float(value)
        except ValueError:
            raise ConfigError("--pose", f"{key}: {value.strip()!r} is not a number") from None
        low, high = POSE_LIMITS.get(key, (-math.inf, math.inf))
        if not (math.isfinite(pose[key]) and low <= pose[key] <= high):
            raise ConfigError("--pose", f"{key}: {value.strip()!r} is not a finite number in {low:g}..{high:g}")
    return pose


def target(args) -> int:
    import numpy as np
    from drivers.clock import LockstepClock
    from sim_backend.scenes import make_world
    config = _config(args)
    scene = config.sim.scene
    pose = parse_pose(args.pose, make_world(config.sim, LockstepClock()).set_pose)  # its keys (a cheap world)
    try:
        frame = target_frame(config, pose)
    except ValueError as error:
        if isinstance(error, DnctlError):
            raise
        raise ConfigError("--pose", str(error)) from None
    if args.frame:
        _write_png(args.frame, frame.color)
    if args.camera:
        _write_png(args.out, frame.color)
        print(f"{scene}: wrote the {frame.color.shape[1]}x{frame.color.shape[0]} camera frame {args.out}")
        return 0
    binary = frame_target_mask(config, frame)
    _write_png(args.out, (binary * np.uint8(255)))
    size = binary.shape[0]
    print(f"{scene}: wrote the {size}x{size} binary target {args.out} ({int(binary.sum())} object pixels)")
    return 0


def register(subparsers, common) -> None:
    sim = subparsers.add_parser("sim", help="the simulated robot").add_subparsers(dest="sim_command",
                                                                                 metavar="ACTION")
    sim.required = True
    from sim_backend.config import SCENES

    def scene_options(parser):
        parser.add_argument("--scene", default=None, choices=SCENES,
                            help="which simulated world (default: sim.scene of the config)")
        parser.add_argument("--seed", type=seed, default=None, help="world seed (default: sim.seed)")
        parser.add_argument("--out", required=True, metavar="FILE.png", type=png_path, help="the picture to write")

    p = sim.add_parser("preview", parents=[common], help="run a scene under random torque, write a contact sheet")
    scene_options(p)
    p.add_argument("--seconds", type=positive_float, default=6.0, help="simulated seconds (default 6)")
    p.add_argument("--frames", type=positive_int, default=12, help="frames on the sheet (default 12)")
    p.set_defaults(run=preview)

    p = sim.add_parser("target", parents=[common], help="render a target image of a described state")
    scene_options(p)
    p.add_argument("--pose", default="", metavar="KEY=VALUE,...",
                   help="the state, e.g. angle=2.0 (rod), arm=1.0,bend=2 (string), unfold=1 (cloth)")
    p.add_argument("--camera", action="store_true", help="write the camera-size frame instead of the binary")
    p.add_argument("--frame", metavar="FILE.png", type=png_path, help="also write the rendered camera frame")
    p.set_defaults(run=target)
