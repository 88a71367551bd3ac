"""Training a Dynamics-Net from random-torque recordings (``dnctl train``).

One sample is a frame t of a recording: input image (binary, flow x, flow y, (depth)) and joint state
(position, velocity, torque) at t, the applied command (the dataset's ``command``) at t .. t+T-1, and the
loss target ``blurred_target(binary[t+T], beta)`` (with ``predicted_steps`` K > 1, the mean of the losses at
each of the net's steps, model/net.py). Frames t .. t+T must lie in one gapless run of the
recording (``Dataset.segments()``), so no sample spans a dropped frame.

Validation is held out by time: every run is cut into chunks of ``validation_chunk_s`` seconds and whole
chunks, spread evenly over the recording, are held out; a sample belongs to a chunk only if its frames
t .. t+T all do, so no frame seen in training is the input or the target of a held-out sample. The held-out
chunks alternate between the selection set (``validation_index``: its loss chooses the kept epoch and stops
training early) and the test set (``test_index``: the reported figures, from chunks that chose nothing).
With too few held-out chunks for both, all are selection and the figures say they are from it. ``dnctl train``
holds out shorter chunks where the configured ones are too few for about ``validation_fraction`` with a test set
(``TrainingData(shorten_chunks=True)``).

Training is seeded (the shuffling of epoch e uses seed (seed, e)), stops early when the validation loss has
not improved for ``patience`` epochs (the best epoch's weights are kept) or when ``max_minutes`` is spent
(the epoch running then ends after its current batch and is validated), and writes a checkpoint after every
epoch from which ``resume`` continues exactly. The checkpoint belongs to the data and to the settings that
shape the result, not to the run's bounds (``RUN_BOUNDS``), so a run can be resumed with more epochs, time,
patience or threads; the learning rate of the epochs still to come then follows the new ``epochs``.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import enum
import hashlib
import math
import os
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np
import torch

from drivers.config import describe_zeros, zeros_agree
from drivers.errors import DnctlError
from model.config import PerceptionConfig, TrainConfig, perception_differences
from model.dataset import non_finite
from model.loading import DatasetIdentity, ModelMetadata, TrainingRecord, replace_refusal
from model.net import DynamicsNet, NetSpec, Normalisation, predicted_steps, step_losses, wrap_angle
from model.perception import blurred_target

CHECKPOINT_FORMAT = "dnctl-train-checkpoint-1"
# Floors of the normalisation scales: a channel or joint quantity that never varies (a motor that never moved)
# must not be divided by ~0.
MIN_IMAGE_STD = 1e-2
MIN_JOINT_STD = 1e-3
# How far (a share of validation_fraction) the held-out share of the samples may be from validation_fraction
# before `dnctl train` holds out shorter chunks than train.validation_chunk_s (0.15 of 15 %: 12.75 .. 17.25 %);
# the shorter ones are chosen to come within a third of that (14.25 .. 15.75 %).
SPLIT_TOLERANCE = 0.15


class TrainingError(DnctlError, ValueError):
    """The data cannot train a model (too short, inconsistent recordings, a checkpoint of another run), or
    the training's files (checkpoint, model, report) cannot be written."""


@dataclass(frozen=True)
class Batch:
    """Tensors of B samples. image (B, C, S, S), joint (B, M, 3), torques (B, T, M) Nm, target (B, S, S)
    blurred target at t+T, step_targets (B, K, S, S) those at the net's K predicted steps (the last is
    ``target``), current (B, S, S) and future (B, S, S) binary images at t and t+T."""

    image: torch.Tensor
    joint: torch.Tensor
    torques: torch.Tensor
    target: torch.Tensor
    step_targets: torch.Tensor
    current: torch.Tensor
    future: torch.Tensor


@dataclass(frozen=True)
class RecordingFacts:
    """What training needs to know about a recording besides its arrays."""

    scene: str
    tau_max: tuple[float, ...]
    rate_hz: float
    perception: PerceptionConfig
    reverse: tuple[bool, ...] = ()  # each motor's direction (RecordingMetadata.motors_reverse); empty: not said
    zero_offset_rad: tuple[float, ...] = ()  # each motor's zero (RecordingMetadata.motors_zero_offset_rad)


def recording_facts(dataset) -> RecordingFacts:
    """Scene, tau_max (one per actuator), frame rate and perception settings from a recording's metadata
    (model.recording_metadata; recordings that do not say their rate get it from their timestamps, those
    without perception settings the defaults). TrainingError for metadata with problems or no torque limit."""
    meta = dataset.metadata
    m = dataset.command.shape[1]
    if meta.problems:  # a value left unset might be the scene, limit or perception the model would record
        raise TrainingError(f"{getattr(dataset, 'path', 'dataset')}: its metadata (meta.json) cannot be read "
                            f"in full: {'; '.join(meta.problems)}")
    if not meta.tau_max:
        raise TrainingError(f"{getattr(dataset, 'path', 'dataset')}: the recording says nothing of its torque "
                            "limit (no tau_max in its metadata or config)")
    tau = tuple(float(v) for v in np.broadcast_to(np.asarray(meta.tau_max, dtype=np.float64), (m,)))
    rate = meta.rate_hz
    if not rate:
        steps = np.diff(np.asarray(dataset.timestamp, dtype=np.float64))
        rate = 1.0 / float(np.median(steps)) if steps.size else 30.0
    if meta.motors_reverse and len(meta.motors_reverse) != m:
        raise TrainingError(f"{getattr(dataset, 'path', 'dataset')}: its metadata gives {len(meta.motors_reverse)} "
                            f"motor directions (motors_reverse) for {m} actuators")
    if meta.motors_zero_offset_rad and len(meta.motors_zero_offset_rad) != m:
        raise TrainingError(f"{getattr(dataset, 'path', 'dataset')}: its metadata gives "
                            f"{len(meta.motors_zero_offset_rad)} motor zeros (motors_zero_offset_rad) for {m} "
                            "actuators")
    return RecordingFacts(scene="" if meta.source == "hardware" else meta.source, tau_max=tau,
                          rate_hz=float(rate), perception=meta.perception or PerceptionConfig(),
                          reverse=tuple(meta.motors_reverse), zero_offset_rad=tuple(meta.motors_zero_offset_rad))


def _check_finite(dataset, path: str) -> None:
    """TrainingError naming the field and the first frame where ``dataset`` holds a NaN or an infinity (any of
    model.dataset.FLOAT_FIELDS, the timestamps too): one would make every loss NaN, and the run would end with
    nothing learnt; a NaN time is a damaged record as much."""
    damaged = non_finite(dataset)
    if damaged:
        raise TrainingError(f"{path}: {damaged[0].describe()}: the recording is damaged; train without it")


def dataset_identity(dataset, path: str) -> DatasetIdentity:
    """A content hash of what training reads (images, joint states, commands, segments), plus size and scene."""
    digest = hashlib.sha256()
    for name in ("binary", "flow", "depth", "position", "velocity", "joint_torque", "command"):
        array = getattr(dataset, name)
        if array is not None:
            digest.update(name.encode())
            digest.update(np.ascontiguousarray(array).tobytes())
    digest.update(repr(list(dataset.segments())).encode())
    return DatasetIdentity(path=str(Path(path).resolve()), sha256=digest.hexdigest(), frames=len(dataset.binary),
                           scene=recording_facts(dataset).scene)


# What makes a frame that frame (frame_digests): its times, joint state, applied command and binary image.
FRAME_FIELDS = ("timestamp", "state_timestamp", "command_timestamp", "position", "velocity", "joint_torque",
                "command", "binary")


def frame_digests(dataset) -> list[bytes]:
    """One digest per frame of its FRAME_FIELDS (those the dataset has): two recordings with frames of equal
    digests hold the same frames (a copy of a part of one is in the other)."""
    columns = [np.ascontiguousarray(np.asarray(values).reshape(len(values), -1)) for values in
               (getattr(dataset, name, None) for name in FRAME_FIELDS) if values is not None]
    return [hashlib.blake2b(b"".join(column[row].tobytes() for column in columns), digest_size=16).digest()
            for row in range(len(dataset.binary))]


def _check_overlap(datasets, paths, horizon: int) -> None:
    """TrainingError naming both recordings where one holds more than ``horizon`` frames of another (a part of
    it copied, a recording cut short and given beside the whole): those frames would be trained on and held out
    at once. Fewer than T + 1 frames make no sample in both."""
    first_seen: dict[bytes, int] = {}
    for number, dataset in enumerate(datasets):
        digests = frame_digests(dataset)
        shared: dict[int, list[int]] = {}
        for row, digest in enumerate(digests):
            other = first_seen.get(digest)
            if other is not None and other != number:
                shared.setdefault(other, []).append(row)
        for other, rows in shared.items():
            if len(rows) > horizon:
                index = np.asarray(dataset.frame_index)[rows] if hasattr(dataset, "frame_index") else rows
                raise TrainingError(f"{paths[number]} and {paths[other]} overlap: {len(rows)} of the "
                                    f"{len(digests)} frames of {paths[number]} (frame_index {int(index[0])} .. "
                                    f"{int(index[-1])}) are also in {paths[other]}: one holds a copy of (a part "
                                    "of) the other, and those frames would be trained on and held out at once; "
                                    "give each frame once")
        for row, digest in enumerate(digests):
            first_seen.setdefault(digest, number)


# The TrainConfig fields TrainingData is made with: a config given to train() must agree with the data's in these.
DATA_FIELDS = ("horizon", "predicted_steps", "beta", "validation_fraction", "validation_chunk_s")


class TrainingData:
    """The frames of one or more recordings, their samples, and the train/validation split.

    Several recordings must agree in shapes, depth, tau_max, scene, frame rate, perception settings and
    motor directions (TrainingError naming the recordings and the field otherwise): ``facts`` are the first
    one's (directions and zeros: the first that says them). ``warnings``: what to tell the user, one line each
    (recordings whose motors were zeroed elsewhere than the first's).

    Arrays over all frames F of all recordings (concatenated): binary (F, S, S) uint8, flow (F, 2, S, S)
    float16, depth (F, S, S) float16 or None, joint (F, M, 3) float32, command (F, M) float32, blurred
    (F, S, S) float16 (the loss target made from each frame). ``train_index``, ``validation_index`` (the
    selection set) and ``test_index`` (empty where there are too few held-out chunks for it): frame numbers t
    of the samples, int64. Made for ``config``'s horizon, beta (the loss target's blur), validation_fraction
    and validation_chunk_s (DATA_FIELDS); ``config`` is the one to train with, validation_chunk_s being the
    chunk length used: with ``shorten_chunks`` the given length is the longest, and shorter chunks (in steps of
    0.1 s, of at least 4 (T + 1) frames) are held out where the given length would hold out a share of the
    samples more than SPLIT_TOLERANCE (of it) away from validation_fraction, or no test set (``_fitting_chunk_s``).
    """

    def __init__(self, datasets: Sequence[Any], config: TrainConfig, paths: Optional[Sequence[str]] = None,
                 shorten_chunks: bool = False):
        if not datasets:
            raise TrainingError("no dataset given")
        paths = list(paths) if paths is not None else [getattr(d, "path", f"dataset{i}") for i, d in
                                                       enumerate(datasets)]
        facts = [recording_facts(d) for d in datasets]
        # Recordings that say no direction (older ones) agree with any; the model keeps the one the others say.
        # So do those that say no zero (older ones, and recordings written outside the daemon).
        said = next((k for k, f in enumerate(facts) if f.reverse), None)
        zeroed = next((k for k, f in enumerate(facts) if f.zero_offset_rad), None)
        self._check_compatible(datasets, facts, paths, said)
        # Zeros that differ are said, not refused: the Homing Offset is a proxy for where the rest reads 0
        # (drivers.config.zeros_warning); the model keeps those of the first recording that says them.
        self.warnings = tuple(
            f"{path}: its motors' zeros (Homing Offset) {describe_zeros(fact.zero_offset_rad)} differ from "
            f"{paths[zeroed]}'s {describe_zeros(facts[zeroed].zero_offset_rad)}: if the motors were zeroed again "
            "at another pose between them, their joint positions do not agree (train on one of them); after a "
            "new motor or horn zeroed at the same rest pose, ignore this"
            for path, fact in zip(paths, facts)
            if zeroed is not None and not zeros_agree(facts[zeroed].zero_offset_rad, fact.zero_offset_rad))
        horizon, validation_chunk_s = config.horizon, config.validation_chunk_s
        self.facts = dataclasses.replace(facts[0], reverse=facts[said].reverse if said is not None else (),
                                         zero_offset_rad=facts[zeroed].zero_offset_rad if zeroed is not None else ())
        self.identities = tuple(dataset_identity(d, p) for d, p in zip(datasets, paths))
        first_with: dict[str, str] = {}
        for identity, path in zip(self.identities, paths):
            if identity.sha256 in first_with:  # its frames would be trained on and held out at once
                raise TrainingError(f"{path} and {first_with[identity.sha256]} are the same recording: give each "
                                    "recording once")
            first_with[identity.sha256] = path
        _check_overlap(datasets, paths, horizon)
        self.binary = np.concatenate([np.asarray(d.binary, np.uint8) for d in datasets])
        self.flow = np.concatenate([np.asarray(d.flow, np.float16) for d in datasets])
        depth = [d.depth for d in datasets]
        self.depth = None if depth[0] is None else np.concatenate([np.asarray(x, np.float16) for x in depth])
        self.joint = np.concatenate([np.stack([d.position, d.velocity, d.joint_torque], axis=-1)
                                     .astype(np.float32) for d in datasets])
        self.command = np.concatenate([np.asarray(d.command, np.float32) for d in datasets])
        self.blurred = np.stack([blurred_target(mask, config.beta) for mask in self.binary]).astype(np.float16)
        self._steps = np.asarray(predicted_steps(horizon, config.predicted_steps))  # frame offsets of the targets
        fraction = config.validation_fraction
        if shorten_chunks:  # the configured length is the longest: shorter where the share needs it
            validation_chunk_s = self._fitting_chunk_s(datasets, validation_chunk_s, horizon, fraction)
        chunks = self._chunks(datasets, self._chunk_frames(validation_chunk_s, horizon))
        self.config = dataclasses.replace(config, validation_chunk_s=validation_chunk_s)
        self.train_index, self.validation_index, self.test_index = self._split(chunks, horizon, fraction)
        if len(self.train_index) < 2 or len(self.validation_index) < 1:
            message = (f"too little data for T = {horizon}: {len(self.train_index)} training and "
                       f"{len(self.validation_index)} validation samples from {len(self.binary)} frames")
            if len(chunks) < 2:  # one chunk in all: none can be held out
                fitting = self._fitting_chunk_s(datasets, validation_chunk_s, horizon, fraction)
                message += self._one_chunk_hint(len(self.binary), validation_chunk_s,
                                                fitting if fitting != validation_chunk_s else None)
            raise TrainingError(message)

    @property
    def horizon(self) -> int:
        return self.config.horizon

    def _chunk_frames(self, chunk_s: float, horizon: int) -> int:
        return max(horizon + 2, int(round(chunk_s * self.facts.rate_hz)))

    def _fitting_chunk_s(self, datasets, chunk_s: float, horizon: int, fraction: float) -> float:
        """``chunk_s`` where its split has a test set and holds out a share of the samples within SPLIT_TOLERANCE
        of ``fraction``; else the longest of 0.1 s, 0.2 s, ... below it (chunks of at least 4 (T + 1) frames)
        whose split has a test set and a share within a third of that, or, where none has, the one closest to
        ``fraction`` among those with a test set (with none, at all)."""
        floor = 4 * (horizon + 1)
        candidates = [chunk_s] + [k / 10 for k in range(math.ceil(chunk_s * 10) - 1, 0, -1)]
        best, best_key, seen = chunk_s, None, set()
        for seconds in candidates:
            frames = self._chunk_frames(seconds, horizon)
            if frames in seen or (seen and frames < floor):
                continue
            train, validation, test = self._split(self._chunks(datasets, frames), horizon, fraction)
            held = len(validation) + len(test)
            error = abs(held / max(1, held + len(train)) - fraction)
            if len(test) and error <= SPLIT_TOLERANCE * fraction / (3 if seen else 1):
                return seconds
            seen.add(frames)
            key = (not len(test), error)
            if best_key is None or key < best_key:
                best, best_key = seconds, key
        return best

    def _one_chunk_hint(self, frames: int, chunk_s: float, shorter: Optional[float]) -> str:
        """Why a recording of one validation chunk has no validation samples, and what to do."""
        seconds = frames / self.facts.rate_hz
        hint = (f": the recording ({seconds:.1f} s) is not longer than one validation chunk ({chunk_s:g} s), so "
                "no chunk can be held out: record longer")
        if shorter is not None:
            hint += f" or pass --validation-chunk-s {shorter:g} (train.validation_chunk_s)"
        return hint

    @staticmethod
    def _check_compatible(datasets, facts, paths, first_said: Optional[int]) -> None:
        """first_said: the index of the first recording that gives its motors' directions, None if none does."""
        first = datasets[0]
        for dataset, fact, path in zip(datasets, facts, paths):
            for name in ("binary", "flow", "command"):
                if getattr(dataset, name).shape[1:] != getattr(first, name).shape[1:]:
                    raise TrainingError(f"{path}: {name} has shape {getattr(dataset, name).shape[1:]} per "
                                        f"frame, {paths[0]} has {getattr(first, name).shape[1:]}")
            if (dataset.depth is None) != (first.depth is None):
                raise TrainingError(f"{path} and {paths[0]}: one has depth, the other not")
            if not np.allclose(fact.tau_max, facts[0].tau_max):
                raise TrainingError(f"{path}: tau_max {fact.tau_max} differs from {paths[0]}'s {facts[0].tau_max}")
            # The model's metadata (scene, perception, frame rate) and the validation chunks' length in frames
            # come from the first recording, so every other one must agree with it.
            if fact.scene != facts[0].scene:
                raise TrainingError(f"{path}: scene {fact.scene or 'hardware'!r} differs from {paths[0]}'s "
                                    f"{facts[0].scene or 'hardware'!r}; train one model per scene")
            if fact.reverse and fact.reverse != facts[first_said].reverse:
                raise TrainingError(f"{path}: its motors' directions (motors_reverse {list(fact.reverse)}) differ "
                                    f"from {paths[first_said]}'s ({list(facts[first_said].reverse)}); a model "
                                    "holds in one direction: train one per direction")
            if not math.isclose(fact.rate_hz, facts[0].rate_hz, rel_tol=1e-3):
                raise TrainingError(f"{path}: rate_hz {fact.rate_hz:g} differs from {paths[0]}'s "
                                    f"{facts[0].rate_hz:g}")
            if fact.perception != facts[0].perception:
                differing = [f"{name} {getattr(fact.perception, name)!r} vs {getattr(facts[0].perception, name)!r}"
                             for name in perception_differences(fact.perception, facts[0].perception)]
                raise TrainingError(f"{path}: its perception settings differ from {paths[0]}'s "
                                    f"(perception.{', perception.'.join(differing)}); a model needs images made "
                                    "one way")
            if len(dataset.binary) == 0:
                raise TrainingError(f"{path}: the recording is empty")
            _check_finite(dataset, path)

    @staticmethod
    def _chunks(datasets, chunk_frames: int) -> list[tuple[int, int]]:
        """(start, stop) in concatenated frame numbers; every chunk lies inside one gapless run. A run after a
        gap loses its first frame as a sample input: where the gap was a missed cycle or a repeated camera
        frame, perception did not run in it, so that frame's flow spans the whole gap (twice a period or more)
        where every other sample's spans one; the daemon's perception scales it to one period by the frames'
        timestamps, an estimate, not a measurement."""
        chunks = []
        offset = 0
        for dataset in datasets:
            for start, stop in dataset.segments():
                first = start + 1 if start > 0 else start
                for chunk_start in range(start, stop, chunk_frames):
                    chunks.append((offset + max(first, chunk_start), offset + min(stop, chunk_start + chunk_frames)))
            offset += len(dataset.binary)
        return chunks

    @staticmethod
    def _split(chunks, horizon: int, fraction: float):
        count = max(1, int(round(fraction * len(chunks)))) if len(chunks) > 1 else 0
        held_out = sorted({int((i + 0.5) * len(chunks) / count) for i in range(count)})
        # Every second held-out chunk is for testing: the figures must not come from the chunks whose loss
        # chose the epoch.
        testing = set(held_out[1::2])
        train, validation, test = [], [], []
        for number, (start, stop) in enumerate(chunks):
            samples = np.arange(start, max(start, stop - horizon), dtype=np.int64)
            (test if number in testing else validation if number in held_out else train).append(samples)
        empty = np.zeros(0, np.int64)
        train, validation, test = (np.concatenate(part) if part else empty for part in (train, validation, test))
        if len(validation) == 0 or len(test) == 0:  # too little held out for two sets: all of it selects
            validation, test = np.sort(np.concatenate([validation, test])), empty
        return train, validation, test

    @property
    def figures_set(self) -> str:
        """Where the reported figures come from: "test", or "selection" where there is no test set."""
        return "test" if len(self.test_index) else "selection"

    @property
    def figures_index(self) -> np.ndarray:
        """The samples of the reported figures: the test set, else the selection set."""
        return self.test_index if len(self.test_index) else self.validation_index

    @property
    def spec(self) -> NetSpec:
        channels = 3 if self.depth is None else 4
        return NetSpec(channels, self.command.shape[1], self.horizon, self.binary.shape[1],
                       self.config.predicted_steps)

    def normalisation(self) -> Normalisation:
        """Input statistics over the training samples' frames (the torque sequence is scaled by tau_max)."""
        frames = self.train_index
        means, stds = [float(self.binary[frames].mean())], [float(self.binary[frames].std())]
        for channel in range(2):
            values = self.flow[frames, channel].astype(np.float32)
            means.append(float(values.mean()))
            stds.append(float(values.std()))
        if self.depth is not None:
            values = self.depth[frames].astype(np.float32)
            means.append(float(values.mean()))
            stds.append(float(values.std()))
        joint = self.joint[frames].copy()
        joint[..., 0] = wrap_angle(torch.from_numpy(joint[..., 0])).numpy()  # as the net sees it
        joint_std = np.maximum(joint.std(axis=0), MIN_JOINT_STD)
        return Normalisation(image_mean=tuple(means), image_std=tuple(max(s, MIN_IMAGE_STD) for s in stds),
                             joint_mean=tuple(tuple(float(v) for v in row) for row in joint.mean(axis=0)),
                             joint_std=tuple(tuple(float(v) for v in row) for row in joint_std),
                             torque_scale=tuple(float(v) for v in self.facts.tau_max))

    def batch(self, frames: np.ndarray) -> Batch:
        """The samples starting at frame numbers ``frames`` (B,)."""
        frames = np.asarray(frames, dtype=np.int64)
        future = frames + self.horizon
        parts = [self.binary[frames, None].astype(np.float32), self.flow[frames].astype(np.float32)]
        if self.depth is not None:
            parts.append(self.depth[frames, None].astype(np.float32))
        sequence = self.command[frames[:, None] + np.arange(self.horizon)]
        step_targets = torch.from_numpy(self.blurred[frames[:, None] + self._steps].astype(np.float32))
        return Batch(image=torch.from_numpy(np.concatenate(parts, axis=1)),
                     joint=torch.from_numpy(self.joint[frames]),
                     torques=torch.from_numpy(np.ascontiguousarray(sequence)),
                     target=step_targets[:, -1], step_targets=step_targets,
                     current=torch.from_numpy(self.binary[frames].astype(np.float32)),
                     future=torch.from_numpy(self.binary[future].astype(np.float32)))

    def mean_image(self) -> np.ndarray:
        """(S, S) float32: the mean binary image over the training frames (a baseline)."""
        return self.binary[self.train_index].mean(axis=0, dtype=np.float64).astype(np.float32)


@dataclass
class EpochRecord:
    epoch: int
    train_loss: float
    validation_loss: float
    learning_rate: float
    seconds: float


@dataclass(frozen=True)
class BestEpoch:
    """The epoch with the lowest validation loss so far (epoch -1: none yet) and its weights."""

    loss: float
    epoch: int
    state: dict


class StopReason(str, enum.Enum):
    """Why training ended; its value is what metrics.json and the CLI say."""

    EPOCHS = "epochs"  # the epoch limit
    EARLY_STOP = "early stop"  # no better validation loss for ``patience`` epochs
    TIME_BUDGET = "time budget"  # ``max_minutes`` spent: --resume with more goes on

    def __str__(self) -> str:
        return self.value


@dataclass
class TrainResult:
    """The best net (eval mode), its metadata (with held-out metrics), and the per-epoch history."""

    net: DynamicsNet
    metadata: ModelMetadata
    history: list[EpochRecord]
    best_epoch: int
    seconds: float
    stopped_because: StopReason
    resumed_epochs: int  # epochs taken from the checkpoint (0: a fresh run)
    figures: Any = field(repr=False)  # model.metrics.HeldOutFigures of data.figures_index
    data: TrainingData = field(repr=False)
    compiled: Any = field(default=None, repr=False)  # scripted before training, for export_model(compiled=...)


def sample_losses(net: DynamicsNet, batch: Batch) -> torch.Tensor:
    """(B,) the training loss of each sample: the MSE against the blurred target, the mean over the net's
    predicted steps (one, t+T, for the paper's net)."""
    predicted = net.decode_steps(net.encode(batch.image), batch.joint, batch.torques)
    return step_losses(predicted, batch.step_targets).mean(dim=1)


def validation_loss(net: DynamicsNet, data: TrainingData, frames: np.ndarray, batch_size: int = 256) -> float:
    """Mean training loss (``sample_losses``) over ``frames`` (net put in eval mode)."""
    net.eval()
    total, count = 0.0, 0
    with torch.no_grad():
        for start in range(0, len(frames), batch_size):
            batch = data.batch(frames[start:start + batch_size])
            loss = sample_losses(net, batch)
            total += float(loss.sum())
            count += len(loss)
    return total / max(count, 1)


# TrainConfig fields that bound a run rather than shape it: a checkpoint may be resumed with other values.
RUN_BOUNDS = ("epochs", "max_minutes", "patience", "threads")


def _fingerprint(config: TrainConfig, data: TrainingData) -> dict:
    settings = {k: v for k, v in dataclasses.asdict(config).items() if k not in RUN_BOUNDS}
    if settings["predicted_steps"] == 1:  # as in checkpoints from before it existed: they resume
        del settings["predicted_steps"]
    return {"config": settings, "datasets": [i.sha256 for i in data.identities]}


def _learning_rate(config: TrainConfig, epoch: int) -> float:
    progress = epoch / max(1, config.epochs - 1)
    return config.learning_rate * (1.0 - (1.0 - config.lr_decay) * progress)


def _train_epoch(net: DynamicsNet, optimiser, data: TrainingData, config: TrainConfig, epoch: int,
                 rate: float, deadline: float) -> tuple[float, bool]:
    """One pass over the training samples in the order of seed (config.seed, epoch), cut short after the
    batch that passes ``deadline`` (time.monotonic()). Returns the mean batch loss and whether it was whole."""
    for group in optimiser.param_groups:
        group["lr"] = rate
    net.train()
    order = np.random.default_rng([config.seed, epoch]).permutation(data.train_index)
    batches = len(order) // config.batch_size
    total = 0.0
    for number in range(batches):
        batch = data.batch(order[number * config.batch_size:(number + 1) * config.batch_size])
        optimiser.zero_grad(set_to_none=True)
        loss = sample_losses(net, batch).mean()
        loss.backward()
        optimiser.step()
        total += float(loss.detach())
        if time.monotonic() > deadline and number + 1 < batches:
            return total / (number + 1), False
    return total / batches, True


def _save_checkpoint(path: Path, state: dict) -> None:
    temporary = path.with_name(f".{path.name}.tmp")
    try:
        torch.save(state, temporary)  # RuntimeError, not OSError, for a missing or unwritable directory
        os.replace(temporary, path)
    except (OSError, RuntimeError) as error:
        with contextlib.suppress(OSError):
            temporary.unlink()
        raise TrainingError(f"cannot write the checkpoint {path}: {error}") from error


def train(data: TrainingData, config: TrainConfig, checkpoint: Optional[str | os.PathLike] = None,
          resume: bool = False, progress: bool = True,
          on_epoch: Optional[Callable[[EpochRecord], None]] = None) -> TrainResult:
    """Train a DynamicsNet on ``data``; see the module docstring. ``config`` may differ from ``data.config``
    in how training runs, not in what made the data (DATA_FIELDS: TrainingError).

    checkpoint: file written after every epoch (None: none). resume: continue from ``checkpoint`` if it
    exists, up to ``config.epochs``; it must come from the same data and config, RUN_BOUNDS aside
    (TrainingError otherwise).
    """
    from tqdm import tqdm

    differ = [f"{name} {getattr(data.config, name)!r} (config: {getattr(config, name)!r})" for name in DATA_FIELDS
              if getattr(data.config, name) != getattr(config, name)]
    if differ:
        raise TrainingError(f"the training data was prepared with other settings than the config's: "
                            f"{', '.join(differ)}; prepare it with this config (TrainingData(datasets, config))")
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    net = DynamicsNet(data.spec, data.normalisation())
    # Script now: a net that cannot be exported fails before the training, not after it, and the export
    # uses the code as it is now (TorchScript reads net.py from disk when it compiles).
    from model.export import script
    compiled = script(net)
    optimiser = torch.optim.Adam(net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    history: list[EpochRecord] = []
    best = BestEpoch(loss=float("inf"), epoch=-1, state=copy.deepcopy(net.state_dict()))
    elapsed, start_epoch = 0.0, 0
    checkpoint = Path(checkpoint) if checkpoint is not None else None
    fingerprint = _fingerprint(config, data)
    if resume and checkpoint is not None and checkpoint.exists():
        history, best, elapsed = _resume(checkpoint, fingerprint, net, optimiser)
        start_epoch = len(history)
    elif checkpoint is not None:  # once: each epoch's save then replaces this run's own checkpoint
        refusal = replace_refusal(checkpoint, "checkpoint")
        if refusal:
            raise TrainingError(f"cannot write the checkpoint: {refusal}")

    if len(data.train_index) < config.batch_size:
        raise TrainingError(f"{len(data.train_index)} training samples, fewer than one batch of "
                            f"{config.batch_size}")
    stopped = StopReason.EPOCHS
    bar = tqdm(total=config.epochs, initial=start_epoch, desc=f"train T={config.horizon}", unit="epoch",
               disable=not progress, dynamic_ncols=True)
    try:
        for epoch in range(start_epoch, config.epochs):
            if history and history[-1].epoch - best.epoch >= config.patience:
                stopped = StopReason.EARLY_STOP
                break
            if elapsed > config.max_minutes * 60:
                stopped = StopReason.TIME_BUDGET
                break
            began = time.monotonic()
            rate = _learning_rate(config, epoch)
            train_loss, whole = _train_epoch(net, optimiser, data, config, epoch, rate,
                                             deadline=began + config.max_minutes * 60 - elapsed)
            record = EpochRecord(epoch=epoch, train_loss=train_loss,
                                 validation_loss=validation_loss(net, data, data.validation_index),
                                 learning_rate=rate, seconds=time.monotonic() - began)
            history.append(record)
            elapsed += record.seconds
            if record.validation_loss < best.loss:
                best = BestEpoch(loss=record.validation_loss, epoch=epoch, state=copy.deepcopy(net.state_dict()))
            if checkpoint is not None:
                _save_checkpoint(checkpoint, {"format": CHECKPOINT_FORMAT, "fingerprint": fingerprint,
                                              "net": net.state_dict(), "optimiser": optimiser.state_dict(),
                                              "history": [dataclasses.asdict(r) for r in history],
                                              "best": dataclasses.asdict(best),
                                              "elapsed": elapsed})
            bar.set_postfix(train=f"{record.train_loss:.4f}", val=f"{record.validation_loss:.4f}",
                            best=f"{best.loss:.4f}@{best.epoch}", refresh=False)
            bar.update(1)  # one redraw per epoch, with the new figures
            if on_epoch is not None:
                on_epoch(record)
            if not whole:
                stopped = StopReason.TIME_BUDGET
                break
    finally:
        bar.close()

    if best.epoch < 0:  # every validation loss was NaN: the initial weights must not be exported as trained
        last = history[-1].validation_loss if history else float("nan")
        raise TrainingError(f"no epoch reached a finite validation loss (last {last}): the training diverged "
                            f"(learning rate {config.learning_rate:g}?); nothing was exported")
    net.load_state_dict(best.state)
    net.eval()
    figures, metadata = _evaluate_and_describe(net, data, config, history, best, elapsed)
    return TrainResult(net=net, metadata=metadata, history=history, best_epoch=best.epoch, seconds=elapsed,
                       stopped_because=stopped, resumed_epochs=start_epoch, figures=figures, data=data,
                       compiled=compiled)


def _resume(checkpoint: Path, fingerprint: dict, net, optimiser) -> tuple[list[EpochRecord], BestEpoch, float]:
    """Load ``checkpoint`` into ``net`` and ``optimiser``: (history, best epoch, seconds trained), or
    TrainingError where it comes from another run (other data or settings)."""
    try:
        state = torch.load(checkpoint, weights_only=False)
    except Exception as error:  # torch raises RuntimeError, pickle's own errors, EOFError, ... for a damaged file
        first_line = (str(error).strip().splitlines() or [type(error).__name__])[0]
        raise TrainingError(f"the checkpoint {checkpoint} cannot be read ({first_line}): a damaged or "
                            "truncated file; delete it and train without --resume") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise TrainingError(f"{checkpoint} is not a dnctl training checkpoint; delete it or train without "
                            "--resume")
    if state.get("fingerprint") != fingerprint:
        raise TrainingError(f"checkpoint {checkpoint} belongs to another training run "
                            f"({_fingerprint_differences(state.get('fingerprint'), fingerprint)}); delete it "
                            f"or train without --resume")
    net.load_state_dict(state["net"])
    optimiser.load_state_dict(state["optimiser"])
    return [EpochRecord(**r) for r in state["history"]], BestEpoch(**state["best"]), state["elapsed"]


def _fingerprint_differences(saved, now: dict) -> str:
    """What differs between a checkpoint's fingerprint and this run's, in words."""
    if not isinstance(saved, dict):
        return "no fingerprint of its run"
    parts = []
    if saved.get("datasets") != now["datasets"]:
        parts.append("other recordings")
    before, after = saved.get("config") or {}, now["config"]
    changed = [f"{key} {before.get(key)!r} then, {after.get(key)!r} now"
               for key in sorted(set(before) | set(after)) if before.get(key) != after.get(key)]
    return "; ".join(parts + changed) or "other settings"


def _evaluate_and_describe(net, data: TrainingData, config: TrainConfig, history: list[EpochRecord],
                           best: BestEpoch, elapsed: float):
    """The trained (best-epoch, eval-mode) net's held-out figures and its export metadata: (figures,
    metadata), with the binarisation threshold calibrated on the training samples."""
    from model.export import make_metadata
    from model.metrics import calibrate_threshold, held_out_figures, validation_metrics

    threshold = calibrate_threshold(net, data, data.train_index)
    figures = held_out_figures(net, data, data.figures_index, threshold=threshold, held_out_set=data.figures_set)
    metrics = validation_metrics(figures, threshold,
                                 train_loss=history[best.epoch].train_loss if history else None)
    training = TrainingRecord(seed=config.seed, epochs=len(history), best_epoch=best.epoch,
                              train_samples=len(data.train_index), duration_s=elapsed,
                              torch_version=torch.__version__,
                              created_utc=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                              config=dataclasses.asdict(config))
    metadata = make_metadata(net, data.facts.tau_max, rate_hz=data.facts.rate_hz, beta=config.beta,
                             perception=data.facts.perception, datasets=data.identities, metrics=metrics,
                             training=training, reverse=data.facts.reverse, zero_offset_rad=data.facts.zero_offset_rad)
    return figures, metadata
