"""Training benchmark (issue 5): Dynamics-Net on 10,800 lockstep frames (6 minutes at 30 Hz) of each scene,
T = 10, with the default TrainConfig (2 torch threads).

Per scene: record (bench/sim_recording.py; reused from bench-out/training when already there), prepare,
train, export, write the report (predictions, torque sweep, learning curve, chamfer histogram, metrics).
Printed: training time (the budget: 15 minutes per scene), the held-out loss, and the held-out chamfer of
the thresholded prediction beside the reference measured in the same run, the copy-current baseline
(target: at least 25 % lower), and the mean-image baseline. A direction check follows: from held-out
states, does the prediction for +tau_max move the object the other way than -tau_max, and the way the
joint turns under positive torque (the rod's angle about its axis, the string's centroid x)?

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
    from bench.sim_recording import record_sim

    path = out / f"{scene}_{frames}"
    if (path / "closed.json").exists():
        return path, "reused"
    if path.exists():
        import shutil
        shutil.rmtree(path)  # an interrupted earlier run of this benchmark
    run = record_sim(path, scene, frames, seed=0, progress=False)
    return path, f"recorded in {run.seconds:.0f} s"


def _direction_measure(data):
    """A scalar per image that grows when the joint turns positive, and its correlation with the joint."""
    frequency = data.binary[data.train_index].mean(axis=0)
    ys, xs = np.nonzero(frequency >= 0.95 * frequency.max())
    pivot = (xs.mean(), ys.mean())
    grid_y, grid_x = np.mgrid[0:frequency.shape[0], 0:frequency.shape[1]]

    def angle(image):
        weight = max(float(image.sum()), 1e-6)
        return float(np.arctan2((image * grid_x).sum() / weight - pivot[0],
                                (image * grid_y).sum() / weight - pivot[1]))

    def centroid_x(image):
        return float((image * grid_x).sum() / max(float(image.sum()), 1e-6))

    frames = data.train_index[::5]
    position = data.joint[frames, 0, 0]
    best = None
    for name, measure in (("angle", angle), ("centroid x", centroid_x)):
        values = np.array([measure(data.binary[t].astype(np.float32)) for t in frames])
        r = float(np.corrcoef(values, position)[0, 1]) if values.std() > 0 else 0.0
        if best is None or abs(r) > abs(best[2]):
            best = (name, measure, r)
    return best


def _direction_check(result, states: int = 60) -> dict:
    from model.report import pick_samples, sweep_predictions

    data = result.data
    name, measure, r = _direction_measure(data)
    chosen = pick_samples(data.validation_index, states)
    sweep = sweep_predictions(result.net, data, chosen)
    sign = np.sign(r) or 1.0
    difference = np.array([sign * (measure(p[2]) - measure(p[0])) for p in sweep])
    return {"measure": name, "correlation_with_joint_1": r, "states": len(chosen),
            "correct_fraction": float(np.mean(difference > 0)), "median_difference": float(np.median(difference))}


def run(quick: bool) -> None:
    from model.config import TrainConfig
    from model.dataset import open_dataset
    from model.export import export_model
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
        data = TrainingData([open_dataset(recording)], HORIZON, config.beta, config.validation_fraction,
                            config.validation_chunk_s, paths=[str(recording)])
        prepared = time.monotonic() - started
        result = train(data, config, progress=True)
        total = time.monotonic() - started
        model = export_model(result.net, result.metadata, out / f"{scene}_T{HORIZON}.pt",
                             compiled=result.compiled)
        extra = {"wall_seconds": total, "prepare_seconds": prepared, "direction": _direction_check(result)}
        write_report(result, out / f"report_{scene}_T{HORIZON}", extra=extra)
        summary = result.figures.summary()
        row = {"scene": scene, "recording": how, "train_s": result.seconds, "total_s": total,
               "epochs": len(result.history), "stopped": result.stopped_because, **summary,
               "threshold": result.metadata.metrics.threshold, "direction": extra.get("direction"),
               "model": str(model)}
        rows.append(row)
        print(f"{scene}: {how}; trained {row['epochs']} epochs ({row['stopped']}) in {row['train_s']:.0f} s "
              f"({row['train_s'] / 60:.1f} min; with preparation {total:.0f} s; budget {BUDGET_S} s: "
              f"{'ok' if total <= BUDGET_S else 'OVER'}); held-out loss {summary['loss_mean']:.4f}; chamfer "
              f"{summary['chamfer_mean']:.1f} px vs copy-current {summary['copy_mean']:.1f} px: ratio "
              f"{summary['chamfer_mean'] / summary['copy_mean']:.3f} ({100 * summary['gain_over_copy']:.0f} % "
              f"lower, target >= {100 * TARGET_GAIN:.0f} %: "
              f"{'ok' if summary['gain_over_copy'] >= TARGET_GAIN else 'MISSED'}); mean image "
              f"{summary['mean_mean']:.1f} px", flush=True)
        d = row["direction"]
        print(f"  direction ({d['measure']}, r = {d['correlation_with_joint_1']:+.2f} with joint 1): +tau_max "
              f"vs -tau_max the right way in {100 * d['correct_fraction']:.0f} % of {d['states']} held-out "
              f"states, median difference {d['median_difference']:.3g}", flush=True)
        del data, result  # a scene's frames take ~0.3 GB

    print("\nscene         train s  epochs  loss     chamfer  copy     mean     ratio  gain   direction")
    for row in rows:
        print(f"{row['scene']:<13} {row['train_s']:7.0f}  {row['epochs']:6d}  {row['loss_mean']:.4f}  "
              f"{row['chamfer_mean']:7.1f}  {row['copy_mean']:7.1f}  {row['mean_mean']:7.1f}  "
              f"{row['chamfer_mean'] / row['copy_mean']:.3f}  {100 * row['gain_over_copy']:4.0f} %  "
              f"{100 * row['direction']['correct_fraction']:.0f} %")
    (out / "summary.json").write_text(json.dumps({"frames": frames, "horizon": HORIZON, "quick": quick,
                                                  "config": dataclasses.asdict(config), "scenes": rows},
                                                 indent=1, sort_keys=True))
    print(f"summary: {out / 'summary.json'}")
