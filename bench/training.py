"""Training benchmark (issue 5): Dynamics-Net on 10,800 lockstep frames (6 minutes at 30 Hz) of each scene,
T = 10, with the default TrainConfig (2 torch threads).

Per scene: record (bench/sim_recording.py; reused from bench-out/training when already there), prepare,
train, export, write the report (predictions, torque sweep, learning curve, chamfer histogram, metrics).
Printed: training time (the budget: 15 minutes per scene), the held-out loss, and the held-out chamfer of
the thresholded prediction beside the reference measured in the same run, the copy-current baseline
(target: at least 25 % lower), and the mean-image baseline. Then the torque response is checked against
the simulator itself: from fresh states (another seed), the predictions for -tau_max, 0, +tau_max beside
what the sim does under the same torques (``_direction_check``).

``--quick``: 1,800 frames and 3 epochs per scene (a smoke run; figures not meaningful).
Output in $DNCTL_BENCH_OUT/training (default bench-out/training).
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

SCENES = ("rod", "string", "string_floor", "cloth")
HORIZON = 10
TARGET_GAIN = 0.25
BUDGET_S = 15 * 60


def _out_dir() -> Path:
    return Path(os.environ.get("DNCTL_BENCH_OUT", "bench-out")) / "training"


def _recording(scene: str, frames: int, out: Path) -> tuple[Path, str]:
    from bench.sim_recording import record_or_reuse

    path = out / f"{scene}_{frames}"
    return path, record_or_reuse(path, scene, frames, seed=0, progress=False)


def _centroid(image: np.ndarray) -> np.ndarray:
    """(x, y) px: intensity-weighted centroid of an (S, S) image in [0, 1]."""
    ys, xs = np.mgrid[0:image.shape[0], 0:image.shape[1]]
    weight = max(float(image.sum()), 1e-6)
    return np.array([(image * xs).sum() / weight, (image * ys).sum() / weight])


def _direction_check(result, scene: str, probes: int) -> dict:
    """From fresh states of the simulator (seed 1, never trained on), the predicted images for -tau_max, 0,
    +tau_max against what the simulator does under the same constant torques (bench.sim_recording).

    agree: share of states where the predicted centroid shift between -tau_max and +tau_max points the way
    the simulated one does (states where the simulated shift is under 1 px are not counted). opposite:
    share where -tau_max and +tau_max move the predicted centroid to opposite sides of the 0-torque one.
    matched: share where the +tau_max prediction is closer (chamfer) to the simulated +tau_max outcome than
    to the -tau_max outcome, and the -tau_max prediction to the -tau_max one.
    """
    import torch

    from bench.sim_recording import torque_probes
    from model.perception import chamfer

    threshold = result.metadata.metrics.threshold
    horizon = result.data.horizon
    states = torque_probes(scene, seed=1, frames=[150 * (k + 1) for k in range(probes)], horizon=horizon)
    agree, opposite, matched, counted, actual_shift, predicted_shift = 0, 0, 0, 0, [], []
    result.net.eval()
    for probe in states:
        k = len(probe.sequences)
        with torch.no_grad():
            predicted = result.net(torch.from_numpy(probe.image).expand(k, -1, -1, -1),
                                   torch.from_numpy(probe.joint).float().expand(k, -1, -1),
                                   torch.from_numpy(probe.sequences).float()).numpy()
        minus, zero, plus = (_centroid(p) for p in predicted)
        d_pred = plus - minus
        d_actual = _centroid(probe.outcomes[2].astype(np.float32)) - _centroid(probe.outcomes[0].astype(np.float32))
        actual_shift.append(float(np.linalg.norm(d_actual)))
        predicted_shift.append(float(np.linalg.norm(d_pred)))
        if np.linalg.norm(d_actual) >= 1.0:
            counted += 1
            agree += float(np.dot(d_pred, d_actual) > 0)
        opposite += float(np.dot(plus - zero, minus - zero) < 0)
        masks = predicted > threshold
        matched += float(chamfer(masks[2], probe.outcomes[2]) < chamfer(masks[2], probe.outcomes[0])
                         and chamfer(masks[0], probe.outcomes[0]) < chamfer(masks[0], probe.outcomes[2]))
    n = max(len(states), 1)
    return {"states": len(states), "counted": counted, "agree": agree / max(counted, 1), "opposite": opposite / n,
            "matched": matched / n, "actual_shift_px_median": float(np.median(actual_shift)),
            "predicted_shift_px_median": float(np.median(predicted_shift))}


def run(quick: bool) -> None:
    from model.config import TrainConfig
    from model.dataset import open_dataset
    from model.export import export_model
    from model.loading import describe_set
    from model.report import write_report
    from model.train import TrainingData, train

    frames = 1800 if quick else 10800
    config = TrainConfig(horizon=HORIZON, epochs=3 if quick else TrainConfig().epochs)
    out = _out_dir()
    out.mkdir(parents=True, exist_ok=True)
    print(f"{frames} frames per scene, T = {HORIZON}, {config.epochs} epochs at most, {config.threads} torch "
          f"threads, budget {config.max_minutes:g} min of training; output in {out}. Timings are measured with "
          f"whatever else runs on this machine.", flush=True)
    rows = []
    for scene in SCENES:
        recording, how = _recording(scene, frames, out)
        started = time.monotonic()
        data = TrainingData([open_dataset(recording)], config, paths=[str(recording)])
        prepared = time.monotonic() - started
        result = train(data, config, progress=True)
        total = time.monotonic() - started
        model = export_model(result.net, result.metadata, out / f"{scene}_T{HORIZON}.pt",
                             compiled=result.compiled)
        extra = {"wall_seconds": total, "prepare_seconds": prepared,
                 "direction": _direction_check(result, scene, probes=3 if quick else 10)}
        write_report(result, out / f"report_{scene}_T{HORIZON}", extra=extra)
        summary = result.figures.summary()
        row = {"scene": scene, "recording": how, "train_s": result.seconds, "total_s": total,
               "epochs": len(result.history), "stopped": result.stopped_because, **dataclasses.asdict(summary),
               "threshold": result.metadata.metrics.threshold, "direction": extra.get("direction"),
               "model": str(model)}
        rows.append(row)
        print(f"{scene}: {how}; trained {row['epochs']} epochs ({row['stopped']}) in {row['train_s']:.0f} s "
              f"({row['train_s'] / 60:.1f} min; with preparation {total:.0f} s; budget {BUDGET_S} s: "
              f"{'ok' if total <= BUDGET_S else 'OVER'}); held-out ({describe_set(summary.held_out_set)}) loss "
              f"{summary.loss_mean:.4f}; chamfer {summary.chamfer_mean:.1f} px vs copy-current "
              f"{summary.copy_mean:.1f} px: ratio {summary.chamfer_mean / summary.copy_mean:.3f} "
              f"({100 * summary.gain_over_copy:.0f} % lower, target >= {100 * TARGET_GAIN:.0f} %: "
              f"{'ok' if summary.gain_over_copy >= TARGET_GAIN else 'MISSED'}); mean image "
              f"{summary.mean_mean:.1f} px", flush=True)
        d = row["direction"]
        print(f"  torque response vs the simulator ({d['states']} fresh states, seed 1): +tau_max vs -tau_max "
              f"shifts the predicted centroid the simulated way in {100 * d['agree']:.0f} % of {d['counted']} "
              f"states (median shift: simulated {d['actual_shift_px_median']:.1f} px, predicted "
              f"{d['predicted_shift_px_median']:.1f} px); opposite sides of 0 torque in {100 * d['opposite']:.0f} %;"
              f" each prediction nearer its own outcome in {100 * d['matched']:.0f} %", flush=True)
        del data, result  # a scene's frames take ~0.3 GB

    print("\nscene         train s  epochs  loss     chamfer  copy     mean     ratio  gain   agree")
    for row in rows:
        print(f"{row['scene']:<13} {row['train_s']:7.0f}  {row['epochs']:6d}  {row['loss_mean']:.4f}  "
              f"{row['chamfer_mean']:7.1f}  {row['copy_mean']:7.1f}  {row['mean_mean']:7.1f}  "
              f"{row['chamfer_mean'] / row['copy_mean']:.3f}  {100 * row['gain_over_copy']:4.0f} %  "
              f"{100 * row['direction']['agree']:.0f} %")
    (out / "summary.json").write_text(json.dumps({"frames": frames, "horizon": HORIZON, "quick": quick,
                                                  "config": dataclasses.asdict(config), "scenes": rows},
                                                 indent=1, sort_keys=True))
    print(f"summary: {out / 'summary.json'}")
