"""A CONTROL run as the daemon's telemetry shows it: followed, summed up, saved and drawn.

`dnctl control-report` and the demo use it. A run (ControlRun) is one stretch of CONTROL: the `cycle`
messages as received (docs/protocol.md) and the decoded `image` messages, from a start until the asked loop
time has passed or the run ended early (`ended` says why: the daemon left CONTROL, stopped, or went
silent). It starts at the `target` event of a target switch or, when following a run already under way, at
the first CONTROL cycle. ``save_run`` writes DIR/cycles.jsonl, DIR/images.npz and DIR/summary.json
(docs/data.md); ``control_figure`` draws the current images and the predictions over time with the target
outlined, and the chamfer and torque over time (the paper's Figs. 7 and 10).
"""
from __future__ import annotations

import contextlib
import json
import signal
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Optional

from drivers.errors import DnctlError
from model.jsonable import as_json

if TYPE_CHECKING:  # numpy is imported where it is used: `dnctl --help` stays quick
    import numpy as np

    from tools.status_reply import StatusReply


class ControlRunError(DnctlError):
    """No CONTROL telemetry to report: the run never started, or the telemetry never came."""


@dataclass(frozen=True)
class ControlImage:
    """One telemetry image message, decoded: time (s, loop clock); current, target: (S, S) uint8 0/255;
    predicted: (S, S) uint8 or None (no plan yet)."""

    time: float
    current: np.ndarray
    target: np.ndarray
    predicted: Optional[np.ndarray]


@dataclass
class ControlRun:
    """start: s on the loop clock (the target event's time, or the first cycle's). start_index: the first
    cycle of the run. cycles: its CONTROL `cycle` messages, as received. images: ControlImage of its
    cycles. ended: None while running or when the asked time passed, else why it ended."""

    start: Optional[float] = None
    start_index: Optional[int] = None
    cycles: list = field(default_factory=list)
    images: list = field(default_factory=list)
    ended: Optional[str] = None


def _decoded(message: dict, name: str):
    import numpy as np
    data = message[name]
    return None if data is None else np.frombuffer(data, np.uint8).reshape(message["height"], message["width"])


class ControlFollower:
    """Builds a ControlRun from the telemetry messages given to ``add``; ``done`` once it has ended.

    seconds: loop time to cover from the start, ``round(seconds * rate_hz)`` cycles (counted by `index`, so a
    lost message does not lengthen the run; as many as a recording of that length has frames).
    from_target: start at the next `target` event (a target
    switch this client asked for): the cycle it names (its `index`) is the first toward the new target.
    Else start at the first CONTROL cycle (a run under way). Another target event after the start ends the
    run: its cycles would be toward two targets.
    """

    def __init__(self, seconds: float, rate_hz: float, from_target: bool = True):
        self.seconds = float(seconds)
        self.cycles = max(1, round(self.seconds * float(rate_hz)))
        self.from_target = from_target
        self.run = ControlRun()
        self.done = False
        self.interrupted = False
        self._reason = ""  # the reason of the last mode event: why the daemon left CONTROL
        self._switched_by: Optional[int] = None

    @property
    def started(self) -> bool:
        return self.run.start_index is not None

    def switch_no_later_than(self, index: int) -> None:
        """The switch this client asked for happened at cycle ``index`` or before (the daemon's status after
        its reply): should its target event be missed (a subscription not yet connected), the run starts at
        that cycle."""
        self._switched_by = int(index)

    def add(self, topic: str, message: dict) -> None:
        if self.done:
            return  # what comes after the end is not the run's
        run = self.run
        index = message.get("index", -1)
        if topic == "event":
            from daemon.loop_values import ModeChanged, Stopping, TargetSet  # here, not when `dnctl` builds its parser

            kind = message.get("kind")
            if kind == TargetSet.kind and self.started:
                self._end("the target was switched (by another client?)")
            elif kind == TargetSet.kind and self.from_target:
                self._start(index, message.get("time"))
            elif kind == ModeChanged.kind:
                self._reason = str(message.get("reason", ""))
            elif kind == Stopping.kind and self.started:
                self._end(f"the daemon is stopping ({message.get('reason', '')})")
            return
        if not self.started and topic == "cycle" and message["mode"] == "CONTROL" and (
                not self.from_target or (self._switched_by is not None and index >= self._switched_by)):
            self._start(index, message["time"])
        if not self.started or index < run.start_index:
            return  # before the switch
        if topic == "image":
            run.images.append(ControlImage(message["time"], _decoded(message, "current"),
                                           _decoded(message, "target"), _decoded(message, "predicted")))
        elif topic == "cycle":
            if message["mode"] != "CONTROL":
                self._end(f"the daemon left CONTROL for {message['mode']}"
                          + (f" ({self._reason})" if self._reason else ""))
                return
            run.cycles.append(message)
            if index >= run.start_index + self.cycles - 1:
                self.done = True

    def silence(self, seconds: float) -> None:
        """No telemetry came for ``seconds``: the run ends (the daemon stalled or is gone)."""
        self._end(f"no telemetry for {seconds:g} s")

    def interrupt(self) -> None:
        self.interrupted = True
        self._end("interrupted (Ctrl-C)")

    def give_up(self, why: str) -> None:
        self._end(why)

    def _start(self, index: int, moment: Optional[float]) -> None:
        self.run.start_index, self.run.start = int(index), float(moment)

    def _end(self, why: str) -> None:
        if not self.done:
            self.run.ended = why
        self.done = True


def switch_target(client, follower: ControlFollower, png: bytes) -> None:
    """Set the target ``png`` through ``client`` (tools.client.Client) and tell ``follower`` the cycle by
    which the switch happened (its fallback should the target event be missed). ControlRunError if control
    did not start."""
    if not client.set_target(png).control:
        raise ControlRunError("the target was stored but control did not start: `dnctl status` says why")
    follower.switch_no_later_than(client.status().cycle)


def follow(telemetry, follower: ControlFollower, *, start_timeout_s: float = 10.0, silence_s: float = 5.0,
           on_cycle: Optional[Callable[[ControlRun], None]] = None) -> None:
    """Give ``follower`` what ``telemetry`` (tools.client.Telemetry) receives until it is done: the run
    ended, ``silence_s`` without a message, or no start within ``start_timeout_s`` of wall time. on_cycle:
    called with the run after each CONTROL cycle kept."""
    give_up_at = time.monotonic() + start_timeout_s
    while not follower.done:
        item = telemetry.receive(silence_s)
        if item is None:
            follower.silence(silence_s)
            break
        kept = len(follower.run.cycles)
        follower.add(*item)
        if on_cycle is not None and len(follower.run.cycles) > kept:
            on_cycle(follower.run)
        if not follower.started and time.monotonic() > give_up_at:
            follower.give_up(f"no CONTROL run started within {start_timeout_s:g} s")


def follow_control(telemetry, seconds: float, rate_hz: float, *, from_target: bool = True,
                   start_timeout_s: float = 10.0, silence_s: float = 5.0) -> ControlRun:
    """The ControlRun of ``seconds`` that ``telemetry`` shows next (see ControlFollower and follow).
    Raises ControlRunError when no CONTROL cycle came."""
    follower = ControlFollower(seconds, rate_hz, from_target)
    follow(telemetry, follower, start_timeout_s=start_timeout_s, silence_s=silence_s)
    return checked(follower.run)


def checked(run: ControlRun) -> ControlRun:
    """``run`` if it holds a CONTROL cycle, else ControlRunError saying what was seen."""
    if not run.cycles:
        seen = run.ended or "no target switch was seen"
        raise ControlRunError(f"no CONTROL telemetry arrived ({seen})")
    return run


@dataclass(frozen=True)
class RunSetting:
    """What ran (summary.json): the model (path, horizon T, the planner's initialiser), the devices and
    scene, tau_max (Nm per actuator), the loop rate and image size S from the daemon's status; the target
    PNG given (None: the run under way) and the seconds asked for; the source of the frames and the
    perception settings (a map), which a baseline recording must share (rate-report; None from an older
    daemon or summary); the digest of the model's weights (daemon.status.ModelInfo; None from an older
    daemon)."""

    model_path: str
    horizon: int
    method: Optional[str]  # None: a daemon older than the initialiser in status
    camera: str
    motors: str
    scene: Optional[str]
    tau_max: tuple
    rate_hz: float
    image_size: int
    target_png: Optional[str]
    seconds_asked: float
    source: Optional[str] = None
    perception: Optional[Mapping[str, Any]] = field(default=None, hash=False)
    weights_sha256: Optional[str] = None

    @classmethod
    def from_status(cls, status: StatusReply, target_png: Optional[str], seconds: float) -> "RunSetting":
        model = status.model
        if status.image_size is None:  # a daemon older than the image size in status: images cannot be read
            raise ControlRunError("the daemon's status has no image_size (a daemon older than this client): "
                                  "update the daemon to follow a run")
        return cls(model_path=model.path, horizon=int(model.horizon), method=model.method,
                   camera=status.camera, motors=status.motors, scene=status.scene,
                   tau_max=status.tau_max, rate_hz=float(status.rate_hz),
                   image_size=int(status.image_size), target_png=target_png, seconds_asked=float(seconds),
                   source=status.source, perception=status.perception, weights_sha256=model.weights_sha256)


@dataclass(frozen=True)
class RunSummary:
    """A run in figures. seconds: loop time from the start to the last cycle. cycles: CONTROL cycles
    received; lost: cycle messages that did not arrive (gaps in `index`); overruns: deadline slots the loop
    skipped during the run. chamfer_* (px to the target): at the first cycle, median over the run's second
    half, the least. plan_ms_*: planning time. improved: share of cycles whose gradient step lowered the
    loss. initialisers: cycles per chosen initialiser. ended: None, or why it ended before ``seconds``."""

    seconds: float
    cycles: int
    lost: int
    overruns: int
    chamfer_first: Optional[float]
    chamfer_median_second_half: Optional[float]
    chamfer_min: Optional[float]
    plan_ms_p50: Optional[float]
    plan_ms_p99: Optional[float]
    improved: Optional[float]
    initialisers: dict
    ended: Optional[str]


def _finite(values) -> list:
    return [float(v) for v in values if v is not None and v == v and abs(v) != float("inf")]


def summarise(run: ControlRun) -> RunSummary:
    import numpy as np

    cycles = checked(run).cycles
    chamfer = [c.get("chamfer") for c in cycles]
    second_half = _finite(chamfer[len(chamfer) // 2:])
    all_chamfer = _finite(chamfer)
    plan = _finite(c.get("plan_ms") for c in cycles)
    steps = [(c["loss_before"], c["loss_after"]) for c in cycles
             if c.get("loss_before") is not None and c.get("loss_after") is not None]
    initialisers: dict = {}
    for c in cycles:
        if c.get("initialiser"):
            initialisers[c["initialiser"]] = initialisers.get(c["initialiser"], 0) + 1
    indices = [c["index"] for c in cycles]
    return RunSummary(
        seconds=round(float(cycles[-1]["time"] - run.start), 4), cycles=len(cycles),
        lost=int(indices[-1] - indices[0] + 1 - len(indices)),
        overruns=int(cycles[-1]["overruns"] - cycles[0]["overruns"]),
        chamfer_first=_finite([chamfer[0]])[0] if _finite([chamfer[0]]) else None,
        chamfer_median_second_half=float(np.median(second_half)) if second_half else None,
        chamfer_min=min(all_chamfer) if all_chamfer else None,
        plan_ms_p50=float(np.percentile(plan, 50)) if plan else None,
        plan_ms_p99=float(np.percentile(plan, 99)) if plan else None,
        improved=float(np.mean([after < before for before, after in steps])) if steps else None,
        initialisers=initialisers, ended=run.ended)


def _px(value: Optional[float]) -> str:
    return "-" if value is None else f"{value:.0f} px"


def summary_line(name: str, summary: RunSummary) -> str:
    """One printed line: where the chamfer went, planning time, what was lost."""
    plan = ("-" if summary.plan_ms_p50 is None else f"{summary.plan_ms_p50:.1f}/{summary.plan_ms_p99:.1f} ms")
    improved = "-" if summary.improved is None else f"{summary.improved:.0%}"
    line = (f"{name}: chamfer {_px(summary.chamfer_first)} at the start, median "
            f"{_px(summary.chamfer_median_second_half)} over the second half, least {_px(summary.chamfer_min)}; "
            f"plan {plan} p50/p99; step improved {improved}; {summary.cycles} cycles in {summary.seconds:.1f} s, "
            f"{summary.lost} lost, {summary.overruns} overruns")
    return line + (f"; ended early: {summary.ended}" if summary.ended else "")


def save_run(out_dir: Path, run: ControlRun, setting: RunSetting) -> RunSummary:
    """Write DIR/cycles.jsonl (every cycle message as a JSON line), DIR/summary.json (the RunSetting, the
    RunSummary) and DIR/images.npz (time (K,), current, target, predicted (K, S, S) uint8, has_prediction
    (K,) bool; K may be 0). Returns the summary."""
    import numpy as np

    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarise(run)
    with open(out_dir / "cycles.jsonl", "w") as stream:
        for cycle in run.cycles:
            stream.write(json.dumps(as_json(cycle), separators=(",", ":")) + "\n")
    document = {**as_json(asdict(setting)), "start": run.start, "start_index": run.start_index,
                "images": len(run.images), **asdict(summary)}
    (out_dir / "summary.json").write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    size = setting.image_size
    images = run.images
    blank = np.zeros((size, size), np.uint8)

    def stack(pick):
        return np.stack([pick(i) for i in images]) if images else np.zeros((0, size, size), np.uint8)

    np.savez_compressed(out_dir / "images.npz", time=np.array([i.time for i in images], np.float64),
                        current=stack(lambda i: i.current), target=stack(lambda i: i.target),
                        predicted=stack(lambda i: blank if i.predicted is None else i.predicted),
                        has_prediction=np.array([i.predicted is not None for i in images], bool))
    return summary


def run_chamfers(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(chamfers (K,) px of the run's CONTROL cycles that had one, target (S, S) bool) of a control-report
    directory."""
    import numpy as np

    cycles_path, images_path = run_dir / "cycles.jsonl", run_dir / "images.npz"
    for path in (cycles_path, images_path):
        if not path.is_file():
            raise ControlRunError(f"{run_dir}: no {path.name} (not a `dnctl control-report` directory?)")
    chamfers = []
    with open(cycles_path) as stream:
        for number, line in enumerate(stream, 1):
            try:
                value = json.loads(line).get("chamfer")
            except (ValueError, AttributeError) as error:
                raise ControlRunError(f"{cycles_path}:{number}: not a cycle record ({error})") from None
            if isinstance(value, (int, float)) and np.isfinite(value):
                chamfers.append(float(value))
    if not chamfers:
        raise ControlRunError(f"{cycles_path}: no cycle with a chamfer")
    with np.load(images_path) as images:
        targets = images["target"] > 127
    if len(targets) == 0:
        raise ControlRunError(f"{run_dir}: the run has no images, so its target is unknown (images come every "
                              "daemon.image_every cycles: follow the run longer)")
    if not all(np.array_equal(targets[0], t) for t in targets[1:]):
        raise ControlRunError(f"{run_dir}: the target changed during the run; report each target's runs apart")
    return np.array(chamfers), targets[0]


def run_origin(run_dir: Path) -> tuple[Optional[str], Optional[dict]]:
    """(source, perception settings as a map) of a control-report directory, from its summary.json; None
    for what it does not say (a run of an older daemon or dnctl)."""
    try:
        document = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None, None
    if not isinstance(document, dict):
        return None, None
    return document.get("source"), document.get("perception")


def control_figure(path: Path, runs: list, tau_max, horizon: int, title: str) -> None:
    """runs: (name, ControlRun) in time order. tau_max: Nm per actuator (the dotted limits). Current images
    (target outlined in red) and predictions at t+``horizon`` over time, then chamfer and torque over time."""
    import cv2
    from model.plotting import headless_pyplot
    plt = headless_pyplot()
    import numpy as np

    per = 6
    columns = per * len(runs)
    figure = plt.figure(figsize=(14, 2.4 * 14 / columns + 5.2))
    grid = figure.add_gridspec(4, columns, height_ratios=[14 / columns, 14 / columns, 2.6, 2.6])
    origin = runs[0][1].start
    for r, (name, run) in enumerate(runs):
        images = run.images
        picks = np.linspace(0, len(images) - 1, min(per, len(images))).round().astype(int) if images else []
        for column, k in enumerate(picks):
            image = images[k]
            contours, _ = cv2.findContours((image.target > 127).astype(np.uint8), cv2.RETR_EXTERNAL,
                                           cv2.CHAIN_APPROX_NONE)
            for row, shown in ((0, image.current), (1, image.predicted)):
                axis = figure.add_subplot(grid[row, r * per + column])
                if shown is not None:
                    axis.imshow(shown, cmap="gray", vmin=0, vmax=255)
                for contour in contours:
                    points = contour[:, 0, :]
                    axis.plot(np.append(points[:, 0], points[0, 0]), np.append(points[:, 1], points[0, 1]),
                              "r-", lw=0.6)
                axis.set_xticks([])
                axis.set_yticks([])
                if row == 0:  # the run's name only where there are several: the image is the current frame
                    named = f"{name} " if len(runs) > 1 else ""
                    axis.set_title(f"{named}{image.time - run.start:.1f} s", fontsize=8)
                if column == 0 and r == 0:
                    axis.set_ylabel("current" if row == 0 else f"predicted t+{horizon}", fontsize=8)
    chamfer_axis = figure.add_subplot(grid[2, :])
    torque_axis = figure.add_subplot(grid[3, :], sharex=chamfer_axis)
    limits = np.atleast_1d(np.asarray(tau_max, float))
    for name, run in runs:
        times = np.array([c["time"] for c in run.cycles]) - origin
        chamfer = [np.nan if c.get("chamfer") is None else c["chamfer"] for c in run.cycles]
        chamfer_axis.plot(times, chamfer, label=f"toward {name}")
        torque = np.array([c["torque"] for c in run.cycles], float).reshape(len(run.cycles), -1)
        for m in range(torque.shape[1]):
            torque_axis.plot(times, torque[:, m], color=f"C{m}", lw=0.8,
                             label=f"motor {m + 1}" if name == runs[0][0] and torque.shape[1] > 1 else None)
        chamfer_axis.axvline(run.start - origin, color="grey", ls=":")
    chamfer_axis.set_ylabel("d_chamfer [px]")
    if len(runs) > 1:
        chamfer_axis.legend(fontsize=8)
    chamfer_axis.grid(alpha=0.3)
    for limit in sorted(set(np.abs(limits).tolist())):
        for sign in (1, -1):
            torque_axis.axhline(sign * limit, color="k", lw=0.8, ls=":", zorder=3)  # seen over a saturated torque
    if len(limits) > 1:
        torque_axis.legend(fontsize=8)
    torque_axis.set_ylabel("torque [Nm]")
    torque_axis.set_xlabel(f"time since the {'first ' if len(runs) > 1 else ''}start [s]")
    torque_axis.grid(alpha=0.3)
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


@contextlib.contextmanager
def sigint_deferred(*also: int):
    """Ctrl-C (and the signals ``also`` names) waits until the block is done (the files are whole); yields a
    list that holds the number of each signal that came meanwhile."""
    came: list[int] = []
    previous = {signum: signal.signal(signum, lambda signum, frame: came.append(signum))
                for signum in (signal.SIGINT, *also)}
    try:
        yield came
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
