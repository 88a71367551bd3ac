"""A CONTROL run as the daemon's telemetry shows it: followed, summed up, saved and drawn.

`dnctl control-report` and the demo use it. A run (ControlRun) is one stretch of CONTROL: the `cycle`
messages as received (docs/protocol.md) and the decoded `image` messages, from a start until the asked loop
time has passed or the run ended early (`ended` says why: the daemon left CONTROL, stopped, or went
silent). It starts at the `target` event of a target switch or, when following a run already under way, at
the first CONTROL cycle. ``save_run`` writes DIR/cycles.jsonl, DIR/images.npz and DIR/summary.json
(docs/data.md); ``control_figure`` draws the current images and the predictions over time with the target
outlined, and the chamfer and torque over time (the paper's Figs. 7 and 9).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Optional

from daemon.protocol import as_json
from drivers.errors import DnctlError

if TYPE_CHECKING:  # numpy is imported where it is used: `dnctl --help` stays quick
    import numpy as np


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
    """start: s on the loop clock. cycles: the CONTROL `cycle` messages after it, as received. images:
    ControlImage after it. ended: None while running or when the asked time passed, else why it ended."""

    start: Optional[float] = None
    cycles: list = field(default_factory=list)
    images: list = field(default_factory=list)
    ended: Optional[str] = None


def _decoded(message: dict, name: str):
    import numpy as np
    data = message[name]
    return None if data is None else np.frombuffer(data, np.uint8).reshape(message["height"], message["width"])


class ControlFollower:
    """Builds a ControlRun from the telemetry messages given to ``add``; ``done`` once it has ended.

    seconds: loop time to cover from the start. from_target: start at the next `target` event (a target
    switch this client asked for); else at the first CONTROL cycle (a run under way).
    """

    def __init__(self, seconds: float, from_target: bool = True):
        self.seconds = float(seconds)
        self.from_target = from_target
        self.run = ControlRun()
        self.done = False
        self._reason = ""  # the reason of the last mode event: why the daemon left CONTROL

    def add(self, topic: str, message: dict) -> None:
        run = self.run
        moment = message.get("time", float("-inf"))
        if topic == "event":
            kind = message.get("kind")
            if kind == "target" and self.from_target and run.start is None:
                run.start = moment
            elif kind == "mode":
                self._reason = str(message.get("reason", ""))
            elif kind == "stopping" and run.start is not None:
                self._end(f"the daemon is stopping ({message.get('reason', '')})")
            return
        if run.start is None:
            if self.from_target or topic != "cycle" or message["mode"] != "CONTROL":
                return
            run.start = moment - 1e-9  # this cycle is the run's first
        if moment <= run.start:
            return  # computed before the switch
        if topic == "image":
            run.images.append(ControlImage(moment, _decoded(message, "current"), _decoded(message, "target"),
                                           _decoded(message, "predicted")))
        elif topic == "cycle":
            if message["mode"] != "CONTROL":
                self._end(f"the daemon left CONTROL for {message['mode']}"
                          + (f" ({self._reason})" if self._reason else ""))
                return
            run.cycles.append(message)
            if moment >= run.start + self.seconds:
                self.done = True

    def silence(self, seconds: float) -> None:
        """No telemetry came for ``seconds``: the run ends (the daemon stalled or is gone)."""
        self._end(f"no telemetry for {seconds:g} s")

    def _end(self, why: str) -> None:
        self.run.ended = why
        self.done = True


def follow_control(telemetry, seconds: float, *, from_target: bool = True, timeout_s: float = 120.0,
                   silence_s: float = 5.0, on_cycle: Optional[Callable[[dict], None]] = None) -> ControlRun:
    """Receive from ``telemetry`` (tools.client.Telemetry) until the run of ``seconds`` has ended (see
    ControlFollower), or ``timeout_s`` of wall time passed. on_cycle: called with each CONTROL cycle kept.
    Raises ControlRunError when no CONTROL cycle came."""
    follower = ControlFollower(seconds, from_target)
    deadline = time.monotonic() + timeout_s
    while not follower.done and time.monotonic() < deadline:
        item = telemetry.receive(silence_s)
        if item is None:
            follower.silence(silence_s)
            break
        kept = len(follower.run.cycles)
        follower.add(*item)
        if on_cycle is not None and len(follower.run.cycles) > kept:
            on_cycle(follower.run.cycles[-1])
    return checked(follower.run)


def checked(run: ControlRun) -> ControlRun:
    """``run`` if it holds a CONTROL cycle, else ControlRunError saying what was seen."""
    if not run.cycles:
        seen = "no target switch was seen" if run.start is None else (run.ended or "it ended at once")
        raise ControlRunError(f"no CONTROL telemetry arrived ({seen})")
    return run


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
    line = (f"{name}: chamfer {_px(summary.chamfer_first)} at the start, median {_px(summary.chamfer_median_second_half)}"
            f" over the second half, least {_px(summary.chamfer_min)}; plan {plan} p50/p99; step improved "
            f"{improved}; {summary.cycles} cycles in {summary.seconds:.1f} s, {summary.lost} lost, "
            f"{summary.overruns} overruns")
    return line + (f"; ended early: {summary.ended}" if summary.ended else "")


def save_run(out_dir: Path, run: ControlRun, about: dict) -> RunSummary:
    """Write DIR/cycles.jsonl (every cycle message as a JSON line), DIR/images.npz (time (K,), current,
    target, predicted (K, S, S) uint8, has_prediction (K,) bool) and DIR/summary.json (``about``: what ran,
    e.g. the daemon's model and devices, and the RunSummary). Returns the summary."""
    import numpy as np

    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarise(run)
    with open(out_dir / "cycles.jsonl", "w") as stream:
        for cycle in run.cycles:
            stream.write(json.dumps(as_json(cycle), separators=(",", ":")) + "\n")
    images = run.images
    if images:
        blank = np.zeros_like(images[0].current)
        np.savez_compressed(out_dir / "images.npz", time=np.array([i.time for i in images]),
                            current=np.stack([i.current for i in images]),
                            target=np.stack([i.target for i in images]),
                            predicted=np.stack([blank if i.predicted is None else i.predicted for i in images]),
                            has_prediction=np.array([i.predicted is not None for i in images]))
    document = {**as_json(about), "start": run.start, "images": len(images), **asdict(summary)}
    (out_dir / "summary.json").write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    return summary


def control_figure(path: Path, runs: list, tau_max, horizon: int, title: str) -> None:
    """runs: (name, ControlRun) in time order. tau_max: Nm per actuator (the dotted limits). Current images
    (target outlined in red) and predictions at t+``horizon`` over time, then chamfer and torque over time."""
    import cv2
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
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
                if row == 0:
                    axis.set_title(f"{name} {image.time - run.start:.1f} s", fontsize=8)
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
    chamfer_axis.legend(fontsize=8)
    chamfer_axis.grid(alpha=0.3)
    for limit in sorted(set(np.abs(limits).tolist())):
        for sign in (1, -1):
            torque_axis.axhline(sign * limit, color="grey", lw=0.6, ls=":")
    if len(limits) > 1:
        torque_axis.legend(fontsize=8)
    torque_axis.set_ylabel("torque [Nm]")
    torque_axis.set_xlabel(f"time since the {'first ' if len(runs) > 1 else ''}start [s]")
    torque_axis.grid(alpha=0.3)
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
