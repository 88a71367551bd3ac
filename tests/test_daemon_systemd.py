"""systemd integration with a fake NOTIFY_SOCKET (a datagram socket this test binds): READY=1 once
serving, WATCHDOG=1 periodically while the loop is healthy, none while it is stalled (test hook), and the
stall's missed slots skipped and counted, not caught up. Which checks ping and which are withheld, and the
gaps that leaves, are asserted on the Watchdog with an injected wait (a fake clock): no wall-clock bound."""
from __future__ import annotations

import logging
import socket
import struct
import threading
import time
from typing import Optional

import numpy as np
import pytest

from daemon.notify import Notifier, Watchdog, watchdog_interval
from daemon.loop_values import Heartbeat, Mode
from drivers.errors import DeviceConnectionError
from drivers.fake import FakeCamera
from test_daemon_loop import make_loop
from test_daemon_support import DaemonProcess, wait_until

WATCHDOG_USEC = 300_000  # pings every 0.075 s (a quarter: watchdog_interval)
STALL_S = 1.5


# Linux's SO_TIMESTAMPNS (asm-generic; the socket module has no name for it): each datagram then carries
# the CLOCK_REALTIME at which its sender's sendto() queued it, whenever this process gets round to reading it.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


class NotifyListener:
    """Collects (monotonic time it was sent, message) of every datagram sent to ``path``: the kernel's send
    stamp, so a datagram this (loaded) test process read late is not taken for one sent late."""

    def __init__(self, path: str):
        self.socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.socket.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.socket.bind(path)
        self.socket.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self.unstamped = 0  # datagrams without a send stamp (their time is when they were read)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data, ancillary, _, _ = self.socket.recvmsg(4096, socket.CMSG_SPACE(struct.calcsize("@ll")))
            except socket.timeout:
                continue
            now, now_real = time.monotonic(), time.time()
            sent = now
            for level, kind, stamp in ancillary:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    seconds, nanoseconds = struct.unpack("@ll", stamp)
                    # how long ago it was sent, onto the monotonic clock (read now: no drift in between)
                    sent = now - max(0.0, now_real - (seconds + nanoseconds * 1e-9))
                    break
            else:
                self.unstamped += 1
            for line in data.decode().splitlines():
                self.messages.append((sent, line))

    def times(self, message: str) -> np.ndarray:
        return np.array([t for t, m in list(self.messages) if m == message])

    def close(self):
        self._stop.set()
        self._thread.join()
        self.socket.close()


@pytest.fixture(scope="module")
def notified(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("notify") / "notify.sock")
    listener = NotifyListener(path)
    process = DaemonProcess(clock="realtime", sections={"daemon": {"test_hooks": True, "watchdog_stall_s": 0.3}},
                            env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": str(WATCHDOG_USEC)})
    process.start()
    yield process, listener
    process.cleanup()
    listener.close()


def test_ready_once_serving_then_periodic_watchdog(notified):
    daemon, listener = notified
    assert wait_until(lambda: len(listener.times("READY=1")) == 1, 10)
    ready = listener.times("READY=1")[0]
    assert wait_until(lambda: len(listener.times("WATCHDOG=1")) >= 5, 10)
    pings = listener.times("WATCHDOG=1")
    assert pings[0] > ready  # the watchdog starts once serving
    # How far apart they are is the Watchdog's schedule, asserted on a fake clock below (the real gaps
    # depend on the machine's load).
    assert any(m.startswith("STATUS=serving") for _, m in listener.messages)


def receive_until(telemetry, messages: list, condition, timeout: float) -> bool:
    """Append the cycle messages received to ``messages`` until ``condition(messages)``, or ``timeout``."""
    deadline = time.monotonic() + timeout
    while not condition(messages):
        if time.monotonic() > deadline:
            return False
        item = telemetry.receive(0.5)
        if item is not None:
            messages.append(item[1])
    return True


def stall_jump(messages: list) -> Optional[int]:
    """The position in ``messages`` of the cycle whose deadline is followed by one at least 0.8 of the stall
    later (the cycle that ran the stall), or None."""
    times = np.array([m["time"] for m in messages])
    (found,) = np.nonzero(np.diff(times) > 0.8 * STALL_S)
    return int(found[0]) if found.size else None


def test_no_watchdog_while_the_loop_is_stalled_and_missed_slots_are_skipped(notified):
    daemon, listener = notified
    assert wait_until(lambda: len(listener.times("WATCHDOG=1")) >= 3, 10)
    before = daemon.status()
    with daemon.telemetry(topics=(b"cycle",)) as telemetry:
        first = telemetry.receive(5.0)
        assert first is not None
        cycles = [first[1]]  # from before the post: with it, the stall's jump shows even if the next are lost
        with daemon.client() as client:
            assert client.call("debug_stall", seconds=STALL_S) == {}
            # answered by the server thread during the stall (which starts when the loop takes the post)
            assert wait_until(lambda: client.call("status")["healthy"] is False, 10), "never unhealthy"

        def stalled_and_going_again(messages):  # the stall's cycle and ten after it
            jump = stall_jump(messages)
            return jump is not None and len(messages) > jump + 10

        assert receive_until(telemetry, cycles, stalled_and_going_again, 30), "no stall seen in the telemetry"
    jump = stall_jump(cycles)
    indices = np.array([m["index"] for m in cycles])
    times = np.array([m["time"] for m in cycles])
    overruns = np.array([m["overruns"] for m in cycles])
    ran = np.diff(indices)  # cycles run between two received records: 1, more where telemetry was dropped
    assert np.all(ran >= 1)
    # When the loop last beat before the stall (the health bound counts from it), bounded by the record of
    # the cycle that took the post: the stall began in it, after its lateness, and the beat came before it.
    # With that record dropped, the next one's deadline bounds it too: it fell after the stall had ended.
    if ran[jump] == 1:
        stalled_at = cycles[jump]["time"] + cycles[jump]["timing"]["lateness"] / 1e3
    else:
        stalled_at = times[jump + 1] - STALL_S
    # No ping sent (the kernel's stamp: not when this process read it) from the health bound on (0.3 s,
    # plus the watchdog thread's own step from its check to its send, up to 0.5 s on a loaded machine) until
    # the stall ended: a healthy daemon would send 8 pings in that window.
    assert listener.unstamped == 0
    pings = listener.times("WATCHDOG=1")
    quiet = pings[(pings > stalled_at + 0.3 + 0.5) & (pings < stalled_at + STALL_S - 0.05)]
    assert quiet.size == 0, f"WATCHDOG=1 sent while stalled at {quiet - stalled_at}"
    assert wait_until(lambda: listener.times("WATCHDOG=1").max() > stalled_at + STALL_S, 10), "pings resume"
    # The stall skipped its ~45 slots: each skipped slot counted as an overrun, no catch-up cycles.
    jumps = np.diff(times) / (1 / 30)
    assert np.allclose(np.round(jumps), jumps, atol=1e-3)  # every cycle on the schedule grid
    skipped = np.rint(jumps).astype(int) - ran  # slots between two records that no cycle ran
    assert np.sum(jumps > 0.8 * STALL_S * 30) == 1  # one jump over the skipped slots ...
    assert skipped[jump] >= STALL_S * 30 - 1  # ... of at least the slots the stall covered (more under load)
    # a cycle's record carries the overruns counted before it: each jump's skipped slots are in the next one
    assert np.array_equal(np.diff(overruns), skipped), "a skipped slot not counted, or counted unskipped"
    # regular cycles before and after it (a loaded machine may skip a slot elsewhere: not a catch-up)
    assert np.median(jumps) == pytest.approx(1.0, abs=1e-3)
    assert wait_until(lambda: daemon.status()["healthy"], 10)
    after = daemon.status()
    assert after["overruns"] - before["overruns"] >= skipped[jump] and after["mode"] == "IDLE"


class FakeWaits:
    """A Watchdog ``wait`` on a fake clock: each wait advances ``now`` by its seconds; after ``checks`` waits
    it says stop, so the watchdog thread makes exactly that many health checks and ends by itself."""

    def __init__(self, checks: int):
        self.now = 0.0
        self._left = checks

    def wait(self, seconds: float) -> bool:
        if self._left == 0:
            return True
        self._left -= 1
        self.now += seconds
        return False


def test_one_withheld_ping_leaves_no_gap_as_long_as_watchdogsec(monkeypatch):
    # A short stall (past watchdog_stall_s, then over) withholds one ping; systemd kills the service when
    # no ping comes for WatchdogSec, so that one gap must stay well inside it: two intervals, half of it.
    watchdog_sec = 0.4
    monkeypatch.setenv("WATCHDOG_USEC", str(int(watchdog_sec * 1e6)))
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    interval = watchdog_interval()
    fake = FakeWaits(checks=6)
    pings, checks = [], []

    class Recording:
        def notify(self, message):
            pings.append((fake.now, message))

    def healthy():
        checks.append(fake.now)
        return len(checks) != 3  # the stall covers the third check only

    watchdog = Watchdog(Recording(), interval, healthy, wait=fake.wait).start()
    watchdog.stop()
    assert checks == pytest.approx([k * interval for k in range(1, 7)])  # one check per interval
    assert [m for _, m in pings] == ["WATCHDOG=1"] * 5 and watchdog.withheld == 1
    times = [t for t, _ in pings]
    assert times == pytest.approx([k * interval for k in (1, 2, 4, 5, 6)])  # exactly the third withheld
    gaps = np.diff([0.0] + times)
    assert max(gaps) == pytest.approx(2 * interval) and 2 * interval == pytest.approx(watchdog_sec / 2)


def test_watchdog_interval_follows_the_environment(monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert watchdog_interval() == 0.5
    monkeypatch.setenv("WATCHDOG_PID", "1")  # meant for another process
    assert watchdog_interval() is None
    monkeypatch.setenv("WATCHDOG_PID", "0")
    monkeypatch.setenv("WATCHDOG_USEC", "garbage")
    assert watchdog_interval() is None
    monkeypatch.delenv("WATCHDOG_USEC")
    assert watchdog_interval() is None


def test_watchdog_thread_withholds_pings_when_unhealthy(tmp_path, caplog):
    # Over the real notify socket, on a fake clock: healthy for checks 1-3, stalled for 4-8, healthy again.
    listener = NotifyListener(str(tmp_path / "n.sock"))
    notifier = Notifier(str(tmp_path / "n.sock"))
    fake = FakeWaits(checks=10)
    checks = []

    def healthy():
        checks.append(fake.now)
        return not 4 <= len(checks) <= 8

    try:
        with caplog.at_level(logging.INFO, logger="dnctl.notify"):
            watchdog = Watchdog(notifier, 0.02, healthy, wait=fake.wait).start()
            watchdog.stop()  # the thread ends after its 10 checks
        assert len(checks) == 10 and watchdog.withheld == 5
        # Datagrams from one socket arrive in order: once the marker is in, every ping sent before it is too.
        assert notifier.notify("MARKER=1")
        assert wait_until(lambda: any(m == "MARKER=1" for _, m in list(listener.messages)), 10)
        assert [m for _, m in listener.messages] == ["WATCHDOG=1"] * 5 + ["MARKER=1"]
        assert "stalled: withholding WATCHDOG=1" in caplog.text and "healthy again" in caplog.text
    finally:
        notifier.close()
        listener.close()


def test_an_excused_heartbeat_is_fresh_until_its_bound_then_ages_from_it():
    heartbeat = Heartbeat()
    assert heartbeat.age(5.0) == float("inf")
    heartbeat.beat(10.0)
    heartbeat.excuse(until=40.0)
    assert heartbeat.age(20.0) == 0.0 and heartbeat.age(39.9) == 0.0
    assert heartbeat.age(41.0) == pytest.approx(1.0)  # hung past its bound: it stalls as usual
    heartbeat.beat(42.0)
    assert heartbeat.age(42.5) == pytest.approx(0.5)


class SlowToReopenCamera(FakeCamera):
    """Its reads fail while ``unplugged``; then connect() blocks until ``release`` is set, as a camera that
    takes seconds to come back (a D435's first frames after a reset)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.unplugged = False
        self.connecting = threading.Event()
        self.release = threading.Event()

    def _connect(self):
        if self.unplugged:
            self.connecting.set()
            self.release.wait(30)
            self.unplugged = False
        super()._connect()

    def _read(self):
        if self.unplugged:
            raise DeviceConnectionError("camera unplugged")
        return super()._read()


def test_the_watchdog_keeps_pinging_while_reset_fault_waits_for_a_slow_camera(tmp_path):
    stall_s = 0.1  # daemon.watchdog_stall_s: without the excuse the pings stop this long after the last cycle
    listener = NotifyListener(str(tmp_path / "n.sock"))
    loop, _, _ = make_loop(camera_cls=SlowToReopenCamera)
    camera = loop.camera
    watchdog = Watchdog(Notifier(str(tmp_path / "n.sock")), 0.02,
                        lambda: loop.heartbeat.age(time.monotonic()) < stall_s).start()
    resetter = None
    try:
        with loop:
            loop.run(cycles=2)
            camera.unplugged = True
            loop.run(cycles=1)
            assert loop.mode is Mode.FAULT
            result = []
            resetter = threading.Thread(target=lambda: result.append(loop.reset_fault()))
            resetter.start()
            assert camera.connecting.wait(10)
            blocked_at = time.monotonic()
            # A ping when the last cycle is three stall bounds old: the reconnect is not taken for a stall.
            assert wait_until(lambda: np.any(listener.times("WATCHDOG=1") > blocked_at + 3 * stall_s), 10)
            assert resetter.is_alive() and not camera.release.is_set()  # still inside connect()
            camera.release.set()
            resetter.join(10)
            assert result == [Mode.IDLE]
            assert loop.heartbeat.age(time.monotonic() + 1.0) > 0.5  # the excuse ended with the reset
            loop.run(cycles=2)
            assert loop.mode is Mode.IDLE
    finally:
        camera.release.set()
        if resetter is not None:
            resetter.join(10)
        watchdog.stop()
        listener.close()


def test_abstract_notify_socket_address():
    name = f"dnctl-test-{time.monotonic_ns()}"
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind("\0" + name)
    receiver.settimeout(2)
    try:
        assert Notifier("@" + name).notify("READY=1")
        assert receiver.recv(100) == b"READY=1"
    finally:
        receiver.close()
    assert not Notifier(None).notify("READY=1") and not Notifier(None).enabled


def test_shipped_unit_rule_and_example_config(tmp_path):
    from daemon.config import load_config
    from test_daemon_support import ROOT

    unit = (ROOT / "systemd" / "dnctl.service").read_text()
    settings = {line.split("=", 1)[0]: line.split("=", 1)[1] for line in unit.splitlines()
                if "=" in line and not line.startswith("#")}
    assert settings["Type"] == "notify" and settings["Restart"] == "on-failure"
    assert float(settings["WatchdogSec"]) >= 2 * load_config(ROOT / "systemd" / "dnctl.toml").daemon.watchdog_stall_s
    assert settings["ExecStopPost"].startswith("-") and settings["ExecStopPost"].endswith("dnctl torque-off")
    from daemon.recorder import STOP_TIMEOUT_S  # a hung writer is given up, its summary written, before SIGKILL
    assert float(settings["TimeoutStopSec"]) >= STOP_TIMEOUT_S + 5
    assert settings["RuntimeDirectoryMode"] == "0750" and settings["NoNewPrivileges"] == "yes"
    for forbidden in ("CPUSchedulingPolicy", "PrivateDevices", "ProtectKernelTunables", "MemoryDenyWriteExecute",
                      "ProtectClock", "DevicePolicy"):  # each breaks the daemon: the unit says how
        assert forbidden not in settings
    rule = (ROOT / "systemd" / "99-dnctl-ftdi.rules").read_text()
    assert 'DRIVER=="ftdi_sio", ATTR{latency_timer}="1"' in rule
    rules = [line for line in rule.splitlines() if line and not line.startswith("#")]
    # `udevadm trigger` (the documented way to apply them without a replug) sends "change", not "add"
    assert len(rules) == 3 and all(line.startswith('ACTION!="remove", ') for line in rules)
    config = load_config(ROOT / "systemd" / "dnctl.toml")
    assert config.motors.type == "dynamixel" and config.camera.type == "realsense"
    assert config.daemon.runtime_dir == "/run/dnctl" and config.daemon.sched_fifo_priority > 0


def test_torque_off_command_opens_the_bus_and_leaves_it_passive():
    import subprocess

    from test_daemon_support import DNCTL, ROOT

    result = subprocess.run(DNCTL + ["torque-off", "--set", "motors.type=fake", "--set", "camera.type=fake",
                                     "--set", "motors.ids=[1,2]"],
                            cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and "torque off: 2 motor(s) on fake" in result.stdout


def test_torque_off_reads_only_what_it_needs_so_a_broken_section_cannot_stop_it(tmp_path):
    # ExecStopPost runs with whatever the config file is now: an edit that broke [planner] while the daemon
    # ran must not keep the motors powered. Every other command still refuses the file.
    import subprocess

    from test_daemon_support import DNCTL, ROOT

    config = tmp_path / "dnctl.toml"
    config.write_text(f'[motors]\ntype = "fake"\nids = [1, 2, 3]\n\n[daemon]\nruntime_dir = "{tmp_path / "run"}"\n'
                      'sched_fifo_priority = "high"\n\n[planner]\nmethod = "mixed"\nbogus = 1\n')
    result = subprocess.run(DNCTL + ["torque-off", "--config", str(config)], cwd=ROOT, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0 and "torque off: 3 motor(s) on fake" in result.stdout, result.stderr
    refused = subprocess.run(DNCTL + ["--config", str(config), "config", "show"], cwd=ROOT, capture_output=True,
                             text=True, timeout=60)
    assert refused.returncode != 0 and "sched_fifo_priority" in refused.stderr


@pytest.mark.parametrize("broken", [None, "motors.tau_max=-0.1", "motors.watchdog_ms=50"])
def test_torque_off_after_a_crash_disables_torque_on_real_protocol_motors(broken):
    """ExecStopPost's job: a daemon died with torque on (port closed without torque off); `dnctl torque-off`
    opens the bus directly (real dynamixel-sdk, emulated XM430s on a pty) and every motor ends torque off.
    ``broken``: a key of [motors] the hook does not use made invalid (an edit while the daemon ran): it
    still runs, with the port, baud rate and ids, and says so."""
    import subprocess
    import time as clock

    from drivers.config import MotorsConfig
    from drivers.dynamixel.bus import DynamixelMotorBus
    from drivers.dynamixel.emulator import EmulatorSettings, Xm430Emulator
    from test_daemon_support import DNCTL, ROOT

    with Xm430Emulator(EmulatorSettings(ids=(1, 2))) as emulator:
        config = MotorsConfig(type="dynamixel", port=emulator.port, ids=(1, 2), model="XM430-W350",
                              latency_timer_ms=16, max_consecutive_errors=5, watchdog_ms=0)
        crashed = DynamixelMotorBus(config, clock=clock.monotonic)
        crashed.connect()
        crashed.activate()
        assert emulator.snapshot(1).torque_enabled and emulator.snapshot(2).torque_enabled
        crashed._close_port()  # what a kill -9 leaves behind: the port closed, torque still on
        result = subprocess.run(
            DNCTL + ["torque-off", "--set", "motors.type=dynamixel", "--set", f"motors.port={emulator.port}",
                     "--set", "motors.ids=[1,2]", "--set", "motors.model=XM430-W350", "--set", "camera.type=fake",
                     "--set", "motors.latency_timer_ms=16", "--set", broken or "motors.watchdog_ms=0"],
            cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stderr
        assert ("torque off with the port, baud rate and ids alone" in result.stderr) == (broken is not None)
        assert "torque off: 2 motor(s) on dynamixel" in result.stdout
        assert not emulator.snapshot(1).torque_enabled and not emulator.snapshot(2).torque_enabled
