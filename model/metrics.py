"""Held-out figures of a trained Dynamics-Net, beside two baselines.

For each held-out sample t (frames t .. t+T of one held-out chunk, see model/train.py):
- loss: MSE of the prediction against the blurred target of binary[t+T] (the training loss; for a net that
  predicts K steps on the way, the mean over them, as in training; everything else is of the image at t+T);
- chamfer: model.perception.chamfer between the prediction thresholded at ``threshold`` and binary[t+T]. The
  prediction is blurred like its target (a pixel next to the object is 1 - tanh(0.5) = 0.54 in the target)
  and less sure where the future is uncertain, so the threshold is calibrated: the level in 0.2 .. 0.8 with
  the lowest chamfer on training samples (never on held-out ones);
- copy: chamfer between binary[t] (the current image, "nothing moves") and binary[t+T];
- mean: chamfer between the mean training image and binary[t+T]. The mean image is thresholded so that it
  covers as many pixels as the average training image: the best a fixed image can do in area.
Chamfer distances are in px (the paper's eq. 5: sums over pixels, so they grow with the object's size).

The samples are those of the test set, held-out chunks whose loss did not choose the kept epoch; a recording
with too few held-out chunks for a test set of its own has its figures from the selection set, and they say so
(``held_out_set``; ``model.loading.describe_set`` words it).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model.loading import ValidationMetrics, chamfer_gain
from model.net import step_losses
from model.perception import chamfer


@dataclass(frozen=True)
class HeldOutSummary:
    """Means and medians of HeldOutFigures (chamfer distances in px), the prediction's gain over each baseline
    (0.3 = 30 % lower chamfer mean), and the set the samples are from ("test" or "selection")."""

    samples: int
    held_out_set: str
    loss_mean: float
    loss_median: float
    chamfer_mean: float
    chamfer_median: float
    copy_mean: float
    copy_median: float
    mean_mean: float
    mean_median: float
    gain_over_copy: float
    gain_over_mean: float


@dataclass(frozen=True)
class HeldOutFigures:
    """Per-sample figures: loss (N,), chamfer (N,), copy (N,), mean (N,) px; frames (N,) the samples' t.
    held_out_set: "test" or "selection", the set the samples are from (model/train.py)."""

    frames: np.ndarray
    loss: np.ndarray
    chamfer: np.ndarray
    copy: np.ndarray
    mean: np.ndarray
    held_out_set: str

    def summary(self) -> HeldOutSummary:
        """Means and medians of every figure, and the prediction's gain over each baseline."""
        def gain(baseline: np.ndarray) -> float:
            return chamfer_gain(float(self.chamfer.mean()), float(baseline.mean()))

        return HeldOutSummary(
            samples=int(len(self.frames)), held_out_set=self.held_out_set,
            loss_mean=float(self.loss.mean()), loss_median=float(np.median(self.loss)),
            chamfer_mean=float(self.chamfer.mean()), chamfer_median=float(np.median(self.chamfer)),
            copy_mean=float(self.copy.mean()), copy_median=float(np.median(self.copy)),
            mean_mean=float(self.mean.mean()), mean_median=float(np.median(self.mean)),
            gain_over_copy=gain(self.copy), gain_over_mean=gain(self.mean))


def mean_image_mask(data) -> np.ndarray:
    """(S, S) uint8: the mean training image, thresholded to the average object area (the mean baseline)."""
    mean = data.mean_image()
    area = int(round(float(data.binary[data.train_index].sum(axis=(1, 2)).mean())))
    if area <= 0:
        return np.zeros(mean.shape, np.uint8)
    level = np.sort(mean, axis=None)[::-1][min(area, mean.size) - 1]
    return (mean >= level).astype(np.uint8)


THRESHOLD_CANDIDATES = tuple(np.round(np.linspace(0.2, 0.8, 13), 3))


def pick_samples(frames: np.ndarray, count: int) -> np.ndarray:
    """``count`` sample frames spread evenly over ``frames`` (all of them where there are fewer)."""
    if len(frames) == 0:
        return frames
    return frames[np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)]


def calibrate_threshold(net, data, frames: np.ndarray, samples: int = 512, batch_size: int = 256) -> float:
    """The threshold in THRESHOLD_CANDIDATES with the lowest mean chamfer over (up to ``samples`` of)
    ``frames``, which should be training samples."""
    chosen = pick_samples(frames, samples)
    totals = np.zeros(len(THRESHOLD_CANDIDATES))
    net.eval()
    with torch.no_grad():
        for start in range(0, len(chosen), batch_size):
            batch = data.batch(chosen[start:start + batch_size])
            predicted = net(batch.image, batch.joint, batch.torques).numpy()
            for prediction, future in zip(predicted, batch.future.numpy()):
                for i, level in enumerate(THRESHOLD_CANDIDATES):
                    totals[i] += chamfer(prediction > level, future)
    return float(THRESHOLD_CANDIDATES[int(np.argmin(totals))])


def held_out_figures(net, data, frames: np.ndarray, threshold: float = 0.5, batch_size: int = 256, *,
                     held_out_set: str) -> HeldOutFigures:
    """Figures for the samples starting at ``frames`` (net put in eval mode), which are from ``held_out_set``
    ("test" or "selection")."""
    net.eval()
    mean_mask = mean_image_mask(data)
    losses, predicted_chamfer, copy_chamfer, mean_chamfer = [], [], [], []
    with torch.no_grad():
        for start in range(0, len(frames), batch_size):
            batch = data.batch(frames[start:start + batch_size])
            steps = net.decode_steps(net.encode(batch.image), batch.joint, batch.torques)
            losses.append(step_losses(steps, batch.step_targets).mean(dim=1).numpy())
            predicted = steps[:, -1]
            masks = (predicted > threshold).numpy()
            for mask, current, future in zip(masks, batch.current.numpy(), batch.future.numpy()):
                predicted_chamfer.append(chamfer(mask, future))
                copy_chamfer.append(chamfer(current, future))
                mean_chamfer.append(chamfer(mean_mask, future))
    as_array = np.asarray
    return HeldOutFigures(frames=as_array(frames), loss=np.concatenate(losses) if losses else np.zeros(0),
                          chamfer=as_array(predicted_chamfer), copy=as_array(copy_chamfer),
                          mean=as_array(mean_chamfer), held_out_set=held_out_set)


def validation_metrics(figures: HeldOutFigures, threshold: float, train_loss=None) -> ValidationMetrics:
    """The means of ``figures``, as stored in the model's metadata."""
    return ValidationMetrics(samples=len(figures.frames), loss=float(figures.loss.mean()),
                             chamfer=float(figures.chamfer.mean()), copy_chamfer=float(figures.copy.mean()),
                             mean_chamfer=float(figures.mean.mean()), threshold=threshold,
                             train_loss=train_loss, held_out_set=figures.held_out_set)
