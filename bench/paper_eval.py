"""``make eval``: the evaluation of docs/method.md from nothing, reproducibly: record, train, `dnctl eval`.

1. Record 10,800 lockstep frames (the paper's 6 minutes at 30 Hz) of random torque per scene, seed 0
   (bench/sim_recording.py; a finished recording in ``OUT/data`` is reused).
2. Train ``<scene>_T<T>.pt`` for every T with the default [train] settings except the time budget, which is
   lifted (``--max-minutes``): a model then ends by its epoch limit or early stopping only, so the same
   recording and seed give the same model however loaded the machine is (a budget cut would make the epoch
   count, and so the results, depend on the machine's speed at the time). Two trainings run at once, one torch
   thread each. A model already in ``OUT/models`` whose checkpoint says it finished is reused.
   Then it says whether the weights are those of a documented run (DOCUMENTED_RUNS).
3. `dnctl eval --scenes ... --horizons ... --models OUT/models --out OUT/eval`.

About an hour on a 2-core machine. ``python -m bench.paper_eval --help`` lists the options.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

FRAMES = 10800
NO_BUDGET_MINUTES = 600.0

@dataclass(frozen=True)
class DocumentedRun:
    """A run of this recipe whose table docs/method.md gives: where it ran, and each model file's weights
    digest (the first 12 hex digits of model.loading.weights_sha256). Other weights give another table (the
    cells move with the models); the same ones should give that table again."""

    machine: str
    weights: Mapping[str, str]


# The first machine's weights were not recorded.
DOCUMENTED_RUNS = (
    DocumentedRun("AMD EPYC, 2026-12-24 (docs/method.md, 'On another machine')", {
        "rod_T5.pt": "97384bb6a530", "rod_T10.pt": "d270873e2c6f", "rod_T15.pt": "ebc80915b404",
        "string_T5.pt": "dc4beaef5229", "string_T10.pt": "33ca623befb7", "string_T15.pt": "cbceff4db534"}),
)


def documented_match(weights: Mapping[str, str]) -> str:
    """What ``weights`` (model file name -> weights digest) are of the documented runs: a line for the log."""
    for run in DOCUMENTED_RUNS:
        shared = [name for name in weights if name in run.weights]
        same = [name for name in shared if weights[name].startswith(run.weights[name])]
        if shared and len(same) == len(shared):
            return (f"weights: the same as the documented run on {run.machine} for all {len(same)} models: its "
                    "table should come out again (the evaluation repeats exactly on one machine; across machines "
                    "only the training was compared)")
        if same:
            return (f"weights: {len(same)} of {len(shared)} models as in the documented run on {run.machine} "
                    f"({', '.join(same)}); the others differ, and so will their cells")
    return ("weights: not those of a documented run (docs/method.md, 'On another machine'): expect other cells "
            "than its tables (on the two machines so far the checks came out the same)")


def _dnctl(*args: str) -> list[str]:
    return [sys.executable, "-m", "tools.cli", *args]


def record(scenes: tuple[str, ...], data: Path, frames: int = FRAMES) -> dict[str, Path]:
    from bench.sim_recording import record_or_reuse

    paths = {}
    for scene in scenes:
        paths[scene] = data / f"{scene}_s0"
        how = record_or_reuse(paths[scene], scene, frames, seed=0, progress=True)
        print(f"{scene}: {frames} frames, {how} -> {paths[scene]}", flush=True)
    return paths


def train_one(recording: Path, horizon: int, model: Path, extra: tuple[str, ...] = ()) -> str:
    """Train (or finish, from its checkpoint) one model without a time budget; returns a line for the log.
    extra: more `dnctl train` options."""
    log = model.with_suffix(".log")
    began = time.monotonic()
    with log.open("a") as out:
        done = subprocess.run(_dnctl("train", str(recording), "--horizon", str(horizon), "--out", str(model),
                                     "--threads", "1", "--max-minutes", str(NO_BUDGET_MINUTES), "--resume",
                                     "--quiet", *extra), stdout=out, stderr=subprocess.STDOUT)
    if done.returncode != 0:
        raise SystemExit(f"training {model.name} failed (exit {done.returncode}); see {log}")
    last = [line for line in log.read_text().splitlines() if line.startswith(("trained", "held out"))]
    return f"{model.name} ({time.monotonic() - began:.0f} s): " + "; ".join(last[-2:])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.paper_eval", description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="eval-out", help="output directory (data/, models/, eval/)")
    parser.add_argument("--scenes", default="rod,string")
    parser.add_argument("--horizons", default="5,10,15")
    parser.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="trainings at once")
    # other sizes (a smoke check, a larger recording; the make eval table of docs/method.md uses the defaults)
    parser.add_argument("--frames", type=int, default=FRAMES, help=f"frames per recording (default {FRAMES})")
    parser.add_argument("--epochs", type=int, default=None, help="most epochs (default: train.epochs)")
    parser.add_argument("--validation-chunk-s", type=float, default=None,
                        help="held-out chunk length, s (default: train.validation_chunk_s)")
    parser.add_argument("--predicted-steps", type=int, default=None,
                        help="images each net predicts on the way to t+T (default: train.predicted_steps, 1)")
    parser.add_argument("--episodes", type=int, default=5, help="eval episodes per setting (default 5)")
    parser.add_argument("--seconds", type=float, default=10.0, help="eval episode length (default 10 s)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    # Checked as `dnctl eval` checks them, before an hour of recording and training rather than after.
    from tools.argtypes import comma_names
    from tools.cmd_eval import EvalOptions, comma_ints
    from tools.eval_scenes import EvalError
    try:
        options = EvalOptions(models=str(out / "models"), scenes=comma_names(args.scenes),
                              horizons=comma_ints(args.horizons), episodes=args.episodes, seconds=args.seconds,
                              out=str(out / "eval"))
    except EvalError as error:
        parser.error(str(error))
    scenes, horizons = options.scenes, options.horizons
    (out / "models").mkdir(parents=True, exist_ok=True)
    recordings = record(scenes, out / "data", args.frames)
    extra = (("--epochs", str(args.epochs)) if args.epochs else ()) + \
        (("--validation-chunk-s", str(args.validation_chunk_s)) if args.validation_chunk_s else ()) + \
        (("--predicted-steps", str(args.predicted_steps)) if args.predicted_steps else ())
    jobs = [(recordings[scene], h, out / "models" / f"{scene}_T{h}.pt", extra) for scene in scenes
            for h in horizons]
    print(f"training {len(jobs)} models, {args.jobs} at a time, no time budget", flush=True)
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for line in pool.map(lambda job: train_one(*job), jobs):
            print(line, flush=True)
    if (args.frames, args.epochs, args.validation_chunk_s, args.predicted_steps) == (FRAMES, None, None, None):
        # the documented recipe
        from model.loading import weights_sha256
        print(documented_match({model.name: weights_sha256(model) for _, _, model, _ in jobs}), flush=True)
    return subprocess.run(_dnctl("eval", "--scenes", ",".join(scenes), "--horizons", ",".join(map(str, horizons)),
                                 "--models", str(out / "models"), "--out", str(out / "eval"),
                                 "--episodes", str(args.episodes), "--seconds", str(args.seconds))).returncode


if __name__ == "__main__":
    sys.exit(main())
