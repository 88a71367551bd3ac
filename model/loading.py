"""The one loader of exported Dynamics-Nets, and the metadata every export carries.

An exported model is a TorchScript file (model/export.py) with ``dnctl/metadata.json`` stored inside it as
an extra file, so the file alone says what it was trained for. ``load_model(path, expect)`` is the only
place in dnctl that calls ``torch.jit.load``; given the hardware it is about to drive (``HardwareSpec``) it
refuses a model built for another number of actuators, input channels, image size, torque limit, frame rate,
motor direction or source (``ModelMetadata.check``) with a ``ModelMismatchError`` that names both values.
Nothing is changed by a refused load, so a daemon keeps its old model.

TorchScript is deprecated in torch 2.13 and every ``torch.jit`` entry point warns; ``quiet_torchscript()``
silences those warnings where we call them, so that ``-W error`` or a strict warning filter can never turn
a model load into a failure.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional

import torch

from drivers.config import describe_reverse
from drivers.errors import DnctlError, shortened
from model.config import PerceptionConfig, perception_from_table
from model.net import Normalisation, predicted_steps

METADATA_FILE = "dnctl/metadata.json"
FORMAT = "dnctl-dynamics-net"
FORMAT_VERSION = 1
# Relative tolerance when comparing a model's tau_max with the hardware's (config values written by hand).
TAU_MAX_RTOL = 1e-3
RATE_RTOL = 1e-3  # as training compares the rates of its recordings
MAX_PATH_SHOWN = 200  # characters of a path quoted in an error (a client may send 4096)


class ModelLoadError(DnctlError, ValueError):
    """The file is missing, is not TorchScript, or is not a dnctl model (metadata absent or invalid)."""


class ModelMismatchError(DnctlError, ValueError):
    """The model was trained for other hardware. ``field`` names what differs; both values are kept."""

    def __init__(self, path: str, field_name: str, model_value: Any, hardware_value: Any, what: str):
        super().__init__(f"model {path} does not fit this hardware: it was trained for {what} "
                         f"{field_name} = {model_value}, the hardware has {hardware_value}")
        self.path = path
        self.field = field_name
        self.model_value = model_value
        self.hardware_value = hardware_value


@contextlib.contextmanager
def quiet_torchscript():
    """Silence warnings raised by torch.jit calls inside the block (deprecation notices of torch 2.13)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


@dataclass(frozen=True)
class HardwareSpec:
    """What the hardware (or sim world) offers, for ``load_model(path, expect=...)``.

    num_actuators: M. channels: 3, or 4 when the camera delivers depth. tau_max: (M,) Nm torque limits.
    image_size: side of the perception output (PerceptionConfig.size); None skips the check.
    source: what the frames come from (daemon.assembly.source_name: a sim scene or "hardware"); a model
    whose recordings name other sources is refused. "" or "fake" skips the check.
    rate_hz: the control rate (daemon.rate_hz); None skips the check. T frames ahead, the velocity and the
    flow's pixels per frame all mean the training rate's.
    reverse: (M,) whether each motor turns the other way than its own (drivers.base.MotorBus.reverse); a
    model trained with another direction is refused (its torques would push the other way). Empty skips it.
    zero_offset_rad: (M,) rad, where each motor's own setting puts its zero (drivers.base.MotorBus.
    zero_offset_rad); not checked here: the daemon warns of a model trained with other zeros
    (drivers.config.zeros_warning). Empty: not known.
    """

    num_actuators: int
    channels: int
    tau_max: tuple[float, ...]
    image_size: Optional[int] = None
    source: str = ""
    rate_hz: Optional[float] = None
    reverse: tuple[bool, ...] = ()
    zero_offset_rad: tuple[float, ...] = ()

    def __post_init__(self):
        tau = tuple(float(v) for v in self.tau_max)
        object.__setattr__(self, "tau_max", tau)
        if len(tau) != self.num_actuators:
            raise ValueError(f"tau_max: expected {self.num_actuators} values, got {len(tau)}")
        object.__setattr__(self, "reverse", tuple(bool(r) for r in self.reverse))
        if self.reverse and len(self.reverse) != self.num_actuators:
            raise ValueError(f"reverse: expected {self.num_actuators} values, got {len(self.reverse)}")
        object.__setattr__(self, "zero_offset_rad", tuple(float(v) for v in self.zero_offset_rad))
        if self.zero_offset_rad and len(self.zero_offset_rad) != self.num_actuators:
            raise ValueError(f"zero_offset_rad: expected {self.num_actuators} values, got {len(self.zero_offset_rad)}")


@dataclass(frozen=True)
class DatasetIdentity:
    """One recording a model was trained on: where it was, a content hash, how many frames, what scene."""

    path: str
    sha256: str
    frames: int
    scene: str = ""


HELD_OUT_SETS = {"test": "test set", "selection": "figures on the selection set: no independent test chunks"}


def describe_set(held_out_set: str) -> str:
    """Words for a ``held_out_set`` of ValidationMetrics or HeldOutFigures: "test" or "selection"."""
    return HELD_OUT_SETS.get(held_out_set, held_out_set)


def chamfer_gain(chamfer: float, baseline: float) -> float:
    """The prediction's gain over a baseline (copy-current, mean image): 0.3 = a 30 % lower mean chamfer
    distance; 0 where the baseline's is 0."""
    return 1.0 - chamfer / baseline if baseline > 0 else 0.0


@dataclass(frozen=True)
class ValidationMetrics:
    """Held-out figures (see model/metrics.py). Chamfer distances in px, mean over samples.

    loss: MSE against the blurred target. chamfer: prediction thresholded at ``threshold`` vs actual image
    at t+T. copy_chamfer: the current image as the prediction. mean_chamfer: the mean training image,
    thresholded. train_loss: the training loss of the kept epoch. held_out_set: "test" when the samples are
    from held-out chunks that did not choose the kept epoch, "selection" when they are from the chunks that
    did (a recording with too few held-out chunks for a test set; also every model exported before dnctl had
    a test set, hence the default).
    """

    samples: int
    loss: float
    chamfer: float
    copy_chamfer: float
    mean_chamfer: float
    threshold: float = 0.5
    train_loss: Optional[float] = None
    held_out_set: str = "selection"


@dataclass(frozen=True)
class TrainingRecord:
    """How the model was trained (enough to reproduce it)."""

    seed: int
    epochs: int
    best_epoch: int
    train_samples: int
    duration_s: float
    torch_version: str
    created_utc: str
    config: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ModelMetadata:
    """Everything an exported model says about itself.

    horizon: T. num_actuators: M. channels: 3 or 4. image_size: S. feature_size: F of encode().
    tau_max: (M,) Nm the training data was recorded with. rate_hz: frame rate of the training data.
    beta: the loss blur scale. use_depth: channel 4 is depth. perception: the pipeline settings the
    training data went through (use the same for live frames). normalisation: the input statistics inside
    the module. datasets: training data identity. metrics: held-out figures (None if not evaluated).
    predicted_steps: K, images the net predicts on the way to t+T (model/net.py; 1, the paper's, for models
    exported before it existed).
    reverse: (M,) the motors' directions in the training data (RecordingMetadata.motors_reverse; empty for
    models of recordings that did not say, and those exported before it existed).
    zero_offset_rad: (M,) rad, the motors' zeros in the training data (RecordingMetadata.
    motors_zero_offset_rad; empty where not said, as reverse).
    """

    horizon: int
    num_actuators: int
    channels: int
    image_size: int
    feature_size: int
    tau_max: tuple[float, ...]
    rate_hz: float
    beta: float
    use_depth: bool
    perception: PerceptionConfig
    normalisation: Normalisation
    datasets: tuple[DatasetIdentity, ...]
    metrics: Optional[ValidationMetrics]
    training: Optional[TrainingRecord]
    predicted_steps: int = 1
    reverse: tuple[bool, ...] = ()
    zero_offset_rad: tuple[float, ...] = ()
    format: str = FORMAT
    version: int = FORMAT_VERSION

    @property
    def steps(self) -> tuple[int, ...]:
        """The frame offsets of the images the net predicts (as NetSpec.steps), the last T."""
        return predicted_steps(self.horizon, self.predicted_steps)

    def to_json(self) -> str:
        return json.dumps(_plain(self), indent=1, sort_keys=True, allow_nan=True)

    @staticmethod
    def from_json(text: str | bytes) -> "ModelMetadata":
        """Parse and validate; a missing or malformed field raises ModelLoadError naming it."""
        try:
            table = json.loads(text)
        except (ValueError, UnicodeDecodeError) as error:
            raise ModelLoadError(f"model metadata is not valid JSON: {error}") from None
        if not isinstance(table, dict) or table.get("format") != FORMAT:
            raise ModelLoadError(f"not a dnctl model (metadata format is {table.get('format')!r}, "
                                 f"expected {FORMAT!r})" if isinstance(table, dict) else "not a dnctl model")
        if table.get("version") != FORMAT_VERSION:
            raise ModelLoadError(f"model metadata version {table.get('version')!r} is not supported "
                                 f"(this dnctl reads version {FORMAT_VERSION})")
        try:
            return _metadata_from_table(table)
        except KeyError as error:
            raise ModelLoadError(f"model metadata is missing the field {error}") from None
        except (TypeError, ValueError) as error:
            raise ModelLoadError(f"model metadata is invalid: {type(error).__name__}: {error}") from None

    def check(self, expect: HardwareSpec, path: str = "") -> None:
        """Raise ModelMismatchError unless the model fits ``expect``."""
        if self.num_actuators != expect.num_actuators:
            raise ModelMismatchError(path, "M", self.num_actuators, expect.num_actuators, "actuators")
        if self.channels != expect.channels:
            raise ModelMismatchError(path, "channels", self.channels, expect.channels,
                                     "input channels (4 = with depth)")
        if expect.image_size is not None and self.image_size != expect.image_size:
            raise ModelMismatchError(path, "image_size", self.image_size, expect.image_size, "images of side")
        for model_tau, hardware_tau in zip(self.tau_max, expect.tau_max):
            if not math.isclose(model_tau, hardware_tau, rel_tol=TAU_MAX_RTOL):
                raise ModelMismatchError(path, "tau_max", list(self.tau_max), list(expect.tau_max), "torque limits")
        if expect.rate_hz is not None and not math.isclose(self.rate_hz, expect.rate_hz, rel_tol=RATE_RTOL):
            raise ModelMismatchError(path, "rate_hz", self.rate_hz, expect.rate_hz, "recordings at")
        # A rod model has the string's M, channels and tau_max, and would control it blindly. Checked before
        # the joints: a sim model on hardware is refused for being one, not for its motors' settings.
        sources = sorted({d.scene for d in self.datasets if d.scene})
        if expect.source not in ("", "fake") and sources and expect.source not in sources:
            raise ModelMismatchError(path, "source", ", ".join(sources), expect.source, "recordings of")
        if self.reverse and expect.reverse and self.reverse != expect.reverse:  # its torques would push the other way
            raise ModelMismatchError(path, "reverse", describe_reverse(self.reverse), describe_reverse(expect.reverse),
                                     "joint directions (motors.reverse, Drive Mode bit 0)")


@dataclass(frozen=True)
class LoadedModel:
    """A loaded TorchScript Dynamics-Net (eval mode) and its metadata.

    module: ``forward(image, joint, torques)``, ``encode(image)``, ``decode(features, joint, torques)`` with
    the shapes of model/net.py; module attributes horizon, num_actuators, channels, image_size.
    """

    module: Any
    metadata: ModelMetadata
    path: str


def read_metadata(path: str | Path) -> ModelMetadata:
    """The metadata of an exported model, without load_model's checks against the hardware and itself."""
    return _load(path)[1]


def read_identity(path: str | Path) -> tuple[ModelMetadata, str]:
    """The metadata and ``module_weights_sha256`` of an exported model, from one load (as read_metadata,
    without load_model's checks): for `dnctl model info` and `dnctl eval`'s provenance."""
    module, metadata = _load(path)
    return metadata, module_weights_sha256(module)


def weights_sha256(path: str | Path) -> str:
    """``module_weights_sha256`` of the exported model at ``path``."""
    return read_identity(path)[1]


def module_weights_sha256(module) -> str:
    """A digest of a module's parameters and buffers (name, dtype, shape and bytes of each, in state-dict
    order): equal for two exports of the same trained weights, whatever their file names, metadata and
    creation times (the files' own hashes differ)."""
    digest = hashlib.sha256()
    for name, tensor in module.state_dict().items():
        digest.update(f"{name} {tensor.dtype} {tuple(tensor.shape)}".encode())
        digest.update(tensor.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()


def load_model(path: str | Path, expect: Optional[HardwareSpec] = None) -> LoadedModel:
    """Load an exported model; with ``expect``, refuse one that does not fit (ModelMismatchError).

    Raises ModelLoadError for a missing, unreadable or non-dnctl file. The model is checked against its own
    metadata (sizes, a finite output on a zero input) before it is returned.
    """
    module, metadata = _load(path)
    shown = shortened(str(path), MAX_PATH_SHOWN)
    if expect is not None:
        metadata.check(expect, shown)
    _self_check(module, metadata, shown)
    return LoadedModel(module=module, metadata=metadata, path=str(path))


def _load(path: str | Path):
    path = Path(path)
    shown = shortened(str(path), MAX_PATH_SHOWN)
    try:  # exists() raises where stat fails otherwise than "not there": a name too long, a closed directory
        if not path.exists():
            raise ModelLoadError(f"model file not found: {shown}")
        if not path.is_file():
            raise ModelLoadError(f"{shown} is not a model file: "
                                 f"{'a directory' if path.is_dir() else 'not a regular file'}")
        with open(path, "rb") as file:
            magic = file.read(4)
    except OSError as error:
        raise ModelLoadError(f"{shown} cannot be read: {error.strerror or error}") from None
    if magic != b"PK\x03\x04":  # a TorchScript file is a zip archive; torch's own error is a page of miniz
        raise ModelLoadError(f"{shown} is not a TorchScript model: not a zip archive (it starts with {magic!r})")
    _check_archive(path, shown)
    extra = {METADATA_FILE: ""}
    try:
        with quiet_torchscript():
            module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except (RuntimeError, ValueError, OSError) as error:
        if _is_torch_save_archive(path):
            raise ModelLoadError(f"{shown} is a training checkpoint (torch.save), not an exported model: load the "
                                 "MODEL.pt that `dnctl train` wrote beside it") from None
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ModelLoadError(f"{shown} is not a TorchScript model: {first_line}") from None
    if not extra[METADATA_FILE]:
        raise ModelLoadError(f"{shown} is TorchScript but not a dnctl model (no {METADATA_FILE} inside)")
    metadata = ModelMetadata.from_json(extra[METADATA_FILE])
    module.eval()
    return module, metadata


def _is_torch_save_archive(path: Path) -> bool:
    """A torch.save zip (pickled data, no TorchScript code): what a training checkpoint is."""
    names = _archive_names(path)
    return any(n.endswith("/data.pkl") for n in names) and not any("/code/" in n for n in names)


def _is_dnctl_model(path: Path) -> bool:
    return any(n.endswith("/extra/" + METADATA_FILE) for n in _archive_names(path))


def _archive_names(path: Path) -> list[str]:
    try:
        with zipfile.ZipFile(path) as archive:
            return archive.namelist()
    except (OSError, zipfile.BadZipFile):
        return []


def _check_archive(path: Path, shown: str) -> None:
    # torch checks no CRC: a copy with flipped or zeroed bytes in its weights loads as a model with other
    # weights (and passes a finite-output check). Reading every entry costs milliseconds for a model.
    try:
        with zipfile.ZipFile(path) as archive:
            damaged = archive.testzip()
    except OSError as error:
        raise ModelLoadError(f"{shown} cannot be read: {error.strerror or error}") from None
    except (zipfile.BadZipFile, EOFError, NotImplementedError, RuntimeError, ValueError, zlib.error) as error:
        # RuntimeError: an encrypted entry; NotImplementedError: a compression torch never writes
        raise ModelLoadError(f"{shown} is not a TorchScript model: its zip archive is incomplete or damaged "
                             f"({error or type(error).__name__}; a truncated copy?)") from None
    if damaged is not None:
        raise ModelLoadError(f"{shown} is damaged: {damaged} inside it fails its CRC check (copy the model again)")


def replace_refusal(path: str | os.PathLike, kind: str) -> Optional[str]:
    """Why an output of ``kind`` ("model": an exported dnctl model; "checkpoint": a training checkpoint,
    a torch.save archive) must not be written at ``path``, or None. Outputs are written to a temporary file
    that then replaces ``path`` (os.replace), which would swap out whatever is there: a device node
    (/dev/null, as root), or a file that is not an earlier output of the same kind."""
    path = Path(path)
    if not os.path.lexists(path):
        return None
    if not path.is_file():
        what = "a directory" if path.is_dir() else "a device, socket, pipe or broken link"
        return f"{path} exists and is not a regular file ({what}): the {kind} would replace it; give another path"
    if not (_is_dnctl_model(path) if kind == "model" else _is_torch_save_archive(path)):
        return (f"{path} exists and is not a dnctl {kind}: writing the {kind} would replace it; remove it or "
                "give another path")
    return None


def _self_check(module, metadata: ModelMetadata, path: str) -> None:
    for name, absent in (("horizon", None), ("num_actuators", None), ("channels", None), ("image_size", None),
                         ("predicted_steps", 1)):  # a module exported before predicted_steps predicts one
        actual = getattr(module, name, absent)
        if actual != getattr(metadata, name):
            raise ModelLoadError(f"{path}: module {name} = {actual} disagrees with its metadata "
                                 f"({getattr(metadata, name)})")
    s, m, t = metadata.image_size, metadata.num_actuators, metadata.horizon
    try:
        with torch.no_grad():
            out = module(torch.zeros(1, metadata.channels, s, s), torch.zeros(1, m, 3), torch.zeros(1, t, m))
    except RuntimeError as error:
        raise ModelLoadError(f"{path}: the model fails on a zero input: {error}") from None
    if tuple(out.shape) != (1, s, s) or not bool(torch.isfinite(out).all()):
        raise ModelLoadError(f"{path}: the model gives a non-finite or mis-shaped output on a zero input")


def _plain(value):
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    return value


def _tuple(values, depth: int = 1) -> tuple:
    if depth == 1:
        return tuple(float(v) for v in values)
    return tuple(_tuple(v, depth - 1) for v in values)


def _bools(values) -> tuple[bool, ...]:
    if not isinstance(values, (list, tuple)) or not all(isinstance(v, bool) for v in values):
        raise ValueError(f"reverse is {values!r}, not a list of true or false")
    return tuple(values)


def _metadata_from_table(t: Mapping[str, Any]) -> ModelMetadata:
    n = t["normalisation"]
    normalisation = Normalisation(image_mean=_tuple(n["image_mean"]), image_std=_tuple(n["image_std"]),
                                  joint_mean=_tuple(n["joint_mean"], 2), joint_std=_tuple(n["joint_std"], 2),
                                  torque_scale=_tuple(n["torque_scale"]))
    datasets = tuple(DatasetIdentity(path=str(d["path"]), sha256=str(d["sha256"]), frames=int(d["frames"]),
                                     scene=str(d.get("scene", ""))) for d in t["datasets"])
    metrics = None
    if t.get("metrics") is not None:
        m = t["metrics"]
        metrics = ValidationMetrics(samples=int(m["samples"]), loss=float(m["loss"]), chamfer=float(m["chamfer"]),
                                    copy_chamfer=float(m["copy_chamfer"]), mean_chamfer=float(m["mean_chamfer"]),
                                    threshold=float(m.get("threshold", 0.5)),
                                    train_loss=None if m.get("train_loss") is None else float(m["train_loss"]),
                                    held_out_set=str(m.get("held_out_set", "selection")))
    training = None
    if t.get("training") is not None:
        r = t["training"]
        training = TrainingRecord(seed=int(r["seed"]), epochs=int(r["epochs"]), best_epoch=int(r["best_epoch"]),
                                  train_samples=int(r["train_samples"]), duration_s=float(r["duration_s"]),
                                  torch_version=str(r["torch_version"]), created_utc=str(r["created_utc"]),
                                  config=dict(r.get("config", {})))
    metadata = ModelMetadata(
        horizon=int(t["horizon"]), num_actuators=int(t["num_actuators"]), channels=int(t["channels"]),
        image_size=int(t["image_size"]), feature_size=int(t["feature_size"]), tau_max=_tuple(t["tau_max"]),
        rate_hz=float(t["rate_hz"]), beta=float(t["beta"]), use_depth=bool(t["use_depth"]),
        perception=perception_from_table(t["perception"]), normalisation=normalisation, datasets=datasets,
        metrics=metrics, training=training, predicted_steps=int(t.get("predicted_steps", 1)),
        reverse=_bools(t.get("reverse", ())), zero_offset_rad=_tuple(t.get("zero_offset_rad", ())))
    if len(metadata.tau_max) != metadata.num_actuators:
        raise ValueError(f"tau_max has {len(metadata.tau_max)} values for {metadata.num_actuators} actuators")
    if metadata.reverse and len(metadata.reverse) != metadata.num_actuators:
        raise ValueError(f"reverse has {len(metadata.reverse)} values for {metadata.num_actuators} actuators")
    if metadata.zero_offset_rad and len(metadata.zero_offset_rad) != metadata.num_actuators:
        raise ValueError(f"zero_offset_rad has {len(metadata.zero_offset_rad)} values for {metadata.num_actuators} "
                         "actuators")
    return metadata
