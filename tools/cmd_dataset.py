"""``dnctl dataset info PATH [--json]`` and ``dnctl dataset preview PATH --out SHEET.png``: recordings offline."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from tools.argtypes import positive_int


def register(subparsers, common) -> None:
    dataset = subparsers.add_parser("dataset", help="inspect recordings (offline)")
    commands = dataset.add_subparsers(dest="dataset_command", metavar="SUBCOMMAND")
    commands.required = True
    info = commands.add_parser("info", parents=[common], help="frames, duration, gaps, drops, torque, integrity",
                               description="Open a recording (repairing a torn tail unless --no-repair) and "
                               "summarise it.")
    info.add_argument("path", metavar="PATH", help="recording directory")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.add_argument("--no-repair", action="store_true", help="read only; do not cut off a torn tail")
    info.set_defaults(run=run_info)
    preview = commands.add_parser("preview", parents=[common], help="a contact sheet of frames and torques",
                                  description="Write a PNG: evenly spaced frames (binary, grey, flow) and the "
                                  "torque and joint traces of the whole recording.")
    preview.add_argument("path", metavar="PATH", help="recording directory")
    preview.add_argument("--out", required=True, metavar="SHEET.png")
    preview.add_argument("--frames", type=positive_int, default=12, help="how many frames to show (default 12)")
    preview.set_defaults(run=run_preview)


BACKGROUNDS = {True: "captured (dnctl capture-background) before the recording",
               False: "none captured: the images were made against a uniform grey (perception.curtain_level)",
               None: "not said (an older recording)"}


def _format_info(info) -> str:
    def values(v):
        return ", ".join(f"{x:.4f}" for x in v)
    planned = f" of {info.frames_planned} planned" if info.frames_planned is not None else ""
    lines = [
        f"recording     {info.path}",
        f"source        {info.source or '?'}   M={info.num_actuators}  S={info.size}  depth={info.use_depth}",
        f"frames        {info.frames}{planned}   duration {info.duration_s:.2f} s   rate {info.rate_hz:.2f} Hz",
        f"gaps          {info.gaps} ({info.missing_frames} frames missing, {info.segments} segments)",
        f"dropped       {info.dropped} (not written: the writer's queue was full, or after a write error)",
        f"max |tau|     {values(info.max_abs_tau)} Nm",
        f"max |d tau|   {values(info.max_abs_dtau)} Nm/frame (within segments)",
        f"mean, std tau {values(info.mean_tau)} / {values(info.std_tau)} Nm",
        f"integrity     {info.describe_integrity()}",
        f"background    {BACKGROUNDS[info.background_captured]}",
    ]
    for damaged in info.non_finite:
        lines.append(f"not finite    {damaged.describe()} (`dnctl train` refuses the recording)")
    if info.summary is not None and info.summary.error:
        lines.append(f"writer error  {info.summary.error} (the recording ended there)")
    for problem in info.metadata_problems:
        lines.append(f"metadata      {problem} (left unset; `dnctl train` refuses the recording)")
    return "\n".join(lines)


def run_info(args: argparse.Namespace) -> int:
    from model.dataset import open_dataset
    info = open_dataset(args.path, repair=not args.no_repair).info()
    print(json.dumps(info.to_dict(), indent=1, allow_nan=False) if args.json else _format_info(info))
    return 0


def run_preview(args: argparse.Namespace) -> int:
    from model.plotting import headless_pyplot
    plt = headless_pyplot()
    import numpy as np

    from model.dataset import open_dataset
    from model.recording_format import DatasetError

    ds = open_dataset(args.path, repair=False)
    if len(ds) == 0:
        raise DatasetError(f"{args.path}: the recording has no frames")
    count = max(1, min(args.frames, len(ds)))
    rows = np.linspace(0, len(ds) - 1, count).round().astype(int)
    kinds = ["binary", "grey", "flow"] + (["depth"] if ds.depth is not None else [])
    figure = plt.figure(figsize=(1.3 * count, 1.4 * len(kinds) + 2.6), dpi=110)
    grid = figure.add_gridspec(len(kinds) + 1, count, height_ratios=[1] * len(kinds) + [1.9])
    for column, row in enumerate(rows):
        for line, kind in enumerate(kinds):
            axis = figure.add_subplot(grid[line, column])
            if kind == "flow":
                flow = np.asarray(ds.flow[row], np.float32)
                axis.imshow(np.hypot(flow[0], flow[1]), cmap="magma", vmin=0, vmax=max(0.05, float(
                    np.abs(ds.flow[rows]).max())))
            else:
                axis.imshow(np.asarray(getattr(ds, kind)[row], np.float32), cmap="gray",
                            vmin=0, vmax=1 if kind in ("binary", "depth") else 255)
            axis.set_xticks([])
            axis.set_yticks([])
            if column == 0:
                axis.set_ylabel(kind, fontsize=8)
            if line == 0:
                axis.set_title(f"#{int(ds.frame_index[row])}\n{ds.timestamp[row] - ds.timestamp[0]:.1f} s", fontsize=7)
    traces = figure.add_subplot(grid[len(kinds), :])
    t = np.asarray(ds.timestamp) - ds.timestamp[0]
    angles = traces.twinx()
    for m in range(ds.layout.num_actuators):
        traces.plot(t, ds.command[:, m], lw=0.6, label=f"applied torque {m}")
        angles.plot(t, ds.position[:, m], lw=0.8, ls="--", label=f"position {m}")
    for start, _ in ds.segments()[1:]:
        traces.axvline(t[start], color="red", lw=0.5)
    traces.set_xlabel("s")
    traces.set_ylabel("Nm", fontsize=8)
    angles.set_ylabel("rad", fontsize=8)
    traces.legend(fontsize=6, loc="upper left")
    angles.legend(fontsize=6, loc="upper right")
    info = ds.info()
    figure.suptitle(f"{Path(args.path).name}: {info.frames} frames, {info.duration_s:.1f} s, {info.gaps} gaps, "
                    f"{info.dropped} dropped, max|tau| {max(info.max_abs_tau):.3f} Nm", fontsize=9)
    out = Path(args.out)
    if not out.suffix:  # matplotlib would add .png itself: say the name it writes
        out = out.with_name(out.name + ".png")
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out)
    plt.close(figure)
    print(f"wrote {out}: {count} frames of {len(ds)}")
    return 0
