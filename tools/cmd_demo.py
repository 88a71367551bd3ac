"""``dnctl demo --out DIR``: the whole job on the simulated robot, no hardware needed (``make demo``).

The demo is a list of steps (DEMO_STEPS), each a function (config, out_dir, options) -> list of summary lines
that writes its pictures into ``out_dir``; they run in order and the summary is printed at the end.

1. Every scene under random torque: a contact sheet per scene and one target image each.
2. The whole job on the simulated rod, the way a user runs it: start the daemon (sim, lockstep) in its own
   process, `dnctl record --minutes 6`, `dnctl train` (T = 10, time-boxed so the demo stays within 20
   minutes), `dnctl load-model`, `dnctl set-target` (the rod targets A1, then A2 of `dnctl eval`), follow
   the CONTROL telemetry, `dnctl stop`; then a short evaluation of the trained model against No
   Optimization (tools/cmd_eval.py). Pictures: DIR/rod/control.png, the training report in
   DIR/rod/train/, the Rate(th) curves in DIR/rod/eval/; DIR/rod/report.md sums it up.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from drivers.errors import DnctlError
from tools.argtypes import positive_float, positive_int
from tools.daemon_process import DaemonProcess

# One target pose per scene for the demo pictures (keys: docs/simulation.md, set_pose).
DEMO_POSES = {
    "rod": "angle=2.4",
    "string": "arm=2.0,bend=1.5",
    "string_floor": "arm=0.8,settle=1",
    "cloth": "unfold=1",
}
PREVIEW_SECONDS = 8.0


def scene_previews(config, out_dir: Path, options: RodJobOptions) -> list[str]:
    """Each scene under random torque: DIR/sim_<scene>.png, plus DIR/target_<scene>.png (the camera frame
    of a described pose) and its 64x64 binary DIR/target_<scene>_binary.png. ``options``: the rod job's, not
    used here (every step takes them)."""
    import dataclasses

    import cv2
    import numpy as np
    from drivers.clock import LockstepClock
    from sim_backend.preview import contact_sheet, object_contrast
    from sim_backend.scenes import SCENE_BUILDERS, make_world
    from tools.cmd_sim import frame_target_mask, parse_pose, preview_run, target_frame
    from tqdm import tqdm

    lines = [f"{'scene':<13} {'actuators':<24} {'tau_max Nm':>10} {'frames':>6} {'lockstep f/s':>12} "
             f"{'joint range deg':>16} {'contrast':>8}  picture"]
    for scene in tqdm(SCENE_BUILDERS, desc="scenes", unit="scene"):
        sim = dataclasses.replace(config.sim, scene=scene, clock="lockstep")
        for_scene = dataclasses.replace(config, sim=sim)
        run = preview_run(for_scene, PREVIEW_SECONDS, keep=12)
        path = out_dir / f"sim_{scene}.png"
        cv2.imwrite(str(path), contact_sheet(run))
        world = make_world(sim, LockstepClock())
        frame = target_frame(for_scene, parse_pose(DEMO_POSES[scene], world.set_pose))
        cv2.imwrite(str(out_dir / f"target_{scene}.png"), frame.color)
        cv2.imwrite(str(out_dir / f"target_{scene}_binary.png"),
                    frame_target_mask(for_scene, frame) * np.uint8(255))
        span = np.degrees(run.angles.max(axis=0) - run.angles.min(axis=0))
        lines.append(f"{scene:<13} {','.join(world.actuator_models):<24} "
                     f"{','.join(f'{t:.2f}' for t in run.tau_max):>10} {run.total_frames:>6} "
                     f"{run.fps_wall:>12.0f} {','.join(f'{s:.0f}' for s in span):>16} "
                     f"{object_contrast(run):>8.0f}  {path}")
    return lines


# --- the whole job on the simulated rod ------------------------------------------------------------------
HORIZON = 10


@dataclass(frozen=True)
class RodJobOptions:
    """record_minutes: the recording (the paper's 6 minutes, 10,800 frames). train_minutes: training time box,
    so the whole demo stays within 20 minutes on a 2-core machine. control_seconds: loop time toward each
    target. eval_episodes: episodes per setting of the short evaluation."""

    record_minutes: float = 6.0
    train_minutes: float = 12.0
    control_seconds: float = 10.0
    eval_episodes: int = 2


class DemoError(DnctlError, RuntimeError):
    """A demo stage failed; the message names the stage and what it printed (`dnctl: error: ...`)."""


def write_config(config, path: Path) -> None:
    """``config`` (daemon.config.Config) as a TOML file every demo process reads."""
    from daemon.config import to_table
    from tools.cmd_config import render_toml
    path.write_text(render_toml(to_table(config)))


def dnctl(config_path: Path, *args: str) -> str:
    """Run one dnctl command in this process (the same code as a user's command line); its stdout."""
    import contextlib
    import io

    from tools.cli import main
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        status = main([args[0], "--config", str(config_path), *args[1:]])
    output = buffer.getvalue()
    print(output, end="", flush=True)
    if status != 0:
        raise DemoError(f"`dnctl {' '.join(args)}` failed with status {status}:\n{output}")
    return output


def rod_job(config, out_dir: Path, options: RodJobOptions = RodJobOptions()) -> list[str]:
    """Daemon, record, train, load, set targets, control, stop; then a short evaluation. See the docstring."""
    import dataclasses
    import json

    import cv2
    import numpy as np

    from tools.client import Client, Telemetry
    from tools.cmd_eval import EvalOptions, evaluate
    from tools.eval_scenes import TARGETS, render_target, scene_config
    from tools.control_run import control_figure, follow_control, summarise, summary_line

    job = (out_dir / "rod").absolute()
    for sub in ("data", "models", "train", "eval"):  # run/ is made by the daemon (mode 0700)
        (job / sub).mkdir(parents=True, exist_ok=True)
    config = dataclasses.replace(
        config, sim=dataclasses.replace(config.sim, scene="rod", clock="lockstep"),
        camera=dataclasses.replace(config.camera, type="sim"), motors=dataclasses.replace(config.motors, type="sim"),
        daemon=dataclasses.replace(config.daemon, runtime_dir=str(job / "run"), state_dir=str(job / "data"),
                                   command_endpoint="", telemetry_endpoint=""),
        # One fixed excitation (seed 0 unless one is configured): every run sends the same random torques.
        # The rod's state when recording starts depends on how long the daemon idled, so the data (and the
        # training's epochs) vary a little between runs (docs/simulation.md, Determinism).
        record=dataclasses.replace(config.record, seed=max(config.record.seed, 0)))
    config_path = job / "dnctl.toml"
    write_config(config, config_path)
    model = job / "models" / f"rod_T{HORIZON}.pt"
    times = {}
    began = time.monotonic()
    # the daemon's log goes to its own file: its lines would interleave with the demo's progress
    with DaemonProcess(config_path, job / "daemon.log"):
        print("demo: recording", flush=True)
        dataset = dnctl(config_path, "record", "--minutes", str(options.record_minutes), "--out",
                        str(job / "data")).strip().splitlines()[-1]
        times["record"] = time.monotonic() - began
        print("demo: training", flush=True)
        dnctl(config_path, "train", dataset, "--horizon", str(HORIZON), "--out", str(model), "--report",
              str(job / "train"), "--max-minutes", str(options.train_minutes), "--checkpoint", str(job / "train.ckpt"))
        times["train"] = time.monotonic() - began - times["record"]
        dnctl(config_path, "load-model", str(model))
        targets = []
        for target in TARGETS["rod"]:
            path = job / f"target_{target.name}.png"
            cv2.imwrite(str(path), render_target(scene_config(config, "rod", 0), target) * np.uint8(255))
            targets.append((target.name, path))
        print("demo: control", flush=True)
        runs = []
        with Telemetry.from_config(config) as telemetry:
            time.sleep(0.3)  # the subscription reaches the daemon before the first target
            for name, path in targets:
                dnctl(config_path, "set-target", str(path))
                runs.append((name, follow_control(telemetry, options.control_seconds, config.daemon.rate_hz)))
        dnctl(config_path, "stop")
        with Client.from_config(config) as client:
            status = client.status()
    times["control"] = time.monotonic() - began - times["record"] - times["train"]
    control_figure(job / "control.png", runs, status.tau_max, HORIZON,
                   "CONTROL on the simulated rod through the daemon (telemetry)")
    print("demo: evaluation (short)", flush=True)
    summary = evaluate(config, EvalOptions(scenes=("rod",), horizons=(HORIZON,), methods=("mixed",),
                                           episodes=options.eval_episodes, seconds=options.control_seconds,
                                           models=str(job / "models"), out=str(job / "eval")))
    times["eval"] = time.monotonic() - began - sum(times.values())
    metrics_path = job / "train" / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
    weights = "".join(f" (weights {m.weights_sha256[:12]})" for m in summary.models)  # the one model evaluated
    lines = [f"dataset   {dataset}", f"model     {model}{weights}"]
    held = metrics.get("held_out") or {}
    if held:
        lines.append(f"training  {metrics.get('epochs')} epochs in {metrics.get('training_seconds', 0):.0f} s "
                     f"({metrics.get('stopped_because')}); held-out chamfer {held['chamfer_mean']:.0f} px vs "
                     f"copy-current {held['copy_mean']:.0f} px ({held['gain_over_copy']:.0%} lower; "
                     f"{metrics.get('held_out_note', 'selection set')})")
    lines += [summary_line(f"target {name}", summarise(run)) for name, run in runs]
    for name, entry in summary.scenes["rod"].items():
        result = entry.horizons[HORIZON]["mixed"]
        lines.append(f"eval {name} ({entry.description}): Rate(th10 = {entry.th10:.0f} px) Mixed "
                     f"{result.rate_th10:.2f} vs No Optimization {entry.no_optimization.rate_th10:.2f}, "
                     f"{options.eval_episodes} episodes of {options.control_seconds:g} s")
    lines.append(f"daemon    overruns {status.overruns}, final mode {status.mode.value}")
    lines.append("time      " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()))
    pictures = [job / "control.png", job / "eval" / "rate_rod.png", job / "eval" / "episode_rod_A1.png",
                *sorted((job / "train").glob("*.png"))]
    lines += [f"picture   {p}" for p in pictures if p.exists()]
    (job / "report.md").write_text("# dnctl demo: the simulated rod\n\n" + "\n".join(f"- {l}" for l in lines)
                                   + "\n\n" + "\n".join(f"![{p.name}]({p.relative_to(job)})" for p in pictures
                                                          if p.exists()) + "\n")
    return lines


# (title, step): run in this order by `dnctl demo`.
DEMO_STEPS = (
    ("the simulated scenes under random torque", scene_previews),
    ("the whole job on the simulated rod: daemon, record, train, control", rod_job),
)


def demo(args) -> int:
    from tools.cli import load_config_from
    config = load_config_from(args)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    report = []
    options = RodJobOptions(record_minutes=args.record_minutes, train_minutes=args.train_minutes,
                            control_seconds=args.control_seconds, eval_episodes=args.eval_episodes)
    for title, step in DEMO_STEPS:
        print(f"demo: {title}", flush=True)
        report.append(f"== {title}")
        report.extend(step(config, out_dir, options))
    print("\n".join(report))
    print(f"demo: done in {time.monotonic() - started:.0f} s; pictures in {out_dir}/")
    return 0


def register(subparsers, common) -> None:
    p = subparsers.add_parser("demo", parents=[common], help="run the demo on the simulated robot, write pictures")
    p.add_argument("--out", default="demo-out", metavar="DIR", help="where the pictures go (default demo-out)")
    defaults = RodJobOptions()
    p.add_argument("--record-minutes", type=positive_float, default=defaults.record_minutes,
                   help=f"rod recording length (default {defaults.record_minutes:g}, the paper's 10,800 frames)")
    p.add_argument("--train-minutes", type=positive_float, default=defaults.train_minutes,
                   help=f"training time box (default {defaults.train_minutes:g})")
    p.add_argument("--control-seconds", type=positive_float, default=defaults.control_seconds,
                   help=f"control toward each target, loop seconds (default {defaults.control_seconds:g})")
    p.add_argument("--eval-episodes", type=positive_int, default=defaults.eval_episodes,
                   help=f"episodes per setting of the short evaluation (default {defaults.eval_episodes})")
    p.set_defaults(run=demo)
