"""``dnctl experiment``: the paper's control experiments (its Figs. 8 and 11) through the daemon, on the real
robot as in simulation (docs/method.md).

For one target, in rounds: a No Optimization episode (random torque exactly as recorded: `record` for the
episode's length), then for every model (a horizon T each) and initialiser a CONTROL episode toward the
target (`load_model` with that method, `set_target`, `stop`), each from rest (DaemonSteps.settle). Every
CONTROL episode is a `dnctl control-report` directory and every No Optimization episode a recording, so
`dnctl rate-report` reads them too. The Rate(th) curves pool each setting's episodes (th10 from No
Optimization's frames). Anything unexpected stops the experiment with torque off.

Writes DIR/baseline/ (recordings), DIR/runs/<model>-<method>-<e>/ (control reports), DIR/rate.png (a panel
per model, a curve per method and No Optimization's), DIR/rate.json and DIR/table.md.
"""
from __future__ import annotations

import contextlib
import json
import signal
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Optional

from drivers.errors import DnctlError
from tools.argtypes import comma_names, positive_float, positive_int
from tools.control_run import sigint_deferred

if TYPE_CHECKING:  # tools.rate_metrics imports numpy: `dnctl --help` stays quick
    from tools.rate_metrics import RateFigures
    from tools.replies import LoadModelReply
    from tools.status_reply import StatusReply

SILENCE_S = 5.0


class ExperimentError(DnctlError):
    """The experiment cannot go on: the daemon refused a step or left the expected mode."""


@dataclass(frozen=True, kw_only=True)
class SettingRate:
    """One model and method against No Optimization, its episodes pooled (see tools.rate_metrics)."""

    model: str
    horizon: int
    method: str
    episodes: int
    figures: RateFigures

    def to_json(self) -> dict:
        """rate.json's entry: the setting, then its figures (one flat map)."""
        data = asdict(self)
        figures = data.pop("figures")
        return {**data, **figures}


def register(subparsers, common) -> None:
    from model.config import PLANNER_METHODS

    help_text = ("the paper's control experiments through the daemon (hardware or sim): episodes from rest "
                 "per model and initialiser against No Optimization; Rate(th) curves")
    parser = subparsers.add_parser("experiment", parents=[common], help=help_text)
    parser.add_argument("--target", required=True, metavar="T.png", help="the target image (as set-target takes)")
    parser.add_argument("--models", required=True, metavar="M.pt,...", help="exported models, comma-separated "
                        "(one per horizon T)")
    parser.add_argument("--methods", default=",".join(PLANNER_METHODS),
                        help=f"initialisers, comma-separated (default {','.join(PLANNER_METHODS)})")
    parser.add_argument("--episodes", type=positive_int, default=5, help="episodes per setting (default 5)")
    parser.add_argument("--seconds", type=positive_float, default=10.0, help="loop seconds per episode (default 10)")
    parser.add_argument("--settle-s", type=positive_float, default=5.0,
                        help="before each episode, at least this many loop seconds with torque off, and until "
                        "the joints are still: it starts from rest (default 5)")
    parser.add_argument("--out", required=True, metavar="DIR", help="where the episodes and figures go")
    parser.set_defaults(run=experiment)


REST_RAD_S = 0.05    # every joint slower than this ...
REST_HOLD_S = 1.0    # ... for this long (loop time): the object is at rest
REST_LIMIT_S = 60.0  # beyond --settle-s: an object that never comes to rest stops the experiment


def _named(path: str, method: Optional[str], weights: Optional[str]) -> str:
    """A loaded model as the messages name it: path, initialiser and the first 12 digits of its weights."""
    return f"{path} ({method}, weights {weights[:12] if weights else 'unknown'})"


class DaemonSteps:
    """The steps of an experiment, as requests to the daemon. client: tools.client.Client; telemetry:
    tools.client.Telemetry subscribed to every topic. The daemon must stay the one the experiment began
    with (its pid) and keep the model the experiment loaded: anything else stops the experiment."""

    def __init__(self, client, telemetry):
        self.client, self.telemetry = client, telemetry
        status = client.status()
        self.pid, self.rate_hz = status.pid, float(status.rate_hz)
        self.model = None  # (path, method, weights digest) of the model loaded last
        # From asking for an episode's recording or target until its stop: what an interrupted or failed
        # experiment must stop. Outside it the daemon's RECORD or CONTROL is another client's.
        self.episode_running = False

    def _start_episode(self, start: Callable[[], object]) -> object:
        """``start()`` (the request that starts an episode) with ``episode_running`` set; a refusal, or a
        target stored without control starting (another client's RECORD came first), leaves it unset: the
        daemon runs nothing of ours."""
        from tools.client import CommandFailed
        from tools.control_run import ControlRunError

        self.episode_running = True
        try:
            return start()
        except (CommandFailed, ControlRunError):
            self.episode_running = False
            raise

    def _stop_episode(self) -> None:
        self.client.call("stop")
        self.episode_running = False

    def _checked_status(self) -> StatusReply:
        status = self.client.status()
        if status.pid != self.pid:
            raise ExperimentError(f"the daemon restarted (pid {self.pid} -> {status.pid}) during the experiment")
        model = status.model
        # the digest too: another file loaded from the same path is another model
        if self.model is not None and (model is None or (model.path, model.method, model.weights_sha256) != self.model):
            now = "none" if model is None else _named(model.path, model.method, model.weights_sha256)
            raise ExperimentError(f"the loaded model changed to {now} during the experiment (another client?); "
                                  f"it had loaded {_named(*self.model)}")
        return status

    def load(self, model: Path, method: str) -> LoadModelReply:
        """load_model with ``method``; the reply. Warns about a model of other perception settings or one
        that predicts worse than copying."""
        result = self.client.load_model(str(model), method=method)
        self.model = (str(model), method, result.model.weights_sha256)
        if result.perception_matches is False:
            print(f"warning: {model.name} was trained with other perception settings than the daemon's",
                  file=sys.stderr)
        if result.beats_copy is False:
            print(f"warning: {model.name} predicts its held-out images worse than copying the current image",
                  file=sys.stderr)
        return result

    def settle(self, seconds: float) -> None:
        """Wait in IDLE (torque off) at least ``seconds`` of loop time, and until every joint has turned
        slower than REST_RAD_S for REST_HOLD_S: the episode starts from rest."""
        from daemon.loop_values import Mode

        begun = still_since = None
        while True:
            status = self._checked_status()
            if status.mode is not Mode.IDLE:
                raise ExperimentError(f"the daemon left IDLE for {status.mode.value} between episodes"
                                      + (f": {status.fault}" if status.fault else " (another client?)"))
            now = status.time
            begun = now if begun is None else begun
            velocity = None if status.joint is None else list(status.joint.velocity)
            still = velocity is not None and max(abs(v) for v in velocity) < REST_RAD_S
            still_since = (still_since if still_since is not None else now) if still else None
            if now - begun >= seconds and still_since is not None and now - still_since >= REST_HOLD_S:
                return
            if now - begun > seconds + REST_LIMIT_S:
                raise ExperimentError(f"the object did not come to rest within {seconds + REST_LIMIT_S:g} s "
                                      f"(joint velocity {velocity} rad/s): check the set-up")
            time.sleep(0.05)

    def no_optimization(self, seconds: float, out_dir: Path) -> str:
        """One No Optimization episode: a recording of ``seconds`` into ``out_dir``; its path."""
        from tqdm import tqdm

        from tools.recording_client import follow_recording, start_recording

        # The daemon makes out_dir (it may run as another user: a directory of ours could be closed to it).
        path, _ = self._start_episode(lambda: start_recording(self.client, seconds / 60.0, str(out_dir.absolute())))
        with tqdm(disable=True) as no_bar:  # the experiment's own bar counts episodes
            done = follow_recording(self.client, self.telemetry, path, no_bar)
        self.episode_running = False  # the recording ended (it stops itself)
        if not done or not done.complete:
            raise ExperimentError(f"the No Optimization episode {path} is incomplete (ended early or not all "
                                  "written): "
                                  f"{(done.fault if done else '') or 'see dnctl dataset info'}")
        return path

    def control(self, png: bytes, seconds: float, setting, out_dir: Path, title: str) -> bool:
        """One CONTROL episode toward the target: set it, follow ``seconds``, stop; written as `dnctl
        control-report` writes a run (its figure titled ``title``). An episode that ends early stops the
        experiment. Returns whether a Ctrl-C, SIGTERM or SIGHUP came while the files were written (they
        were finished first; the caller stops the experiment after counting the episode)."""
        from tools.control_run import ControlFollower, checked, control_figure, follow, save_run, switch_target

        self._checked_status()
        follower = ControlFollower(seconds, self.rate_hz)
        self._start_episode(lambda: switch_target(self.client, follower, png))
        follow(self.telemetry, follower, silence_s=SILENCE_S)
        self._stop_episode()
        if follower.run.ended:
            raise ExperimentError(f"a CONTROL episode ended early: {follower.run.ended}")
        run = checked(follower.run)
        # The episode's files are whole, or the episode is not there.
        with sigint_deferred(signal.SIGTERM, signal.SIGHUP) as came:
            save_run(out_dir, run, setting)
            control_figure(out_dir / "control.png", [("target", run)], setting.tau_max, setting.horizon, title)
        return bool(came)


def rate_figure(path: Path, per_model: dict, baseline, threshold: float, title: str) -> None:
    """per_model: label -> {method: chamfers}. A panel per model, a curve per method and No Optimization's;
    ``title`` names the target and the episodes."""
    from model.plotting import headless_pyplot
    plt = headless_pyplot()

    from tools.eval_methods import METHODS, method_colors
    from tools.rate_metrics import draw_rates

    figure, axes = plt.subplots(1, len(per_model), figsize=(4.6 * len(per_model), 3.9), squeeze=False,
                                layout="constrained")
    for axis, (label, methods) in zip(axes[0], per_model.items()):
        draw_rates(axis, {METHODS[m].label: c for m, c in methods.items()}, baseline, threshold, label,
                   colors=method_colors())
    figure.suptitle(title, fontsize=10)
    figure.savefig(path, dpi=110)
    plt.close(figure)


@dataclass
class Finished:
    """The episodes finished so far, their files whole: No Optimization recordings (paths) and CONTROL runs
    by (model, method). Filled as the experiment goes, so that one that stops still says what it has."""

    baseline: list[str] = field(default_factory=list)
    runs: dict[tuple[Path, str], list[Path]] = field(default_factory=dict)

    def describe(self, out: Path) -> str:
        controlled = sum(len(dirs) for dirs in self.runs.values())
        if not self.baseline and not controlled:
            return "the experiment stopped before it finished an episode"
        return (f"the experiment stopped after {len(self.baseline)} No Optimization and {controlled} CONTROL "
                f"episodes, finished in {out} (baseline/, runs/; `dnctl rate-report` reads them; an episode "
                "cut short may have left a directory of its own there)")


def _episodes(args, daemon: DaemonSteps, models, methods, png: bytes, out: Path, finished: Finished) -> None:
    """Run every episode, in rounds (round e: No Optimization, then every model and initialiser), so that a
    slow drift of the set-up (light, motor temperature) falls on every setting alike, into ``finished``."""
    from tqdm import tqdm

    from tools.control_run import RunSetting
    from tools.eval_methods import METHODS

    episodes = args.episodes
    for model in models:  # every model checked against the hardware before any episode
        daemon.load(model, methods[0])
    # Ours (the CONTROL runs are written into it); the daemon makes baseline/ inside, so under systemd it
    # must be the daemon's group's too (docs/install.md), as the first recording's refusal would say.
    out.mkdir(parents=True, exist_ok=True)
    baseline_paths, runs = finished.baseline, finished.runs
    with tqdm(total=episodes * (1 + len(models) * len(methods)), desc="episodes", unit="ep", file=sys.stderr,
              dynamic_ncols=True) as bar:
        for e in range(episodes):
            bar.set_postfix_str(f"round {e + 1}/{episodes}: No Optimization", refresh=False)
            daemon.settle(args.settle_s)
            baseline_paths.append(daemon.no_optimization(args.seconds, out / "baseline"))
            bar.update(1)
            for model in models:
                for method in methods:
                    bar.set_postfix_str(f"round {e + 1}/{episodes}: {model.stem} {method}", refresh=False)
                    daemon.load(model, method)
                    setting = RunSetting.from_status(daemon.client.status(),
                                                     str(Path(args.target).absolute()), args.seconds)
                    daemon.settle(args.settle_s)
                    run_dir = out / "runs" / f"{model.stem}-{method}-{e}"
                    title = (f"{model.stem} (T = {setting.horizon}), {METHODS[method].label}, toward "
                             f"{Path(args.target).name}, episode {e + 1} of {episodes}")
                    interrupted = daemon.control(png, args.seconds, setting, run_dir, title)
                    runs.setdefault((model, method), []).append(run_dir)
                    bar.update(1)
                    if interrupted:
                        raise KeyboardInterrupt


def _same_seeds(recordings) -> bool:
    """Whether two of the No Optimization recordings drew the same random torque (record.seed fixed)."""
    from model.dataset import open_dataset

    seeds = [open_dataset(path, repair=False, verify=False).metadata.seed for path in recordings]
    return len(set(seeds)) < len(seeds)


def _write_rates(args, out: Path, baseline_paths: list, runs: dict, horizons: dict) -> list[str]:
    """rate.png, rate.json and table.md from the episodes; the table's lines."""
    import numpy as np

    from tools.control_run import run_chamfers
    from tools.rate_metrics import rate_figures, recording_chamfers, th10, within_tolerance

    measured = {setting: [run_chamfers(run_dir) for run_dir in dirs] for setting, dirs in runs.items()}
    target = next(iter(measured.values()))[0][1]
    baseline = recording_chamfers(baseline_paths, target)
    threshold = th10(baseline)
    rates, per_model = [], {}
    for (model, method), episodes_run in measured.items():
        chamfers = np.concatenate([chamfers for chamfers, _ in episodes_run])
        rates.append(SettingRate(model=model.stem, horizon=horizons[model], method=method,
                                 episodes=len(episodes_run), figures=rate_figures(chamfers, baseline, threshold)))
        per_model.setdefault(f"{model.stem} (T = {horizons[model]})", {})[method] = chamfers
    rate_figure(out / "rate.png", per_model, baseline, threshold,
                f"target {Path(args.target).name}: {args.episodes} episodes of {args.seconds:g} s per setting "
                f"(No Optimization: {baseline.size} frames)")
    document = {"target_png": str(Path(args.target).absolute()), "th10": threshold, "episodes": args.episodes,
                "seconds": args.seconds, "settle_s": args.settle_s, "baseline": baseline_paths,
                "baseline_frames": int(baseline.size), "settings": [r.to_json() for r in rates]}
    (out / "rate.json").write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    lines = [f"th10 = {threshold:.0f} px (No Optimization, {args.episodes} episodes of {args.seconds:g} s)", "",
             "| model | T | method | Rate(th10) | median chamfer (px) | below No Optimization's |",
             "|---|---|---|---|---|---|"]
    for setting in rates:
        r = setting.figures
        below = ("nowhere" if within_tolerance(r.largest_shortfall)
                 else f"by {r.largest_shortfall:.3f} at {r.shortfall_at_px:.0f} px")
        lines.append(f"| {setting.model} | {setting.horizon} | {setting.method} | {r.rate_th10:.2f} | "
                     f"{r.chamfer_median:.0f} | {below} |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    return lines


@contextlib.contextmanager
def _signals_interrupt():
    """SIGTERM and SIGHUP (a closed terminal, an ssh session gone) raise KeyboardInterrupt as Ctrl-C does,
    so that the experiment stops the daemon's CONTROL before it ends."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt
    previous = {s: signal.signal(s, interrupt) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _stop(client) -> None:
    """Send `stop`; when the daemon cannot take it, say what that means for the motors (the original error
    is what the user sees)."""
    try:
        client.call("stop")
    except DnctlError as error:
        print(f"warning: could not stop the daemon ({error}): a daemon that still runs keeps controlling the "
              "motors: `dnctl stop`, or `sudo systemctl stop dnctl`; a dead daemon's motors stop within "
              "motors.watchdog_ms (Bus Watchdog) and the unit's ExecStopPost turns their torque off",
              file=sys.stderr)


def experiment(args) -> int:
    from daemon.loop_values import Mode
    from model.config import PLANNER_METHODS
    from model.loading import read_metadata
    from tools.cli import load_client_config
    from tools.client import Client, Telemetry

    methods = comma_names(args.methods)
    unknown = [m for m in methods if m not in PLANNER_METHODS]
    if unknown or not methods:
        raise ExperimentError(f"--methods: {unknown[0] if unknown else '(none)'} is not one of "
                              f"{', '.join(PLANNER_METHODS)}")
    models = [Path(m).absolute() for m in comma_names(args.models)]
    if not models:
        raise ExperimentError("--models: no model named")
    if len({m.stem for m in models}) != len(models):
        raise ExperimentError("--models: two models have the same file name; rename one")
    horizons = {m: read_metadata(m).horizon for m in models}  # a bad file fails before any episode
    png = Path(args.target).read_bytes()
    out = Path(args.out)
    if any(out.glob("baseline/*")) or any(out.glob("runs/*")):  # a rate over two experiments would mix them
        raise ExperimentError(f"{out} already holds an experiment's episodes: give another --out (or remove "
                              "its baseline/ and runs/)")
    config = load_client_config(args)
    with Client.from_config(config) as client, Telemetry.from_config(config) as telemetry:
        status = client.status()
        if status.mode is not Mode.IDLE:
            raise ExperimentError(f"the daemon is in {status.mode.value}: the experiment starts from IDLE "
                                  "(`dnctl stop`, or `dnctl reset-fault` after a fault)")
        time.sleep(0.3)  # the subscription reaches the daemon before the first episode
        finished = Finished()
        with _signals_interrupt():
            steps = DaemonSteps(client, telemetry)
            try:
                _episodes(args, steps, models, methods, png, out, finished)
            except BaseException:
                if steps.episode_running:  # ours, refused, failed or interrupted: torque off (IDLE)
                    with sigint_deferred(signal.SIGTERM, signal.SIGHUP):
                        _stop(client)
                print(finished.describe(out), file=sys.stderr)
                raise
    baseline_paths, runs = finished.baseline, finished.runs
    if _same_seeds(baseline_paths):
        print("warning: the No Optimization episodes drew the same random torque (the daemon's record.seed is "
              "fixed; -1 draws a fresh one per recording)", file=sys.stderr)
    lines = _write_rates(args, out, baseline_paths, runs, horizons)
    print("\n".join(lines), file=sys.stderr)
    print(out / "rate.png")
    return 0
