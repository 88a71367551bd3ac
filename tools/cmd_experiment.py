"""``dnctl experiment``: the paper's control experiments (its Figs. 8 and 10) through the daemon, on the real
robot as in simulation.

For one target: No Optimization episodes (random torque exactly as recorded: `record` for the episode's
length), then for every model (a horizon T each) and initialiser, episodes of CONTROL toward the target
(`load_model` with that method, `set_target`, `stop`), each from rest: before every episode the daemon
idles with torque off for ``--settle-s`` seconds of loop time. Every CONTROL episode is a
`dnctl control-report` directory and every No Optimization episode a recording, so `dnctl rate-report`
reads them too. The Rate(th) curves pool each setting's episodes (th10 from No Optimization's frames).

Writes DIR/baseline/ (recordings), DIR/runs/<model>-<method>-<e>/ (control reports), DIR/rate.png (a panel
per model, a curve per method and No Optimization's), DIR/rate.json and DIR/table.md.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from drivers.errors import DnctlError
from tools.argtypes import positive_float, positive_int

SILENCE_S = 5.0


class ExperimentError(DnctlError):
    """The experiment cannot go on: the daemon refused a step or left the expected mode."""


@dataclass(frozen=True)
class SettingRate:
    """One model and method against No Optimization, its episodes pooled (see tools.rate_metrics)."""

    model: str
    horizon: int
    method: str
    episodes: int
    frames: int
    rate_th10: float
    chamfer_median: float
    largest_shortfall: float
    shortfall_at_px: float
    ended_early: int


def _names(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def register(subparsers, common) -> None:
    from model.config import PLANNER_METHODS

    help_text = ("the paper's control experiments through the daemon (hardware or sim): episodes from rest "
                 "per model and initialiser against No Optimization; Rate(th) curves")
    parser = subparsers.add_parser("experiment", parents=[common], help=help_text, description=help_text)
    parser.add_argument("--target", required=True, metavar="T.png", help="the target image (as set-target takes)")
    parser.add_argument("--models", required=True, metavar="M.pt,...", help="exported models, comma-separated "
                        "(one per horizon T)")
    parser.add_argument("--methods", default=",".join(PLANNER_METHODS),
                        help=f"initialisers, comma-separated (default {','.join(PLANNER_METHODS)})")
    parser.add_argument("--episodes", type=positive_int, default=5, help="episodes per setting (default 5)")
    parser.add_argument("--seconds", type=positive_float, default=10.0, help="loop seconds per episode (default 10)")
    parser.add_argument("--settle-s", type=positive_float, default=5.0,
                        help="loop seconds with torque off before each episode, so it starts from rest (default 5)")
    parser.add_argument("--out", required=True, metavar="DIR", help="where the episodes and figures go")
    parser.set_defaults(run=experiment)


class Daemon:
    """The steps of an experiment, as requests to the daemon. client: tools.client.Client; telemetry:
    tools.client.Telemetry subscribed to every topic."""

    def __init__(self, client, telemetry):
        self.client, self.telemetry = client, telemetry

    def settle(self, seconds: float) -> None:
        """Wait in IDLE (torque off) for ``seconds`` of loop time: the object comes to rest."""
        begun = None
        while True:
            status = self.client.call("status")
            if status["mode"] != "IDLE":
                raise ExperimentError(f"the daemon left IDLE for {status['mode']} between episodes"
                                      + (f": {status['fault']}" if status["fault"] else " (another client?)"))
            begun = status["time"] if begun is None else begun
            if status["time"] - begun >= seconds:
                return
            time.sleep(0.05)

    def no_optimization(self, seconds: float, out_dir: Path) -> str:
        """One No Optimization episode: a recording of ``seconds`` into ``out_dir``; its path."""
        from tools.cmd_daemon import _follow_recording, _start_recording

        out_dir.mkdir(parents=True, exist_ok=True)
        path, _ = _start_recording(self.client, seconds / 60.0, str(out_dir.absolute()))
        done = _follow_recording(self.client, self.telemetry, path, _NoBar())
        if not done or not done.complete:
            raise ExperimentError(f"the No Optimization episode {path} ended early: "
                                  f"{(done.fault if done else '') or 'see dnctl dataset info'}")
        return path

    def control(self, png: bytes, seconds: float, setting, out_dir: Path):
        """One CONTROL episode toward the target: set it, follow ``seconds``, stop; its RunSummary."""
        from tools.control_run import ControlFollower, checked, follow, save_run

        follower = ControlFollower(seconds)
        if not self.client.call("set_target", png=png)["control"]:
            raise ExperimentError("the target was stored but control did not start: `dnctl status` says why")
        follower.switch_no_later_than(self.client.call("status")["cycle"])
        follow(self.telemetry, follower, silence_s=SILENCE_S)
        self.client.call("stop")
        return save_run(out_dir, checked(follower.run), setting)


class _NoBar:
    """What _follow_recording updates, for an episode that shows no bar of its own."""

    n = 0

    def update(self, k):
        self.n += k

    def set_postfix(self, refresh=True, **_):
        pass


def rate_figure(path: Path, per_model: dict, baseline, threshold: float) -> None:
    """per_model: label -> {method: chamfers}. A panel per model, a curve per method and No Optimization's."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from tools.rate_metrics import draw_rates, rate

    every = [baseline] + [c for methods in per_model.values() for c in methods.values()]
    grid = np.linspace(0.0, float(max(c.max() for c in every)) * 1.02 + 1e-9, 400)
    figure, axes = plt.subplots(1, len(per_model), figsize=(4.4 * len(per_model), 3.6), squeeze=False)
    for axis, (label, methods) in zip(axes[0], per_model.items()):
        draw_rates(axis, grid, {m: rate(c, grid) for m, c in methods.items()}, rate(baseline, grid), threshold, label)
    axes[0][0].legend(fontsize=7, loc="lower right")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _episodes(args, daemon: Daemon, models, methods, png: bytes, out: Path) -> tuple[list, dict]:
    """Run every episode: (No Optimization recordings, {(model, method): [(run_dir, RunSummary)]})."""
    from tqdm import tqdm

    from tools.control_run import RunSetting

    episodes = args.episodes
    baseline_paths, runs = [], {}
    with tqdm(total=episodes * (1 + len(models) * len(methods)), desc="episodes", unit="ep", file=sys.stderr,
              dynamic_ncols=True) as bar:
        for e in range(episodes):
            bar.set_postfix_str(f"No Optimization {e + 1}/{episodes}", refresh=False)
            daemon.settle(args.settle_s)
            baseline_paths.append(daemon.no_optimization(args.seconds, out / "baseline"))
            bar.update(1)
        for model in models:
            for method in methods:
                daemon.client.call("load_model", path=str(model), method=method)
                setting = RunSetting.from_status(daemon.client.call("status"), str(Path(args.target).absolute()),
                                                 args.seconds)
                for e in range(episodes):
                    bar.set_postfix_str(f"{model.stem} {method} {e + 1}/{episodes}", refresh=False)
                    daemon.settle(args.settle_s)
                    run_dir = out / "runs" / f"{model.stem}-{method}-{e}"
                    runs.setdefault((model, method), []).append(
                        (run_dir, daemon.control(png, args.seconds, setting, run_dir)))
                    bar.update(1)
    return baseline_paths, runs


def _write_rates(args, out: Path, baseline_paths: list, runs: dict, horizons: dict) -> list[str]:
    """rate.png, rate.json and table.md from the episodes; the table's lines."""
    import numpy as np

    from tools.cmd_rate_report import baseline_chamfers, run_chamfers
    from tools.rate_metrics import ABOVE_TOLERANCE, largest_shortfall, rate, th10

    first_run = next(iter(runs.values()))[0][0]
    baseline = baseline_chamfers(baseline_paths, run_chamfers(first_run)[1])
    threshold = th10(baseline)
    rates, per_model = [], {}
    for (model, method), episodes_run in runs.items():
        chamfers = np.concatenate([run_chamfers(run_dir)[0] for run_dir, _ in episodes_run])
        shortfall, at = largest_shortfall(chamfers, baseline)
        rates.append(SettingRate(model.stem, horizons[model], method, len(episodes_run), int(chamfers.size),
                                 float(rate(chamfers, np.array([threshold]))[0]), float(np.median(chamfers)),
                                 shortfall, at, sum(1 for _, summary in episodes_run if summary.ended)))
        per_model.setdefault(f"{model.stem} (T = {horizons[model]})", {})[method] = chamfers
    rate_figure(out / "rate.png", per_model, baseline, threshold)
    document = {"target_png": str(Path(args.target).absolute()), "th10": threshold, "episodes": args.episodes,
                "seconds": args.seconds, "settle_s": args.settle_s, "baseline": baseline_paths,
                "baseline_frames": int(baseline.size), "settings": [asdict(r) for r in rates]}
    (out / "rate.json").write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    lines = [f"th10 = {threshold:.0f} px (No Optimization, {args.episodes} episodes of {args.seconds:g} s)", "",
             "| model | T | method | Rate(th10) | median chamfer (px) | below No Optimization's | ended early |",
             "|---|---|---|---|---|---|---|"]
    for r in rates:
        below = ("nowhere" if r.largest_shortfall <= ABOVE_TOLERANCE + 1e-9
                 else f"by {r.largest_shortfall:.3f} at {r.shortfall_at_px:.0f} px")
        lines.append(f"| {r.model} | {r.horizon} | {r.method} | {r.rate_th10:.2f} | {r.chamfer_median:.0f} | "
                     f"{below} | {r.ended_early} |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    return lines


def experiment(args) -> int:
    from model.config import PLANNER_METHODS
    from model.loading import read_metadata
    from tools.cli import load_config_from
    from tools.client import Client, Telemetry

    methods = _names(args.methods)
    unknown = [m for m in methods if m not in PLANNER_METHODS]
    if unknown or not methods:
        raise ExperimentError(f"--methods: {unknown[0] if unknown else '(none)'} is not one of "
                              f"{', '.join(PLANNER_METHODS)}")
    models = [Path(m).absolute() for m in _names(args.models)]
    if not models:
        raise ExperimentError("--models: no model named")
    if len({m.stem for m in models}) != len(models):
        raise ExperimentError("--models: two models have the same file name; rename one")
    horizons = {m: read_metadata(m).horizon for m in models}  # a bad file fails before any episode
    png = Path(args.target).read_bytes()
    out = Path(args.out)
    config = load_config_from(args)
    with Client.from_config(config) as client, Telemetry.from_config(config) as telemetry:
        status = client.call("status")
        if status["mode"] != "IDLE":
            raise ExperimentError(f"the daemon is in {status['mode']}: the experiment starts from IDLE "
                                  "(`dnctl stop`, or `dnctl reset-fault` after a fault)")
        time.sleep(0.3)  # the subscription reaches the daemon before the first episode
        try:
            baseline_paths, runs = _episodes(args, Daemon(client, telemetry), models, methods, png, out)
        except BaseException:
            client.call("stop")  # an interrupted or refused episode leaves the motors torque-off (IDLE)
            raise
    lines = _write_rates(args, out, baseline_paths, runs, horizons)
    print("\n".join(lines), file=sys.stderr)
    print(out / "rate.png")
    return 0
