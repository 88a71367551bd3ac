"""One planning step (N = 10 candidates, T = 10) for M = 1 and M = 2: the planner against a naive reference.

The naive reference is the paper's procedure without its two real-time devices: the whole net runs on
every candidate (the conv block recomputed N times on copies of the same image) and the gradient is a
plain ``backward()`` through everything, conv block and weight gradients included; PyTorch defaults
(oneDNN on). The planner: conv once under no_grad, decode-only gradient, oneDNN off while planning.
Both are measured in the same run, interleaved in rounds so that load from other work on the machine
hits them alike, on an untrained DynamicsNet (timing does not depend on the weights) as the eager module,
its TorchScript export, and the planning copy (model.planning_net.planning_net: batch norm folded, frozen,
the torque gradient by an explicit backward pass, the whole step in one call; what the daemon runs), also
with its gradient taken by autograd instead ("planning copy, autograd"), which shows what the explicit pass
saves. Each is timed at normal priority and under SCHED_FIFO (the deployed daemon's control thread; where
not permitted, the second pass says so in a warning and runs at normal priority).

The SCHED_FIFO pass rests FIFO_REST_S every FIFO_RUN_S, outside the timed steps: Linux stops a FIFO thread
for ~50 ms once it has run 950 ms of a second (sched_rt_runtime_us), which the daemon's thread, asleep most
of each period, never meets, but back-to-back steps did (the naive reference's p99 was 64 ms under FIFO
against 18 ms at normal priority, measured here). A fixed pure-Python loop of about 1.5 ms is timed in the
same rounds: its p99 / median is the machine's own spread, against which the planner's can be read.
Target: at least 4x faster than the reference, p99 at most 3 ms.
"""
from __future__ import annotations

import gc
import os
import time

import numpy as np

from bench import fixed_work

N, T = 10, 10
TAU_MAX = 0.2
FIFO_PRIORITY = 50
MACHINE_REFERENCE = "fixed work (machine reference)"
MACHINE_REFERENCE_S = 0.0015
FIFO_RUN_S, FIFO_REST_S = 0.5, 0.06


def _naive_step(module, image, joint, candidates, target, gamma, tau_max):
    """The reference: image (1, C, S, S), joint (1, M, 3), candidates (N, T, M) -> (M,) torque."""
    import torch
    n = candidates.shape[0]
    tau = candidates.clone().requires_grad_(True)
    predicted = module(image.expand(n, -1, -1, -1), joint.expand(n, -1, -1), tau)
    losses = (predicted - target).square().mean(dim=(1, 2))
    best = int(torch.argmin(losses))
    losses[best].backward()
    gradient = tau.grad[best]
    optimised = (tau[best].detach() - gamma * gradient / gradient.norm().clamp_min(1e-12)).clamp(-tau_max,
                                                                                                  tau_max)
    after = (module(image, joint, optimised[None]) - target).square().mean()
    chosen = optimised if float(after.detach()) < float(losses[best].detach()) else tau[best].detach()
    for parameter in module.parameters():
        parameter.grad = None
    return chosen[0]


class _DecodeOnly:
    """The planning copy without ``score`` and ``plan_step``: the planner then takes the gradient by autograd."""

    def __init__(self, net):
        self.encode, self.decode = net.encode, net.decode


def _calibrated_work(seconds: float):
    """A CPU-bound step of about ``seconds`` whose work never changes: its spread is the machine's own
    (preemption, frequency, a busy sibling core), the yardstick for the planner's p99."""
    trial = 20000
    began = time.perf_counter()
    for _ in range(5):
        fixed_work(trial)
    iterations = max(1, int(trial * seconds / ((time.perf_counter() - began) / 5)))
    return lambda: fixed_work(iterations)


def _percentiles(samples: list[float]) -> tuple[float, float]:
    ms = np.asarray(samples) * 1000.0
    return float(np.median(ms)), float(np.percentile(ms, 99))


def measure(m: int, rounds: int, per_round: int, fifo: int = 0) -> dict[str, tuple[float, float]]:
    """(median ms, p99 ms) of each variant for M = m; ``fifo`` > 0: timed under SCHED_FIFO at that priority
    (the daemon's control thread as deployed, daemon.hygiene), if permitted."""
    import torch

    from model.config import PlannerConfig
    from model.export import script
    from model.net import DynamicsNet, NetSpec
    from model.perception import blurred_target
    from model.planner import Planner
    from model.planning_net import planning_net

    torch.manual_seed(m)
    net = DynamicsNet(NetSpec(3, m, T)).eval()
    copy = planning_net(net)
    modules = {"eager": net, "torchscript": script(net), "planning copy": copy,
               "planning copy, autograd": _DecodeOnly(copy)}
    mask = np.zeros((64, 64), np.uint8)
    mask[8:40, 30:34] = 1
    rng = np.random.default_rng(0)
    image = (rng.random((3, 64, 64)) < 0.1).astype(np.float32)
    joint = np.zeros((m, 3))
    steps = {}
    for name, module in modules.items():
        planner = Planner(module, PlannerConfig(method="mixed"), [TAU_MAX] * m, T, seed=0)
        planner.set_target(mask)
        steps[f"planner, {name}"] = (lambda p=planner: p.plan(image, joint))
    image_t, joint_t = torch.from_numpy(image)[None], torch.zeros(1, m, 3)
    target_t = torch.from_numpy(blurred_target(mask))
    candidates = (torch.rand(N, T, m, generator=torch.Generator().manual_seed(1)) * 2 - 1) * TAU_MAX
    for name in ("eager", "torchscript"):
        module = modules[name]
        steps[f"naive reference, {name}"] = (
            lambda mod=module: _naive_step(mod, image_t, joint_t, candidates, target_t, 0.25 * TAU_MAX, TAU_MAX))
    steps[MACHINE_REFERENCE] = _calibrated_work(MACHINE_REFERENCE_S)
    for step in steps.values():  # warm-up: TorchScript profiles and optimises on its first calls
        for _ in range(25):
            step()
    from daemon.hygiene import normal_priority, realtime_thread
    gc.collect()
    gc.freeze()
    samples: dict[str, list[float]] = {name: [] for name in steps}
    realtime = realtime_thread(fifo)
    rest_due = time.perf_counter() + FIFO_RUN_S
    try:
        for _ in range(rounds):
            for name, step in steps.items():
                for _ in range(per_round):
                    if realtime and time.perf_counter() > rest_due:  # stay clear of RT throttling
                        time.sleep(FIFO_REST_S)
                        rest_due = time.perf_counter() + FIFO_RUN_S
                    began = time.perf_counter()
                    step()
                    samples[name].append(time.perf_counter() - began)
    finally:
        normal_priority()
        gc.unfreeze()
    return {name: _percentiles(values) for name, values in samples.items()}


def run(quick: bool) -> None:
    import torch
    torch.set_num_threads(1)
    rounds, per_round = (3, 30) if quick else (10, 100)
    print(f"one planning step, N={N}, T={T}, {rounds * per_round} steps per variant, 1 torch thread; "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores at the start")
    for m, fifo in ((1, 0), (2, 0), (1, FIFO_PRIORITY), (2, FIFO_PRIORITY)):
        figures = measure(m, rounds, per_round, fifo)
        print(f"\nM = {m}, " + (f"SCHED_FIFO {fifo} (as the daemon's control thread runs)" if fifo else
                                "normal priority"))
        print(f"  {'variant':<36} {'median ms':>10} {'p99 ms':>8}")
        for name, (median, p99) in figures.items():
            print(f"  {name:<36} {median:>10.3f} {p99:>8.3f}")
        reference = figures["naive reference, torchscript"][0]
        for name in ("torchscript", "planning copy, autograd", "planning copy"):
            median, p99 = figures[f"planner, {name}"]
            print(f"  speed-up of planner, {name} over naive torchscript: {reference / median:.1f}x "
                  f"(target >= 4x); p99 {p99:.2f} ms (target <= 3 ms)")
        eager_ratio = figures["naive reference, eager"][0] / figures["planner, eager"][0]
        print(f"  speed-up of planner, eager over naive eager: {eager_ratio:.1f}x")
        median, p99 = figures[MACHINE_REFERENCE]
        print(f"  machine reference (the same pure-Python work every step): p99 / median {p99 / median:.2f}; "
              f"planning copy: {figures['planner, planning copy'][1] / figures['planner, planning copy'][0]:.2f}")
