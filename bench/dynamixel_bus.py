"""Dynamixel bus over the XM430 emulator (a pty, the emulator in its own process, 2 motors, 1 Mbps).

1. One control cycle, DynamixelMotorBus.read() + write(): one sync read of the 15-byte state block and one
   Goal Current sync write, decoded to SI. Reference: the same two transactions with the stock SDK
   (GroupSyncRead + GroupSyncWrite on a stock PortHandler), no decoding.
2. The per-cycle cost of a silent motor (motor 2 never answers): the bus with its packet timeout matched to
   a 1 ms latency timer, against the stock SDK PortHandler (LATENCY_TIMER = 16 ms) doing the same sync read.
3. The daemon's loop in RECORD mode at 30 Hz in real time for 1 minute (10 s with --quick) with the
   Dynamixel backend on the emulator, whose motor swings the simulated rod (the sim's XM430 model), and the
   sim camera: frames recorded, deadline misses (overruns), lateness and cycle time, the dataset's gaps.
   (The sim camera renders its own world, so the pictures do not follow the emulated rod: this measures
   timing and the data path, not the model.) Reference: the same loop on the sim motor bus.
A pty has no baud-rate transmission time, so on a real U2D2 at 1 Mbps add about 0.6 ms per cycle.
"""
from __future__ import annotations

import gc
import os
import sys
import tempfile
import time
from dataclasses import dataclass

import numpy as np

from drivers.config import MotorsConfig
from drivers.dynamixel import control_table as ct
from drivers.dynamixel.bus import DynamixelMotorBus
from drivers.dynamixel.emulator import EmulatorSettings, Fault, Xm430Emulator
from drivers.dynamixel.plant import PlantSpec
from drivers.dynamixel.sdk import import_sdk
from drivers.errors import DeviceError

IDS = (1, 2)
FIFO_PRIORITY = 50  # a daemon.sched_fifo_priority for the lab PC (1..99; needs LimitRTPRIO or root)


def _stats_ms(samples: list[float]) -> tuple[float, float, float]:
    values = np.asarray(samples) * 1000.0
    return float(np.median(values)), float(np.percentile(values, 99)), float(values.max())


def _bus_cycles(bus: DynamixelMotorBus, cycles: int) -> list[float]:
    times = []
    torque = np.array([0.05, -0.05])
    for k in range(cycles):
        started = time.perf_counter()
        bus.read()
        bus.write(torque if k % 2 else -torque)
        times.append(time.perf_counter() - started)
    return times


def _stock_sdk(port_name: str, cycles: int) -> list[float]:
    """The same transactions through the stock SDK objects (reads the indirect block set up by the bus)."""
    sdk = import_sdk()
    port = sdk.PortHandler(port_name)
    port.openPort()
    port.setBaudRate(1_000_000)
    ph = sdk.PacketHandler(2.0)
    reader = sdk.GroupSyncRead(port, ph, ct.INDIRECT_DATA_1, ct.STATE_LAYOUT.length)
    writer = sdk.GroupSyncWrite(port, ph, ct.GOAL_CURRENT.address, 2)
    for motor_id in IDS:
        reader.addParam(motor_id)
        writer.addParam(motor_id, [0, 0])
    times = []
    try:
        for _ in range(cycles):
            started = time.perf_counter()
            reader.txRxPacket()
            writer.txPacket()
            times.append(time.perf_counter() - started)
    finally:
        port.closePort()
    return times


@dataclass(frozen=True)
class RecordRun:
    """What a RECORD run on the emulator measured. Times in ms; joint_range: (min, max) rad recorded."""

    frames_planned: int
    frames: int
    dropped: int
    overruns: int
    segments: list
    lateness_p50: float
    lateness_p99: float
    cycle_p50: float
    cycle_p99: float
    fault: object
    joint_range: tuple
    bus_errors: tuple


def record_on_emulator(seconds: float, out_dir: str, motors: str = "dynamixel", fifo_priority: int = 0,
                       overrides: tuple[str, ...] = ()) -> RecordRun:
    """The daemon's ControlLoop (daemon.assembly.build_loop, RECORD via daemon.recording.RecordingFactory)
    at 30 Hz on the real clock for ``seconds``; motors "dynamixel" (the emulator + simulated rod) or "sim".

    fifo_priority > 0 runs it as the daemon runs with ``daemon.sched_fifo_priority``: the interpreter's
    switch interval and gc.freeze after warm-up (daemon.hygiene), SCHED_FIFO for this thread (restored
    after), and the emulator process one step above it (real motors have their own processors).
    overrides: extra ``section.key=value`` config overrides."""
    from daemon import hygiene
    from daemon.assembly import build_loop, source_name
    from daemon.config import load_config
    from daemon.records import Mode
    from daemon.recording import RecordingFactory
    from model.dataset import open_dataset

    rod = PlantSpec("drivers.dynamixel.plant:scene_plant", {"scene": "rod"})
    settings = EmulatorSettings(ids=(1,), plant=rod, realtime_priority=fifo_priority + 1 if fifo_priority else 0)
    with Xm430Emulator(settings) as emulator:
        base_overrides = ["camera.type=sim", "sim.scene=rod", "sim.clock=realtime", "daemon.rate_hz=30"]
        if motors == "dynamixel":
            base_overrides += ["motors.type=dynamixel", f"motors.port={emulator.port}", "motors.ids=[1]",
                          "motors.model=XM430-W350"]
        config = load_config(None, [*base_overrides, *overrides])
        timings = []
        loop = build_loop(config, sinks=[lambda record: timings.append(record.timing)])
        switch_interval = sys.getswitchinterval()
        with loop:
            factory = RecordingFactory(config, loop, source_name(config))
            session = factory.create(minutes=seconds / 60.0, out_dir=out_dir)
            loop.run(cycles=15)  # IDLE warm-up: devices open, first frames in
            realtime = False
            if fifo_priority:
                hygiene.configure_interpreter()
                hygiene.freeze_gc()
                realtime = hygiene.realtime_thread(fifo_priority)
            try:
                loop.mailbox.post(lambda: loop.start_record(session))  # as the daemon does: at a cycle start
                timings.clear()
                loop.run(until=lambda record: loop.mode is not Mode.RECORD)
            finally:
                if realtime:
                    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
                sys.setswitchinterval(switch_interval)
                gc.unfreeze()
            overruns = loop.overruns
            fault = loop.status().fault
            health = getattr(loop.motors, "health", None)
        dataset = open_dataset(session.path)
        lateness = np.array([t.lateness for t in timings]) * 1000.0
        total = np.array([t.total for t in timings]) * 1000.0
        position = dataset.position
        return RecordRun(session.total, len(dataset), session.dropped, overruns, dataset.segments(),
                         float(np.median(lateness)), float(np.percentile(lateness, 99)),
                         float(np.median(total)), float(np.percentile(total, 99)), fault,
                         (float(position.min()), float(position.max())),
                         health.total_errors if health is not None else ())


def _report_record(name: str, run: RecordRun) -> None:
    print(f"RECORD {name}: {run.frames}/{run.frames_planned} frames in the dataset, {run.dropped} dropped, "
          f"{run.overruns} deadline misses, segments {run.segments}; lateness p50 {run.lateness_p50:.2f} ms "
          f"p99 {run.lateness_p99:.2f} ms; cycle p50 {run.cycle_p50:.2f} ms p99 {run.cycle_p99:.2f} ms; "
          f"joint range {run.joint_range[0]:+.2f}..{run.joint_range[1]:+.2f} rad; bus errors {run.bus_errors}; "
          f"fault {run.fault}", flush=True)


def run(quick: bool) -> None:
    cycles = 300 if quick else 3000
    silent_cycles = 30 if quick else 200
    print("2 XM430 on the emulator (pty, 1 Mbps nominal); measured on the shared 2-core machine with other "
          "work running", flush=True)
    with Xm430Emulator(EmulatorSettings(ids=IDS)) as emulator:
        config = MotorsConfig(type="dynamixel", port=emulator.port, ids=IDS, model="XM430-W350",
                              latency_timer_ms=1, max_consecutive_errors=10 ** 9, watchdog_ms=0)
        bus = DynamixelMotorBus(config, clock=time.monotonic)
        bus.connect()
        try:
            bus.activate()
            _bus_cycles(bus, 50)
            ours = _stats_ms(_bus_cycles(bus, cycles))
            bus.deactivate()
        finally:
            bus.disconnect()
        stock = _stats_ms(_stock_sdk(emulator.port, cycles))
        print(f"cycle (sync read + sync write), {cycles} cycles: dnctl bus median {ours[0]:.3f} ms, p99 "
              f"{ours[1]:.3f} ms, max {ours[2]:.3f} ms; stock SDK median {stock[0]:.3f} ms, p99 {stock[1]:.3f} ms; "
              f"ratio (bus / stock, median) {ours[0] / stock[0]:.2f}")

        bus = DynamixelMotorBus(config, clock=time.monotonic)
        bus.connect()
        try:
            bus.activate()
            emulator.inject(2, Fault("no_reply"))
            matched = _stats_ms(_bus_cycles(bus, silent_cycles))
            stale = bus.health.stale
        finally:
            try:
                bus.disconnect()  # the port is closed whatever happens
            except DeviceError:
                pass  # expected: motor 2 cannot confirm its torque off
        default = _stats_ms(_stock_sdk(emulator.port, silent_cycles))
        print(f"motor 2 silent, {silent_cycles} cycles: matched timeout (1 ms latency) median {matched[0]:.2f} ms, "
              f"p99 {matched[1]:.2f} ms; SDK default (LATENCY_TIMER 16) median {default[0]:.2f} ms, p99 "
              f"{default[1]:.2f} ms; ratio (default / matched) {default[0] / matched[0]:.1f}x; a 30 Hz cycle is "
              f"33.3 ms (stale after the run: {stale})")

    seconds = 10.0 if quick else 60.0
    with tempfile.TemporaryDirectory(prefix="dnctl-bench-record-") as out_dir:
        dynamixel = record_on_emulator(seconds, out_dir, motors="dynamixel", fifo_priority=FIFO_PRIORITY)
        _report_record(f"{seconds:.0f} s, Dynamixel on the emulator, daemon.sched_fifo_priority={FIFO_PRIORITY}",
                       dynamixel)
        plain = record_on_emulator(seconds, out_dir, motors="dynamixel")
        _report_record(f"{seconds:.0f} s, Dynamixel on the emulator, normal priority", plain)
        reference = record_on_emulator(seconds, out_dir, motors="sim", fifo_priority=FIFO_PRIORITY)
        _report_record(f"{seconds:.0f} s, sim motor bus, sched_fifo_priority={FIFO_PRIORITY} (reference)", reference)
    print(f"RECORD cycle p99 ratio (dynamixel / sim motor bus, both FIFO) "
          f"{dynamixel.cycle_p99 / reference.cycle_p99:.2f}")
