"""The report directory of ``dnctl train --report DIR``: pictures like the paper's Fig. 5 and the figures.

The held-out samples shown and counted are those of the figures (``TrainResult.figures``): the test set, or
the selection set where the recording had too few held-out chunks for a test set (metrics.json says which).

predictions.png   held-out samples: current image with its optical flow (arrows, thinned out), the predicted
                  image T frames later (the net's output, blurred by the loss), the actual image at t+T, and
                  the thresholded prediction over the actual image (chamfer in the title).
torque_sweep.png  held-out states: the predictions for the constant torque sequences -tau_max, 0, +tau_max
                  (all actuators alike), beside the current image.
learning_curve.png  training and validation (selection set) loss per epoch; the kept (best) epoch marked.
chamfer.png       held-out chamfer distances of the prediction and of the two baselines (copy, mean image).
metrics.json      ``HeldOutFigures.summary()`` (its ``held_out_set``: "test" or "selection", in words in
                  ``held_out_note``), training time and stop reason, the model's metadata.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from model.jsonable import as_json
from model.loading import describe_set
from model.metrics import pick_samples
from model.plotting import headless_pyplot

FLOW_STEP = 4  # draw one flow arrow per 4 x 4 pixels (the paper's "thinning out")


def _current_with_flow(axis, image: np.ndarray) -> None:
    """image (C, S, S): binary in grey, flow (channels 1, 2) as arrows on object pixels."""
    axis.imshow(image[0], cmap="gray", vmin=0, vmax=1)
    s = image.shape[-1]
    ys, xs = np.mgrid[FLOW_STEP // 2:s:FLOW_STEP, FLOW_STEP // 2:s:FLOW_STEP]
    u, v = image[1][ys, xs], image[2][ys, xs]
    speed = np.hypot(u, v)
    moving = speed > 1e-3
    if moving.any():
        # the fastest arrow is drawn FLOW_STEP * 1.5 px long; image y points down, so are the arrows
        axis.quiver(xs[moving], ys[moving], u[moving], v[moving], color="lime", angles="xy",
                    scale_units="xy", scale=float(speed.max()) / (FLOW_STEP * 1.5), width=0.006)


def _blank(axis, title: str) -> None:
    axis.set_title(title, fontsize=8)
    axis.set_xticks([])
    axis.set_yticks([])


def constant_sequences(tau_max, horizon: int) -> torch.Tensor:
    """(3, T, M) Nm: the constant sequences -tau_max, 0, +tau_max."""
    tau = torch.as_tensor(tau_max, dtype=torch.float32)
    return torch.stack([-tau, torch.zeros_like(tau), tau])[:, None, :].expand(-1, horizon, -1).contiguous()


def sweep_predictions(net, data, frames: np.ndarray) -> np.ndarray:
    """(B, 3, S, S): predictions from the states at ``frames`` for -tau_max, 0 and +tau_max."""
    batch = data.batch(frames)
    sequences = constant_sequences(data.facts.tau_max, data.horizon)
    net.eval()
    with torch.no_grad():
        features = net.encode(batch.image)
        out = [net.decode(features[i:i + 1], batch.joint[i:i + 1], sequences) for i in range(len(frames))]
    return torch.stack(out).numpy()


def write_report(result, out_dir: str | Path, samples: int = 6, extra: dict | None = None) -> list[Path]:
    """Write the report of a TrainResult (model/train.py) to ``out_dir``; returns the files written."""
    plt = headless_pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    net, data, figures = result.net, result.data, result.figures
    threshold = result.metadata.metrics.threshold
    chosen = pick_samples(figures.frames, samples)
    written = []
    scenes = ", ".join(sorted({d.scene or "hardware" for d in result.metadata.datasets}))  # "": a real robot's
    heading = (f"{scenes}, T = {data.horizon}: {len(result.history)} epochs, epoch {result.best_epoch} kept; "
               f"held-out samples ({describe_set(figures.held_out_set)})")

    batch = data.batch(chosen)
    net.eval()
    with torch.no_grad():
        predicted = net(batch.image, batch.joint, batch.torques).numpy()
    from model.perception import chamfer
    fig, axes = plt.subplots(len(chosen), 4, figsize=(8, 2.1 * len(chosen) + 0.4), squeeze=False,
                             layout="constrained")
    for row, t in enumerate(chosen):
        _current_with_flow(axes[row, 0], batch.image[row].numpy())
        _blank(axes[row, 0], f"frame {t}: current, flow")
        axes[row, 1].imshow(predicted[row], cmap="gray", vmin=0, vmax=1)
        _blank(axes[row, 1], f"predicted t+{data.horizon}")
        actual = batch.future[row].numpy()
        axes[row, 2].imshow(actual, cmap="gray", vmin=0, vmax=1)
        _blank(axes[row, 2], f"actual t+{data.horizon}")
        mask = predicted[row] > threshold
        # magenta and green (not red and green: colour-blind readers), white where they overlap
        overlay = np.stack([mask, actual > 0.5, mask], axis=-1).astype(np.float32)
        axes[row, 3].imshow(overlay)
        _blank(axes[row, 3], f"pred magenta, actual green\nchamfer {chamfer(mask, actual):.0f} px "
                             f"(copying: {chamfer(batch.current[row].numpy(), actual):.0f})")
    fig.suptitle(heading, fontsize=8)
    written.append(_save(fig, out / "predictions.png", plt))

    sweep = sweep_predictions(net, data, chosen)
    labels = ("-tau_max", "0", "+tau_max")
    fig, axes = plt.subplots(len(chosen), 4, figsize=(8, 2.1 * len(chosen) + 0.4), squeeze=False,
                             layout="constrained")
    for row, t in enumerate(chosen):
        _current_with_flow(axes[row, 0], batch.image[row].numpy())
        _blank(axes[row, 0], f"frame {t}: current, flow")
        for column in range(3):
            axes[row, column + 1].imshow(sweep[row, column], cmap="gray", vmin=0, vmax=1)
            _blank(axes[row, column + 1], f"predicted t+{data.horizon}, torque {labels[column]}")
    fig.suptitle(f"{heading}\nconstant torque for T frames, every motor alike", fontsize=8)
    written.append(_save(fig, out / "torque_sweep.png", plt))

    from matplotlib.ticker import MaxNLocator
    fig, axis = plt.subplots(figsize=(5, 3.4), layout="constrained")
    epochs = [r.epoch for r in result.history]
    axis.semilogy(epochs, [r.train_loss for r in result.history], label="training")
    axis.semilogy(epochs, [r.validation_loss for r in result.history], label="validation (selection set)")
    if result.best_epoch >= 0:
        axis.axvline(result.best_epoch, color="grey", linestyle=":", label=f"kept: epoch {result.best_epoch}")
    axis.set_xlabel("epoch")
    axis.xaxis.set_major_locator(MaxNLocator(integer=True))
    axis.set_ylabel("MSE vs blurred target")
    axis.set_title(f"{scenes}, T = {data.horizon}", fontsize=8)
    axis.legend(fontsize=8)
    written.append(_save(fig, out / "learning_curve.png", plt))

    fig, axis = plt.subplots(figsize=(5, 3.4), layout="constrained")
    top = float(np.percentile(np.concatenate([figures.chamfer, figures.copy, figures.mean]), 98))
    bins = np.linspace(0, max(top, 1.0), 40)
    for values, label in ((figures.chamfer, "Dynamics-Net"), (figures.copy, "copy current"),
                          (figures.mean, "mean image")):
        axis.hist(values, bins=bins, histtype="step", label=f"{label} (mean {values.mean():.0f} px)")
    axis.set_xlabel(f"chamfer to the actual image at t+{data.horizon} [px]")
    axis.set_ylabel("held-out samples")
    axis.set_title(f"{scenes}, T = {data.horizon}, {describe_set(figures.held_out_set)}", fontsize=8)
    axis.legend(fontsize=8)
    written.append(_save(fig, out / "chamfer.png", plt))

    summary = {"held_out": dataclasses.asdict(figures.summary()), "held_out_note": describe_set(figures.held_out_set),
               "training_seconds": result.seconds, "epochs": len(result.history), "best_epoch": result.best_epoch,
               "stopped_because": result.stopped_because, "threshold": threshold,
               "metadata": json.loads(result.metadata.to_json())}
    summary.update(extra or {})
    path = out / "metrics.json"
    path.write_text(json.dumps(as_json(summary), indent=1, sort_keys=True, allow_nan=False))
    written.append(path)
    return written


def _save(fig, path: Path, plt) -> Path:
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


