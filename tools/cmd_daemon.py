"""dnctl commands that run or talk to the daemon (docs/protocol.md), and `torque-off` for systemd.

`dnctl daemon` runs it in the foreground (what the systemd unit starts). The rest are clients: they load
the same config to find the endpoints, send one command with timeouts and bounded retries, and print the
answer; `record`, `watch` and `telemetry` also read the telemetry stream.
"""
from __future__ import annotations

import json
import sys
import time
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Optional

from drivers.errors import shortened
from model.config import PLANNER_METHODS
from model.jsonable import as_json
from tools.argtypes import positive_float, positive_int

if TYPE_CHECKING:
    from tools.status_reply import StatusReply


def register(subparsers, common) -> None:
    def add(name, function, help_text):
        parser = subparsers.add_parser(name, parents=[common], help=help_text)
        parser.set_defaults(run=function)
        return parser

    parser = add("daemon", cmd_daemon, "run the daemon in the foreground (what systemd runs)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                        help="lowest level logged (to stderr: journald under systemd; default INFO)")
    add("status", cmd_status, "the daemon's mode, rate, misses, devices").add_argument(
        "--json", action="store_true", help="print the status as JSON")
    add("set-target", cmd_set_target, "set the target image (PNG); controls toward it when a model is "
        "loaded").add_argument("png", metavar="PATH.png")
    add("capture-target", cmd_capture_target, "save the current binary image as a PNG target").add_argument(
        "out", metavar="OUT.png")
    add("capture-background", cmd_capture_background, "use the current frame as the perception background "
        "(the empty scene)")
    parser = add("record", cmd_record, "record random-torque data; waits with a progress bar (Ctrl-C stops)")
    parser.add_argument("--minutes", type=positive_float, required=True, help="recording length in minutes")
    parser.add_argument("--out", metavar="DIR", default="", help="directory the recording is made in, as "
                        "DIR/<scene>-<date>-<time> (printed at the end; default: <daemon.state_dir>/recordings "
                        "on the daemon's side)")
    add("stop", cmd_stop, "stop recording or control: back to IDLE, torque off")
    add("control", cmd_control, "start control toward the stored target (needs a model)")
    parser = add("load-model", cmd_load_model, "load an exported model (checked against the hardware)")
    parser.add_argument("path", metavar="PATH")
    parser.add_argument("--method", choices=PLANNER_METHODS, default="",
                        help="the planner's initialiser for this model (default: the daemon's planner.method)")
    add("reset-fault", cmd_reset_fault, "leave FAULT: reopen the devices, reboot motors that report a hardware "
        "error, back to IDLE")
    add("watch", cmd_watch, "live view: mode, rate, misses, torque, chamfer, warnings").add_argument(
        "--seconds", type=positive_float, default=None, help="stop after this long (default: until Ctrl-C)")
    parser = add("telemetry", cmd_telemetry, "print telemetry messages as JSON lines")
    parser.add_argument("--json", action="store_true", help="JSON lines (the only format; accepted for clarity)")
    parser.add_argument("--count", type=positive_int, default=None, help="stop after N messages")
    parser.add_argument("--topics", default="cycle,event",
                        help="comma-separated: cycle, image, event (default cycle,event)")
    parser.add_argument("--timeout", type=positive_float, default=10.0,
                        help="give up after this many seconds of silence (default 10)")
    add("torque-off", cmd_torque_off, "open the configured motor bus directly and turn torque off "
        "(systemd ExecStopPost; the daemon must not be running)")


# --- helpers ------------------------------------------------------------------------------------------
def _config(args):
    from tools.cli import load_config_from
    return load_config_from(args)


def _client_config(args):
    """The config of a command that asks the running daemon: a --set it would ignore is refused."""
    from tools.cli import load_client_config
    return load_client_config(args)


def _client(args):
    from tools.client import Client
    return Client.from_config(_client_config(args))


def _absolute(path: str) -> str:
    return str(Path(path).expanduser().absolute()) if path else ""


def _fmt(values, digits: int = 3) -> str:
    return "-" if values is None else " ".join(f"{v:+.{digits}f}" for v in values)


def _maybe(value, spec: str = ".1f") -> str:
    return "-" if value is None else format(value, spec)


# --- commands -----------------------------------------------------------------------------------------
def cmd_daemon(args) -> int:
    import logging
    import logging.handlers
    import queue

    from daemon.service import Daemon

    # The control thread only queues its log records; a listener thread writes them to stderr (journald
    # under systemd), so a slow or stalled log sink never holds up a cycle or a torque off.
    output = logging.StreamHandler(sys.stderr)
    output.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    records: queue.SimpleQueue = queue.SimpleQueue()
    listener = logging.handlers.QueueListener(records, output)
    queued = logging.handlers.QueueHandler(records)
    # QueueHandler.prepare bakes its formatter's output into the message; without a formatter of its own
    # basicConfig gives it the default one, and each line would carry its level and name twice.
    queued.setFormatter(logging.Formatter("%(message)s"))
    logging.basicConfig(level=args.log_level, handlers=[queued])
    listener.start()
    try:
        return Daemon(_config(args)).run()
    finally:
        listener.stop()  # writes out what is queued


def cmd_status(args) -> int:
    from tools.status_reply import StatusReply

    with _client(args) as client:
        wire = client.call("status")
    if args.json:
        print(json.dumps(as_json(wire), indent=1, sort_keys=True))  # the map as sent, keys we do not know too
        return 0
    status = StatusReply.from_wire(wire)
    repeated = "" if status.repeated_frames is None else f"{status.repeated_frames} repeated frames, "
    print(f"mode      {status.mode.value}" + (f"  (fault: {status.fault})" if status.fault else ""))
    print(f"loop      {status.measured_hz:.1f} Hz of {status.rate_hz:g} ({status.clock}), "
          f"{status.overruns} missed deadlines, {repeated}"
          f"lateness p99 {status.lateness_ms_p99:.2f} ms, "
          f"cycle p99 {status.cycle_ms_p99:.2f} ms, {'healthy' if status.healthy else 'STALLED'}"
          + (f", hypervisor steal {status.steal_s:.1f} s" if status.steal_s else ""))
    print(f"devices   camera {status.camera}, motors {status.motors} "
          f"({status.num_actuators} x {', '.join(status.actuator_models)}, tau_max "
          f"{_fmt(status.tau_max)} Nm)" + (f", scene {status.scene}" if status.scene else ""))
    for line in _diagnostics_lines(status.diagnostics or {}):
        print(line)
    for warning in status.warnings:
        print(f"WARNING   {warning}")
    joint = status.joint
    if joint:
        print(f"joints    position {_fmt(joint.position)} rad, velocity {_fmt(joint.velocity)} rad/s")
    model = status.model
    print(f"model     {model.path} (T={model.horizon}{_weights(model)})" if model else "model     none")
    print(f"target    {'set' if status.has_target else 'none'}, background "
          f"{'captured' if status.has_background else 'none'}")
    recording = status.recording
    if recording:
        print(f"recording {recording.path}: {recording.frames}/{recording.total} frames, "
              f"{recording.dropped} dropped{' (ended, closing the dataset)' if recording.closing else ''}")
    elif status.last_recording:
        last = status.last_recording
        print(f"last rec. {last.path}: {last.frames} frames, {last.dropped} dropped"
              f"{'' if last.complete else ' (incomplete: stopped early, or the writer failed)'}")
    print(f"daemon    pid {status.pid}, dnctl {status.version}, protocol {status.protocol}")
    return 0


# The fields each shipped backend's diagnostics carry (docs/protocol.md): a map with them gets its own line.
DYNAMIXEL_FIELDS = frozenset({"transactions", "stale", "total_errors", "last_error", "voltage_v", "temperature_c"})
REALSENSE_FIELDS = frozenset({"frames", "skipped", "timeouts", "resets", "errors", "last_error"})


def _diagnostics_lines(diagnostics: dict) -> list[str]:
    """`dnctl status` lines for the backends' own health figures (docs/protocol.md, status.diagnostics); the
    figures of a backend this client does not know are shown as they came, field by field."""
    lines = []
    motors, camera = diagnostics.get("motors"), diagnostics.get("camera")
    if motors and DYNAMIXEL_FIELDS <= motors.keys():
        if motors["transactions"]:  # nothing read yet (FAULT at connect): no figures to show
            lines.append(_dynamixel_line(motors))
    elif motors:
        lines.append(f"motors    {_fields_line(motors)}")
    if camera and REALSENSE_FIELDS <= camera.keys():
        lines.append(f"camera    {camera['frames']} frames ({camera['skipped']} not delivered), "
                     f"{camera['timeouts']} timeouts, {camera['resets']} resets, {camera['errors']} errors"
                     + (f" (last: {camera['last_error']})" if camera["last_error"] else ""))
    elif camera:
        lines.append(f"camera    {_fields_line(camera)}")
    return lines


def _dynamixel_line(motors: dict) -> str:
    stale = sum(motors["stale"])
    volts = " ".join(f"{v:.1f}" for v in motors["voltage_v"])
    celsius = " ".join(f"{t:.0f}" for t in motors["temperature_c"])
    lost_goals = sum(motors.get("lost_goal_writes", ()))
    return (f"motor bus {sum(motors['total_errors'])} lost replies in {motors['transactions']} sync "
            f"reads, {volts} V, {celsius} C" + (f", {stale} motor(s) stale (last reply lost)" if stale else "")
            + (f", {lost_goals} goal writes not taken" if lost_goals else "")
            + (f", last error {'; '.join(e for e in motors['last_error'] if e)}" if any(motors["last_error"]) else ""))


def _fields_line(figures: dict) -> str:
    return ", ".join(f"{name} {shortened(str(value), 80)}" for name, value in figures.items())


def cmd_set_target(args) -> int:
    from daemon.loop_values import Mode

    data = Path(args.png).read_bytes()
    with _client(args) as client:
        result = client.set_target(data)
        status = None if result.control else client.status()
    if status is None:
        state = "controlling toward it"
    elif status.mode is Mode.FAULT:
        state = f"stored; no control in FAULT ({status.fault}): `dnctl reset-fault` once fixed"
    elif status.model is None:
        state = "stored (load a model to control)"
    else:
        state = f"stored (control starts from IDLE: `dnctl control` after the {status.mode.value} ends)"
    print(f"target: {result.pixels} object pixels, {state}; mode {result.mode.value}")
    return 0


def cmd_capture_target(args) -> int:
    with _client(args) as client:
        result = client.capture_target()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)  # as sim target and dataset preview do
    Path(args.out).write_bytes(result.png)
    print(f"wrote {args.out} (frame {result.frame_number})")
    return 0


def cmd_capture_background(args) -> int:
    with _client(args) as client:
        result = client.capture_background()
    print(f"background captured (frame {result.frame_number})")
    return 0


def cmd_stop(args) -> int:
    with _client(args) as client:
        result = client.stop()
    print(f"{result.stopped.value} -> {result.mode.value}")
    return 0


def cmd_control(args) -> int:
    with _client(args) as client:
        result = client.control()
    print(f"mode {result.mode.value}")
    return 0


def _weights(model) -> str:
    """The model line's ', weights 1a2b3c4d5e6f' (the digest `dnctl model info` prints), or '' from a daemon
    before it."""
    return f", weights {model.weights_sha256[:12]}" if model.weights_sha256 else ""


def cmd_load_model(args) -> int:
    from daemon.loop_values import Mode
    from drivers.errors import DnctlError

    with _client(args) as client:
        # method sent only when asked for: a daemon of an earlier version takes no such argument
        result = client.load_model(_absolute(args.path), method=args.method)
        try:  # the load is done: a status that fails now only loses the hint below
            status = client.status()
        except DnctlError:
            status = None
    model = result.model
    note = "" if result.perception_matches else " (warning: trained with other perception settings)"
    print(f"loaded {model.path}: T={model.horizon}, M={model.num_actuators}, {model.channels} channels, "
          f"{model.image_size} px, planner {'?' if model.method is None else model.method}{_weights(model)}{note}")
    for warning in result.warnings:  # the model's held-out figures, the motors' zeros
        print(f"warning: {warning}", file=sys.stderr)
    if result.beats_copy is False and not result.warnings:  # a daemon from before the reply's warnings
        print("warning: on its held-out data this model predicts worse than copying the current image "
              "(`dnctl model info` has the figures): record longer or train longer before relying on it",
              file=sys.stderr)
    if status is not None and status.has_target and status.mode is Mode.IDLE:  # loading never starts torque
        print("a target is stored: `dnctl control` starts control toward it (torque on)")
    return 0


def cmd_reset_fault(args) -> int:
    from daemon.loop_values import Mode

    with _client(args) as client:
        result = client.reset_fault()
        fault = client.status().fault if result.mode is Mode.FAULT else None
    print(f"mode {result.mode.value}" + (f"  (still: {fault})" if fault else ""))
    return 0 if result.mode is not Mode.FAULT else 1


def cmd_record(args) -> int:
    from tools.client import Client, Telemetry
    from tools.recording_client import record

    config = _client_config(args)
    with Client.from_config(config) as client, Telemetry.from_config(config, topics=(b"event",)) as events:
        time.sleep(0.2)  # let the subscription reach the daemon before the recording starts
        return record(client, events, args.minutes, _absolute(args.out))


def cmd_watch(args) -> int:
    from drivers.errors import DnctlError
    from tools.client import Client, Telemetry

    config = _client_config(args)
    client = Client.from_config(config)
    status = client.status()  # fails clearly when no daemon runs
    view = WatchView(status)
    deadline = None if args.seconds is None else time.monotonic() + args.seconds
    # On a terminal the view is redrawn in place; into a pipe or file it is written out once a second.
    clear, every = ("\x1b[H\x1b[2J", 0.25) if sys.stdout.isatty() else ("\n", 1.0)
    with client, Telemetry.from_config(config, topics=(b"cycle", b"event")) as telemetry:
        try:
            last_draw = asked = 0.0
            while (deadline is None or time.monotonic() < deadline) and view.stopped is None:
                item = telemetry.receive(0.25)
                if item is not None:
                    view.add(*item)
                # another daemon now (systemd restarted it): its devices, clock, rate
                if view.restarted and time.monotonic() - asked > 1.0:
                    asked = time.monotonic()
                    try:
                        view.restart(client.status())
                    except DnctlError:
                        pass  # not answering yet: asked again in a second (the view meanwhile says silence)
                if time.monotonic() - last_draw > every or view.stopped is not None:
                    last_draw = time.monotonic()
                    sys.stdout.write(clear + view.render() + "\n")
                    sys.stdout.flush()
        except KeyboardInterrupt:
            pass
    return 0 if view.stopped is None else 1


class WatchView:
    """The text of `dnctl watch`, from cycle and event messages. The devices' warnings start as status gave
    them and follow the health events."""

    def __init__(self, status: StatusReply, clock=time.monotonic):
        self.arrivals: deque = deque(maxlen=300)
        self.latency: deque = deque(maxlen=300)
        self.events: deque = deque(maxlen=6)
        self.stopped: Optional[str] = None  # the reason of the daemon's stopping event, once it came
        self._clock = clock
        self._since = clock()  # the last cycle's arrival, or the start
        self._follow(status)

    def _follow(self, status: StatusReply) -> None:
        """Show the daemon ``status`` describes, from its own cycles only (a rate over two daemons' cycle
        numbers means nothing)."""
        self.status, self.cycle = status, None
        self.restarted = False  # set when a new daemon publishes: restart() with its status
        self.arrivals.clear()
        self.latency.clear()
        self.warnings: list[str] = list(status.warnings)
        # A cycle comes every period in every mode: three periods (at least 1.5 s) without one is silence.
        self.silence_s = max(1.5, 3.0 / float(status.rate_hz))

    def restart(self, status: StatusReply) -> None:
        """Follow a daemon that started since (a new pid)."""
        self._follow(status)
        self.events.append(f"{'':>8}  {'(restarted)':<16} pid {status.pid}")

    def add(self, topic: str, message: dict) -> None:
        from daemon.loop_values import HealthChanged, Started, Stopping  # here, not when `dnctl` builds its parser

        kind = message.get("kind") if topic == "event" else None
        started = kind == Started.kind and message.get("pid") != self.status.pid
        # a cycle numbered below the last one: a new daemon, whose started event this view missed
        renumbered = topic == "cycle" and self.cycle is not None and message["index"] < self.cycle["index"]
        if started or renumbered:
            self.restarted = True
            self.arrivals.clear()
            self.latency.clear()
        if kind == Stopping.kind:
            self.stopped = str(message.get("reason", ""))
        if kind == HealthChanged.kind:
            self.warnings = [str(w) for w in message.get("warnings", ())]
        if topic == "cycle":
            self.cycle = message
            self._since = self._clock()
            self.arrivals.append((self._since, message["index"]))
            self.latency.append(message["timing"]["lateness"])
        elif topic == "event":
            details = {k: v for k, v in message.items() if k not in ("v", "type", "kind", "index", "time")}
            self.events.append(f"{message['index']:>8}  {message['kind']:<16} {json.dumps(as_json(details))[:90]}")

    def rate(self) -> Optional[float]:
        """Cycles per second over the cycles received (up to the last 300); None before two arrived apart."""
        if len(self.arrivals) < 2:
            return None
        (t0, i0), (t1, i1) = self.arrivals[0], self.arrivals[-1]
        return (i1 - i0) / (t1 - t0) if t1 > t0 else None

    def render(self) -> str:
        c = self.cycle
        lines = [f"dnctl watch  {self.status.camera}/{self.status.motors}  "
                 f"{self.status.clock} {self.status.rate_hz:g} Hz   (Ctrl-C to quit)", ""]
        warnings = [f"WARNING    {w}" for w in self.warnings]
        if c is None:
            return "\n".join(lines + warnings + ["waiting for telemetry ..."] + self._state_lines())
        late = sorted(self.latency)
        p99 = late[min(len(late) - 1, int(0.99 * len(late)))]
        # this view's own window (the cycles received since it started, up to 300), not status's
        lines += [
            f"mode       {c['mode']}",
            f"cycle      {c['index']}   rate {_maybe(self.rate(), '.1f')} Hz   missed deadlines {c['overruns']}",
            f"timing ms  total {c['timing']['total']:.2f}  plan {c['timing']['plan']:.2f}  "
            f"lateness p99 {p99:.2f} (last {len(late)} cycles)",
            f"torque Nm  {_fmt(c['torque'])}  ({'on' if c['torque_on'] else 'off'})",
            f"position   {_fmt(c['position'])} rad",
            f"chamfer    {_maybe(c['chamfer'])} px   loss {_maybe(c['loss_before'], '.4f')} -> "
            f"{_maybe(c['loss_after'], '.4f')}   {c['initialiser'] or ''}",
        ] + warnings + ["", "recent events:"]
        return "\n".join(lines + list(self.events) + self._state_lines())

    def _state_lines(self) -> list[str]:
        silent = self._clock() - self._since
        if self.stopped is not None:
            return ["", f"the daemon stopped ({self.stopped}): the view above is its last state"]
        if silent > self.silence_s:
            return ["", f"NO TELEMETRY for {silent:.0f} s: the daemon is stalled or gone; the view above is stale"]
        return []


def cmd_telemetry(args) -> int:
    from daemon.protocol import TOPICS
    from tools.client import Telemetry

    topics = tuple(t.strip().encode() for t in args.topics.split(",") if t.strip())
    unknown = [t.decode() for t in topics if t not in TOPICS]
    if unknown:
        print(f"dnctl: error: unknown topic {unknown[0]!r} (known: cycle, image, event)", file=sys.stderr)
        return 2
    config = _client_config(args)
    _client(args).call("status")  # a clear error when no daemon runs
    count = 0
    with Telemetry.from_config(config, topics=topics) as telemetry:
        try:
            while args.count is None or count < args.count:
                item = telemetry.receive(args.timeout)
                if item is None:
                    print(f"dnctl: error: no telemetry for {args.timeout:g} s", file=sys.stderr)
                    return 1
                print(json.dumps(as_json(item[1]), separators=(",", ":")), flush=True)
                count += 1
        except KeyboardInterrupt:
            pass
    return 0


def _torque_off_by_connect(config) -> int:
    """A backend without a torque-off hook: connect() ends PASSIVE, torque disabled by contract."""
    from daemon.assembly import make_clock
    from drivers import registry

    bus = registry.create_motor_bus(config.motors, registry.BackendContext(config, make_clock(config)))
    bus.connect()
    try:
        count = bus.num_actuators
    finally:
        bus.disconnect()
    print(f"torque off: {count} motor(s) on {config.motors.type}")
    return 0


TORQUE_OFF_SECTIONS = ("motors", "daemon.runtime_dir", "sim")
# What a torque-off hook reads of [motors]: with these alone it still runs when another key of [motors] is
# broken (an edit while the daemon ran: the stop hook after a crash must still reach the motors).
TORQUE_OFF_HOOK_SECTIONS = ("motors.type", "motors.port", "motors.baudrate", "motors.ids", "motors.latency_timer_ms",
                            "daemon.runtime_dir")


def cmd_torque_off(args) -> int:
    """With no daemon running (systemd ExecStopPost): the backend's torque-off hook where the registry names
    one (Dynamixel: a broadcast first, no ping or set-up that one dead motor could stop), else connect and
    disconnect."""
    from daemon import runtime_lock
    from daemon.config import load_config
    from drivers import registry
    from drivers.errors import ConfigError, DnctlError
    from tools.cmd_hardware import report_torque_off

    # Only what torque-off uses: a section broken while the daemon ran must not keep the motors powered.
    try:
        config = load_config(args.config, args.overrides, sections=TORQUE_OFF_SECTIONS)
    except ConfigError as error:
        config = load_config(args.config, args.overrides, sections=TORQUE_OFF_HOOK_SECTIONS)
        if registry.motor_bus_torque_off(config.motors) is None:
            raise  # the bus is turned off by connecting it, which needs the whole section
        print(f"dnctl: warning: {error}; torque off with the port, baud rate and ids alone", file=sys.stderr)
    pid = runtime_lock.holder(Path(config.daemon.runtime_dir))
    if pid == runtime_lock.UNKNOWN:
        raise DnctlError(f"cannot tell whether a dnctl daemon holds {config.daemon.runtime_dir} (its lock is not "
                         "readable by this user): run torque-off as the daemon's user")
    if pid is not None:  # it owns the port: a second opener would fight it over the bus
        raise DnctlError(f"a dnctl daemon (pid {pid}) is running with {config.daemon.runtime_dir} and holds the "
                         "motors; `dnctl stop` turns their torque off, or stop the daemon first (one that does not "
                         "answer, stopped or hung: `sudo systemctl stop dnctl`, or kill it; then torque-off runs)")
    hook = registry.motor_bus_torque_off(config.motors)
    if hook is None:
        return _torque_off_by_connect(config)
    motors = config.motors
    return report_torque_off(f"{motors.type} {motors.port}", motors.ids, hook(motors))

