"""What a recording says about itself: the "metadata" object of its meta.json (docs/data.md).

The recorders build a ``RecordingMetadata`` (``daemon.recorder.describe_recording``), the writer stores its
``to_json()``, and ``Dataset.metadata`` is ``RecordingMetadata.from_json`` of what is on disk. Reading never
makes a recording unreadable: recordings of older dnctl versions wrote fewer keys (the RECORD limits, the
rate and the perception settings then come from the config they saved), and a value this version cannot
take (the wrong type, perception settings it no longer accepts) is left unset and named in ``problems``,
which training refuses (model.train.recording_facts). No heavy imports here.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional

from drivers.config import MODEL_TAU_MAX
from model.config import PerceptionConfig, perception_from_table


@dataclass(frozen=True)
class RecordingMetadata:
    """source: the sim scene's name, "fake" (the in-memory test devices) or "hardware".
    config: the whole configuration as TOML data (daemon.config.to_table). perception: the settings the
    images were made with (None: the recording does not say). rate_hz: the loop rate (0: not said).
    tau_max, dtau_max, torque_resolution: the RECORD excitation's limit (Nm), its largest change per frame
    (Nm) and the current grid it was drawn on (Nm; 0: not quantised), one value per actuator or one for all
    (empty: not said). seed: of the random torque (put it in record.seed to record the same excitation).
    frames_planned, minutes: what the recording was started for. actuator_models, motors_tau_max: the
    motors' models and their configured limit (Nm). motors_reverse: whether each motor turned the other way
    than its own (drivers.base.MotorBus.reverse; a model keeps it, and is refused by motors set the other way).
    motors_zero_offset_rad: where each motor's own setting put its zero, rad (drivers.base.MotorBus.
    zero_offset_rad, a Dynamixel's Homing Offset; a model keeps it, and is refused by motors zeroed elsewhere).
    camera: the camera backend; camera_has_depth: whether
    it delivered depth. clock: "lockstep" or "realtime". background_captured: a background had been
    captured (else background.npy is the uniform curtain). generator: the program that wrote a recording
    outside the daemon (e.g. "bench.sim_recording"). versions: Python's and the shaping packages' versions.
    host: the machine's name. Every field but source may be absent (None, 0, empty) in older recordings.
    problems: read side only, never written: the values from_json could not take, each naming its key.
    """

    source: str = ""
    config: Mapping[str, Any] = field(default_factory=dict, hash=False)
    perception: Optional[PerceptionConfig] = None
    rate_hz: float = 0.0
    tau_max: tuple[float, ...] = ()
    dtau_max: tuple[float, ...] = ()
    torque_resolution: tuple[float, ...] = ()
    seed: Optional[int] = None
    frames_planned: Optional[int] = None
    minutes: Optional[float] = None
    actuator_models: tuple[str, ...] = ()
    motors_tau_max: tuple[float, ...] = ()
    motors_reverse: tuple[bool, ...] = ()
    motors_zero_offset_rad: tuple[float, ...] = ()
    camera: str = ""
    camera_has_depth: Optional[bool] = None
    clock: str = ""
    background_captured: Optional[bool] = None
    generator: str = ""
    versions: Mapping[str, str] = field(default_factory=dict, hash=False)
    host: str = ""
    problems: tuple[str, ...] = ()

    def to_json(self) -> dict:
        """JSON-able data; fields that say nothing (None, "", empty) are left out."""
        data = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "problems" or value is None or (not isinstance(value, (bool, int, float)) and not value):
                continue
            if isinstance(value, PerceptionConfig):
                value = {p.name: _plain(getattr(value, p.name)) for p in dataclasses.fields(value)}
            data[f.name] = _plain(value)
        return data

    @classmethod
    def from_json(cls, data: Any) -> "RecordingMetadata":
        """The metadata of ``data`` (meta.json's "metadata"). Unknown keys are ignored. Never raises: a value
        of the wrong type is left unset and named in ``problems``."""
        if not isinstance(data, Mapping):
            return cls(problems=(f"metadata is a {type(data).__name__}, not a JSON object",))
        problems: list[str] = []

        def read(parse, *args, default=None):
            try:
                return parse(*args)
            except ValueError as error:
                problems.append(str(error))
                return default

        config = data.get("config")
        config = config if isinstance(config, Mapping) else {}
        record, motors = _section(config, "record"), _section(config, "motors")
        tau = read(_numbers, data.get("tau_max"), "tau_max", default=())
        if not any(v > 0 for v in tau):  # older recordings: the limit RECORD used, from their config
            model_limit = MODEL_TAU_MAX.get(str(motors.get("model", "")))
            tau = read(_numbers, record.get("tau_max") or motors.get("tau_max") or model_limit, "config tau_max",
                       default=())
            tau = tau if any(v > 0 for v in tau) else ()
        perception = data.get("perception") or config.get("perception")
        rate = data.get("rate_hz") or _section(config, "daemon").get("rate_hz") or 0.0
        return cls(
            source=read(_text, data, "source", default="") or read(_text, data, "scene", default=""),
            config=config,
            perception=None if not perception else read(_perception, perception),
            rate_hz=read(_number, rate, "rate_hz", default=0.0),
            tau_max=tau,
            dtau_max=read(_numbers, data.get("dtau_max"), "dtau_max", default=()),
            torque_resolution=read(_numbers, data.get("torque_resolution"), "torque_resolution", default=()),
            seed=read(_optional_int, data, "seed"),
            frames_planned=read(_optional_int, data, "frames_planned"),
            minutes=None if data.get("minutes") is None else read(_number, data["minutes"], "minutes"),
            actuator_models=tuple(str(v) for v in _list(data.get("actuator_models"))),
            motors_tau_max=read(_numbers, data.get("motors_tau_max"), "motors_tau_max", default=()),
            motors_reverse=read(_bools, data.get("motors_reverse"), "motors_reverse", default=()),
            motors_zero_offset_rad=read(_numbers, data.get("motors_zero_offset_rad"), "motors_zero_offset_rad",
                                        default=()),
            camera=read(_text, data, "camera", default=""),
            camera_has_depth=read(_optional_bool, data, "camera_has_depth"),
            clock=read(_text, data, "clock", default=""),
            background_captured=read(_optional_bool, data, "background_captured"),
            generator=read(_text, data, "generator", default=""),
            versions={str(k): str(v) for k, v in read(_mapping, data.get("versions"), "versions", default={}).items()},
            host=read(_text, data, "host", default=""),
            problems=tuple(problems))


def _plain(value):
    return [_plain(v) for v in value] if isinstance(value, (tuple, list)) else \
        {k: _plain(v) for k, v in value.items()} if isinstance(value, Mapping) else value


def _section(config: Mapping, name: str) -> Mapping:
    value = config.get(name)
    return value if isinstance(value, Mapping) else {}


def _text(data: Mapping, key: str) -> str:
    value = data.get(key)
    if value is None:
        return ""
    if not isinstance(value, str):
        raise ValueError(f"metadata {key} is a {type(value).__name__}, not a string")
    return value


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"metadata {key} is {value!r}, not a number")
    return float(value)


def _list(value: Any) -> list:
    if value is None:
        return []
    return list(value) if isinstance(value, (list, tuple)) else [value]


def _numbers(value: Any, key: str) -> tuple[float, ...]:
    """A number or a list of numbers as a tuple (empty for None)."""
    return tuple(_number(v, key) for v in _list(value))


def _bools(value: Any, key: str) -> tuple[bool, ...]:
    """A bool or a list of bools as a tuple (empty for None)."""
    values = _list(value)
    if not all(isinstance(v, bool) for v in values):
        raise ValueError(f"metadata {key} is {value!r}, not true or false per motor")
    return tuple(values)


def _mapping(value: Any, key: str) -> Mapping:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ValueError(f"metadata {key} is a {type(value).__name__}, not a JSON object")
    return value


def _optional_int(data: Mapping, key: str) -> Optional[int]:
    value = data.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"metadata {key} is {value!r}, not an integer")
    return value


def _optional_bool(data: Mapping, key: str) -> Optional[bool]:
    value = data.get(key)
    if value is not None and not isinstance(value, bool):
        raise ValueError(f"metadata {key} is {value!r}, not true or false")
    return value


def _perception(table: Any) -> PerceptionConfig:
    """The [perception] settings of ``table``; keys this dnctl does not know are ignored."""
    try:
        return perception_from_table(_mapping(table, "perception"))
    except (TypeError, ValueError) as error:
        raise ValueError(f"metadata perception: {error}") from None
