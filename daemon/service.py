"""The daemon process: what `dnctl daemon` (and systemd) runs.

Start-up, in order: endpoints, CURVE if configured, and the private runtime directory (one daemon per
directory, held by a lock); interpreter and torch set-up (before any torch work), the telemetry socket,
the loop (devices connected, torque off), the captured background restored from the state directory, a few
warm-up cycles, the command socket bound, ``gc.freeze()``, the control thread (SCHED_FIFO if configured), the
command server's thread, then READY=1 and the watchdog.

Threads: main (signals, supervision, shutdown), control (the loop; the only user of the devices and of
the telemetry socket while it runs), commands (the REP socket), watchdog, ZeroMQ's I/O thread, and the
recorder's writer while recording.

Every way out ends with torque off and any dataset closed: SIGTERM/SIGINT stop the loop between cycles;
an exception in the control thread still runs ``loop.close()``; systemd's ExecStopPost turns torque off
even after a kill -9 (`dnctl torque-off`). The main thread supervises the control thread and the command
server: if either ends, the daemon stops. Exit status: 0 after a signal, 1 when the control thread or the
command server died (the unit's Restart=on-failure starts it again).
"""
from __future__ import annotations

import dataclasses
import logging
import os
import signal
import threading
from pathlib import Path
from typing import Optional

from daemon import hygiene, runtime_lock
from daemon.endpoints import bind_server_socket, prepare_runtime_dir, resolve, server_curve, start_authenticator

log = logging.getLogger("dnctl.daemon")

WARMUP_CYCLES = 10
SUPERVISE_S = 0.2
FINAL_LINGER_MS = 200


class Daemon:
    """config: daemon.config.Config. Constructing does nothing; ``run()`` serves until a signal."""

    def __init__(self, config):
        self.config = config
        self._stop = threading.Event()
        self._stop_reason = ""
        self._control_error: Optional[BaseException] = None

    def request_stop(self, reason: str) -> None:
        if not self._stop.is_set():
            self._stop_reason = reason
            self._stop.set()

    def _on_signal(self, signum, frame) -> None:
        self.request_stop(signal.Signals(signum).name)

    def run(self) -> int:
        import zmq

        from daemon.assembly import build_loop, source_name
        from daemon.commands import Commands, error_codes
        from daemon.notify import Notifier, Watchdog, watchdog_interval
        from daemon.recording import RecordingFactory
        from daemon.loop_values import Started, Stopping
        from daemon.server import CommandServer
        from daemon.telemetry import TelemetryPublisher

        config, cfg = self.config, self.config.daemon
        for signum in (signal.SIGTERM, signal.SIGINT):
            signal.signal(signum, self._on_signal)
        endpoints = resolve(cfg)  # configuration errors first, before the slow imports
        curve = server_curve(cfg, endpoints)
        prepare_runtime_dir(cfg.runtime_dir)
        lock = runtime_lock.acquire(Path(cfg.runtime_dir))
        hygiene.configure_interpreter()
        if cfg.sched_fifo_priority > 0:
            hygiene.lock_memory()
            hygiene.favour_helper_threads()  # before any other thread exists: they inherit it
        hygiene.prepare_torch(cfg.torch_threads)
        hygiene.prepare_opencv()
        notifier = Notifier.from_environment()
        context = zmq.Context()
        authenticator = publisher_socket = publisher = loop = server = watchdog = control = None
        try:
            if curve is not None:
                authenticator = start_authenticator(context, curve)
            publisher_socket = bind_server_socket(context, zmq.PUB, endpoints.telemetry, SUBSCRIPTION_MAX_BYTES,
                                                  curve, send_hwm=cfg.telemetry_hwm)
            # The publisher stamps events with the loop's position, looked up when it publishes.
            publisher = TelemetryPublisher(publisher_socket, cfg.image_every,
                                           position=lambda: (loop.index, loop.clock.now()))
            loop = build_loop(config, sinks=[publisher.cycle], event_sinks=[publisher.event])
            loop.open()
            _restore_background(loop, cfg.state_dir)
            loop.run(cycles=WARMUP_CYCLES)  # first frames, caches, lazy imports: before anything is timed
            commands = Commands(loop, config, RecordingFactory(config, loop, source_name(config)),
                                control_factory=_control_factory(config, loop))
            command_socket = bind_server_socket(context, zmq.REP, endpoints.command, cfg.max_message_bytes, curve)
            server = CommandServer(command_socket, commands.table(), commands.commands(), error_codes())
            hygiene.freeze_gc()
            status = loop.status()
            loop.post_event(Started(os.getpid(), loop.clock.name, status.mode.value, status.fault))
            control = threading.Thread(target=self._control, args=(loop,), name="dnctl-control")
            control.start()
            server.start()
            # state_dir may be relative (the default is): the log says which directory it is
            log.info("serving: commands %s, telemetry %s, %s clock, %s; recordings and the background under %s",
                     endpoints.command, endpoints.telemetry, loop.clock.name, source_name(config),
                     Path(cfg.state_dir).absolute())
            notifier.notify(f"READY=1\nSTATUS=serving on {endpoints.command}\nMAINPID={os.getpid()}")
            interval = watchdog_interval()
            if interval is not None:
                watchdog = Watchdog(notifier, interval, commands.healthy).start()
            while not self._stop.wait(SUPERVISE_S) and control.is_alive() and server.is_serving():
                pass
        finally:
            notifier.notify("STOPPING=1")
            server_failed = server is not None and server.error is not None
            self.request_stop("command server ended" if server_failed else "control thread ended")
            if loop is not None:  # commands from now on are refused at once, not after command_timeout_s
                loop.mailbox.close("stopping")
            if control is not None:
                control.join()  # the control thread closes the loop: torque off, dataset closed
            elif loop is not None:
                loop.close()  # start-up failed before the control thread took over
            if watchdog is not None:
                watchdog.stop()
            if server is not None:
                server.stop()
            if publisher is not None and loop is not None:  # events are stamped with the loop's position
                publisher.event(Stopping(self._stop_reason))
            if publisher_socket is not None:
                publisher_socket.close(linger=FINAL_LINGER_MS)  # the last events still go out, boundedly
            if authenticator is not None:
                authenticator.stop()
            context.term()
            notifier.close()
            os.close(lock)
        if self._control_error is not None:
            log.error("the control thread failed: %r", self._control_error)
            return 1
        if server_failed:
            log.error("the command server failed: %r; stopped so that systemd restarts the daemon", server.error)
            return 1
        log.info("stopped (%s), torque off", self._stop_reason)
        return 0

    def _control(self, loop) -> None:
        hygiene.realtime_thread(self.config.daemon.sched_fifo_priority)
        try:
            loop.run(stop=self._stop)
        except BaseException as error:
            self._control_error = error
            log.exception("the control loop failed")
        finally:
            try:
                loop.close()
            except BaseException as error:
                self._control_error = self._control_error or error
                log.exception("closing the loop failed")


# The largest message a telemetry subscriber may send: a subscription is one flag byte and a topic prefix
# (the longest topic is b"cycle"); with CURVE the handshake's INITIATE command, a few hundred bytes, counts
# too. libzmq handles subscriptions inside the control thread's send; one of 10 MB stalled the loop for 3 s
# and a 300 MB one grew the daemon without bound. Over this, the peer is disconnected.
SUBSCRIPTION_MAX_BYTES = 1024


def _restore_background(loop, state_dir: str) -> None:
    """The background captured before this start (daemon.background_store), before the loop runs."""
    from daemon import background_store

    color = background_store.load(state_dir, loop.camera.resolution)
    if color is not None:
        loop.perception.set_background(color)
        log.info("perception background restored from %s (dnctl capture-background replaces it)",
                 Path(state_dir) / background_store.FILE)


def _control_factory(config, loop):
    """daemon.control.create_control_policy bound to this daemon's config and motors; ``method`` replaces
    planner.method (load_model's)."""
    from daemon.control import create_control_policy

    tau_max = loop.motors.tau_max

    def factory(loaded, method: str):
        planner = dataclasses.replace(config.planner, method=method)
        return create_control_policy(loaded, dataclasses.replace(config, planner=planner), tau_max)
    return factory

