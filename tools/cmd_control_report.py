"""``dnctl control-report --out DIR``: follow a CONTROL run through the daemon's telemetry and write its
figure and data (tools/control_run.py; the files: docs/data.md).

With ``--target T.png`` it sets that target and reports from the switch; without, it follows the run
under way (the daemon must be in CONTROL). It ends after ``--seconds`` of loop time, or earlier when the
daemon leaves CONTROL (a `dnctl stop`, a fault), stops or goes silent; what arrived is written in every
case, Ctrl-C included. Exit status 0 when the whole time was covered, 1 when the run ended early.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from tools.argtypes import positive_float

SILENCE_S = 5.0  # a cycle comes every period in every mode: this long without one, the daemon is gone


def register(subparsers, common) -> None:
    help_text = ("follow a CONTROL run through telemetry; write its figure (current and predicted images, "
                 "chamfer, torque), its cycles and a summary")
    parser = subparsers.add_parser("control-report", parents=[common], help=help_text, description=help_text)
    parser.add_argument("--out", required=True, metavar="DIR", help="where control.png, cycles.jsonl, "
                        "images.npz and summary.json go")
    parser.add_argument("--seconds", type=positive_float, default=20.0,
                        help="loop time to follow (default 20)")
    parser.add_argument("--target", metavar="T.png", default=None,
                        help="set this target first and report from the switch (default: follow the run under way)")
    parser.set_defaults(run=control_report)


def _title(status: dict) -> str:
    where = f"the simulated {status['scene']}" if status.get("scene") else f"{status['camera']}/{status['motors']}"
    return f"CONTROL on {where} through the daemon (telemetry)"


def _ready(status: dict, with_target: bool) -> None:
    """ControlRunError unless the daemon can give a run to follow."""
    from tools.control_run import ControlRunError
    if status["model"] is None:
        raise ControlRunError("no model is loaded: `dnctl load-model MODEL.pt` first")
    if status["mode"] == "FAULT":
        raise ControlRunError(f"the daemon is in FAULT ({status['fault']}): `dnctl reset-fault` once fixed")
    if not with_target and status["mode"] != "CONTROL":
        raise ControlRunError(f"the daemon is in {status['mode']}, not controlling: pass --target T.png, or "
                              "start control first (`dnctl set-target T.png`)")
    if with_target and status["mode"] not in ("IDLE", "CONTROL"):
        raise ControlRunError(f"the daemon is in {status['mode']}: control starts from IDLE (`dnctl stop` first)")


def control_report(args) -> int:
    from tqdm import tqdm

    from tools.cli import load_config_from
    from tools.client import Client, Telemetry
    from tools.control_run import ControlFollower, ControlRunError, checked, control_figure, save_run, summary_line

    config = load_config_from(args)
    png = Path(args.target).read_bytes() if args.target else None  # a missing file fails before anything
    out = Path(args.out)
    with Client.from_config(config) as client, Telemetry.from_config(config) as telemetry:
        status = client.call("status")
        _ready(status, png is not None)
        follower = ControlFollower(args.seconds, from_target=png is not None)
        time.sleep(0.3)  # the subscription reaches the daemon before the switch (ZeroMQ's slow joiner)
        if png is not None and not client.call("set_target", png=png)["control"]:
            raise ControlRunError("the target was stored but control did not start: `dnctl status` says why")
        interrupted = False
        with tqdm(total=round(args.seconds, 1), unit="s", file=sys.stderr, dynamic_ncols=True,
                  bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s loop time") as bar:
            try:
                while not follower.done:
                    item = telemetry.receive(SILENCE_S)
                    if item is None:
                        follower.silence(SILENCE_S)
                        break
                    follower.add(*item)
                    run = follower.run
                    if run.cycles:
                        bar.update(round(min(args.seconds, run.cycles[-1]["time"] - run.start), 1) - bar.n)
            except KeyboardInterrupt:
                interrupted = True
                follower.run.ended = "interrupted (Ctrl-C)"
    run = checked(follower.run)
    about = {"model": status["model"], "camera": status["camera"], "motors": status["motors"],
             "scene": status["scene"], "tau_max": status["tau_max"], "rate_hz": status["rate_hz"],
             "target_png": str(Path(args.target).absolute()) if args.target else None, "seconds_asked": args.seconds}
    summary = save_run(out, run, about)
    control_figure(out / "control.png", [("target" if png is not None else "run", run)], status["tau_max"],
                   status["model"]["horizon"], _title(status))
    print(summary_line("control", summary), file=sys.stderr)
    print(out / "control.png")
    return 130 if interrupted else (1 if summary.ended else 0)
