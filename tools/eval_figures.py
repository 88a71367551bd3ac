"""The evaluation's figures: Rate(th) curves per scene (the paper's Figs. 8 and 11), an episode over time,
and the target images."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np

from model.plotting import headless_pyplot
from tools.eval_methods import METHODS, NO_OPTIMIZATION, method_colors
from tools.rate_metrics import draw_rates


class RatePanels(NamedTuple):
    """One target's row of the rate figure: th10 (px), each setting's frames' chamfers (px) by
    chamfers[horizon][method], and No Optimization's."""

    th10: float
    chamfers: Mapping[int, Mapping[str, np.ndarray]]
    reference: np.ndarray


def rate_figure(path: Path, scene: str, per_target: Mapping[str, RatePanels], horizons, methods,
                subtitle: str) -> None:
    """A row per target, a column per horizon, a curve per method and No Optimization's; ``subtitle``
    says what ran (the models, episodes and their length)."""
    plt = headless_pyplot()
    rows, cols = len(per_target), len(horizons)
    figure, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False, layout="constrained")
    for r, (target, (threshold, chamfers, reference)) in enumerate(per_target.items()):
        for c, horizon in enumerate(horizons):
            shown = {METHODS[m].label: chamfers[horizon][m] for m in methods if m in chamfers.get(horizon, {})}
            draw_rates(axes[r][c], shown, reference, threshold, f"{scene} {target}, T = {horizon}",
                       METHODS[NO_OPTIMIZATION].label, method_colors())
    figure.suptitle(f"Rate(th) on the simulated {scene}\n{subtitle}", fontsize=9)  # 2 lines: fits one column
    figure.savefig(path, dpi=110)
    plt.close(figure)


def episode_figure(path: Path, title: str, trace, tau_max, th10: float) -> None:
    """Current images over time (the object green, the target magenta, white where they overlap, as in the
    training report), chamfer over time against th10, torque over time against the limits."""
    plt = headless_pyplot()
    shown = min(len(trace.images), 10)
    picks = np.linspace(0, len(trace.images) - 1, shown).round().astype(int) if shown else []
    # The image row as high as a column is wide: square frames, no blank band under them.
    width = 13.0
    figure = plt.figure(figsize=(width, 6.0), layout="constrained")
    grid = figure.add_gridspec(3, max(shown, 1), height_ratios=[width / max(shown, 8) / 1.1, 1.6, 1.6])
    target = trace.target.astype(np.float64) > 0
    for column, k in enumerate(picks):
        axis = figure.add_subplot(grid[0, column])
        image = np.clip(np.asarray(trace.images[k], np.float64), 0, 1)
        axis.imshow(np.dstack([target, image, target]).astype(np.float64), vmin=0, vmax=1)
        axis.set_title(f"{trace.time[trace.image_index[k]]:.1f} s", fontsize=8)
        axis.axis("off")
    axis = figure.add_subplot(grid[1, :])
    axis.plot(trace.time, trace.chamfer, label="chamfer to the target")
    axis.axhline(th10, color="0.35", lw=1.1, ls=":", label=f"th10 = {th10:.0f} px (No Optimization)")
    axis.set_ylabel("d_chamfer [px]")
    axis.legend(fontsize=8, loc="upper right")
    axis.grid(alpha=0.3)
    axis = figure.add_subplot(grid[2, :])
    for m in range(trace.torque.shape[1]):
        axis.plot(trace.time, trace.torque[:, m], label=f"motor {m + 1}")
    for limit in np.atleast_1d(tau_max):
        axis.axhline(limit, color="k", lw=0.8, ls=":", zorder=3)  # seen over a saturated torque
        axis.axhline(-limit, color="k", lw=0.8, ls=":", zorder=3)
    if trace.torque.shape[1] > 1:
        axis.legend(fontsize=8, loc="upper right")
    axis.set_ylabel("torque [Nm]")
    axis.set_xlabel("time [s]")
    axis.grid(alpha=0.3)
    figure.suptitle(title)
    figure.savefig(path, dpi=110)
    plt.close(figure)


def save_mask(path: Path, mask: np.ndarray) -> None:
    import cv2
    cv2.imwrite(str(path), (mask * 255).astype(np.uint8))
