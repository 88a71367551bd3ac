"""What the daemon benches share: a real `dnctl daemon` process with private sockets and state
(``BenchDaemon``), a bare absolute-deadline sleep loop beside it as the reference, and the accounting that
tells the loop's own misses from stalls of the machine. The reference also times a fixed piece of
pure-Python work each cycle on its thread's CPU clock: on a VM that clock can count host stalls that the
hypervisor does not report as steal, and that work's spread shows how far (``cpu_inflation``).

By default the daemon runs the real-time sim rod with its control thread at SCHED_FIFO ``PRIORITY`` where
permitted, as in systemd/dnctl.toml; the reference runs on the same clock (drivers.clock.RealClock) and
scheduling class, in its own process.
"""
from __future__ import annotations

import bisect
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Optional

import numpy as np

from bench import fixed_work
from daemon.machine import PROC_STAT, STEAL_FIELD
from tools.daemon_process import DNCTL, ROOT, DaemonProcess
REALTIME_ROD = '[sim]\nclock = "realtime"\nscene = "rod"\n'
PRIORITY = 20
WARMUP = 10
REFERENCE_WORK = 5000  # additions per reference cycle: a few hundred microseconds, always the same work
START_TIMEOUT_S = 120.0


def bare_loop(cycles: int, rate_hz: float, priority: int, out: str) -> None:
    """The reference: wake on absolute deadlines with RealClock, do REFERENCE_WORK additions, save
    (deadline, lateness, the work's CPU time) s per cycle. SIGTERM ends it early, saving the cycles run."""
    from daemon.hygiene import realtime_thread
    from drivers.clock import RealClock

    stopped = []
    signal.signal(signal.SIGTERM, lambda *_: stopped.append(True))
    fifo = realtime_thread(priority)
    clock, period = RealClock(), 1.0 / rate_hz
    record = np.empty((cycles + WARMUP, 3))  # CLOCK_MONOTONIC, as the daemon's
    start = clock.now() + period
    done = 0
    while done < cycles + WARMUP and not stopped:
        deadline = start + done * period
        clock.sleep_until(deadline)
        lateness = clock.now() - deadline
        started = time.thread_time()
        fixed_work(REFERENCE_WORK)
        record[done] = deadline, lateness, time.thread_time() - started
        done += 1
    np.save(out, record[WARMUP:max(done, WARMUP)])  # like the daemon, which runs warm-up cycles before serving
    print("fifo" if fifo else "normal", flush=True)


def cpu_inflation(reference: np.ndarray) -> tuple[float, float, int]:
    """(median ms, max ms, cycles over 10x the median) of the reference's fixed work on its CPU clock. The
    work never changes, so a cycle far above the median was stalled while the clock counted it as running."""
    work_ms = reference[:, 2] * 1e3
    median = float(np.median(work_ms))
    return median, float(work_ms.max()), int(np.sum(work_ms > 10.0 * median))


def _steal_ticks_per_cpu() -> list[int]:
    """Each CPU's steal so far, in /proc/stat ticks (empty where unreadable)."""
    try:
        lines = Path(PROC_STAT).read_text().splitlines()
        return [int(line.split()[STEAL_FIELD]) for line in lines[1:] if line.startswith("cpu")]
    except (OSError, IndexError, ValueError):
        return []


def _task_fields(path: Path) -> list[str]:
    """/proc/PID/task/TID/stat from field 3 on (after the command name, which may hold spaces)."""
    try:
        return path.read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return []


def fifo_thread(pid: int) -> int | None:
    """The thread of process ``pid`` that runs SCHED_FIFO (the daemon's control thread), or None."""
    try:
        tasks = sorted(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return None
    for task in tasks:
        fields = _task_fields(task / "stat")
        if len(fields) > 38 and fields[38] == "1":  # field 41, policy: 1 = SCHED_FIFO
            return int(task.name)
    return None


class StealSampler:
    """``with StealSampler(pid, tid) as steal:`` samples the steal every ``interval_s`` on a thread of this
    process: all CPUs', each CPU's, and which CPU thread ``tid`` of process ``pid`` last ran on (when given).
    ``steal.within(start, end)`` is the steal (s, all CPUs) over that CLOCK_MONOTONIC span, widened to the
    samples around it; ``steal.on_thread_cpu(start, end)`` only the steal of the CPU the thread was on at
    each sample (NaN without a thread). /proc/stat counts in 10 ms ticks, so both are coarse by design."""

    def __init__(self, pid: int | None = None, tid: int | None = None, interval_s: float = 0.02):
        self._interval_s = interval_s
        self._task = Path(f"/proc/{pid}/task/{tid}/stat") if pid and tid else None
        self._tick_s = 1.0 / os.sysconf("SC_CLK_TCK")
        self._times: list[float] = []  # CLOCK_MONOTONIC of each sample
        self._steal: list[float] = []  # all CPUs' steal so far (s) at each sample
        self._on_thread_cpu: list[float] = []  # steal (s) of the thread's CPU since the previous sample
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="steal-sampler", daemon=True)

    def _run(self) -> None:
        previous = _steal_ticks_per_cpu()
        while not self._stop.is_set():
            now, per_cpu = time.monotonic(), _steal_ticks_per_cpu()
            self._times.append(now)
            self._steal.append(sum(per_cpu) * self._tick_s)
            fields = _task_fields(self._task) if self._task is not None else []
            cpu = int(fields[36]) if len(fields) > 36 else -1  # field 39, processor
            known = 0 <= cpu < min(len(per_cpu), len(previous))
            self._on_thread_cpu.append((per_cpu[cpu] - previous[cpu]) * self._tick_s if known else float("nan"))
            previous = per_cpu
            self._stop.wait(self._interval_s)

    def __enter__(self) -> "StealSampler":
        self._thread.start()
        return self

    def __exit__(self, *_exc) -> None:
        self._stop.set()
        self._thread.join()

    def _span(self, start: float, end: float) -> tuple[int, int]:
        first = max(bisect.bisect_right(self._times, start) - 1, 0)
        last = min(bisect.bisect_left(self._times, end), len(self._times) - 1)
        return first, last

    def within(self, start: float, end: float) -> float:
        if len(self._times) < 2:
            return float("nan")
        first, last = self._span(start, end)
        return float(self._steal[last] - self._steal[first])

    def on_thread_cpu(self, start: float, end: float) -> float:
        if len(self._times) < 2:
            return float("nan")
        first, last = self._span(start, end)
        return float(np.sum(self._on_thread_cpu[first + 1:last + 1]))


def percentiles_ms(values_ms) -> str:
    values = np.asarray(values_ms, np.float64)
    return (f"p50 {np.percentile(values, 50):6.3f} ms  p99 {np.percentile(values, 99):6.3f} ms  "
            f"max {values.max():7.3f} ms")


class BenchDaemon:
    """``with BenchDaemon("dnb") as bench:`` a daemon process serving (``bench.client``), stopped with SIGTERM
    and its home removed on exit. ``sections``: its TOML config but for [daemon] (default the real-time sim
    rod); ``fifo_priority``: its control thread's SCHED_FIFO priority (0: normal). ``dnctl(...)`` runs the
    client against it; ``record(minutes)`` records through `dnctl record`. ``start_reference(cycles)``
    starts the bare loop; ``reference()`` waits for it and returns (its scheduling class, (cycles, 3)
    deadline, lateness, work CPU time s)."""

    def __init__(self, prefix: str, sections: str = REALTIME_ROD, fifo_priority: int = PRIORITY,
                 client_timeout_s: float = 2.0):
        self.home = Path(tempfile.mkdtemp(prefix=prefix, dir="/tmp"))  # short: ipc paths are limited
        self._sections = sections
        self._fifo_priority = fifo_priority
        self._client_timeout_s = client_timeout_s
        self._daemon: Optional[DaemonProcess] = None
        self._reference = None

    def __enter__(self) -> "BenchDaemon":
        from daemon.config import load_config
        from tools.client import Client

        config_path = self.home / "dnctl.toml"
        config_path.write_text(
            f'{self._sections}\n[daemon]\nruntime_dir = "{self.home}/run"\nstate_dir = "{self.home}/state"\n'
            f'sched_fifo_priority = {self._fifo_priority}\n')
        self.env = {**os.environ, "DNCTL_CONFIG": str(config_path), "PYTHONUNBUFFERED": "1"}
        self.config = load_config(str(config_path))
        self.rate_hz = self.config.daemon.rate_hz
        self._daemon = DaemonProcess(config_path, self.home / "daemon.log", env=self.env,
                                     start_timeout_s=START_TIMEOUT_S)
        try:
            self._daemon.start().wait_ready()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        self.client = Client.from_config(self.config, timeout_s=self._client_timeout_s, attempts=1)
        return self

    def log(self) -> str:
        return self._daemon.log()

    def dnctl(self, *args, timeout: float = 900) -> subprocess.CompletedProcess:
        return subprocess.run(DNCTL + list(args), cwd=ROOT, env=self.env, capture_output=True, text=True,
                              timeout=timeout)

    def record(self, minutes: float) -> tuple[float, subprocess.CompletedProcess, dict]:
        """(wall seconds of `dnctl record --minutes M`, its result, `dnctl dataset info --json` of the
        dataset); RuntimeError when no dataset came of it."""
        started = time.monotonic()
        result = self.dnctl("record", "--minutes", str(minutes), "--out", str(self.home / "out"))
        seconds = time.monotonic() - started
        lines = result.stdout.strip().splitlines()
        path = next((line for line in lines if Path(line).is_dir()), "")
        if not path:
            raise RuntimeError(f"dnctl record failed:\n{result.stdout}\n{result.stderr}\n{self.log()[-3000:]}")
        return seconds, result, json.loads(self.dnctl("dataset", "info", path, "--json").stdout)

    def fifo_refused(self) -> bool:
        return self._fifo_priority > 0 and "not permitted" in self.log()

    def telemetry(self):
        from tools.client import Telemetry
        return Telemetry.from_config(self.config)

    def follow(self, telemetry, silence_s: float = 5.0) -> "TelemetryFollower":
        """The messages of ``telemetry`` (from ``self.telemetry()``), counting lost cycle messages."""
        return TelemetryFollower(telemetry, self, silence_s)

    def start_reference(self, cycles: int) -> None:
        out = str(self.home / "reference.npy")
        self._reference = (out, cycles, subprocess.Popen(
            [sys.executable, "-c", f"from bench.realtime_daemon import bare_loop; "
                                   f"bare_loop({cycles}, {self.rate_hz}, {PRIORITY}, {out!r})"],
            cwd=ROOT, stdout=subprocess.PIPE, text=True))

    def reference(self, stop: bool = False) -> tuple[str, np.ndarray]:
        """(kind, record) of the reference loop; ``stop`` ends it first (a run that ended early)."""
        out, cycles, process = self._reference
        if stop:
            process.send_signal(signal.SIGTERM)
        kind = process.communicate(timeout=cycles / self.rate_hz + 60)[0].strip()
        return kind, np.load(out)

    @property
    def pid(self) -> int:
        return self._daemon.process.pid

    def control_thread_fifo(self) -> bool:
        return "control thread runs SCHED_FIFO" in self.log()

    def __exit__(self, *_exc) -> None:
        client = getattr(self, "client", None)
        if client is not None:
            client.close()
        if self._daemon is not None:
            self._daemon.stop()
        shutil.rmtree(self.home, ignore_errors=True)


class TelemetryFollower:
    """A bench's telemetry, one message at a time. ``lost``: cycle messages missing between consecutive cycle
    indices. A silence of ``silence_s`` is a RuntimeError with the daemon's log (the daemon stopped)."""

    def __init__(self, telemetry, bench: BenchDaemon, silence_s: float):
        self._telemetry, self._bench, self._silence_s = telemetry, bench, silence_s
        self._last_index: Optional[int] = None
        self.lost = 0

    def next(self) -> tuple[str, dict]:
        item = self._telemetry.receive(self._silence_s)
        if item is None:
            raise RuntimeError("telemetry stopped:\n" + self._bench.log()[-3000:])
        topic, message = item
        if topic == "cycle":
            if self._last_index is not None and message["index"] != self._last_index + 1:
                self.lost += message["index"] - self._last_index - 1
            self._last_index = message["index"]
        return topic, message


def stall_accounting(times_s: np.ndarray, reference: np.ndarray, period: float) -> tuple[int, int, int]:
    """(miss episodes, bare-loop stalls, miss episodes within 0.5 s of a bare-loop stall).

    times_s: the daemon's cycle times (s, CLOCK_MONOTONIC); a gap over 1.5 periods is a miss episode.
    reference: the bare loop's (deadline, lateness, ...) s; lateness over a period is a stall. A miss beside a
    stall of a process that only sleeps is the machine's, not the loop's.
    """
    jumps = times_s[1:][np.diff(times_s) > 1.5 * period]
    stalls = reference[reference[:, 1] > period, 0]
    shared = sum(bool(np.any(np.abs(stalls - t) < 0.5)) for t in jumps)
    return len(jumps), len(stalls), shared
