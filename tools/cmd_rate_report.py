"""``dnctl rate-report RUN... --baseline RECORDING --out DIR``: the paper's Rate(th) comparison for control
runs on any set-up, hardware included (docs/data.md).

No Optimization is random torque exactly as in recording, so a recording of the same set-up (same camera
placement, perception settings and object) is its baseline: every recorded frame's chamfer distance to
the runs' target. The paper ran No Optimization as 10 s episodes from rest; a recording is one long
random-torque run, so its frames also include the swings that build up over minutes. RUN: a directory
written by `dnctl control-report`; every run must have the same target (the `target` images in its
images.npz). Writes DIR/rate.png (a curve per run and the baseline's, th10 dotted) and DIR/rate.json.
"""
from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.errors import DnctlError

SHORT_BASELINE_FRAMES = 1800  # a minute at 30 Hz; the paper's No Optimization recording has 10,800

if TYPE_CHECKING:  # numpy is imported where it is used: `dnctl --help` stays quick
    import numpy as np

    from tools.rate_metrics import RateFigures


class RateReportError(DnctlError):
    """A run or recording that cannot be compared: missing files, another target, another image size."""


@dataclass(frozen=True)
class RunRate:
    """One run (``name``: its directory's) against the baseline, the recording as No Optimization."""

    name: str
    figures: RateFigures

    def to_json(self) -> dict:
        """rate.json's entry: the name, then the figures (docs/data.md)."""
        return {"name": self.name, **asdict(self.figures)}


def register(subparsers, common) -> None:
    help_text = ("Rate(th) curves of control runs (dnctl control-report directories) against a recording of "
                 "random torque, the paper's No Optimization")
    parser = subparsers.add_parser("rate-report", parents=[common], help=help_text)
    parser.add_argument("runs", nargs="+", metavar="RUN", help="dnctl control-report output directories")
    parser.add_argument("--baseline", action="append", required=True, metavar="RECORDING",
                        help="a recording of the same set-up (repeatable: their frames are pooled)")
    parser.add_argument("--out", required=True, metavar="DIR", help="where rate.png and rate.json go")
    parser.set_defaults(run=rate_report)


def rate_figure(path: Path, named: dict, baseline: np.ndarray, threshold: float) -> None:
    """named: run name -> chamfers. Rate(th) per run and the baseline's (dashed), th10 dotted."""
    from model.plotting import headless_pyplot
    plt = headless_pyplot()

    from tools.rate_metrics import draw_rates
    figure, axis = plt.subplots(figsize=(6.4, 4.4), layout="constrained")
    draw_rates(axis, named, baseline, threshold,
               f"Rate(th) toward the runs' target (No Optimization: {baseline.size} recorded frames)",
               "No Optimization (the recording)")
    figure.savefig(path, dpi=110)
    plt.close(figure)


def compare(named: dict, baseline: np.ndarray) -> tuple[float, list[RunRate]]:
    """(th10, a RunRate per run): th10 is the chamfer below which the baseline spends 10% of its frames."""
    from tools.rate_metrics import rate_figures, th10
    threshold = th10(baseline)
    return threshold, [RunRate(name, rate_figures(chamfers, baseline, threshold)) for name, chamfers in named.items()]


def _one_setup(origins: dict) -> tuple:
    """The runs' common (source, PerceptionConfig), None where no run says; RateReportError where two differ
    in the source or in the settings of the binary image (a baseline can be of one set-up only)."""
    from model.config import binary_image_differences, perception_from_table

    source = perception = None
    for run, (run_source, run_table) in origins.items():
        run_perception = None if run_table is None else perception_from_table(run_table)
        other_source = bool(run_source and source and run_source != source)
        other_perception = None not in (run_perception, perception) and bool(
            binary_image_differences(run_perception, perception))
        if other_source or other_perception:
            raise RateReportError(f"{run}: run on another set-up (source or perception settings) than the runs "
                                  "before it; report each set-up's runs apart")
        source, perception = source or run_source, perception if perception is not None else run_perception
    return source, perception


def rate_report(args) -> int:
    import numpy as np

    from tools.control_run import run_chamfers, run_origin
    from tools.rate_metrics import recording_chamfers, within_tolerance

    named, target, origins = {}, None, {}
    for run in args.runs:
        run_dir = Path(run)
        name = run_dir.resolve().name
        if name in named:
            raise RateReportError(f"two runs are named {name!r}: give them directories of other names")
        named[name], run_target = run_chamfers(run_dir)
        if target is not None and not np.array_equal(target, run_target):
            raise RateReportError(f"{run}: another target than {args.runs[0]}'s; report each target's runs apart")
        target = run_target
        origins[run] = run_origin(run_dir)
    source, perception = _one_setup(origins)
    baseline = recording_chamfers(args.baseline, target, source, perception)
    if baseline.size < SHORT_BASELINE_FRAMES:
        print(f"note: the baseline holds {baseline.size} frames: th10 from so few random-torque frames is "
              f"noisy; the recording the model was trained on (minutes of frames) is the paper's baseline",
              file=sys.stderr)
    threshold, rates = compare(named, baseline)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rate_figure(out / "rate.png", named, baseline, threshold)
    document = {"th10": threshold, "baseline": [str(Path(p).absolute()) for p in args.baseline],
                "baseline_frames": int(baseline.size), "runs": [r.to_json() for r in rates]}
    (out / "rate.json").write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    print(f"th10 {threshold:.0f} px (No Optimization: {baseline.size} recorded frames)", file=sys.stderr)
    for name, r in ((run.name, run.figures) for run in rates):
        side = ("above No Optimization's everywhere" if within_tolerance(r.largest_shortfall) else
                f"{r.largest_shortfall:.3f} below No Optimization's at {r.shortfall_at_px:.0f} px")
        print(f"{name}: Rate(th10) {r.rate_th10:.2f} over {r.frames} frames, median chamfer "
              f"{r.chamfer_median:.0f} px; its curve is {side}", file=sys.stderr)
    print(out / "rate.png")
    return 0
