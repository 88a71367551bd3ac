"""Lockstep throughput of every sim scene: camera frames per second including rendering, as the daemon
drives them (camera read, motor read, motor write per 30 Hz cycle, through the registry's sim backends),
and the real-time factor (frames/s / 30). Reference in the same run: the same physics without the camera
(world.advance_to per cycle, no rendering); the ratio says what the camera costs.

Targets (issue 2): at least 50x real time for rod and string, 10x for cloth, on the 2-core machine.
Both wall-clock and process-CPU rates are printed: on a shared machine the wall rate falls with other
work, the CPU rate much less.
"""
from __future__ import annotations

import os
import time


from daemon.config import load_config
from drivers.clock import LockstepClock
from drivers.registry import BackendContext, create_camera, create_motor_bus
from drivers.excitation import RandomTorque
from sim_backend.scenes import SCENE_BUILDERS

FPS = 30
TARGET_FACTOR = {"rod": 50, "string": 50, "string_floor": 50, "cloth": 10}


def _timed(run) -> tuple[float, float]:
    wall, cpu = time.perf_counter(), time.process_time()
    run()
    return time.perf_counter() - wall, time.process_time() - cpu


def with_camera(scene: str, frames: int, seed: int = 0) -> tuple[float, float]:
    """(wall s, cpu s) for ``frames`` daemon-like cycles with the camera rendering every frame."""
    config = load_config(None, [f"sim.scene={scene}", "sim.clock=lockstep", f"sim.seed={seed}"])
    context = BackendContext(config, LockstepClock())
    camera, bus = create_camera(config.camera, context), create_motor_bus(config.motors, context)
    camera.connect()
    bus.connect()
    bus.activate()
    policy = RandomTorque(bus.tau_max, 0.1, seed=seed)

    def run():
        for k in range(1, frames + 1):
            context.clock.sleep_until(k / FPS)
            camera.read()
            bus.read()
            bus.write(policy.next())

    try:
        return _timed(run)
    finally:
        bus.disconnect()
        camera.disconnect()


def physics_only(scene: str, frames: int, seed: int = 0) -> tuple[float, float]:
    """(wall s, cpu s) for ``frames`` cycles of the same world and torque without any rendering."""
    config = load_config(None, [f"sim.scene={scene}", "sim.clock=lockstep", f"sim.seed={seed}"])
    clock = LockstepClock()
    world = SCENE_BUILDERS[scene](config.sim, clock)
    world.set_torque_enabled(True)
    policy = RandomTorque(world.tau_max, 0.1, seed=seed)

    def run():
        for k in range(1, frames + 1):
            world.advance_to(k / FPS)
            world.read_sensors()
            world.apply_torque(policy.next())

    return _timed(run)


def run(quick: bool) -> None:
    frames = 90 if quick else 900
    print(f"lockstep, {frames} frames of 1/30 s per scene, physics at the default sim.physics_hz; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores at the start")
    header = (f"{'scene':<13} {'frames/s':>9} {'x real time':>11} {'target':>7} {'cpu frames/s':>13} "
              f"{'physics-only f/s':>17} {'camera cost':>12}")
    print(header)
    print("-" * len(header))
    for scene in SCENE_BUILDERS:
        wall, cpu = with_camera(scene, frames)
        ref_wall, _ = physics_only(scene, frames)
        fps, ref_fps = frames / wall, frames / ref_wall
        target = TARGET_FACTOR.get(scene, 10)
        verdict = "ok" if fps / FPS >= target else "BELOW"
        print(f"{scene:<13} {fps:>9.0f} {fps / FPS:>10.1f}x {target:>5}x {frames / cpu:>13.0f} "
              f"{ref_fps:>17.0f} {ref_fps / fps:>11.2f}x  {verdict}")
    print("camera cost = physics-only rate / rate with the camera (the reference, same run)")
