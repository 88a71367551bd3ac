"""The evaluation's figures: Rate(th) curves per scene (the paper's Figs. 8 and 11), an episode over time,
and the target images."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np

from model.plotting import headless_pyplot
from tools.eval_methods import METHODS, NO_OPTIMIZATION
from tools.rate_metrics import draw_rates


class RatePanels(NamedTuple):
    """One target's row of the rate figure: the thresholds (px), th10, each setting's Rate curve over the
    grid by curves[horizon][method], and No Optimization's."""

    grid: np.ndarray
    th10: float
    curves: Mapping[int, Mapping[str, np.ndarray]]
    reference: np.ndarray


def rate_figure(path: Path, scene: str, per_target: Mapping[str, RatePanels], horizons, methods) -> None:
    """A row per target, a column per horizon, a curve per method and No Optimization's."""
    plt = headless_pyplot()
    rows, cols = len(per_target), len(horizons)
    figure, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), squeeze=False)
    for r, (target, (grid, threshold, curves, reference)) in enumerate(per_target.items()):
        for c, horizon in enumerate(horizons):
            shown = {METHODS[m].label: curves[horizon][m] for m in methods if m in curves.get(horizon, {})}
            draw_rates(axes[r][c], grid, shown, reference, threshold, f"{scene} {target}, T = {horizon}",
                       METHODS[NO_OPTIMIZATION].label)
    axes[0][0].legend(fontsize=7, loc="lower right")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def episode_figure(path: Path, title: str, trace, tau_max) -> None:
    """Current images over time (target outlined), chamfer over time, torque over time."""
    import cv2
    plt = headless_pyplot()
    shown = min(len(trace.images), 10)
    picks = np.linspace(0, len(trace.images) - 1, shown).round().astype(int) if shown else []
    figure = plt.figure(figsize=(max(10, 1.3 * shown), 6.5))
    grid = figure.add_gridspec(3, max(shown, 1), height_ratios=[1.1, 1, 1])
    contours, _ = cv2.findContours(trace.target.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    for column, k in enumerate(picks):
        axis = figure.add_subplot(grid[0, column])
        axis.imshow(trace.images[k], cmap="gray", vmin=0, vmax=1)
        for contour in contours:
            points = contour[:, 0, :]
            axis.plot(np.append(points[:, 0], points[0, 0]), np.append(points[:, 1], points[0, 1]), "r-", lw=0.7)
        axis.set_title(f"{trace.time[trace.image_index[k]]:.1f} s", fontsize=8)
        axis.axis("off")
    axis = figure.add_subplot(grid[1, :])
    axis.plot(trace.time, trace.chamfer)
    axis.set_ylabel("d_chamfer [px]")
    axis.grid(alpha=0.3)
    axis = figure.add_subplot(grid[2, :])
    for m in range(trace.torque.shape[1]):
        axis.plot(trace.time, trace.torque[:, m], label=f"actuator {m}")
    for limit in np.atleast_1d(tau_max):
        axis.axhline(limit, color="grey", lw=0.6, ls=":")
        axis.axhline(-limit, color="grey", lw=0.6, ls=":")
    axis.set_ylabel("torque [Nm]")
    axis.set_xlabel("time [s]")
    axis.grid(alpha=0.3)
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def save_mask(path: Path, mask: np.ndarray) -> None:
    import cv2
    cv2.imwrite(str(path), (mask * 255).astype(np.uint8))
