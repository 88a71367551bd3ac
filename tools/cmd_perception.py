"""``dnctl perception debug IMAGE --out STRIP.png``: every stage of the image pipeline side by side."""
from __future__ import annotations

import argparse
from pathlib import Path

from tools.argtypes import png_path

PANEL = 192  # height of each panel in the strip, pixels


def register(subparsers, common) -> None:
    perception = subparsers.add_parser("perception", help="the image pipeline (offline)")
    commands = perception.add_subparsers(dest="perception_command", metavar="SUBCOMMAND")
    commands.required = True
    debug = commands.add_parser("debug", parents=[common], help="write every pipeline stage of IMAGE as one strip",
                                description="Run the seven-step pipeline ([perception] of the config) on a "
                                "camera-size PNG and write all stages side by side.")
    debug.add_argument("image", metavar="IMAGE", help="camera frame, PNG (e.g. from `dnctl camera snapshot`)")
    debug.add_argument("--out", required=True, metavar="STRIP.png", type=png_path, help="where to write the strip")
    debug.add_argument("--background", metavar="BG.png", help="captured background frame to subtract")
    debug.add_argument("--previous", metavar="PREV.png", help="the frame before IMAGE: adds the optical flow")
    debug.set_defaults(run=run_debug)


def _read_png(path: str):
    """A PNG file as BGR, decoded and refused exactly as `dnctl set-target` decodes and refuses it."""
    from model.perception import PerceptionError, as_bgr, decode_png
    try:
        data = Path(path).read_bytes()
    except OSError as error:
        raise PerceptionError(f"{path}: {error.strerror or error}") from None
    return as_bgr(decode_png(data, path))


def _panel(name: str, image):
    import cv2
    import numpy as np
    if image.ndim == 2:
        image = cv2.cvtColor(image.astype(np.uint8), cv2.COLOR_GRAY2BGR)
    scale = PANEL / image.shape[0]
    interpolation = cv2.INTER_NEAREST if scale > 1 else cv2.INTER_AREA
    panel = cv2.resize(image, (max(1, round(image.shape[1] * scale)), PANEL), interpolation=interpolation)
    label = np.zeros((22, panel.shape[1], 3), np.uint8)
    cv2.putText(label, name, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.vstack([label, panel])


def _flow_image(flow):
    """(2, S, S) normalised flow -> BGR: hue = direction, value = magnitude relative to the largest."""
    import cv2
    import numpy as np
    magnitude, angle = cv2.cartToPolar(flow[0].astype(np.float32), flow[1].astype(np.float32))
    hsv = np.zeros(flow.shape[1:] + (3,), np.uint8)
    hsv[..., 0] = (angle * 90 / np.pi).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(magnitude * (255 / max(float(magnitude.max()), 1e-6)), 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def run_debug(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from drivers.types import CameraFrame
    from model.perception import Perception, PerceptionError
    from tools.cli import load_config_from

    config = load_config_from(args)
    perception = Perception(config.perception)
    image = _read_png(args.image)
    if args.background:
        perception.set_background(_read_png(args.background))
    stages = perception.stages(image)
    if args.previous:
        perception.process(CameraFrame(_read_png(args.previous), None, 0, 0.0))
        percept = perception.process(CameraFrame(image, None, 1, 1 / 30))
        peak = float(np.abs(percept.flow).max()) * config.perception.flow_scale
        stages.append((f"flow (max {peak:.1f} px/f)", _flow_image(percept.flow)))
    panels = [_panel(name, stage) for name, stage in stages]
    gap = np.full((panels[0].shape[0], 6, 3), 60, np.uint8)
    strip = np.hstack([part for panel in panels for part in (panel, gap)][:-1])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), strip):
        raise PerceptionError(f"{out}: could not write the strip")
    binary = stages[7][1] > 0
    print(f"wrote {out} ({strip.shape[1]}x{strip.shape[0]}): {len(stages)} stages; object pixels "
          f"{int(binary.sum())} of {binary.size}; background: "
          f"{'captured' if perception.has_background else f'uniform curtain {config.perception.curtain_level}'}")
    return 0
