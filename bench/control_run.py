"""10 minutes (18,000 cycles) of real-time CONTROL on the simulated rod, measured from the outside.

The real daemon process (`dnctl daemon`, real clock, control thread at SCHED_FIFO 20 where permitted, as in
systemd/dnctl.toml; started as bench/loop_timing.py starts it) loads a rod model (`load_model`), gets the
rod's A1 target (`set_target`) and controls toward it with its default planner while telemetry flows to this
process (every cycle record, images every third). Figures: deadline misses (skipped slots), cycle time
p50/p99/max, plan time, wake lateness, telemetry lost, chamfer. Reference in the same run, concurrently: the
bare absolute-deadline sleep loop of bench/loop_timing.py in its own process at the same priority, and the
CPU time the hypervisor took (steal), so that a miss can be told from a machine stall. The model is
/work/team/models/rod_T10.pt or $DNCTL_BENCH_MODEL when present, else an untrained rod model exported for
the run (a cycle's cost does not depend on the weights). Target: 0 misses. ``--quick``: 30 seconds.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TEAM_MODEL = Path("/work/team/models/rod_T10.pt")


def _model_path(directory: Path) -> tuple[Path, str]:
    chosen = os.environ.get("DNCTL_BENCH_MODEL")
    if chosen:
        return Path(chosen), "from $DNCTL_BENCH_MODEL"
    if TEAM_MODEL.is_file():
        return TEAM_MODEL, "trained"
    import torch

    from model.export import export_model, make_metadata
    from model.net import DynamicsNet, NetSpec
    torch.manual_seed(0)
    net = DynamicsNet(NetSpec(3, 1, 10)).eval()
    path = directory / "rod_T10_untrained.pt"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        export_model(net, make_metadata(net, 0.2), path)
    return path, "untrained (timing only)"


def _target_png(config, path: Path) -> Path:
    import cv2

    from tools.cmd_eval import TARGETS, render_target, scene_config
    cv2.imwrite(str(path), render_target(scene_config(config, "rod", 1000), TARGETS["rod"][0]) * np.uint8(255))
    return path


def _ms(values) -> str:
    values = np.asarray(values, np.float64)
    return (f"p50 {np.percentile(values, 50):6.2f} ms  p99 {np.percentile(values, 99):6.2f} ms  "
            f"max {values.max():6.2f} ms")


def run(quick: bool) -> None:
    from bench.loop_timing import PRIORITY, _start_daemon, _steal_s
    from daemon.config import load_config
    from tools.client import Client, DaemonUnavailable, Telemetry

    seconds = 30 if quick else 600
    home = Path(tempfile.mkdtemp(prefix="dnc", dir="/tmp"))
    daemon, env = _start_daemon(home)
    try:
        config = load_config(env["DNCTL_CONFIG"])
        rate = config.daemon.rate_hz
        client = Client.from_config(config, timeout_s=30.0, attempts=1)
        deadline = time.monotonic() + 120
        while True:
            try:
                client.call("status")
                break
            except DaemonUnavailable:
                if time.monotonic() > deadline or daemon.poll() is not None:
                    raise RuntimeError((home / "daemon.log").read_text())
                time.sleep(0.3)
        model, kind = _model_path(home)
        client.call("load_model", path=str(model))
        target = _target_png(config, home / "target.png").read_bytes()
        telemetry = Telemetry.from_config(config)
        time.sleep(0.5)
        frames = int(seconds * rate)
        reference_out = str(home / "reference.npy")
        reference = subprocess.Popen(
            [sys.executable, "-c", f"from bench.loop_timing import bare_loop; "
                                   f"bare_loop({frames}, {rate}, {PRIORITY}, {reference_out!r})"],
            cwd=ROOT, stdout=subprocess.PIPE, text=True)
        steal_before = _steal_s()
        client.call("set_target", png=target)
        print(f"CONTROL on the real-time sim rod toward A1: {frames} cycles ({seconds} s) at {rate:g} Hz, daemon "
              f"process with telemetry to an attached client, model {model} ({kind}), planner "
              f"{config.planner.method}, anytime {config.planner.anytime}; load average "
              f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores (other work was running)", flush=True)
        cycles, lost, last_index = [], 0, None
        while len(cycles) < frames:
            item = telemetry.receive(5.0)
            if item is None:
                raise RuntimeError("telemetry stopped:\n" + (home / "daemon.log").read_text()[-3000:])
            topic, message = item
            if topic != "cycle":
                continue
            if last_index is not None and message["index"] != last_index + 1:
                lost += message["index"] - last_index - 1
            last_index = message["index"]
            if message["mode"] == "CONTROL":
                timing = message["timing"]
                cycles.append((timing["lateness"], timing["total"], timing["plan"], message["overruns"],
                               message["time"], message["chamfer"]))
        client.call("stop")
        steal = _steal_s() - steal_before
        reference_kind = reference.communicate(timeout=seconds + 60)[0].strip()
        bare = np.load(reference_out)
        fifo = "control thread runs SCHED_FIFO" in (home / "daemon.log").read_text()
        telemetry.close()
        client.close()
    finally:
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGTERM)
            daemon.wait(60)
        shutil.rmtree(home, ignore_errors=True)
    timing = np.array(cycles)
    period = 1.0 / rate
    misses = int(timing[-1, 3] - timing[0, 3])
    jumps = timing[1:, 4][np.diff(timing[:, 4]) > 1.5 * period]
    stalls = bare[bare[:, 1] > period, 0]
    shared = sum(bool(np.any(np.abs(stalls - t) < 0.5)) for t in jumps)
    print(f"  control thread: {'SCHED_FIFO ' + str(PRIORITY) if fifo else 'normal priority (FIFO refused)'}; "
          f"reference: {reference_kind}; telemetry: {len(timing)} CONTROL cycles, {lost} lost")
    print(f"  deadline misses (skipped slots): {misses} (target 0) in {len(jumps)} episode(s); bare loop late "
          f"by more than a period {len(stalls)} time(s), {shared} of the miss episodes within 0.5 s of one "
          f"(machine stalls); hypervisor steal during the run {steal:.2f} s")
    print(f"  cycle time (wake -> write): {_ms(timing[:, 1])}  (period {1000 * period:.1f} ms)")
    print(f"  plan time                 : {_ms(timing[:, 2])}")
    print(f"  wake lateness, daemon     : {_ms(timing[:, 0])}")
    print(f"  wake lateness, bare loop  : {_ms(bare[:, 1] * 1e3)}")
    print(f"  cycle-time p99 / period: {np.percentile(timing[:, 1], 99) / (1000 * period):.2f}; chamfer to A1 "
          f"median {np.median(timing[:, 5]):.0f} px over the run")
