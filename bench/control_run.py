"""10 minutes (18,000 cycles) of real-time CONTROL on the simulated rod, measured from the outside.

The real daemon process (`dnctl daemon`, real clock, control thread at SCHED_FIFO 20 where permitted, as in
systemd/dnctl.toml; bench.realtime_daemon.BenchDaemon) loads a rod model (`load_model`), gets the
rod's A1 target (`set_target`) and controls toward it with its default planner while telemetry flows to this
process (every cycle record, images every third). Figures: deadline misses (skipped slots), cycle time
p50/p99/max, plan time, wake lateness, telemetry lost, chamfer. Reference in the same run, concurrently: the
bare absolute-deadline sleep loop (bench/realtime_daemon.py) in its own process at the same priority, with the
CPU time of a fixed piece of work it does each cycle, and the CPU time the hypervisor took (steal), so that a
miss can be told from a machine stall. Each overrunning cycle is listed with its phases, the control thread's
CPU time in it (telemetry ``timing.cpu``) and the steal sampled around it, of all CPUs and of the one the
control thread ran on: a cycle whose work took a fraction of a period of CPU was stalled, not slow. The
daemon's overrun warnings follow (page faults, involuntary context switches and garbage collections in the
cycle). The model is $DNCTL_BENCH_MODEL, else bench-out/training/rod_T10.pt (made by ``python -m bench
training``) when present, else an untrained rod model exported for the run (a cycle's cost does not depend on
the weights; the chamfer figure then means nothing). Target: 0 misses. ``--quick``: 30 seconds.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from bench.realtime_daemon import (PRIORITY, ROOT, BenchDaemon, StealSampler, cpu_inflation, fifo_thread,
                                   percentiles_ms, stall_accounting)
from daemon.machine import steal_s
from daemon.overruns import OVERRUN_LOG_INTERVAL_S

TRAINED_MODEL = ROOT / "bench-out" / "training" / "rod_T10.pt"


def _model_path(directory: Path) -> tuple[Path, str]:
    chosen = os.environ.get("DNCTL_BENCH_MODEL")
    if chosen:
        return Path(chosen), "from $DNCTL_BENCH_MODEL"
    if TRAINED_MODEL.is_file():
        return TRAINED_MODEL, "trained"
    from model.export import export_untrained
    return export_untrained(directory / "rod_T10_untrained.pt", horizon=10), "untrained (timing only)"


def _target_png(config, path: Path) -> Path:
    import cv2

    from tools.eval_scenes import TARGETS, render_target, scene_config
    cv2.imwrite(str(path), render_target(scene_config(config, "rod", 1000), TARGETS["rod"][0]) * np.uint8(255))
    return path


def run(quick: bool) -> None:
    seconds = 30 if quick else 600
    with BenchDaemon("dnc", client_timeout_s=30.0) as bench:
        client, rate, config = bench.client, bench.rate_hz, bench.config
        model, kind = _model_path(bench.home)
        client.call("load_model", path=str(model))
        target = _target_png(config, bench.home / "target.png").read_bytes()
        control_thread = fifo_thread(bench.pid)
        with bench.telemetry() as telemetry, StealSampler(bench.pid, control_thread) as sampler:
            time.sleep(0.5)
            frames = int(seconds * rate)
            bench.start_reference(frames)
            steal_before = steal_s()
            client.call("set_target", png=target)
            print(f"CONTROL on the real-time sim rod toward A1: {frames} cycles ({seconds} s) at {rate:g} Hz, "
                  f"daemon process with telemetry to an attached client, model {model} ({kind}), planner "
                  f"{config.planner.method}; load average "
                  f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores", flush=True)
            cycles, left, messages = [], None, bench.follow(telemetry)
            while len(cycles) < frames and left is None:
                topic, message = messages.next()
                if topic != "cycle":
                    continue
                if message["mode"] == "CONTROL":
                    timing = message["timing"]
                    cycles.append((timing["lateness"], timing["total"], timing["plan"], message["overruns"],
                                   message["time"], message["chamfer"], timing["cpu"]))
                elif cycles:  # a fault (or anyone's stop) ended CONTROL: report what ran, do not wait forever
                    status = client.status()
                    left = f"{status.mode.value}" + (f" ({status.fault})" if status.fault else "")
            client.call("stop")
            steal = steal_s() - steal_before
            reference_kind, bare = bench.reference(stop=left is not None)
            fifo = bench.control_thread_fifo()
            warnings = [line for line in bench.log().splitlines() if "deadline missed" in line]
    timing = np.array(cycles)
    period = 1.0 / rate
    misses = int(timing[-1, 3] - timing[0, 3])
    episodes, stalls, shared = stall_accounting(timing[:, 4], bare, period)
    if left is not None:
        print(f"  ENDED EARLY after {len(timing)} of {frames} cycles ({len(timing) / rate:.0f} s): the daemon left "
              f"CONTROL for {left}")
    print(f"  control thread: {'SCHED_FIFO ' + str(PRIORITY) if fifo else 'normal priority (FIFO refused)'}; "
          f"reference: {reference_kind}; telemetry: {len(timing)} CONTROL cycles, {messages.lost} lost")
    print(f"  deadline misses (skipped slots): {misses} (target 0) in {episodes} episode(s); bare loop late "
          f"by more than a period {stalls} time(s), {shared} of the miss episodes within 0.5 s of one "
          f"(machine stalls); hypervisor steal during the run {steal:.2f} s")
    print(f"  cycle time (wake -> write): {percentiles_ms(timing[:, 1])}  (period {1000 * period:.1f} ms)")
    print(f"  plan time                 : {percentiles_ms(timing[:, 2])}")
    print(f"  on the CPU, to the write  : {percentiles_ms(timing[:, 6])}")
    print(f"  wake lateness, daemon     : {percentiles_ms(timing[:, 0])}")
    print(f"  wake lateness, bare loop  : {percentiles_ms(bare[:, 1] * 1e3)}")
    median, worst, inflated = cpu_inflation(bare)
    print(f"  bare loop's fixed work on its CPU clock: p50 {median:.3f} ms, max {worst:.1f} ms, {inflated} of "
          f"{len(bare)} cycles over 10x the median (host stalls the guest counts as running, not as steal)")
    print(f"  cycle-time p99 / period: {np.percentile(timing[:, 1], 99) / (1000 * period):.2f}; chamfer to A1 "
          f"median {np.median(timing[:, 5]):.0f} px over the run")
    _print_misses(timing, period, sampler, warnings)


def _print_misses(timing: np.ndarray, period: float, sampler: StealSampler, warnings: list[str]) -> None:
    """Each missed deadline's cycle (the one before the overrun count rose): where its time went, how much of
    it the control thread was on the CPU, and the steal the hypervisor took around it."""
    late = np.flatnonzero(np.diff(timing[:, 3]) > 0)
    if not len(late):
        return
    stalled = 0
    print(f"  the {len(late)} cycle(s) that overran (times in ms; off-CPU = to the write minus on the CPU; a late "
          f"wake-up leaves less of the period; steal around it: all CPUs, and the control thread's CPU alone):")
    for k in late:
        start, total, plan, cpu = timing[k, 4], timing[k, 1], timing[k, 2], timing[k, 6]
        steal = sampler.within(start, start + period) * 1e3
        own = sampler.on_thread_cpu(start, start + period) * 1e3
        stalled += cpu < 0.75 * period * 1e3
        print(f"    t={start - timing[0, 4]:7.1f} s  woke late {timing[k, 0]:5.1f}  to the write {total:5.1f}  plan "
              f"{plan:5.1f}  on the CPU {cpu:5.1f}  off-CPU {total - cpu:5.1f}  steal around it {steal:3.0f}, on "
              f"its CPU {own:3.0f}")
    print(f"  {stalled} of {len(late)} overrunning cycles used under 3/4 of a period of CPU: the thread was kept off "
          f"the CPU, not slowed by its work; the daemon logged {len(warnings)} overrun warning(s) (at most one "
          f"per {OVERRUN_LOG_INTERVAL_S:g} s; each with the cycle's page faults, context switches, collections)"
          f"{':' if warnings else ''}")
    for line in warnings:
        print("    " + line[line.index("deadline missed"):])
