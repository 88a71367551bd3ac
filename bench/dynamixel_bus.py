"""Dynamixel bus over the XM430 emulator (a pty, the emulator in its own process, 2 motors, 1 Mbps).

1. One control cycle, DynamixelMotorBus.read() + write(): one sync read of the 15-byte state block and one
   Goal Current sync write, decoded to SI. Reference: the same two transactions with the stock SDK
   (GroupSyncRead + GroupSyncWrite on a stock PortHandler), no decoding.
2. The per-cycle cost of a silent motor (motor 2 never answers): the bus with its packet timeout matched to
   a 1 ms latency timer, against the stock SDK PortHandler (LATENCY_TIMER = 16 ms) doing the same sync read.
A pty has no baud-rate transmission time, so on a real U2D2 at 1 Mbps add about 0.6 ms per cycle.
"""
from __future__ import annotations

import time

import numpy as np

from drivers.config import MotorsConfig
from drivers.dynamixel import control_table as ct
from drivers.dynamixel.bus import DynamixelMotorBus
from drivers.dynamixel.emulator import EmulatorSettings, Fault, Xm430Emulator
from drivers.dynamixel.sdk import import_sdk
from drivers.errors import DeviceError

IDS = (1, 2)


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
