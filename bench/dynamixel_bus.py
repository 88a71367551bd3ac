"""Dynamixel bus over the XM430 emulator (a pty, the emulator in its own process, 2 motors, 1 Mbps).

1. One control cycle, DynamixelMotorBus.read() + write(): one sync read of the 15-byte state block and one
   Goal Current sync write, decoded to SI. Reference: the same two transactions with the stock SDK
   (GroupSyncRead + GroupSyncWrite on a stock PortHandler), no decoding.
2. The per-cycle cost of a silent motor (motor 2 never answers): the bus with its packet timeout matched to
   a 1 ms latency timer, against the stock SDK PortHandler (LATENCY_TIMER = 16 ms) doing the same sync read.
3. The daemon in RECORD mode at 30 Hz in real time for 1 minute (6 s with --quick): a `dnctl daemon`
   process with the Dynamixel backend on the emulator, whose motor swings the simulated rod (the sim's
   XM430 model), and the sim camera; `dnctl record --minutes 1`, then `dnctl dataset info`: frames, gaps
   (= skipped slots, the deadline misses), dropped. Control thread at SCHED_FIFO (as the systemd unit runs
   it), the emulator one step above; motors.latency_timer_ms = PTY_LATENCY_MS (see there); once with the
   default fault tolerance and once tolerant of transport stalls (a pty under a saturated CPU can stall for
   100 ms and more). Reference: the same daemon on the sim motor bus. (The sim camera renders its own
   world, so the pictures do not follow the emulated rod: this measures timing and the data path, not the
   model.) ``record_on_emulator`` is the same run in-process (the daemon's ControlLoop), for the tests.
   Before them, the pty transport alone (echo round trips for as long as one recording): its stalls are
   what the emulator runs cannot be better than.
A pty has no baud-rate transmission time, so on a real U2D2 at 1 Mbps add about 0.6 ms per cycle.
"""
from __future__ import annotations

import gc
import os
import select
import subprocess
import sys
import time
import tty
from dataclasses import dataclass
from typing import Optional

import numpy as np

from bench.realtime_daemon import BenchDaemon
from daemon import hygiene
from drivers.config import MotorsConfig
from drivers.dynamixel import control_table as ct
from drivers.dynamixel.bus import DynamixelMotorBus
from drivers.dynamixel.emulator import EmulatorSettings, Fault, Xm430Emulator
from drivers.dynamixel.plant import PlantSpec
from drivers.dynamixel.sdk import import_sdk
from drivers.errors import DeviceError

IDS = (1, 2)
# The emulator's transport is a pty, not an FTDI chip: under a saturated CPU the kernel's tty work (normal
# priority) delays bytes by up to ~8 ms (measured here: echo between two SCHED_FIFO processes, p99 3.8 ms,
# max 8 ms). The RECORD runs match the packet timeout to that transport, as the daemon matches it to a 1 ms
# FTDI timer on hardware: 2 * 8 + 2 = 18 ms, so one late reply is neither a false error nor a missed slot.
PTY_LATENCY_MS = 8
FIFO_PRIORITY = 50  # a daemon.sched_fifo_priority for the lab PC (1..99; needs LimitRTPRIO or root)


def _stats_ms(samples: list[float]) -> tuple[float, float, float]:
    values = np.asarray(samples) * 1000.0
    return float(np.median(values)), float(np.percentile(values, 99)), float(values.max())


# Silent reads in a row per run (motors.max_consecutive_errors allows at most 10 before a fault).
TOLERATED = 9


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


@dataclass(frozen=True, kw_only=True)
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
    from daemon.assembly import build_loop, source_name
    from daemon.config import load_config
    from daemon.loop_values import Mode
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
                    hygiene.normal_priority()
                sys.setswitchinterval(switch_interval)
                gc.unfreeze()
            overruns = loop.overruns
            fault = loop.status().fault
            health = getattr(loop.motors, "health", None)
        dataset = open_dataset(session.path)
        lateness = np.array([t.lateness for t in timings]) * 1000.0
        total = np.array([t.total for t in timings]) * 1000.0
        position = dataset.position
        return RecordRun(frames_planned=session.total, frames=len(dataset), dropped=session.dropped,
                         overruns=overruns, segments=dataset.segments(),
                         lateness_p50=float(np.median(lateness)), lateness_p99=float(np.percentile(lateness, 99)),
                         cycle_p50=float(np.median(total)), cycle_p99=float(np.percentile(total, 99)), fault=fault,
                         joint_range=(float(position.min()), float(position.max())),
                         bus_errors=health.total_errors if health is not None else ())


def emulated_robot_daemon(port: Optional[str], fifo_priority: int, motors_extra: str = "") -> BenchDaemon:
    """A `dnctl daemon` on the sim camera and either the emulated Dynamixel bus (``port`` of a running
    emulator) or, with ``port`` None, the sim motor bus; ``motors_extra``: more TOML lines for [motors]."""
    motors = (f'[motors]\ntype = "dynamixel"\nport = "{port}"\nids = [1]\nmodel = "XM430-W350"\n'
              f"latency_timer_ms = {PTY_LATENCY_MS}\n{motors_extra}" if port else "")
    return BenchDaemon("dnx", f'[camera]\ntype = "sim"\n{motors}[sim]\nscene = "rod"\nclock = "realtime"\n',
                       fifo_priority=fifo_priority, client_timeout_s=5.0)


def record_with_fault(daemon: BenchDaemon, minutes: float) -> tuple[dict, str]:
    """`dnctl record` then `dnctl dataset info --json` of the result; and the fault that ended it early
    ("" if none: then the recording is complete)."""
    _, result, info = daemon.record(minutes)
    faults = [line.split("FAULT: ", 1)[1] for line in daemon.log().splitlines() if "FAULT: " in line]
    fault = faults[0] if faults else ("" if result.returncode == 0 else result.stderr.strip())
    return info, fault


def record_through_the_daemon(minutes: float, dynamixel: bool, fifo_priority: int,
                              motors_extra: str = "") -> tuple[dict, str, bool]:
    """(dataset info, fault or "", whether FIFO was granted) of one `dnctl record` on a fresh daemon;
    ``motors_extra``: more TOML lines for its [motors] section."""
    rod = PlantSpec("drivers.dynamixel.plant:scene_plant", {"scene": "rod"})
    settings = EmulatorSettings(ids=(1,), plant=rod, realtime_priority=fifo_priority + 1 if fifo_priority else 0)
    with Xm430Emulator(settings) as emulator:
        with emulated_robot_daemon(emulator.port if dynamixel else None, fifo_priority, motors_extra) as daemon:
            info, fault = record_with_fault(daemon, minutes)
            granted = not daemon.fifo_refused()
    return info, fault, granted


_ECHO = """
import os, select, sys, tty
fd = os.open(sys.argv[1], os.O_RDWR | os.O_NOCTTY)
tty.setraw(fd)
if int(sys.argv[2]):
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[2])))
    except OSError:
        pass
while True:
    select.select([fd], [], [])
    data = os.read(fd, 256)
    if data == b"q":
        break
    os.write(fd, data)
"""


def pty_echo(seconds: float, fifo_priority: int) -> tuple[float, float, float]:
    """The transport alone: 20-byte round trips every 33 ms through a pty to an echo process, both at
    SCHED_FIFO ``fifo_priority`` (0: normal). (median, p99, max) ms."""
    master, slave = os.openpty()
    tty.setraw(slave)
    echo = subprocess.Popen([sys.executable, "-c", _ECHO, os.ttyname(slave), str(fifo_priority)])
    realtime = False
    times = []
    try:
        time.sleep(0.3)
        realtime = hygiene.realtime_thread(fifo_priority)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            started = time.perf_counter()
            os.write(master, b"x" * 20)
            got = 0
            while got < 20:
                if not select.select([master], [], [], 1.0)[0]:
                    raise RuntimeError("the pty echo process stopped answering (no byte back within 1 s)")
                got += len(os.read(master, 256))
            times.append(time.perf_counter() - started)
            time.sleep(1 / 30)
    finally:
        if realtime:
            hygiene.normal_priority()
        try:
            os.write(master, b"q")
            echo.wait(5)
        except (OSError, subprocess.TimeoutExpired):
            echo.kill()
            echo.wait()
        finally:
            os.close(master)
            os.close(slave)
    return _stats_ms(times)


def run(quick: bool) -> None:
    cycles = 300 if quick else 3000
    silent_cycles = 30 if quick else 200
    print(f"2 XM430 on the emulator (pty, 1 Mbps nominal); load average {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} cores at the start", flush=True)
    with Xm430Emulator(EmulatorSettings(ids=IDS)) as emulator:
        config = MotorsConfig(type="dynamixel", port=emulator.port, ids=IDS, model="XM430-W350",
                              latency_timer_ms=1, max_consecutive_errors=TOLERATED + 1, watchdog_ms=0)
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
            silent = []
            while len(silent) < silent_cycles:  # in runs the bus tolerates, each ended by one answered read
                emulator.inject(2, Fault("no_reply", count=TOLERATED))
                silent += _bus_cycles(bus, TOLERATED)
                stale = bus.health.stale
                _bus_cycles(bus, 1)  # motor 2 answers again: the bus's count of lost replies starts over
            matched = _stats_ms(silent[:silent_cycles])
        finally:
            try:
                bus.disconnect()  # the port is closed whatever happens
            except DeviceError:
                pass  # expected: motor 2 cannot confirm its torque off
        emulator.inject(2, Fault("no_reply"))  # silent for the stock SDK's reads throughout (it tolerates all)
        default = _stats_ms(_stock_sdk(emulator.port, silent_cycles))
        print(f"motor 2 silent, {silent_cycles} cycles: matched timeout (1 ms latency) median {matched[0]:.2f} ms, "
              f"p99 {matched[1]:.2f} ms; SDK default (LATENCY_TIMER 16) median {default[0]:.2f} ms, p99 "
              f"{default[1]:.2f} ms; ratio (default / matched) {default[0] / matched[0]:.1f}x; a 30 Hz cycle is "
              f"33.3 ms (stale after the run: {stale})")

    minutes = 0.1 if quick else 1.0
    expected = round(minutes * 60 * 30)
    echo = pty_echo(minutes * 60, FIFO_PRIORITY)
    print(f"pty transport alone, {minutes * 60:.0f} s of 20-byte echoes at 30 Hz, both ends SCHED_FIFO: median "
          f"{echo[0]:.2f} ms, p99 {echo[1]:.2f} ms, max {echo[2]:.1f} ms (the kernel's tty work runs at normal "
          "priority: a saturated CPU delays it, whatever our priorities)", flush=True)
    tolerant = "max_consecutive_errors = 10\nwatchdog_ms = 500\n"
    for label, dynamixel, extra in (
            ("Dynamixel on the emulator, SCHED_FIFO, default tolerance (3 errors, watchdog 100 ms)", True, ""),
            ("Dynamixel on the emulator, SCHED_FIFO, tolerant of pty stalls (10 errors, watchdog 500 ms)", True,
             tolerant),
            ("sim motor bus (reference), SCHED_FIFO", False, "")):
        info, fault, granted = record_through_the_daemon(minutes, dynamixel, FIFO_PRIORITY, extra)
        verdict = "ok" if info["frames"] == expected and info["gaps"] == 0 else "NOT"
        print(f"daemon RECORD {minutes:g} min at 30 Hz real time, {label}"
              f"{'' if granted else ' (FIFO refused: normal priority)'}: {verdict} {expected} frames with 0 "
              f"deadline misses: {info['frames']} frames, {info['gaps']} gaps (skipped slots), "
              f"{info['dropped']} dropped, {info['duration_s']:.1f} s recorded, max|tau| "
              f"{max(info['max_abs_tau']) if info['frames'] else 0:.4f} Nm"
              f"{'; ended by FAULT: ' + fault if fault else ''}", flush=True)
