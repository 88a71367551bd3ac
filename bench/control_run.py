"""A 10-minute (18,000-cycle) real-time CONTROL run on the simulated rod: deadline misses and cycle times.

The daemon's loop (daemon.assembly.build_loop, real clock, sim devices, the daemon's process set-up from
daemon.hygiene with the control thread at SCHED_FIFO 20 as in systemd/dnctl.toml) runs the daemon's CONTROL policy
(daemon.control.create_control_policy: planning copy, Mixed, the configured anytime setting) toward the
rod's A1 target. The model is /work/team/models/rod_T10.pt or $DNCTL_BENCH_MODEL when present, else an
untrained rod model exported for the run (the cost of a cycle does not depend on the weights). Reference in
the same run: the cycle budget, one period (33.3 ms at 30 Hz). Target: 0 deadline misses. ``--quick``:
30 seconds.
"""
from __future__ import annotations

import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

TEAM_MODEL = Path("/work/team/models/rod_T10.pt")
DEPLOYED_FIFO_PRIORITY = 20  # systemd/dnctl.toml


def _model_path(directory: str) -> tuple[Path, str]:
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
    path = Path(directory) / "rod_T10_untrained.pt"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        export_model(net, make_metadata(net, 0.2), path)
    return path, "untrained (timing only)"


def run(quick: bool) -> None:
    from daemon import hygiene
    from daemon.assembly import build_loop, hardware_spec
    from daemon.config import load_config
    from daemon.control import create_control_policy, run_episode
    from daemon.loop import ModelInfo
    from model.loading import load_model
    from tools.cmd_eval import TARGETS, render_target, scene_config

    seconds = 30 if quick else 600
    config = load_config(None, ["sim.scene=rod", "sim.clock=realtime",
                                f"daemon.sched_fifo_priority={DEPLOYED_FIFO_PRIORITY}"])
    # The daemon's process set-up (daemon/service.py), so the loop runs as deployed.
    hygiene.configure_interpreter()
    hygiene.prepare_torch(config.daemon.torch_threads)
    hygiene.prepare_opencv()
    with tempfile.TemporaryDirectory() as directory:
        path, kind = _model_path(directory)
        loaded = load_model(path, expect=hardware_spec(build_loop(config), config))
        policy = create_control_policy(loaded, config, np.array(loaded.metadata.tau_max))
        target = render_target(scene_config(config, "rod", 1000), TARGETS["rod"][0])
        meta = loaded.metadata
        info = ModelInfo(str(path), meta.horizon, meta.num_actuators, meta.channels, meta.image_size)
        cycles = int(seconds * config.daemon.rate_hz)
        print(f"real-time CONTROL on the sim rod toward A1, {cycles} cycles ({seconds} s) at "
              f"{config.daemon.rate_hz:g} Hz, model {path} ({kind}), planner {config.planner.method}, "
              f"anytime {config.planner.anytime}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} "
              "cores (other work was running)")
        hygiene.freeze_gc()
        fifo = hygiene.realtime_thread(config.daemon.sched_fifo_priority)
        priority = config.daemon.sched_fifo_priority
        print(f"  control thread: {f'SCHED_FIFO {priority}' if fifo else 'normal priority (FIFO refused)'}")
        began = time.monotonic()
        try:
            trace = run_episode(config, policy, target, cycles, info)
        finally:
            hygiene.normal_priority()
        wall = time.monotonic() - began
    period_ms = 1000.0 / config.daemon.rate_hz
    print(f"  cycles run {len(trace.chamfer)} in {wall:.1f} s wall; deadline misses (skipped slots) "
          f"{trace.overruns} (target 0)")
    for name, values in (("cycle time", trace.cycle_ms), ("plan time", trace.plan_ms),
                         ("wake lateness", trace.lateness_ms)):
        print(f"  {name:<14} p50 {np.percentile(values, 50):6.2f} ms  p99 {np.percentile(values, 99):6.2f} ms  "
              f"max {values.max():6.2f} ms")
    p99 = np.percentile(trace.cycle_ms, 99)
    print(f"  cycle-time p99 / period: {p99 / period_ms:.2f} (budget {period_ms:.1f} ms); chamfer median "
          f"{np.median(trace.chamfer):.0f} px")
