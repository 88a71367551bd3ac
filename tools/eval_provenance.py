"""What made an evaluation's numbers: each model (a digest of its weights, the recordings it learnt from, how
it trained) and the machine. The table moves with the models, and `make eval`'s recipe gave other models on
another machine (docs/method.md), so a table is only comparable with one made from the same weights."""
from __future__ import annotations

import os
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Optional


@dataclass(frozen=True)
class ModelProvenance:
    """One model an evaluation ran. file: its name. weights_sha256: of its weights (model.loading.weights_sha256:
    the same trained weights give the same digest in any file). datasets: content hashes (sha256)
    of the recordings it was trained on, from its metadata. epochs: trained; best_epoch: the one kept;
    torch: the version it was trained with (all three None for a model without a training record).
    held_out_chamfer_px: its held-out prediction error (None for a model that was not evaluated).
    steps: the frame offsets of the images it predicts (model/net.py; (T,) for the paper's one-step net)."""

    file: str
    weights_sha256: str
    datasets: tuple[str, ...]
    epochs: Optional[int]
    best_epoch: Optional[int]
    held_out_chamfer_px: Optional[float]
    torch: Optional[str]
    steps: tuple[int, ...] = ()

    def describe(self) -> str:
        data = ", ".join(d[:12] for d in self.datasets) or "unknown recordings"
        training = ("no training record" if self.epochs is None else
                    f"{self.epochs} epochs (kept {self.best_epoch}), torch {self.torch}")
        error = ("not evaluated" if self.held_out_chamfer_px is None else
                 f"held-out chamfer {self.held_out_chamfer_px:.1f} px")
        from model.net import describe_steps

        return (f"{self.file}: weights {self.weights_sha256[:12]}{describe_steps(self.steps)}, trained on {data}, "
                f"{training}, {error}")


@dataclass(frozen=True)
class Machine:
    """Where the evaluation ran: the CPU model, how many CPUs, and Python's and the packages' versions."""

    cpu: str
    cpus: int
    versions: Mapping[str, str]

    def describe(self) -> str:
        versions = ", ".join(f"{name} {version}" for name, version in self.versions.items())
        return f"{self.cpu}, {self.cpus} CPUs; {versions}"


def model_provenance(path: Path) -> ModelProvenance:
    """The provenance of the model file at ``path``."""
    from model.loading import read_identity

    metadata, weights = read_identity(path)  # one load for both
    training, metrics = metadata.training, metadata.metrics
    return ModelProvenance(file=path.name, weights_sha256=weights,
                           datasets=tuple(d.sha256 for d in metadata.datasets),
                           epochs=None if training is None else int(training.epochs),
                           best_epoch=None if training is None else int(training.best_epoch),
                           held_out_chamfer_px=None if metrics is None else float(metrics.chamfer),
                           torch=None if training is None else str(training.torch_version),
                           steps=metadata.steps)


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what the platform module says."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as cpuinfo:
            for line in cpuinfo:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def this_machine() -> Machine:
    from daemon.recorder import software_versions

    return Machine(cpu=cpu_model(), cpus=os.cpu_count() or 0, versions=software_versions())
