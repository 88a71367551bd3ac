"""``python -m bench [NAME ...]``: run the benchmarks listed here (all by default), in this order.

Each module has ``run(quick: bool) -> None`` and prints its own figures. Names are the module names
without the ``bench.`` prefix. ``--quick`` shortens the long runs (for a smoke check, not for figures).
"""
from __future__ import annotations

import argparse
import importlib
import time

BENCHMARKS: tuple[str, ...] = (
    "planner",        # one planning step against the naive reference (issue 6)
    "control_run",    # 10 minutes of real-time CONTROL on the sim rod: deadline misses, cycle p99 (issue 6)
    "loop_timing",    # 10 minutes of the real-time daemon (RECORD, telemetry, client): misses, lateness (issue 3)
    "perception",     # perception + flow per frame, flow methods' speed and accuracy (issue 4)
    "recording",      # lockstep `dnctl record --minutes 6` throughput; 1 real-time minute, 0 gaps (issue 4)
    "sim_throughput",  # lockstep frames/s per scene incl. rendering, x real time; physics-only reference (issue 2)
    "dynamixel_bus",  # sync read + write round trip over the XM430 emulator; silent-motor cost (issue 7)
    "training",       # Dynamics-Net on 10,800 frames per scene, T = 10: time, chamfer vs copy baseline (issue 5)
)


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m bench")
    parser.add_argument("names", nargs="*", help=f"subset of: {', '.join(BENCHMARKS)}")
    parser.add_argument("--quick", action="store_true", help="short runs (smoke check, figures not meaningful)")
    args = parser.parse_args()
    unknown = set(args.names) - set(BENCHMARKS)
    if unknown:
        parser.error(f"unknown benchmark(s): {', '.join(sorted(unknown))}")
    for name in args.names or BENCHMARKS:
        started = time.monotonic()
        print(f"\n=== {name} ===", flush=True)
        importlib.import_module(f"bench.{name}").run(quick=args.quick)
        print(f"--- {name}: {time.monotonic() - started:.1f} s", flush=True)


if __name__ == "__main__":
    main()
