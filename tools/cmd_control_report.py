"""``dnctl control-report --out DIR``: follow a CONTROL run through the daemon's telemetry and write its
figure and data (tools/control_run.py; the files: docs/data.md).

With ``--target T.png`` it sets that target and reports from the switch; without, it follows the run
under way (the daemon must be in CONTROL). It ends after ``--seconds`` of loop time, or earlier when the
daemon leaves CONTROL (a `dnctl stop`, a fault), stops, switches target or goes silent; what arrived is
written in every case, Ctrl-C included (a second Ctrl-C while writing waits for the files). Exit status 0
when the whole time was covered, 1 when the run ended early, 130 on Ctrl-C.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from tools.argtypes import positive_float

if TYPE_CHECKING:
    from tools.status_reply import StatusReply

SILENCE_S = 5.0  # a cycle comes every period in every mode: this long without one, the daemon is gone


def register(subparsers, common) -> None:
    help_text = ("follow a CONTROL run through telemetry; write its figure (current and predicted images, "
                 "chamfer, torque), its cycles and a summary")
    parser = subparsers.add_parser("control-report", parents=[common], help=help_text)
    parser.add_argument("--out", required=True, metavar="DIR", help="where control.png, cycles.jsonl, "
                        "images.npz and summary.json go")
    parser.add_argument("--seconds", type=positive_float, default=20.0,
                        help="loop time to follow (default 20)")
    parser.add_argument("--target", metavar="T.png", default=None,
                        help="set this target first and report from the switch (default: follow the run under way)")
    parser.set_defaults(run=control_report)


def _title(status: StatusReply) -> str:
    where = f"the simulated {status.scene}" if status.scene else f"{status.camera}/{status.motors}"
    return f"CONTROL on {where} through the daemon (telemetry)"


def _ready(status: StatusReply, with_target: bool) -> None:
    """ControlRunError unless the daemon can give a run to follow."""
    from daemon.loop_values import Mode
    from tools.control_run import ControlRunError
    if status.model is None:
        raise ControlRunError("no model is loaded: `dnctl load-model MODEL.pt` first")
    if status.mode is Mode.FAULT:
        raise ControlRunError(f"the daemon is in FAULT ({status.fault}): `dnctl reset-fault` once fixed")
    if not with_target and status.mode is not Mode.CONTROL:
        start = ("`dnctl control` toward the stored target, or `dnctl set-target T.png`"
                 if status.has_target and status.mode is Mode.IDLE else "`dnctl set-target T.png`")
        raise ControlRunError(f"the daemon is in {status.mode.value}, not controlling: pass --target T.png, or "
                              f"start control first ({start})")
    if with_target and status.mode not in (Mode.IDLE, Mode.CONTROL):
        raise ControlRunError(f"the daemon is in {status.mode.value}: control starts from IDLE (`dnctl stop` "
                              "first)")


def control_report(args) -> int:
    from tqdm import tqdm

    from tools.cli import load_client_config
    from tools.client import Client, Telemetry
    from tools.control_run import (ControlFollower, RunSetting, checked, control_figure, follow,
                                   save_run, sigint_deferred, summary_line, switch_target)

    config = load_client_config(args)
    png = Path(args.target).read_bytes() if args.target else None  # a missing file fails before anything
    out = Path(args.out)
    with Client.from_config(config) as client, Telemetry.from_config(config) as telemetry:
        status = client.status()
        _ready(status, png is not None)  # before the bar: a refusal is the only output
        follower = ControlFollower(args.seconds, status.rate_hz, from_target=png is not None)
        with tqdm(total=round(args.seconds, 1), unit="s", file=sys.stderr, dynamic_ncols=True,
                  bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s loop time") as bar:

            def progress(run) -> None:
                bar.update(round(min(args.seconds, run.cycles[-1]["time"] - run.start), 1) - bar.n)

            try:
                time.sleep(0.3)  # the subscription reaches the daemon before the switch (ZeroMQ's slow joiner)
                if png is not None:
                    switch_target(client, follower, png)
                follow(telemetry, follower, silence_s=SILENCE_S, on_cycle=progress)
            except KeyboardInterrupt:
                follower.interrupt()
    interrupted = follower.interrupted
    if interrupted and not follower.run.cycles:
        print("interrupted before any CONTROL cycle arrived: nothing written", file=sys.stderr)
        return 130
    run = checked(follower.run)
    setting = RunSetting.from_status(status, str(Path(args.target).absolute()) if args.target else None,
                                     args.seconds)
    with sigint_deferred() as came:
        summary = save_run(out, run, setting)
        control_figure(out / "control.png", [("target" if png is not None else "run", run)], setting.tau_max,
                       setting.horizon, _title(status))
    print(summary_line("control", summary), file=sys.stderr)
    print(out / "control.png")
    return 130 if interrupted or came else (1 if summary.ended else 0)
