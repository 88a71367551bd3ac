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
import time

import numpy as np

from bench.realtime_daemon import PRIORITY, BenchDaemon, percentiles_ms, stall_accounting
from daemon.machine import steal_s
from daemon.loop_values import RecordDone


def run(quick: bool) -> None:
    seconds = 20 if quick else 600
    with BenchDaemon("dnb") as bench:
        client, rate = bench.client, bench.rate_hz
        with bench.telemetry() as telemetry:
            time.sleep(0.5)
            bench.start_reference(int(seconds * rate))
            steal_before = steal_s()
            started = client.call("record", minutes=seconds / 60.0, out_dir=str(bench.home / "data"))
            print(f"RECORD on the real-time sim rod: {started['frames']} cycles ({seconds} s) at {rate:g} Hz, "
                  f"daemon process with telemetry to an attached client; load average {os.getloadavg()[0]:.2f} "
                  f"on {os.cpu_count()} cores", flush=True)
            cycles, images, done, polls = [], 0, None, 0
            last_poll, messages = time.monotonic(), bench.follow(telemetry)
            while done is None:
                topic, message = messages.next()
                if topic == "cycle":
                    if message["mode"] == "RECORD":
                        cycles.append((message["timing"]["lateness"], message["timing"]["total"],
                                       message["overruns"], message["time"]))
                elif topic == "image":
                    images += 1
                elif message["kind"] == RecordDone.kind and message["path"] == started["path"]:
                    done = message
                if time.monotonic() - last_poll >= 1.0:
                    last_poll = time.monotonic()
                    client.call("status")
                    polls += 1
            status = client.status()
            steal = steal_s() - steal_before
            reference_kind, reference = bench.reference()
            fifo = bench.control_thread_fifo()
            niced = "nice -10 not permitted" not in bench.log()
    timing = np.array(cycles)
    reference_lateness = reference[:, 1] * 1e3
    misses = int(timing[-1, 2] - timing[0, 2])
    episodes, stalls, shared = stall_accounting(timing[:, 3], reference, 1.0 / rate)
    print(f"  control thread: {'SCHED_FIFO ' + str(PRIORITY) if fifo else 'normal priority (FIFO not permitted)'}"
          f"{', other threads nice -10' if niced else ''}; reference: {reference_kind}")
    print(f"  cycles seen {len(timing)} of {started['frames']}; dataset {done['frames']} frames, "
          f"{done['dropped']} dropped; telemetry: {len(timing)} cycle + {images} image messages, {messages.lost} lost; "
          f"{polls} status polls")
    print(f"  deadline misses (skipped slots): {misses} (target 0) in {episodes} episode(s); daemon total "
          f"overruns {status.overruns}")
    print(f"  bare loop late by more than a period: {stalls} time(s); daemon miss episodes within 0.5 s of "
          f"one: {shared} of {episodes} (machine stalls the loop could not avoid); CPU time taken by the "
          f"hypervisor (steal) during the run: {steal:.2f} s")
    print(f"  wake lateness, daemon loop : {percentiles_ms(timing[:, 0])}")
    print(f"  wake lateness, bare loop   : {percentiles_ms(reference_lateness)}")
    print(f"  cycle time (wake -> write) : {percentiles_ms(timing[:, 1])}  (period {1000 / rate:.1f} ms)")
    ratio = np.percentile(timing[:, 0], 99) / max(np.percentile(reference_lateness, 99), 1e-6)
    print(f"  lateness p99 daemon / bare loop: {ratio:.2f} (target p99 <= 2 ms: "
          f"{'met' if np.percentile(timing[:, 0], 99) <= 2.0 else 'NOT met'})")
