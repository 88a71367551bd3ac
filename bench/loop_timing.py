"""The daemon's loop in real time: 10 minutes (18,000 cycles) of RECORD on the simulated rod, measured
from the outside: the real daemon process (`dnctl daemon`, real clock, SCHED_FIFO priority 20 where
permitted, as in systemd/dnctl.toml) with telemetry flowing (cycle records every cycle, images every third)
to this process, which stays attached as a client (status polled every second) while the recorder writes
the dataset. Figures: deadline misses (skipped slots), wake-up lateness p50/p99/max, cycle time p50/p99,
telemetry messages lost. Reference in the same run, concurrently: a bare absolute-deadline sleep loop on
the same clock (drivers.clock.RealClock) and the same scheduling class, in its own process. Target: 0
misses, lateness p99 <= 2 ms. ``--quick``: 20 seconds.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PRIORITY = 20
WARMUP = 10


def bare_loop(cycles: int, rate_hz: float, priority: int, out: str) -> None:
    """The reference: wake on absolute deadlines with RealClock, do nothing, record the lateness (s)."""
    from daemon.hygiene import realtime_thread
    from drivers.clock import RealClock

    fifo = realtime_thread(priority)
    clock, period = RealClock(), 1.0 / rate_hz
    record = np.empty((cycles + WARMUP, 2))  # (deadline, lateness) s; CLOCK_MONOTONIC, as the daemon's
    start = clock.now() + period
    for k in range(cycles + WARMUP):
        deadline = start + k * period
        clock.sleep_until(deadline)
        record[k] = deadline, clock.now() - deadline
    np.save(out, record[WARMUP:])  # like the daemon, which runs warm-up cycles before serving
    print("fifo" if fifo else "normal", flush=True)


def _start_daemon(home: Path) -> tuple[subprocess.Popen, dict]:
    config = home / "dnctl.toml"
    config.write_text(f'[sim]\nclock = "realtime"\nscene = "rod"\n\n[daemon]\nruntime_dir = "{home}/run"\n'
                      f'state_dir = "{home}/state"\nsched_fifo_priority = {PRIORITY}\n')
    env = {**os.environ, "DNCTL_CONFIG": str(config), "PYTHONUNBUFFERED": "1"}
    log = open(home / "daemon.log", "wb")
    process = subprocess.Popen([sys.executable, "-m", "tools.cli", "daemon"], cwd=ROOT, env=env, stdout=log,
                               stderr=subprocess.STDOUT)
    return process, env


def _steal_s() -> float:
    """CPU time the hypervisor took from this VM so far, all CPUs (s; /proc/stat "steal", 0 elsewhere)."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def _percentiles(values_ms: np.ndarray) -> str:
    return (f"p50 {np.percentile(values_ms, 50):6.3f} ms  p99 {np.percentile(values_ms, 99):6.3f} ms  "
            f"max {values_ms.max():7.3f} ms")


def run(quick: bool) -> None:
    from daemon.config import load_config
    from tools.client import Client, DaemonUnavailable, Telemetry

    seconds = 20 if quick else 600
    home = Path(tempfile.mkdtemp(prefix="dnb", dir="/tmp"))
    daemon, env = _start_daemon(home)
    try:
        config = load_config(env["DNCTL_CONFIG"])
        rate = config.daemon.rate_hz
        client = Client.from_config(config, timeout_s=2.0, attempts=1)
        deadline = time.monotonic() + 120
        while True:
            try:
                client.call("status")
                break
            except DaemonUnavailable:
                if time.monotonic() > deadline or daemon.poll() is not None:
                    raise RuntimeError((home / "daemon.log").read_text())
                time.sleep(0.3)
        telemetry = Telemetry.from_config(config)
        time.sleep(0.5)
        frames = int(seconds * rate)
        reference_out = str(home / "reference.npy")
        reference = subprocess.Popen(
            [sys.executable, "-c", f"from bench.loop_timing import bare_loop; "
                                   f"bare_loop({frames}, {rate}, {PRIORITY}, {reference_out!r})"],
            cwd=ROOT, stdout=subprocess.PIPE, text=True)
        steal_before = _steal_s()
        started = client.call("record", minutes=seconds / 60.0, out_dir=str(home / "data"))
        print(f"RECORD on the real-time sim rod: {started['frames']} cycles ({seconds} s) at {rate:g} Hz, "
              f"daemon process with telemetry to an attached client; load average {os.getloadavg()[0]:.2f} on "
              f"{os.cpu_count()} cores (other work was running on this shared machine)", flush=True)
        cycles, images, lost, done, polls = [], 0, 0, None, 0
        last_index, last_poll = None, time.monotonic()
        while done is None:
            item = telemetry.receive(5.0)
            if item is None:
                raise RuntimeError("telemetry stopped:\n" + (home / "daemon.log").read_text()[-3000:])
            topic, message = item
            if topic == "cycle":
                if last_index is not None and message["index"] != last_index + 1:
                    lost += message["index"] - last_index - 1
                last_index = message["index"]
                if message["mode"] == "RECORD":
                    cycles.append((message["timing"]["lateness"], message["timing"]["total"],
                                   message["overruns"], message["time"]))
            elif topic == "image":
                images += 1
            elif message["kind"] == "record_done" and message["path"] == started["path"]:
                done = message
            if time.monotonic() - last_poll >= 1.0:
                last_poll = time.monotonic()
                client.call("status")
                polls += 1
        status = client.call("status")
        steal = _steal_s() - steal_before
        reference_kind = reference.communicate(timeout=seconds + 60)[0].strip()
        reference = np.load(reference_out)
        log_text = (home / "daemon.log").read_text()
        fifo = "control thread runs SCHED_FIFO" in log_text
        niced = "nice -10 not permitted" not in log_text
        telemetry.close()
        client.close()
    finally:
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGTERM)
            daemon.wait(60)
        shutil.rmtree(home, ignore_errors=True)
    timing = np.array(cycles)
    reference_lateness = reference[:, 1] * 1e3
    misses = int(timing[-1, 2] - timing[0, 2])
    period = 1.0 / rate
    # Where the daemon skipped slots, and whether the bare loop (a process that only sleeps) was stalled
    # past a period within half a second of it: then the machine, not the loop, lost the time.
    jumps = timing[1:, 3][np.diff(timing[:, 3]) > 1.5 * period]
    stalls = reference[reference[:, 1] > period, 0]
    shared = sum(bool(np.any(np.abs(stalls - t) < 0.5)) for t in jumps)
    print(f"  control thread: {'SCHED_FIFO ' + str(PRIORITY) if fifo else 'normal priority (FIFO not permitted)'}"
          f"{', other threads nice -10' if niced else ''}; reference: {reference_kind}")
    print(f"  cycles seen {len(timing)} of {started['frames']}; dataset {done['frames']} frames, "
          f"{done['dropped']} dropped; telemetry: {len(timing)} cycle + {images} image messages, {lost} lost; "
          f"{polls} status polls")
    print(f"  deadline misses (skipped slots): {misses} (target 0) in {len(jumps)} episode(s); daemon total "
          f"overruns {status['overruns']}")
    print(f"  bare loop late by more than a period: {len(stalls)} time(s); daemon miss episodes within 0.5 s of "
          f"one: {shared} of {len(jumps)} (machine stalls the loop could not avoid); CPU time taken by the "
          f"hypervisor (steal) during the run: {steal:.2f} s")
    print(f"  wake lateness, daemon loop : {_percentiles(timing[:, 0])}")
    print(f"  wake lateness, bare loop   : {_percentiles(reference_lateness)}")
    print(f"  cycle time (wake -> write) : p50 {np.percentile(timing[:, 1], 50):6.3f} ms  "
          f"p99 {np.percentile(timing[:, 1], 99):6.3f} ms  max {timing[:, 1].max():7.3f} ms  "
          f"(period {1000 / rate:.1f} ms)")
    ratio = np.percentile(timing[:, 0], 99) / max(np.percentile(reference_lateness, 99), 1e-6)
    print(f"  lateness p99 daemon / bare loop: {ratio:.2f} (target p99 <= 2 ms: "
          f"{'met' if np.percentile(timing[:, 0], 99) <= 2.0 else 'NOT met'})")
