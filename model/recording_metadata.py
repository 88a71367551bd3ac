"""What a recording says about itself: the "metadata" object of its meta.json (docs/data.md).

The recorders build a ``RecordingMetadata`` (``daemon.recorder.describe_recording``), the writer stores its
``to_json()``, and ``Dataset.metadata`` is ``RecordingMetadata.from_json`` of what is on disk. Reading is
lenient with recordings of older dnctl versions, which wrote fewer keys: the RECORD limits, the rate and the
perception settings then come from the config they saved. No heavy imports here.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional

from drivers.config import MODEL_TAU_MAX
from model.config import PerceptionConfig


@dataclass(frozen=True)
class RecordingMetadata:
    """source: the sim scene's name, "fake" (the in-memory test devices) or "hardware".
    config: the whole configuration as TOML data (daemon.config.to_table). perception: the settings the
    images were made with (None: the recording does not say). rate_hz: the loop rate (0: not said).
    tau_max, dtau_max, torque_resolution: the RECORD excitation's limit (Nm), its largest change per frame
    (Nm) and the current grid it was drawn on (Nm; 0: not quantised), one value per actuator or one for all
    (empty: not said). seed: of the random torque (put it in record.seed to record the same excitation).
    frames_planned, minutes: what the recording was started for. actuator_models, motors_tau_max: the
    motors' models and their configured limit (Nm). camera: the camera backend; camera_has_depth: whether
    it delivered depth. clock: "lockstep" or "realtime". background_captured: a background had been
    captured (else background.npy is the uniform curtain). generator: the program that wrote a recording
    outside the daemon (e.g. "bench.sim_recording"). versions: Python's and the shaping packages' versions.
    host: the machine's name. Every field but source may be absent (None, 0, empty) in older recordings.
    """

    source: str = ""
    config: Mapping[str, Any] = field(default_factory=dict)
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
    camera: str = ""
    camera_has_depth: Optional[bool] = None
    clock: str = ""
    background_captured: Optional[bool] = None
    generator: str = ""
    versions: Mapping[str, str] = field(default_factory=dict)
    host: str = ""

    def to_json(self) -> dict:
        """JSON-able data; fields that say nothing (None, "", empty) are left out."""
        data = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is None or (not isinstance(value, (bool, int, float)) and not value):
                continue
            if isinstance(value, PerceptionConfig):
                value = {p.name: _plain(getattr(value, p.name)) for p in dataclasses.fields(value)}
            data[f.name] = _plain(value)
        return data

    @classmethod
    def from_json(cls, data: Any) -> "RecordingMetadata":
        """The metadata of ``data`` (meta.json's "metadata"). Unknown keys are ignored; ValueError names
        the key whose value has the wrong type."""
        if not isinstance(data, Mapping):
            raise ValueError(f"metadata is a {type(data).__name__}, not a JSON object")
        config = data.get("config")
        config = config if isinstance(config, Mapping) else {}
        record, motors = _section(config, "record"), _section(config, "motors")
        tau = data.get("tau_max")
        if tau is None:  # older recordings: the limit RECORD used, from their config
            tau = record.get("tau_max") or motors.get("tau_max") or MODEL_TAU_MAX.get(str(motors.get("model", "")))
        perception = data.get("perception")
        if perception is None:
            perception = config.get("perception")
        return cls(
            source=_text(data, "source") or _text(data, "scene"),
            config=config,
            perception=None if perception is None else _perception(perception),
            rate_hz=_number(data.get("rate_hz") or _section(config, "daemon").get("rate_hz") or 0.0, "rate_hz"),
            tau_max=_numbers(tau, "tau_max"),
            dtau_max=_numbers(data.get("dtau_max"), "dtau_max"),
            torque_resolution=_numbers(data.get("torque_resolution"), "torque_resolution"),
            seed=_optional_int(data, "seed"),
            frames_planned=_optional_int(data, "frames_planned"),
            minutes=None if data.get("minutes") is None else _number(data["minutes"], "minutes"),
            actuator_models=tuple(str(v) for v in _list(data.get("actuator_models"), "actuator_models")),
            motors_tau_max=_numbers(data.get("motors_tau_max"), "motors_tau_max"),
            camera=_text(data, "camera"),
            camera_has_depth=_optional_bool(data, "camera_has_depth"),
            clock=_text(data, "clock"),
            background_captured=_optional_bool(data, "background_captured"),
            generator=_text(data, "generator"),
            versions={str(k): str(v) for k, v in _mapping(data.get("versions"), "versions").items()},
            host=_text(data, "host"))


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


def _list(value: Any, key: str) -> list:
    if value is None:
        return []
    return list(value) if isinstance(value, (list, tuple)) else [value]


def _numbers(value: Any, key: str) -> tuple[float, ...]:
    """A number or a list of numbers as a tuple (empty for None)."""
    return tuple(_number(v, key) for v in _list(value, key))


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
    known = {f.name for f in dataclasses.fields(PerceptionConfig)}
    try:
        return PerceptionConfig(**{k: tuple(v) if isinstance(v, list) else v
                                   for k, v in _mapping(table, "perception").items() if k in known})
    except (TypeError, ValueError) as error:
        raise ValueError(f"metadata perception: {error}") from None
