"""The whole configuration: frozen dataclasses loaded from one TOML file plus dotted-key overrides.

Where it comes from, first match wins: ``--config FILE``, the ``DNCTL_CONFIG`` variable, else the
embedded default (the simulated rod). Then ``--set section.key=value`` overrides are applied; a value is
read as TOML (``--set motors.ids=[1,2]``, ``--set sim.clock=lockstep`` works unquoted too).
Every error is a ConfigError naming the dotted key and the reason. See docs/configuration.md.
"""
from __future__ import annotations

import dataclasses
import os
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional

from drivers.config import CameraConfig, MotorsConfig, require
from drivers.errors import ConfigError, UnknownKeyError
from drivers.registry import check_backend_types
from model.config import PerceptionConfig, PlannerConfig, TrainConfig
from sim_backend.config import SimConfig

CONFIG_ENV = "DNCTL_CONFIG"
DEFAULT_MAX_MESSAGE_BYTES = 4 * 1024 * 1024  # a client tells a request over it may have been dropped


def default_runtime_dir() -> str:
    """A private directory for the ipc sockets: $XDG_RUNTIME_DIR/dnctl, else /tmp/dnctl-$UID."""
    base = os.environ.get("XDG_RUNTIME_DIR")
    return str(Path(base) / "dnctl") if base else f"/tmp/dnctl-{os.getuid()}"


@dataclass(frozen=True)
class DaemonConfig:
    """``[daemon]``: the loop and its sockets.

    rate_hz: control rate. runtime_dir: where ipc sockets live (created with mode 0700).
    command_endpoint, telemetry_endpoint: ZeroMQ endpoints; "" puts ipc sockets in runtime_dir.
    curve_server_secret_key: path of the server's CURVE secret key file; curve_clients_dir: directory of
    allowed client public keys. Both are required for a tcp endpoint (loopback too) or an abstract ipc one.
    curve_client_secret_key, curve_server_public_key: the client side of CURVE (what `dnctl` uses to reach a
    daemon configured with the two keys above).
    max_message_bytes: larger requests disconnect the peer. image_every: publish images every Nth cycle.
    telemetry_hwm: telemetry messages queued per subscriber before the slowest loses messages.
    command_timeout_s: how long the command server waits for the loop to take a command (then "busy").
    watchdog_stall_s: the loop counts as healthy (systemd WATCHDOG=1, status.healthy) while a cycle
    finished less than this long ago (real time).
    stale_command_s: a command computed from a frame older than this is replaced by zero torque + FAULT.
    torque_rate_limit: largest torque change per cycle the safety filter lets through, Nm; 0 = no limit.
    sched_fifo_priority: 0 off; 1..99 asks for SCHED_FIFO on the control thread, nice -10 for the other
    threads and locks the process's memory as it is touched (mlockall on fault); warns where not permitted.
    torch_threads: intra-op threads for the planner (1 with SCHED_FIFO). state_dir: default place of
    recordings (``<state_dir>/recordings``) and of the captured background (``background.png``).
    test_hooks: accept the `debug_stall` command (tests only).
    """

    rate_hz: float = 30.0
    runtime_dir: str = field(default_factory=default_runtime_dir)
    command_endpoint: str = ""
    telemetry_endpoint: str = ""
    curve_server_secret_key: str = ""
    curve_clients_dir: str = ""
    curve_client_secret_key: str = ""
    curve_server_public_key: str = ""
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    image_every: int = 3
    telemetry_hwm: int = 1000
    command_timeout_s: float = 2.0
    watchdog_stall_s: float = 0.5
    stale_command_s: float = 0.5
    torque_rate_limit: float = 0.0
    sched_fifo_priority: int = 0
    torch_threads: int = 1
    state_dir: str = "dnctl-data"
    test_hooks: bool = False

    def __post_init__(self):
        require(1 <= self.rate_hz <= 500, "rate_hz", "must be in 1..500 Hz")
        require(1024 <= self.max_message_bytes <= 256 * 1024 * 1024, "max_message_bytes", "1 KiB..256 MiB")
        require(self.image_every >= 1, "image_every", "must be >= 1")
        require(0 <= self.sched_fifo_priority <= 99, "sched_fifo_priority", "must be in 0..99")
        require(self.torch_threads >= 1, "torch_threads", "must be >= 1")
        # torch's OpenMP pool is made by the first thread that plans, the control thread, and a new thread
        # inherits its creator's policy: its workers would run at SCHED_FIFO, keeping the camera grabber, the
        # recorder and ZeroMQ off the other cores while the planner runs.
        require(self.torch_threads == 1 or self.sched_fifo_priority == 0, "torch_threads",
                "must be 1 with sched_fifo_priority > 0 (torch's worker threads would inherit SCHED_FIFO)")
        require(self.telemetry_hwm >= 10, "telemetry_hwm", "must be >= 10")
        require(0.05 <= self.command_timeout_s <= 60, "command_timeout_s", "must be in 0.05..60 s")
        require(0.05 <= self.watchdog_stall_s <= 60, "watchdog_stall_s", "must be in 0.05..60 s")
        require(0 < self.stale_command_s <= 10, "stale_command_s", "must be in (0, 10] s")
        require(self.torque_rate_limit >= 0, "torque_rate_limit", "must be >= 0 (0 = no limit)")
        require(self.runtime_dir != "", "runtime_dir", "must not be empty")


@dataclass(frozen=True)
class RecordConfig:
    """``[record]``: random torque for data collection (the paper: 0.2 Nm, 0.1 Nm/frame).

    tau_max: Nm, 0 takes the motors' tau_max (0.2 Nm for the W350 scenes, 0.3 Nm for cloth's W210).
    dtau_max: largest change per frame, Nm. seed: seed of the random torque; -1 (default) draws a fresh one
    for every recording (written to its meta.json, so it can be repeated), so that recordings meant to be
    trained on together do not repeat one excitation.
    quantise: draw torques on the motors' current grid (torque constant x 2.69 mA), so the applied torque,
    which the motor rounds to that grid, keeps tau_max and dtau_max exactly.
    queue_frames: writer queue length (overflow is counted). fsync_s: how often the dataset is made durable.
    """

    tau_max: float = 0.0
    dtau_max: float = 0.1
    seed: int = -1
    quantise: bool = True
    queue_frames: int = 256
    fsync_s: float = 1.0

    def __post_init__(self):
        require(self.tau_max >= 0, "tau_max", "must be >= 0 (0 = motors.tau_max)")
        require(self.dtau_max > 0, "dtau_max", "must be > 0")
        require(self.seed >= -1, "seed", "must be >= 0, or -1 for a fresh seed per recording")
        require(self.queue_frames >= 8, "queue_frames", "must be >= 8")
        require(0 < self.fsync_s <= 10, "fsync_s", "must be in (0, 10] s")


@dataclass(frozen=True)
class Config:
    camera: CameraConfig = field(default_factory=CameraConfig)
    motors: MotorsConfig = field(default_factory=MotorsConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)

    def __post_init__(self):
        # Checks across sections, so that a config that loads can also start (``dnctl config show``).
        check_backend_types(self.camera.type, self.motors.type)
        x, y, width, height = self.perception.roi
        if width and (x + width > self.camera.width or y + height > self.camera.height):
            raise ConfigError("perception.roi", f"{self.perception.roi} (x, y, width, height) reaches past the "
                              f"{self.camera.width}x{self.camera.height} frame of camera.width x camera.height; "
                              "set one inside it, or [0, 0, 0, 0] for the whole frame")
        # Every cycle's read and write feed the Bus Watchdog: shorter than two periods, one late cycle trips it.
        period_ms = 1000.0 / self.daemon.rate_hz
        if self.motors.type == "dynamixel" and 0 < self.motors.watchdog_ms < 2 * period_ms:
            raise ConfigError("motors.watchdog_ms", f"{self.motors.watchdog_ms} ms is shorter than two control "
                              f"periods ({2 * period_ms:.0f} ms at daemon.rate_hz = {self.daemon.rate_hz:g}): "
                              "one late cycle would trip it")


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """Convert a TOML value to the annotated type, or raise ConfigError naming ``key``."""
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, Mapping):
            raise ConfigError(key, f"expected a table, got {type(value).__name__}")
        return build(hint, value, prefix=key)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            value = [value]  # a single number where a list is expected
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(key, f"expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            if arg is type(None) and value is None:
                return None
        return _coerce(value, next(a for a in typing.get_args(hint) if a is not type(None)), key)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}")
        if value != value or value in (float("inf"), float("-inf")):
            raise ConfigError(key, "must be finite")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    raise ConfigError(key, f"unsupported type {hint!r}")


def build(cls, table: Mapping[str, Any], prefix: str = ""):
    """Build dataclass ``cls`` from a mapping, rejecting unknown keys and naming bad ones."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for name, value in table.items():
        key = f"{prefix}.{name}" if prefix else name
        if name not in names:
            raise UnknownKeyError(key, f"unknown key (known: {', '.join(sorted(names))})")
        kwargs[name] = _coerce(value, hints[name], key)
    try:
        return cls(**kwargs)
    except ConfigError as error:
        raise error.under(prefix) if prefix else error from None


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"sim.scene=string"`` -> (["sim", "scene"], "string"). The value is TOML, else a bare string."""
    path, sep, raw = text.partition("=")
    if not sep or not path.strip():
        raise ConfigError(text, "an override is written section.key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return [part.strip() for part in path.strip().split(".")], value


def _merge(table: dict, path: list[str], value: Any) -> None:
    for part in path[:-1]:
        child = table.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(".".join(path), f"{part} is not a table")
        table = child
    table[path[-1]] = value


def load_config(path: str | os.PathLike | None = None, overrides: Iterable[str] = (),
                sections: Optional[Iterable[str]] = None) -> Config:
    """Load the config from ``path`` (or $DNCTL_CONFIG, or the embedded default) plus overrides. With
    ``sections`` ("motors", or "daemon.runtime_dir" for one key), only those are read and checked, the rest
    keep their defaults: for a command that must work while an unrelated setting is broken (torque-off)."""
    path = path or os.environ.get(CONFIG_ENV) or None
    table: dict = {}
    if path is not None:
        try:
            with open(path, "rb") as handle:
                table = tomllib.load(handle)
        except FileNotFoundError:
            raise ConfigError("", f"config file not found: {path}") from None
        except tomllib.TOMLDecodeError as error:
            raise ConfigError("", f"{path} is not valid TOML: {error}") from None
    in_file = _dotted_keys(table)
    overridden = set()
    for text in overrides:
        keys, value = parse_override(text)
        _merge(table, keys, value)
        overridden.add(".".join(keys))
    if sections is not None:
        table = _only(table, sections)
    try:
        return build(Config, table)
    except ConfigError as error:  # a key the file set, and no --set changed, is named with the file
        key = re.sub(r"\[\d+\]$", "", error.key)  # an element of a list: the list's key
        if key not in in_file or any(key == given or key.startswith(given + ".") for given in overridden):
            raise
        raise type(error)(error.key, f"{error.reason} (set in {path})") from None


def _dotted_keys(table: dict, prefix: str = "") -> set[str]:
    """Every key of a TOML table and its sub-tables, dotted (``{"sim": {"scene": 1}}`` -> sim, sim.scene)."""
    keys = set()
    for name, value in table.items():
        keys.add(prefix + name)
        if isinstance(value, dict):
            keys |= _dotted_keys(value, f"{prefix}{name}.")
    return keys


def _only(table: dict, sections: Iterable[str]) -> dict:
    """The parts of ``table`` that ``sections`` names (whole tables, or "table.key")."""
    kept: dict = {}
    for name in sections:
        section, _, key = name.partition(".")
        value = table.get(section)
        if not key:
            if value is not None:
                kept[section] = value
        elif isinstance(value, dict) and key in value:
            kept.setdefault(section, {})[key] = value[key]
    return kept


def to_table(config) -> dict:
    """The config as plain TOML-compatible data (tuples become lists), for metadata and `dnctl config`."""
    def plain(value):
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        return value
    return plain(config)
