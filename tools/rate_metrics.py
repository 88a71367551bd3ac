"""Rate(th), the paper's measure of how well a target image is realised (its Figs. 8 and 11), and how two
Rate curves compare, and one panel of Rate curves: `dnctl eval`, `dnctl rate-report` and `dnctl experiment`
use it.

Rate(th) is the share of frames whose chamfer distance to the target is below th; th10 is the chamfer below
which No Optimization (random torque) spends 10% of its frames.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Optional

import numpy as np

from drivers.errors import DnctlError

# A Rate curve "lies above" No Optimization's when it is nowhere lower by more than this (1% of the frames:
# at thresholds near 0 a random swing through the target can give No Optimization a handful of frames).
ABOVE_TOLERANCE = 0.01


class RecordingMismatch(DnctlError):
    """A baseline recording that cannot be compared with the runs (another image size, no frames)."""


def within_tolerance(shortfall: float) -> bool:
    """Whether a curve whose largest shortfall below No Optimization's is ``shortfall`` lies above it
    (ABOVE_TOLERANCE; a count of exactly 1% is within it)."""
    return shortfall <= ABOVE_TOLERANCE + 1e-9


def rate(chamfers: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Rate(th) for each threshold: the fraction of frames whose chamfer is below th (the paper's)."""
    ordered = np.sort(np.asarray(chamfers, np.float64))
    return np.searchsorted(ordered, thresholds, side="left") / max(len(ordered), 1)


def largest_shortfall(chamfers: np.ndarray, no_optimization: np.ndarray) -> tuple[float, float]:
    """(shortfall, at_px): the most by which No Optimization's Rate curve lies above this setting's, over
    every threshold, and the threshold where (0.0 at 0 px where it is nowhere above).

    Exact, not on a plotting grid: both curves are step functions that change only just above a frame's
    chamfer, so their difference takes every value it has at 0 and just above each frame's chamfer. (A
    200-point grid once missed a dip of 0.021 at 11 px between two of its points.)"""
    frames = np.asarray(chamfers, np.float64)
    reference = np.asarray(no_optimization, np.float64)
    points = np.concatenate([[0.0], np.nextafter(np.unique(np.concatenate([frames, reference])), np.inf)])
    gap = rate(reference, points) - rate(frames, points)
    at = int(np.argmax(gap))  # gap[0] is 0 (no frame below 0 px), so the maximum is >= 0
    return float(gap[at]), float(points[at])


def th10(no_optimization: np.ndarray) -> float:
    """The chamfer below which No Optimization spends 10% of its frames."""
    return float(np.percentile(np.asarray(no_optimization, np.float64), 10))


@dataclass(frozen=True)
class RateFigures:
    """Frames of one setting (a run, or a setting's episodes pooled) against No Optimization's. frames: how
    many; rate_th10: share of them below th10; chamfer_median, px; largest_shortfall: the most by which No
    Optimization's Rate curve lies above theirs, at shortfall_at_px (0 where nowhere above)."""

    frames: int
    rate_th10: float
    chamfer_median: float
    largest_shortfall: float
    shortfall_at_px: float


def rate_figures(chamfers: np.ndarray, no_optimization: np.ndarray, threshold: float) -> RateFigures:
    """RateFigures of the frames' ``chamfers`` against ``no_optimization``'s; ``threshold``: its th10()."""
    chamfers = np.asarray(chamfers, np.float64)
    shortfall, at = largest_shortfall(chamfers, no_optimization)
    return RateFigures(frames=int(chamfers.size), rate_th10=float(rate(chamfers, np.array([threshold]))[0]),
                       chamfer_median=float(np.median(chamfers)), largest_shortfall=shortfall, shortfall_at_px=at)


def rate_grid(chamfer_sets, points: int = 400) -> np.ndarray:
    """Thresholds from 0 to just past the largest chamfer of any of ``chamfer_sets`` (the summaries' area
    between two curves is taken over it)."""
    top = max(float(np.max(chamfers)) for chamfers in chamfer_sets)
    return np.linspace(0.0, top * 1.02 + 1e-9, points)


# The smallest threshold the figures show, px: the x axis is logarithmic (Rate curves rise from a few px
# for a controlled setting to thousands for random torque), and a frame below it is drawn at it.
SHOWN_FROM_PX = 1.0


def rate_steps(chamfers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(thresholds, Rate) to draw with ``step(..., where="post")``: the exact curve, which rises by 1/N just
    above each frame's chamfer (no plotting grid to miss a dip between its points)."""
    ordered = np.maximum(np.sort(np.asarray(chamfers, np.float64)), SHOWN_FROM_PX)
    return np.concatenate([[SHOWN_FROM_PX], ordered]), np.arange(ordered.size + 1) / max(ordered.size, 1)


def draw_rates(axis, curves: dict, reference: np.ndarray, threshold: float, title: str,
               reference_label: str = "No Optimization", colors: Optional[dict] = None) -> None:
    """One panel as in the paper's figures, drawn exactly: ``curves`` (label -> the frames' chamfers, px),
    No Optimization's ``reference`` chamfers dashed black, th10 dotted; the legend gives each curve's
    Rate(th10). ``colors``: label -> a matplotlib colour, so that a method has its colour in every figure
    (the colour cycle where a label has none)."""
    colors = colors or {}
    right = 1.1 * max([float(np.max(reference))] + [float(np.max(c)) for c in curves.values()])

    def step(chamfers, label, *style, **options):  # the exact curve, on to the right edge; Rate(th10) labelled
        x, y = rate_steps(chamfers)
        share = float(rate(chamfers, np.array([threshold]))[0])
        axis.step(np.append(x, right), np.append(y, 1.0), *style, where="post", label=f"{label} {share:.2f}",
                  **options)

    for label, chamfers in curves.items():
        step(chamfers, label, color=colors.get(label), lw=1.3)
    step(reference, reference_label, "k--", lw=1.1)
    axis.axvline(threshold, color="0.35", lw=1.1, ls=":", label=f"th10 = {threshold:.0f} px")
    axis.set_xscale("log")
    axis.set_xlim(SHOWN_FROM_PX, right)
    axis.set_title(title, fontsize=9)
    axis.set_xlabel("th_chamfer [px] (log)")
    axis.set_ylabel("Rate(th)")
    axis.set_ylim(0, 1.02)
    axis.grid(alpha=0.3, which="both")
    axis.legend(fontsize=7, loc="best", title="Rate(th10)", title_fontsize=7, framealpha=0.85)


def recording_chamfers(recordings, target: np.ndarray, source: Optional[str] = None,
                       perception=None) -> np.ndarray:
    """Every recorded frame's chamfer to ``target`` (the recordings pooled), with a progress bar.
    source, perception (a PerceptionConfig): the runs' (None: not known); a recording of another source or
    other settings of the binary image is refused: its images are not comparable."""
    from tqdm import tqdm

    from model.dataset import open_dataset
    from model.perception import chamfers_to

    datasets = [open_dataset(path, repair=False) for path in recordings]
    for path, dataset in zip(recordings, datasets):
        if dataset.binary.shape[1:] != target.shape:
            raise RecordingMismatch(f"{path}: its images are {dataset.binary.shape[1]} px, the runs' "
                                  f"{target.shape[0]} px: record with the daemon's perception settings")
        _check_same_setup(path, dataset.metadata, source, perception)
    chamfers = []
    with tqdm(total=len(datasets), desc="baseline recordings", unit="recording", file=sys.stderr) as bar:
        for dataset in datasets:
            chamfers.append(chamfers_to(target, dataset.binary))
            bar.update(1)
    chamfers = np.concatenate(chamfers)
    if not chamfers.size:
        raise RecordingMismatch("the baseline recordings hold no frame")
    return chamfers


def _check_same_setup(path, metadata, source: Optional[str], perception) -> None:
    from model.config import binary_image_differences

    if source and metadata.source and metadata.source != source:
        raise RecordingMismatch(f"{path}: recorded from {metadata.source}, the runs from {source}: the baseline "
                                "must be a recording of the runs' set-up")
    if perception is None or metadata.perception is None:
        return
    differ = binary_image_differences(metadata.perception, perception)  # the chamfer sees the binary images only
    if differ:
        named = ", ".join(f"{name} {getattr(metadata.perception, name)!r} (runs: {getattr(perception, name)!r})"
                          for name in differ)
        raise RecordingMismatch(f"{path}: recorded with other perception settings than the runs' daemon had: "
                                f"{named}; its binary images are not comparable to the runs'")
