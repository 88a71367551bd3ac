"""RECORD throughput and timing, through the real path: a `dnctl daemon` process on the sim rod and the
`dnctl record` client, then `dnctl dataset info` on the result.

1. Lockstep: `dnctl record --minutes 6` -> exactly 10,800 frames; target 6 simulated minutes in <= 60 s.
   Reference in the same run: the same 10,800 cycles in-process without daemon, recorder or writer (sim
   camera + motors, perception, RandomTorque): the floor the recording path adds to.
2. Real time: `dnctl record --minutes 1` -> 1,800 frames and 0 gaps (skipped slots) at 30 Hz, with the
   control thread at SCHED_FIFO (as the systemd unit runs it) and, for reference, at normal priority.
   Beside it, how far the writer lags the loop: every 0.1 s, the frames the loop has handed over (status)
   minus the whole records in frames.log. What a kill -9 can lose is at most that (and the page cache's
   share at a power cut: record.fsync_s). Reference: the loop's own progress in one period, 1 frame.
``--quick``: 0.5 lockstep minutes and 0.1 real-time minutes (a smoke check, not figures).
"""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path

from bench.realtime_daemon import BenchDaemon

TARGET_LOCKSTEP_S = 60.0


def sim_daemon(clock: str, fifo_priority: int = 0) -> BenchDaemon:
    """A `dnctl daemon` on the sim rod with the given clock ("lockstep" or "realtime")."""
    return BenchDaemon("dnb", f'[sim]\nclock = "{clock}"\n', fifo_priority=fifo_priority)


def in_process_floor(frames: int) -> float:
    """Seconds for ``frames`` lockstep cycles of sim + perception + RandomTorque, nothing written."""
    from daemon.config import load_config
    from daemon.recorder import make_random_torque
    from drivers import registry
    from drivers.clock import LockstepClock
    from model.perception import Perception

    config = load_config(None, ["sim.clock=lockstep"])
    clock = LockstepClock()
    context = registry.BackendContext(config, clock)
    camera = registry.create_camera(config.camera, context)
    motors = registry.create_motor_bus(config.motors, context)
    camera.connect()
    motors.connect()
    motors.activate()
    perception = Perception(config.perception)
    policy = make_random_torque(config, motors.tau_max, motors.actuator_models)
    started = time.monotonic()
    for k in range(frames):
        clock.sleep_until(k / config.daemon.rate_hz)
        perception.process(camera.read())
        motors.read()
        motors.write(policy.next())
    seconds = time.monotonic() - started
    motors.deactivate()
    motors.disconnect()
    camera.disconnect()
    return seconds


class WriterLag:
    """Samples, every ``interval_s`` while a recording runs, handed-over frames minus frames on disk."""

    def __init__(self, daemon: BenchDaemon, interval_s: float = 0.1):
        self._daemon, self._interval_s = daemon, interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.lags: list[int] = []

    def __enter__(self) -> "WriterLag":
        self._thread.start()
        return self

    def __exit__(self, *_exc) -> None:
        self._stop.set()
        self._thread.join(10)

    def _run(self) -> None:
        from model.recording_format import LOG_FILE, META_FILE

        record_bytes, path = None, None
        while not self._stop.wait(self._interval_s):
            # The file first, then the status: the sample can only overstate the lag (the loop hands over
            # more in between), never hide one.
            try:
                written = (path / LOG_FILE).stat().st_size // record_bytes if record_bytes else None
            except OSError:
                written = None
            try:
                recording = self._daemon.client.status().recording
            except Exception:  # a slow reply: this sample is skipped, the run goes on
                continue
            if recording is None or recording.closing:
                continue
            if path != Path(recording.path) or record_bytes is None:
                path = Path(recording.path)
                try:
                    record_bytes = json.loads((path / META_FILE).read_text())["layout"]["record_bytes"]
                except (OSError, ValueError, KeyError):  # not created yet
                    record_bytes = None
                continue
            if written is not None:
                self.lags.append(max(0, recording.frames - written))

    def describe(self, rate_hz: float) -> str:
        if not self.lags:
            return "writer lag: no samples"
        lags = sorted(self.lags)
        p50, p99 = lags[len(lags) // 2], lags[min(len(lags) - 1, int(0.99 * len(lags)))]
        return (f"writer lag behind the loop ({len(lags)} samples): p50 {p50}, p99 {p99}, max {lags[-1]} frames "
                f"(max {lags[-1] / rate_hz * 1e3:.0f} ms; reference: 1 frame = one period)")


def summary(info: dict) -> str:
    return (f"{info['frames']} frames, {info['duration_s']:.1f} s recorded, {info['gaps']} gaps, "
            f"{info['dropped']} dropped, max|tau| {max(info['max_abs_tau']):.4f} Nm, max|d tau| "
            f"{max(info['max_abs_dtau']):.4f} Nm/frame, {info['integrity']['description']}")


def run(quick: bool) -> None:
    lockstep_minutes, realtime_minutes = (0.5, 0.1) if quick else (6.0, 1.0)
    frames = round(lockstep_minutes * 60 * 30)
    with sim_daemon("lockstep") as daemon:
        seconds, _, info = daemon.record(lockstep_minutes)
    floor = in_process_floor(frames)
    print(f"lockstep `dnctl record --minutes {lockstep_minutes:g}`: {seconds:.1f} s wall for "
          f"{lockstep_minutes * 60:.0f} simulated s ({lockstep_minutes * 60 / seconds:.1f}x real time); "
          f"{'ok' if info['frames'] == frames else 'WRONG FRAME COUNT'} "
          f"({'within' if seconds <= TARGET_LOCKSTEP_S * lockstep_minutes / 6 else 'OVER'} the "
          f"{TARGET_LOCKSTEP_S * lockstep_minutes / 6:.0f} s target)")
    print(f"  {summary(info)}")
    print(f"  reference, the same {frames} cycles in-process without daemon or recorder: {floor:.1f} s "
          f"(recording path / reference = {seconds / floor:.2f}, daemon start and client included)")
    expected = round(realtime_minutes * 60 * 30)
    # As deployed (systemd grants LimitRTPRIO): the control thread asks for SCHED_FIFO; without it, on a
    # machine shared with other work, overruns skip slots. Both are measured, FIFO first.
    for label, priority in (("SCHED_FIFO 20", 20), ("normal priority", 0)):
        with sim_daemon("realtime", fifo_priority=priority) as daemon, WriterLag(daemon) as lag:
            seconds, _, info = daemon.record(realtime_minutes)
            granted = not daemon.fifo_refused()
        verdict = "ok" if info["frames"] == expected and info["gaps"] == 0 else "NOT"
        print(f"real time, {label}{'' if granted else ' (refused: ran at normal priority)'}: "
              f"`dnctl record --minutes {realtime_minutes:g}` {seconds:.1f} s wall (reference: "
              f"{realtime_minutes * 60:.0f} s of real time, ratio {seconds / (realtime_minutes * 60):.3f}); "
              f"{verdict} {expected} frames with 0 gaps")
        print(f"  {summary(info)}")
        print(f"  {lag.describe(daemon.rate_hz)}")
